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


def _calibrated(tmp_path, index: int, seed: int) -> tuple[FieldReader, tuple[str, ...]]:
    world = draw_installation(seed, index)
    reader = FieldReader(world.link, world.geometry, np.random.default_rng(seed))
    x, y, h = world.geometry.antenna_xyz
    site = tmp_path / "site.toml"
    site.write_text(SITE_TEMPLATE.format(tag_height=world.geometry.tag_height_m, s=500.0, lateral=y, height=h))
    write_reads(tmp_path / "cal.csv", static_reads(reader, EPC, 10.0, 0.0, 10.0))
    _run(
        "calibrate",
        str(tmp_path / "cal.csv"),
        "--distance",
        "10",
        "--site",
        str(site),
        "--out",
        str(tmp_path / "cal.json"),
    )
    return reader, ("--site", str(site), "--calibration", str(tmp_path / "cal.json"))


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
    write_reads(tmp_path / "static.csv", static_reads(reader, EPC, 2.0, 100.0, 8.0))
    _run("range", str(tmp_path / "static.csv"), *common, "--out", str(tmp_path / "out.csv"))
    scores = score_rows(_estimates(tmp_path / "out.csv"), lambda t: (2.0, float("nan")), 100.0, 2.0, 1e9)
    row = summarize([scores])
    assert row["estimates"] > 300
    assert row["ok_far_off"] == 0.0
    assert row["rmse_ok"] < 0.5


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
