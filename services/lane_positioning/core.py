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
the plan, are what the attempt counts say; without them (the simulator's own air interface)
only the planned attempts that fell due are counted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel

from rfidnav.schemas.messages import FusedTrack, LanePosition, ReadAttempt, ReadCommand, TagRead, VehicleOdometry
from rfidnav.schemas.road_tag import RoadTagError, decode_epc
from rfidnav.schemas.site import Site, road_tag_map
from rfidnav.services.common.core import CoreBase, Output
from rfidnav.services.lane_positioning.schedule import attempt_positions, paper_offsets

STOPPED_SPEED_MPS = 0.2
DEAD_RECKONING_SCALE_ERROR = 0.02
PUBLISH_INTERVAL_S = 0.1
PERIOD_CHANGE_TO_REPUBLISH = 0.1  # a search's attempt period (D' / speed) that moved 10 % is re-sent
LANE_CHANGE_MEMORY_S = 5.0
MAX_PLANNED_ATTEMPTS = 32
REPLAN_SHIFT_S = 0.002  # a plan whose attempt times moved less than this is not sent again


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


@dataclass
class LanePositioningCore(CoreBase):
    site: Site
    vehicles: set[str] = field(default_factory=set)
    # Off by default: an RSU track is only worth combining when its covariance is honest, which
    # the thesis-method ranging does not guarantee on moving vehicles.
    combine_rsu_tracks: bool = False
    positions_from_tags: int = 0
    planned_attempts_made: int = 0
    plans_sent: int = 0
    tags_missed: int = 0
    attempts_reported: int = 0  # attempts the bumper reader says it ran
    attempts_read: int = 0  # of those, attempts that read a tag
    planned_attempts_reported: int = 0
    planned_attempts_read: int = 0
    _state: dict[str, _VehicleState] = field(default_factory=dict, init=False)
    _tags: dict[str, tuple[int, int, float]] = field(default_factory=dict, init=False)
    _lane_tags: dict[tuple[int, int], list[tuple[float, str]]] = field(default_factory=dict, init=False)
    _survey_error_m: float = field(default=0.0, init=False)

    def __post_init__(self) -> None:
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
            self.attempts_reported += 1
            self.attempts_read += bool(message.epcs)
            self.planned_attempts_reported += message.planned
            self.planned_attempts_read += message.planned and bool(message.epcs)
            return []
        return self.reject("unexpected_topic", topic)

    def _advance(self, state: _VehicleState, time_s: float) -> None:
        if state.time_s is not None and state.s_m is not None and time_s > state.time_s:
            travelled = state.speed_mps * (time_s - state.time_s)
            direction = self._lane_direction(state)
            state.s_m += travelled * direction
            state.bound_m += abs(travelled) * DEAD_RECKONING_SCALE_ERROR
        if state.time_s is None or time_s > state.time_s:
            state.time_s = time_s

    def _lane_direction(self, state: _VehicleState) -> int:
        if state.road_id is None or state.lane is None:
            return 1
        return self.site.road(state.road_id).lane(state.lane).direction

    def _on_odometry(self, vehicle: str, state: _VehicleState, odo: VehicleOdometry) -> list[Output]:
        if state.time_s is not None and odo.time_s < state.time_s:
            return self.reject("out_of_order", f"odometry {vehicle} t={odo.time_s}")
        self._advance(state, odo.time_s)
        state.speed_mps = odo.speed_mps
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
        self._count_due(state, now)
        target, times = self._plan(state, l_success) if reading else (None, [])
        if target is not None and target == state.plan_target and not times:
            return []  # its last attempt is under way: the plan holds until that attempt ends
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
        if state.plan_target is not None and target != state.plan_target and state.plan_target != state.last_tag_epc:
            self.tags_missed += 1  # its window passed without a read
            state.passed_target = state.plan_target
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
            # the bound the vehicle will have when it reaches the tag (dead reckoning grows it on
            # the way), so that the plan does not creep rearward with every speed report
            at_tag = state.bound_m + abs(s_tag - state.s_m) * DEAD_RECKONING_SCALE_ERROR
            uncertainty = min(at_tag, front - rear)  # beyond a read area the search covers it anyway
            first, step, count = paper_offsets(l_success, self._survey_error_m, uncertainty)
            offsets = float(first) + float(step) * np.arange(min(int(count), MAX_PLANNED_ATTEMPTS))
            starts = attempt_positions(s_tag, direction, front, offsets)
            times = state.time_s + (starts - state.s_m) * direction / speed
            last = max(times[-1], state.plan_times[-1]) if epc == state.plan_target and state.plan_times else times[-1]
            if last + attempt_s < state.time_s:
                continue  # its window has passed (by the plan the reader was given, if it is the target)
            # (empty while the last attempt is under way: the target stays until it has ended)
            return epc, [round(float(t), 6) for t in times if t >= state.time_s]
        return None, []

    def _on_road_tag(self, vehicle: str, state: _VehicleState, read: TagRead) -> list[Output]:
        try:
            tag = decode_epc(read.epc)
        except RoadTagError:
            return self.reject("not_road_tag", read.epc)
        if state.time_s is not None and read.time_s < state.last_tag_time_s:
            return self.reject("out_of_order", f"road tag {read.epc} t={read.time_s}")
        surveyed = self._tags.get(read.epc)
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
        self._advance(state, read.time_s)
        if read.epc == state.passed_target:
            self.tags_missed -= 1  # its read was on the way when the window was judged passed
            state.passed_target = None
        l_success, centre = success_strip(self.site, state.speed_mps)
        direction = road.lane(tag.lane).direction
        if state.lane is not None and state.road_id == tag.road_id and state.lane != tag.lane:
            state.lane_change_time_s = read.time_s
        # eq. (18) places the vehicle at the attempt's start (the read's first-seen time); the
        # report reaches us later, so carry the estimate forward to our current time.
        since_attempt = max((state.time_s or read.time_s) - read.time_s, 0.0)
        state.s_m = s_tag - centre * direction + state.speed_mps * since_attempt * direction
        state.bound_m = l_success / 2 + extra_bound
        state.road_id, state.lane, state.direction = tag.road_id, tag.lane, tag.direction
        state.last_tag_epc, state.last_tag_time_s = read.epc, read.time_s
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
        return {
            "positions_from_tags": self.positions_from_tags,
            "planned_attempts_made": self.planned_attempts_made,
            "plans_sent": self.plans_sent,
            "tags_missed": self.tags_missed,
            "attempts_reported": self.attempts_reported,
            "attempts_read": self.attempts_read,
            "planned_attempts_reported": self.planned_attempts_reported,
            "planned_attempts_read": self.planned_attempts_read,
            "error_bound_max_m": round(max(bounds), 3) if bounds else -1.0,
            "vehicles": len(self._state),
        }
