"""A stopped tag whose posterior under the calibration's grounds has two modes. Near the antenna
each explanation's range profile has side lobes about a metre off, and explanations a few
hundredths apart in Gamma put the tag far apart, so the posterior over the window is two- or
three-moded; its mean fell between the modes, where no explanation puts the tag. The range is now
the mean of the main mode, and the sigma still spans every mode.

The world is a drawn training world of ``benchmarks.ranging_worlds`` (never in its report set)."""

from __future__ import annotations

import numpy as np

from rfidnav.benchmarks.ranging_worlds import (
    ACROSS_STATIC_M,
    STATIC_DISTANCES_M,
    _along,
    calibrate_world,
    draw_world,
    range_recording,
    score,
    world_static_recording,
)
from rfidnav.services.common.config import load_profile
from rfidnav.services.ranging.static_solver import main_mode_mean


def test_the_range_is_the_main_modes_mean_not_a_point_between_modes():
    ranges = np.arange(0.0, 10.0, 0.01)
    posterior = 0.7 * np.exp(-0.5 * ((ranges - 6.0) / 0.05) ** 2) + 0.3 * np.exp(-0.5 * ((ranges - 4.8) / 0.05) ** 2)
    posterior /= posterior.sum()
    assert abs(float(posterior @ ranges) - 5.64) < 0.01  # the mean: where neither mode is
    assert abs(main_mode_mean(posterior, ranges) - 6.0) < 0.01
    assert abs(main_mode_mean(posterior, ranges, floor=0.0) - 5.64) < 0.01  # floor 0: the whole mean
    flat_topped = np.where(np.abs(ranges - 3.0) < 0.5, 1.0, 0.0) + 1e-6
    assert abs(main_mode_mean(flat_topped, ranges) - 3.0) < 0.01


def test_a_tag_near_a_departing_antennas_foot_is_ranged_in_its_main_mode():
    base = load_profile("sim").site
    world = draw_world(base, 223)  # departing traffic, 5.1 m up, the tag at 1.56 m (the site says 1.2)
    assert world.mounting == "facing_departing"
    calibration = calibrate_world(world, base)
    nominal = STATIC_DISTANCES_M[0]
    recording = world_static_recording(world, base, nominal, _along(world, STATIC_DISTANCES_M, ACROSS_STATIC_M)[0])
    scores = score(recording, range_recording(recording, calibration, True), 2.0, 45.0)
    err, sigma, ok = (np.asarray(scores[k]) for k in ("err", "sigma", "valid"))
    assert ok.mean() > 0.95
    rmse = float(np.sqrt(np.mean(err[ok] ** 2)))
    assert rmse < 0.1, f"RMSE {rmse:.3f} m (0.64 m with the whole posterior's mean)"
    assert np.mean(np.abs(err[ok]) <= 2 * sigma[ok]) > 0.95
