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
