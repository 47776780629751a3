"""The simulated world: vehicles on the site's road, their tags, RSU readers and bumper readers.

Pure and seeded: ``World.step()`` advances time by one step and returns the messages the real
hardware would have produced (reader reports in reader units, odometry, ground truth);
``World.apply()`` takes what the services send to hardware (tag-memory writes, read commands).
"""

from __future__ import annotations

import bisect
import math
from collections import defaultdict, deque
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel

from rfidnav.schemas import velocity_block
from rfidnav.schemas.messages import (
    RawTagReport,
    ReadAttempt,
    ReadCommand,
    SimReaderReport,
    SimStatus,
    TagMemoryWrite,
    VehicleOdometry,
    VehicleTruth,
)
from rfidnav.schemas.scenario import Scenario, SimVehicle
from rfidnav.schemas.site import Antenna, Rsu, Site, bumper_reader_id, off_boresight_rad, road_tag_map, slant_range
from rfidnav.services.common.core import Output
from rfidnav.sim.rf import RoadsideLink

BUMPER_RSSI_DBM = -48.0


@dataclass
class VehicleState:
    spec: SimVehicle
    s_m: float
    lateral_m: float
    lane: int
    speed_mps: float = 0.0
    accel_mps2: float = 0.0
    odometer_m: float = 0.0
    speed_scale: float = 1.0
    tag_memory: list[int] = field(default_factory=lambda: [0] * velocity_block.WORDS)
    speed_history: deque = field(default_factory=lambda: deque(maxlen=200))
    track_history: deque = field(default_factory=lambda: deque(maxlen=400))  # (t, s, lateral): ~2 s
    # bumper reader
    reading: bool = True
    searching: bool = True  # no plan: an attempt every attempt_spacing_m
    attempt_spacing_m: float | None = None  # None: back-to-back attempts
    next_attempt_odometer_m: float = 0.0
    planned_attempts: list[float] = field(default_factory=list)  # start times of a planned series
    plan_until_s: float = -1.0  # while a plan is in force no search attempts are made
    plan_target: str | None = None
    attempt_busy_until_s: float = -1.0  # one reader: an attempt starts after the last one ended
    last_read_epc: str | None = None
    pending_reads: list[tuple[float, RawTagReport]] = field(default_factory=list)
    pending_attempts: list[tuple[float, ReadAttempt]] = field(default_factory=list)


def _interp_speed(profile: list[tuple[float, float]], t: float) -> float:
    times = [p[0] for p in profile]
    speeds = [p[1] for p in profile]
    return float(np.interp(t, times, speeds))


@dataclass
class _RoadTag:
    epc: str
    road_id: int
    s_m: float
    lateral_m: float


class World:
    """``bumper_over_llrp``: the bumper readers are emulated LLRP readers run by the vehicles'
    gateways, which decide when each attempt runs (``bumper_attempt`` answers what it reads);
    otherwise the world runs the attempts itself from the read commands it is given."""

    def __init__(self, site: Site, scenario: Scenario, seed: int | None = None, bumper_over_llrp: bool = False):
        self.site = site
        self.bumper_over_llrp = bumper_over_llrp
        self._speed_knots: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.scenario = scenario
        self.seed = scenario.seed if seed is None else seed
        self.rng = np.random.default_rng(self.seed)
        self.time_s = 0.0
        self.reads_generated = 0
        self.finished = False
        self.vehicles: dict[str, VehicleState] = {}
        for spec in scenario.vehicles:
            road = site.road(spec.road_id)
            state = VehicleState(
                spec=spec,
                s_m=spec.start_s_m,
                lateral_m=road.lane(spec.lane).center_offset_m,
                lane=spec.lane,
                speed_mps=_interp_speed(spec.speed_profile, 0.0),
                speed_scale=1.0 + float(self.rng.normal(0, scenario.odometry.scale_error)),
            )
            self.vehicles[spec.vehicle_id] = state
        self.links: dict[tuple[str, int], RoadsideLink] = {}
        for rsu in site.rsus:
            for antenna in rsu.antennas:
                self.links[(rsu.rsu_id, antenna.antenna_id)] = RoadsideLink(scenario.rf, self.rng)
        layouts = {lay.road_id: lay for lay in site.road_tags}
        self.road_tags: list[_RoadTag] = []
        for placement in road_tag_map(site):
            error_max = layouts[placement.road_id].deployment_error_max_m if scenario.road_tag_deployment_error else 0
            error = float(self.rng.uniform(-error_max, error_max)) if error_max else 0.0
            self.road_tags.append(
                _RoadTag(placement.epc, placement.road_id, placement.s_m + error, placement.lateral_m)
            )
        self.road_tags.sort(key=lambda tag: tag.s_m)
        self._tag_s = np.array([t.s_m for t in self.road_tags])
        self._tag_s_list = self._tag_s.tolist()  # (bisect on a list: numpy's per-call cost, every vehicle every step)
        self._pending_rsu: dict[str, list[RawTagReport]] = {r.reader_id: [] for r in site.rsus}
        self._next_report = scenario.report_interval_s
        self._next_truth = 0.0
        self._next_odometry = 0.0
        self._next_status = 0.0
        self.bumper_attempts = 0
        self.bumper_reads = 0
        self.bumper_tags_passed = 0
        # per vehicle, the tags its antenna passed in reach (in the finished status): a tag can
        # be read ahead of its station (the read area reaches in front of the antenna), so a
        # count of reads against a count of tags passed can hide a tag missed
        self.bumper_passed_epcs: dict[str, set[str]] = defaultdict(set)
        self.bumper_planned_attempts = 0
        self.bumper_planned_reads = 0

    # -- inputs from the services ---------------------------------------------------------------
    def apply(self, message: BaseModel) -> None:
        if isinstance(message, TagMemoryWrite):
            vehicle = self.vehicles.get(message.vehicle_id)
            if vehicle is not None and vehicle.spec.epc == message.epc:
                end = message.word_offset + len(message.words)
                if len(vehicle.tag_memory) < end:
                    vehicle.tag_memory.extend([0] * (end - len(vehicle.tag_memory)))
                vehicle.tag_memory[message.word_offset : end] = message.words
        elif isinstance(message, ReadCommand) and not self.bumper_over_llrp:
            vehicle = self.vehicles.get(message.vehicle_id)
            if vehicle is not None:
                vehicle.reading = message.reading
                vehicle.attempt_spacing_m = message.attempt_spacing_m or None
                # a plan for the tag the reader has just read (sent before that read reached the
                # scheduler) is moot: the reader knows what it read
                if message.target_epc is not None and message.target_epc == vehicle.last_read_epc:
                    return
                vehicle.searching = not message.attempt_times_s  # a plan, when done, is not followed by a search
                vehicle.planned_attempts = sorted(t for t in message.attempt_times_s if t >= self.time_s - 1e-9)
                vehicle.plan_target = message.target_epc
                vehicle.plan_until_s = (
                    vehicle.planned_attempts[-1] + self.site.bumper_reader.attempt_time_s
                    if vehicle.planned_attempts
                    else -1.0
                )

    # -- time step ---------------------------------------------------------------------------
    def step(self) -> list[Output]:
        if self.finished:
            return []
        dt = self.scenario.step_s
        self.time_s = round(self.time_s + dt, 9)
        outputs: list[Output] = []
        for vehicle in self.vehicles.values():
            self._move(vehicle, dt)
        for rsu in self.site.rsus:
            self._roadside_reads(rsu, dt)
        if not self.bumper_over_llrp:
            for vehicle in self.vehicles.values():
                self._bumper_reads(vehicle)
        if self.time_s + 1e-9 >= self._next_report:
            self._next_report += self.scenario.report_interval_s
            outputs.extend(self._flush_reports())
        if self.time_s + 1e-9 >= self._next_odometry:
            self._next_odometry += 1.0 / self.scenario.odometry.rate_hz
            outputs.extend(self._odometry(v) for v in self.vehicles.values())
        if self.time_s + 1e-9 >= self._next_truth:
            self._next_truth += 1.0 / self.scenario.truth_rate_hz
            outputs.extend(self._truth(v) for v in self.vehicles.values())
        done = self.time_s + 1e-9 >= self.scenario.duration_s
        if done or self.time_s + 1e-9 >= self._next_status:
            self._next_status += 1.0
            if done:
                outputs.extend(self._flush_reports(final=True))
                self.finished = True
            outputs.append(
                Output(
                    "sim_status",
                    {},
                    SimStatus(
                        scenario=self.scenario.name,
                        seed=self.seed,
                        time_s=self.time_s,
                        duration_s=self.scenario.duration_s,
                        finished=self.finished,
                        reads_generated=self.reads_generated,
                        bumper_tags_passed=(
                            {vehicle: sorted(epcs) for vehicle, epcs in self.bumper_passed_epcs.items()}
                            if self.finished
                            else None
                        ),
                    ),
                )
            )
        return outputs

    def _move(self, v: VehicleState, dt: float) -> None:
        # (the profile's knots as arrays, made once: a hundred vehicles move every 5 ms step)
        knots = self._speed_knots.get(v.spec.vehicle_id)
        if knots is None:
            profile = v.spec.speed_profile
            knots = self._speed_knots[v.spec.vehicle_id] = (
                np.array([p[0] for p in profile], dtype=float),
                np.array([p[1] for p in profile], dtype=float),
            )
        speed = float(np.interp(self.time_s, knots[0], knots[1]))
        v.accel_mps2 = (speed - v.speed_mps) / dt
        v.speed_mps = speed
        road = self.site.road(v.spec.road_id)
        direction = road.lane(v.lane).direction
        before = v.s_m
        v.s_m += speed * dt * direction
        v.odometer_m += speed * dt
        # tags of the vehicle's own lane whose station the bumper antenna passed: what it could read
        lo, hi = sorted((before, v.s_m))
        half = self.site.bumper_reader.read_area[2] / 2
        for index in range(bisect.bisect_left(self._tag_s_list, lo), bisect.bisect_left(self._tag_s_list, hi)):
            tag = self.road_tags[index]
            if tag.road_id == v.spec.road_id and abs(tag.lateral_m - v.lateral_m) <= half:
                self.bumper_tags_passed += 1
                self.bumper_passed_epcs[v.spec.vehicle_id].add(tag.epc)
        v.speed_history.append((self.time_s, speed))
        v.track_history.append((self.time_s, v.s_m, v.lateral_m))
        from_lane = v.spec.lane
        v.lateral_m = road.lane(from_lane).center_offset_m
        for change in v.spec.lane_changes:
            if self.time_s < change.time_s:
                break
            progress = min(1.0, (self.time_s - change.time_s) / change.duration_s)
            start = road.lane(from_lane).center_offset_m
            end = road.lane(change.to_lane).center_offset_m
            v.lateral_m = start + (end - start) * (1 - math.cos(math.pi * progress)) / 2
            from_lane = change.to_lane
        v.lane = road.lane_at(v.lateral_m)

    def _in_view(self, antenna: Antenna, v: VehicleState) -> tuple[float, float] | None:
        """(range, angle off boresight) when the antenna can see the vehicle's forward-facing tag."""
        ds = v.s_m - antenna.s_m
        if abs(ds) > antenna.max_range_m:
            return None  # (the slant range is at least this: most of a corridor's vehicles, cheaply)
        dy = v.lateral_m - antenna.lateral_m
        direction = self.site.road(v.spec.road_id).lane(v.lane).direction
        if ds * direction >= 0 and not v.spec.tag_seen_from_behind:
            return None  # the windscreen tag faces forward: once past the antenna it is out of view
        r = slant_range(antenna, v.s_m, v.lateral_m, v.spec.tag_height_m)
        if r > antenna.max_range_m:
            return None
        dz = v.spec.tag_height_m - antenna.height_m
        angle = off_boresight_rad(antenna.yaw_deg, antenna.down_tilt_deg, ds, dy, dz)
        if angle > math.radians(antenna.beamwidth_deg):
            return None
        return r, angle

    def _roadside_reads(self, rsu: Rsu, dt: float) -> None:
        for antenna in rsu.antennas:
            link = self.links[(rsu.rsu_id, antenna.antenna_id)]
            for v in self.vehicles.values():
                view = self._in_view(antenna, v)
                if view is None:
                    continue
                _, angle = view
                t_read = self.time_s - float(self.rng.uniform(0, dt))
                direction = self.site.road(v.spec.road_id).lane(v.lane).direction
                # The phase must belong to the reported read time, not to the end of the step:
                # at 30 m/s a 5 ms step is 15 cm, several carrier cycles.
                s_read = v.s_m - v.speed_mps * direction * (self.time_s - t_read)
                r = slant_range(antenna, s_read, v.lateral_m, v.spec.tag_height_m)
                channel = link.channel_at(t_read)
                horizontal = math.hypot(s_read - antenna.s_m, v.lateral_m - antenna.lateral_m)
                phase_error, gain_db = link.multipath(channel, horizontal, antenna.height_m, v.spec.tag_height_m)
                rssi = link.rssi_dbm(r, angle, math.radians(antenna.beamwidth_deg)) + gain_db
                if self.rng.random() >= link.read_probability(rssi, dt):
                    continue
                radial = v.speed_mps * direction * (s_read - antenna.s_m) / max(r, 1e-3)
                phase_raw, doppler_raw = link.measure(v.spec.epc, channel, r, radial, rssi, phase_error)
                self._pending_rsu[rsu.reader_id].append(
                    RawTagReport(
                        antenna_id=antenna.antenna_id,
                        epc=v.spec.epc,
                        first_seen_us=int(round(t_read * 1e6)),
                        channel_index=channel,
                        phase_raw=phase_raw,
                        rssi_centi_dbm=int(round(rssi * 100)),
                        doppler_raw=doppler_raw if link.params.report_doppler else None,
                        user_memory=list(v.tag_memory) if rsu.reader.user_memory_words else None,
                    )
                )
                self.reads_generated += 1

    def _bumper_reads(self, v: VehicleState) -> None:
        """The bumper reader's attempts: the planned ones when they are due, else (no plan in
        force) one every ``attempt_spacing_m`` of travel. An attempt reads the tag in reach that
        stays in the read area for the attempt's duration (eq. 17)."""
        if not v.reading or v.speed_mps <= 0:
            return
        design = self.site.bumper_reader
        if v.planned_attempts:
            if v.planned_attempts[0] > self.time_s + 1e-9 or self.time_s < v.attempt_busy_until_s:
                return  # not due, or the reader is still busy with the last attempt (then it is late)
            start_s = v.planned_attempts[0]
            while v.planned_attempts and v.planned_attempts[0] <= self.time_s + 1e-9:
                v.planned_attempts.pop(0)
            self.bumper_planned_attempts += 1
            # at its planned time, as a reader's own timer starts it (not on this step, up to
            # 5 ms later: that lateness made in-process attempts succeed more than live ones)
            read = self._queue_attempt(v, v.plan_target, max(start_s, v.attempt_busy_until_s))
            if read is not None:
                self.bumper_planned_reads += 1
            if read == v.plan_target:
                # the reader saw the tag it was sent for: the rest is moot, and it waits for the
                # next plan rather than searching
                v.planned_attempts = []
                v.plan_until_s = math.inf
            return
        if not v.searching or self.time_s < max(v.plan_until_s, v.attempt_busy_until_s):
            return
        if v.odometer_m < v.next_attempt_odometer_m:
            return
        travel_during_attempt = v.speed_mps * design.attempt_time_s
        spacing = v.attempt_spacing_m if v.attempt_spacing_m else travel_during_attempt
        v.next_attempt_odometer_m = v.odometer_m + max(spacing, 1e-3)
        self._queue_attempt(v, None)

    def _queue_attempt(self, v: VehicleState, target_epc: str | None, start_s: float | None = None) -> str | None:
        """One attempt from ``start_s`` (this step's time unless given: a time since the last
        step), run by the world (it is the reader and its gateway here): the EPC it reads, or
        None; the read and the attempt are reported when the attempt ends."""
        attempt_time = self.site.bumper_reader.attempt_time_s
        if start_s is None or start_s >= self.time_s:
            start_s, s_m, lateral_m, speed = self.time_s, v.s_m, v.lateral_m, v.speed_mps
        else:
            s_m, lateral_m, speed = self._where_at(v, start_s)
        v.attempt_busy_until_s = start_s + attempt_time
        report = self._attempt(v, start_s, attempt_time, s_m, lateral_m, speed)
        attempt = ReadAttempt(
            vehicle_id=v.spec.vehicle_id,
            reader_id=bumper_reader_id(v.spec.vehicle_id),
            time_s=start_s,
            duration_s=attempt_time,
            epcs=[] if report is None else [report.epc],
            planned=target_epc is not None,
            target_epc=target_epc,
        )
        v.pending_attempts.append((start_s + attempt_time, attempt))
        if report is None:
            return None
        v.pending_reads.append((start_s + attempt_time, report))
        return report.epc

    def bumper_attempt(self, vehicle_id: str, start_s: float, duration_s: float) -> list[RawTagReport]:
        """What vehicle ``vehicle_id``'s bumper reader reads in an attempt that its gateway ran
        from ``start_s`` for ``duration_s`` (the emulated reader asks as the attempt starts, a
        step or a few after the world passed that time, so the vehicle is put back where it was)."""
        v = self.vehicles.get(vehicle_id)
        if v is None or not v.track_history:
            return []
        report = self._attempt(v, start_s, duration_s, *self._where_at(v, start_s))
        return [] if report is None else [report]

    def _where_at(self, v: VehicleState, time_s: float) -> tuple[float, float, float]:
        """The vehicle's station, lateral offset and speed at ``time_s``, a time it has passed."""
        times = np.fromiter((h[0] for h in v.track_history), float)
        s_m = float(np.interp(time_s, times, np.fromiter((h[1] for h in v.track_history), float)))
        lateral_m = float(np.interp(time_s, times, np.fromiter((h[2] for h in v.track_history), float)))
        return s_m, lateral_m, _interp_speed(v.spec.speed_profile, time_s)

    def _attempt(
        self, v: VehicleState, start_s: float, duration_s: float, s_m: float, lateral_m: float, speed_mps: float
    ) -> RawTagReport | None:
        """The air interface of one attempt: the tag in reach that stays in the read area for the
        attempt's whole duration (eq. 17), if any."""
        if speed_mps <= 0:
            return None  # a stopped reader does not read (2.3), and the area's edges need motion
        self.bumper_attempts += 1
        rear, front, width = self.site.bumper_reader.read_area
        travel_during_attempt = speed_mps * duration_s
        direction = self.site.road(v.spec.road_id).lane(v.lane).direction
        lo = int(np.searchsorted(self._tag_s, s_m - 10.0))
        hi = int(np.searchsorted(self._tag_s, s_m + 10.0))
        for index in range(lo, hi):
            tag = self.road_tags[index]
            x = (tag.s_m - s_m) * direction
            if tag.road_id != v.spec.road_id or abs(tag.lateral_m - lateral_m) > width / 2:
                continue
            if rear + travel_during_attempt <= x <= front:
                self.reads_generated += 1
                self.bumper_reads += 1
                v.last_read_epc = tag.epc
                return RawTagReport(  # the design guarantees at most one tag in the read area
                    antenna_id=1,
                    epc=tag.epc,
                    first_seen_us=int(round(start_s * 1e6)),
                    channel_index=int(self.rng.integers(1, 51)),
                    phase_raw=int(self.rng.integers(0, 4096)),
                    rssi_centi_dbm=int(BUMPER_RSSI_DBM * 100),
                )
        return None

    def _flush_reports(self, final: bool = False) -> list[Output]:
        outputs = []
        for reader_id, reports in self._pending_rsu.items():
            if reports:
                outputs.append(
                    Output(
                        "sim_reader_raw",
                        {"reader": reader_id},
                        SimReaderReport(reader_id=reader_id, time_s=self.time_s, reports=reports),
                    )
                )
                self._pending_rsu[reader_id] = []
        for v in self.vehicles.values():
            due = [r for t, r in v.pending_reads if t <= self.time_s or final]
            if due:
                v.pending_reads = [(t, r) for t, r in v.pending_reads if not (t <= self.time_s or final)]
                reader_id = bumper_reader_id(v.spec.vehicle_id)
                outputs.append(
                    Output(
                        "sim_reader_raw",
                        {"reader": reader_id},
                        SimReaderReport(reader_id=reader_id, time_s=self.time_s, reports=due),
                    )
                )
            ended = [a for t, a in v.pending_attempts if t <= self.time_s or final]
            if ended:
                v.pending_attempts = [(t, a) for t, a in v.pending_attempts if not (t <= self.time_s or final)]
                outputs += [Output("read_attempt", {"vehicle": v.spec.vehicle_id}, a) for a in ended]
        return outputs

    def _odometry(self, v: VehicleState) -> Output:
        odo = self.scenario.odometry
        target = self.time_s - odo.latency_s
        speed = v.speed_history[0][1]
        for t, value in v.speed_history:
            if t <= target:
                speed = value
        measured = max(0.0, speed * v.speed_scale + float(self.rng.normal(0, odo.noise_mps)))
        sigma = max(odo.noise_mps, 0.01) + abs(odo.scale_error) * speed
        if speed == 0.0:
            # Wheel-speed sensors see no ticks at standstill: zero, and certain of it.
            measured, sigma = 0.0, 0.005
        return Output(
            "odometry",
            {"vehicle": v.spec.vehicle_id},
            VehicleOdometry(
                vehicle_id=v.spec.vehicle_id, time_s=self.time_s, speed_mps=measured, speed_sigma_mps=sigma
            ),
        )

    def _truth(self, v: VehicleState) -> Output:
        road = self.site.road(v.spec.road_id)
        ranges = {
            f"{rsu.rsu_id}/{a.antenna_id}": slant_range(a, v.s_m, v.lateral_m, v.spec.tag_height_m)
            for rsu in self.site.rsus
            for a in rsu.antennas
        }
        return Output(
            "truth",
            {"vehicle": v.spec.vehicle_id},
            VehicleTruth(
                vehicle_id=v.spec.vehicle_id,
                epc=v.spec.epc,
                time_s=self.time_s,
                road_id=road.road_id,
                lane=v.lane,
                s_m=v.s_m,
                lateral_m=v.lateral_m,
                speed_mps=v.speed_mps,
                accel_mps2=v.accel_mps2,
                ranges_m=ranges,
                position=road.to_geodetic(v.s_m, v.lateral_m, v.spec.tag_height_m),
            ),
        )
