"""Phase only (no injected speed, the reader's Doppler present) under a steep sign gantry (6.7 m
and higher, tilted down 42 deg or more). Two ways the bank was sure of a wrong answer, flagged ok:

- world 2276: beneath the antenna, where the fitted ground is wrongest, the best lane flipped
  from one the bank held with p = 1 - 1e-11 to the other with p = 0.997 within 0.13 s, and the
  range went 1.7 m long with a sigma of 0.27 m. A confident lane that reverses is a jump: the
  bank's lane posterior was overconfident before or is now;
- world 2113 (61 reads/s): after a long ambiguous spell the bank settled mid-dwell 11.7 m long
  and was ok two reads later; the next channel hop threw the lock out. Without an injected
  speed a range error trades against speed and phase offset almost freely within one dwell, so
  a lock is ok only once a hop has tested it.

The worlds are drawn training worlds of ``benchmarks.ranging_worlds`` (never in its report set)."""

from __future__ import annotations

import numpy as np
import pytest

from rfidnav.benchmarks.ranging_worlds import calibrate_world, draw_world, range_recording, score, world_pass
from rfidnav.services.common.config import load_profile


@pytest.mark.parametrize("seed", [2113, 2276])
def test_a_phase_only_gantry_pass_is_never_ok_and_far_off(seed):
    base = load_profile("sim").site
    world = draw_world(base, seed)
    antenna = world.site.rsus[0].antennas[0]
    assert world.mounting == "gantry" and antenna.height_m >= 6.7 and antenna.down_tilt_deg >= 42
    calibration = calibrate_world(world, base)
    recording = world_pass(world, base, 30.0, seed * 100 + 110, inject_velocity=False)
    scores = score(recording, range_recording(recording, calibration, use_velocity=False), 0.0, 40.0)
    err, sigma, ok = (np.asarray(scores[k]) for k in ("err", "sigma", "valid"))
    assert len(err) >= 50, "the pass should be ranged"
    far_off = ok & (np.abs(err) > 0.5) & (np.abs(err) > 3 * sigma)
    assert not far_off.any(), (
        f"{far_off.sum()} estimates flagged ok and off by up to {np.abs(err[far_off]).max():.1f} m"
    )
