"""Ranging on a world the site file describes wrongly: a departing-traffic antenna 4.6 m up, a
tag 0.51 m high where the site says 1.2 m, a constant-Gamma ground, an offset slope of -2.8e-7
rad/Hz and 0.07 rad of per-channel jitter. Calibrated as a user would (static recordings at 3, 5,
7 and 12 m with the site's heights), then ranged. Before the calibration ensemble and the
tracker's tag-height hypotheses, the pass was tracked 0.67 m short with a sigma of 0.07 m and
the 20 m static tag 0.6 m long with a sigma of 0.1 m, both flagged ok."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rfidnav.benchmarks.ranging_worlds import World, calibrate_world, range_recording, score, world_pass
from rfidnav.schemas.scenario import RfParams
from rfidnav.services.common.config import load_profile
from rfidnav.services.ranging.calibration import load_calibration
from rfidnav.sim.ranging_scenarios import bench_site, static_recording

TAG_HEIGHT_M = 0.51


@pytest.fixture(scope="module")
def world() -> tuple[World, object]:
    base = load_profile("sim").site
    site = bench_site(base, in_lane=False, mounting="facing_departing")
    antenna = site.rsus[0].antennas[0].model_copy(update={"height_m": 4.6, "lateral_m": -4.12})
    site = site.model_copy(update={"rsus": [site.rsus[0].model_copy(update={"antennas": [antenna]})]})
    rf = RfParams(
        read_rate_hz=220.0,
        rssi_at_1m_dbm=-6.7,
        sensitivity_dbm=-81.0,
        channel_jitter_rad=0.073,
        offset_slope_rad_per_hz=-2.84e-7,
        two_ray_reflection=-0.34,
        ground_roughness_m=0.015,
        report_doppler=True,
    )
    return World(9, "facing_departing", site, TAG_HEIGHT_M, rf), base


@pytest.fixture(scope="module")
def calibration(world):
    return calibrate_world(*world)


def _honesty(scores: dict) -> tuple[float, float, float]:
    """(RMSE of the ok estimates, share within 2 sigma, share off by > 0.5 m and 3 sigma)."""
    err, sigma, ok = (np.asarray(scores[k]) for k in ("err", "sigma", "valid"))
    e, s = err[ok], sigma[ok]
    assert e.size > 50
    return (
        float(np.sqrt(np.mean(e**2))),
        float(np.mean(np.abs(e) <= 2 * s)),
        float(np.mean((np.abs(e) > 0.5) & (np.abs(e) > 3 * s))),
    )


def test_the_calibration_keeps_every_explanation_and_the_file_carries_them(calibration, tmp_path):
    heights = {m.tag_height_m for m in calibration.ensemble}
    assert len(heights) >= 5 and min(heights) < TAG_HEIGHT_M < max(heights)
    assert max(m.weight for m in calibration.ensemble) == pytest.approx(1.0)
    path = tmp_path / "cal.json"
    members = [m.__dict__ for m in calibration.ensemble]
    path.write_text(
        json.dumps({"antennas": {"1": {"slope_rad_per_hz": calibration.slope_rad_per_hz, "ensemble": members}}})
    )
    assert load_calibration(path)["1"].ensemble == calibration.ensemble


def test_a_departing_pass_of_a_tag_lower_than_the_site_says(world, calibration):
    _, base = world
    w = world[0]
    recording = world_pass(w, base, 5.0, 985, inject_velocity=True)
    rmse, within, far_off = _honesty(score(recording, range_recording(recording, calibration, True), 0.0, 40.0))
    assert rmse < 0.2 and far_off == 0.0 and within > 0.9, (rmse, within, far_off)


def test_a_stopped_tag_20_m_out_is_honest_about_the_ground_it_cannot_pin_down(world, calibration):
    _, base = world
    w = world[0]
    recording = static_recording(
        base, -20.0, 970, rf=w.rf, site=w.site, tag_height_m=w.tag_height_m, duration_s=12.0, tag_seen_from_behind=True
    )
    rmse, within, far_off = _honesty(score(recording, range_recording(recording, calibration, True), 2.0, 45.0))
    assert rmse < 0.3 and within > 0.9 and far_off == 0.0, (rmse, within, far_off)


def test_without_a_calibration_the_unknown_offset_slope_is_in_the_sigma():
    """2e-7 rad/Hz of reader and cable group delay is ~4.8 m of range. A site that does not say
    its slope is known, ranged with no calibration file: the estimate is that far off, and says so."""
    from rfidnav.services.ranging.calibration import AntennaCalibration

    base = load_profile("sim").site
    rf = RfParams(offset_slope_rad_per_hz=2e-7)
    recording = static_recording(base, 15.0, 31, rf=rf, duration_s=6.0)
    unknown = range_recording(recording, AntennaCalibration(calibrated=False), True)[-1]
    error = abs(unknown.range_m - float(recording.true_range(np.array([unknown.time_s]))[0]))
    assert error > 3.0 and error < 2 * unknown.sigma_m, (error, unknown.sigma_m)
    known = range_recording(recording, AntennaCalibration(2e-7), True)[-1]
    assert known.sigma_m < 0.5


def test_after_one_calibration_distance_a_static_range_elsewhere_owns_its_ground():
    """Training world 238 (across the road, antenna 6.7 m up, tag 1.6 m, Fresnel ground),
    calibrated from one recording at 10 m: a tag at the same range seen at another angle was
    ranged 2.3 m short by every calibration explanation alike, sigma 0.28 m, flagged ok. One
    distance says nothing of the ground elsewhere; the sigma must say so."""
    from rfidnav.benchmarks.ranging_worlds import ACROSS_STATIC_M, STATIC_DISTANCES_M, _along, draw_world

    base = load_profile("sim").site
    world = draw_world(base, 238)
    calibration = calibrate_world(world, base, (10.0,))
    assert not calibration.separable
    distance = _along(world, STATIC_DISTANCES_M, ACROSS_STATIC_M)[STATIC_DISTANCES_M.index(35.0)]
    rec = static_recording(
        base,
        distance,
        world.seed * 100 + 50 + 35,
        rf=world.rf,
        site=world.site,
        tag_height_m=world.tag_height_m,
        duration_s=12.0,
        tag_seen_from_behind=True,
    )
    scores = score(rec, range_recording(rec, calibration, True), 2.0, 45.0, world)
    _, within, far_off = _honesty(scores)
    assert far_off == 0.0 and within > 0.9


@pytest.mark.parametrize("seed", [240, 201])
def test_after_one_calibration_distance_a_pass_owns_its_ground_too(seed):
    """Training worlds calibrated from one recording at 10 m. 240 (a gantry): its 30 m/s pass was
    40 % flagged ok but far off (1.7 m RMSE) with the free-space tracker's own sigmas. 201
    (departing traffic, antenna 3.9 m up): 2.0 m long at 26-30 m with sigma 0.68 m, the bias of
    the slope fitted where the ground was strong (10 m), not of the ground where the tag is."""
    from rfidnav.benchmarks.ranging_worlds import draw_world

    base = load_profile("sim").site
    world = draw_world(base, seed)
    calibration = calibrate_world(world, base, (10.0,))
    rec = world_pass(world, base, 30.0, world.seed * 100 + 80 + 30 + 1, True)
    scores = score(rec, range_recording(rec, calibration, True), 0.0, 40.0, world, True, True)
    err, sigma, ok = (np.asarray(scores[k]) for k in ("err", "sigma", "valid"))
    e, s = err[ok], sigma[ok]
    assert e.size >= 10
    assert not np.any((np.abs(e) > 0.5) & (np.abs(e) > 3 * s))
