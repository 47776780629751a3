"""The bayes scheduler live: the study's posterior (``PositionPosterior``, shared code) with the
speedometer's scale error learnt alongside, driving the lane-positioning core."""

from __future__ import annotations

import numpy as np
import pytest

from rfidnav.services.lane_positioning.schedule import DriftingPosterior, TagOutcome


def test_the_posterior_learns_a_speedometer_scale_error_and_aims_where_the_vehicle_will_be():
    """A speedometer reading 1.5 % high drifts the estimate 8 cm per 5.5 m tag gap: a posterior
    over the position alone (the study's, whose odometry is exact) aims each first attempt
    where the vehicle was; with the scale error learnt, first attempts read the tag."""
    rng = np.random.default_rng(3)
    l_success, e_max, gap, k_true, l_min = 1.8, 0.24, 5.5, 0.015, 0.6
    posterior = DriftingPosterior(4.0, 0.02, 0.04, 0.3, 0.01)
    posterior.start(l_success / 2, e_max)
    error = rng.uniform(-l_success / 2, l_success / 2)  # estimate - truth after eq. (18)
    first_hits = []
    for tag in range(80):
        posterior.travel(gap)
        error += k_true * gap
        d = rng.uniform(-e_max, e_max)
        earliest, read = -np.inf, False
        outcomes: list[TagOutcome] = []  # the tag's failures, held and weighed with its read
        for attempt in range(8):
            o = posterior.choose(l_success, e_max, earliest, 0.9, posterior.tag_likelihood(outcomes, e_max))
            success = -l_success <= d + error - o <= 0.0
            if attempt == 0 and tag >= 40:
                first_hits.append(success)
            outcomes.append(TagOutcome(o, l_success, success, 0.0))
            earliest = o + l_min
            if success:
                posterior.condition_on_tag(outcomes, e_max)
                mean = posterior.mean()
                posterior.shift(-mean)
                error -= mean
                read = True
                break
        assert read
    assert posterior.scale_mean() == pytest.approx(k_true, abs=0.004)
    assert np.mean(first_hits) >= 0.8
    lo, hi = posterior.support()
    assert lo <= -error <= hi or lo <= error <= hi  # the truth inside the support


@pytest.fixture(scope="module")
def both_schedulers():
    from rfidnav.benchmarks.lane_schedulers import compare

    return compare()


def test_bayes_reads_every_tag_with_fewer_attempts_and_a_better_position_than_the_paper_rule(both_schedulers):
    paper, bayes = both_schedulers["paper"], both_schedulers["bayes"]
    for vehicle, stats in bayes.bumper.items():
        assert stats.success is not None and stats.success > paper.bumper[vehicle].success + 0.05, vehicle
        assert stats.success >= 0.85, (vehicle, stats)
        assert stats.tags_read >= paper.bumper[vehicle].tags_read - 1, vehicle
    assert bayes.lane_within_bound == 1.0 and paper.lane_within_bound == 1.0
    assert bayes.lane_s is not None and paper.lane_s is not None
    assert bayes.lane_s.rmse < 0.7 * paper.lane_s.rmse


def test_the_outcomes_at_one_tag_are_weighed_together_with_its_survey_error():
    """A failure and then the read at one tag share the tag's survey error d: the posterior is
    P(error) * mean over d of the product of their likelihoods, as the study weighs them (brute
    force here over d). Weighed one by one, each against a d of its own (the live posterior
    before), the same two outcomes come out narrower than their evidence."""
    l_success, e_max = 1.8, 0.24
    posterior = DriftingPosterior(4.0, 0.02, 0.04, 0.3, 1e-6, 3)  # (its scale rows all but equal)
    posterior.start(1.2, 0.0)
    prior = posterior.marginal.post[0].copy()
    grid = posterior.grid
    outcomes = [TagOutcome(0.3, l_success, False, 0.0), TagOutcome(0.5, l_success, True, 0.0)]
    posterior.condition_on_tag(outcomes, e_max)

    d = np.linspace(-e_max, e_max, 2001)
    u = grid[:, None] + d[None, :]
    inside = [(u >= o.offset - l_success) & (u <= o.offset) for o in outcomes]
    p_read = 0.99  # (1 - UNEXPLAINED_MISS)
    like = ((1 - p_read * inside[0]) * (p_read * inside[1])).mean(axis=1)
    exact = prior * like / (prior * like).sum()
    got = posterior.marginal.post[0]

    def moments(p):
        mean = float(p @ grid)
        return mean, float(np.sqrt(p @ grid**2 - mean**2))

    assert moments(got)[0] == pytest.approx(moments(exact)[0], abs=0.01)
    assert moments(got)[1] == pytest.approx(moments(exact)[1], abs=0.01)
    apart = prior.copy()  # each outcome against its own survey error
    for outcome in outcomes:
        apart = apart * posterior._likelihood(outcome.offset, l_success, e_max, outcome.success)
    apart /= apart.sum()
    assert moments(apart)[1] < moments(exact)[1] - 0.005  # (0.273 m against 0.282 m)
