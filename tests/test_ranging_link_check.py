"""The calibrated link's sanity check, with the ground in it. A read is louder than the free-space
path-loss line only where the ground's reflection arrives in phase with the direct path, by up to
12 dB on the round trip. Without that term, departing passes 25-50 m past a 4 m high antenna,
where the reflection is in phase, were flagged as too loud at their true range (training world
201: most of its 30 m/s pass, 0.03 m off). With a 12 dB allowance everywhere, a departing pass
ranged 3 m long, where the beam gives -10 dB, went through flagged ok (training world 303). The
allowance is now what the estimate's own explanation (its tag height and calibrated ground)
predicts there.

After a calibration at one distance, P1 also holds that recording's unknown ground fade, so only
the quiet side is tested, with a wider margin.

The worlds are drawn training worlds of ``benchmarks.ranging_worlds`` and ``benchmarks.field_flow``
(never in their report sets)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rfidnav.benchmarks.field_flow import run_installation
from rfidnav.benchmarks.ranging_worlds import calibrate_world, draw_world, range_recording, world_pass
from rfidnav.services.common.config import load_profile
from rfidnav.services.ranging.model import MultiFreqParams
from rfidnav.services.ranging.multifreq import MultiFreqEstimator
from rfidnav.services.ranging.multipath import GroundPath
from rfidnav.services.ranging.ranger import PhaseRead


def test_the_grounds_power_gain_is_at_most_its_in_phase_sum_and_falls_deep_in_a_null():
    ground = GroundPath(antenna_height_m=4.0, tag_height_m=0.7, reflection=-0.9)
    freqs = np.linspace(902.75e6, 927.25e6, 50)
    ranges = np.linspace(2.0, 60.0, 400)
    gains = np.array([ground.power_gain_db(freqs, r) for r in ranges])
    assert gains.max() <= 40 * math.log10(1.9) + 1e-9
    assert gains.max() > 10.0, "somewhere the reflection arrives in phase"
    assert gains.min() < -20.0, "and somewhere it cancels the direct path"
    assert np.all(GroundPath(4.0, 0.7, 0.0).power_gain_db(freqs, 10.0) == 0.0)


def _pass(seed: int, speed_mps: float):
    base = load_profile("sim").site
    world = draw_world(base, seed)
    calibration = calibrate_world(world, base)
    recording = world_pass(world, base, speed_mps, seed * 100 + 80 + int(speed_mps) + 1, inject_velocity=True)
    estimates = range_recording(recording, calibration, use_velocity=True)
    truth = recording.true_range(np.array([e.time_s for e in estimates]))
    err = np.array([e.range_m for e in estimates]) - truth
    sigma = np.array([e.sigma_m for e in estimates])
    ok = np.array(["ok" in e.quality for e in estimates])
    return world, truth, err, sigma, ok


def test_a_departing_pass_where_the_ground_adds_power_is_not_flagged_for_it():
    world, truth, err, sigma, ok = _pass(201, 30.0)
    assert world.mounting == "facing_departing"
    out_there = (truth > 25.0) & (truth < 40.0)
    assert out_there.sum() >= 50
    assert ok[out_there].mean() >= 0.8, f"only {ok[out_there].mean():.0%} ok 25-40 m out"
    assert np.sqrt(np.mean(err[out_there & ok] ** 2)) < 0.15


@pytest.mark.parametrize("seed", [303])
def test_a_lock_out_of_the_beam_and_too_loud_for_it_is_not_ok(seed):
    world, truth, err, sigma, ok = _pass(seed, 5.0)
    assert world.mounting == "facing_departing"
    assert ok.sum() >= 500, "the pass should be ranged"
    far_off = ok & (np.abs(err) > 0.5) & (np.abs(err) > 3 * sigma)
    worst = float(np.abs(err[far_off]).max()) if far_off.any() else 0.0
    assert not far_off.any(), f"{far_off.sum()} estimates flagged ok and off by up to {worst:.2f} m"


def _flagged_by_the_link(params: MultiFreqParams, rssi_above_line_db: float) -> bool:
    estimator = MultiFreqEstimator(params)
    line_at_10m = params.rssi_at_1m_dbm - 40.0
    for i in range(20):
        estimator._recent.append(PhaseRead(i * 0.01, 915e6, 0.0, line_at_10m + rssi_above_line_db, None))
    return estimator._link_disagrees(10.0)


def test_after_one_calibration_distance_only_a_tag_far_too_quiet_is_flagged_by_its_link():
    four = MultiFreqParams(rssi_at_1m_dbm=-10.0, calibration_distances_m=(3.0, 5.0, 7.0, 12.0))
    one = MultiFreqParams(rssi_at_1m_dbm=-10.0, ground_separable=False, calibration_distances_m=(10.0, 10.0))
    assert one.one_calibration_distance and not four.one_calibration_distance
    assert _flagged_by_the_link(four, +20.0) and not _flagged_by_the_link(one, +20.0)
    assert _flagged_by_the_link(four, -20.0) and not _flagged_by_the_link(one, -20.0)
    assert _flagged_by_the_link(one, -30.0)
    assert not _flagged_by_the_link(four, 0.0) and not _flagged_by_the_link(one, 0.0)


def test_the_readme_flow_with_one_calibration_distance_keeps_a_good_pass_ok():
    """Second physical model, training installation 103 (an antenna 1.4 m up over a wet road),
    calibrated at 10 m as the README's one-distance flow: its 5 m/s pass, as the live service
    ranges it, was 73 % flagged by the link check alone (its P1 was calibrated in a fade) while
    within 0.16 m RMSE."""
    _, results = run_installation(3, 103, (10.0,), ("moving 5 m/s",), 0.0, causal=True)
    scored = results["moving 5 m/s"]
    err, sigma, ok = (np.array(scored[key]) for key in ("err", "sigma", "ok"))
    assert ok.size > 500
    assert ok.mean() >= 0.9, f"only {ok.mean():.0%} ok"
    assert np.sqrt(np.mean(err[ok] ** 2)) < 0.2
    assert not (ok & (np.abs(err) > 0.5) & (np.abs(err) > 3 * sigma)).any()
