"""Lane positioning on the vehicle: RFID-ANS (supplement sections 2.3, 2.4 and 3).

Geometry of the bumper reader (eq. 1 split into its two terms): the read area spans
[rear, front] along the road relative to the antenna's foot point. An attempt needs contact for
T_min/delta, i.e. the vehicle travels L'_min = V * S_data / (R_tag * delta) (eq. 17) while the tag
stays inside, so an attempt that succeeds started with the tag in the strip
[rear + L'_min, front] of length L_success = L_read - L'_min. The supplement's main text that
defines L_success is not available; this is the reading consistent with its statement that the
error is bounded by L_success / 2. Eq. (18) then places the vehicle at the strip's centre:

    s_vehicle(t_attempt) = P_tag - (front - L_success / 2),   |error| <= L_success / 2

Between tags the position is dead-reckoned from odometry with a growing bound. Until its first
read the vehicle searches, an attempt every D' = 0.9 * L_success of travel (section 5); once it
knows where it is, it plans the attempts for the next tag of the map with the paper's rule
(``schedule.paper_offsets``, shared with the study: from the rear of +-(bound + E), D' apart, until
the tag is read or its window has passed) and sends their start times. Reading stops when the
vehicle is stopped (2.3), and a tag of another lane marks a lane change.

The bumper reader's gateway reports every attempt it ran (``ReadAttempt``): those reports, not
the plan, are what the attempt counts say; without them only the planned attempts that fell due
are counted.

**The "bayes" scheduler** (the default; ``scheduler = "paper"`` selects the rule above) is the
study's (``schedule.PositionPosterior``, the same code): once the vehicle has placed itself with
eq. (18) and its reader reports attempts, it keeps a grid posterior over its along-road error,
which the attempts' outcomes update (a read: the tag was in the success strip; a failure: it
was not), and which dead reckoning drifts by each hypothesis of the speedometer's scale error
(``schedule.DriftingPosterior``, whose rows also walk), and each speed report's own white noise
widens it. As in the study, the outcomes at one tag share its survey error: a failure is held,
the next attempt at the tag planned with it (``tag_likelihood``), and all of them weighed at
once when the tag is read (``condition_on_tag``). The estimate is the posterior's mean, its
bound the posterior's support; each plan's first attempt is the earliest that reads the tag with
99 % probability (``LIVE_PROBE_SUCCESS``; the study's 90 % and 70 %), retries D' apart cover the
rest of the support, and each outcome re-plans the rest (not before it is in:
``OUTCOME_WAIT_S``). A tag missed entirely has its failures dropped (the reader was more likely
out of reach, as in a lane change); after ``MISSES_BEFORE_FALLBACK`` in a row the posterior is
given up for the paper's rule, kept, and resumed by the next read if it finds that read likely.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel

from rfidnav.schemas.messages import FusedTrack, LanePosition, ReadAttempt, ReadCommand, TagRead, VehicleOdometry
from rfidnav.schemas.road_tag import RoadTagError, decode_epc
from rfidnav.schemas.site import Site, road_tag_map
from rfidnav.services.common.core import CoreBase, Output
from rfidnav.services.common.speed_report import speed_white_var
from rfidnav.services.lane_positioning.schedule import (
    DriftingPosterior,
    TagOutcome,
    attempt_positions,
    paper_offsets,
)

STOPPED_SPEED_MPS = 0.2
# 1-sigma speedometer scale error the posterior is blurred by, and the scale error a bound
# without the posterior grows by (3 sigma). Wheel speed is off by the tyres' wear, pressure and
# load, a few per cent; at 1 % (the simulator's own sigma) and 2 %, a vehicle whose speedometer
# read 2.6 % low left its bound (94 % of positions within it, seed 3) and lost its tags for 15 s.
# The posterior's rows span 3 sigma, the prior normal over them. A speedometer off by more is
# outside them until the outcomes move them out (``schedule.DriftingPosterior._follow_scale``,
# ``_move_towards``): before that, -7.7 % and -9.2 % (``lane_schedulers --speedometer-sigma
# 0.03``) kept their rows at the edge and their positions left their bound. Rows over +-10 % with
# 1-2 % of the prior uniform over them kept those inside too, but the 1 % worlds' worst vehicle
# fell to 64-73 % of attempts (pulling away from a stop, it learnt a scale error it did not have);
# rows that move only on evidence leave the 1 % worlds as they were, to the digit.
ODOMETRY_SCALE_SIGMA = 0.02
DEAD_RECKONING_SCALE_ERROR = 3 * ODOMETRY_SCALE_SIGMA
ODOMETRY_SCALE_CELLS = 49  # the posterior's scale-error rows over +-3 sigma (0.25 % apart)
PUBLISH_INTERVAL_S = 0.1
PERIOD_CHANGE_TO_REPUBLISH = 0.1  # a search's attempt period (D' / speed) that moved 10 % is re-sent
LANE_CHANGE_MEMORY_S = 5.0
MAX_PLANNED_ATTEMPTS = 32
REPLAN_SHIFT_S = 0.002  # a plan whose attempt times moved less than this is not sent again
PLAN_FREEZE_S = 0.03  # a plan whose next attempt starts within this is held as it is
# A planned attempt that has started is awaited for its outcome this long after its end before
# the plan is made again without it (the reader's report is tens of milliseconds on its way).
OUTCOME_WAIT_S = 0.15
# No attempt is planned sooner than this after the latest message's time: the command has the
# bus, the gateway and the reader's DELETE/ADD/ENABLE round trips ahead of it, and the message
# that prompted it was itself late (in process an attempt's report comes 10-15 ms after its
# end). Planned "at once", a retry was past when it reached the reader: dropped, or run late.
COMMAND_LEAD_S = 0.02
# An attempt's start is known to the reader's clock, synchronised with the vehicle's to a few
# milliseconds (the simulator's own air interface starts attempts on its 5 ms step): the bound
# adds that much travel. Without it the posterior's support, honest otherwise, was 5 mm short
# once in 1,690 positions after 60 s of reads had narrowed it to 0.15 m.
ATTEMPT_TIMING_TOLERANCE_S = 0.005
MISSES_BEFORE_FALLBACK = 3  # map tags missed in a row before the bayes scheduler gives way
RESUME_EVIDENCE = 0.05  # the least predicted probability of the read that resumes a posterior given up
# The bayes posterior (metres): wide enough for eq. (18)'s first fix with an unmapped tag's 1.9 m,
# fine enough for a 2 cm position; beyond LOST_HALF_WIDTH_M of support it is dropped (paper rule
# until the next read).
POSTERIOR_HALF_WIDTH_M = 4.0
POSTERIOR_CELL_M = 0.02
CANDIDATE_STEP_M = 0.04
WIDE_POSTERIOR_M = 0.3
# The first attempt at a tag is the earliest with this predicted success, wide posterior or
# narrow. The study's 90 % (70 % while wide) costs live attempts: the posterior stays wider, and
# it is overconfident (a tag's deployment error is counted afresh in each attempt at it). With
# attempts started exactly when planned, as the reader does, over 16 worlds (seeds 1-8 to choose,
# 11-18 to report): 95 % gave a worst vehicle of 59 / 50 % and a mean of 83.9 / 84.6 % of
# attempts; 99 % gave 85.0 / 85.0 % and 89.4 / 88.6 % (99.5 %: no better).
LIVE_PROBE_SUCCESS = 0.99
LOST_HALF_WIDTH_M = 3.5
ODOMETER_HISTORY = 64  # (time, odometer) samples: where the vehicle was when an attempt started
SPEED_TREND_REPORTS = 10  # speed reports the trend (the acceleration) is fitted to: 0.5 s at 20 Hz


def success_strip(site: Site, speed_mps: float) -> tuple[float, float]:
    """(L_success, centre of the success strip relative to the antenna foot point)."""
    rear, front, _ = site.bumper_reader.read_area
    l_read = front - rear
    l_min = abs(speed_mps) * site.bumper_reader.attempt_time_s  # eq. 17
    l_success = max(l_read - l_min, 0.0)
    return l_success, front - l_success / 2


@dataclass
class _VehicleState:
    time_s: float | None = None
    speed_mps: float = 0.0
    s_m: float | None = None
    bound_m: float = math.inf
    road_id: int | None = None
    lane: int | None = None
    direction: int = 0
    last_tag_epc: str | None = None
    last_tag_time_s: float = -math.inf
    lane_change_time_s: float = -math.inf
    last_publish_s: float = -math.inf
    reading: bool | None = None
    period_s: float = 0.0
    plan_target: str | None = None
    plan_times: list[float] = field(default_factory=list)
    passed_target: str | None = None  # the last target whose window passed unread: never planned again
    plan_counted_s: float = -math.inf  # planned attempts up to this time are counted as made
    # bayes
    reports_attempts: bool = False  # its reader reports attempts: their outcomes can be learnt from
    posterior: DriftingPosterior | None = None
    kept_posterior: DriftingPosterior | None = None  # what it learnt of its scale error, kept across fixes
    # the odometer when the posterior was given up: the kept posterior is still the error of the
    # dead-reckoned estimate then, and the next read may resume it (``_resume``)
    given_up_at_odometer_m: float | None = None
    # (target, [(odometer at the attempt's start, its L_success)]): the failures at the target,
    # held until the tag is read (then weighed with the read at once: they share its survey
    # error) or missed (then dropped: a tag missed entirely says less than its failures claim,
    # as in a lane change with the reader out of reach)
    held_failures: tuple[str, list[tuple[float, float]]] | None = None
    # (target, odometer at its start) of the last failed attempt: the next at that tag comes at
    # most D' of road after it, where the paper's spacing guarantees the strips overlap
    last_failure: tuple[str, float] | None = None
    misses_in_a_row: int = 0
    # the failures at missed tags, undone: (the rows, what they did to each row's weight), kept
    # if the next read is of the same lane (``_judge_undone``)
    undone_failures: tuple[np.ndarray, np.ndarray] | None = None
    odometer_m: float = 0.0
    odometer: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=ODOMETER_HISTORY))
    attempt_busy_until_s: float = -math.inf  # the last reported attempt's end
    speed_white_var: float = 0.0  # the last speed report's white variance (m/s)^2
    speed_reports: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=SPEED_TREND_REPORTS))


@dataclass
class LanePositioningCore(CoreBase):
    site: Site
    vehicles: set[str] = field(default_factory=set)
    # Off by default: an RSU track is only worth combining when its covariance is honest, which
    # the thesis-method ranging does not guarantee on moving vehicles.
    combine_rsu_tracks: bool = False
    scheduler: str = "bayes"  # or "paper"
    speed_latency_s: float = 0.05  # how old a report's speed is when it arrives (see _current_speed)
    positions_from_tags: int = 0
    planned_attempts_made: int = 0
    plans_sent: int = 0
    tags_missed: int = 0
    attempts_reported: int = 0  # attempts the bumper reader says it ran
    attempts_read: int = 0  # of those, attempts that read a tag
    planned_attempts_reported: int = 0
    planned_attempts_read: int = 0
    fallbacks: int = 0  # the bayes posterior given up for the paper's rule until the next read
    resumes: int = 0  # of those, posteriors resumed by the next read (``_resume``)
    _state: dict[str, _VehicleState] = field(default_factory=dict, init=False)
    _tags: dict[str, tuple[int, int, float]] = field(default_factory=dict, init=False)
    _lane_tags: dict[tuple[int, int], list[tuple[float, str]]] = field(default_factory=dict, init=False)
    _survey_error_m: float = field(default=0.0, init=False)

    def __post_init__(self) -> None:
        if self.scheduler not in ("bayes", "paper"):
            raise ValueError(f"scheduler {self.scheduler!r}: 'bayes' or 'paper'")
        self._tags = {t.epc: (t.road_id, t.lane, t.s_m) for t in road_tag_map(self.site)}
        for epc, (road, lane, s_m) in self._tags.items():
            self._lane_tags.setdefault((road, lane), []).append((s_m, epc))
        for tags in self._lane_tags.values():
            tags.sort()
        self._survey_error_m = max((lay.deployment_error_max_m for lay in self.site.road_tags), default=0.0)

    def handle(self, topic: str, fields: dict[str, str], message: BaseModel) -> list[Output]:
        vehicle = fields.get("vehicle") or getattr(message, "vehicle_id", None)
        if isinstance(message, FusedTrack):
            return self._on_track(message)
        if vehicle not in self.vehicles:
            return self.reject("unknown_vehicle", str(vehicle))
        state = self._state.setdefault(vehicle, _VehicleState())
        if isinstance(message, VehicleOdometry):
            return self._on_odometry(vehicle, state, message)
        if isinstance(message, TagRead):
            return self._on_road_tag(vehicle, state, message)
        if isinstance(message, ReadAttempt):
            return self._on_attempt(vehicle, state, message)
        return self.reject("unexpected_topic", topic)

    def _advance(self, state: _VehicleState, time_s: float) -> None:
        if state.time_s is not None and time_s > state.time_s:
            travelled = state.speed_mps * (time_s - state.time_s)
            state.odometer_m += abs(travelled)
            if state.s_m is not None:
                state.s_m += travelled * self._lane_direction(state)
                if state.posterior is not None:
                    self._drift(state, abs(travelled))
                else:
                    state.bound_m += abs(travelled) * self._dead_reckoning_rate(state)
        if state.time_s is None or time_s > state.time_s:
            state.time_s = time_s
            state.odometer.append((time_s, state.odometer_m))

    # -- bayes ---------------------------------------------------------------------------------
    def _bayes(self, state: _VehicleState) -> bool:
        return self.scheduler == "bayes" and state.reports_attempts and state.posterior is not None

    @staticmethod
    def _dead_reckoning_rate(state: _VehicleState) -> float:
        """How fast a bound without the posterior grows per metre: the prior's 3 sigma, or the
        scale errors the kept posterior still holds open where they reach further (its rows
        moved out for a speedometer off by more than the prior allows: at -9 % a bound grown at
        6 % per metre left 0.6 % of that vehicle's positions outside it)."""
        kept = state.kept_posterior
        if kept is None:
            return DEAD_RECKONING_SCALE_ERROR
        return max(DEAD_RECKONING_SCALE_ERROR, kept.scale_reach())

    def _drift(self, state: _VehicleState, travelled_m: float) -> None:
        """Dead reckoning: each scale-error hypothesis drifts the position error its own way."""
        assert state.posterior is not None
        state.posterior.travel(travelled_m)
        self._bound_from_posterior(state)

    def _bound_from_posterior(self, state: _VehicleState) -> None:
        assert state.posterior is not None
        lo, hi = state.posterior.support()
        state.bound_m = max(-lo, hi) + abs(state.speed_mps) * ATTEMPT_TIMING_TOLERANCE_S
        if state.bound_m > LOST_HALF_WIDTH_M:
            self._give_up_posterior(state)  # no longer a posterior the grid can hold: the paper rule until a read

    def _give_up_posterior(self, state: _VehicleState) -> None:
        state.posterior, state.given_up_at_odometer_m = None, state.odometer_m

    def _odometer_at(self, state: _VehicleState, time_s: float) -> float:
        if not state.odometer:
            return state.odometer_m
        times = [t for t, _ in state.odometer]
        if time_s >= times[-1]:
            return float(state.odometer_m + abs(state.speed_mps) * (time_s - times[-1]))
        return float(np.interp(time_s, times, [o for _, o in state.odometer]))

    def _offset_of(self, state: _VehicleState, time_s: float, s_tag: float, direction: int) -> float:
        """The attempt offset (the study's o) of an attempt that started at ``time_s`` at the map
        tag ``s_tag``, relative to the estimate now: the expected tag was then ``front - o`` ahead."""
        return self._offset_at_odometer(state, self._odometer_at(state, time_s), s_tag, direction)

    def _offset_at_odometer(self, state: _VehicleState, odometer_m: float, s_tag: float, direction: int) -> float:
        """``_offset_of`` for an attempt that started when the odometer read ``odometer_m``."""
        assert state.s_m is not None
        _, front, _ = self.site.bumper_reader.read_area
        xi_then = state.s_m * direction - (state.odometer_m - odometer_m)
        return xi_then - s_tag * direction + front

    def _held_outcomes(self, state: _VehicleState, epc: str, s_tag: float, direction: int) -> list[TagOutcome]:
        """The failures held at ``epc``, as outcomes against the estimate now."""
        held = state.held_failures
        if held is None or held[0] != epc:
            return []
        return [
            TagOutcome(self._offset_at_odometer(state, odometer, s_tag, direction), l_success, False,
                       state.odometer_m - odometer)
            for odometer, l_success in held[1]
        ]  # fmt: skip

    def _learn_read(self, state: _VehicleState, epc: str, offset: float, s_tag: float, e_max: float) -> None:
        """A read of ``epc`` at ``offset`` into the posterior, with the failures held at that tag
        (``DriftingPosterior.condition_on_tag``); the estimate moves to the new mean."""
        assert state.posterior is not None and state.s_m is not None
        l_success, _ = success_strip(self.site, state.speed_mps)
        outcomes = self._held_outcomes(state, epc, s_tag, self._lane_direction(state))
        state.posterior.condition_on_tag([*outcomes, TagOutcome(offset, l_success, True, 0.0)], e_max)
        mean = state.posterior.mean()
        state.s_m -= mean * self._lane_direction(state)
        state.posterior.shift(-mean)
        state.misses_in_a_row, state.held_failures = 0, None
        self._bound_from_posterior(state)

    def _missed(self, state: _VehicleState, epc: str) -> None:
        """A target's window passed unread: its failures are dropped (they more likely mean the
        reader was out of reach than that the vehicle was elsewhere), what they said of the scale
        rows kept for the next read to judge, and the next tag gets one attempt until a read says
        the reader is back in reach."""
        state.misses_in_a_row += 1
        if state.posterior is not None and state.s_m is not None and epc in self._tags:
            outcomes = self._held_outcomes(state, epc, self._tags[epc][2], self._lane_direction(state))
            if outcomes:
                self._keep_undone(state, state.posterior.row_evidence(outcomes, self._survey_error_m))
        state.held_failures = None
        if state.misses_in_a_row >= MISSES_BEFORE_FALLBACK and state.posterior is not None:
            # tags in a row unread: the posterior may be wrong, not the reader out of reach;
            # the paper's rule, over a read area either side, until a read places the vehicle
            # (which may resume the posterior kept here, if it finds that read likely)
            rear, front, _ = self.site.bumper_reader.read_area
            self._give_up_posterior(state)
            state.bound_m = max(state.bound_m, front - rear)
            self.fallbacks += 1

    @staticmethod
    def _keep_undone(state: _VehicleState, factors: np.ndarray) -> None:
        """What the failures just dropped say of each scale row (its weight after them over
        before), held for the next read, with those of earlier missed tags while the rows stay."""
        assert state.posterior is not None
        if factors.max() <= 0:
            return
        held = state.undone_failures
        if held is not None and np.array_equal(held[0], state.posterior.scales):
            factors = factors * held[1]
        state.undone_failures = (state.posterior.scales.copy(), factors / factors.max())

    @staticmethod
    def _judge_undone(state: _VehicleState, posterior: DriftingPosterior | None, same_lane: bool) -> None:
        """The next read after missed tags says why they were missed. In another lane: the
        reader was out of reach (a lane change), and the failures said nothing of the vehicle.
        In the same lane: the reader was in reach and the vehicle elsewhere than the posterior
        put it, so what the failures said of the scale rows holds. (Undone either way, a
        speedometer 4 % off that had stopped learnt its scale too slowly to read a third of
        its tags; kept either way, a lane change's failures taught a scale error and the
        resumed bound came out wider than a fresh eq. (18) fix.)"""
        held, state.undone_failures = state.undone_failures, None
        if held is None or posterior is None or not same_lane:
            return
        posterior.weigh_rows(*held)

    def _resume(self, state: _VehicleState, road_id: int, s_tag: float, direction: int, time_s: float) -> bool:
        """After the posterior was given up (tags missed in a row), a mapped tag is read: the kept
        posterior, drifted by what was driven since, is resumed if it finds this read likely
        (``RESUME_EVIDENCE``). A lane change (the reader out of reach between the lanes) leaves it
        right, and resumed it keeps its narrow estimate; a speedometer off by more than the
        posterior expected leaves it wrong by the drift, and this read, set against it, is what
        teaches the scale error (restarted from eq. 18 instead, a vehicle whose speedometer read
        5 % low learnt 1 % and lost its tags every fifth tag)."""
        kept, given_up = state.kept_posterior, state.given_up_at_odometer_m
        state.given_up_at_odometer_m = None
        if (
            state.posterior is not None
            or kept is None
            or given_up is None
            or state.s_m is None
            or state.road_id != road_id
            or self._lane_direction(state) != direction
        ):
            return False
        kept.travel(state.odometer_m - given_up)
        l_success, _ = success_strip(self.site, state.speed_mps)
        offset = self._offset_of(state, time_s, s_tag, direction)
        if kept.evidence(offset, l_success, self._survey_error_m, True) < RESUME_EVIDENCE:
            # restarted from eq. (18), but the scale errors whose drift explains this read gain
            kept.weigh_scales(offset, l_success, self._survey_error_m, True)
            return False
        state.posterior = kept
        self.resumes += 1
        return True

    def _start_posterior(self, state: _VehicleState, l_success: float, e_max: float) -> None:
        """After eq. (18)'s fix: the error is the strip's (uniform +-L_success/2) plus the tag's
        survey error (uniform +-E)."""
        posterior = state.kept_posterior or DriftingPosterior(
            POSTERIOR_HALF_WIDTH_M,
            POSTERIOR_CELL_M,
            CANDIDATE_STEP_M,
            WIDE_POSTERIOR_M,
            ODOMETRY_SCALE_SIGMA,
            ODOMETRY_SCALE_CELLS,
        )
        posterior.start(l_success / 2, e_max)
        state.posterior, state.kept_posterior = posterior, posterior
        self._bound_from_posterior(state)

    def _on_attempt(self, vehicle: str, state: _VehicleState, attempt: ReadAttempt) -> list[Output]:
        self.attempts_reported += 1
        self.attempts_read += bool(attempt.epcs)
        self.planned_attempts_reported += attempt.planned
        self.planned_attempts_read += attempt.planned and bool(attempt.epcs)
        if self.scheduler != "bayes":
            return []
        state.reports_attempts = True
        state.attempt_busy_until_s = max(state.attempt_busy_until_s, attempt.time_s + attempt.duration_s)
        road_tags = [e for e in attempt.epcs if e in self._tags]
        if road_tags:
            return self._tag_fix(vehicle, state, road_tags[0], attempt.time_s, attempt)
        if state.posterior is None or state.s_m is None or attempt.target_epc not in self._tags:
            return []
        if attempt.duration_s + 1e-3 < self.site.bumper_reader.attempt_time_s:
            return []  # ended early (its plan replaced): a failure that says nothing of the position
        self._advance(state, attempt.time_s)
        if state.posterior is None:
            return self._schedule(vehicle, state)  # dead reckoning to the attempt left it wider than the grid
        if state.held_failures is None or state.held_failures[0] != attempt.target_epc:
            state.held_failures = (attempt.target_epc, [])
        odometer_then = self._odometer_at(state, attempt.time_s)
        l_success, _ = success_strip(self.site, state.speed_mps)
        state.held_failures[1].append((odometer_then, l_success))
        state.last_failure = (attempt.target_epc, odometer_then)
        return self._schedule(vehicle, state)

    def _current_speed(self, state: _VehicleState, reported: float) -> float:
        """The speed over the interval to the next report. A report's speed is ``speed_latency_s``
        old when it arrives and is held until the next one, half a spacing on average: while the
        vehicle accelerates, dead reckoning on the bare report falls behind. Carried forward at
        the trend of the last reports (fitted, as one report's noise would swamp it). Seed 11's
        vehicle pulling away learnt a speedometer error of 2.8 % for a true 1.2 % without it."""
        if reported <= 0.0 or len(state.speed_reports) < SPEED_TREND_REPORTS // 2:
            return reported
        times = np.fromiter((t for t, _ in state.speed_reports), float)
        speeds = np.fromiter((v for _, v in state.speed_reports), float)
        if times[-1] - times[0] <= 0:
            return reported
        trend = float(np.polyfit(times - times[-1], speeds, 1)[0])
        lag = self.speed_latency_s + float(np.median(np.diff(times))) / 2
        return max(reported + trend * lag, 0.0)

    def _lane_direction(self, state: _VehicleState) -> int:
        if state.road_id is None or state.lane is None:
            return 1
        return self.site.road(state.road_id).lane(state.lane).direction

    def _on_odometry(self, vehicle: str, state: _VehicleState, odo: VehicleOdometry) -> list[Output]:
        if state.time_s is not None and odo.time_s < state.time_s:
            return self.reject("out_of_order", f"odometry {vehicle} t={odo.time_s}")
        self._advance(state, odo.time_s)
        # the last report's white noise, held until this one: into the posterior, or into the one
        # given up while it waits for the read that may resume it
        waiting = state.kept_posterior if state.given_up_at_odometer_m is not None else None
        posterior = state.posterior or waiting
        if state.speed_reports and posterior is not None:
            held_s = odo.time_s - state.speed_reports[-1][0]
            posterior.diffuse(state.speed_white_var * held_s**2)
        state.speed_white_var = speed_white_var(odo.speed_mps, odo.speed_sigma_mps, ODOMETRY_SCALE_SIGMA)
        state.speed_reports.append((odo.time_s, odo.speed_mps))
        state.speed_mps = self._current_speed(state, odo.speed_mps)
        outputs = self._schedule(vehicle, state)
        if state.s_m is not None and odo.time_s - state.last_publish_s >= PUBLISH_INTERVAL_S:
            outputs.append(self._position(vehicle, state, "dead_reckoning"))
        return outputs

    def _schedule(self, vehicle: str, state: _VehicleState) -> list[Output]:
        reading = abs(state.speed_mps) > STOPPED_SPEED_MPS
        l_success, _ = success_strip(self.site, state.speed_mps)
        spacing = 0.9 * l_success if reading else 0.0  # D' = 0.9 * L_success
        period = spacing / abs(state.speed_mps) if reading else 0.0
        now = state.time_s or 0.0
        attempt_s = self.site.bumper_reader.attempt_time_s
        self._count_due(state, now)
        if reading and self._bayes(state) and self._awaiting_outcome(state, now, period):
            # Planned again before the outcome is in, the plan saw a posterior that had not
            # learnt it: it took the attempt still to be made and planned one "at once",
            # which replaced the retry the reader held at D' and started tens of ms late, the
            # tag by then behind the strip (the demo's veh2 lost three tags in a row that way).
            return []
        target, times = self._plan(state, l_success) if reading else (None, [])
        # a target whose window passed unread is missed; one dropped because the vehicle stopped is
        # not (it is planned again on moving off: judged missed, a queue's vehicle skipped its
        # next tag and counted two misses in a row that were not, in the demo's every run)
        if (
            reading
            and state.plan_target is not None
            and target != state.plan_target
            and state.plan_target != state.last_tag_epc
        ):
            self.tags_missed += 1  # its window passed without a read
            state.passed_target = state.plan_target
            self._missed(state, state.plan_target)
            target, times = self._plan(state, l_success)  # with what the miss says
        if target is not None and target == state.plan_target and not times:
            return []  # its last attempt is under way: the plan holds until that attempt ends
        if target == state.plan_target and any(now - attempt_s <= t <= now + PLAN_FREEZE_S for t in state.plan_times):
            # an attempt under way or about to start is not re-planned: the reader's ROSpec would
            # be replaced as it runs and the attempt cut short (measured: 1 attempt in 12 live)
            return []
        moved = len(times) != len(state.plan_times) or any(
            abs(a - b) > REPLAN_SHIFT_S for a, b in zip(times, state.plan_times)
        )
        changed = (
            state.reading != reading
            or (
                not times
                and reading
                and abs(period - state.period_s) > PERIOD_CHANGE_TO_REPUBLISH * max(state.period_s, 1e-6)
            )
            or target != state.plan_target
            or moved
        )
        if not changed:
            return []
        state.reading, state.period_s = reading, period
        state.plan_target, state.plan_times = target, times
        self.plans_sent += bool(times)
        return [
            Output(
                "read_command",
                {"vehicle": vehicle},
                ReadCommand(
                    vehicle_id=vehicle,
                    time_s=now,
                    reading=reading,
                    attempt_spacing_m=spacing,
                    attempt_times_s=times,
                    target_epc=target,
                    attempt_period_s=period if reading and period > 0 else None,
                    attempt_duration_s=self.site.bumper_reader.attempt_time_s,
                ),
            )
        ]

    def _awaiting_outcome(self, state: _VehicleState, now: float, period_s: float) -> bool:
        """Whether a planned attempt has started whose report has not come (for up to
        ``OUTCOME_WAIT_S`` after its end). A reader that kept its running plan starts an attempt
        up to a tenth of the spacing off the latest plan's time (``AttemptPlan.continues``)."""
        if state.plan_target is not None and state.plan_target == state.last_tag_epc:
            return False  # its target is read: the reader runs none of the plan's other attempts
        attempt_s = self.site.bumper_reader.attempt_time_s
        slack = 0.1 * period_s + 0.002
        return any(
            t <= now <= t + attempt_s + OUTCOME_WAIT_S and state.attempt_busy_until_s < t + attempt_s - slack
            for t in state.plan_times
        )

    def _count_due(self, state: _VehicleState, now: float) -> None:
        """Planned attempts whose start has come are made (the reader runs each when due)."""
        due = [t for t in state.plan_times if state.plan_counted_s < t <= now]
        self.planned_attempts_made += len(due)
        state.plan_counted_s = max(state.plan_counted_s, now)

    def _plan(self, state: _VehicleState, l_success: float) -> tuple[str | None, list[float]]:
        """The next map tag ahead in the vehicle's lane whose window has not passed, and the start
        times of the paper's rule's attempts at it that are still to come; (None, []) without a
        position, a map or a usable speed."""
        if state.s_m is None or state.road_id is None or state.lane is None or state.time_s is None:
            return None, []
        speed = abs(state.speed_mps)
        tags = self._lane_tags.get((state.road_id, state.lane))
        if not tags or speed <= STOPPED_SPEED_MPS or l_success <= 0:
            return None, []
        rear, front, _ = self.site.bumper_reader.read_area
        direction = self._lane_direction(state)
        attempt_s = self.site.bumper_reader.attempt_time_s
        ordered = tags if direction > 0 else tags[::-1]
        behind_m = (front - rear) + self._survey_error_m + 1.0  # no plan reaches a tag further behind
        for s_tag, epc in ordered:
            if epc in (state.last_tag_epc, state.passed_target) or (s_tag - state.s_m) * direction < rear - behind_m:
                continue
            if self._bayes(state):
                offsets = self._bayes_offsets(state, epc, s_tag, direction, l_success, speed)
                if offsets is None:
                    continue  # the posterior says the tag is behind: its window has passed
            else:
                # the bound the vehicle will have when it reaches the tag (dead reckoning grows it
                # on the way), so that the plan does not creep rearward with every speed report
                at_tag = state.bound_m + abs(s_tag - state.s_m) * self._dead_reckoning_rate(state)
                if at_tag > front - rear:
                    # lost by more than a read area: no plan at one tag could find it (a plan
                    # replaces the reader's search), so the search reads every D' until a tag
                    # places the vehicle again. (Planned at a capped bound, a vehicle whose
                    # speedometer read 2.6 % low aimed every attempt 3-6 m behind its tags and
                    # read none for 15 s.)
                    return None, []
                first, step, count = paper_offsets(l_success, self._survey_error_m, at_tag)
                offsets = float(first) + float(step) * np.arange(min(int(count), MAX_PLANNED_ATTEMPTS))
            starts = attempt_positions(s_tag, direction, front, offsets)
            times = state.time_s + (starts - state.s_m) * direction / speed
            last = max(times[-1], state.plan_times[-1]) if epc == state.plan_target and state.plan_times else times[-1]
            if last + attempt_s < state.time_s:
                continue  # its window has passed (by the plan the reader was given, if it is the target)
            # (empty while the last attempt is under way: the target stays until it has ended)
            return epc, [round(float(t), 6) for t in times if t >= state.time_s]
        return None, []

    def _bayes_offsets(
        self, state: _VehicleState, epc: str, s_tag: float, direction: int, l_success: float, speed: float
    ) -> np.ndarray | None:
        """The posterior's plan at one tag: its next attempt (``PositionPosterior.choose``), then
        retries D' apart to the end of its support; None if no attempt can still read the tag."""
        assert state.posterior is not None and state.s_m is not None and state.time_s is not None
        _, front, _ = self.site.bumper_reader.read_area
        attempt_s = self.site.bumper_reader.attempt_time_s
        # not before the attempt under way (reported, or planned and due) has ended
        busy = max([state.attempt_busy_until_s] + [t + attempt_s for t in state.plan_times if t <= state.time_s])
        earliest_s = max(
            state.time_s + COMMAND_LEAD_S, busy if epc == state.plan_target else state.attempt_busy_until_s
        )
        o_min = (state.s_m - s_tag) * direction + front + speed * (earliest_s - state.time_s)
        _, hi = state.posterior.support()
        u_hi = hi + self._survey_error_m
        if o_min - l_success > u_hi:
            return None
        so_far = state.posterior.tag_likelihood(self._held_outcomes(state, epc, s_tag, direction), self._survey_error_m)
        first = state.posterior.choose(l_success, self._survey_error_m, o_min, LIVE_PROBE_SUCCESS, so_far)
        step = 0.9 * l_success  # D'
        if state.last_failure is not None and state.last_failure[0] == epc:
            # a retry: D' after the attempt that failed, where the paper's spacing makes the two
            # strips overlap, unless the posterior has an earlier attempt as likely as a probe.
            # (Without: when no attempt was that likely it tried at once, re-planned "at once"
            # on every speed report, and its attempts were cut short or came late; a tag just
            # short of the front edge passed the whole strip before a retry 2.3 m on, live.)
            failed_o = self._offset_at_odometer(state, state.last_failure[1], s_tag, direction)
            retry = max(failed_o + step, o_min)
            likely = state.posterior.success_at(l_success, self._survey_error_m, first, so_far) >= LIVE_PROBE_SUCCESS
            first = first if likely and first < retry else retry
        count = max(int(np.ceil((u_hi - first) / step)) + 1, 1) if u_hi > first else 1
        if state.misses_in_a_row:  # the last tag was missed entirely: one probe per tag until a read
            if state.held_failures is not None and state.held_failures[0] == epc:
                return None  # this tag's probe failed: on to the next
            count = 1
        return first + step * np.arange(min(count, MAX_PLANNED_ATTEMPTS))

    def _on_road_tag(self, vehicle: str, state: _VehicleState, read: TagRead) -> list[Output]:
        awaiting_resume = state.reports_attempts and state.given_up_at_odometer_m is not None  # (bayes only)
        if (self._bayes(state) or awaiting_resume) and read.epc in self._tags:
            return []  # its attempt's report (``read_attempt``) places the vehicle
        return self._tag_fix(vehicle, state, read.epc, read.time_s, None)

    def _tag_fix(
        self, vehicle: str, state: _VehicleState, epc: str, time_s: float, attempt: ReadAttempt | None
    ) -> list[Output]:
        """A road tag read at ``time_s`` (the attempt's start): with the posterior, a success at
        the attempt's offset; without, eq. (18) (and the posterior starts from it)."""
        try:
            tag = decode_epc(epc)
        except RoadTagError:
            return self.reject("not_road_tag", epc)
        if state.time_s is not None and time_s < state.last_tag_time_s:
            return self.reject("out_of_order", f"road tag {epc} t={time_s}")
        same_read = epc == state.last_tag_epc and time_s == state.last_tag_time_s
        surveyed = self._tags.get(epc)
        try:
            road = self.site.road(tag.road_id)
            road.lane(tag.lane)
        except KeyError:
            return self.reject("unknown_road", f"road {tag.road_id} lane {tag.lane}")
        extra_bound = self._survey_error_m
        if surveyed is not None:
            s_tag = surveyed[2]
        else:  # not in the map: fall back on the coordinates the tag itself carries (0.001')
            s_tag, _ = road.from_geodetic(tag.latitude_deg, tag.longitude_deg)
            extra_bound += 1.9
        self._advance(state, time_s)
        if epc == state.passed_target:
            self.tags_missed -= 1  # its read was on the way when the window was judged passed
            state.passed_target = None
        l_success, centre = success_strip(self.site, state.speed_mps)
        direction = road.lane(tag.lane).direction
        if state.lane is not None and state.road_id == tag.road_id and state.lane != tag.lane:
            state.lane_change_time_s = time_s
        same_lane = state.road_id == tag.road_id and state.lane == tag.lane
        learnable = attempt is not None and surveyed is not None and not same_read
        if learnable:
            self._judge_undone(state, state.posterior or state.kept_posterior, same_lane)
        if learnable and (
            (state.posterior is not None and same_lane) or self._resume(state, tag.road_id, s_tag, direction, time_s)
        ):
            self._learn_read(state, epc, self._offset_of(state, time_s, s_tag, direction), s_tag, extra_bound)
        elif not same_read or state.s_m is None:
            # eq. (18) places the vehicle at the attempt's start (the read's first-seen time); the
            # report reaches us later, so carry the estimate forward to our current time.
            since = state.odometer_m - self._odometer_at(state, time_s)
            state.s_m = s_tag - centre * direction + since * direction
            state.bound_m = l_success / 2 + extra_bound
            state.posterior = None
        if attempt is not None and state.posterior is None and self.scheduler == "bayes":
            self._start_posterior(state, l_success, extra_bound)
        state.road_id, state.lane, state.direction = tag.road_id, tag.lane, tag.direction
        state.misses_in_a_row, state.held_failures = 0, None  # the reader reads
        if same_read:
            return self._schedule(vehicle, state)
        state.last_tag_epc, state.last_tag_time_s = epc, time_s
        self.positions_from_tags += 1
        return [self._position(vehicle, state, "road_tag"), *self._schedule(vehicle, state)]

    def _on_track(self, track: FusedTrack) -> list[Output]:
        vehicle = track.vehicle_id
        if vehicle is None or not self.combine_rsu_tracks:
            return []
        state = self._state.get(vehicle) if vehicle in self.vehicles else None
        if state is None or state.s_m is None or state.time_s is None:
            return []
        if abs(track.time_s - state.time_s) > 0.2:
            return []  # only combine estimates of (nearly) the same instant
        sigma = math.sqrt(max(track.covariance[0][0], 1e-6))
        own_sigma = state.bound_m / 2  # bound as a ~2-sigma interval
        if sigma >= own_sigma:
            return []
        if (track.s_m - state.s_m) ** 2 > 9.0 * (sigma**2 + own_sigma**2):
            return self.reject("inconsistent_rsu_track", f"{vehicle}: track {track.s_m:.1f} vs own {state.s_m:.1f}")
        w = own_sigma**2 / (own_sigma**2 + sigma**2)
        state.s_m = state.s_m + w * (track.s_m - state.s_m)
        state.bound_m = 2 * math.sqrt(own_sigma**2 * sigma**2 / (own_sigma**2 + sigma**2))
        return [self._position(vehicle, state, "rsu_track")]

    def _position(self, vehicle: str, state: _VehicleState, source: str) -> Output:
        state.last_publish_s = state.time_s or 0.0
        return Output(
            "lane_position",
            {"vehicle": vehicle},
            LanePosition(
                vehicle_id=vehicle,
                time_s=state.time_s or 0.0,
                road_id=state.road_id or 0,
                lane=state.lane or 0,
                direction=state.direction,
                s_m=state.s_m or 0.0,
                error_bound_m=state.bound_m,
                speed_mps=state.speed_mps,
                last_tag_epc=state.last_tag_epc,
                lane_change=(state.time_s or 0.0) - state.lane_change_time_s < LANE_CHANGE_MEMORY_S,
                source=source,
            ),
        )

    def diagnostics(self) -> dict[str, float | int | str]:
        bounds = [st.bound_m for st in self._state.values() if st.s_m is not None and math.isfinite(st.bound_m)]
        learnt = [st.kept_posterior for st in self._state.values() if st.kept_posterior is not None]
        return {
            "positions_from_tags": self.positions_from_tags,
            "planned_attempts_made": self.planned_attempts_made,
            "plans_sent": self.plans_sent,
            "tags_missed": self.tags_missed,
            "attempts_reported": self.attempts_reported,
            "attempts_read": self.attempts_read,
            "planned_attempts_reported": self.planned_attempts_reported,
            "planned_attempts_read": self.planned_attempts_read,
            "bayes_fallbacks": self.fallbacks,
            "bayes_resumes": self.resumes,
            # vehicles whose speedometer the posterior found off by more than its prior's 3 sigma
            # (its scale rows moved out), and the largest scale error learnt
            "speedometers_beyond_prior": sum(1 for p in learnt if p.scale_shifts),
            "speedometer_scale_error_max": round(max((abs(p.scale_mean()) for p in learnt), default=0.0), 4),
            "error_bound_max_m": round(max(bounds), 3) if bounds else -1.0,
            "vehicles": len(self._state),
        }
