"""The supervisor's hang rules on a clock the test holds: a child that is still working at its
start-up on a loaded machine is waited for; one that sends nothing and uses no CPU is restarted;
so is one that never starts within the busy limit, and one that stops sending health."""

from __future__ import annotations

import os
import sys

import pytest

from rfidnav.supervisor import RestartPolicy, Supervised, Supervisor, process_cpu_seconds


class FakeCpu:
    """CPU seconds per pid, set by the test."""

    def __init__(self) -> None:
        self.seconds = 0.0

    def __call__(self, pid: int) -> float | None:
        return self.seconds


@pytest.fixture
def supervised(tmp_path):
    cpu = FakeCpu()
    supervisor = Supervisor(RestartPolicy(), cpu_seconds=cpu)
    sleeper = [sys.executable, "-c", "import time; time.sleep(60)"]
    child = Supervised("ranging@rsu4", lambda _n: sleeper, tmp_path / "log")
    supervisor.start(child)
    yield supervisor, child, cpu
    for _, process in supervisor.processes():
        process.kill()
        process.wait()


def test_a_child_still_busy_starting_past_the_grace_is_not_restarted(supervised):
    supervisor, child, cpu = supervised
    t0, first_pid = child.started_at, child.process.pid
    for step in range(0, 91, 1):  # 90 s of start-up, using CPU all along
        cpu.seconds = 0.5 * step
        supervisor.poll(lambda _name: None, now=t0 + step)
    assert supervisor.events == [] and child.process.pid == first_pid
    supervisor.poll(lambda _name: t0 + 91.0, now=t0 + 91.5)  # its first health: running
    assert supervisor.events == []


def test_a_child_that_starts_and_uses_no_cpu_is_restarted_after_the_grace(supervised):
    supervisor, child, cpu = supervised
    t0, first_pid = child.started_at, child.process.pid
    cpu.seconds = 2.0
    supervisor.poll(lambda _name: None, now=t0 + 1.0)  # imports, then nothing (blocked, stopped)
    for step in range(2, 30):
        supervisor.poll(lambda _name: None, now=t0 + step)
    assert supervisor.events == []  # within the grace, idle or not
    supervisor.poll(lambda _name: None, now=t0 + 30.5)
    assert [e.reason for e in supervisor.events] == ["no health for 30.5 s"]
    assert child.process.pid != first_pid  # restarted at once after a first failure


def test_a_child_busy_past_the_limit_is_restarted(supervised):
    supervisor, child, cpu = supervised
    t0 = child.started_at
    for step in range(0, 121, 2):
        cpu.seconds = float(step)
        supervisor.poll(lambda _name: None, now=t0 + step)
    assert supervisor.events == []
    cpu.seconds = 200.0
    supervisor.poll(lambda _name: None, now=t0 + 121.0)
    assert [e.reason for e in supervisor.events] == ["no health for 121.0 s"]


def test_a_running_child_that_stops_sending_health_is_restarted_whatever_its_cpu(supervised):
    supervisor, child, cpu = supervised
    t0 = child.started_at
    for step in range(1, 6):
        cpu.seconds = float(step)  # busy (a loop that never reaches its health)
        supervisor.poll(lambda _name: t0 + 2.0, now=t0 + 2.0 + 0.5 * step)
    assert supervisor.events == []  # 2.5 s since the last health: not yet
    supervisor.poll(lambda _name: t0 + 2.0, now=t0 + 4.6)
    assert [e.reason for e in supervisor.events] == ["no health for 2.6 s"]


def test_process_cpu_seconds_reads_this_process_and_none_for_a_missing_one():
    used = process_cpu_seconds(os.getpid())
    assert used is not None and used > 0.0
    assert process_cpu_seconds(2**22 + 12345) is None
