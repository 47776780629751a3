"""Supervision of a host's service processes: restart what dies or hangs, never stop the others.

The launcher owns one ``Supervisor``. Each service is a child process; the supervisor restarts
a child that exits (whatever its exit code: only the launcher may stop a service, so even a
clean SIGTERM exit is an outage) or that stops sending health (hung, or SIGSTOPped: health comes
once a second, so ``hung_after_s`` without it is a service that does no work), with exponential
backoff that resets once the child has run well for ``healthy_reset_s``. Every restart is kept
as an event for the run's summary and exit code.

Children whose end is the end of the run (the simulator) are watched, not restarted.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def process_cpu_seconds(pid: int) -> float | None:
    """User + system CPU a process has used, from /proc (None where there is no /proc or no such
    process)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


@dataclass(frozen=True)
class RestartPolicy:
    initial_backoff_s: float = 0.5
    max_backoff_s: float = 8.0
    healthy_reset_s: float = 30.0  # alive and reporting this long: the next failure starts from initial_backoff_s
    hung_after_s: float = 2.5  # no health for this long (health comes at 1 Hz): hung
    start_grace_s: float = 30.0  # a (re)started child may take this long to send its first health
    # ... and longer while it is still using CPU (importing, compiling), up to this: 27 services
    # starting at once on 2 cores (the corridor profile) take 30-40 s to import, and a child
    # killed for it at 30 s starts over on a machine as loaded as before
    start_busy_limit_s: float = 120.0
    start_idle_s: float = 5.0  # no first health and no CPU used for this long after the grace: hung


@dataclass(frozen=True)
class RestartEvent:
    service: str
    at_s: float  # seconds since the run started
    reason: str  # "exited with code N", "killed by signal S", "no health for X s"
    restarted_after_s: float  # outage: from detection to the new process


@dataclass
class Supervised:
    name: str
    command: Callable[[int], list[str]]  # restart number -> argv (the recorder writes a new file each time)
    log_path: Path
    restartable: bool = True
    process: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    backoff_s: float = 0.0
    down_since: float | None = None  # detected dead or hung at
    down_reason: str = ""
    wait_s: float = 0.0  # from detection to restart, this time
    cpu_s: float | None = None  # CPU seconds it had used when last looked at (while starting)
    cpu_advanced_at: float = 0.0  # when that last grew


@dataclass
class Supervisor:
    policy: RestartPolicy = field(default_factory=RestartPolicy)
    children: dict[str, Supervised] = field(default_factory=dict)
    events: list[RestartEvent] = field(default_factory=list)
    run_started: float = field(default_factory=time.monotonic)
    cpu_seconds: Callable[[int], float | None] = process_cpu_seconds

    def start(self, child: Supervised) -> None:
        self.children[child.name] = child
        self._spawn(child)

    def _spawn(self, child: Supervised) -> None:
        with open(child.log_path, "ab") as log_file:
            child.process = subprocess.Popen(
                child.command(child.restarts),
                stdout=log_file,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,  # a Ctrl-C on the terminal reaches the launcher only
            )
        child.started_at = time.monotonic()
        child.cpu_s, child.cpu_advanced_at = None, child.started_at

    def poll(self, last_health: Callable[[str], float | None], now: float | None = None) -> None:
        """One supervision pass. ``last_health(name)`` is the monotonic time the launcher last
        heard the service's health (None: never)."""
        now = time.monotonic() if now is None else now
        for child in self.children.values():
            if child.process is None or not child.restartable:
                continue
            if child.down_since is None:
                reason = self._failure(child, last_health(child.name), now)
                if reason is None:
                    if now - child.started_at >= self.policy.healthy_reset_s:
                        child.backoff_s = 0.0
                    continue
                if child.process.poll() is None:
                    child.process.kill()  # hung or stopped: SIGKILL ends both
                    child.process.wait()
                child.down_since, child.down_reason = now, reason
                child.wait_s = child.backoff_s  # at once after a good run, then 0.5, 1, 2 ... s
                child.backoff_s = min(
                    max(child.backoff_s * 2, self.policy.initial_backoff_s), self.policy.max_backoff_s
                )
            if now - child.down_since >= child.wait_s:
                self.events.append(
                    RestartEvent(
                        child.name, child.down_since - self.run_started, child.down_reason, now - child.down_since
                    )
                )
                child.restarts += 1
                child.down_since = None
                self._spawn(child)

    def _failure(self, child: Supervised, heard: float | None, now: float) -> str | None:
        assert child.process is not None
        code = child.process.poll()
        if code is not None:
            return f"killed by signal {signal.Signals(-code).name}" if code < 0 else f"exited with code {code}"
        if heard is not None and heard >= child.started_at:
            return f"no health for {now - heard:.1f} s" if now - heard > self.policy.hung_after_s else None
        starting = now - child.started_at
        cpu = self.cpu_seconds(child.process.pid)
        if cpu is not None and (child.cpu_s is None or cpu > child.cpu_s):
            child.cpu_s, child.cpu_advanced_at = cpu, now
        if starting <= self.policy.start_grace_s:
            return None
        if starting > self.policy.start_busy_limit_s or now - child.cpu_advanced_at > self.policy.start_idle_s:
            return f"no health for {starting:.1f} s"
        return None  # past the grace but still working at its start-up: a loaded machine, not a hang

    def alive(self, name: str) -> bool:
        child = self.children.get(name)
        return child is not None and child.process is not None and child.process.poll() is None

    def processes(self) -> list[tuple[str, subprocess.Popen]]:
        return [(c.name, c.process) for c in self.children.values() if c.process is not None]
