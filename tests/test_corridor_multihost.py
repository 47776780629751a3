"""A corridor across hosts: two RSUs and a back office, each in its own network namespace on one
switch (a bridge in a fourth namespace), each RSU with its own zenoh router and its own fusion
process (`rfidnav run fusion --profile rsu --rsu ID`), the RSU routers joined through the back
office's. A vehicle's ranges at rsu1 and then at rsu2: rsu2's fusion starts its track from rsu1's
(the handover crosses hosts), and the back office sees every RSU's tracks."""

from __future__ import annotations

import json
import os
import queue
import shutil
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from rfidnav.benchmarks.pipeline import stop_processes
from tests.conftest import REPO

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        os.geteuid() != 0 or shutil.which("ip") is None, reason="needs root and iproute2 for network namespaces"
    ),
]

ADDRESSES = {"rsu1": "10.231.9.1", "rsu2": "10.231.9.2", "backoffice": "10.231.9.3"}


def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True)


@pytest.fixture
def corridor_hosts():
    tag = str(os.getpid())
    switch = f"rfidnav-sw-{tag}"
    hosts = {name: f"rfidnav-{name}-{tag}" for name in ADDRESSES}
    created: list[str] = []
    try:
        for ns in (switch, *hosts.values()):
            sh("ip", "netns", "add", ns)
            created.append(ns)
        sh("ip", "-n", switch, "link", "add", "br0", "type", "bridge")
        sh("ip", "-n", switch, "link", "set", "br0", "up")
        for i, (name, ns) in enumerate(hosts.items()):
            host_end, switch_end = f"h{i}{tag}"[:15], f"s{i}{tag}"[:15]
            sh("ip", "link", "add", host_end, "type", "veth", "peer", "name", switch_end)
            sh("ip", "link", "set", host_end, "netns", ns)
            sh("ip", "link", "set", switch_end, "netns", switch)
            sh("ip", "-n", switch, "link", "set", switch_end, "master", "br0")
            sh("ip", "-n", switch, "link", "set", switch_end, "up")
            sh("ip", "-n", ns, "addr", "add", f"{ADDRESSES[name]}/24", "dev", host_end)
            sh("ip", "-n", ns, "link", "set", host_end, "up")
            sh("ip", "-n", ns, "link", "set", "lo", "up")
    except subprocess.CalledProcessError as exc:
        for ns in created:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        pytest.skip(f"network namespaces unavailable here: {exc.stderr.decode(errors='replace').strip()}")
    try:
        yield hosts
    finally:
        for ns in created:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


# A host's router: loopback for its own services, its address for other hosts, and (an RSU) a
# link up to the back office's router. The back office's also keeps every track it is sent.
ROUTER = textwrap.dedent("""
    import json, sys, time, zenoh
    address, upstream = sys.argv[1], sys.argv[2]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/{address}:7447", "tcp/127.0.0.1:7447"]))
    conf.insert_json5("connect/endpoints", json.dumps([upstream] if upstream != "-" else []))
    conf.insert_json5("scouting/multicast/enabled", "false")
    tracks, alive = [], set()

    def on_health(sample):
        h = json.loads(sample.payload.to_bytes())
        if h["service"] == "fusion" and h["instance"] not in alive:
            alive.add(h["instance"])
            print("alive", h["instance"], flush=True)

    with zenoh.open(conf) as session:
        if upstream == "-":
            session.declare_subscriber("rfidnav/v1/demo/health/*/*", on_health)
            session.declare_subscriber(
                "rfidnav/v1/demo/rsu/*/track/*",
                lambda s: tracks.append([str(s.key_expr), json.loads(s.payload.to_bytes())]),
            )
        print("ready", flush=True)
        line = sys.stdin.readline()  # until "stop", or the test closed it (EOF)
    print(json.dumps(tracks), flush=True)
""")

# What the RSU's ranging would publish for a vehicle at 25 m/s passing its antenna (along-road
# estimates, 20 a second), and at rsu1 the speed it decoded from the tag's memory.
RANGES = textwrap.dedent("""
    import json, math, sys, time, zenoh
    from rfidnav.schemas.messages import RangeEstimate, RangeQuality, VelocityReport, VelocitySource
    from rfidnav.services.registry import load_profile
    rsu, t0, t1 = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
    site = load_profile("rsu").site
    antenna = site.rsu(rsu).antennas[0]
    epc = "300833b2ddd9014000000001"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", '["tcp/127.0.0.1:7447"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as session:
        time.sleep(0.5)
        n = int(round((t1 - t0) * 20))
        for i in range(n + 1):
            t = t0 + i * 0.05
            s = 460.0 + 25.0 * t
            along = s - antenna.s_m
            if rsu == "rsu1" and i % 2 == 0:
                speed = VelocityReport(vehicle_id="veh1", epc=epc, time_s=t, speed_mps=25.0, speed_sigma_mps=0.1,
                                       sequence=i, source=VelocitySource.TAG_MEMORY)
                session.put(f"rfidnav/v1/demo/rsu/{rsu}/velocity/veh1", speed.model_dump_json(exclude_none=True))
            estimate = RangeEstimate(rsu_id=rsu, antenna_id=antenna.antenna_id, epc=epc, time_s=t,
                                     range_m=math.hypot(along, 6.0), sigma_m=0.1, method="test", reads_used=30,
                                     quality=[RangeQuality.OK], along_road_m=along, along_sigma_m=0.1, lane=0,
                                     lane_probability=0.95)
            session.put(f"rfidnav/v1/demo/rsu/{rsu}/antenna/{antenna.antenna_id}/range/{epc}",
                        estimate.model_dump_json(exclude_none=True))
            time.sleep(0.02)
        time.sleep(0.5)
""")


def _in(ns: str, *argv: str, **kw) -> subprocess.Popen:
    return subprocess.Popen(["ip", "netns", "exec", ns, *argv], cwd=REPO, text=True, **kw)


_LINES: dict[int, queue.Queue[str]] = {}


def _lines(process: subprocess.Popen) -> queue.Queue[str]:
    """The process's stdout lines, read by a thread (a blocking read must not hang the test)."""
    if process.pid not in _LINES:
        box: queue.Queue[str] = queue.Queue()
        assert process.stdout is not None
        stream = process.stdout
        threading.Thread(target=lambda: [box.put(line.strip()) for line in stream], daemon=True).start()
        _LINES[process.pid] = box
    return _LINES[process.pid]


def _wait_for(process: subprocess.Popen, words: str, timeout_s: float, also: str | None = None) -> None:
    wanted = {words} | ({also} if also else set())
    seen: list[str] = []
    deadline = time.monotonic() + timeout_s
    while wanted and time.monotonic() < deadline:
        try:
            line = _lines(process).get(timeout=max(deadline - time.monotonic(), 0.01))
        except queue.Empty:
            break
        seen.append(line)
        wanted.discard(line)
    assert not wanted, f"never saw {sorted(wanted)}; saw {seen}"


def test_a_track_is_handed_over_between_rsu_hosts_and_the_back_office_sees_every_rsu(corridor_hosts):
    hosts = corridor_hosts
    backoffice_up = f"tcp/{ADDRESSES['backoffice']}:7447"
    processes: list[subprocess.Popen] = []
    try:
        backoffice = _in(
            hosts["backoffice"],
            sys.executable,
            "-c",
            ROUTER,
            ADDRESSES["backoffice"],
            "-",
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
        )
        processes.append(backoffice)
        _wait_for(backoffice, "ready", 30)
        for rsu in ("rsu1", "rsu2"):
            router = _in(
                hosts[rsu],
                sys.executable,
                "-c",
                ROUTER,
                ADDRESSES[rsu],
                backoffice_up,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
            )
            processes.append(router)
            _wait_for(router, "ready", 30)
            processes.append(
                _in(
                    hosts[rsu],
                    sys.executable,
                    "-m",
                    "rfidnav",
                    "run",
                    "fusion",
                    "--profile",
                    "rsu",
                    "--rsu",
                    rsu,
                    "--connect",
                    "tcp/127.0.0.1:7447",
                    "--log-level",
                    "WARNING",
                    stdout=subprocess.DEVNULL,
                )
            )
        _wait_for(backoffice, "alive rsu1", 60, also="alive rsu2")
        time.sleep(1.0)  # (rsu2's subscription to rsu1's tracks reaches rsu1's router)
        for rsu, (t0, t1) in (("rsu1", (0.0, 1.6)), ("rsu2", (24.0, 25.6))):
            driver = _in(hosts[rsu], sys.executable, "-c", RANGES, rsu, str(t0), str(t1))
            assert driver.wait(timeout=60) == 0
        time.sleep(1.0)
        assert backoffice.stdin is not None and backoffice.stdout is not None
        backoffice.stdin.write("stop\n")
        backoffice.stdin.flush()
        tracks = json.loads(_lines(backoffice).get(timeout=30))
    finally:
        for p in processes:
            if p.poll() is None and p.stdin is not None:
                p.stdin.close()  # (a router waits for "stop" on its stdin)
        stop_processes(processes)
    by_rsu: dict[str, list[dict]] = {}
    for key, track in tracks:
        by_rsu.setdefault(key.split("/")[4], []).append(track)
    assert set(by_rsu) == {"rsu1", "rsu2"}, sorted(by_rsu)
    # (its first tracks may precede the first decoded speed, which names the vehicle)
    assert max(by_rsu["rsu1"], key=lambda t: t["time_s"]).get("vehicle_id") == "veh1"
    first_at_rsu2 = min((t for t in by_rsu["rsu2"]), key=lambda t: t["time_s"])
    # rsu2 never heard the vehicle's speed or name: both came with rsu1's track
    assert first_at_rsu2.get("handed_over_from") == "rsu1" and first_at_rsu2.get("vehicle_id") == "veh1"
    assert abs(first_at_rsu2["s_m"] - (460.0 + 25.0 * 24.0)) < 0.5
    assert first_at_rsu2["lane"] == 0
