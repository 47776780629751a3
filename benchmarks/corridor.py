"""The corridor at 1x real time: eight RSUs and a hundred vehicles, as the whole launcher runs it.

    rfidnav bench --corridor [--sets both|per-rsu|site] [--duration 90] [--speed 1] [--json]

Runs ``rfidnav up --profile corridor`` (the simulator, eight emulated LLRP readers, and either one
service set per RSU, ``rsu_service_sets``, or one gateway, ranging and fusion for the whole site,
the baseline, in the same run) with this process as an outside zenoh client of its router: it
keeps the arrival time of every tag read and every track and matches them by EPC and read time.
A read's latency is from its tag_read's arrival to the arrival of the track its range updated;
the first ``--settle`` seconds (start-up) are left out. Also printed: CPU per service (all of its
processes), the messages the services dropped from their inboxes, the fused along-road error
and lane-correct rate from the run's recording (the launcher's own summary), and the handovers.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from rfidnav.benchmarks.pipeline import _client_config, _cpu_seconds, _percentiles
from rfidnav.launcher import free_port_block
from rfidnav.services.common.config import DEPLOY_DIR

PROFILE = DEPLOY_DIR / "profiles" / "corridor.toml"
SITE_ID = "corridor"


@dataclass
class CorridorFigures:
    sets: str  # "per-rsu" or "site"
    speed: float  # simulated seconds per wall second
    processes: int
    reads_per_s: float
    tracks_per_read: float
    read_to_track_ms: tuple[float, float, float]  # p50, p99, max
    cpu_share: dict[str, float]  # of one core, per service (all of its processes)
    machine_busy: float  # of both cores, over the window
    dropped: int  # messages the services' inboxes dropped (their health)
    fused_rmse_m: float | None
    fused_lane_correct: float | None
    handovers: int
    handovers_refused: int
    gated: int


def _profile(directory: Path, per_rsu: bool, endpoint: str) -> Path:
    """The shipped corridor profile, with or without a service set per RSU."""
    text = PROFILE.read_text()
    site, scenario = (DEPLOY_DIR / "sites" / "corridor.toml").resolve(), _scenario()
    text = text.replace('site = "../sites/corridor.toml"', f"site = {json.dumps(str(site))}")
    text = text.replace('scenario = "../../sim/scenarios/corridor.toml"', f"scenario = {json.dumps(str(scenario))}")
    text = text.replace("rsu_service_sets = true", f"rsu_service_sets = {'true' if per_rsu else 'false'}")
    text = text.replace('router_listen = ["tcp/127.0.0.1:7447"]', f"router_listen = [{json.dumps(endpoint)}]")
    text = text.replace('connect = ["tcp/127.0.0.1:7447"]', f"connect = [{json.dumps(endpoint)}]")
    path = directory / f"corridor-{'per-rsu' if per_rsu else 'site'}.toml"
    path.write_text(text)
    return path


def _scenario() -> Path:
    from rfidnav.sim.corridor import SIM_DIR

    return SIM_DIR / "scenarios" / "corridor.toml"


def _children(pid: int) -> dict[int, str]:
    """pid -> service name of the launcher's service processes ("ranging", ...)."""
    out: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            if int(stat[1]) != pid:
                continue
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        words = [a.decode(errors="replace") for a in argv]
        if "run" in words:
            out[int(entry.name)] = words[words.index("run") + 1]
    return out


def _machine_cpu() -> tuple[float, float]:
    """(busy, total) jiffies of the whole machine."""
    fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = fields[3] + fields[4]
    return sum(fields) - idle, sum(fields)


def run_corridor(per_rsu: bool, duration_s: float, settle_s: float, speed: float = 1.0) -> CorridorFigures:
    import zenoh

    from rfidnav.report import read_mcap, summarize
    from rfidnav.schemas.topics import topic

    port = free_port_block(1)
    endpoint = f"tcp/127.0.0.1:{port}"
    arrivals: dict[str, list[tuple[float, bytes]]] = {"read": [], "track": []}
    health: dict[tuple[str, str], dict] = {}

    def keep(kind: str):
        box = arrivals[kind]
        return lambda sample: box.append((time.monotonic(), sample.payload.to_bytes()))

    def on_health(sample) -> None:
        h = json.loads(sample.payload.to_bytes())
        health[(h.get("service", "?"), h.get("instance", "?"))] = h

    with tempfile.TemporaryDirectory() as tmp:
        profile = _profile(Path(tmp), per_rsu, endpoint)
        launcher = subprocess.Popen(
            [sys.executable, "-m", "rfidnav", "up", "--profile", str(profile), "--quiet", "--name", "corridor"]
            + ["--runs-dir", tmp, "--duration", str(duration_s), "--speed", str(speed)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            deadline = time.monotonic() + 120.0
            session = None
            while session is None and time.monotonic() < deadline:
                try:
                    session = zenoh.open(_client_config(endpoint))
                except zenoh.ZError:
                    time.sleep(0.5)
            if session is None:
                raise RuntimeError("the launcher's router did not come up")
            with session:
                session.declare_subscriber(topic("rsu_tag_read").selector(site=SITE_ID), keep("read"))
                session.declare_subscriber(topic("track").selector(site=SITE_ID), keep("track"))
                session.declare_subscriber(topic("health").selector(site=SITE_ID), on_health)
                while not arrivals["read"] and time.monotonic() < deadline:
                    time.sleep(0.1)
                if not arrivals["read"]:
                    raise RuntimeError("no tag read within 120 s of the start")
                time.sleep(settle_s)
                children = _children(launcher.pid)
                cpu_start = {pid: _cpu_seconds(pid) for pid in children}
                machine_start = _machine_cpu()
                window_start = time.monotonic()
                wall_s = duration_s / speed
                while launcher.poll() is None and time.monotonic() - window_start < wall_s - settle_s - 2.0:
                    time.sleep(0.5)
                window_end = time.monotonic()
                cpu = {pid: _cpu_seconds(pid) - cpu_start[pid] for pid in children}
                machine_end = _machine_cpu()
                final_health = dict(health)
                launcher.wait(timeout=180.0)
        finally:
            if launcher.poll() is None:
                launcher.terminate()
                launcher.wait(timeout=30.0)
        report = summarize(read_mcap(Path(tmp) / "corridor.mcap"))
    seconds = window_end - window_start
    shares: dict[str, float] = {}
    for pid, name in children.items():
        shares[name] = shares.get(name, 0.0) + cpu[pid] / seconds
    busy = (machine_end[0] - machine_start[0]) / max(machine_end[1] - machine_start[1], 1)
    read_at: dict[tuple[str, float], float] = {}
    for arrived, payload in arrivals["read"]:
        m = json.loads(payload)
        read_at.setdefault((m["epc"], m["time_s"]), arrived)
    reads = [key for key, t in read_at.items() if window_start <= t < window_end]
    tracked: dict[tuple[str, float], float] = {}
    for arrived, payload in arrivals["track"]:
        m = json.loads(payload)
        tracked.setdefault((m["epc"], m["time_s"]), arrived)
    latency = [tracked[key] - read_at[key] for key in reads if key in tracked]
    fusion_health = [h for (service, _), h in final_health.items() if service == "fusion"]

    def diag(name: str) -> int:
        return int(sum(float(h.get("detail", {}).get(name, 0)) for h in fusion_health))

    n = max(len(reads), 1)
    return CorridorFigures(
        sets="per-rsu" if per_rsu else "site",
        speed=speed,
        processes=len(children),
        reads_per_s=len(reads) / seconds,
        tracks_per_read=len(latency) / n,
        read_to_track_ms=_percentiles(latency),
        cpu_share=shares,
        machine_busy=busy,
        dropped=int(sum(h.get("dropped", 0) for h in final_health.values())),
        fused_rmse_m=report.fused_s.rmse if report.fused_s else None,
        fused_lane_correct=report.fused_lane_correct,
        handovers=diag("handovers"),
        handovers_refused=diag("handovers_refused"),
        gated=diag("gated"),
    )


def print_table(runs: list[CorridorFigures]) -> None:
    services = sorted({name for r in runs for name in r.cpu_share})
    print(
        "| service sets | sim speed | processes | RSU reads/s (wall) | tracks / read "
        "| read -> track p50 / p99 / max ms "
        "| dropped | fused along-road RMSE m | fused lane-correct | handovers (refused) | gated ranges "
        f"| machine busy | CPU of a core: {' / '.join(services)} |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in runs:
        rmse = "-" if r.fused_rmse_m is None else f"{r.fused_rmse_m:.3f}"
        lane = "-" if r.fused_lane_correct is None else f"{100 * r.fused_lane_correct:.1f} %"
        cpu = " / ".join(f"{100 * r.cpu_share.get(s, 0.0):.0f} %" for s in services)
        print(
            f"| {r.sets} | {r.speed:g}x | {r.processes} | {r.reads_per_s:,.0f} | {r.tracks_per_read:.2f} | "
            f"{' / '.join(f'{x:.1f}' for x in r.read_to_track_ms)} | "
            f"{r.dropped} | {rmse} | {lane} | {r.handovers} ({r.handovers_refused}) | {r.gated} | "
            f"{100 * r.machine_busy:.0f} % | {cpu} |"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="rfidnav bench --corridor",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--sets", choices=("both", "per-rsu", "site"), default="both")
    parser.add_argument("--duration", type=float, default=90.0, help="simulated seconds per run")
    parser.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="simulated seconds per wall second (below 1: the same traffic spread out, on a machine it saturates)",
    )
    parser.add_argument("--settle", type=float, default=10.0, help="seconds left out at the start")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    modes = {"both": (True, False), "per-rsu": (True,), "site": (False,)}[args.sets]
    if args.speed <= 0:
        parser.error("--speed must be positive (the benchmark times the run against wall time)")
    runs = [run_corridor(per_rsu, args.duration, args.settle, args.speed) for per_rsu in modes]
    if args.json:
        print(json.dumps([asdict(r) for r in runs], indent=2))
    else:
        print_table(runs)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("RFIDNAV_LOG", "WARNING")
    sys.exit(main())
