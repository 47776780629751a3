import json

import pytest
from mcap.reader import make_reader

from rfidnav.schemas.messages import SimStatus, TagRead
from rfidnav.schemas.topics import topic
from rfidnav.services.recorder.core import McapRecorder
from rfidnav.services.recorder.recover import recover
from tests.conftest import REPO
from tests.factories import tag_read

READ = tag_read(1.5, reader_time_us=1, host_time_s=0.0, frequency_hz=902.75e6, phase_rad=1.0)


def test_recorded_file_reads_back_with_schemas_and_times(tmp_path):
    path = tmp_path / "r.mcap"
    key = topic("rsu_tag_read").key(site="demo", rsu="rsu1", antenna=1)
    with open(path, "wb") as f:
        rec = McapRecorder(stream=f, metadata={"rfidnav": {"profile": "test"}})
        for i in range(100):
            assert rec.record(key, READ.model_copy(update={"time_s": i * 0.1}).model_dump_json().encode(), 10**9 + i)
        status_key = topic("sim_status").key(site="demo")
        rec.record(
            status_key,
            SimStatus(scenario="s", seed=1, time_s=1, duration_s=2, finished=True, reads_generated=3)
            .model_dump_json()
            .encode(),
            2 * 10**9,
        )
        assert not rec.record("rfidnav/v1/demo/sim/reader/x/raw", b"{}", 1)  # not a logged topic
        assert not rec.record("somewhere/else", b"{}", 1) and rec.rejected["unknown_key"] == 1
        assert not rec.record(key, b"{not json", 1) and rec.rejected["invalid_payload"] == 1
        # what would crash a reader of the file, or the recorder itself, is refused and counted
        assert not rec.record(key, b'{"time_s": 1e11}', 1) and rec.rejected["invalid_payload"] == 2
        assert not rec.record(key, b'{"time_s": NaN}', 1) and rec.rejected["invalid_payload"] == 3
        assert not rec.record(key, b"[" * (2 << 20), 1) and rec.rejected["too_large"] == 1
        rec.finish()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 101
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == {"rfidnav.TagRead.v1", "rfidnav.SimStatus.v1"}
        assert json.loads(schemas["rfidnav.TagRead.v1"].data)["title"] == "TagRead"
        messages = list(reader.iter_messages(topics=[key]))
        assert len(messages) == 100
        _, channel, last = messages[-1]
        assert channel.message_encoding == "json" and channel.metadata["rfidnav_topic"] == "rsu_tag_read"
        assert last.publish_time == int(9.9 * 1e9) and last.sequence == 99
        assert TagRead.model_validate_json(last.data).time_s == 9.9
        assert {m.name for m in reader.iter_metadata()} == {"rfidnav"}


def test_a_file_cut_short_keeps_its_flushed_chunks_and_the_runs_metadata(tmp_path):
    path = tmp_path / "cut.mcap"
    key = topic("rsu_tag_read").key(site="demo", rsu="rsu1", antenna=1)
    run = {"site": {"path": "demo.toml", "toml": "site_id = 'demo'"}, "scenario": {"path": "s.toml", "toml": "x = 1"}}
    with open(path, "wb") as f:
        rec = McapRecorder(stream=f, metadata=run)
        for i in range(50):
            rec.record(key, READ.model_dump_json().encode(), i)
        rec.flush()
        for i in range(10):
            rec.record(key, READ.model_dump_json().encode(), 100 + i)
        f.flush()  # crash here: no finish(), the last 10 are still in the open chunk
    assert recover(path, tmp_path / "fixed.mcap") == 50
    with open(tmp_path / "fixed.mcap", "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == 50
        assert {s.name for s in reader.get_summary().schemas.values()} == {"rfidnav.TagRead.v1"}
        assert {m.name: m.metadata for m in reader.iter_metadata()} == run


def test_recordings_rotate_by_size_and_stop_cleanly_before_the_disk_fills(tmp_path):
    from rfidnav.services.recorder.main import Segments
    from rfidnav.services.registry import RecorderOptions

    key = "rfidnav/v1/demo/sim/status"
    payload = b'{"scenario":"s","seed":1,"time_s":1.0,"duration_s":2.0,"finished":false,"reads_generated":0}'
    segments = Segments(tmp_path / "run.mcap", {}, RecorderOptions(max_file_mb=0.001, min_free_mb=0))
    recorder = segments.open()
    for i in range(200):
        recorder.record(key, payload, i)
    segments.housekeeping()  # over 1 kB: a new file
    assert segments.index == 1 and (tmp_path / "run.mcap").exists()
    segments.options = RecorderOptions(min_free_mb=1e12)  # "the disk is nearly full"
    segments.recorder.record(key, payload, 1000)
    segments.housekeeping()
    assert segments.stopped_for_disk and segments.recorder is None
    assert [p.name for p in segments.finished] == ["run.mcap", "run.001.mcap"]
    for path in segments.finished:  # both complete, readable files
        with open(path, "rb") as f:
            assert make_reader(f).get_summary() is not None


def test_a_recording_cut_at_any_byte_is_recovered_and_otherwise_refused_in_one_line(tmp_path):
    """A crash can cut the file anywhere, also inside a record's fixed-width fields (that once
    escaped `rfidnav recover` as a struct.error); what comes back only grows with the cut, and the
    readers name the file instead of failing in mcap's internals."""
    from rfidnav.recording import RecordingError
    from rfidnav.report import read_mcap

    whole = (REPO / "tests" / "data" / "replay-seed-99.mcap").read_bytes()
    counts = []
    for cut in range(8, len(whole), len(whole) // 97):
        part = tmp_path / "run.mcap.part"
        part.write_bytes(whole[:cut])
        counts.append(recover(part, tmp_path / "fixed.mcap"))
        with pytest.raises(RecordingError, match="run.mcap.part: not a readable MCAP recording"):
            list(read_mcap(part))
    assert counts == sorted(counts) and counts[-1] > 1000
    (tmp_path / "reads.csv").write_text("time_s,antenna\n1.0,1\n")
    with pytest.raises(RecordingError, match="reads.csv: not an MCAP recording"):
        list(read_mcap(tmp_path / "reads.csv"))


def test_a_back_office_records_the_tracks_and_health_it_is_told_to_and_pulls_nothing_else(tmp_path, endpoint):
    """`[options.recorder] topics` (the backoffice profile): a real recorder process records an
    RSU's track and a health message, and never subscribes to (or records) its tag reads."""
    import subprocess
    import sys
    import time

    from rfidnav.services.shell.bus import ZenohSettings, open_session

    out = tmp_path / "office.mcap"
    track = {
        "track_id": "trk-1",
        "epc": "300833b2ddd9014000000001",
        "time_s": 1.0,
        "road_id": 101,
        "lane": 0,
        "lane_probability": 0.9,
        "s_m": 480.0,
        "speed_mps": 25.0,
        "covariance": [[0.04, 0.0], [0.0, 0.01]],
        "position": {"latitude_deg": 30.6, "longitude_deg": -96.3, "altitude_m": 100.0},
        "updates": 3,
    }
    track_key = topic("track").key(site="demo", rsu="rsu1", epc=track["epc"])
    read_key = topic("rsu_tag_read").key(site="demo", rsu="rsu1", antenna=1)
    with open_session(ZenohSettings(mode="router", listen=[endpoint])) as session:
        healths: list[bytes] = []
        session.declare_subscriber("rfidnav/v1/demo/health/recorder/*", lambda s: healths.append(b""))
        recorder = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rfidnav",
                "run",
                "recorder",
                "--profile",
                "backoffice",
                "--connect",
                endpoint,
                "--out",
                str(out),
                "--log-level",
                "WARNING",
            ],
            cwd=REPO,
        )
        try:
            deadline = time.monotonic() + 30
            while not healths and time.monotonic() < deadline:
                time.sleep(0.1)
            assert healths, "the recorder never came up"
            for i in range(5):
                session.put(track_key, json.dumps({**track, "time_s": 1.0 + i}))
                session.put(read_key, READ.model_copy(update={"time_s": 1.0 + i}).model_dump_json())
            time.sleep(1.5)
        finally:
            recorder.terminate()
            assert recorder.wait(timeout=30) == 0
    with open(out, "rb") as f:
        topics = [channel.topic for _, channel, _ in make_reader(f).iter_messages()]
    assert topics.count(track_key) == 5
    assert read_key not in topics and all(t == track_key or "/health/" in t for t in topics)
