"""The phase-only bank's speeds: from the first dwell of reads, before any velocity report.

Within a few metres of closest approach the radial speed turns through the dwell itself (a
departing tag 1.5 m past a 5.8 m offset at 27 m/s: from 7 to 16 m/s in 0.1 s), so a shared
periodogram that assumes it constant finds only aliases there, and no hypothesis at the true
place started with the true speed (world 2018 of the fresh report set: the bank settled in the
far lane 1.8 m off). Each near place therefore searches its own exact track; far away, where
the two agree, the shared periodogram's peaks serve (they cost one evaluation per place)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rfidnav.services.ranging import tracker_kernels as kernels
from rfidnav.services.ranging.model import K
from rfidnav.services.ranging.tracker import (
    ACQUISITION_PEAKS,
    ACQUISITION_RADIAL_STEP_MPS,
    ACQUISITION_SEPARATION_MPS,
    PhaseTracker,
)

F_HZ = 915.25e6
PHASE_SIGMA_RAD = 0.1


def dwell(u0: float, d: float, speed: float, sign: float, rng: np.random.Generator, reads: int = 6):
    """A dwell of reads on one channel: random times over ~0.1 s, doubled phases of the exact
    track (unknown offset included) with noise."""
    times = np.concatenate([[0.0], np.sort(rng.uniform(0.0, 0.105, reads - 1))])
    r = np.hypot(u0 + sign * speed * times, d)
    offset = rng.uniform(0.0, 2 * math.pi)
    psis = (offset - K * F_HZ * r + rng.normal(0.0, 2 * PHASE_SIGMA_RAD, reads)) % (2 * math.pi)
    weights = np.full(reads, 1.0 / (2 * PHASE_SIGMA_RAD) ** 2)
    return times, psis, weights


def speeds_at(u0, d, sign, times, psis, weights, shared, chirp_limit_rad):
    out = np.zeros((1, ACQUISITION_PEAKS))
    kernels.acquisition_speeds(
        np.array([u0]), np.array([d]), sign, times, psis, weights, float(K * F_HZ), np.zeros(times.size), 0.0,
        float(np.average(times, weights=weights)), 45.0, ACQUISITION_RADIAL_STEP_MPS, ACQUISITION_SEPARATION_MPS,
        shared, chirp_limit_rad, out,
    )  # fmt: skip
    return out[0]


def shared_peaks(tracker: PhaseTracker, times, psis, weights):
    return tracker._shared_radial_peaks(times, psis, weights, F_HZ, np.zeros(times.size), 0.0)


def test_a_dwell_at_closest_approach_coheres_at_the_true_speed_along_its_own_track():
    d, u0, speed = 5.78, 1.46, 27.0
    tracker = PhaseTracker((d, 9.4), approaching=False, range_limits=(3.0, 60.0))
    shared_missed = 0
    for seed in range(8):
        times, psis, weights = dwell(u0, d, speed, 1.0, np.random.default_rng(seed))
        shared = shared_peaks(tracker, times, psis, weights)
        exact = speeds_at(u0, d, 1.0, times, psis, weights, shared, chirp_limit_rad=1.0)
        assert abs(exact[0] - speed) < 0.5, (seed, exact)
        # the same place fed the shared peaks (a chirp limit no place exceeds): the old spawn
        through_shared = speeds_at(u0, d, 1.0, times, psis, weights, shared, chirp_limit_rad=1e9)
        shared_missed += bool(np.all(np.abs(through_shared - speed) > 2.0))
    assert shared_missed >= 6, "the constant-radial-speed periodogram should miss this speed"


@pytest.mark.parametrize("u0, sign", [(30.0, -1.0), (25.0, 1.0)])  # approaching: u falls to 0
def test_far_away_the_shared_peaks_give_the_speed_the_exact_search_would(u0, sign):
    d, speed = 3.67, 30.0
    tracker = PhaseTracker((d, 7.33), approaching=sign < 0, range_limits=(3.0, 60.0))
    for seed in range(4):
        times, psis, weights = dwell(u0, d, speed, sign, np.random.default_rng(100 + seed), reads=8)
        shared = shared_peaks(tracker, times, psis, weights)
        cheap = speeds_at(u0, d, sign, times, psis, weights, shared, chirp_limit_rad=1.0)
        exact = speeds_at(u0, d, sign, times, psis, weights, shared, chirp_limit_rad=0.0)
        assert abs(cheap[0] - exact[0]) < 0.2 and abs(exact[0] - speed) < 0.5, (seed, cheap, exact)
        # the peaks are distinct speeds, not the main lobe's flank
        radial = np.sort(exact * abs(u0) / math.hypot(u0, d))
        assert np.all(np.diff(radial) > ACQUISITION_SEPARATION_MPS - ACQUISITION_RADIAL_STEP_MPS)
