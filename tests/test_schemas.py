import json
import math

import pytest
from pydantic import ValidationError

from rfidnav.schemas import road_tag, velocity_block
from rfidnav.schemas.export import export_json_schemas
from rfidnav.schemas.messages import ALL_MODELS, TagRead
from rfidnav.schemas.site import FEET, Site, load_site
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
