from __future__ import annotations

import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]  # the checkout: README, deploy files as a user sees them


KERNEL_WARM_UP: dict[str, float] = {}


@pytest.fixture(scope="session", autouse=True)
def compiled_tracker_kernels():
    """Compile (or load) the numba kernels once, in this process: the services the system tests
    start as subprocesses then load the cache instead of each compiling for ~10 s at start. Its
    time is reported on its own at the end of the run, not hidden in the first test's set-up."""
    from rfidnav.services.ranging.tracker_kernels import warm_up

    started = time.perf_counter()
    warm_up()
    KERNEL_WARM_UP["seconds"] = time.perf_counter() - started


def pytest_terminal_summary(terminalreporter):
    if "seconds" in KERNEL_WARM_UP:
        terminalreporter.write_line(
            f"numba tracker kernels compiled or loaded in {KERNEL_WARM_UP['seconds']:.1f} s "
            "(session set-up, counted in the first test's set-up time)"
        )


@pytest.fixture(scope="session")
def sim_profile():
    from rfidnav.services.common.config import load_profile

    return load_profile("sim")


@pytest.fixture(scope="session")
def site(sim_profile):
    return sim_profile.site


def free_tcp_port() -> int:
    """A loopback port free now, below the kernel's ephemeral range (``launcher.free_port_block``):
    a port from bind(0) is an ephemeral one, which any outgoing connection may take before the
    test's router listens on it."""
    from rfidnav.launcher import free_port_block

    return free_port_block(1)


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_tcp_port()}"


@pytest.fixture
def unused_port() -> int:
    return free_tcp_port()
