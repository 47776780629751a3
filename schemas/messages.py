"""Pydantic models for every message on the rfidnav bus.

Every model carries a stable schema name and version (``SCHEMA_NAME``); payloads are JSON
(zenoh encoding ``application/json;schema=<name>``) so any tool in any language can read them.
Non-finite floats are refused at validation: NaN never crosses a service boundary.
"""

from __future__ import annotations

import hashlib
import math
from enum import Enum
from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

EPC_PATTERN = r"^[0-9a-f]{4,64}$"
# Every time on the bus is seconds on the common time base (sim time from 0, Unix time, or a
# user's recording's own zero): within +-MAX_TIME_S (2100), so a nanosecond time stamp always fits
# 64 bits. An unbounded time_s of 1e11 passed every schema and crashed the recorder.
MAX_TIME_S = 4_102_444_800.0  # 2100-01-01T00:00:00Z


class Message(BaseModel):
    """Base of every bus message: strict JSON, finite numbers, a schema name and version."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)
    SCHEMA_NAME: ClassVar[str] = "rfidnav.Message"
    SCHEMA_VERSION: ClassVar[int] = 1

    @classmethod
    def schema_id(cls) -> str:
        return f"{cls.SCHEMA_NAME}.v{cls.SCHEMA_VERSION}"


class TagRead(Message):
    """One singulation of one tag by one reader antenna, in physical units."""

    SCHEMA_NAME: ClassVar[str] = "rfidnav.TagRead"
    reader_id: str
    antenna_id: int = Field(ge=1, le=65535)
    epc: str = Field(pattern=EPC_PATTERN, description="EPC as lower-case hex")
    reader_time_us: int = Field(ge=0, description="reader's FirstSeenTimestampUTC, microseconds")
    host_time_s: float = Field(
        ge=-MAX_TIME_S, le=MAX_TIME_S, description="gateway time when the read was received, seconds"
    )
    time_s: float = Field(
        ge=-MAX_TIME_S, le=MAX_TIME_S, description="read time on the common time base, seconds (monotonic per reader)"
    )
    channel_index: int = Field(ge=1, description="1-based index into the reader's hop table")
    frequency_hz: float = Field(ge=1e6, le=1e11, description="carrier frequency (UHF RFID: 860-960 MHz)")
    phase_rad: float = Field(ge=0.0, lt=2 * math.pi, description="reported RF phase, radians in [0, 2pi)")
    peak_rssi_dbm: float = Field(ge=-200.0, le=50.0)
    doppler_hz: float | None = Field(default=None, ge=-1e4, le=1e4)
    user_memory: list[int] | None = Field(default=None, description="user-memory words (u16) read by an AccessSpec")
    phase_missing: bool | None = Field(
        default=None, description="true: the reader reported no RF phase (phase_rad is meaningless; not ranged)"
    )

    @field_validator("user_memory")
    @classmethod
    def _words_are_u16(cls, words: list[int] | None) -> list[int] | None:
        if words and (min(words) < 0 or max(words) > 0xFFFF):
            raise ValueError("user memory words must be 16-bit unsigned")
        return words


class VelocitySource(str, Enum):
    TAG_MEMORY = "tag_memory"
    V2X = "v2x"


class VehicleOdometry(Message):
    """The vehicle's own speed measurement (wheel speed / CAN), as the vehicle computer sees it."""

    SCHEMA_NAME: ClassVar[str] = "rfidnav.VehicleOdometry"
    vehicle_id: str
    time_s: float = Field(ge=-MAX_TIME_S, le=MAX_TIME_S)
    speed_mps: float = Field(ge=-100.0, le=100.0, description="speed along the direction of travel")
    speed_sigma_mps: float = Field(gt=0.0, le=100.0)


class TagMemoryWrite(Message):
    """Words the vehicle writes (over SPI) into its EM4325 tag's user memory."""

    SCHEMA_NAME: ClassVar[str] = "rfidnav.TagMemoryWrite"
    vehicle_id: str
    epc: str = Field(pattern=EPC_PATTERN)
    time_s: float = Field(ge=-MAX_TIME_S, le=MAX_TIME_S)
    word_offset: int = Field(ge=0, le=255)
    words: list[int] = Field(min_length=1, max_length=32)


class VelocityReport(Message):
    """Vehicle speed along the road, delivered through the tag's user memory or V2X."""

    SCHEMA_NAME: ClassVar[str] = "rfidnav.VelocityReport"
    vehicle_id: str
    epc: str = Field(pattern=EPC_PATTERN)
    time_s: float = Field(ge=-MAX_TIME_S, le=MAX_TIME_S, description="time the speed was measured on the vehicle")
    speed_mps: float = Field(ge=-100.0, le=100.0)
    speed_sigma_mps: float = Field(gt=0.0, le=100.0)
    source: VelocitySource
    sequence: int = Field(ge=0)
    key_id: int | None = Field(default=None, ge=0, le=15, description="the vehicle key that signed it (V2X)")
    mac: str | None = Field(default=None, pattern="^[0-9a-f]{32}$", description="HMAC-SHA256/128 of the report (V2X)")


class RangeQuality(str, Enum):
    OK = "ok"
    WARMING_UP = "warming_up"
    AMBIGUOUS = "ambiguous"
    NO_VELOCITY = "no_velocity"
    COASTING = "coasting"


class RangeEstimate(Message):
    """Distance from one roadside antenna to one tag."""

    SCHEMA_NAME: ClassVar[str] = "rfidnav.RangeEstimate"
    rsu_id: str
    antenna_id: int
    epc: str = Field(pattern=EPC_PATTERN)
    time_s: float = Field(ge=-MAX_TIME_S, le=MAX_TIME_S)
    range_m: float = Field(ge=0.0, le=1e5)
    sigma_m: float = Field(gt=0.0, le=1e7)
    range_rate_mps: float | None = None
    raw_range_m: float | None = Field(default=None, description="unfiltered estimate of this read")
    method: str
    reads_used: int = Field(ge=0)
    quality: list[RangeQuality] = Field(default_factory=list)
    lane: int | None = Field(default=None, description="the lane the estimator's best hypothesis is in, if it has one")
    lane_probability: float | None = Field(
        default=None, ge=0.0, le=1.0, description="the estimator's posterior probability of that lane"
    )
    along_road_m: float | None = Field(
        default=None,
        ge=-1e5,
        le=1e5,
        description="where the estimator puts a moving tag along the road: its s minus the antenna's s, m",
    )
    along_sigma_m: float | None = Field(default=None, gt=0.0, le=1e7, description="1-sigma of along_road_m")


class GeodeticPosition(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)
    latitude_deg: float = Field(ge=-90, le=90)
    longitude_deg: float = Field(ge=-180, le=180)
    altitude_m: float


class FusedTrack(Message):
    """One tagged vehicle tracked in road coordinates by the roadside fusion service."""

    SCHEMA_NAME: ClassVar[str] = "rfidnav.FusedTrack"
    track_id: str
    epc: str = Field(pattern=EPC_PATTERN)
    vehicle_id: str | None = None
    time_s: float = Field(ge=-MAX_TIME_S, le=MAX_TIME_S)
    road_id: int
    lane: int
    lane_probability: float = Field(ge=0.0, le=1.0)
    s_m: float = Field(description="along-road position")
    speed_mps: float
    covariance: list[list[float]] = Field(description="2x2 covariance of [s_m, speed_mps]")
    position: GeodeticPosition
    coasting: bool = False
    updates: int = Field(ge=0)
    handed_over_from: str | None = Field(
        None, description="the neighbouring RSU whose track of the vehicle this one was started from"
    )


class LanePosition(Message):
    """The vehicle's own lane-level position from RFID-ANS road tags."""

    SCHEMA_NAME: ClassVar[str] = "rfidnav.LanePosition"
    vehicle_id: str
    time_s: float = Field(ge=-MAX_TIME_S, le=MAX_TIME_S)
    road_id: int
    lane: int
    direction: int = Field(ge=0, le=7, description="3-bit lane direction code of the road tag")
    s_m: float
    error_bound_m: float = Field(ge=0.0)
    speed_mps: float
    last_tag_epc: str | None = None
    lane_change: bool = False
    source: Literal["road_tag", "dead_reckoning", "rsu_track"] = "road_tag"


class ReadCommand(Message):
    """What the lane-positioning scheduler asks of the bumper reader: nothing (``reading``
    false), a search (an attempt every ``attempt_spacing_m`` of travel), or, once the vehicle
    knows where it is and the next tag of the map is due, the planned attempts' start times
    (``attempt_times_s``, on the same clock as ``time_s``; they replace any earlier plan, and no
    search attempts are made while a plan is in force)."""

    SCHEMA_NAME: ClassVar[str] = "rfidnav.ReadCommand"
    vehicle_id: str
    time_s: float = Field(ge=-MAX_TIME_S, le=MAX_TIME_S)
    reading: bool
    attempt_spacing_m: float = Field(ge=0.0)
    attempt_times_s: list[float] = Field(default_factory=list, max_length=64)
    target_epc: str | None = Field(None, pattern=EPC_PATTERN, description="the map tag the plan aims at")
    attempt_period_s: float | None = Field(
        None, gt=0.0, le=3600.0, description="a search's attempt spacing as time at the current speed"
    )
    attempt_duration_s: float | None = Field(
        None, gt=0.0, le=10.0, description="how long one attempt keeps the reader inventorying (eq. 17's T)"
    )


class ReadAttempt(Message):
    """One read attempt the bumper reader made (a timed ROSpec that ran), as its gateway saw it:
    when it started on the common time base, how long it ran, and the tags it read (none: the
    attempt failed). Planned attempts and search attempts alike."""

    SCHEMA_NAME: ClassVar[str] = "rfidnav.ReadAttempt"
    vehicle_id: str
    reader_id: str
    time_s: float = Field(ge=-MAX_TIME_S, le=MAX_TIME_S, description="the attempt's start")
    duration_s: float = Field(ge=0.0, le=3600.0)
    epcs: list[str] = Field(default_factory=list, max_length=64, description="tags read during the attempt")
    planned: bool = Field(description="part of a plan aimed at a map tag (false: a search attempt)")
    target_epc: str | None = Field(None, pattern=EPC_PATTERN)


class ServiceHealth(Message):
    SCHEMA_NAME: ClassVar[str] = "rfidnav.ServiceHealth"
    service: str
    instance: str
    host_time_s: float = Field(ge=-MAX_TIME_S, le=MAX_TIME_S)
    uptime_s: float = Field(ge=0.0, le=MAX_TIME_S)
    state: Literal["starting", "running", "degraded", "stopping"]
    received: dict[str, int] = Field(default_factory=dict)
    published: dict[str, int] = Field(default_factory=dict)
    rejected: dict[str, int] = Field(default_factory=dict, description="rejections by reason")
    dropped: int = 0
    last_input_time_s: float | None = Field(default=None, ge=-MAX_TIME_S, le=MAX_TIME_S)
    detail: dict[str, float | int | str] = Field(default_factory=dict)


class InputJournal(Message):
    """The order in which one service instance handed its inputs to its core, for deterministic
    replay: the recorder and the service receive interleaved topics in slightly different
    orders, and a core with two inputs (reads and speeds, ranges and speeds) depends on theirs."""

    SCHEMA_NAME: ClassVar[str] = "rfidnav.InputJournal"
    service: str
    instance: str
    first_index: int = Field(ge=0, description="position of entries[0] in the instance's whole input sequence")
    entries: list[str] = Field(description="input_digest(key, payload) of each input, in the order consumed")


def input_digest(key: str, payload: bytes) -> str:
    """What identifies one bus message in a journal and in a recording: 64 bits of BLAKE2b over
    its key and payload (messages carry their time and sequence, so distinct ones differ)."""
    return hashlib.blake2b(key.encode() + b"\0" + payload, digest_size=8).hexdigest()


class VehicleTruth(Message):
    """Simulator ground truth for one vehicle, so accuracy can be computed from a recording alone."""

    SCHEMA_NAME: ClassVar[str] = "rfidnav.VehicleTruth"
    vehicle_id: str
    epc: str = Field(pattern=EPC_PATTERN)
    time_s: float = Field(ge=-MAX_TIME_S, le=MAX_TIME_S)
    road_id: int
    lane: int
    s_m: float
    lateral_m: float
    speed_mps: float
    accel_mps2: float
    ranges_m: dict[str, float] = Field(default_factory=dict, description="true range per '<rsu>/<antenna>'")
    position: GeodeticPosition


class SimStatus(Message):
    SCHEMA_NAME: ClassVar[str] = "rfidnav.SimStatus"
    scenario: str
    seed: int
    time_s: float = Field(ge=-MAX_TIME_S, le=MAX_TIME_S)
    duration_s: float
    finished: bool
    reads_generated: int
    # the host clock when the live simulator sent this, and its pace: what maps simulated time to
    # wall-clock time (Foxglove's message time stamps must line up with the recording's log time)
    wall_time_s: float | None = Field(default=None, ge=0.0, le=MAX_TIME_S, description="host clock, Unix s")
    speed: float | None = Field(default=None, ge=0.0, le=1000.0, description="sim s per wall s; 0: unpaced")
    bumper_tags_passed: dict[str, list[str]] | None = Field(
        default=None,
        max_length=10_000,
        description="in the finished status: per vehicle, the map tags its bumper antenna passed in reach",
    )


class RawTagReport(BaseModel):
    """A tag report in reader units, exactly the fields an LLRP TagReportData carries."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)
    antenna_id: int
    epc: str
    first_seen_us: int
    channel_index: int
    phase_raw: int = Field(description="Impinj RFPhaseAngle, 0..4095 for 0..2pi")
    rssi_centi_dbm: int = Field(description="Impinj PeakRSSI, dBm x 100")
    doppler_raw: int | None = Field(default=None, description="Impinj RFDopplerFrequency, Hz x 16")
    user_memory: list[int] | None = None


class SimReaderReport(Message):
    """What the simulated reader's air interface produced in one step (the sim-mode reader link)."""

    SCHEMA_NAME: ClassVar[str] = "rfidnav.SimReaderReport"
    reader_id: str
    time_s: float = Field(ge=-MAX_TIME_S, le=MAX_TIME_S)
    reports: list[RawTagReport]


class _Foxglove(BaseModel):
    # what we send always carries every field (none of these defaults to None), and Foxglove's
    # schemas require them: the serialization schema says so
    model_config = ConfigDict(
        extra="forbid", allow_inf_nan=False, frozen=True, json_schema_serialization_defaults_required=True
    )


class FoxgloveTime(_Foxglove):
    """Foxglove's ``time``: whole seconds and nanoseconds since the Unix epoch."""

    sec: int = Field(ge=0)
    nsec: int = Field(ge=0, le=999_999_999)

    @classmethod
    def of(cls, time_s: float) -> FoxgloveTime:
        """(Foxglove's time cannot be before the epoch: earlier times are clamped to it.)"""
        if time_s <= 0:
            return cls(sec=0, nsec=0)
        sec = math.floor(time_s)
        nsec = int(round((time_s - sec) * 1e9))
        return cls(sec=sec + 1, nsec=0) if nsec >= 1_000_000_000 else cls(sec=sec, nsec=nsec)


class FoxgloveVector3(_Foxglove):
    x: float
    y: float
    z: float


class FoxgloveKeyValue(_Foxglove):
    key: str
    value: str


class LocationFix(BaseModel):
    """Foxglove's well-known foxglove.LocationFix (map panel), derived from fused tracks. The
    fields and their bounds follow Foxglove's published schema (@foxglove/schemas 2.1.0), which
    ``tests/test_foxglove.py`` validates every fix of a run against."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)
    SCHEMA_NAME: ClassVar[str] = "foxglove.LocationFix"
    SCHEMA_VERSION: ClassVar[int] = 1
    timestamp: FoxgloveTime
    frame_id: str
    latitude: float
    longitude: float
    altitude: float
    position_covariance: list[float] = Field(min_length=9, max_length=9)
    position_covariance_type: int = Field(ge=0, le=3)
    heading: float | None = Field(default=None, description="yaw, radians clockwise from north")
    velocity: FoxgloveVector3 | None = Field(default=None, description="east-north-up, m/s")
    # unique keys: which track this is, and rfidnav's own time stamp (simulated time in a sim run)
    metadata: list[FoxgloveKeyValue] = Field(default_factory=list)

    @classmethod
    def schema_id(cls) -> str:
        return cls.SCHEMA_NAME


class FoxgloveQuaternion(_Foxglove):
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    w: float = 1.0

    @classmethod
    def about_z(cls, angle_rad: float) -> FoxgloveQuaternion:
        return cls(z=math.sin(angle_rad / 2), w=math.cos(angle_rad / 2))


class FoxglovePose(_Foxglove):
    position: FoxgloveVector3
    orientation: FoxgloveQuaternion = Field(default_factory=FoxgloveQuaternion)


class FoxgloveColor(_Foxglove):
    r: float = Field(ge=0.0, le=1.0)
    g: float = Field(ge=0.0, le=1.0)
    b: float = Field(ge=0.0, le=1.0)
    a: float = Field(ge=0.0, le=1.0)


class FoxgloveCube(_Foxglove):
    pose: FoxglovePose
    size: FoxgloveVector3
    color: FoxgloveColor


class FoxgloveCylinder(_Foxglove):
    pose: FoxglovePose
    size: FoxgloveVector3
    bottom_scale: float = 1.0
    top_scale: float = 1.0
    color: FoxgloveColor


class FoxgloveLine(_Foxglove):
    type: int = Field(ge=0, le=2)  # 0 line strip, 1 line loop, 2 line list
    pose: FoxglovePose
    thickness: float = Field(ge=0.0)
    scale_invariant: bool = False
    points: list[FoxgloveVector3]
    color: FoxgloveColor
    colors: list[FoxgloveColor] = Field(default_factory=list)
    indices: list[int] = Field(default_factory=list)


class FoxgloveText(_Foxglove):
    pose: FoxglovePose
    billboard: bool = True
    font_size: float = Field(gt=0.0)
    scale_invariant: bool = True
    color: FoxgloveColor
    text: str


class FoxgloveDuration(_Foxglove):
    sec: int
    nsec: int = Field(ge=0, le=999_999_999)


class FoxgloveSceneEntity(_Foxglove):
    timestamp: FoxgloveTime
    frame_id: str
    id: str
    lifetime: FoxgloveDuration = Field(default_factory=lambda: FoxgloveDuration(sec=0, nsec=0))  # 0: forever
    frame_locked: bool = True
    metadata: list[FoxgloveKeyValue] = Field(default_factory=list)
    arrows: list[dict[str, Any]] = Field(default_factory=list, max_length=0)
    cubes: list[FoxgloveCube] = Field(default_factory=list)
    spheres: list[dict[str, Any]] = Field(default_factory=list, max_length=0)
    cylinders: list[FoxgloveCylinder] = Field(default_factory=list)
    lines: list[FoxgloveLine] = Field(default_factory=list)
    triangles: list[dict[str, Any]] = Field(default_factory=list, max_length=0)
    texts: list[FoxgloveText] = Field(default_factory=list)
    models: list[dict[str, Any]] = Field(default_factory=list, max_length=0)


class SceneUpdate(_Foxglove):
    """Foxglove's foxglove.SceneUpdate (3D panel): the road, its lanes, the RSU antennas with
    their beams, and the tracked vehicles with their along-road uncertainty."""

    SCHEMA_NAME: ClassVar[str] = "foxglove.SceneUpdate"
    deletions: list[dict[str, Any]] = Field(default_factory=list, max_length=0)
    entities: list[FoxgloveSceneEntity]

    @classmethod
    def schema_id(cls) -> str:
        return cls.SCHEMA_NAME


class FrameTransform(_Foxglove):
    """Foxglove's foxglove.FrameTransform: where a road's frame (x along +s, y to the left, z up)
    sits in the site's local east-north-up frame ``map``."""

    SCHEMA_NAME: ClassVar[str] = "foxglove.FrameTransform"
    timestamp: FoxgloveTime
    parent_frame_id: str
    child_frame_id: str
    translation: FoxgloveVector3
    rotation: FoxgloveQuaternion

    @classmethod
    def schema_id(cls) -> str:
        return cls.SCHEMA_NAME


ALL_MODELS: tuple[type[BaseModel], ...] = (
    TagRead,
    VehicleOdometry,
    TagMemoryWrite,
    VelocityReport,
    RangeEstimate,
    FusedTrack,
    LanePosition,
    ReadCommand,
    ReadAttempt,
    ServiceHealth,
    InputJournal,
    VehicleTruth,
    SimStatus,
    SimReaderReport,
    LocationFix,
    SceneUpdate,
    FrameTransform,
)
