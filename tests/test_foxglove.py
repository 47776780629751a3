"""rfidnav's Foxglove messages against Foxglove's own published JSON Schemas (@foxglove/schemas
on npm, fetched by `make test` into .venv; never committed), validated by python-jsonschema: a
schema and a validator that rfidnav did not write."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest

from rfidnav.schemas.messages import FoxgloveTime, LocationFix
from rfidnav.schemas.topics import topic
from rfidnav.services.recorder.core import schema_json
from rfidnav.services.shell.bus import encode
from rfidnav.sim.in_process import run_scenario

ROOT = Path(__file__).resolve().parents[1]
SCHEMAS = Path(os.environ.get("RFIDNAV_FOXGLOVE_SCHEMAS", ROOT / ".venv" / "foxglove-schemas-2.1.0.json"))


@pytest.fixture(scope="module")
def foxglove():
    if not SCHEMAS.exists():
        if os.environ.get("CI"):
            pytest.fail(f"{SCHEMAS} is missing: `make test` fetches Foxglove's schemas")
        pytest.skip(f"no {SCHEMAS} (make {SCHEMAS.relative_to(ROOT)})")
    return json.loads(SCHEMAS.read_text())


@pytest.fixture(scope="module")
def run(sim_profile):
    return run_scenario(sim_profile, duration_s=15.0).log


@pytest.fixture(scope="module")
def fixes(run):
    return [(o.message, o) for o in run if o.topic == "location_fix"]


WELL_KNOWN = {
    "location_fix": "foxglove.LocationFix",
    "scene": "foxglove.SceneUpdate",
    "frame_transform": "foxglove.FrameTransform",
}


@pytest.mark.parametrize("name", sorted(WELL_KNOWN))
def test_every_foxglove_message_of_a_run_validates_against_foxgloves_schema(foxglove, run, name):
    import jsonschema

    schema = foxglove[WELL_KNOWN[name]]
    validator = jsonschema.validators.validator_for(schema)(schema)
    messages = [o.message for o in run if o.topic == name]
    assert len(messages) >= 3, name
    for message in messages:
        payload = json.loads(encode(message))  # exactly what goes on the bus and into the MCAP file
        errors = sorted(validator.iter_errors(payload), key=str)
        assert not errors, f"{name}: {errors[0].message} at {list(errors[0].absolute_path)}"


def test_foxglove_metadata_keys_are_unique(run):
    for output in run:
        if output.topic in ("location_fix", "scene"):
            payload = json.loads(encode(output.message))
            for item in [payload] if output.topic == "location_fix" else payload["entities"]:
                keys = [pair["key"] for pair in item["metadata"]]
                assert len(keys) == len(set(keys)), "Foxglove: metadata keys must be unique"


def _resolve(schema: dict, node: dict) -> dict:
    while "$ref" in node:
        node = schema["$defs"][node["$ref"].rsplit("/", 1)[-1]]
    if "anyOf" in node:  # an optional field: the non-null branch
        node = next(_resolve(schema, n) for n in node["anyOf"] if n.get("type") != "null")
    if node.get("type") == "array" and "items" in node:
        return _resolve(schema, node["items"])
    return node


def _declared_within(ours_root: dict, ours: dict, theirs: dict, where: str) -> None:
    """Every property we declare exists in Foxglove's schema, recursively, and we require all
    that Foxglove requires."""
    if theirs.get("type") == "array":
        theirs = theirs.get("items", {})
    if "properties" not in theirs or "properties" not in ours:
        return
    assert set(ours["properties"]) <= set(theirs["properties"]), (
        where,
        set(ours["properties"]) - set(theirs["properties"]),
    )
    assert set(theirs.get("required", [])) <= set(ours.get("required", [])), where
    for key, node in ours["properties"].items():
        _declared_within(ours_root, _resolve(ours_root, node), theirs["properties"][key], f"{where}.{key}")


@pytest.mark.parametrize("name", sorted(WELL_KNOWN))
def test_the_recorded_schema_declares_only_what_foxglove_declares_and_all_it_requires(foxglove, name):
    ours = json.loads(schema_json(topic(name)))
    _declared_within(ours, ours, foxglove[WELL_KNOWN[name]], WELL_KNOWN[name])


def test_a_fix_carries_the_heading_and_velocity_of_its_track(fixes, sim_profile):
    road = sim_profile.site.roads[0]
    for message, output in fixes[:50]:
        assert isinstance(message, LocationFix)
        speed = math.hypot(message.velocity.x, message.velocity.y)
        assert 0.0 <= message.heading < 2 * math.pi and speed < 60.0
        meta = {pair.key: pair.value for pair in message.metadata}
        assert meta["epc"] == output.fields["epc"] and float(meta["time_s"]) >= 0.0
        # the demo road runs east-west: a vehicle's heading is east or west, as the road's geodesic
        # runs where it is (its azimuth turns by 0.005 deg per km at this latitude)
        s_m = road.from_geodetic(message.latitude, message.longitude)[0]
        azimuth = road.heading_at(s_m)
        assert abs(azimuth - road.heading_deg) < 0.05
        headings = [math.radians(h) % (2 * math.pi) for h in (azimuth, azimuth + 180)]
        assert min(abs(message.heading - h) for h in headings) < 1e-6


def test_foxglove_time_splits_seconds_exactly():
    assert FoxgloveTime.of(1.5) == FoxgloveTime(sec=1, nsec=500_000_000)
    assert FoxgloveTime.of(1_765_000_000.999_999_9999) == FoxgloveTime(sec=1_765_000_001, nsec=0)
    assert FoxgloveTime.of(-3.0) == FoxgloveTime(sec=0, nsec=0)


def test_fusion_maps_simulated_time_to_the_host_clock_through_the_simulators_status(sim_profile):
    from rfidnav.schemas.messages import SimStatus
    from rfidnav.services.fusion.core import FusionCore

    core = FusionCore(site=sim_profile.site)
    assert core.wall_time_s(12.5) == 12.5  # no status: the time already is wall-clock time
    status = dict(scenario="s", seed=1, duration_s=60.0, finished=False, reads_generated=0)
    assert core.handle("sim_status", {}, SimStatus(time_s=10.0, **status)) == []
    assert core.wall_time_s(12.5) == 12.5  # a status without a clock (in-process runs) changes nothing
    core.handle("sim_status", {}, SimStatus(time_s=10.0, wall_time_s=1.7e9, speed=2.0, **status))
    assert core.wall_time_s(12.0) == pytest.approx(1.7e9 + 1.0)  # 2 simulated s at 2x: 1 wall s
    core.handle("sim_status", {}, SimStatus(time_s=20.0, wall_time_s=1.7e9 + 9.0, speed=0.0, **status))
    assert core.wall_time_s(21.0) == pytest.approx(1.7e9 + 10.0)  # unpaced: the offset alone


def test_the_layout_in_the_repository_is_the_generated_one_and_names_what_a_run_publishes(run, sim_profile):
    from rfidnav.foxglove_layout import layout
    from rfidnav.schemas.topics import match_key

    committed = json.loads((ROOT / "deploy" / "foxglove" / "demo-layout.json").read_text())
    assert committed == json.loads(json.dumps(layout(sim_profile))), "regenerate: python -m rfidnav.foxglove_layout"

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    panels = committed["configById"]
    assert sorted(leaves(committed["layout"])) == sorted(panels)
    assert {p.split("!")[0] for p in panels} == {"map", "3D", "Plot"}
    site = sim_profile.site.site_id
    published = {topic(o.topic).key(site=site, **o.fields) for o in run}
    scenes = set(panels["3D!rfidnav"]["topics"])
    assert scenes and scenes <= published
    plotted = {p["value"].split('"')[1] for name in ("Plot!tracks", "Plot!ranges") for p in panels[name]["paths"]}
    assert all(match_key(key) for key in plotted)
    tracked = {key for key in published if match_key(key)[0].name == "track"}
    assert tracked and tracked <= plotted  # every track the run published is plotted


def bent_site(site):
    """The demo site with its road bending left 30 deg at s = 800 m, right 45 deg at 1000 m and
    left 20 deg at 1500 m (four vertices: the last one only a point the road runs on through):
    rsu1 (s 500) and rsu2 (s 1100) on the first and the third straight piece."""
    from pyproj import Geod

    geod = Geod(ellps="WGS84")
    road = site.roads[0]
    lon, lat, back = geod.fwd(road.origin.longitude_deg, road.origin.latitude_deg, road.heading_deg, 800.0)
    lon2, lat2, _ = geod.fwd(lon, lat, back + 180.0 - 30.0, 200.0)
    vertices = [{"latitude_deg": lat, "longitude_deg": lon}, {"latitude_deg": lat2, "longitude_deg": lon2}]
    after_first = geod.inv(lon, lat, lon2, lat2)[0]
    lon3, lat3, back3 = geod.fwd(lon2, lat2, after_first + 45.0, 500.0)
    vertices.append({"latitude_deg": lat3, "longitude_deg": lon3})
    lon4, lat4, _ = geod.fwd(lon3, lat3, back3 + 180.0 - 20.0, 300.0)
    vertices.append({"latitude_deg": lat4, "longitude_deg": lon4})
    bent = type(road).model_validate({**road.model_dump(), "vertices": vertices})
    return type(site).model_validate({**site.model_dump(), "roads": [bent]})


@pytest.fixture(scope="module")
def bent_run(sim_profile):
    from dataclasses import replace

    profile = replace(sim_profile, site=bent_site(sim_profile.site))
    return profile, run_scenario(profile, duration_s=40.0).log


@pytest.mark.parametrize("road", ["straight", "bent"])
def test_the_3d_scene_puts_each_vehicle_where_the_map_does(run, bent_run, sim_profile, road):
    """The 3D panel (road frame, placed in `map` by the frame transform) and the map panel
    (WGS84 from pyproj) must agree on where a vehicle is: on the demo's straight road and on
    the same road bent three times, with vehicles on the first three pieces."""
    from pyproj import Geod

    site = sim_profile.site
    if road == "bent":
        profile, run = bent_run
        site = profile.site
    transforms = {o.message.child_frame_id: o.message for o in run if o.topic == "frame_transform"}
    fixes = {}
    for o in run:
        if o.topic == "location_fix":
            fixes[(o.fields["epc"], o.message.timestamp.sec, o.message.timestamp.nsec)] = o.message
    origin = site.roads[0].origin
    geod = Geod(ellps="WGS84")
    checked, pieces = 0, set()
    for o in run:
        if o.topic != "scene":
            continue
        for entity in o.message.entities:
            if not entity.id.startswith("vehicle/"):
                continue
            fix = fixes.get((entity.id.split("/", 1)[1], entity.timestamp.sec, entity.timestamp.nsec))
            if fix is None:
                continue
            tf = transforms[entity.frame_id]
            centre = entity.cylinders[0].pose.position
            angle = 2 * math.atan2(tf.rotation.z, tf.rotation.w)  # rotation about up
            east = tf.translation.x + centre.x * math.cos(angle) - centre.y * math.sin(angle)
            north = tf.translation.y + centre.x * math.sin(angle) + centre.y * math.cos(angle)
            azimuth, _, distance = geod.inv(origin.longitude_deg, origin.latitude_deg, fix.longitude, fix.latitude)
            map_east = distance * math.sin(math.radians(azimuth))
            map_north = distance * math.cos(math.radians(azimuth))
            assert math.hypot(east - map_east, north - map_north) < 0.05, (entity.id, east, north, map_east, map_north)
            s_m = site.roads[0].from_geodetic(fix.latitude, fix.longitude)[0]
            pieces.add(site.roads[0].segments.index(site.roads[0].segment_at(s_m)))
            checked += 1
    assert checked > 10
    assert pieces == ({0} if road == "straight" else {0, 1, 2}), pieces
