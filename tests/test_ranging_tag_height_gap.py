"""A tag far from every height the calibration fits best. Calibrated with its tag at 0.76 m under
a 6.8 m antenna, training world 316's ground ensemble fits aliases at 1.55-1.79 m best; the
tracker took those three and the ends of the range (0.3 and 2.0 m), so no hypothesis was near
the truth, and a 5 m/s pass was ranged 0.5-0.8 m short near the antenna's foot (where the
closest-approach offset is most of the range) with sigma 0.1 m, flagged ok: 8.4 % of its
estimates. The remaining heights now fill the widest gaps the best-fitting ones leave.

The world is a drawn training world of ``benchmarks.ranging_worlds`` (never in its report set)."""

from __future__ import annotations

import numpy as np

from rfidnav.benchmarks.ranging_worlds import calibrate_world, draw_world, range_recording, score, world_pass
from rfidnav.services.common.config import load_profile


def test_a_tag_between_the_calibrations_best_heights_and_the_ends_is_ranged_honestly():
    base = load_profile("sim").site
    world = draw_world(base, 316)
    assert world.mounting == "facing_oncoming" and world.tag_height_m < 0.8
    calibration = calibrate_world(world, base)
    recording = world_pass(world, base, 5.0, 316 * 100 + 86, inject_velocity=True)
    scores = score(recording, range_recording(recording, calibration, use_velocity=True), 0.0, 40.0)
    err, sigma, ok = (np.asarray(scores[k]) for k in ("err", "sigma", "valid"))
    assert ok.sum() >= 250, "the pass should be ranged"
    far_off = ok & (np.abs(err) > 0.5) & (np.abs(err) > 3 * sigma)
    worst = float(np.abs(err[far_off]).max()) if far_off.any() else 0.0
    assert not far_off.any(), f"{far_off.sum()} estimates flagged ok and off by up to {worst:.2f} m"
