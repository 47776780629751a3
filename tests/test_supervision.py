"""Supervision with real processes: a service that is killed, stopped or told to exit is restarted
within 5 s while the others keep running; a forged ``sim_status`` stops nothing; the summary and
exit code say what was restarted."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from rfidnav.replay import recorded_messages
from rfidnav.services.shell.bus import ZenohSettings, open_session
from tests.test_system import launch, wait_for_port

pytestmark = pytest.mark.slow


def service_pid(service: str, launcher_pid: int) -> int | None:
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().split(b"\0")
            state = (entry / "stat").read_text().split()[2]
        except OSError:
            continue
        if state == "Z":
            continue
        words = [w.decode(errors="replace") for w in cmd]
        if "run" in words and service in words and str(launcher_pid) in words:
            return int(entry.name)
    return None


def wait_new_pid(service: str, launcher_pid: int, old: int, timeout_s: float) -> float:
    start = time.monotonic()
    while time.monotonic() - start < timeout_s:
        pid = service_pid(service, launcher_pid)
        if pid is not None and pid != old:
            return time.monotonic() - start
        time.sleep(0.1)
    raise AssertionError(f"{service} not restarted within {timeout_s} s")


def test_killed_stopped_and_exited_services_are_restarted_and_forged_status_stops_nothing(endpoint, tmp_path):
    run_dir = tmp_path / "runs"
    launcher = launch(endpoint, run_dir, duration=55.0, speed=1.0)
    try:
        wait_for_port(endpoint)
        deadline = time.monotonic() + 60
        while service_pid("sim", launcher.pid) is None:  # the sim starts once every service is alive
            assert time.monotonic() < deadline and launcher.poll() is None, "services never came up"
            time.sleep(0.2)
        time.sleep(3.0)
        # a forged end of scenario from another client: ignored (it used to end an RSU with exit 0)
        with open_session(ZenohSettings(mode="client", connect=[endpoint])) as session:
            forged = {"scenario": "x", "seed": 0, "time_s": 1.0, "duration_s": 1.0, "finished": True}
            session.put("rfidnav/v1/demo/sim/status", json.dumps({**forged, "reads_generated": 0}))
            # and forged V2X speeds for a real vehicle: a parked car at 14 m/s, a made-up MAC
            for i in range(20):
                fake = {
                    "vehicle_id": "veh1",
                    "epc": "300833b2ddd9014000000001",
                    "time_s": 5.0 + 0.1 * i,
                    "speed_mps": 14.0,
                    "speed_sigma_mps": 0.1,
                    "source": "v2x",
                    "sequence": 60000 + i,
                    "key_id": 0,
                    "mac": "0" * 32,
                }
                session.put("rfidnav/v1/demo/vehicle/veh1/velocity/v2x", json.dumps(fake))
            refused: dict[str, int] = {}

            def on_health(sample):
                health = json.loads(sample.payload.to_bytes())
                refused[health["service"]] = health.get("rejected", {}).get("velocity_forged", 0)

            sub = session.declare_subscriber("rfidnav/v1/demo/health/*/*", on_health)
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and not (refused.get("ranging") and refused.get("fusion")):
                time.sleep(0.1)
            sub.undeclare()
        assert refused.get("ranging") == 20 and refused.get("fusion") == 20, refused
        assert launcher.poll() is None
        outages = {}
        windows: dict[str, tuple[float, float]] = {}  # wall clock, as the recorder logs: signal -> back
        for service, how in (
            ("ranging", signal.SIGKILL),
            ("fusion", signal.SIGSTOP),
            ("recorder", signal.SIGTERM),
            ("reader_gateway", signal.SIGKILL),
            ("velocity_injection", signal.SIGSTOP),
            ("lane_positioning", signal.SIGTERM),
        ):
            pid = service_pid(service, launcher.pid)
            assert pid is not None, service
            others = {s: service_pid(s, launcher.pid) for s in ("sim", "ranging", "recorder") if s != service}
            signalled = time.time()
            os.kill(pid, how)
            outages[service] = wait_new_pid(service, launcher.pid, pid, timeout_s=5.0)
            windows[service] = (signalled, time.time())
            # nobody else went down with it
            assert {s: service_pid(s, launcher.pid) for s in others} == others
            time.sleep(2.0)
        out, _ = launcher.communicate(timeout=120)
    finally:
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGINT)
            try:
                launcher.wait(timeout=15)
            except subprocess.TimeoutExpired:
                launcher.kill()
    assert launcher.returncode == 3, out[-3000:]  # finished, with restarts
    assert "6 restart(s)" in out
    assert "scenario finished: yes" in out  # the summary reads the run's files as one
    for reason in ("killed by signal SIGKILL", "no health for", "exited with code 0"):
        assert reason in out
    assert all(delay <= 5.0 for delay in outages.values()), outages
    # the recorder resumed into a new file; both are complete MCAP files
    assert (run_dir / "t.mcap").exists() and (run_dir / "t.restart1.mcap").exists()
    from mcap.reader import make_reader

    for path in (run_dir / "t.mcap", run_dir / "t.restart1.mcap"):
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
            assert summary is not None and summary.statistics.message_count > 100
    # the recording has a gap only during an outage: each service's 1 Hz health misses more than
    # 2.5 s only while that service, or the recorder, was down (a restarted service takes up to
    # 8 s, its imports and zenoh session, to publish again)
    health = [m for path in sorted(run_dir.glob("t*.mcap")) for m in recorded_messages(path, {"health"})]
    by_service: dict[str, list[float]] = {}
    for message in health:
        by_service.setdefault(json.loads(message.payload)["service"], []).append(message.log_time_ns / 1e9)
    for service in windows:
        times = sorted(by_service[service])
        for before, after in zip(times, times[1:]):
            if after - before <= 2.5:
                continue
            down = [windows[s] for s in (service, "recorder")]
            assert any(before >= start - 2.5 and after <= end + 8.0 for start, end in down), (
                service,
                before - windows["ranging"][0],
                after - windows["ranging"][0],
            )
