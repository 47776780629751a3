"""What every ranging method offers the ranging core: one read and its context in, one range
estimate (or nothing yet) out. The multi-frequency estimator and the thesis method both
implement ``Ranger``; the core turns an ``Estimate`` into the published ``RangeEstimate``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from rfidnav.schemas.messages import RangeQuality
from rfidnav.services.ranging.model import MotionPrior


@dataclass(frozen=True)
class PhaseRead:
    """One tag read as ranging sees it, in physical units."""

    time_s: float
    frequency_hz: float
    phase_rad: float
    rssi_dbm: float | None
    doppler_hz: float | None


@dataclass(frozen=True)
class ReadContext:
    """What the site and the velocity reports say around one read."""

    motion: MotionPrior
    range_limits_m: tuple[float, float]  # the ranges the estimate may take
    max_range_m: float  # the antenna's read range


@dataclass(frozen=True)
class Estimate:
    range_m: float
    sigma_m: float
    range_rate_mps: float
    reads_used: int
    flags: tuple[RangeQuality, ...]  # warming up, ambiguous, coasting: anything but ok / no velocity
    used_velocity: bool  # whether an injected speed entered this estimate
    raw_range_m: float | None = None  # the thesis method's unfiltered range
    lane_index: int | None = None  # index into the motion prior's lane offsets
    lane_probability: float | None = None
    along_road_m: float | None = None  # a moving tag's s minus the antenna's s, where the estimator has it
    along_sigma_m: float | None = None


class Ranger(Protocol):
    #: whether an estimate made without injected speed may still be flagged ok
    ok_without_velocity: bool

    @property
    def last_range_m(self) -> float | None: ...

    def estimate(self, read: PhaseRead, context: ReadContext) -> Estimate | None: ...
