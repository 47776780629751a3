"""RFID-ANS: the design calculator reproduces the supplement; the study runs and compares schedulers."""

import math
import subprocess
import sys

import numpy as np
import pytest

from rfidnav.schemas.site import FEET
from rfidnav.services.lane_positioning.design import (
    DesignInputs,
    bounds,
    check,
    parse_length,
    parse_speed,
    read_area,
    search,
)
from rfidnav.sim.ans_study import SCHEDULERS, StudyConfig, run_point, tag_layout, write_outputs
from tests.conftest import REPO


def test_section_4_bounds():
    b = bounds(DesignInputs())
    assert b.w_min_m / FEET == pytest.approx(6.9, abs=1e-6)
    assert b.w_max_m / FEET == pytest.approx(12.0, abs=1e-6)
    assert b.l_min_m / FEET == pytest.approx(0.046, abs=5e-4)
    assert b.l_max_m / FEET == pytest.approx(8.8, abs=1e-6)
    assert (b.diagonal_max_m / FEET) ** 2 == pytest.approx(144.0)


def test_section_5_read_area():
    length, width = read_area(1.23 * FEET, math.radians(141.3), math.radians(6.7))
    assert length / FEET == pytest.approx(8.0, abs=0.05)
    assert width / FEET == pytest.approx(7.0, abs=0.05)
    assert bounds(DesignInputs()).tag_spacing_min_m(width, length) / FEET == pytest.approx(10.7, abs=0.1)
    assert all(check(bounds(DesignInputs()), length, width).values())
    with pytest.raises(ValueError):
        read_area(1.0, math.radians(141.3), math.radians(30))


def test_search_maximizes_read_length_within_every_bound():
    b = bounds(DesignInputs())
    design = search(b)
    assert design is not None and all(check(b, design.read_length_m, design.read_width_m).values())
    assert design.read_length_m > read_area(1.23 * FEET, math.radians(141.3), math.radians(6.7))[0]
    assert design.read_length_m > 0.95 * b.l_max_m  # the binding bound is L_Vmin


def test_units_parse():
    assert parse_length("12ft") == pytest.approx(3.6576) and parse_length("3.66m") == 3.66
    assert parse_speed("75mph") == pytest.approx(33.528) and parse_speed("36km/h") == pytest.approx(10.0)


def test_layout_is_five_miles_of_alternating_spacing():
    positions = tag_layout(StudyConfig())
    gaps = np.diff(positions)
    assert len(positions) == 1000 and set(np.round(gaps)) == {18.0, 36.0}
    assert (positions[-1] - positions[0]) / 5280 == pytest.approx(5.1, abs=0.1)


def test_the_papers_rule_as_the_supplement_states_it_and_the_two_attempt_reading():
    """The rule from the supplement's words reads > 97 % of tags with ~80 % of attempts at 10 %
    deployment error and >= 90 % of tags at 70 mph with 60 %; the two-attempt reading is pinned
    by arithmetic at 64.3 % of attempts and falls behind as the error grows."""
    cfg = StudyConfig(tags=400, runs=20)
    rule = run_point(cfg, 70, 0.1, "paper", np.random.default_rng(3))
    two = run_point(cfg, 70, 0.1, "two-attempt", np.random.default_rng(3))
    assert rule.tags_read > 0.99 and 0.78 < rule.attempts_successful < 0.9
    assert two.attempts_successful == pytest.approx(0.643, abs=0.01)
    wide = run_point(cfg, 70, 0.6, "paper", np.random.default_rng(3))
    wide_two = run_point(cfg, 70, 0.6, "two-attempt", np.random.default_rng(3))
    assert wide.tags_read >= 0.90 > wide_two.tags_read
    assert rule.position_error_mean_ft < 2.0 < rule.position_error_max_ft  # "< 2 ft" holds for the mean only


def test_study_point_and_the_better_scheduler():
    cfg = StudyConfig(tags=300, runs=20)
    paper = run_point(cfg, 70, 0.1, "paper", np.random.default_rng(1))
    ours = run_point(cfg, 70, 0.1, "interval", np.random.default_rng(1))
    assert paper.tags_read > 0.97 and 0.5 < paper.attempts_successful < 0.9
    assert ours.tags_read >= 0.99 and ours.attempts_successful >= 0.9
    assert ours.position_error_mean_ft < paper.position_error_mean_ft
    bayes = run_point(cfg, 70, 0.1, "bayes", np.random.default_rng(1))
    assert bayes.tags_read >= 0.99 and bayes.attempts_successful >= 0.9
    assert bayes.steady_error_p95_ft < 0.3 < paper.steady_error_p95_ft
    assert paper.lane_correct == ours.lane_correct == bayes.lane_correct == 1.0  # eq. 11: only own-lane tags
    worse = run_point(cfg, 70, 0.6, "paper", np.random.default_rng(1))
    assert worse.tags_read < paper.tags_read  # deployment error costs reads (Fig. 8)
    again = run_point(cfg, 70, 0.1, "paper", np.random.default_rng(1))
    assert again == paper
    assert paper.lane_changes == 0 and paper.lane_estimate_correct == 1.0


def test_lane_changes_cost_reads_while_straddling_but_every_read_names_the_right_lane():
    cfg = StudyConfig(tags=300, runs=20, lane_changes_per_mile=3.0)
    single = run_point(StudyConfig(tags=300, runs=20), 70, 0.1, "bayes", np.random.default_rng(2))
    changing = run_point(cfg, 70, 0.1, "bayes", np.random.default_rng(2))
    assert changing.lane_changes > 1.0
    assert changing.lane_correct == 1.0  # W_read / 2 < W_lane / 2: a read is always of the nearer lane
    # between crossing the line and the first read in the new lane, the last read's lane is wrong
    assert 0.9 < changing.lane_estimate_correct < 1.0
    assert changing.lane_estimate_correct < changing.lane_estimate_correct_steered
    assert changing.tags_read < single.tags_read  # nothing is in reach while the reader straddles
    assert changing.steady_error_p95_ft < 0.3  # misses during a known manoeuvre do not move the posterior


def test_outputs_include_both_figures(tmp_path):
    cfg = StudyConfig(tags=60, runs=3)
    results = [
        run_point(cfg, limit, 0.1, s, np.random.default_rng(0))
        for limit in (50, 60, 70, 80, 90, 100)
        for s in SCHEDULERS
    ]
    results += [
        run_point(cfg, 70, e, s, np.random.default_rng(0)) for e in (0.1, 0.2, 0.3, 0.4, 0.5, 0.6) for s in SCHEDULERS
    ]
    paths = write_outputs(results, tmp_path, 0.1, cfg.runs)
    names = {p.name for p in paths}
    assert f"{cfg.runs} runs each" in (tmp_path / "ans_study.md").read_text()
    assert {"fig7_speed_limit.png", "fig8_deployment_error.png", "ans_study.md", "ans_study.csv"} <= names
    assert {"fig7_speed_limit.svg", "fig8_deployment_error.svg"} <= names
    assert "<svg" in (tmp_path / "fig8_deployment_error.svg").read_text()[:500]
    assert (tmp_path / "fig7_speed_limit.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_design_cli_prints_the_example():
    out = subprocess.run(
        [sys.executable, "-m", "rfidnav", "design"], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout
    assert "6.900" in out and "8.800" in out and "0.046" in out and "144.0" in out


def test_bayes_is_ahead_of_the_papers_rule_at_the_largest_deployment_error():
    """At 60 % deployment error (Fig. 8's last point) the bayes scheduler read 95 % of the tags
    with 45 % of its attempts, behind the paper's rule on attempts: each attempt at a tag counted
    that tag's survey error afresh, and past its candidate grid it tried again from the grid's
    rear, behind the vehicle. It now conditions on a tag's attempts together."""
    cfg = StudyConfig(tags=300, runs=20)
    paper = run_point(cfg, 70, 0.6, "paper", np.random.default_rng(5))
    bayes = run_point(cfg, 70, 0.6, "bayes", np.random.default_rng(5))
    assert bayes.tags_read >= 0.99 > paper.tags_read
    assert bayes.attempts_successful > paper.attempts_successful + 0.1
    assert bayes.position_error_mean_ft < paper.position_error_mean_ft


def test_a_tags_attempts_condition_the_position_together():
    """The attempts at one tag share its survey error d: the posterior after them is the prior
    times the mean over d of their joint likelihood (checked against a direct sum over d), not
    the product of their likelihoods each against a fresh d; and the tag's next attempt is
    chosen where its earlier attempts have not already looked."""
    from rfidnav.services.lane_positioning.schedule import UNEXPLAINED_MISS, PositionPosterior

    def fresh() -> PositionPosterior:
        return PositionPosterior(1, 6.0, 0.02, 3.0, 0.05, 10.0)

    rows, l_success, e_max = np.array([0]), np.array([1.0]), 1.5
    together, apart = fresh(), fresh()
    outcomes = np.ones((1, together.grid.size))
    for o in (-0.5, 0.5):
        attempt = np.array([o])
        outcomes *= together.tag_outcomes(attempt, l_success, e_max, np.array([False]))
        apart.post *= apart.likelihood(attempt, l_success, e_max, np.array([False]))  # against fresh d's
        apart.post /= apart.post.sum()
    together.condition_on_tag(rows, outcomes, e_max)
    grid = together.grid
    d = np.linspace(-e_max, e_max, 3001)
    u = grid[:, None] + d[None, :]
    missed = [1.0 - (1.0 - UNEXPLAINED_MISS) * ((u >= o - 1.0) & (u <= o)) for o in (-0.5, 0.5)]
    direct = (np.abs(grid) <= 3.0) * np.mean(missed[0] * missed[1], axis=1)
    direct /= direct.sum()
    assert np.abs(together.post[0] - direct).max() < 0.02 * direct.max()
    assert np.abs(apart.post[0] - direct).max() > 0.05 * direct.max()
    # after one miss at this tag the next attempt looks elsewhere than the missed window
    searched = fresh()
    first = searched.choose(rows, l_success, e_max, np.array([-np.inf]))
    missed_once = searched.tag_outcomes(first, l_success, e_max, np.array([False]))
    again = searched.choose(rows, l_success, e_max, np.array([-np.inf]), tag_likelihood=missed_once)
    assert again[0] > first[0] + 0.2, (first, again)
    assert searched.choose(rows, l_success, e_max, np.array([-np.inf]))[0] == first[0]
    # past the candidates there is nothing behind the vehicle to try
    assert together.choose(rows, l_success, e_max, np.array([7.0]))[0] == 7.0
