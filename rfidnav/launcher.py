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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zenoh

from rfidnav import router as host_router
from rfidnav.schemas.topics import LIVELINESS_TEMPLATE, topic
from rfidnav.services.common.config import LoadedProfile
from rfidnav.services.registry import (
    START_ORDER,
    host_roles,
    load_profile,
    reader_endpoints,
    reader_link,
    serves_bumper_readers,
)
from rfidnav.services.shell.bus import ZenohSettings
from rfidnav.supervisor import RestartPolicy, Supervised, Supervisor

if TYPE_CHECKING:
    from rich.live import Live

READY_TIMEOUT_S = 60.0
STOP_GRACE_S = 1.0
RECORDER_GRACE_S = 20.0  # the recorder writes what it already received, then its index: a busy run takes seconds
# with ``rsu_service_sets``, these run once per RSU of the site (as on one host per RSU)
RSU_SET_SERVICES = ("reader_gateway", "ranging", "fusion")


@dataclass(frozen=True)
class Child:
    """One process the launcher runs: a service, for the whole host or for one RSU's service set."""

    service: str
    instance: str  # its health, liveliness and journal name
    args: tuple[str, ...] = ()  # what narrows it (``--rsu ID``, ``--role vehicle``)
    label: str = ""  # "service" or "service@rsu": the supervisor's and the display's name

    @property
    def name(self) -> str:
        return self.label or self.service


def host_children(profile: LoadedProfile, services: list[str], me: str) -> list[Child]:
    """The processes of a host, in start order. With ``rsu_service_sets`` the gateway, ranging and
    fusion run once per RSU (each with its RSU's instance name), and a vehicle-side gateway once
    for the bumper readers where the host also runs lane positioning."""
    children: list[Child] = []
    for service in services:
        if not (profile.profile.rsu_service_sets and service in RSU_SET_SERVICES):
            children.append(Child(service, me))
            continue
        for rsu in profile.site.rsus:
            children.append(Child(service, rsu.rsu_id, ("--rsu", rsu.rsu_id), f"{service}@{rsu.rsu_id}"))
        if service == "reader_gateway" and serves_bumper_readers(profile) and "vehicle" in host_roles(profile):
            children.append(Child(service, me, ("--role", "vehicle"), f"{service}@vehicles"))
    return children


@dataclass
class LiveState:
    lock: threading.Lock = field(default_factory=threading.Lock)
    health: dict[str, dict[str, Any]] = field(default_factory=dict)
    previous: dict[str, tuple[float, int, int]] = field(default_factory=dict)
    rates: dict[str, tuple[float, float]] = field(default_factory=dict)
    heard: dict[str, float] = field(default_factory=dict)  # child name -> monotonic time of its last health
    sim_time_s: float = 0.0
    sim_duration_s: float = 0.0
    # (service, instance) -> the child's name, for this host's children; None: by service name
    children: dict[tuple[str, str], str] | None = None

    def on_health(self, sample: zenoh.Sample) -> None:
        try:
            h = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        who = h.get("service", "?")
        if self.children is not None:
            named = self.children.get((who, h.get("instance", "")))
            if named is None:
                return  # another host's service (or another RSU set's), not this host's to watch
            who = named
        with self.lock:
            received, published = sum(h.get("received", {}).values()), sum(h.get("published", {}).values())
            prev = self.previous.get(who)
            now = h.get("uptime_s", 0.0)
            if prev and now > prev[0]:
                dt = now - prev[0]
                self.rates[who] = ((received - prev[1]) / dt, (published - prev[2]) / dt)
            self.previous[who] = (now, received, published)
            self.health[who] = h
            self.heard[who] = time.monotonic()

    def last_heard(self, service: str) -> float | None:
        with self.lock:
            return self.heard.get(service)

    def on_status(self, sample: zenoh.Sample) -> None:
        try:
            s = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self.lock:  # progress display only: the run ends when the simulator process does
            self.sim_time_s, self.sim_duration_s = float(s.get("time_s", 0.0)), float(s.get("duration_s", 0.0))


def ephemeral_port_range() -> tuple[int, int]:
    """The ports the kernel hands out for outgoing connections (Linux's ip_local_port_range;
    the IANA range elsewhere)."""
    try:
        low, high = (int(x) for x in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
        return low, high
    except (OSError, ValueError):
        return 49152, 65535


def free_port_block(count: int, attempts: int = 50) -> int:
    """A base port such that base .. base+count-1 are free on loopback now, below the range the
    kernel picks outgoing connections' ports from: a port that is free when checked is bound by
    its service a moment later, and in between any connection may take an ephemeral port (the
    simulator's LLRP emulator lost 127.0.0.1:56228 that way once in CI: "address already in
    use", the secure demo test failed)."""
    import random
    import socket

    ceiling = min(60000, ephemeral_port_range()[0]) - count
    if ceiling <= 20000:  # an unusual kernel setting: the old range, and hope
        ceiling = 60000 - count
    for _ in range(attempts):
        base = random.randint(20000, ceiling)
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


def endpoint_in_use(endpoint: str) -> bool:
    """Whether a tcp/tls endpoint's host:port cannot be listened on right now."""
    import socket

    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if proto not in ("tcp", "tls") or not port.isdigit():
        return False
    with socket.socket(socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a closed run's TIME_WAIT is no conflict
        try:
            s.bind((host.strip("[]") or "0.0.0.0", int(port)))
        except OSError:
            return True
    return False


def host_instance(profile: LoadedProfile) -> str:
    """This host's instance id: the profile's RSU or vehicle id, else the host name (so health,
    liveliness and journal keys never collide across hosts)."""
    return (
        profile.profile.rsu_id
        or profile.profile.vehicle_id
        or os.uname().nodename.split(".")[0].replace(" ", "_")
        or "local"
    )


def _child_command(name: str, profile: LoadedProfile, endpoint: str, extra: list[str], instance: str) -> list[str]:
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
        instance,
        "--parent-pid",
        str(os.getpid()),
        *extra,
    ]


def _wait_alive(
    session: zenoh.Session, site: str, expected: list[Child], deadline: float, supervisor: Supervisor
) -> None:
    """Until every expected child holds its liveliness token (service and instance)."""
    selector = LIVELINESS_TEMPLATE.format(site=site, service="*", instance="*")
    wanted = {(c.service, c.instance): c.name for c in expected}
    alive: set[tuple[str, str]] = set()
    while time.monotonic() < deadline:
        for reply in session.liveliness().get(selector, timeout=1.0):
            if reply.ok is not None:
                parts = str(reply.ok.key_expr).split("/")
                alive.add((parts[-2], parts[-1]))
        if set(wanted) <= alive:
            return
        dead = [name for name, process in supervisor.processes() if process.poll() is not None]
        if dead:
            raise RuntimeError(f"service(s) exited during start-up: {', '.join(dead)} (see their logs)")
        time.sleep(0.1)
    missing = sorted(name for key, name in wanted.items() if key not in alive)
    raise RuntimeError(f"services not alive after {READY_TIMEOUT_S:.0f} s: {', '.join(missing)}")


def stop_children(children: list[tuple[str, subprocess.Popen]], grace_s: float = STOP_GRACE_S) -> None:
    """Producers first, the recorder last (so it can finish its file), then nothing is left."""
    producers = [p for name, p in children if name != "recorder"]
    recorders = [p for name, p in children if name == "recorder"]
    for group, grace in ((producers, grace_s), (recorders, RECORDER_GRACE_S)):
        for process in group:
            if process.poll() is None:
                process.send_signal(signal.SIGCONT)  # a stopped process cannot act on SIGTERM
                process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        for process in group:
            try:
                process.wait(timeout=max(deadline - time.monotonic(), 0.01))
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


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


def _compile_kernels(quiet: bool) -> None:
    """The tracker's numba kernels, compiled here (once per install, ~15 s) or loaded from their
    cache, with a spinner on a terminal: the ranging service then loads them from the cache
    instead of sitting silent at "starting"."""
    from rich.console import Console

    from rfidnav.services.ranging.tracker_kernels import warm_up

    console = Console(stderr=True)
    if quiet or not console.is_terminal:
        warm_up()
        return
    with console.status("loading the ranging kernels (compiled on the first run after an install: ~15 s)"):
        warm_up()


def _recording_name(out: Path, restart: int) -> Path:
    """The recorder's file: the run's name, then one more per restart (a crash loses nothing else)."""
    return out if restart == 0 else out.with_name(f"{out.stem}.restart{restart}{out.suffix}")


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
    instance: str | None = None,
    policy: RestartPolicy | None = None,
    secure: bool = False,
    certs: str | None = None,
    zenoh_config: str | None = None,
    force: bool = False,
) -> int:
    """Run a profile's services until the simulator finishes (sim) or the launcher is stopped.
    Exit codes: 0 finished, 3 finished but services were restarted (listed), 130 interrupted,
    1 start-up failed or the simulator itself crashed."""
    profile = load_profile(profile_name, site_override=site, scenario_override=scenario)
    endpoint = listen or (profile.profile.router_listen or ["tcp/127.0.0.1:7447"])[0]
    if endpoint_in_use(endpoint):
        print(
            f"rfidnav: {endpoint} is already in use (another `rfidnav up`? `ss -ltnp` shows which process); "
            "choose another with --listen tcp/127.0.0.1:PORT",
            file=sys.stderr,
        )
        return 2
    run_name = name or time.strftime("run-%Y%m%dT%H%M%S", time.gmtime())
    runs = Path(runs_dir).resolve() if runs_dir else profile.runs_path()
    log_dir = runs / f"{run_name}.logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    out = runs / f"{run_name}.mcap"
    if out.exists() and name and not force:
        print(f"rfidnav: {out} exists; choose another --name, or --force to overwrite it", file=sys.stderr)
        return 2
    services = [s for s in START_ORDER if s in profile.profile.services]
    if "ranging" in services:
        _compile_kernels(quiet)
    me = instance or host_instance(profile)
    children = host_children(profile, services, me)
    state = LiveState(children={(c.service, c.instance): c.name for c in children})
    supervisor = Supervisor(policy or RestartPolicy())
    interrupted = False
    sim_failed: int | None = None

    def on_sigterm(_signum, _frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_sigterm)
    peers = list(connect or profile.profile.router_connect)
    cleanup: list[Callable[[], None]] = []
    if secure:
        from rfidnav.security import host_ids, make_test_ca, secure_endpoints, secure_router

        if certs is None and "sim" in services:
            # the demo: a throw-away CA for this run's hosts, deleted when the run ends (its keys
            # never land in the run's logs); `rfidnav security test-ca` makes one to keep
            import tempfile

            scratch = tempfile.TemporaryDirectory(prefix="rfidnav-certs-")
            cleanup.append(scratch.cleanup)
            certs = scratch.name
            make_test_ca(Path(certs), host_ids(profile, me))
        if certs is None:
            print("rfidnav: --secure needs --certs DIR (the CA and this host's certificate and key)", file=sys.stderr)
            return 2
        # this host's services reach the router over loopback; every other host over TLS (on a
        # loopback-only demo, a TLS listener beside it for outside tools)
        loopback = endpoint.startswith("tcp/127.")
        local = endpoint if loopback else f"tcp/127.0.0.1:{free_port_block(1)}"
        remote = f"tls/127.0.0.1:{free_port_block(1)}" if loopback else endpoint
        router = zenoh.open(secure_router(profile, Path(certs), me, [remote, local], peers, zenoh_config))
        if not quiet:
            print(f"rfidnav: secure: TLS (mutual) on {secure_endpoints([remote])[0]}, certificates in {certs}")
        endpoint = local
    else:
        settings = ZenohSettings(mode="router", listen=[endpoint], connect=peers, config_file=zenoh_config)
        router = zenoh.open(host_router.apply(settings.to_config(), profile.site.site_id))
    try:
        site_id = profile.site.site_id
        # only this host's services: another host's health must not keep a dead one "alive"
        subs = [router.declare_subscriber(topic("health").selector(site=site_id), state.on_health)]
        if "sim" in services:
            subs.append(router.declare_subscriber(topic("sim_status").selector(site=site_id), state.on_status))
        try:
            extras: dict[str, list[str]] = {}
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

            def command_for(child: Child) -> Callable[[int], list[str]]:
                def command(restart: int) -> list[str]:
                    extra = list(extras.get(child.service, [])) + list(child.args)
                    if child.service == "recorder":
                        extra += ["--out", str(_recording_name(out, restart))]
                    return _child_command(child.service, profile, endpoint, extra, child.instance)

                return command

            deadline = time.monotonic() + READY_TIMEOUT_S
            for child in children:
                if child.service == "sim":
                    _wait_alive(router, site_id, [c for c in children if c.service != "sim"], deadline, supervisor)
                supervisor.start(
                    Supervised(
                        child.name,
                        command_for(child),
                        log_dir / f"{child.name}.log",
                        restartable=child.service != "sim",
                    )
                )
                if child.service == "recorder":  # nothing may be published before the recorder listens
                    _wait_alive(router, site_id, [child], deadline, supervisor)
            if not quiet:
                print(f"rfidnav: {len(children)} services up on {endpoint} as {me}; recording {out}", flush=True)
            with _Display(state, [c.name for c in children], quiet) as display:
                while True:
                    display.tick()
                    if "sim" in services and not supervisor.alive("sim"):
                        code = supervisor.children["sim"].process.poll()  # type: ignore[union-attr]
                        sim_failed = code if code else None
                        break
                    supervisor.poll(state.last_heard)
                    time.sleep(0.25)
                if sim_failed is None:
                    _drain(state)
                display.tick()
        except KeyboardInterrupt:
            interrupted = True
        finally:
            stop_children(supervisor.processes())
            for sub in subs:
                sub.undeclare()
    finally:
        router.close()
        for step in cleanup:
            step()
    if interrupted:
        print(f"\nrfidnav: interrupted; services stopped, recording finished: {out}", flush=True)
    if not out.exists():
        print(f"rfidnav: no recording at {out} (logs in {log_dir})", file=sys.stderr)
        return 1
    from rfidnav.summary import print_summary

    # every file of the run, in the order written: restarts of the recorder, and its rotations
    restarts = supervisor.children["recorder"].restarts if "recorder" in supervisor.children else 0
    recordings = []
    for restart in range(restarts + 1):
        first = _recording_name(out, restart)
        recordings += [first] + sorted(first.parent.glob(f"{first.stem}.[0-9][0-9][0-9]{first.suffix}"))
    recordings = [p for p in recordings if p.exists()]
    print_summary(*recordings)
    print("recording: " + "\n           ".join(str(p) for p in recordings) + f"\nlogs:      {log_dir}")
    if supervisor.events:
        print(f"rfidnav: {len(supervisor.events)} restart(s):")
        for event in supervisor.events:
            print(
                f"  {event.service:<18} at {event.at_s:7.1f} s: {event.reason}; "
                f"restarted {event.restarted_after_s:.1f} s later"
            )
    if sim_failed is not None:
        print(f"rfidnav: the simulator exited with code {sim_failed} (see {log_dir / 'sim.log'})", file=sys.stderr)
        return 1
    if interrupted:
        return 130
    return 3 if supervisor.events else 0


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
