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
def fixes(sim_profile):
    pipeline = run_scenario(sim_profile, duration_s=15.0)
    return [(o.message, o) for o in pipeline.log if o.topic == "location_fix"]


def test_every_location_fix_of_a_run_validates_against_foxgloves_schema(foxglove, fixes):
    import jsonschema

    validator_class = jsonschema.validators.validator_for(foxglove["foxglove.LocationFix"])
    validator = validator_class(foxglove["foxglove.LocationFix"])
    assert len(fixes) > 20
    for message, _ in fixes:
        payload = json.loads(encode(message))  # exactly what goes on the bus and into the MCAP file
        errors = sorted(validator.iter_errors(payload), key=str)
        assert not errors, f"{payload}: {errors[0].message}"
        keys = [pair["key"] for pair in payload["metadata"]]
        assert len(keys) == len(set(keys)), "Foxglove: metadata keys must be unique"


def test_the_recorded_schema_declares_only_what_foxglove_declares_and_all_it_requires(foxglove):
    ours = json.loads(schema_json(topic("location_fix")))
    theirs = foxglove["foxglove.LocationFix"]
    assert set(ours["properties"]) <= set(theirs["properties"])
    assert set(theirs["required"]) <= set(ours["required"])
    time_ref = ours["properties"]["timestamp"]["$ref"].rsplit("/", 1)[-1]
    assert set(ours["$defs"][time_ref]["properties"]) == set(theirs["properties"]["timestamp"]["properties"])


def test_a_fix_carries_the_heading_and_velocity_of_its_track(fixes, sim_profile):
    road = sim_profile.site.roads[0]
    for message, output in fixes[:50]:
        assert isinstance(message, LocationFix)
        speed = math.hypot(message.velocity.x, message.velocity.y)
        assert 0.0 <= message.heading < 2 * math.pi and speed < 60.0
        meta = {pair.key: pair.value for pair in message.metadata}
        assert meta["epc"] == output.fields["epc"] and float(meta["time_s"]) >= 0.0
        # the demo road runs east-west: a vehicle's heading is east or west
        headings = [math.radians(h) % (2 * math.pi) for h in (road.heading_deg, road.heading_deg + 180)]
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
