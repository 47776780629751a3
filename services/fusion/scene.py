"""The Foxglove 3D scene of a site and its tracks, built from the site file and fused tracks
alone (pure: no clock, no bus).

Frames: each road has its own frame ``road_<id>`` (x along +s, y to the left, z up, origin at
the road's origin on the ground), placed in the site's east-north-up frame ``map`` (origin at the
first road's origin) by a ``foxglove.FrameTransform``. The scene draws, in the road frames:
lane edges and centre lines, the RFID-ANS road tags, each RSU antenna with its beam (rays at half
the beamwidth around the boresight, out to its read range; a tilted antenna's beam is drawn in
3-D), and each tracked vehicle as a box in its lane with a disc whose along-road length is the
track's 2-sigma interval.
"""

from __future__ import annotations

import math

from rfidnav.schemas.messages import (
    FoxgloveColor,
    FoxgloveCube,
    FoxgloveDuration,
    FoxgloveKeyValue,
    FoxgloveLine,
    FoxglovePose,
    FoxgloveQuaternion,
    FoxgloveSceneEntity,
    FoxgloveText,
    FoxgloveTime,
    FoxgloveVector3,
    FrameTransform,
    FusedTrack,
    SceneUpdate,
)
from rfidnav.schemas.site import Antenna, Road, Site, road_tag_map

MAP_FRAME = "map"
MAX_SCENE_ROAD_TAGS = 4000  # road tags drawn (a long road has tens of thousands; the scene is for looking)
BEAM_RAYS = 12
VEHICLE_SIZE_M = (4.5, 1.8, 1.5)
VEHICLE_LIFETIME_S = 1.0  # a vehicle not updated for this long disappears from the 3D panel

GREY = FoxgloveColor(r=0.6, g=0.6, b=0.6, a=1.0)
WHITE = FoxgloveColor(r=0.95, g=0.95, b=0.95, a=0.8)
TAG = FoxgloveColor(r=1.0, g=0.85, b=0.1, a=1.0)
ANTENNA = FoxgloveColor(r=0.1, g=0.4, b=1.0, a=1.0)
BEAM = FoxgloveColor(r=0.1, g=0.4, b=1.0, a=0.5)
LANE_COLOURS = (
    FoxgloveColor(r=0.9, g=0.3, b=0.2, a=0.9),
    FoxgloveColor(r=0.2, g=0.7, b=0.3, a=0.9),
    FoxgloveColor(r=0.6, g=0.3, b=0.8, a=0.9),
    FoxgloveColor(r=0.9, g=0.6, b=0.1, a=0.9),
)
DISC_COLOURS = tuple(colour.model_copy(update={"a": 0.35}) for colour in LANE_COLOURS)  # the 2-sigma discs
VEHICLE_LIFETIME = FoxgloveDuration(sec=int(VEHICLE_LIFETIME_S), nsec=int(VEHICLE_LIFETIME_S % 1 * 1e9))
VEHICLE_BOX = FoxgloveVector3(x=VEHICLE_SIZE_M[0], y=VEHICLE_SIZE_M[1], z=VEHICLE_SIZE_M[2])


def road_frame(road: Road) -> str:
    return f"road_{road.road_id}"


def _point(x: float, y: float, z: float = 0.0) -> FoxgloveVector3:
    return FoxgloveVector3(x=x, y=y, z=z)


def _at(x: float, y: float, z: float = 0.0, yaw_rad: float = 0.0) -> FoxglovePose:
    return FoxglovePose(position=_point(x, y, z), orientation=FoxgloveQuaternion.about_z(yaw_rad))


def _on_road(road: Road, s_m: float, lateral_m: float, z: float = 0.0, yaw_rad: float = 0.0) -> FoxglovePose:
    """A pose given in road coordinates (station, lateral, up; yaw against +s) in the road's
    frame: on a straight road the same numbers, past a vertex turned and moved with its piece."""
    return FoxglovePose.model_validate(_pose_fields(road, s_m, lateral_m, z, yaw_rad))


def _pose_fields(road: Road, s_m: float, lateral_m: float, z: float, yaw_rad: float = 0.0) -> dict[str, dict]:
    """``_on_road``'s pose as plain fields, for one validation of a whole entity."""
    segment = road.segment_at(s_m)
    x, y = segment.plane_xy(s_m, lateral_m)
    half_turn = (yaw_rad + segment.plane_turn_rad) / 2
    return {
        "position": {"x": x, "y": y, "z": z},
        "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(half_turn), "w": math.cos(half_turn)},
    }


def _road_line(road: Road, lateral_m: float) -> list[FoxgloveVector3]:
    """A line at a fixed lateral offset along the whole road, as line-list pairs, one per piece."""
    stations = [0.0] + [seg.start_s_m for seg in road.segments[1:] if 0.0 < seg.start_s_m < road.length_m]
    stations.append(road.length_m)
    points: list[FoxgloveVector3] = []
    for start, end in zip(stations, stations[1:]):
        segment = road.segment_at(start)
        points += [_point(*segment.plane_xy(start, lateral_m)), _point(*segment.plane_xy(end, lateral_m))]
    return points


def frame_transforms(site: Site, time_s: float) -> list[FrameTransform]:
    """Each road frame in ``map``: its origin's east/north offset from the first road's origin
    (through the first road's geodesy) and its heading as a rotation about up."""
    first = site.roads[0]
    psi = math.radians(first.heading_deg)
    along, left = (math.sin(psi), math.cos(psi)), (-math.cos(psi), math.sin(psi))
    out = []
    for road in site.roads:
        s_m, lateral_m = first.from_geodetic(road.origin.latitude_deg, road.origin.longitude_deg)
        east = s_m * along[0] + lateral_m * left[0]
        north = s_m * along[1] + lateral_m * left[1]
        out.append(
            FrameTransform(
                timestamp=FoxgloveTime.of(time_s),
                parent_frame_id=MAP_FRAME,
                child_frame_id=road_frame(road),
                translation=_point(east, north, road.origin.altitude_m - first.origin.altitude_m),
                # +s points at azimuth psi (clockwise from north): 90 - psi counter-clockwise from east
                rotation=FoxgloveQuaternion.about_z(math.radians(90.0 - road.heading_deg)),
            )
        )
    return out


def _road_entity(road: Road, stamp: FoxgloveTime, tag_positions: list[tuple[float, float]]) -> FoxgloveSceneEntity:
    edges: list[FoxgloveVector3] = []
    centres: list[FoxgloveVector3] = []
    for lane in road.lanes:
        for lateral in (lane.center_offset_m - lane.width_m / 2, lane.center_offset_m + lane.width_m / 2):
            edges += _road_line(road, lateral)
        centres += _road_line(road, lane.center_offset_m)
    cubes = [
        FoxgloveCube(pose=_on_road(road, s, lateral, 0.01), size=_point(0.3, 0.3, 0.02), color=TAG)
        for s, lateral in tag_positions[:MAX_SCENE_ROAD_TAGS]
    ]
    return FoxgloveSceneEntity(
        timestamp=stamp,
        frame_id=road_frame(road),
        id=f"road/{road.road_id}",
        lines=[
            FoxgloveLine(type=2, pose=_at(0, 0), thickness=0.15, points=edges, color=GREY),
            FoxgloveLine(type=2, pose=_at(0, 0), thickness=0.05, points=centres, color=WHITE),
        ],
        cubes=cubes,
        texts=[FoxgloveText(pose=_at(0.0, 0.0, 2.0), font_size=14.0, color=WHITE, text=road.name)],
        metadata=[FoxgloveKeyValue(key="road_tags", value=str(len(tag_positions)))],
    )


def _beam(antenna: Antenna, road: Road) -> FoxgloveLine:
    """Rays from the antenna at half the beamwidth around its boresight, to its read range (in
    road coordinates, then into the road frame with the straight piece the antenna stands on)."""
    yaw = math.radians(antenna.yaw_deg)
    tilt = math.radians(antenna.down_tilt_deg or 0.0)
    boresight = (math.cos(yaw) * math.cos(tilt), math.sin(yaw) * math.cos(tilt), -math.sin(tilt))
    # two unit vectors at right angles to the boresight, to turn it by the half beamwidth
    side = (-math.sin(yaw), math.cos(yaw), 0.0)
    up = (
        boresight[1] * side[2] - boresight[2] * side[1],
        boresight[2] * side[0] - boresight[0] * side[2],
        boresight[0] * side[1] - boresight[1] * side[0],
    )
    half = math.radians(antenna.beamwidth_deg / 2)
    reach = antenna.max_range_m
    origin = _point(antenna.s_m, antenna.lateral_m, antenna.height_m)
    points = []
    for k in range(BEAM_RAYS):
        turn = 2 * math.pi * k / BEAM_RAYS
        ray = [
            math.cos(half) * b + math.sin(half) * (math.cos(turn) * s + math.sin(turn) * u)
            for b, s, u in zip(boresight, side, up)
        ]
        if ray[2] < 0:  # a ray that meets the road ends there
            reach_k = min(reach, antenna.height_m / -ray[2])
        else:
            reach_k = reach
        points += [origin, _point(*(c + reach_k * r for c, r in zip((origin.x, origin.y, origin.z), ray)))]
    segment = road.segment_at(antenna.s_m)
    placed = [_point(*segment.plane_xy(p.x, p.y), p.z) for p in points]
    return FoxgloveLine(type=2, pose=_at(0, 0), thickness=0.04, points=placed, color=BEAM)


def site_scene(site: Site, time_s: float) -> SceneUpdate:
    """The static part: roads, lanes, road tags, antennas and beams (sent now and then, so a
    recording opened anywhere shows them within seconds)."""
    stamp = FoxgloveTime.of(time_s)
    tags: dict[int, list[tuple[float, float]]] = {road.road_id: [] for road in site.roads}
    for placement in road_tag_map(site):
        tags[placement.road_id].append((placement.s_m, placement.lateral_m))
    entities = [_road_entity(road, stamp, tags[road.road_id]) for road in site.roads]
    for rsu in site.rsus:
        road = site.road(rsu.road_id)
        for antenna in rsu.antennas:
            entities.append(
                FoxgloveSceneEntity(
                    timestamp=stamp,
                    frame_id=road_frame(road),
                    id=f"antenna/{rsu.rsu_id}/{antenna.antenna_id}",
                    cubes=[
                        FoxgloveCube(
                            pose=_on_road(
                                road, antenna.s_m, antenna.lateral_m, antenna.height_m, math.radians(antenna.yaw_deg)
                            ),
                            size=_point(0.1, 0.4, 0.4),
                            color=ANTENNA,
                        )
                    ],
                    lines=[_beam(antenna, road)],
                    texts=[
                        FoxgloveText(
                            pose=_on_road(road, antenna.s_m, antenna.lateral_m, antenna.height_m + 0.8),
                            font_size=12.0,
                            color=ANTENNA,
                            text=f"{rsu.rsu_id}/{antenna.antenna_id}",
                        )
                    ],
                )
            )
    return SceneUpdate(entities=entities)


def vehicle_entity(track: FusedTrack, road: Road, wall_time_s: float) -> FoxgloveSceneEntity:
    """One tracked vehicle: a box in its lane (its tag at the front bumper, so the box extends
    behind the tag along the direction of travel) and its along-road 2-sigma disc. Validated in
    one call from plain fields, the same JSON as its ~30 models built one by one at two thirds
    of the cost (21 against 32 us; a busy fusion builds one for every second range)."""
    lane = road.lane(track.lane)
    sigma_s = math.sqrt(max(track.covariance[0][0], 0.0))
    length, width, height = VEHICLE_SIZE_M
    behind = -lane.direction * length / 2
    colour = LANE_COLOURS[track.lane % len(LANE_COLOURS)]
    disc = DISC_COLOURS[track.lane % len(DISC_COLOURS)]
    centre = lane.center_offset_m
    return FoxgloveSceneEntity.model_validate(
        {
            "timestamp": FoxgloveTime.of(wall_time_s),
            "frame_id": road_frame(road),
            "id": f"vehicle/{track.epc}",
            "lifetime": VEHICLE_LIFETIME,
            "cubes": [
                {
                    "pose": _pose_fields(road, track.s_m + behind, centre, height / 2),
                    "size": VEHICLE_BOX,
                    "color": colour,
                }
            ],
            "cylinders": [
                {
                    "pose": _pose_fields(road, track.s_m, centre, 0.03),
                    "size": {"x": max(4 * sigma_s, 0.05), "y": lane.width_m, "z": 0.05},
                    "color": disc,
                }
            ],
            "texts": [
                {
                    "pose": _pose_fields(road, track.s_m + behind, centre, height + 0.6),
                    "font_size": 12.0,
                    "color": colour,
                    "text": f"{track.vehicle_id or track.epc[-8:]} {abs(track.speed_mps):.1f} m/s",
                }
            ],
            "metadata": [
                {"key": "epc", "value": track.epc},
                {"key": "time_s", "value": f"{track.time_s:.6f}"},
                {"key": "lane_probability", "value": f"{track.lane_probability:.3f}"},
            ],
        }
    )
