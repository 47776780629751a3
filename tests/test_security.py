"""Zenoh security across real hosts (network namespaces): a client without a certificate from
the deployment's CA cannot connect, and an authenticated vehicle can publish only under its own
vehicle keys; nothing else it sends reaches the RSU's subscribers."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time

import pytest

from rfidnav.security import make_test_ca
from tests.conftest import REPO
from tests.test_multihost import RSU_ADDR, hosts  # noqa: F401  (the fixture)

pytestmark = pytest.mark.slow
needs_namespaces = pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("ip") is None, reason="needs root and iproute2 for network namespaces"
)

RSU_ROUTER = textwrap.dedent("""
    import json, sys, time
    from pathlib import Path
    import zenoh
    from rfidnav.security import secure_router
    from rfidnav.services.common.config import load_profile
    certs, listen, seconds = Path(sys.argv[1]), sys.argv[2], float(sys.argv[3])
    profile = load_profile("rsu")
    conf = secure_router(profile, certs, "rsu1", [listen, "tcp/127.0.0.1:7447"], [], None)
    got = []
    with zenoh.open(conf) as router:
        local = zenoh.Config()
        local.insert_json5("mode", '"client"')
        local.insert_json5("connect/endpoints", '["tcp/127.0.0.1:7447"]')
        local.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(local) as subscriber:  # one of the RSU's own services
            subscriber.declare_subscriber("rfidnav/v1/demo/**", lambda s: got.append(str(s.key_expr)))
            print("ready", flush=True)
            time.sleep(seconds)
    print(json.dumps(sorted(set(got))), flush=True)
""")

VEHICLE_CLIENT = textwrap.dedent("""
    import json, sys, time
    import zenoh
    endpoint, ca, name = sys.argv[1], sys.argv[2], sys.argv[3]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    tls = {"root_ca_certificate": ca}
    if name != "-":
        tls.update({"connect_certificate": name + ".pem", "connect_private_key": name + ".key", "enable_mtls": True})
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    try:
        session = zenoh.open(conf)
    except zenoh.ZError:
        print("refused", flush=True)
        sys.exit(0)
    with session:
        for key in sys.argv[4:]:
            for _ in range(5):
                session.put(key, b'{}')
                time.sleep(0.02)
        time.sleep(0.5)
    print("connected", flush=True)
""")

ATTEMPTS = [
    "rfidnav/v1/demo/vehicle/veh1/velocity/v2x",  # its own: allowed
    "rfidnav/v1/demo/vehicle/veh1/odometry",  # its own: allowed
    "rfidnav/v1/demo/vehicle/veh2/velocity/v2x",  # another vehicle's
    "rfidnav/v1/demo/rsu/rsu1/velocity/veh1",  # only an RSU decodes tag memory
    "rfidnav/v1/demo/rsu/rsu1/track/300833b2ddd9014000000001",  # an RSU's output
    "rfidnav/v1/demo/rsu/rsu1/antenna/1/range/300833b2ddd9014000000001",  # an RSU's output
    "rfidnav/v1/demo/health/fusion/rsu1",  # another host's health
    "rfidnav/v1/demo/sim/status",  # the simulator's, refused outside the sim profile
]
# another RSU of the site, authenticated: it writes its own outputs, never rsu1's
RSU_ATTEMPTS = [
    "rfidnav/v1/demo/rsu/rsu2/track/300833b2ddd9014000000001",  # its own: allowed
    "rfidnav/v1/demo/rsu/rsu1/track/300833b2ddd9014000000001",  # rsu1's track
    "rfidnav/v1/demo/rsu/rsu1/track/300833b2ddd9014000000001/location_fix",  # rsu1's
    "rfidnav/v1/demo/rsu/rsu1/antenna/1/range/300833b2ddd9014000000001",  # rsu1's range
    "rfidnav/v1/demo/vehicle/veh1/velocity/v2x",  # a vehicle's
    "rfidnav/v1/demo/rsu/rsu1/velocity/veh1",  # what rsu1 decoded
]


@needs_namespaces
def test_only_authenticated_hosts_connect_and_a_vehicle_writes_only_its_own_keys(hosts, tmp_path):  # noqa: F811
    rsu, veh = hosts
    certs, rogue = tmp_path / "certs", tmp_path / "rogue"
    make_test_ca(certs, ["rsu1", "rsu2", "veh1"], addresses={"rsu1": [RSU_ADDR]})
    make_test_ca(rogue, ["veh1"])  # the right name, from another CA
    endpoint = f"tls/{RSU_ADDR}:7447"
    router = subprocess.Popen(
        ["ip", "netns", "exec", rsu, sys.executable, "-c", RSU_ROUTER, str(certs), endpoint, "12"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert router.stdout is not None and router.stdout.readline().strip() == "ready", router.stderr.read()
        time.sleep(0.5)

        def client(ca, name, *keys, to=endpoint):
            done = subprocess.run(
                ["ip", "netns", "exec", veh, sys.executable, "-c", VEHICLE_CLIENT, to, str(ca), name, *keys],
                cwd=REPO,
                capture_output=True,
                text=True,
                timeout=30,
            )
            return done.stdout.strip().splitlines()[-1] if done.stdout.strip() else done.stderr[-500:]

        assert client(certs / "ca.pem", "-", ATTEMPTS[0]) == "refused"  # no certificate
        assert client(certs / "ca.pem", str(rogue / "veh1"), ATTEMPTS[0]) == "refused"  # another CA's
        assert client(certs / "ca.pem", str(certs / "veh1"), ATTEMPTS[0], to=f"tcp/{RSU_ADDR}:7447") == "refused"
        assert client(certs / "ca.pem", str(certs / "veh1"), *ATTEMPTS) == "connected"
        assert client(certs / "ca.pem", str(certs / "rsu2"), *RSU_ATTEMPTS) == "connected"
        out, err = router.communicate(timeout=30)
    finally:
        if router.poll() is None:
            router.kill()
            router.wait()
    received = json.loads(out.strip().splitlines()[-1])
    assert received == sorted(ATTEMPTS[:2] + RSU_ATTEMPTS[:1]), (received, err[-2000:])


def test_the_demo_runs_secure_and_leaves_no_keys_behind(endpoint, tmp_path):
    """`rfidnav up --profile sim --secure`: a throw-away CA, TLS beside loopback, access control
    on every topic; the run finishes with tracks, and its certificates are gone afterwards."""
    import glob
    import tempfile

    before = set(glob.glob(f"{tempfile.gettempdir()}/rfidnav-certs-*"))
    done = subprocess.run(
        [sys.executable, "-m", "rfidnav", "up", "--profile", "sim", "--secure", "--name", "s", "--duration", "10",
         "--speed", "2", "--listen", endpoint, "--runs-dir", str(tmp_path), "--quiet"],
        cwd=REPO, capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "fused track along-road s" in done.stdout and "scenario finished: yes" in done.stdout
    assert set(glob.glob(f"{tempfile.gettempdir()}/rfidnav-certs-*")) == before
    assert not list(tmp_path.rglob("*.key"))
