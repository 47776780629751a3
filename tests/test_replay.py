"""Deterministic replay: a recording's inputs through a core reproduce the recorded outputs."""

import json

import pytest

from rfidnav.replay import journal_ordered, mcap_records, replay, replay_chain
from rfidnav.schemas.messages import InputJournal, input_digest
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


def test_a_chain_of_cores_turns_the_recorded_reads_into_the_recorded_tracks(recording, sim_profile):
    """Ranging then fusion, each core's ranges fed straight to the next: the recorded ranges are
    never used, and every recorded track comes out again, to millimetres: the ranges are the
    recorded ones exactly, but the chain hands each to fusion at once, between the same two
    velocity reports or not quite (fusion alone on the recorded ranges reproduces them exactly;
    the largest difference seen was 1.8 mm, hence 5 mm)."""
    records = list(mcap_records(recording))
    recorded = [json.loads(payload) for _, name, payload in records if name == "track"]
    outputs = replay_chain(records, sim_profile, ("ranging", "fusion"))
    tracks = [o.message for o in outputs if o.topic == "track"]
    assert len(recorded) > 50 and len(tracks) == len(recorded)
    for made, logged in zip(tracks, recorded):
        assert made["epc"] == logged["epc"] and made["s_m"] == pytest.approx(logged["s_m"], abs=5e-3)
    # fusion alone takes the recorded ranges instead, and gives the same tracks
    alone = [o.message for o in replay_chain(records, sim_profile, ("fusion",)) if o.topic == "track"]
    assert [m["s_m"] for m in alone] == pytest.approx([m["s_m"] for m in tracks], abs=5e-3)
    # what ``keep`` leaves out never enters: without one tag's reads, that tag gets no track
    gone = recorded[0]["epc"]
    kept = replay_chain(
        records, sim_profile, ("ranging", "fusion"), lambda key, name, payload: gone.encode() not in payload
    )
    left = [o.message for o in kept if o.topic == "track"]
    assert left and all(m["epc"] != gone for m in left)


def test_journal_order_puts_a_services_inputs_in_the_order_it_consumed_them():
    """Ranging consumed a speed before a read that the recorder received first: the chain is fed
    ranging's order, in the places its inputs held; other topics stay where they were."""
    read = ("rfidnav/v1/demo/rsu/rsu1/antenna/1/tag_read", "rsu_tag_read", b'{"r": 1}')
    speed = ("rfidnav/v1/demo/vehicle/veh1/velocity/v2x", "velocity", b'{"v": 1}')
    truth = ("rfidnav/v1/demo/truth/veh1", "truth", b'{"t": 1}')
    journal = InputJournal(
        service="ranging",
        instance="vm",
        first_index=0,
        entries=[input_digest(speed[0], speed[2]), input_digest(read[0], read[2])],
    )
    logged = ("rfidnav/v1/demo/journal/ranging/vm", "input_journal", journal.model_dump_json().encode())
    assert journal_ordered([read, truth, speed, logged], "ranging") == [speed, truth, read, logged]
    assert journal_ordered([read, truth, speed], "ranging") == [read, truth, speed]  # no journal: as received


def test_replay_through_a_chain_writes_the_recording_again_with_the_chains_outputs(
    recording, sim_profile, tmp_path, capsys
):
    """``rfidnav replay RUN.mcap --through ranging,fusion --out NEW.mcap``: every recorded message
    but the chain's outputs comes through unchanged, and the chain's outputs take their place,
    read back by the mcap library's own reader."""
    from mcap.reader import make_reader

    from rfidnav.cli import main

    out = tmp_path / "again.mcap"
    assert main(["replay", str(recording), "--through", "ranging,fusion", "--out", str(out)]) == 0
    assert "written to" in capsys.readouterr().out

    def by_topic(path):
        counts, tracks = {}, []
        with open(path, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
                name = channel.metadata["rfidnav_topic"]
                counts[name] = counts.get(name, 0) + 1
                if name == "track":
                    tracks.append(json.loads(message.data)["s_m"])
        return counts, tracks

    (before, _), (after, tracks) = by_topic(recording), by_topic(out)
    produced = set(SERVICES["ranging"].outputs + SERVICES["fusion"].outputs)
    assert {t: n for t, n in before.items() if t not in produced} == {
        t: n for t, n in after.items() if t not in produced
    }
    chain = [
        o.message["s_m"]
        for o in replay_chain(list(mcap_records(recording)), sim_profile, ("ranging", "fusion"))
        if o.topic == "track"
    ]
    assert after["track"] == len(chain) > 50 and tracks == pytest.approx(chain)
    # a service that cannot be replayed, or no --out: a one-line usage error
    assert main(["replay", str(recording), "--through", "ranging,recorder", "--out", str(tmp_path / "x.mcap")]) == 2
    assert main(["replay", str(recording), "--through", "ranging"]) == 2
    assert "--through needs --out" in capsys.readouterr().err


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


def test_a_recording_put_back_on_the_bus_arrives_with_its_keys_payloads_and_encodings_in_order():
    """`rfidnav replay RUN.mcap --publish`, a real process, into a router this test runs: a
    subscriber sees every chosen topic's recorded key (under the prefix), payload and declared
    encoding, in the recorded order."""
    import subprocess
    import sys
    import time

    from rfidnav.replay import recorded_messages
    from rfidnav.services.shell.bus import ZenohSettings, open_session
    from tests.conftest import REPO, free_tcp_port

    path = REFERENCES[0].path
    chosen = "rsu_tag_read,range,track,velocity"
    expected = [(f"replay/{m.key}", m.payload) for m in recorded_messages(path, set(chosen.split(",")))]
    assert len(expected) > 100
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    got: list[tuple[str, bytes, str]] = []
    with open_session(ZenohSettings(mode="router", listen=[endpoint])) as session:
        session.declare_subscriber(
            "replay/**", lambda s: got.append((str(s.key_expr), s.payload.to_bytes(), str(s.encoding)))
        )
        done = subprocess.run(
            [sys.executable, "-m", "rfidnav", "replay", str(path), "--publish", "--speed", "0", "--topics", chosen,
             "--prefix", "replay", "--connect", endpoint],
            cwd=REPO, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr[-2000:]
        deadline = time.monotonic() + 5
        while len(got) < len(expected) and time.monotonic() < deadline:
            time.sleep(0.05)
    assert [(k, p) for k, p, _ in got] == expected
    track = next(e for k, _, e in got if "/track/" in k)
    assert track == topic("track").encoding
    bad = subprocess.run(
        [sys.executable, "-m", "rfidnav", "replay", str(path), "--publish", "--topics", "tracks"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert bad.returncode == 2 and "no such table topic: tracks" in bad.stderr and "Traceback" not in bad.stderr


def test_bus_replay_keeps_the_recorded_timing_scaled_and_loops_until_stopped():
    import threading

    from rfidnav.replay import Recorded, due_times, publish_recording

    key = topic("track").key(site="demo", rsu="rsu1", epc="300833b2ddd9014000000001")
    messages = [Recorded(int(t * 1e9), key, "track", b"{}") for t in (100.0, 100.5, 102.0)]
    assert due_times(messages, 1.0) == [0.0, 0.5, 2.0]
    assert due_times(messages, 2.0) == [0.0, 0.25, 1.0]
    assert due_times(messages, 0.0) == [0.0, 0.0, 0.0]

    now = [0.0]
    put_at: list[tuple[str, float]] = []
    stop = threading.Event()

    class Publisher:
        def __init__(self, key):
            self.key = key

        def put(self, payload):
            put_at.append((self.key, now[0]))
            if len(put_at) == 7:
                stop.set()  # Ctrl-C during the third loop

    class Session:
        def declare_publisher(self, key, **_):
            return Publisher(key)

    def sleep(seconds):
        now[0] += seconds

    sent = publish_recording(Session(), messages, 2.0, "p", loops=0, stop=stop, clock=lambda: now[0], sleep=sleep)
    assert sent == 7 and all(k == f"p/{key}" for k, _ in put_at)
    assert [round(t, 6) for _, t in put_at] == [0.0, 0.25, 1.0, 1.0, 1.25, 2.0, 2.0]


def test_readers_of_a_recording_report_how_far_they_have_read():
    """What the progress bars of `report`, `replay` and `export` show: bytes read so far, rising,
    from every reader of recordings."""
    from rfidnav.replay import recorded_messages
    from rfidnav.report import read_mcap

    path = REFERENCES[0].path
    for read in (
        lambda report: list(read_mcap(path, report)),
        lambda report: list(mcap_records(path, report)),
        lambda report: recorded_messages(path, None, report),
    ):
        positions: list[int] = []
        read(positions.append)
        assert len(positions) >= 2 and positions == sorted(positions), positions
        assert 0 <= positions[0] and positions[-1] <= path.stat().st_size


def test_the_benchmarks_pool_map_keeps_the_order_and_reports_each_item_as_it_finishes(monkeypatch):
    """The world benchmarks' bar: results in input order whatever order the workers finish in."""
    import time as clock
    from concurrent.futures import ThreadPoolExecutor

    from rfidnav import progress

    reports: list[int] = []

    class Counting:
        def __init__(self, description: str, total: int):
            assert total == 4

        def __enter__(self):
            return reports.append

        def __exit__(self, *exc):
            return False

    monkeypatch.setattr(progress, "counting", Counting)

    def slow_first(x: int, y: int) -> int:
        clock.sleep(0.05 if x == 0 else 0.0)
        return x * y

    with ThreadPoolExecutor(4) as pool:
        results = progress.pool_map(pool, slow_first, [0, 1, 2, 3], [10, 10, 10, 10], description="items")
    assert results == [0, 10, 20, 30] and reports == [1, 2, 3, 4]
