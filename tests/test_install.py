"""The wheel, installed as a user would: one ``rfidnav`` namespace, the deployment files shipped as
package data, and the sim profile running from a directory that is not the checkout."""

from __future__ import annotations

import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from tests.conftest import REPO


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """Built from the files git would commit, copied out: a stale build/ in the checkout (setuptools
    keeps one) must not leak into the wheel, and the test must not leave one behind."""
    source = tmp_path_factory.mktemp("source")
    listed = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
        cwd=REPO,
        capture_output=True,
        check=True,
    ).stdout.decode()
    for name in filter(None, listed.split("\0")):
        if (REPO / name).is_file():
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, source / name)
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(out), str(source)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (path,) = out.glob("rfidnav-*.whl")
    return path


@pytest.mark.slow
def test_wheel_holds_one_namespace_and_its_data(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names}
    assert top == {"rfidnav", f"{wheel.name.split('-')[0]}-{wheel.name.split('-')[1]}.dist-info"}
    for shipped in (
        "rfidnav/deploy/profiles/sim.toml",
        "rfidnav/deploy/sites/demo.toml",
        "rfidnav/deploy/zenoh/router.json5",
        "rfidnav/sim/scenarios/default.toml",
        "rfidnav/services/ranging/core.py",
        "rfidnav/schemas/topics.py",
    ):
        assert shipped in names
    assert any(n.endswith("licenses/LICENSE") for n in names)


@pytest.mark.slow
def test_installed_wheel_runs_the_sim_profile_outside_the_checkout(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    site_packages = Path(sysconfig.get_path("purelib", vars={"base": str(venv), "platbase": str(venv)}))
    # The dependencies come from this interpreter's environment (a plain path entry: its .pth files,
    # the editable checkout among them, are not processed), rfidnav itself only from the wheel.
    (site_packages / "deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    subprocess.run([str(venv / "bin" / "pip"), "install", "--quiet", "--no-deps", str(wheel)], check=True, timeout=300)
    work = tmp_path / "elsewhere"
    work.mkdir()
    rfidnav = str(venv / "bin" / "rfidnav")
    where = subprocess.run(
        [str(venv / "bin" / "python"), "-c", "import rfidnav.services; print(rfidnav.services.__file__)"],
        cwd=work,
        capture_output=True,
        text=True,
        check=True,
    )
    assert str(venv) in where.stdout and str(REPO) not in where.stdout

    design = subprocess.run([rfidnav, "design"], cwd=work, capture_output=True, text=True, timeout=60)
    assert design.returncode == 0, design.stderr
    assert "L_read" in design.stdout

    up = subprocess.run(
        [rfidnav, "up", "--profile", "sim", "--duration", "20", "--quiet", "--name", "wheel"],
        cwd=work,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert up.returncode == 0, up.stdout[-2000:] + up.stderr[-2000:]
    assert "scenario finished: yes" in up.stdout
    assert (work / "runs" / "wheel.mcap").stat().st_size > 10_000
