"""Ranging core: RSU tag reads + velocity reports -> one range estimate per read.

Two methods, selectable per deployment (``method``): ``multifreq`` (default, the motion-aware
multi-frequency estimator of ``multifreq.py``) and ``thesis`` (Leiker 2019, ``thesis.py``).
Velocity reports give speed along the road; both want radial velocity, projected with the site
geometry: a tag seen by an antenna that faces oncoming traffic is approaching, and
v_r = -v * sqrt(1 - d_perp^2 / r^2), with d_perp the antenna's closest-approach offset to the
road's lanes and r the current range estimate. For ``multifreq`` this is only a prior.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TypeVar

from pydantic import BaseModel

from rfidnav.schemas.messages import RangeEstimate, RangeQuality, TagRead, VelocityReport
from rfidnav.schemas.site import Antenna, Site, perpendicular_offset
from rfidnav.services.common.core import CoreBase, Output
from rfidnav.services.common.fleet_keys import FleetKeys
from rfidnav.services.common.streams import Admission, StreamClock
from rfidnav.services.common.velocity_auth import check_report
from rfidnav.services.ranging.calibration import AntennaCalibration
from rfidnav.services.ranging.model import (
    UNCALIBRATED_SLOPE_SIGMA_RAD_PER_HZ,
    GroundMember,
    MotionPrior,
    MultiFreqParams,
)
from rfidnav.services.ranging.multifreq import MultiFreqEstimator
from rfidnav.services.ranging.multipath import GroundPath
from rfidnav.services.ranging.ranger import PhaseRead, Ranger, ReadContext
from rfidnav.services.ranging.thesis import ThesisParams, ThesisRanger
from rfidnav.services.ranging.tracker import Hindsight

VELOCITY_MAX_AGE_S = 1.0
_V = TypeVar("_V")
WANTED_FOR_S = 5.0  # a vehicle's V2X speed is wanted while its tag was read this recently
METHODS = ("multifreq", "thesis")


@dataclass
class _Velocity:
    time_s: float
    speed_mps: float
    sigma_mps: float
    sequence: int


@dataclass
class RangingCore(CoreBase):
    site: Site
    method: str = "multifreq"
    thesis: ThesisParams = field(default_factory=ThesisParams)
    multifreq: MultiFreqParams = field(default_factory=MultiFreqParams)
    use_velocity: bool = True  # False: phase-only ranging even when velocity reports arrive
    calibration: dict[str, AntennaCalibration] = field(default_factory=dict)  # key 'antenna' or 'antenna/epc'
    assume_static: bool = False  # every tag is stopped (a static survey): the stopped-tag solver throughout
    max_tags: int = 5000  # live (antenna, tag) streams at most; a new one beyond it is rejected, counted
    tag_idle_s: float = 60.0  # a stream silent this long (message time) is forgotten
    velocity_keys: FleetKeys | None = None  # V2X velocity must carry a valid MAC (None: not checked)
    # The tags to range: the enrolled vehicles' EPCs (None: any tag). Other tags an RSU hears
    # (toll tags, freight, anyone's) cost a tracker each and range no vehicle of ours; refused
    # first, before any state is kept for them, a flood of them costs almost nothing.
    enrolled: frozenset[str] | None = None
    fleet_vehicles: dict[str, str] = field(default_factory=dict)  # EPC -> vehicle id, where enrolled
    # offline ranging in three passes (``tracker.Hindsight``: ``rfidnav range``); None in the live service
    hindsight: Hindsight | None = None
    estimates: int = 0
    _rangers: dict[tuple[str, int, str], Ranger] = field(default_factory=dict, init=False)
    _velocity: dict[str, _Velocity] = field(default_factory=dict, init=False)
    _reads: StreamClock[tuple[str, int, str]] = field(init=False)
    _velocities: StreamClock[str] = field(init=False)
    # for ``wanted``: each tag's latest read (message time) and the vehicle its speed reports name
    _last_read_s: dict[str, float] = field(default_factory=dict, init=False)
    _vehicle_of: dict[str, str] = field(default_factory=dict, init=False)
    # (rsu, antenna) -> (that antenna, the site's prior for it): bounded by the site's antennas
    _geometry: dict[tuple[str, int], tuple[Antenna, MotionPrior]] = field(default_factory=dict, init=False)
    # per tag: the speed report its last prior was made from, and that prior (a copy per read was
    # ~10 us; a new report is a new object)
    _speed_prior: dict[str, tuple[MotionPrior, _Velocity, MotionPrior]] = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown ranging method {self.method!r}; known: {', '.join(METHODS)}")
        self._reads = StreamClock(max_streams=self.max_tags, idle_s=self.tag_idle_s)
        self._velocities = StreamClock(max_streams=self.max_tags, idle_s=self.tag_idle_s)

    def handle(self, topic: str, fields: dict[str, str], message: BaseModel) -> list[Output]:
        if isinstance(message, VelocityReport):
            return self._on_velocity(message)
        if isinstance(message, TagRead) and topic == "rsu_tag_read":
            return self._on_read(fields["rsu"], message)
        return self.reject("unexpected_topic", topic)

    def _on_velocity(self, report: VelocityReport) -> list[Output]:
        refusal = check_report(report, self.velocity_keys)
        if refusal is not None:
            return self.reject(
                f"velocity_{refusal.value}", f"{report.vehicle_id}/{report.epc} over {report.source.value}"
            )
        last = self._velocity.get(report.epc)
        if last is not None and report.sequence == last.sequence and report.time_s == last.time_s:
            return []  # the same measurement delivered by the other path (tag memory and V2X)
        for epc in self._velocities.evictions_due():
            self._velocity.pop(epc, None)
        # held when future-dated, as reads are: after a gap longer than the tolerance (the vehicle
        # out of this RSU's range, its tag memory unheard) the next reports look like a clock step
        # until enough of them confirm it; dropped, the first reads of its pass had no speed
        self._velocities.follow(self._reads.now_s)
        admission = self._velocities.admit(report.epc, report.time_s, hold=report)
        if self._velocities.last_reclaimed is not None:
            self._velocity.pop(self._velocities.last_reclaimed, None)
        self._take_held_velocities()
        if admission is Admission.FUTURE_DATED:
            return []
        if admission is Admission.OUT_OF_ORDER:
            return self.reject("superseded_velocity", f"{report.epc} t={report.time_s} is older than the last report")
        if not admission.admitted:
            return self.reject(f"velocity_{admission.value}", f"{report.epc} t={report.time_s}")
        self._velocity[report.epc] = _Velocity(report.time_s, report.speed_mps, report.speed_sigma_mps, report.sequence)
        _remember(self._vehicle_of, report.epc, report.vehicle_id, self.max_tags)
        return []

    def wanted(self, topic: str) -> set[str]:
        """The vehicles whose V2X speed this RSU wants: those whose tag it read in the last
        ``WANTED_FOR_S`` (named by the fleet, or by their tag-memory speed reports)."""
        now = self._reads.now_s
        if topic != "velocity" or now is None:
            return set()
        vehicles = set()
        for epc, last in self._last_read_s.items():
            vehicle = self.fleet_vehicles.get(epc) or self._vehicle_of.get(epc)
            if vehicle is not None and last >= now - WANTED_FOR_S:
                vehicles.add(vehicle)
        return vehicles

    def _take_held_velocities(self) -> None:
        for outlier in self._velocities.dropped():
            self.reject(f"velocity_{Admission.FUTURE_DATED.value}", f"{outlier.epc} t={outlier.time_s}")
        for held in self._velocities.released():
            self._velocity[held.epc] = _Velocity(held.time_s, held.speed_mps, held.speed_sigma_mps, held.sequence)

    def _antenna(self, rsu_id: str, antenna_id: int) -> Antenna | None:
        try:
            return self.site.antenna(rsu_id, antenna_id)
        except KeyError:
            return None

    def _recent_velocity(self, epc: str, time_s: float) -> _Velocity | None:
        velocity = self._velocity.get(epc)
        if not self.use_velocity or velocity is None or time_s - velocity.time_s > VELOCITY_MAX_AGE_S:
            return None
        return velocity

    def _motion_prior(self, rsu_id: str, antenna: Antenna, epc: str, time_s: float) -> MotionPrior:
        """The site geometry (each lane's closest-approach offset, whether traffic in the beam
        approaches) and the latest injected speed, if recent."""
        cached = self._geometry.get((rsu_id, antenna.antenna_id))
        if cached is None or cached[0] is not antenna:
            # the site is fixed for the core's life: its geometry is worked out once per antenna,
            # not on every read (it was a fifth of a stopped tag's cost per read)
            cached = self._geometry[(rsu_id, antenna.antenna_id)] = (antenna, self._site_prior(rsu_id, antenna))
        prior = cached[1]
        if self.assume_static:
            return replace(prior, speed_mps=0.0, speed_time_s=time_s)
        velocity = self._recent_velocity(epc, time_s)
        if velocity is None:
            return prior
        made = self._speed_prior.get(epc)
        if made is not None and made[0] is prior and made[1] is velocity:
            return made[2]
        with_speed = replace(
            prior, speed_mps=velocity.speed_mps, speed_sigma_mps=velocity.sigma_mps, speed_time_s=velocity.time_s
        )
        _remember(self._speed_prior, epc, (prior, velocity, with_speed), self.max_tags)
        return with_speed

    def _site_prior(self, rsu_id: str, antenna: Antenna) -> MotionPrior:
        """What the site alone says of a tag's motion past this antenna (no speed)."""
        road = self.site.road(self.site.rsu(rsu_id).road_id)
        offsets = tuple(
            perpendicular_offset(antenna, lane.center_offset_m, self.site.vehicle_tag_height_m) for lane in road.lanes
        )
        facing_oncoming = math.cos(math.radians(antenna.yaw_deg)) * road.lanes[0].direction < 0
        sign = -1.0 if facing_oncoming else 1.0
        prior = MotionPrior(
            None,
            0.0,
            sign,
            offsets,
            lane_laterals_m=tuple(lane.center_offset_m - antenna.lateral_m for lane in road.lanes),
            antenna_height_m=antenna.height_m,
            tag_height_m=self.site.vehicle_tag_height_m,
            antenna_yaw_deg=antenna.yaw_deg,
            antenna_down_tilt_deg=antenna.down_tilt_deg,
            beamwidth_deg=antenna.beamwidth_deg,
            road_direction=1 if road.lanes[0].direction > 0 else -1,
        )
        return prior

    def _on_read(self, rsu_id: str, read: TagRead) -> list[Output]:
        if self.enrolled is not None and read.epc not in self.enrolled:
            return self.reject("not_enrolled", f"{read.epc}: not an enrolled vehicle's tag")
        if read.phase_missing:
            return self.reject("no_phase", f"{read.reader_id} {read.epc}: the reader sent no RF phase")
        antenna = self._antenna(rsu_id, read.antenna_id)
        if antenna is None:
            return self.reject("unknown_antenna", f"{rsu_id}/{read.antenna_id}")
        key = (rsu_id, read.antenna_id, read.epc)
        for gone in self._reads.evictions_due():
            self._rangers.pop(gone, None)
        # a future-dated read is held, not lost: after a quiet road longer than the tolerance the
        # next vehicle's first reads look like a clock step until enough of them confirm it
        admission = self._reads.admit(key, read.time_s, hold=(rsu_id, read))
        if self._reads.last_reclaimed is not None:
            self._rangers.pop(self._reads.last_reclaimed, None)
        for _, outlier in self._reads.dropped():
            self.reject(Admission.FUTURE_DATED.value, f"read {outlier.epc} t={outlier.time_s}")
        outputs: list[Output] = []
        for held_rsu, held in self._reads.released():
            outputs += self._range(held_rsu, held, self._antenna(held_rsu, held.antenna_id))
        if admission is Admission.REBASED:
            self._rangers.pop(
                key, None
            )  # its clock stepped back (or one bad time stamp wedged it): counted in clock_steps
        elif admission is Admission.FUTURE_DATED:
            return outputs  # held (rejected, and counted, only if the present resumes instead)
        elif not admission.admitted:
            return outputs + self.reject(admission.value, f"read {read.epc} t={read.time_s}")
        return outputs + self._range(rsu_id, read, antenna)

    def _range(self, rsu_id: str, read: TagRead, antenna: Antenna | None) -> list[Output]:
        """One admitted read through its tag's ranger."""
        assert antenna is not None  # (checked before admission)
        self._velocities.follow(self._reads.now_s)  # (a vehicle back in range: its speed resumes too)
        self._take_held_velocities()
        _remember(self._last_read_s, read.epc, read.time_s, self.max_tags)
        key = (rsu_id, read.antenna_id, read.epc)
        ranger = self._rangers.get(key)
        if ranger is None:
            ranger = self._rangers[key] = self._new_ranger(antenna, read.epc)
        motion = self._motion_prior(rsu_id, antenna, read.epc, read.time_s)
        limits = (max(min(motion.lane_offsets_m) - 0.5, 0.0), antenna.max_range_m + 10.0)
        result = ranger.estimate(
            PhaseRead(read.time_s, read.frequency_hz, read.phase_rad, read.peak_rssi_dbm, read.doppler_hz),
            ReadContext(motion, limits, antenna.max_range_m),
        )
        if result is None:
            return []
        quality = list(result.flags)
        if not result.used_velocity:
            quality.append(RangeQuality.NO_VELOCITY)
        if not result.flags and (result.used_velocity or ranger.ok_without_velocity):
            quality.insert(0, RangeQuality.OK)
        road = self.site.road(self.site.rsu(rsu_id).road_id)
        lane = None if result.lane_index is None else road.lanes[result.lane_index].index
        estimate = dict(
            range_m=result.range_m,
            sigma_m=result.sigma_m,
            range_rate_mps=result.range_rate_mps,
            reads_used=result.reads_used,
            raw_range_m=result.raw_range_m,
            lane=lane,
            lane_probability=None if lane is None else result.lane_probability,
            along_road_m=result.along_road_m,
            along_sigma_m=result.along_sigma_m,
        )
        self.estimates += 1
        return [
            Output(
                "range",
                {"rsu": rsu_id, "antenna": read.antenna_id, "epc": read.epc},
                RangeEstimate(
                    rsu_id=rsu_id,
                    antenna_id=read.antenna_id,
                    epc=read.epc,
                    time_s=read.time_s,
                    method=self.method,
                    quality=quality,
                    **estimate,
                ),
            )
        ]

    def _new_ranger(self, antenna: Antenna, epc: str) -> Ranger:
        site_default = AntennaCalibration(
            antenna.phase_offset_slope_rad_per_hz,
            antenna.ground_reflection,
            calibrated=antenna.phase_offset_calibrated or antenna.phase_offset_slope_rad_per_hz != 0.0,
        )
        cal = self.calibration.get(
            f"{antenna.antenna_id}/{epc}", self.calibration.get(str(antenna.antenna_id), site_default)
        )
        slope = cal.slope_rad_per_hz
        if self.method == "thesis":
            params = self.thesis if not slope else replace(self.thesis, offset_slope_rad_per_hz=slope)
            return ThesisRanger(params)
        # the grounds hold through the pattern they were fitted with (a site's own Gamma, with no
        # calibration file, was measured by nothing that could tell: both rays at one gain)
        pattern = cal.ray_pattern
        ground = (
            GroundPath(
                antenna.height_m,
                self.site.vehicle_tag_height_m,
                cal.ground_reflection,
                cal.ground_permittivity,
                pattern,
            )
            if cal.ground_reflection or cal.ground_permittivity is not None
            else None
        )
        ensemble = tuple(
            GroundMember(
                GroundPath(antenna.height_m, member.tag_height_m, member.reflection, member.permittivity, pattern),
                member.slope_rad_per_hz,
                member.weight,
            )
            for member in cal.ensemble
        )
        return MultiFreqEstimator(
            replace(
                self.multifreq,
                offset_slope_rad_per_hz=slope or self.multifreq.offset_slope_rad_per_hz,
                ground=ground or self.multifreq.ground,
                ground_ensemble=ensemble or self.multifreq.ground_ensemble,
                ground_separable=cal.separable,
                calibration_distances_m=cal.distances_m,
                free_space_slope_rad_per_hz=cal.free_space_slope_rad_per_hz,
                offset_slope_sigma_rad_per_hz=0.0 if cal.calibrated else UNCALIBRATED_SLOPE_SIGMA_RAD_PER_HZ,
                rssi_at_1m_dbm=self.multifreq.rssi_at_1m_dbm if cal.rssi_at_1m_dbm is None else cal.rssi_at_1m_dbm,
            ),
            self.hindsight,
        )

    def diagnostics(self) -> dict[str, float | int | str]:
        return {
            "estimates": self.estimates,
            "tags_tracked": len(self._rangers),
            "tags_evicted": self._reads.evicted,
            "tags_reclaimed": self._reads.reclaimed,
            "clock_steps": self._reads.clock_steps + self._velocities.clock_steps,
            "method": self.method,
        }


def _remember(table: dict[str, _V], key: str, value: _V, limit: int) -> None:
    """``table[key] = value``, most recent last, the least recent forgotten beyond ``limit``."""
    table.pop(key, None)
    table[key] = value
    while len(table) > limit:
        del table[next(iter(table))]
