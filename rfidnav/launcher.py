"""``rfidnav up``: start a profile's services as separate processes around one zenoh router.

The launcher hosts the router (explicit loopback endpoint, no multicast), starts the recorder
first and the simulator last, shows live progress from the services' health messages, and at the
end (or on Ctrl-C) stops producers before the recorder so the MCAP file is always finished.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zenoh

from rfidnav.schemas.topics import LIVELINESS_TEMPLATE, topic
from rfidnav.services.common.config import LoadedProfile
from rfidnav.services.registry import START_ORDER, load_profile, reader_endpoints, reader_link
from rfidnav.services.shell.bus import ZenohSettings, open_session

if TYPE_CHECKING:
    from rich.live import Live

READY_TIMEOUT_S = 60.0
STOP_GRACE_S = 1.0


@dataclass
class Child:
    name: str
    process: subprocess.Popen
    log_path: Path


@dataclass
class LiveState:
    lock: threading.Lock = field(default_factory=threading.Lock)
    health: dict[str, dict[str, Any]] = field(default_factory=dict)
    previous: dict[str, tuple[float, int, int]] = field(default_factory=dict)
    rates: dict[str, tuple[float, float]] = field(default_factory=dict)
    sim_time_s: float = 0.0
    sim_duration_s: float = 0.0
    sim_finished: bool = False

    def on_health(self, sample: zenoh.Sample) -> None:
        try:
            h = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        who = h.get("service", "?")
        with self.lock:
            received, published = sum(h.get("received", {}).values()), sum(h.get("published", {}).values())
            prev = self.previous.get(who)
            now = h.get("uptime_s", 0.0)
            if prev and now > prev[0]:
                dt = now - prev[0]
                self.rates[who] = ((received - prev[1]) / dt, (published - prev[2]) / dt)
            self.previous[who] = (now, received, published)
            self.health[who] = h

    def on_status(self, sample: zenoh.Sample) -> None:
        try:
            s = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self.lock:
            self.sim_time_s, self.sim_duration_s = s["time_s"], s["duration_s"]
            self.sim_finished = self.sim_finished or bool(s.get("finished"))


def free_port_block(count: int, attempts: int = 50) -> int:
    """A base port such that base .. base+count-1 are free on loopback now."""
    import random
    import socket

    for _ in range(attempts):
        base = random.randint(20000, 60000 - count)
        sockets = []
        try:
            for port in range(base, base + count):
                s = socket.socket()
                s.bind(("127.0.0.1", port))
                sockets.append(s)
            return base
        except OSError:
            continue
        finally:
            for s in sockets:
                s.close()
    raise RuntimeError("no block of free loopback ports")


def _child_command(name: str, profile: LoadedProfile, endpoint: str, extra: list[str]) -> list[str]:
    return [
        sys.executable,
        "-m",
        "rfidnav",
        "run",
        name,
        "--profile",
        str(profile.path),
        "--site",
        str(profile.site_path),
        *(["--scenario", str(profile.scenario_path)] if profile.scenario_path else []),
        "--mode",
        "client",
        "--connect",
        endpoint,
        "--instance",
        "local",
        "--parent-pid",
        str(os.getpid()),
        *extra,
    ]


def _wait_alive(session: zenoh.Session, site: str, names: set[str], deadline: float, children: list[Child]) -> set[str]:
    selector = LIVELINESS_TEMPLATE.format(site=site, service="*", instance="*")
    alive: set[str] = set()
    while time.monotonic() < deadline:
        for reply in session.liveliness().get(selector, timeout=1.0):
            if reply.ok is not None:
                alive.add(str(reply.ok.key_expr).split("/")[-2])
        if names <= alive:
            return alive
        dead = [c.name for c in children if c.process.poll() is not None]
        if dead:
            raise RuntimeError(f"service(s) exited during start-up: {', '.join(dead)} (see their logs)")
        time.sleep(0.1)
    raise RuntimeError(f"services not alive after {READY_TIMEOUT_S:.0f} s: {', '.join(sorted(names - alive))}")


def stop_children(children: list[Child], grace_s: float = STOP_GRACE_S) -> None:
    """Producers first, the recorder last (so it can finish its file), then nothing is left."""
    producers = [c for c in children if c.name != "recorder"]
    recorders = [c for c in children if c.name == "recorder"]
    for group, grace in ((producers, grace_s), (recorders, grace_s * 1.5)):
        for child in group:
            if child.process.poll() is None:
                child.process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        for child in group:
            try:
                child.process.wait(timeout=max(deadline - time.monotonic(), 0.01))
            except subprocess.TimeoutExpired:
                child.process.kill()
                child.process.wait()


class _Display:
    """A rich live table on a terminal; a plain status line every few seconds elsewhere."""

    def __init__(self, state: LiveState, services: list[str], quiet: bool):
        self.state, self.services, self.quiet = state, services, quiet
        self.tty = sys.stdout.isatty() and not quiet
        self._live: Live | None = None
        self._last_line = 0.0

    def __enter__(self) -> _Display:
        if self.tty:
            from rich.live import Live

            live = Live(self._render(), refresh_per_second=4, transient=False)
            live.__enter__()
            self._live = live
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._live is not None:
            self._live.update(self._render())
            self._live.__exit__(*exc)

    def _render(self):
        from rich.console import Group
        from rich.progress_bar import ProgressBar
        from rich.table import Table
        from rich.text import Text

        s = self.state
        with s.lock:
            table = Table(title="rfidnav services", expand=False)
            for col in ("service", "state", "in/s", "out/s", "rejected", "dropped"):
                table.add_column(col, justify="right" if col not in ("service", "state") else "left")
            for name in self.services:
                h = s.health.get(name, {})
                rin, rout = s.rates.get(name, (0.0, 0.0))
                table.add_row(
                    name,
                    h.get("state", "starting"),
                    f"{rin:7.0f}",
                    f"{rout:7.0f}",
                    str(sum(h.get("rejected", {}).values())),
                    str(h.get("dropped", 0)),
                )
            total = max(s.sim_duration_s, 1e-9)
            bar = ProgressBar(total=total, completed=min(s.sim_time_s, total), width=50)
            label = Text(f"sim time {s.sim_time_s:5.1f} / {s.sim_duration_s:.0f} s")
        return Group(label, bar, Text(""), table)

    def tick(self) -> None:
        if self._live is not None:
            self._live.update(self._render())
        elif not self.quiet and time.monotonic() - self._last_line > 5.0:
            self._last_line = time.monotonic()
            with self.state.lock:
                parts = [f"{n}:{self.state.health.get(n, {}).get('state', 'starting')}" for n in self.services]
                print(
                    f"[rfidnav] sim {self.state.sim_time_s:5.1f}/{self.state.sim_duration_s:.0f} s  " + " ".join(parts),
                    flush=True,
                )


def up(
    profile_name: str = "sim",
    name: str | None = None,
    speed: float | None = None,
    duration: float | None = None,
    seed: int | None = None,
    listen: str | None = None,
    quiet: bool = False,
    site: str | None = None,
    scenario: str | None = None,
    connect: list[str] | None = None,
    runs_dir: str | None = None,
) -> int:
    profile = load_profile(profile_name, site_override=site, scenario_override=scenario)
    endpoint = listen or (profile.profile.router_listen or ["tcp/127.0.0.1:7447"])[0]
    run_name = name or time.strftime("run-%Y%m%dT%H%M%S", time.gmtime())
    runs = Path(runs_dir).resolve() if runs_dir else profile.runs_path()
    log_dir = runs / f"{run_name}.logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    out = runs / f"{run_name}.mcap"
    services = [s for s in START_ORDER if s in profile.profile.services]
    state = LiveState()
    children: list[Child] = []
    interrupted = False

    def on_sigterm(_signum, _frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_sigterm)
    router = open_session(
        ZenohSettings(mode="router", listen=[endpoint], connect=list(connect or profile.profile.router_connect))
    )
    try:
        site_id = profile.site.site_id
        subs = [
            router.declare_subscriber(topic("health").selector(site=site_id), state.on_health),
            router.declare_subscriber(topic("sim_status").selector(site=site_id), state.on_status),
        ]
        try:
            extras = {"recorder": ["--out", str(out)]}
            if "sim" in services and reader_link(profile) == "llrp":
                base = ["--llrp-port-base", str(free_port_block(len(reader_endpoints(profile))))]
                extras["reader_gateway"] = base
            sim_extra = []
            if speed is not None:
                sim_extra += ["--speed", str(speed)]
            if duration is not None:
                sim_extra += ["--duration", str(duration)]
            if seed is not None:
                sim_extra += ["--seed", str(seed)]
            extras["sim"] = sim_extra + extras.get("reader_gateway", [])
            deadline = time.monotonic() + READY_TIMEOUT_S
            for service in services:
                if service == "sim":
                    _wait_alive(router, site_id, set(services) - {"sim"}, deadline, children)
                log_path = log_dir / f"{service}.log"
                with open(log_path, "wb") as log_file:
                    process = subprocess.Popen(
                        _child_command(service, profile, endpoint, extras.get(service, [])),
                        stdout=log_file,
                        stderr=subprocess.STDOUT,
                        stdin=subprocess.DEVNULL,
                        start_new_session=True,
                    )
                children.append(Child(service, process, log_path))
                if service == "recorder":  # nothing may be published before the recorder listens
                    _wait_alive(router, site_id, {"recorder"}, deadline, children)
            if not quiet:
                print(f"rfidnav: {len(children)} services up on {endpoint}; recording {out}", flush=True)
            sim = next((c for c in children if c.name == "sim"), None)
            with _Display(state, services, quiet) as display:
                while True:
                    display.tick()
                    if state.sim_finished or (sim is not None and sim.process.poll() is not None):
                        break
                    crashed = [c.name for c in children if c.process.poll() not in (None, 0) and c.name != "sim"]
                    if crashed:
                        raise RuntimeError(f"service(s) died: {', '.join(crashed)} (logs in {log_dir})")
                    time.sleep(0.25)
                _drain(state)
                display.tick()
        except KeyboardInterrupt:
            interrupted = True
        finally:
            stop_children(children)
            for sub in subs:
                sub.undeclare()
    finally:
        router.close()
    if interrupted:
        print(f"\nrfidnav: interrupted; services stopped, recording finished: {out}", flush=True)
    if not out.exists():
        print(f"rfidnav: no recording at {out} (logs in {log_dir})", file=sys.stderr)
        return 1
    from rfidnav.summary import print_summary

    print_summary(out)
    print(f"recording: {out}\nlogs:      {log_dir}")
    return 130 if interrupted else 0


def _drain(state: LiveState, quiet_s: float = 0.6, limit_s: float = 4.0) -> None:
    """Wait until every service's input counter has stopped moving (the pipeline is empty)."""
    start = time.monotonic()
    last, stable_since = None, time.monotonic()
    while time.monotonic() - start < limit_s:
        with state.lock:
            snapshot = {k: sum(v.get("received", {}).values()) for k, v in state.health.items()}
        if snapshot != last:
            last, stable_since = snapshot, time.monotonic()
        elif time.monotonic() - stable_since >= max(quiet_s, 1.1):  # health comes once a second
            return
        time.sleep(0.1)
