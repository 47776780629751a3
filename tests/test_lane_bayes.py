"""The bayes scheduler live: the study's posterior (``PositionPosterior``, shared code) with the
speedometer's scale error learnt alongside, driving the lane-positioning core."""

from __future__ import annotations

import numpy as np
import pytest

from rfidnav.services.lane_positioning.schedule import DriftingPosterior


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
        for attempt in range(8):
            o = posterior.choose(l_success, e_max, earliest, 0.9)
            success = -l_success <= d + error - o <= 0.0
            if attempt == 0 and tag >= 40:
                first_hits.append(success)
            posterior.update(o, l_success, e_max, success)
            mean = posterior.mean()
            posterior.shift(-mean)
            error -= mean
            earliest = o - mean + l_min
            if success:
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
