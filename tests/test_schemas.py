import json
import math

import pytest
from pydantic import ValidationError

from rfidnav.schemas import road_tag, velocity_block
from rfidnav.schemas.export import export_json_schemas
from rfidnav.schemas.messages import ALL_MODELS, TagRead
from rfidnav.schemas.site import FEET, Road, Site, load_site
from tests.conftest import REPO
from tests.factories import tag_read_fields

READ = tag_read_fields(0.0, reader_time_us=1, frequency_hz=902.75e6, phase_rad=1.0)


def test_nan_and_out_of_range_values_are_refused():
    TagRead(**READ)
    for field, value in (
        ("phase_rad", math.nan),
        ("phase_rad", 7.0),
        ("frequency_hz", math.inf),
        ("epc", "XYZ"),
        ("antenna_id", 0),
    ):
        with pytest.raises(ValidationError):
            TagRead(**{**READ, field: value})
    with pytest.raises(ValidationError):
        TagRead(**{**READ, "user_memory": [70000]})
    with pytest.raises(ValidationError):
        TagRead.model_validate_json(json.dumps({**READ, "surprise": 1}))


def test_json_schema_export_writes_one_valid_schema_per_type(tmp_path):
    paths = export_json_schemas(tmp_path)
    assert len(paths) == len(ALL_MODELS)
    for path in paths:
        schema = json.loads(path.read_text())
        assert schema["$id"] == path.stem and "properties" in schema


def test_velocity_block_round_trip_and_corruption():
    key, epc = b"k" * 32, "300833b2ddd9014000000001"
    words = velocity_block.encode(key, epc, 7, -12.34, 0.1, 123.456, key_id=3)
    block = velocity_block.decode(words, epc, key)
    assert (block.sequence, block.speed_mps, block.sigma_mps, block.key_id) == (7, -12.34, 0.1, 3)
    assert velocity_block.key_id_of(words) == 3
    assert velocity_block.unwrap_time(block.time_ms_mod, 123.9) == pytest.approx(123.456)
    assert velocity_block.unwrap_time(block.time_ms_mod, 123.456 + 65.536 + 0.2) == pytest.approx(123.456 + 65.536)
    for i in range(velocity_block.WORDS):  # any flipped bit is caught (torn, or no record at all)
        bad = list(words)
        bad[i] ^= 0x0100
        with pytest.raises(velocity_block.VelocityBlockError):
            velocity_block.decode(bad, epc, key)
    with pytest.raises(velocity_block.VelocityBlockError) as refused:
        velocity_block.decode(words, epc, b"x" * 32)
    assert refused.value.reason is velocity_block.Refusal.FORGED
    with pytest.raises(velocity_block.VelocityBlockError):
        velocity_block.decode(words[:3], epc, key)
    assert velocity_block.sequence_newer(2, 65535) and not velocity_block.sequence_newer(65535, 2)


def test_road_tag_64_bit_layout_round_trips():
    tag = road_tag.RoadTag(30.62798, -96.33435, direction=5, road_id=2047, lane=3, serial=65535)
    data = tag.tag_data()
    assert data < 2**64
    assert data & 0x7FF == 2047 and (data >> 11) & 0x7 == 5  # 11 bits road, 3 bits direction
    decoded = road_tag.decode_epc(tag.epc())
    assert (decoded.direction, decoded.road_id, decoded.lane, decoded.serial) == (5, 2047, 3, 65535)
    # xxx-xx.xxx: a thousandth of a minute
    assert abs(decoded.latitude_deg - 30.62798) <= 1 / 60_000
    assert abs(decoded.longitude_deg + 96.33435) <= 1 / 60_000
    with pytest.raises(road_tag.RoadTagError):
        road_tag.decode_epc("300833b2ddd9014000000001")


def test_demo_site_and_supplement_read_area():
    site = load_site(REPO / "deploy/sites/demo.toml")
    rear, front, width = site.bumper_reader.read_area
    assert (front - rear) / FEET == pytest.approx(8.0, abs=0.05)  # supplement section 5: L_read ~ 8 ft
    assert width / FEET == pytest.approx(7.0, abs=0.05)  # W_read ~ 7 ft


def test_site_rejects_dangling_references():
    raw = load_site(REPO / "deploy/sites/demo.toml").model_dump()
    raw["rsus"][0]["road_id"] = 999
    with pytest.raises(ValidationError):
        Site.model_validate(raw)


def test_geodetic_round_trip(site):
    road = site.roads[0]
    where = road.to_geodetic(1234.5, -1.83)
    s, lateral = road.from_geodetic(where.latitude_deg, where.longitude_deg)
    assert s == pytest.approx(1234.5, abs=1e-3) and lateral == pytest.approx(-1.83, abs=1e-3)


@pytest.mark.parametrize("latitude", [30.628, -45.0, 64.0])
def test_road_geodesy_on_the_wgs84_ellipsoid_to_a_millimetre_over_10_km(site, latitude):
    """Checked with pyproj's own inverse (distances and azimuths, not the forward call the road
    uses): s is the distance along the road's geodesic, lateral the distance at right angles to
    it, and from_geodetic undoes to_geodetic; on roads of every heading, 10 km long. The old
    flat-earth sphere was 0.4-2.2 m off over 0.5-2.5 km on the demo road."""
    from pyproj import Geod

    geod = Geod(ellps="WGS84")
    base = site.roads[0]
    origin = base.origin.model_copy(update={"latitude_deg": latitude})
    for heading in range(0, 360, 30):
        road = base.model_copy(update={"heading_deg": float(heading), "origin": origin})
        for s_m in (0.0, 250.0, 2500.0, 10_000.0):
            on = road.to_geodetic(s_m, 0.0)
            azimuth, back, along = geod.inv(
                origin.longitude_deg, origin.latitude_deg, on.longitude_deg, on.latitude_deg
            )
            assert along == pytest.approx(s_m, abs=1e-3)
            if s_m:
                assert (azimuth - heading + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-7)
            for lateral_m in (-7.3, 1.83, 12.0):
                point = road.to_geodetic(s_m, lateral_m)
                to_point, _, across = geod.inv(
                    on.longitude_deg, on.latitude_deg, point.longitude_deg, point.latitude_deg
                )
                assert across == pytest.approx(abs(lateral_m), abs=1e-3)
                road_azimuth = (back + 180.0) if s_m else float(heading)
                left = (to_point - road_azimuth + 180) % 360 - 180
                assert left == pytest.approx(-90.0 if lateral_m > 0 else 90.0, abs=1e-6)  # left of +s
                s_back, lateral_back = road.from_geodetic(point.latitude_deg, point.longitude_deg)
                assert s_back == pytest.approx(s_m, abs=1e-3) and lateral_back == pytest.approx(lateral_m, abs=1e-3)


@pytest.mark.parametrize("latitude", [30.628, -45.0, 64.0])
def test_a_road_with_vertices_runs_through_them_in_geodesic_pieces_to_a_millimetre(site, latitude):
    """A road given as a polyline: each piece is the geodesic from one vertex to the next (and on
    past the last one), s counts the distance along them, and from_geodetic undoes to_geodetic
    on every piece; checked with pyproj's inverse, over 10 km with bends both ways."""
    from pyproj import Geod

    geod = Geod(ellps="WGS84")
    base = site.roads[0]
    lon, lat = base.origin.longitude_deg, latitude
    vertices, azimuth, stations, start = [], 70.0, [0.0], 0.0
    for length, turn in ((1500.0, 25.0), (800.0, -60.0), (4000.0, 10.0), (2500.0, 0.0)):
        lon, lat, back = geod.fwd(lon, lat, azimuth, length)
        vertices.append({"latitude_deg": lat, "longitude_deg": lon})
        start += length
        stations.append(start)
        azimuth = back + 180.0 + turn
    origin = base.origin.model_copy(update={"latitude_deg": latitude})
    road = Road.model_validate(
        {**base.model_dump(), "origin": origin.model_dump(), "heading_deg": 70.0, "vertices": vertices}
    )
    assert [seg.start_s_m for seg in road.segments] == pytest.approx(stations, abs=1e-6)
    corners = [(origin.latitude_deg, origin.longitude_deg)] + [
        (v["latitude_deg"], v["longitude_deg"]) for v in vertices
    ]
    for index, (segment, corner) in enumerate(zip(road.segments, corners)):
        on = road.to_geodetic(segment.start_s_m, 0.0)
        assert geod.inv(corner[1], corner[0], on.longitude_deg, on.latitude_deg)[2] < 1e-3  # through each vertex
        # (beside a vertex, closer than |lateral| tan(turn / 2), a point on the inside of the bend is
        # beside both pieces, and from_geodetic takes the one it is nearer: 12 m and 60 deg, 7 m)
        for along in (30.0, 400.0, 790.0):
            s_m = segment.start_s_m + along
            point = road.to_geodetic(s_m, 0.0)
            leave, _, distance = geod.inv(corner[1], corner[0], point.longitude_deg, point.latitude_deg)
            assert distance == pytest.approx(along, abs=1e-3)
            if index + 1 < len(corners):  # on the geodesic to the next vertex
                towards = geod.inv(corner[1], corner[0], corners[index + 1][1], corners[index + 1][0])[0]
                assert (leave - towards + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-6)
            for lateral_m in (-7.3, 1.83, 12.0):
                beside = road.to_geodetic(s_m, lateral_m)
                assert geod.inv(point.longitude_deg, point.latitude_deg, beside.longitude_deg, beside.latitude_deg)[
                    2
                ] == pytest.approx(abs(lateral_m), abs=1e-3)
                s_back, lateral_back = road.from_geodetic(beside.latitude_deg, beside.longitude_deg)
                assert s_back == pytest.approx(s_m, abs=1e-3) and lateral_back == pytest.approx(lateral_m, abs=1e-3)
    # the heading follows the pieces: 25 deg left of the first after the first vertex
    turned = (road.heading_at(stations[1] + 10.0) - road.heading_at(stations[1] - 10.0) + 180) % 360 - 180
    assert turned == pytest.approx(25.0, abs=0.05)


def test_a_road_that_disagrees_with_its_vertices_or_bends_in_a_read_range_is_refused():
    raw = load_site(REPO / "deploy/sites/demo.toml").model_dump()
    road = Road.model_validate(raw["roads"][0])
    bend = road.to_geodetic(1300.0, 0.0)
    vertex = {"latitude_deg": bend.latitude_deg, "longitude_deg": bend.longitude_deg}
    raw["roads"][0]["vertices"] = [vertex]
    Site.model_validate(raw)  # rsu2 at s 1100 reads to 50 m: 150 m clear of the vertex
    raw["roads"][0]["heading_deg"] = 80.0
    with pytest.raises(ValidationError, match="disagrees with the azimuth"):
        Site.model_validate(raw)
    raw["roads"][0]["heading_deg"] = road.heading_deg
    near = road.to_geodetic(1130.0, 0.0)
    raw["roads"][0]["vertices"] = [{"latitude_deg": near.latitude_deg, "longitude_deg": near.longitude_deg}]
    with pytest.raises(ValidationError, match="rsu2 antenna 1: road 101 has a vertex within its read range"):
        Site.model_validate(raw)


def test_a_roads_segments_are_cached_and_a_copy_with_another_geometry_has_its_own():
    """``Road.segments`` is kept on the road (fusion asks for it 3-4 times a range); a copy with
    another heading, origin or vertices, which carries the cache over, recomputes it."""
    from rfidnav.schemas.site import GeodeticOrigin, RoadVertex
    from rfidnav.services.common.config import load_profile

    road = load_profile("sim").site.roads[0]
    assert road.segments is road.segments and road.model_copy().segments is road.segments
    turned = road.model_copy(update={"heading_deg": road.heading_deg + 10.0})
    moved = road.model_copy(update={"origin": GeodeticOrigin(latitude_deg=10.0, longitude_deg=20.0, altitude_m=0.0)})
    far = road.to_geodetic(500.0, 0.0)
    bent = road.model_copy(
        update={"vertices": [RoadVertex(latitude_deg=far.latitude_deg, longitude_deg=far.longitude_deg)]}
    )
    for copy in (turned, moved, bent):
        fresh = copy.model_copy(update={"heading_deg": copy.heading_deg})  # (a copy made fresh)
        fresh.__pydantic_private__["_segments_cache"] = None
        assert copy.segments == fresh.segments and copy.segments != road.segments
