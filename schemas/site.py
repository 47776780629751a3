"""Site files: road geometry, RSU antenna poses and the RFID-ANS road-tag layout.

One site file drives both the simulator and the services, so the world the simulator builds is
exactly the one the estimators assume. Units are metres and degrees; lateral offsets are
positive to the left of the road's +s direction.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, model_validator
from pyproj import Geod

from rfidnav.schemas.messages import GeodeticPosition
from rfidnav.schemas.road_tag import RoadTag

FEET = 0.3048


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class GeodeticOrigin(_Strict):
    latitude_deg: float = Field(ge=-90, le=90)
    longitude_deg: float = Field(ge=-180, le=180)
    altitude_m: float = 0.0


class Lane(_Strict):
    index: int = Field(ge=0, le=255)
    center_offset_m: float = Field(description="lateral offset of the lane centre from the road line")
    width_m: float = Field(gt=0)
    direction: Literal[1, -1] = Field(1, description="+1: traffic moves towards +s")
    direction_code: int = Field(0, ge=0, le=7, description="3-bit RFID-ANS lane direction")


class RoadVertex(_Strict):
    latitude_deg: float = Field(ge=-90, le=90)
    longitude_deg: float = Field(ge=-180, le=180)


@dataclass(frozen=True)
class RoadSegment:
    """One straight (geodesic) piece of a road's centre line, from station ``start_s_m`` on."""

    start_s_m: float
    latitude_deg: float
    longitude_deg: float
    azimuth_deg: float  # of +s where the segment starts, clockwise from north
    # the segment's start and direction in the road's own plane (the 3-D scene's road frame:
    # x along the first segment's geodesic, y to its left), where it is drawn
    plane_x_m: float
    plane_y_m: float
    plane_turn_rad: float  # +s against the frame's x axis, counter-clockwise

    def plane_xy(self, s_m: float, lateral_m: float) -> tuple[float, float]:
        """A road point of this segment in the road frame's plane."""
        c, n = math.cos(self.plane_turn_rad), math.sin(self.plane_turn_rad)
        ds = s_m - self.start_s_m
        return self.plane_x_m + ds * c - lateral_m * n, self.plane_y_m + ds * n + lateral_m * c


class Road(_Strict):
    road_id: int = Field(ge=0, le=2047, description="11-bit RFID-ANS road name")
    name: str
    length_m: float = Field(gt=0)
    heading_deg: float = Field(description="azimuth of +s at the origin, degrees clockwise from north")
    origin: GeodeticOrigin
    lanes: list[Lane] = Field(min_length=1)
    vertices: list[RoadVertex] = Field(
        default_factory=list,
        description="where the centre line bends: WGS84 points it passes through after the origin, in order "
        "(straight geodesic segments between them, and on past the last); none: one geodesic at heading_deg",
    )
    _segments_cache: tuple[tuple[int, float, int, int], tuple[RoadSegment, ...]] | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _vertices_agree(self) -> Road:
        if self.vertices:
            first = self.vertices[0]
            azimuth, _, _ = _WGS84.inv(
                self.origin.longitude_deg, self.origin.latitude_deg, first.longitude_deg, first.latitude_deg
            )
            off = (azimuth - self.heading_deg + 180.0) % 360.0 - 180.0
            if abs(off) > 0.5:
                raise ValueError(
                    f"road {self.road_id}: heading_deg {self.heading_deg:g} disagrees with the azimuth "
                    f"{azimuth % 360.0:.2f} from the origin to its first vertex"
                )
        return self

    @property
    def segments(self) -> tuple[RoadSegment, ...]:
        """The centre line's straight pieces, the first leaving the origin at ``heading_deg``.
        (Cached by the geometry; on the model only with the very objects it was made from:
        ``model_copy`` carries private state over to a copy with another origin, heading or
        vertices, whose key then differs. Fusion asks 3-4 times a range: the tuple built to
        look the geometry up cost it 12 us a range at 100 tags.)"""
        key = (id(self.origin), self.heading_deg, id(self.vertices), len(self.vertices))
        private = self.__pydantic_private__  # (read directly: pydantic's __getattr__ took 1.8 us)
        assert private is not None
        cached: tuple[tuple[int, float, int, int], tuple[RoadSegment, ...]] | None = private["_segments_cache"]
        if cached is not None and cached[0] == key:
            return cached[1]
        vertices = tuple((v.latitude_deg, v.longitude_deg) for v in self.vertices)
        segments = _road_segments(self.origin.latitude_deg, self.origin.longitude_deg, self.heading_deg, vertices)
        private["_segments_cache"] = (key, segments)
        return segments

    def segment_at(self, s_m: float) -> RoadSegment:
        """The straight piece holding station ``s`` (the first one before the origin too)."""
        segments = self.segments
        chosen = segments[0]
        for segment in segments[1:]:
            if segment.start_s_m > s_m:
                break
            chosen = segment
        return chosen

    def straight_around(self, s_m: float, reach_m: float) -> bool:
        """Whether the road is one straight piece from ``s - reach`` to ``s + reach``."""
        return self.segment_at(s_m - reach_m) is self.segment_at(s_m + reach_m)

    def heading_at(self, s_m: float) -> float:
        """Azimuth of +s at station ``s``, degrees clockwise from north."""
        segment = self.segment_at(s_m)
        return _segment_point(segment, s_m - segment.start_s_m, 0.0)[2]

    def lane(self, index: int) -> Lane:
        for lane in self.lanes:
            if lane.index == index:
                return lane
        raise KeyError(f"road {self.road_id} has no lane {index}")

    def lane_at(self, lateral_m: float) -> int:
        return min(self.lanes, key=lambda ln: abs(ln.center_offset_m - lateral_m)).index

    def to_geodetic(self, s_m: float, lateral_m: float, height_m: float = 0.0) -> GeodeticPosition:
        """WGS84 position of a road point: the road line is the geodesic leaving the origin at
        ``heading_deg`` (and, past each vertex, the geodesic to the next), ``s`` the distance along
        it and ``lateral`` the distance along the geodesic at right angles to it there (positive to
        the left of +s), both on the ellipsoid, computed with pyproj (Karney's geodesics,
        nanometre-exact over any road)."""
        segment = self.segment_at(s_m)
        lon, lat, _ = _segment_point(segment, s_m - segment.start_s_m, lateral_m)
        return GeodeticPosition(latitude_deg=lat, longitude_deg=lon, altitude_m=self.origin.altitude_m + height_m)

    def from_geodetic(self, latitude_deg: float, longitude_deg: float) -> tuple[float, float]:
        """(s, lateral) of a geodetic point, the inverse of ``to_geodetic``: on the straight piece
        whose stations hold the point's foot, the nearest such. Beside a vertex a bend covers the
        inside twice (closer than |lateral| tan(turn / 2) to the vertex, a point is beside both
        pieces: the nearer one is taken) and leaves a wedge outside (the nearer piece's end)."""
        best: tuple[float, float, float] | None = None
        for index, segment in enumerate(self.segments):
            along, lateral_m = _straight_from_geodetic(segment, latitude_deg, longitude_deg)
            s_m = segment.start_s_m + along
            low = segment.start_s_m if index > 0 else -math.inf
            high = self.segments[index + 1].start_s_m if index + 1 < len(self.segments) else math.inf
            outside = max(low - s_m, s_m - high, 0.0)
            score = abs(lateral_m) + outside
            if best is None or score < best[0]:
                best = (score, s_m, lateral_m)
        assert best is not None
        return best[1], best[2]


@lru_cache(maxsize=256)
def _road_segments(
    latitude_deg: float, longitude_deg: float, heading_deg: float, vertices: tuple[tuple[float, float], ...]
) -> tuple[RoadSegment, ...]:
    """A road's straight pieces from its origin, heading and vertices (``Road.segments``)."""
    lon, lat = longitude_deg, latitude_deg
    first = RoadSegment(0.0, lat, lon, heading_deg, 0.0, 0.0, 0.0)
    segments = [first]
    start_s = 0.0
    for index, vertex in enumerate(vertices):
        previous = segments[-1]
        _, back, length = _WGS84.inv(previous.longitude_deg, previous.latitude_deg, vertex[1], vertex[0])
        start_s += length
        if index + 1 < len(vertices):
            after = vertices[index + 1]
            azimuth, _, _ = _WGS84.inv(vertex[1], vertex[0], after[1], after[0])
        else:
            azimuth = back + 180.0  # on past the last vertex as the last piece arrived
        # where it starts and which way it runs, in the first segment's geodesic coordinates
        x, y = _straight_from_geodetic(first, vertex[0], vertex[1])
        ahead_lon, ahead_lat, _ = _WGS84.fwd(vertex[1], vertex[0], azimuth, 10.0)
        ax, ay = _straight_from_geodetic(first, ahead_lat, ahead_lon)
        turn = math.atan2(ay - y, ax - x)
        segments.append(RoadSegment(start_s, vertex[0], vertex[1], azimuth, x, y, turn))
    return tuple(segments)


def _segment_point(segment: RoadSegment, along_m: float, lateral_m: float) -> tuple[float, float, float]:
    """(longitude, latitude, the road's azimuth there) of the point ``along_m`` down a segment's
    geodesic and ``lateral_m`` to its left, along the geodesic at right angles to it."""
    lon, lat, back = _WGS84.fwd(segment.longitude_deg, segment.latitude_deg, segment.azimuth_deg, along_m)
    heading = float((back + 180.0) % 360.0)
    if lateral_m:
        lon, lat, _ = _WGS84.fwd(lon, lat, heading - 90.0, lateral_m)  # turned to the left
    return lon, lat, heading


def _straight_from_geodetic(segment: RoadSegment, latitude_deg: float, longitude_deg: float) -> tuple[float, float]:
    """(distance along, lateral) of a point against one segment's geodesic, extended both ways:
    a local flat guess, then Newton steps on the ellipsoid until the point is matched to well
    under a millimetre."""
    lon0, lat0, az0 = segment.longitude_deg, segment.latitude_deg, segment.azimuth_deg
    azimuth, _, distance = _WGS84.inv(lon0, lat0, longitude_deg, latitude_deg)
    turn = math.radians(azimuth - az0)
    s_m, lateral_m = distance * math.cos(turn), -distance * math.sin(turn)
    for _ in range(8):
        lon, lat, heading = _segment_point(segment, s_m, lateral_m)
        az, _, miss = _WGS84.inv(lon, lat, longitude_deg, latitude_deg)
        if miss < 1e-5:
            break
        # the road frame is locally a rotation of east/north: step along it
        turn = math.radians(az - heading)
        s_m += miss * math.cos(turn)
        lateral_m -= miss * math.sin(turn)
    return s_m, lateral_m


_WGS84 = Geod(ellps="WGS84")


class ReaderConnection(_Strict):
    host: str = "127.0.0.1"
    port: int = Field(5084, ge=1, le=65535)
    # LLRP 1.0.1 has no report timeout: a reader holds reads until N have come, so N > 1 delays a
    # slow pass's reads until later reads arrive (or for good, if none do). 1 reports each read
    # at once; raise it only for a reader seeing thousands of reads a second.
    report_every_n: int = Field(
        1, ge=1, le=65535, description="tag reports per RO_ACCESS_REPORT (the reader holds reads until N)"
    )
    tx_power_dbm: float | None = Field(None, description="transmit power; None leaves the reader's own setting")
    user_memory_words: int = Field(8, ge=0, le=32, description="EM4325 words read per singulation")


class Antenna(_Strict):
    antenna_id: int = Field(ge=1, le=65535)
    s_m: float
    lateral_m: float
    height_m: float = Field(gt=0)
    yaw_deg: float = Field(180.0, description="boresight relative to +s; 180 faces oncoming +s traffic")
    down_tilt_deg: float | None = Field(
        None,
        ge=0,
        le=90,
        description="boresight below horizontal (a gantry antenna over the lane looks down, 90: straight "
        "down); None: the beam pattern is taken in the road plane, as for a pole-mounted antenna aimed "
        "along or across the road",
    )
    beamwidth_deg: float = Field(63.0, gt=0, le=180)
    max_range_m: float = Field(50.0, gt=0)
    phase_offset_slope_rad_per_hz: float = Field(0.0, description="calibrated slope m of thesis eq. 2.7")
    phase_offset_calibrated: bool = Field(
        False,
        description="the slope above is known (measured, or an emulated reader's zero); otherwise ranging without "
        "a calibration file counts the slope's spread across readers and cables in every sigma",
    )
    ground_reflection: float = Field(
        0.0,
        ge=-1,
        le=1,
        description="calibrated two-ray ground reflection "
        "coefficient Gamma (`rfidnav calibrate --site`); 0: free space",
    )


class Rsu(_Strict):
    rsu_id: str = Field(pattern=r"^[A-Za-z0-9_\-]+$")
    road_id: int
    reader: ReaderConnection = ReaderConnection()
    antennas: list[Antenna] = Field(min_length=1)

    @property
    def reader_id(self) -> str:
        return f"{self.rsu_id}-reader"


class RoadTagLayout(_Strict):
    road_id: int
    lanes: list[int] = Field(min_length=1)
    first_s_m: float = 0.0
    spacings_m: list[float] = Field(default=[18 * FEET, 36 * FEET], min_length=1)
    switch_every: int = Field(50, ge=1, description="tags between spacing changes")
    count: int = Field(ge=1, le=65535)
    deployment_error_max_m: float = Field(0.0, ge=0)

    def nominal_positions(self) -> list[float]:
        positions, s = [], self.first_s_m
        for i in range(self.count):
            positions.append(s)
            s += self.spacings_m[(i // self.switch_every) % len(self.spacings_m)]
        return positions


def read_area_edges(height: Any, read_angle_rad: Any, pitch_rad: Any) -> tuple[Any, Any, Any]:
    """RFID-ANS read area of a reader antenna at height h, read angle alpha, pitch theta (floats
    or numpy arrays, any length unit): (rear edge, front edge, width), the edges along the road
    relative to the antenna's foot point. Eq. (1) is front - rear, eq. (2) the width."""
    half_gap = (np.pi - read_angle_rad) / 2
    rear = -height / np.tan(half_gap + pitch_rad)
    front = height / np.tan(half_gap - pitch_rad)
    width = 2 * height * np.tan(read_angle_rad / 2)
    return rear, front, width


class BumperReaderDesign(_Strict):
    """The RFID-ANS reader geometry and link budget (supplement section 5 defaults)."""

    height_m: float = Field(1.23 * FEET, gt=0)
    read_angle_deg: float = Field(141.3, gt=0, lt=180)
    pitch_deg: float = 6.7
    data_bits: int = Field(64, gt=0)
    tag_rate_bps: float = Field(256_000, gt=0)
    loss_ratio: float = Field(0.01, gt=0, le=1)

    @cached_property
    def read_area(self) -> tuple[float, float, float]:
        """(rear edge, front edge, width) of the read area, metres (``read_area_edges``)."""
        rear, front, width = read_area_edges(
            self.height_m, math.radians(self.read_angle_deg), math.radians(self.pitch_deg)
        )
        return float(rear), float(front), float(width)

    @property
    def attempt_time_s(self) -> float:
        """T_min / delta: contact time an attempt needs (eqs. 3 and 17)."""
        return self.data_bits / self.tag_rate_bps / self.loss_ratio


class Site(_Strict):
    site_id: str = Field(pattern=r"^[A-Za-z0-9_\-]+$")
    description: str = ""
    vehicle_tag_height_m: float = Field(1.2, gt=0)
    roads: list[Road] = Field(min_length=1)
    rsus: list[Rsu] = Field(default_factory=list)
    road_tags: list[RoadTagLayout] = Field(default_factory=list)
    bumper_reader: BumperReaderDesign = BumperReaderDesign()

    @model_validator(mode="after")
    def _references_resolve(self) -> Site:
        road_ids = {r.road_id for r in self.roads}
        if len(road_ids) != len(self.roads):
            raise ValueError("road ids must be unique")
        for rsu in self.rsus:
            if rsu.road_id not in road_ids:
                raise ValueError(f"rsu {rsu.rsu_id} refers to unknown road {rsu.road_id}")
            if len({a.antenna_id for a in rsu.antennas}) != len(rsu.antennas):
                raise ValueError(f"rsu {rsu.rsu_id} has duplicate antenna ids")
            road = next(r for r in self.roads if r.road_id == rsu.road_id)
            for antenna in rsu.antennas:
                # ranging, fusion and the simulator measure a tag's distance in road coordinates,
                # which are Cartesian only along one straight piece
                if not road.straight_around(antenna.s_m, antenna.max_range_m):
                    raise ValueError(
                        f"rsu {rsu.rsu_id} antenna {antenna.antenna_id}: road {road.road_id} has a vertex within "
                        f"its read range (s {antenna.s_m:g} +- {antenna.max_range_m:g} m); ranging needs one "
                        "straight piece there (move the vertex, or shorten max_range_m)"
                    )
        if len({r.rsu_id for r in self.rsus}) != len(self.rsus):
            raise ValueError("rsu ids must be unique")
        for layout in self.road_tags:
            if layout.road_id not in road_ids:
                raise ValueError(f"road tag layout refers to unknown road {layout.road_id}")
            road = self.road(layout.road_id)
            for lane in layout.lanes:
                road.lane(lane)
        return self

    def road(self, road_id: int) -> Road:
        for road in self.roads:
            if road.road_id == road_id:
                return road
        raise KeyError(f"no road {road_id}")

    def rsu(self, rsu_id: str) -> Rsu:
        for rsu in self.rsus:
            if rsu.rsu_id == rsu_id:
                return rsu
        raise KeyError(f"no rsu {rsu_id}")

    def antenna(self, rsu_id: str, antenna_id: int) -> Antenna:
        for antenna in self.rsu(rsu_id).antennas:
            if antenna.antenna_id == antenna_id:
                return antenna
        raise KeyError(f"rsu {rsu_id} has no antenna {antenna_id}")


@dataclass(frozen=True)
class RoadTagPlacement:
    epc: str
    road_id: int
    lane: int
    serial: int
    s_m: float
    lateral_m: float


def road_tag_map(site: Site) -> list[RoadTagPlacement]:
    """Every RFID-ANS road tag of the site at its nominal (surveyed) position."""
    placements = []
    for layout in site.road_tags:
        road = site.road(layout.road_id)
        for lane_index in layout.lanes:
            lane = road.lane(lane_index)
            for serial, s_m in enumerate(layout.nominal_positions()):
                where = road.to_geodetic(s_m, lane.center_offset_m)
                tag = RoadTag(
                    where.latitude_deg, where.longitude_deg, lane.direction_code, road.road_id, lane_index, serial
                )
                placements.append(
                    RoadTagPlacement(tag.epc(), road.road_id, lane_index, serial, s_m, lane.center_offset_m)
                )
    return placements


def bumper_reader_id(vehicle_id: str) -> str:
    """Naming convention of a vehicle's bumper reader (its reads are keyed by the vehicle)."""
    return f"{vehicle_id}-bumper"


class SiteError(ValueError):
    """A site file that is not TOML or not a valid site, with the file named."""


def load_site(path: str | Path) -> Site:
    with open(path, "rb") as f:
        try:
            data = tomllib.load(f)
        except tomllib.TOMLDecodeError as exc:
            raise SiteError(f"{path}: not valid TOML: {exc}") from None
    try:
        return Site.model_validate(data)
    except ValidationError as exc:
        raise SiteError(f"{path}: {first_problem(exc)}") from None


def first_problem(exc: ValidationError) -> str:
    """A validation error in one line: where the first problem is, what it is, how many more."""
    first = exc.errors()[0]
    where = ".".join(str(part) for part in first.get("loc", ()))
    more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
    return f"{where}: {first.get('msg')}{more}"


def slant_range(antenna: Antenna, s_m: float, lateral_m: float, tag_height_m: float) -> float:
    """Antenna-to-tag distance for a tag at road coordinates (s, lateral, height)."""
    return math.sqrt(
        (s_m - antenna.s_m) ** 2 + (lateral_m - antenna.lateral_m) ** 2 + (tag_height_m - antenna.height_m) ** 2
    )


def off_boresight_rad(yaw_deg: float, down_tilt_deg: float | None, ds_m: float, dy_m: float, dz_m: float) -> float:
    """Angle between an antenna's boresight and the direction to a tag (ds along the road, dy
    across it, dz up, all from the antenna). With no down-tilt the angle is taken in the road
    plane (dz ignored); with one, in 3-D, so that an overhead antenna's tag beneath it sits
    (90 - tilt) degrees off boresight, not on it."""
    yaw = math.radians(yaw_deg)
    if down_tilt_deg is None:
        cos_angle = (ds_m * math.cos(yaw) + dy_m * math.sin(yaw)) / max(math.hypot(ds_m, dy_m), 1e-6)
    else:
        tilt = math.radians(down_tilt_deg)
        norm = max(math.sqrt(ds_m * ds_m + dy_m * dy_m + dz_m * dz_m), 1e-6)
        cos_angle = (math.cos(tilt) * (ds_m * math.cos(yaw) + dy_m * math.sin(yaw)) - math.sin(tilt) * dz_m) / norm
    return math.acos(max(-1.0, min(1.0, cos_angle)))


PATTERN_FLOOR_DB = 25.0  # the parabolic pattern's floor below boresight (3GPP TR 36.814)


def parabolic_gain_db(off_axis_deg: ArrayLike, beamwidth_deg: float) -> np.ndarray:
    """The standard parabolic pattern's power gain (dB) relative to boresight (3GPP TR 36.814),
    -min(12 (theta / beamwidth)^2, 25), ``off_axis_deg`` from boresight. Broadcasts numpy arrays."""
    loss: np.ndarray = np.minimum(12.0 * (np.asarray(off_axis_deg, dtype=float) / beamwidth_deg) ** 2, PATTERN_FLOOR_DB)
    return -loss


def vertical_gain_db(elevation_deg: ArrayLike, beamwidth_deg: float, down_tilt_deg: float | None) -> np.ndarray:
    """An antenna's power gain (dB) in its vertical plane, towards rays at ``elevation_deg``
    (negative: below horizontal): the vertical cut of the 3GPP separable pattern, the parabola
    about the boresight's elevation. An antenna with no down-tilt looks horizontally."""
    return parabolic_gain_db(np.asarray(elevation_deg, dtype=float) + (down_tilt_deg or 0.0), beamwidth_deg)


def two_ray_gain_ratio(
    range_m: ArrayLike,
    antenna_height_m: float,
    tag_height_m: ArrayLike,
    beamwidth_deg: float,
    down_tilt_deg: float | None,
) -> np.ndarray:
    """The ground-reflected ray's one-way amplitude gain over the direct ray's, from the antenna's
    vertical pattern alone: the reflected ray leaves towards the tag's image under the road, more
    steeply than the direct ray (at 6 m from a 2 m antenna, 28 against 8 degrees down), so a
    horizontal beam sends it ~2 dB weaker and a down-tilted one can send it stronger. Both rays
    share the azimuth (the image lies straight below the tag), so in a separable pattern only the
    vertical cut differs. ``range_m`` is the direct path; the reflected path is
    sqrt(range^2 + 4 h_a h_t). Broadcasts numpy arrays."""
    r = np.maximum(np.asarray(range_m, dtype=float), 1e-3)
    tag_h = np.asarray(tag_height_m, dtype=float)
    reflected = np.sqrt(r * r + 4.0 * antenna_height_m * tag_h)
    direct_deg = np.degrees(np.arcsin(np.clip((tag_h - antenna_height_m) / r, -1.0, 1.0)))
    reflected_deg = -np.degrees(np.arcsin(np.clip((antenna_height_m + tag_h) / reflected, -1.0, 1.0)))
    difference_db = vertical_gain_db(reflected_deg, beamwidth_deg, down_tilt_deg) - vertical_gain_db(
        direct_deg, beamwidth_deg, down_tilt_deg
    )
    ratio: np.ndarray = 10.0 ** (difference_db / 20.0)
    return ratio


def perpendicular_offset(antenna: Antenna, lateral_m: float, tag_height_m: float) -> float:
    """Closest-approach distance between the antenna and a lane (the part of range s cannot change)."""
    return math.hypot(lateral_m - antenna.lateral_m, tag_height_m - antenna.height_m)
