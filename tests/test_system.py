"""Real processes over a real zenoh router on loopback: the launcher, every service, a user's script."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from rfidnav.replay import mcap_records, replay
from rfidnav.schemas.topics import TOPICS, match_key
from rfidnav.services.common.config import load_profile
from tests.conftest import REPO

pytestmark = pytest.mark.slow


def readme_snippet(endpoint: str, seconds: float) -> str:
    """The README's 'print fused tracks' snippet, pointed at this test's router."""
    text = (REPO / "README.md").read_text()
    match = re.search(r"<!-- snippet:print_tracks -->\s*```python\n(.*?)```", text, re.S)
    assert match, "README lost its print_tracks snippet"
    code = match.group(1)
    assert len(code.strip().splitlines()) <= 12
    return code.replace("tcp/127.0.0.1:7447", endpoint).replace("time.sleep(60)", f"time.sleep({seconds})")


def run_processes(run_dir: Path, launcher_pid: int) -> list[int]:
    """PIDs of the launcher and of every service it started (they carry its pid)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            mine = str(run_dir) in cmd or f"--parent-pid {launcher_pid} " in cmd + " "
            if mine and int(entry.name) != os.getpid():
                pids.append(int(entry.name))
    return pids


def wait_for_port(endpoint: str, timeout: float = 30.0) -> None:
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            socket.create_connection((host, int(port)), timeout=0.5).close()
            return
        except OSError:
            time.sleep(0.1)
    raise TimeoutError(endpoint)


def launch(endpoint: str, run_dir: Path, duration: float, speed: float) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rfidnav",
            "up",
            "--profile",
            "sim",
            "--name",
            "t",
            "--duration",
            str(duration),
            "--speed",
            str(speed),
            "--listen",
            endpoint,
            "--runs-dir",
            str(run_dir),
            "--quiet",
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def test_demo_runs_end_to_end_and_a_user_script_receives_tracks(endpoint, tmp_path):
    run_dir = tmp_path / "runs"
    # 18 s at 2x: long enough that a loaded machine's slow start (a fresh clone compiles its
    # kernels) still leaves the simulator running when `rfidnav status` looks (at 14 s it had
    # finished once, and the table had every service but it)
    launcher = launch(endpoint, run_dir, duration=18.0, speed=2.0)
    script = tmp_path / "print_tracks.py"
    script.write_text(readme_snippet(endpoint, seconds=20))
    wait_for_port(endpoint)  # a user starts the script while the demo runs
    user = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    echo = subprocess.run(
        [
            sys.executable,
            "-m",
            "rfidnav",
            "echo",
            "rfidnav/v1/demo/vehicle/*/odometry",
            "--count",
            "3",
            "--duration",
            "20",
            "--connect",
            endpoint,
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=40,
    )
    wanted = ("ranging", "fusion", "reader_gateway", "recorder", "sim")
    for _ in range(4):  # each service is seen once it has published a health, while the run lasts
        status = subprocess.run(
            [sys.executable, "-m", "rfidnav", "status", "--connect", endpoint, "--seconds", "2.5"],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=40,
        )
        if all(service in status.stdout for service in wanted) or launcher.poll() is not None:
            break
    try:
        out, _ = launcher.communicate(timeout=120)
        user_out, _ = user.communicate(timeout=40)
    finally:
        for p in (launcher, user):
            if p.poll() is None:
                p.kill()
    assert launcher.returncode == 0, out
    lines = [json.loads(line) for line in echo.stdout.splitlines() if line.startswith("{")]
    assert len(lines) == 3 and all(x["encoding"].startswith("application/json;rfidnav.VehicleOdometry") for x in lines)
    for service in wanted:
        assert service in status.stdout, status.stdout
    track_lines = [line for line in user_out.splitlines() if " lane " in line and " s=" in line]
    assert len(track_lines) > 10, user_out
    assert "messages per topic" in out and "lane-correct rate" in out

    mcap_path = run_dir / "t.mcap"
    with open(mcap_path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        seen = {match_key(c.topic)[0].name for c in summary.channels.values()}
        counts = {}
        fix_lags = []
        for _, channel, message in reader.iter_messages():
            name = match_key(channel.topic)[0].name
            counts[name] = counts.get(name, 0) + 1
            if name == "location_fix":  # Foxglove's message time must line up with the log time
                stamp = json.loads(message.data)["timestamp"]
                fix_lags.append(message.log_time / 1e9 - (stamp["sec"] + stamp["nsec"] / 1e9))
    assert fix_lags and all(-0.5 < lag < 1.0 for lag in fix_lags), (min(fix_lags), max(fix_lags))
    for t in TOPICS:
        if t.logged:
            assert t.name in seen and counts.get(t.name, 0) > 0, f"{t.name} missing from the recording"
        else:
            assert t.name not in seen
    assert not run_processes(run_dir, launcher.pid)
    # Deterministic replay of the live run: each service's core, fed the recorded inputs in the
    # order its input journal gives, reproduces every output it published (the recorder's own
    # receive order interleaves a two-input service's topics differently)
    profile = load_profile("sim")
    for service in ("velocity_injection", "ranging", "fusion", "lane_positioning"):
        result = replay(mcap_records(mcap_path), profile, service)
        assert result.order.startswith("input journal") and result.missing_inputs == 0, (service, result)
        assert result.recorded > 0 and result.matched == result.recorded, (service, result.mismatches)


def test_ctrl_c_stops_every_process_within_3_s_and_finishes_the_recording(endpoint, tmp_path):
    run_dir = tmp_path / "runs"
    launcher = launch(endpoint, run_dir, duration=120.0, speed=1.0)
    try:
        deadline = time.monotonic() + 60
        part = run_dir / "t.mcap.part"
        while time.monotonic() < deadline and not (part.exists() and part.stat().st_size > 20_000):
            assert launcher.poll() is None, launcher.stdout.read()
            time.sleep(0.2)
        assert part.exists(), "recording never started"
        assert len(run_processes(run_dir, launcher.pid)) >= 8  # launcher + 7 services
        launcher.send_signal(signal.SIGINT)
        sent = time.monotonic()
        while run_processes(run_dir, launcher.pid) and time.monotonic() - sent < 10:
            time.sleep(0.05)
        elapsed = time.monotonic() - sent
        assert not run_processes(run_dir, launcher.pid), "processes left after SIGINT"
        assert elapsed < 3.0, f"took {elapsed:.2f} s to stop"
    finally:
        if launcher.poll() is None:
            launcher.kill()
        launcher.communicate(timeout=10)
    with open(run_dir / "t.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > 100
