"""The live lane-positioning core's rules for what happens between reads, driven in a closed loop
by a small road: a vehicle whose speed is known exactly, and a bumper reader that runs every
planned attempt on time and reads a map tag that stands in the success strip when the attempt
starts (``success_strip``: the read area less the travel an attempt needs). The road's tags stand
exactly at their surveyed stations, so every miss is the scheduler's."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest

from rfidnav.schemas.messages import ReadAttempt, ReadCommand, VehicleOdometry
from rfidnav.schemas.site import road_tag_map
from rfidnav.services.lane_positioning.core import LanePositioningCore, success_strip
from rfidnav.services.lane_positioning.schedule import DriftingPosterior

STEP_S = 0.05  # the odometry's 20 Hz
VEHICLE = "veh1"


@dataclass
class SmallRoad:
    """One vehicle on the demo site's road 101, its reader and the core under test."""

    site: object
    speed_at: Callable[[float], float]
    start_s_m: float
    lane_at: Callable[[float], int | None] = lambda s: 0  # None: the reader is between the lanes
    speedometer_scale: float = 1.0  # what the odometry reports, per unit of true speed
    core: LanePositioningCore = field(init=False)
    s_m: float = field(init=False)
    time_s: float = 0.0
    planned: list[float] = field(default_factory=list)
    target: str | None = None
    search_period_s: float | None = None
    next_search_s: float | None = None
    attempts: list[ReadAttempt] = field(default_factory=list)
    passed: set[str] = field(default_factory=set)
    # each attempt's report reaches the core this long after the attempt ends (live: tens of ms,
    # so a speed report can come between an attempt's end and its outcome)
    report_delay_s: float = 0.0
    in_flight: list[tuple[float, ReadAttempt]] = field(default_factory=list)
    commands: list[ReadCommand] = field(default_factory=list)
    commands_awaiting_outcome: int = 0  # plans a speed report changed while an outcome was on its way
    target_reads: int = 0  # reports of an attempt that read its target
    target_reads_planned_on: int = 0  # of those, reports on which the next tag's plan was sent

    def __post_init__(self) -> None:
        self.core = LanePositioningCore(site=self.site, vehicles={VEHICLE})
        self.s_m = self.start_s_m
        self.tags = [(t.s_m, t.lane, t.epc) for t in road_tag_map(self.site) if t.road_id == 101]
        self.rear, self.front, _ = self.site.bumper_reader.read_area
        self.attempt_s = self.site.bumper_reader.attempt_time_s

    def _tags_in_strip(self, speed: float) -> list[str]:
        lane = self.lane_at(self.s_m)
        if lane is None:
            return []
        l_success, _ = success_strip(self.site, speed)
        lo, hi = self.s_m + self.front - l_success, self.s_m + self.front
        return [epc for s, tag_lane, epc in self.tags if tag_lane == lane and lo <= s <= hi]

    def _command(self, command: ReadCommand) -> None:
        self.planned = sorted(t for t in command.attempt_times_s if t > self.time_s)
        self.target = command.target_epc
        period = command.attempt_period_s if command.reading and not command.attempt_times_s else None
        if period != self.search_period_s:
            self.next_search_s = self.time_s + period if period else None
        self.search_period_s = period

    def run(self, until_s: float) -> None:
        while self.time_s < until_s:
            for arrival, attempt in [(t, a) for t, a in self.in_flight if t <= self.time_s]:
                self.in_flight.remove((arrival, attempt))
                self._feed("read_attempt", attempt)
            due = [t for t in self.planned if t <= self.time_s + STEP_S]
            search = self.next_search_s is not None and self.next_search_s <= self.time_s + STEP_S
            speed = self.speed_at(self.time_s)
            for start in due:  # the reader's own timer starts each at its time
                self.planned.remove(start)
                self._advance_to(start)
                read = self._tags_in_strip(speed)
                self._report(ReadAttempt(
                    vehicle_id=VEHICLE, reader_id="bumper", time_s=start, duration_s=self.attempt_s,
                    epcs=read, planned=True, target_epc=self.target,
                ))  # fmt: skip
                if self.target in read:
                    self.planned = []  # a plan ends once its target is read
            if search and not due:
                assert self.next_search_s is not None and self.search_period_s is not None
                start = self.next_search_s
                self.next_search_s = start + self.search_period_s  # (before the report re-plans)
                self._advance_to(start)
                self._report(ReadAttempt(
                    vehicle_id=VEHICLE, reader_id="bumper", time_s=start, duration_s=self.attempt_s,
                    epcs=self._tags_in_strip(speed), planned=False,
                ))  # fmt: skip
            self._advance_to(self.time_s + STEP_S)
            self._feed(
                "odometry",
                VehicleOdometry(
                    vehicle_id=VEHICLE,
                    time_s=self.time_s,
                    speed_mps=speed * self.speedometer_scale,
                    speed_sigma_mps=0.05,
                ),
            )

    def _advance_to(self, time_s: float) -> None:
        if time_s <= self.time_s:
            return
        before = self.s_m
        self.s_m += self.speed_at(self.time_s) * (time_s - self.time_s)
        lane = self.lane_at(self.s_m)
        if any(attempt.epcs for attempt in self.attempts):  # (from the first read on: the vehicle knows where it is)
            self.passed |= {epc for s, tag_lane, epc in self.tags if tag_lane == lane and before < s <= self.s_m}
        self.time_s = time_s

    def _report(self, attempt: ReadAttempt) -> None:
        self.attempts.append(attempt)
        if self.report_delay_s > 0:
            self.in_flight.append((attempt.time_s + attempt.duration_s + self.report_delay_s, attempt))
        else:
            self._feed("read_attempt", attempt)

    def _feed(self, topic: str, message) -> None:
        outputs = self.core.handle(topic, {"vehicle": VEHICLE}, message)
        if topic == "read_attempt" and message.target_epc in message.epcs:
            self.target_reads += 1
            self.target_reads_planned_on += any(isinstance(o.message, ReadCommand) for o in outputs)
        for output in outputs:
            if isinstance(output.message, ReadCommand):
                if topic == "odometry" and any(a.planned for _, a in self.in_flight):
                    self.commands_awaiting_outcome += 1
                self.commands.append(output.message)
                self._command(output.message)

    def read(self) -> set[str]:
        return {epc for attempt in self.attempts for epc in attempt.epcs}


def test_a_vehicle_that_stops_reads_its_next_tag_when_it_moves_off(site):
    """Stopping drops the plan (reading stops), and the target is planned again on moving off:
    judged missed instead, the demo's queueing vehicle skipped its next tag and counted two
    misses in a row that were not."""

    def speed(t: float) -> float:  # 20 m/s, braking to a stop at 7 s, 3 s stopped, off again
        return float(np.interp(t, [0, 2, 7, 10, 15, 30], [20, 20, 0, 0, 10, 10]))

    road = SmallRoad(site, speed, start_s_m=300.0)
    road.run(22.0)
    assert road.passed and road.passed <= road.read(), sorted(road.passed - road.read())
    assert road.core.tags_missed == 0
    planned = [a for a in road.attempts if a.planned]
    assert sum(bool(a.epcs) for a in planned) >= 0.8 * len(planned)


def test_a_lane_change_out_of_the_readers_reach_resumes_the_posterior(site):
    """Between the lanes the reader reads nothing for 45 m, tags are missed and the posterior is
    given up. The first read in the new lane resumes it (its estimate was right all along: the
    read is likely under it), with what it learnt of the speedometer, instead of restarting from
    eq. (18). (Its support may come out a little wider than a fresh fix's: the scale rows' walk
    over the gap keeps neighbouring rows open, 1.33 m against 1.29 m without the walk, with an
    error of 0.12 m against 0.23 m.)"""
    speed_mps = 20.0
    lane_change = (600.0, 645.0)

    def lane(s: float) -> int | None:
        return 0 if s < lane_change[0] else None if s < lane_change[1] else 1

    road = SmallRoad(site, lambda t: speed_mps, start_s_m=400.0, lane_at=lane)
    road.run(15.0)
    core = road.core
    assert core.fallbacks == 1 and core.resumes == 1
    state = core._state[VEHICLE]
    l_success, _ = success_strip(site, speed_mps)
    assert state.posterior is not None and state.lane == 1
    assert state.bound_m <= l_success / 2 + site.road_tags[0].deployment_error_max_m + 0.15
    assert abs(state.s_m - road.s_m) <= state.bound_m
    assert road.passed <= road.read()


def test_dead_reckonings_white_error_widens_the_posterior_by_its_variance():
    """Each speed report's own noise, held until the next, moves the error by noise x hold: the
    posterior's variance grows by exactly that, however it is split into steps."""
    posterior = DriftingPosterior(4.0, 0.02, 0.04, 0.3, 0.02)
    posterior.start(0.5, 0.0)
    grid = posterior.grid

    def variance() -> float:
        p = posterior.marginal.post[0]
        mean = p @ grid
        return float(p @ grid**2 - mean**2)

    before = variance()
    for _ in range(400):  # 20 s of 20 Hz reports at 0.1 m/s white: 400 * (0.1 * 0.05)^2 = 0.01 m^2
        posterior.diffuse((0.1 * 0.05) ** 2)
    assert variance() - before == pytest.approx(0.01, rel=0.05)
    lo, hi = posterior.support()
    assert hi - lo > 1.0 + 2 * 3 * 0.1  # the box of +-0.5 m, now with tails of the 0.1 m walk


def test_a_speedometer_off_by_more_than_the_prior_moves_the_scale_rows_and_is_learnt(site):
    """A speedometer 9 % slow, beyond the posterior's rows (+-6 %, the prior's 3 sigma): the
    outcomes pile the rows' mass against the edge, the rows move out, and the scale error is
    learnt; from then on the tags are read as for a speedometer inside the prior. (With rows
    that stop at -6 % the vehicle's estimate falls 3 % of the distance behind between tags.)"""
    road = SmallRoad(site, lambda t: 20.0, start_s_m=300.0, speedometer_scale=0.91)
    road.run(12.0)
    first_half = len(road.attempts)
    road.run(24.0)
    state = road.core._state[VEHICLE]
    learnt = state.kept_posterior
    assert learnt is not None and learnt.scale_shifts >= 1
    assert learnt.scale_mean() == pytest.approx(1.0 - 1.0 / 0.91, abs=0.01)  # true distance per reported metre, less 1
    later = [a for a in road.attempts[first_half:] if a.planned]
    # (inside the prior every later planned attempt reads; here the learnt scale still swings
    # about the truth, the kept failures of a missed tag moving it 1 % at a time: 18 of 22)
    assert sum(bool(a.epcs) for a in later) >= 0.8 * len(later)
    assert road.core.diagnostics()["speedometers_beyond_prior"] == 1
    assert abs(state.s_m - road.s_m) <= state.bound_m


@pytest.mark.parametrize("report_delay_s", [0.04, 0.1])
def test_a_plan_waits_for_the_outcome_of_an_attempt_it_started(site, report_delay_s):
    """The reader's report of an attempt comes tens of milliseconds after its end, and speed
    reports come meanwhile. Planned again on one of those, the plan saw a posterior that had not
    learnt the outcome: it took the attempt to be still to come and planned one "at once", which
    replaced the retry the reader held at D' and reached it late (the demo's veh2 lost three tags
    in a row so). The plan now holds until the outcome is in, and no attempt is planned sooner
    than the command's lead after the latest message. (A report 0.1 s late comes after the
    plan's retry was due: the read of its target ends the wait, as the reader ran no retry.)"""
    from rfidnav.services.lane_positioning.core import COMMAND_LEAD_S

    road = SmallRoad(site, lambda t: 20.0, start_s_m=300.0, speedometer_scale=1.012, report_delay_s=report_delay_s)
    road.run(30.0)
    assert road.commands_awaiting_outcome == 0
    assert road.target_reads > 50 and road.target_reads_planned_on == road.target_reads
    planned = [c for c in road.commands if c.attempt_times_s]
    assert len(planned) > 50
    assert all(min(c.attempt_times_s) >= c.time_s + COMMAND_LEAD_S - 1e-9 for c in planned)
    assert road.passed and road.passed <= road.read(), sorted(road.passed - road.read())
    made = [a for a in road.attempts if a.planned]
    assert sum(bool(a.epcs) for a in made) >= 0.9 * len(made)


def test_a_speedometer_between_the_posteriors_scale_rows_stays_inside_the_posterior(site):
    """The scale rows are 0.25 % apart. A speedometer between two, sure of one row, drifted that
    row's error by the difference past every strip the reads cut, every read a success, until
    the truth sat in the posterior's outermost 2 % at 37 % of the outcomes (a speedometer 1.37 %
    fast, 50 s). The rows' random walk keeps mass in the neighbouring rows for the outcomes to
    weigh: 11 %."""
    road = SmallRoad(site, lambda t: 20.0, start_s_m=300.0, speedometer_scale=1.0137)
    core = road.core
    learn = core._learn_read
    tails: list[bool] = []

    def watched(state, *read):
        learn(state, *read)
        if state.posterior is not None:
            error = state.s_m - road.s_m  # (the attempt's report comes at its start: one time)
            cdf = float(state.posterior.marginal.post[0][state.posterior.grid <= error].sum())
            tails.append(cdf < 0.02 or cdf > 0.98)

    core._learn_read = watched
    road.run(50.0)
    assert len(tails) > 100
    assert sum(tails) <= 0.2 * len(tails)
    assert road.passed <= road.read()


def test_the_scale_rows_walk_by_their_variance_and_keep_their_mass():
    """The walk's variance over the rows grows by SCALE_WALK_PER_M per metre driven."""
    from rfidnav.services.lane_positioning.schedule import SCALE_WALK_PER_M

    posterior = DriftingPosterior(4.0, 0.02, 0.04, 0.3, 0.02, 49)
    posterior.start(0.5, 0.0)
    middle = posterior.scales.size // 2
    posterior.joint[:] = 0.0
    posterior.joint[middle] = posterior.marginal.post[0]  # sure of the middle row
    posterior.joint /= posterior.joint.sum()
    for _ in range(200):  # 2 km in 10 m steps, the position drift left out
        posterior._walk_scales(10.0)
    rows = posterior.joint.sum(axis=1)
    k = posterior.scales - posterior.scales[middle]
    assert rows.sum() == pytest.approx(1.0)
    assert float(rows @ k**2) == pytest.approx(SCALE_WALK_PER_M * 2000.0, rel=0.1)
