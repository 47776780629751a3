"""Phase only (no injected speed, the reader's Doppler present) before an antenna facing
departing traffic: the first reads come a few metres past the antenna's foot, where the radial
speed turns fastest. Two things made the bank lose every hypothesis near the truth within 0.2 s
and lock on the other lane 3-4 m off, flagged ok for the rest of the pass:

- the acquisition's radial speed (the mean over its first ~0.1 s of reads) was turned into road
  speed at the first read's place, 6 m/s slow in the true lane, and held there to 0.15 m/s;
- a cap of 4,000 hypotheses cut the spawn (12,000: two lanes, five tag heights, both sides, four
  speed candidates) by scores that a few reads in differ only by noise.

The worlds are drawn training worlds of ``benchmarks.ranging_worlds`` (never in its report set)."""

from __future__ import annotations

import numpy as np
import pytest

from rfidnav.benchmarks.ranging_worlds import calibrate_world, draw_world, range_recording, score, world_pass
from rfidnav.services.common.config import load_profile


@pytest.mark.parametrize("seed", [350, 352])
def test_a_phase_only_departing_pass_is_tracked_in_its_own_lane(seed):
    base = load_profile("sim").site
    world = draw_world(base, seed)
    assert world.mounting == "facing_departing" and world.rf.report_doppler
    calibration = calibrate_world(world, base)
    recording = world_pass(world, base, 30.0, seed * 100 + 110, inject_velocity=False)
    estimates = range_recording(recording, calibration, use_velocity=False)
    scores = score(recording, estimates, 0.0, 40.0)
    err, sigma, ok = (np.asarray(scores[k]) for k in ("err", "sigma", "valid"))
    assert ok.sum() >= 30, "the pass should be ranged, not only flagged"
    assert not np.any((np.abs(err[ok]) > 0.5) & (np.abs(err[ok]) > 3 * sigma[ok]))
    assert float(np.sqrt(np.mean(err[ok] ** 2))) < 0.2
    true_lane = recording.truth[0].lane
    assert {e.lane for e in estimates if "ok" in e.quality} == {true_lane}
