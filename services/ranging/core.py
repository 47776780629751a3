"""Ranging core: RSU tag reads + velocity reports -> one range estimate per read.

Velocity reports give speed along the road; the thesis algorithm wants radial velocity, so it
is projected with the site geometry: a tag seen by an antenna that faces oncoming traffic is
approaching, and v_r = -v * sqrt(1 - d_perp^2 / r^2), with d_perp the antenna's closest-approach
offset to the road's lanes and r the current range estimate.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from pydantic import BaseModel

from schemas.messages import RangeEstimate, RangeQuality, TagRead, VelocityReport
from schemas.site import Antenna, Site, perpendicular_offset
from services.common.core import CoreBase, Output
from services.ranging.thesis import ThesisParams, ThesisRanger

VELOCITY_MAX_AGE_S = 1.0


@dataclass
class _Velocity:
    time_s: float
    speed_mps: float
    sequence: int


@dataclass
class RangingCore(CoreBase):
    site: Site
    method: str = "thesis"
    thesis: ThesisParams = field(default_factory=ThesisParams)
    estimates: int = 0
    _rangers: dict[tuple[str, int, str], ThesisRanger] = field(default_factory=dict, init=False)
    _last_read_time: dict[tuple[str, int, str], float] = field(default_factory=dict, init=False)
    _velocity: dict[str, _Velocity] = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        if self.method != "thesis":
            raise ValueError(f"unknown ranging method {self.method!r}")

    def handle(self, topic: str, fields: dict[str, str], message: BaseModel) -> list[Output]:
        if isinstance(message, VelocityReport):
            return self._on_velocity(message)
        if isinstance(message, TagRead) and topic == "rsu_tag_read":
            return self._on_read(fields["rsu"], message)
        return self.reject("unexpected_topic", topic)

    def _on_velocity(self, report: VelocityReport) -> list[Output]:
        last = self._velocity.get(report.epc)
        if last is not None and report.sequence == last.sequence:
            return []  # the same measurement delivered by the other path (tag memory and V2X)
        if last is not None and report.time_s < last.time_s:
            return self.reject("superseded_velocity", f"{report.epc} t={report.time_s} is older than the last report")
        self._velocity[report.epc] = _Velocity(report.time_s, report.speed_mps, report.sequence)
        return []

    def _antenna(self, rsu_id: str, antenna_id: int) -> Antenna | None:
        try:
            return self.site.antenna(rsu_id, antenna_id)
        except KeyError:
            return None

    def _radial_velocity(self, rsu_id: str, antenna: Antenna, epc: str, time_s: float,
                         range_m: float | None) -> float | None:
        velocity = self._velocity.get(epc)
        if velocity is None or time_s - velocity.time_s > VELOCITY_MAX_AGE_S:
            return None
        road = self.site.road(self.site.rsu(rsu_id).road_id)
        d_perp = min(perpendicular_offset(antenna, lane.center_offset_m, self.site.vehicle_tag_height_m)
                     for lane in road.lanes)
        r = range_m if range_m is not None else antenna.max_range_m
        along = math.sqrt(max(0.0, 1.0 - (d_perp / max(r, d_perp)) ** 2))
        facing_oncoming = math.cos(math.radians(antenna.yaw_deg)) * road.lanes[0].direction < 0
        return (-1.0 if facing_oncoming else 1.0) * velocity.speed_mps * along

    def _on_read(self, rsu_id: str, read: TagRead) -> list[Output]:
        antenna = self._antenna(rsu_id, read.antenna_id)
        if antenna is None:
            return self.reject("unknown_antenna", f"{rsu_id}/{read.antenna_id}")
        key = (rsu_id, read.antenna_id, read.epc)
        if read.time_s <= self._last_read_time.get(key, -math.inf):
            return self.reject("out_of_order", f"read {read.epc} t={read.time_s}")
        self._last_read_time[key] = read.time_s
        ranger = self._rangers.get(key)
        if ranger is None:
            params = self.thesis
            if antenna.phase_offset_slope_rad_per_hz:
                params = ThesisParams(**{**params.__dict__, "offset_slope_rad_per_hz": antenna.phase_offset_slope_rad_per_hz})
            ranger = self._rangers[key] = ThesisRanger(params)
        radial = self._radial_velocity(rsu_id, antenna, read.epc, read.time_s, ranger.current_range_m)
        result = ranger.update(read.time_s, read.frequency_hz, read.phase_rad, radial or 0.0)
        if result is None:
            return []
        quality = []
        if result.warming_up:
            quality.append(RangeQuality.WARMING_UP)
        if radial is None:
            quality.append(RangeQuality.NO_VELOCITY)
        if result.raw_range_m is None:
            quality.append(RangeQuality.COASTING)
        if not quality:
            quality.append(RangeQuality.OK)
        self.estimates += 1
        return [Output("range", {"rsu": rsu_id, "antenna": read.antenna_id, "epc": read.epc}, RangeEstimate(
            rsu_id=rsu_id, antenna_id=read.antenna_id, epc=read.epc, time_s=read.time_s,
            range_m=result.range_m, sigma_m=result.sigma_m, range_rate_mps=result.range_rate_mps,
            raw_range_m=result.raw_range_m, method=self.method, reads_used=result.pairs_used,
            quality=quality))]

    def diagnostics(self) -> dict[str, float | int | str]:
        return {"estimates": self.estimates, "tags_tracked": len(self._rangers), "method": self.method}
