"""The one service shell, in process over a real zenoh session: a core that raises is counted,
not fatal; the input journal records what the core got; a final health goes out on stop."""

from __future__ import annotations

import json
import threading
import time

from pydantic import BaseModel

from rfidnav.schemas.messages import VehicleOdometry
from rfidnav.services.common.core import CoreBase, Output
from rfidnav.services.shell.bus import ZenohSettings, open_session
from rfidnav.services.shell.service import ServiceContext, ServiceShell, run_message_service

ODOMETRY = "rfidnav/v1/demo/vehicle/veh1/odometry"


class _FragileCore(CoreBase):
    """Echoes odometry as velocity-less health detail; raises on one speed (a core bug)."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[float] = []

    def handle(self, topic: str, fields: dict[str, str], message: BaseModel) -> list[Output]:
        assert isinstance(message, VehicleOdometry)
        if message.speed_mps == 13.0:
            raise ZeroDivisionError("a bug")
        self.seen.append(message.speed_mps)
        return []


def _odometry(t: float, speed: float) -> bytes:
    return json.dumps({"vehicle_id": "veh1", "time_s": t, "speed_mps": speed, "speed_sigma_mps": 0.2}).encode()


def _wait(condition, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not condition():
        time.sleep(0.05)
    return condition()


def test_a_core_error_is_counted_and_the_shell_says_goodbye(endpoint):
    health: list[dict] = []
    journals: list[dict] = []
    core = _FragileCore()
    ctx = ServiceContext(
        name="probe", instance="t", site_id="demo", zenoh=ZenohSettings(mode="client", connect=[endpoint])
    )
    with open_session(ZenohSettings(mode="router", listen=[endpoint])) as session:
        session.declare_subscriber(
            "rfidnav/v1/demo/health/probe/t", lambda s: health.append(json.loads(s.payload.to_bytes()))
        )
        session.declare_subscriber(
            "rfidnav/v1/demo/journal/probe/t", lambda s: journals.append(json.loads(s.payload.to_bytes()))
        )
        service = threading.Thread(target=run_message_service, args=(ctx, core, ("odometry",)), daemon=True)
        service.start()
        try:
            assert _wait(lambda: bool(health)), "no health from the shell"
            for t, speed in ((1.0, 10.0), (2.0, 13.0), (3.0, 12.0)):
                session.put(ODOMETRY, _odometry(t, speed))
            assert _wait(lambda: len(core.seen) == 2)
        finally:
            ctx.stop.set()
            service.join(timeout=10)
        assert not service.is_alive()
        assert _wait(lambda: health[-1]["state"] == "stopping")
    assert core.seen == [10.0, 12.0]
    final = health[-1]
    assert final["rejected"] == {"core_error": 1} and final["received"] == {"odometry": 3}
    assert final["last_input_time_s"] == 3.0
    assert sum(len(j["entries"]) for j in journals) == 3  # the journal holds what the core was handed


def test_the_shell_closes_its_session_when_entering_fails(endpoint, monkeypatch):
    """A failure half-way through start-up (here: an unknown input topic) leaves nothing open."""
    ctx = ServiceContext(
        name="probe", instance="t", site_id="demo", zenoh=ZenohSettings(mode="peer", listen=[endpoint])
    )
    try:
        with ServiceShell(ctx, _FragileCore(), ("no_such_topic",)):
            raise AssertionError("entered with an unknown topic")
    except KeyError:
        pass
    # the port is free again: a new session can listen on it
    with open_session(ZenohSettings(mode="peer", listen=[endpoint])):
        pass


class _WantingCore(CoreBase):
    """Wants the V2X speed of whichever vehicles ``want`` names; keeps what it was handed."""

    def __init__(self) -> None:
        super().__init__()
        self.want: set[str] = set()
        self.seen: list[str] = []

    def wanted(self, topic: str) -> set[str]:
        return set(self.want) if topic == "velocity" else set()

    def handle(self, topic: str, fields: dict[str, str], message: BaseModel) -> list[Output]:
        self.seen.append(fields["vehicle"])
        return []


def _velocity(vehicle: str, t: float) -> bytes:
    return json.dumps(
        {
            "vehicle_id": vehicle,
            "epc": "300833b2ddd9014000000001",
            "time_s": t,
            "speed_mps": 20.0,
            "speed_sigma_mps": 0.1,
            "sequence": int(t * 10),
            "source": "v2x",
        }
    ).encode()


def test_an_on_demand_input_is_subscribed_per_wanted_vehicle_and_dropped_after_it_is_not(endpoint, monkeypatch):
    """A one-RSU process takes a vehicle's V2X speed only while its core wants that vehicle: none
    before, the wanted vehicle's and not another's while, none once the subscription lapsed."""
    from rfidnav.services.shell import service as shell_module

    monkeypatch.setattr(shell_module, "WANTED_LINGER_S", 0.5)
    core = _WantingCore()
    ctx = ServiceContext(
        name="probe", instance="w", site_id="demo", zenoh=ZenohSettings(mode="client", connect=[endpoint])
    )
    health: list[dict] = []
    args = (ctx, core, ("velocity",))
    kwargs = {"selectors": {"velocity": ()}, "on_demand": ("velocity",)}
    with open_session(ZenohSettings(mode="router", listen=[endpoint])) as session:
        session.declare_subscriber("rfidnav/v1/demo/health/probe/w", lambda s: health.append(1))
        service = threading.Thread(target=run_message_service, args=args, kwargs=kwargs, daemon=True)
        service.start()
        try:
            assert _wait(lambda: bool(health)), "no health from the shell"

            def send(t: float) -> None:
                for vehicle in ("veh1", "veh2"):
                    session.put(f"rfidnav/v1/demo/vehicle/{vehicle}/velocity/v2x", _velocity(vehicle, t))

            send(1.0)
            time.sleep(0.5)
            assert core.seen == []  # nobody wanted yet: not subscribed
            core.want = {"veh1"}
            t = 2.0
            while not core.seen and t < 60.0:  # (until the subscription is declared and routed)
                send(t)
                t += 0.1
                time.sleep(0.1)
            assert set(core.seen) == {"veh1"}
            core.want = set()
            time.sleep(1.5)  # (past the linger)
            before = len(core.seen)
            send(t + 1.0)
            time.sleep(0.5)
            assert len(core.seen) == before
        finally:
            ctx.stop.set()
            service.join(timeout=10)
