"""Two hosts in network namespaces joined by a veth pair: the vehicle's velocity injection talks
to an RSU's router across a real (virtual) network, as deployed with the vehicle/rsu profiles."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time

import pytest

from rfidnav.schemas.messages import VelocityReport
from rfidnav.services.common.fleet_keys import ENV_VAR, load_fleet_keys, write_new_keys
from rfidnav.services.common.velocity_auth import check_report
from tests.conftest import REPO

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        os.geteuid() != 0 or shutil.which("ip") is None, reason="needs root and iproute2 for network namespaces"
    ),
]

RSU_ADDR, VEH_ADDR = "10.231.7.1", "10.231.7.2"


def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True)


@pytest.fixture
def hosts():
    tag = str(os.getpid())
    rsu, veh = f"rfidnav-rsu-{tag}", f"rfidnav-veh-{tag}"
    try:
        sh("ip", "netns", "add", rsu)
        sh("ip", "netns", "add", veh)
        sh("ip", "link", "add", f"vr{tag}", "type", "veth", "peer", "name", f"vv{tag}")
        sh("ip", "link", "set", f"vr{tag}", "netns", rsu)
        sh("ip", "link", "set", f"vv{tag}", "netns", veh)
        for ns, dev, addr in ((rsu, f"vr{tag}", RSU_ADDR), (veh, f"vv{tag}", VEH_ADDR)):
            sh("ip", "-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            sh("ip", "-n", ns, "link", "set", dev, "up")
            sh("ip", "-n", ns, "link", "set", "lo", "up")
    except subprocess.CalledProcessError as exc:
        pytest.skip(f"network namespaces unavailable here: {exc.stderr.decode(errors='replace').strip()}")
    try:
        yield rsu, veh
    finally:
        for ns in (rsu, veh):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


ODOMETRY_SOURCE = textwrap.dedent("""
    import json, sys, time, zenoh
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as s:
        pub = s.declare_publisher("rfidnav/v1/demo/vehicle/veh1/odometry")
        for i in range(120):
            pub.put(json.dumps({"vehicle_id": "veh1", "time_s": 100 + i * 0.05, "speed_mps": 22.5,
                                "speed_sigma_mps": 0.3}))
            time.sleep(0.05)
""")

LISTENER = textwrap.dedent("""
    import json, sys, time, zenoh
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    got = []
    with zenoh.open(conf) as s:
        s.declare_subscriber("rfidnav/v1/demo/vehicle/*/velocity/v2x", lambda x: got.append(x.payload.to_bytes()))
        deadline = time.time() + float(sys.argv[2])
        while time.time() < deadline and len(got) < 5:
            time.sleep(0.05)
    print(json.dumps([json.loads(g) for g in got]))
""")


def test_vehicle_velocity_reaches_the_rsu_across_hosts(hosts, tmp_path):
    rsu, veh = hosts
    endpoint = f"tcp/{RSU_ADDR}:7447"
    listener = subprocess.Popen(
        ["ip", "netns", "exec", rsu, sys.executable, "-c", LISTENER, endpoint, "40"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    time.sleep(1.5)
    keys = tmp_path / "fleet-keys.toml"  # the vehicle signs its velocity with its provisioned key
    write_new_keys(keys, ["veh1"])
    service = subprocess.Popen(
        [
            "ip",
            "netns",
            "exec",
            veh,
            sys.executable,
            "-m",
            "rfidnav",
            "run",
            "velocity_injection",
            "--profile",
            "vehicle",
            "--mode",
            "peer",
            "--listen",
            f"tcp/{VEH_ADDR}:7448",
            "--connect",
            endpoint,
        ],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env={**os.environ, ENV_VAR: str(keys)},
    )
    source = subprocess.Popen(
        ["ip", "netns", "exec", veh, sys.executable, "-c", ODOMETRY_SOURCE, f"tcp/{VEH_ADDR}:7448"],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        out, err = listener.communicate(timeout=60)
    finally:
        for p in (source, service, listener):
            if p.poll() is None:
                p.terminate()
        for p in (source, service, listener):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
    reports = json.loads(out.strip().splitlines()[-1]) if out.strip() else []
    assert len(reports) >= 5, err
    assert all(r["source"] == "v2x" and r["speed_mps"] == 22.5 and r["vehicle_id"] == "veh1" for r in reports)
    # each carries the vehicle's MAC, which the RSU's consumers check with the same keys
    fleet = load_fleet_keys(keys)
    assert all(check_report(VelocityReport.model_validate(r), fleet) is None for r in reports)


RSU_PIPELINE = textwrap.dedent("""
    import json, sys, threading, time
    import zenoh
    from rfidnav import router as host_router
    listen, seconds, qos = sys.argv[1], float(sys.argv[2]), sys.argv[3] == "qos"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([listen, "tcp/127.0.0.1:7447"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if qos:
        host_router.apply(conf, "demo")

    def client():
        c = zenoh.Config()
        c.insert_json5("mode", '"client"')
        c.insert_json5("connect/endpoints", '["tcp/127.0.0.1:7447"]')
        c.insert_json5("scouting/multicast/enabled", "false")
        return zenoh.open(c)

    arrivals = []
    with zenoh.open(conf), client() as sub_session, client() as pub_session:
        sub_session.declare_subscriber("rfidnav/v1/demo/rsu/*/track/*", lambda s: arrivals.append(time.monotonic()))
        pub = pub_session.declare_publisher("rfidnav/v1/demo/rsu/rsu1/track/300833b2ddd9014000000001",
                                            congestion_control=zenoh.CongestionControl.BLOCK)
        start = time.monotonic()
        print("ready", flush=True)
        payload = b"x" * 2000
        while time.monotonic() - start < seconds:  # a local pipeline: 500 tracks/s, 1 MB/s
            pub.put(payload)
            time.sleep(0.002)
    gaps = [b - a for a, b in zip(arrivals, arrivals[1:])]
    print(json.dumps({"received": len(arrivals), "max_gap_s": max(gaps) if gaps else None}), flush=True)
""")

REMOTE_SUBSCRIBER = textwrap.dedent("""
    import json, sys, time
    import zenoh
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
    c.insert_json5("scouting/multicast/enabled", "false")
    arrivals = []
    with zenoh.open(c) as s:
        s.declare_subscriber("rfidnav/v1/demo/rsu/*/track/*", lambda x: arrivals.append(time.time()))
        time.sleep(float(sys.argv[2]))
    print(json.dumps(arrivals), flush=True)
""")


def test_a_cut_link_never_stalls_the_local_pipeline_and_traffic_resumes(hosts):
    """10 s without the link to the other host: this host's own subscriber keeps receiving (the
    router drops telemetry for the dead link instead of blocking), and the other host receives
    again within 3 s of the link's return."""
    rsu, veh = hosts
    tag = str(os.getpid())
    endpoint = f"tcp/{RSU_ADDR}:7447"
    pipeline = subprocess.Popen(
        ["ip", "netns", "exec", rsu, sys.executable, "-c", RSU_PIPELINE, endpoint, "22", "qos"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    remote = None
    try:
        assert pipeline.stdout is not None and pipeline.stdout.readline().strip() == "ready"
        remote = subprocess.Popen(
            ["ip", "netns", "exec", veh, sys.executable, "-c", REMOTE_SUBSCRIBER, endpoint, "19"],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        time.sleep(4.0)
        sh("ip", "-n", rsu, "link", "set", f"vr{tag}", "down")
        cut_at = time.time()
        time.sleep(10.0)
        sh("ip", "-n", rsu, "link", "set", f"vr{tag}", "up")
        back_at = time.time()
        local = json.loads(pipeline.communicate(timeout=60)[0].strip().splitlines()[-1])
        arrivals = json.loads(remote.communicate(timeout=60)[0].strip().splitlines()[-1])
    finally:
        for p in (pipeline, remote):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    assert local["received"] > 5000 and local["max_gap_s"] < 0.5, local
    before = [t for t in arrivals if t < cut_at]
    after = [t for t in arrivals if t > back_at]
    assert before and after, (len(before), len(after))
    assert after[0] - back_at < 3.0, after[0] - back_at
