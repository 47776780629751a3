"""Phase only with no Doppler column either ("blind": neither the vehicle's speed nor the
reader's Doppler): speed is free, and the range comes from how the phases bend along the pass.
Such an estimate used to be never ok; it is now judged by the tracker's own tests, with a
stricter fit test and a least speed (``TrackerParams.fit_outliers_blind``,
``blind_min_speed_mps``). Drawn training worlds of both physical models (never in a report
set)."""

from __future__ import annotations

import numpy as np

from rfidnav.benchmarks.field_flow import run_installation
from rfidnav.benchmarks.ranging_worlds import calibrate_world, draw_world, range_recording, score, world_pass
from rfidnav.services.common.config import load_profile


def test_a_blind_pass_is_ranged_and_ok_where_its_fit_holds():
    base = load_profile("sim").site
    world = draw_world(base, 208)
    assert not world.rf.report_doppler
    calibration = calibrate_world(world, base)
    recording = world_pass(world, base, 30.0, 208 * 100 + 110, inject_velocity=False)
    scores = score(recording, range_recording(recording, calibration, use_velocity=False), 0.0, 40.0)
    err, sigma, ok = (np.asarray(scores[k]) for k in ("err", "sigma", "valid"))
    assert ok.sum() >= 30, f"only {ok.sum()} of {ok.size} estimates ok"
    assert float(np.sqrt(np.mean(err[ok] ** 2))) < 0.3
    assert not np.any(ok & (np.abs(err) > 0.5) & (np.abs(err) > 3 * sigma))


def test_a_blind_lock_whose_reads_stray_is_not_ok():
    """Field world 113 (antenna 1.3 m up, a 30 deg tilted tag): locked at 31.3 m/s for 30, it
    ranged the tag 0.5-0.8 m long at 8 m with sigma 0.2 m while 3 of its last 20 reads missed
    the prediction by more than 3 sigma, which the moving-tag limit of 3 let through."""
    _, results = run_installation(13, 113, (3.0, 5.0, 7.0, 12.0), only=("phase only 30 m/s",))
    scores = results["phase only 30 m/s"]
    err, sigma, ok = (np.asarray(scores[k]) for k in ("err", "sigma", "ok"))
    assert ok.any(), "the pass should have some estimates ok"
    far_off = ok & (np.abs(err) > 0.5) & (np.abs(err) > 3 * sigma)
    assert not far_off.any(), f"{far_off.sum()} ok estimates off by up to {np.abs(err[far_off]).max():.2f} m"


def test_a_stopped_tag_the_stillness_test_missed_is_not_ok_as_a_crawling_one():
    """Field world 143 at 25 m: the stillness detector let the tag go to the tracker, which
    locked it blind at 0.2-0.4 m/s and 52.9 m, sigma 0.35 m. Blind, a tag that hardly moves
    shows the tracker nothing of its range."""
    _, results = run_installation(19, 143, (3.0, 5.0, 7.0, 12.0), only=("static 25 m",))
    scores = results["static 25 m"]
    err, sigma, ok = (np.asarray(scores[k]) for k in ("err", "sigma", "ok"))
    far_off = ok & (np.abs(err) > 0.5) & (np.abs(err) > 3 * sigma)
    assert not far_off.any(), f"{far_off.sum()} ok estimates off by up to {np.abs(err[far_off]).max():.1f} m"
