"""An antenna on a sign gantry over the lane, looking down at oncoming traffic (6.5 m up, 37 deg
down-tilt, 1.5 m off the lane centre), a Fresnel ground of permittivity 8 with 1.8 cm roughness,
and a tag 1.55 m high where the site says 1.2 m. Under so high an antenna the reflected path's
phase turns 3.6 rad per 0.1 m of tag height: with the calibration's old 0.1 m height grid the
true (height, ground) pair was missed, a wrong one fitted with confidence, and a static tag at
10 m was ranged 1.5 m short with a sigma of 0.16 m, flagged ok, for the whole recording."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rfidnav.benchmarks.ranging_worlds import World, calibrate_world, range_recording, score
from rfidnav.schemas.scenario import RfParams
from rfidnav.schemas.site import off_boresight_rad
from rfidnav.services.common.config import load_profile
from rfidnav.sim.ranging_scenarios import bench_site, static_recording

TAG_HEIGHT_M = 1.55


def test_the_beam_pattern_of_a_tilted_antenna_is_taken_in_three_dimensions():
    # straight down: a tag beneath is on boresight, one level with the antenna 90 degrees off it
    assert off_boresight_rad(180.0, 90.0, 0.0, 0.0, -5.0) == pytest.approx(0.0)
    assert off_boresight_rad(180.0, 90.0, -5.0, 0.0, 0.0) == pytest.approx(math.pi / 2)
    # 45 degrees down at oncoming traffic: a tag 5 m ahead and 5 m below is on boresight, the one
    # beneath is 45 degrees off, and one that has passed is out behind the beam
    assert off_boresight_rad(180.0, 45.0, -5.0, 0.0, -5.0) == pytest.approx(0.0, abs=1e-9)
    assert math.degrees(off_boresight_rad(180.0, 45.0, 0.0, 0.0, -5.0)) == pytest.approx(45.0)
    assert math.degrees(off_boresight_rad(180.0, 45.0, 5.0, 0.0, -5.0)) == pytest.approx(90.0)
    # no tilt given: the road-plane angle, whatever the height difference
    assert math.degrees(off_boresight_rad(180.0, None, -5.0, 5.0, -4.0)) == pytest.approx(45.0)


@pytest.fixture(scope="module")
def world() -> tuple[World, object]:
    base = load_profile("sim").site
    site = bench_site(base, in_lane=False, mounting="gantry")
    lane = site.roads[0].lane(0)
    antenna = (
        site.rsus[0]
        .antennas[0]
        .model_copy(update={"height_m": 6.5, "lateral_m": lane.center_offset_m - 1.46, "down_tilt_deg": 37.0})
    )
    site = site.model_copy(update={"rsus": [site.rsus[0].model_copy(update={"antennas": [antenna]})]})
    rf = RfParams(
        read_rate_hz=65.0,
        rssi_at_1m_dbm=-10.0,
        sensitivity_dbm=-87.0,
        channel_jitter_rad=0.03,
        offset_slope_rad_per_hz=1e-8,
        ground_permittivity=8.17,
        ground_roughness_m=0.0176,
        report_doppler=False,
    )
    return World(3, "gantry", site, TAG_HEIGHT_M, rf), base


def test_the_calibration_finds_the_tag_height_between_grid_points(world):
    calibration = calibrate_world(*world)
    best = max(calibration.ensemble, key=lambda m: m.weight)
    assert abs(best.tag_height_m - TAG_HEIGHT_M) < 0.02, best


def test_a_stopped_tag_10_m_before_a_gantry_is_not_flagged_ok_far_off(world):
    w, base = world
    calibration = calibrate_world(w, base)
    recording = static_recording(
        base, 10.0, 360, rf=w.rf, site=w.site, tag_height_m=w.tag_height_m, duration_s=12.0, tag_seen_from_behind=True
    )
    scores = score(recording, range_recording(recording, calibration, True), 2.0, 45.0)
    err, sigma, ok = (np.asarray(scores[k]) for k in ("err", "sigma", "valid"))
    assert ok.sum() > 100
    far_off = np.mean((np.abs(err[ok]) > 0.5) & (np.abs(err[ok]) > 3 * sigma[ok]))
    assert far_off == 0.0 and np.mean(np.abs(err[ok]) <= 2 * sigma[ok]) > 0.9
    assert abs(err[-1]) < 0.3
