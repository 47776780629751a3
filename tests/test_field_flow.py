"""The README's offline flow on recordings from the second physical model (``sim.field_model``):
one static calibration recording at 10 m, then ``rfidnav range`` as a user types it."""

from __future__ import annotations

import numpy as np
import pytest

from rfidnav.benchmarks.field_flow import (
    EPC,
    SITE_TEMPLATE,
    _estimates,
    _run,
    draw_installation,
    run_installation,
    score_rows,
    summarize,
)
from rfidnav.sim.field_model import FieldReader, boresight_point, static_reads, write_reads


def _calibrated(
    tmp_path, index: int, seed: int, distances: tuple[float, ...] = (10.0,)
) -> tuple[FieldReader, tuple[str, ...]]:
    world = draw_installation(seed, index)
    reader = FieldReader(world.link, world.geometry, np.random.default_rng(seed))
    x, y, h = world.geometry.antenna_xyz
    site = tmp_path / "site.toml"
    site.write_text(SITE_TEMPLATE.format(tag_height=world.geometry.tag_height_m, s=500.0, lateral=y, height=h))
    recordings = []
    for i, distance in enumerate(distances):
        write_reads(tmp_path / f"cal{i}.csv", static_reads(reader, EPC, distance, 0.0, 10.0))
        recordings.append(str(tmp_path / f"cal{i}.csv"))
    _run(
        "calibrate",
        *recordings,
        "--distance",
        *(f"{d:g}" for d in distances),
        "--site",
        str(site),
        "--out",
        str(tmp_path / "cal.json"),
    )
    return reader, ("--site", str(site), "--calibration", str(tmp_path / "cal.json"))


def _ranged_stopped(tmp_path, reader: FieldReader, common: tuple[str, ...], distance_m: float) -> dict[str, float]:
    """8 s of a stopped tag at ``distance_m`` through ``rfidnav range``, scored after a 2 s settle."""
    write_reads(tmp_path / "static.csv", static_reads(reader, EPC, distance_m, 100.0, 8.0))
    _run("range", str(tmp_path / "static.csv"), *common, "--out", str(tmp_path / "out.csv"))

    def truth(t: float) -> tuple[float, float]:
        return distance_m, float("nan")

    return summarize([score_rows(_estimates(tmp_path / "out.csv"), truth, 100.0, 2.0, 1e9)])


def test_the_model_puts_a_boresight_tag_at_its_slant_distance():
    world = draw_installation(103, 3)
    point = boresight_point(world.geometry, 7.0)
    assert np.linalg.norm(point - np.asarray(world.geometry.antenna_xyz)) == pytest.approx(7.0)
    assert point[2] == pytest.approx(world.geometry.tag_height_m)


def test_a_stopped_tag_nearer_than_the_lanes_is_ranged_where_it_is(tmp_path):
    """Training world 103: the antenna stands 4.6 m from the near lane, and a tag on the verge 2 m
    in front of it was searched only beyond the lanes (as a moving tag would be): it was ranged
    at 30-52 m and flagged ok."""
    reader, common = _calibrated(tmp_path, 3, 103)
    row = _ranged_stopped(tmp_path, reader, common, 2.0)
    assert row["estimates"] > 300
    assert row["ok_far_off"] == 0.0
    assert row["rmse_ok"] < 0.5


@pytest.mark.parametrize("index, seed", [(0, 100), (1, 101), (9, 109)])
def test_one_calibration_distance_ranges_a_stopped_tag_there_to_centimetres(tmp_path, index, seed):
    """One recording at 10 m cannot separate the ground from the offset slope, but the free-space
    slope it gives is exact at 10 m. The posterior over the calibration's (height, ground)
    explanations, which the stopped-tag solver used instead, put a tag back at 10 m 0.21 m short
    on the issue's world (training worlds 101 and 109: 0.50 m and 0.47 m); honest, not precise."""
    reader, common = _calibrated(tmp_path, index, seed)
    row = _ranged_stopped(tmp_path, reader, common, 10.0)
    assert row["estimates"] > 300
    assert row["unflagged"] > 0.95
    assert row["rmse_ok"] < 0.06
    assert row["within_2sigma"] > 0.95


def test_a_ground_the_calibration_fitted_still_leaves_a_share_of_its_reach_in_the_sigma(tmp_path):
    """Training world 113, calibrated at 3, 5, 7 and 12 m: every explanation of the recordings
    put a tag at 8 m 0.38 m short with sigma 0.11 m (the one-parameter ground holds at the
    recorded distances, not between them). The sigma now covers it."""
    reader, common = _calibrated(tmp_path, 13, 113, (3.0, 5.0, 7.0, 12.0))
    row = _ranged_stopped(tmp_path, reader, common, 8.0)
    assert row["estimates"] > 300
    assert row["within_2sigma"] > 0.95


@pytest.mark.slow
def test_the_issue_world_through_the_whole_flow():
    """World 0 is the ranging issue's description: nothing flagged ok is far off, anywhere."""
    _, results = run_installation(0, 1000, (10.0,))
    for case, scores in results.items():
        row = summarize([scores])
        assert not row["ok_far_off"] > 0.01, case


@pytest.mark.parametrize("index, seed", [(12, 112), (2, 102)])
def test_a_lock_that_lives_on_the_outlier_floor_is_not_ok(index, seed):
    """Training worlds 112 and 102: 30 m/s passes with a 0.3-0.4 s dwell (four channels in the
    beam) kept a lobe 7-14 m long through closest approach, a third of its reads 3-10 sigma off,
    flagged ok (73 % and 91 % of the ok estimates far off)."""
    _, results = run_installation(index, seed, (10.0,), only=("moving 30 m/s",))
    row = summarize([results["moving 30 m/s"]])
    assert row["estimates"] > 50
    assert not row["ok_far_off"] > 0.01


def test_a_lobe_that_wins_mid_dwell_waits_for_the_next_channel():
    """Training world 129: a 30 m/s pass, three channels seen, the true lobe 1 log-likelihood
    unit behind one 10 m long; a single read moved it 5 units back mid-dwell, and the long lobe
    was flagged ok with sigma 0.4 m for eight estimates until the next hop (the pass's RMSE of
    ok estimates 10.3 m). Lobes metres apart are told apart by a hop, so none is ok before one."""
    _, results = run_installation(5, 129, (10.0,), only=("moving 30 m/s",))
    row = summarize([results["moving 30 m/s"]])
    assert row["estimates"] > 50
    assert not row["ok_far_off"] > 0.0 and not row["rmse_ok"] > 2.0, row
