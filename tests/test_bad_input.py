"""A live service over zenoh: malformed, NaN, unknown and out-of-order input is rejected, counted
and reported in health, and the service keeps serving good input."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from rfidnav.services.shell.bus import ZenohSettings, open_session
from tests.conftest import REPO

pytestmark = pytest.mark.slow

ODOMETRY = "rfidnav/v1/demo/vehicle/{vehicle}/odometry"


def odometry(vehicle: str, t: float, speed) -> bytes:
    return json.dumps({"vehicle_id": vehicle, "time_s": t, "speed_mps": speed, "speed_sigma_mps": 0.2}).encode()


def test_bad_input_is_counted_and_the_service_keeps_running(endpoint):
    velocities, health = [], {}
    with open_session(ZenohSettings(mode="router", listen=[endpoint])) as session:
        session.declare_subscriber(
            "rfidnav/v1/demo/vehicle/*/velocity/v2x", lambda s: velocities.append(json.loads(s.payload.to_bytes()))
        )
        session.declare_subscriber(
            "rfidnav/v1/demo/health/velocity_injection/*", lambda s: health.update(json.loads(s.payload.to_bytes()))
        )
        service = subprocess.Popen(
            [sys.executable, "-m", "rfidnav", "run", "velocity_injection", "--profile", "sim", "--connect", endpoint],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            deadline = time.monotonic() + 30
            while not health and time.monotonic() < deadline:
                time.sleep(0.1)
            assert health, "service never reported health"
            put = lambda vehicle, payload: session.put(ODOMETRY.format(vehicle=vehicle), payload)  # noqa: E731
            put("veh1", b"{not json")
            put("veh1", odometry("veh1", 1.0, "NaN").replace(b'"NaN"', b"NaN"))
            put("veh1", odometry("veh1", 1.0, 250.0))  # out of range
            put("nobody", odometry("nobody", 1.0, 20.0))
            put("veh1", odometry("veh1", 2.0, 20.0))  # good
            put("veh1", odometry("veh1", 1.5, 20.0))  # older than the last one
            put("veh1", odometry("veh1", 2.5, 21.0))  # good again
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and (len(velocities) < 2 or sum(health.get("rejected", {}).values()) < 5):
                time.sleep(0.1)
        finally:
            service.terminate()
            _, err = service.communicate(timeout=10)
    assert [v["speed_mps"] for v in velocities] == [20.0, 21.0]
    rejected = health["rejected"]
    assert rejected.get("invalid_payload") == 3 and rejected.get("unknown_vehicle") == 1
    assert rejected.get("out_of_order") == 1
    assert "invalid_payload" in err and service.returncode == 0
