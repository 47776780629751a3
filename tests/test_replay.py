"""Deterministic replay: a recording's inputs through a core reproduce the recorded outputs."""

import pytest

from rfidnav.replay import mcap_records, replay
from rfidnav.schemas.topics import topic
from rfidnav.services.recorder.core import McapRecorder
from rfidnav.services.registry import SERVICES
from rfidnav.services.shell.bus import encode
from rfidnav.sim.in_process import run_scenario
from tests.replay_references import REFERENCES


@pytest.fixture(scope="module")
def recording(sim_profile, tmp_path_factory):
    """The in-process pipeline's messages, in the order they were produced, as an MCAP file."""
    path = tmp_path_factory.mktemp("replay") / "run.mcap"
    pipeline = run_scenario(sim_profile, duration_s=20.0)
    with open(path, "wb") as f:
        recorder = McapRecorder(stream=f)
        for n, output in enumerate(pipeline.log):
            key = topic(output.topic).key(site=sim_profile.site.site_id, **output.fields)
            recorder.record(key, encode(output.message), n)
        recorder.finish()
    return path


@pytest.mark.parametrize("service", ["velocity_injection", "ranging", "fusion", "lane_positioning"])
def test_replay_reproduces_every_recorded_output(recording, sim_profile, service):
    result = replay(mcap_records(recording), sim_profile, service)
    assert result.recorded > 50 and result.inputs > 0
    assert result.matched == result.recorded == result.produced, result.mismatches


def test_an_edited_recording_changes_the_outputs(recording, sim_profile, tmp_path):
    """Scenario testing by editing a recording: without velocity reports ranging runs phase-only."""
    records = [r for r in mcap_records(recording) if r[1] != "velocity"]
    result = replay(records, sim_profile, "ranging")
    assert result.recorded > 0 and result.matched < result.recorded


# Tolerance of the stored-reference comparison: floats agree to 1e-6 (relative or absolute), which
# is far below anything physical (micrometres, micro-radians) and far above the last-bit noise of a
# different BLAS or numba build; integers, strings, flags and list lengths must match exactly.
REFERENCE_TOLERANCE = 1e-6


@pytest.mark.parametrize("reference", REFERENCES, ids=lambda r: r.name)
@pytest.mark.parametrize("service", [name for name, entry in SERVICES.items() if entry.replayable])
def test_todays_cores_reproduce_the_stored_references(reference, service, sim_profile):
    """Regression against outputs stored in tests/data (``make references`` regenerates them on
    purpose): every output the core produced then, it produces now, and nothing else."""
    assert reference.path.exists(), f"missing {reference.path}: run `make references`"
    result = replay(mcap_records(reference.path), sim_profile, service, REFERENCE_TOLERANCE)
    assert result.recorded > 20 and result.inputs > 0
    assert result.matched == result.recorded == result.produced, result.mismatches[:5]
