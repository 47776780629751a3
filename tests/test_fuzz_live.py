"""A live demo run while an outside client throws everything at every input key of every service:
no service dies or restarts, each rejection is counted with its reason, the real vehicles' tracks
keep their rate and accuracy, and resident memory stays bounded."""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

import pytest
import zenoh

from rfidnav.benchmarks.pipeline import resident_mb
from rfidnav.replay import journal_ordered, mcap_records, replay_chain
from rfidnav.report import read_mcap, summarize
from rfidnav.schemas.topics import TOPICS_BY_NAME
from rfidnav.services.common.config import load_profile
from rfidnav.services.registry import SERVICES
from rfidnav.services.shell.bus import ZenohSettings, open_session
from tests.factories import tag_read_fields
from tests.test_supervision import service_pid
from tests.test_system import launch, wait_for_port

pytestmark = pytest.mark.slow

DURATION_S = 32.0
RSS_BOUND_MB = 700.0  # per service process, fuzzed or not (ranging, the largest, idles near 250 MB)
KEY_FIELDS = {
    "rsu": "rsu1",
    "antenna": "1",
    "vehicle": "veh1",
    "source": "v2x",
    "epc": "dead00000000000000000001",
    "service": "fuzz",
    "instance": "fuzz",
    "reader": "rsu1-reader",
}


class Watch(threading.Thread):
    """Peak resident memory of each service of a launcher, sampled every 0.2 s."""

    def __init__(self, launcher_pid: int):
        super().__init__(daemon=True)
        self.launcher_pid, self.peak, self.done = launcher_pid, {}, threading.Event()

    def run(self) -> None:
        while not self.done.is_set():
            for name in SERVICES:
                pid = service_pid(name, self.launcher_pid)
                if pid is not None:
                    self.peak[name] = max(self.peak.get(name, 0.0), resident_mb(pid))
            time.sleep(0.2)


def wait_for_sim(launcher) -> None:
    deadline = time.monotonic() + 90
    while service_pid("sim", launcher.pid) is None:
        assert time.monotonic() < deadline and launcher.poll() is None, "services never came up"
        time.sleep(0.2)


def fuzz(endpoint: str, sent_payloads: set[bytes]) -> dict[str, int]:
    """Everything bad, on every input key of every service; then a flood of new EPCs. Every payload
    put is added to ``sent_payloads``, so that the real traffic can be told from it afterwards."""
    sent: dict[str, int] = {}
    inputs = sorted({t for entry in SERVICES.values() for t in entry.inputs})
    huge = b"[" * (10 << 20)
    block = zenoh.CongestionControl.BLOCK  # (a put's default, drop, would lose our own attack)
    with open_session(ZenohSettings(mode="client", connect=[endpoint])) as session:
        keys = {}
        for name in inputs:
            entry = TOPICS_BY_NAME[name]
            keys[name] = entry.key(site="demo", **{f: KEY_FIELDS[f] for f in entry.fields if f != "site"})
        for payload in (b"not json", b"{}", b'{"time_s": NaN}', b'{"time_s": 1e11}', b"\xff\xfe", huge):
            for name, key in keys.items():
                session.put(key, payload, congestion_control=block)
                sent_payloads.add(payload)
                sent[name] = sent.get(name, 0) + 1
        # valid reads: of enrolled vehicles' tags, one far in the future and one twice (veh2 and veh3
        # are not at rsu1 then); then 50,000 of 20,000 tags no vehicle of the fleet carries
        reads = TOPICS_BY_NAME["rsu_tag_read"].key(site="demo", rsu="rsu1", antenna="1")
        publisher = session.declare_publisher(reads, congestion_control=block)

        def put(fields: dict) -> None:
            payload = json.dumps(fields).encode()
            sent_payloads.add(payload)
            publisher.put(payload)

        put(tag_read_fields(1e6, reader_id="rsu1-reader", epc="300833b2ddd9014000000002"))
        twice = tag_read_fields(3.0, reader_id="rsu1-reader", epc="300833b2ddd9014000000003")
        put(twice)
        put(twice)
        for i in range(50_000):
            put(
                tag_read_fields(
                    3.0 + i * 1e-4, reader_id="rsu1-reader", epc=f"beef{i % 20_000:020x}", phase_rad=(i * 0.7) % 6.28
                )
            )
            if i % 250 == 0:
                time.sleep(0.1)  # ~2,500 reads/s offered for 20 s, in bursts of 250
        time.sleep(0.5)
    return sent


def run(endpoint: str, run_dir: Path, attack: set[bytes] | None) -> tuple[int, str, dict[str, float], dict]:
    """One live demo run; ``attack``: fuzz it, and collect what was sent there."""
    launcher = launch(endpoint, run_dir, duration=DURATION_S, speed=1.0)
    watch = Watch(launcher.pid)
    try:
        wait_for_port(endpoint)
        wait_for_sim(launcher)
        watch.start()
        if attack is not None:
            time.sleep(3.0)
            fuzz(endpoint, attack)
        out, _ = launcher.communicate(timeout=180)
    finally:
        watch.done.set()
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    return launcher.returncode, out, watch.peak, summarize(read_mcap(run_dir / "t.mcap")).as_dict()


def calm_pipeline_on(mcap_path: Path, keep) -> dict:
    """The report of a recording's inputs (those ``keep`` passes) through ranging and fusion in
    process, scored against the recording's truth."""
    # ranging's inputs in the order it consumed them live (its journal): the recorder receives
    # the reads and the speeds interleaved a little differently under the fuzzer's load, and the
    # stopped vehicle's range, most of the fused median, moved 0.16 -> 0.32 m with that order
    records = journal_ordered(list(mcap_records(mcap_path)), "ranging")
    outputs = replay_chain(records, load_profile("sim"), ("ranging", "fusion"), keep)
    truth = [(name, json.loads(payload)) for _, name, payload in records if name == "truth"]
    return summarize(truth + [(o.topic, o.message) for o in outputs]).as_dict()


def test_fuzzing_every_input_key_stops_nothing_and_costs_the_real_traffic_little(tmp_path):
    from tests.conftest import free_tcp_port

    code, out, calm_rss, _ = run(f"tcp/127.0.0.1:{free_tcp_port()}", tmp_path / "calm", attack=None)
    assert code == 0, out[-2000:]
    fuzzed: set[bytes] = set()
    code, out, rss, report = run(f"tcp/127.0.0.1:{free_tcp_port()}", tmp_path / "fuzzed", attack=fuzzed)
    assert code == 0, out[-3000:]  # finished, and nothing was restarted (exit 3 would say so)
    assert "restart(s)" not in out
    rejected: dict[str, int] = {}
    for who, reasons in report["rejected"].items():
        for reason, count in reasons.items():
            rejected[f"{who.split('/')[0]}:{reason}"] = count
    expected_reasons = (
        "ranging:invalid_payload", "ranging:too_large", "ranging:future_dated", "ranging:duplicate",
        "ranging:not_enrolled", "fusion:invalid_payload", "velocity_injection:invalid_payload",
        "lane_positioning:invalid_payload", "recorder:invalid_payload", "recorder:too_large",
    )  # fmt: skip
    for expected in expected_reasons:
        assert rejected.get(expected, 0) > 0, (expected, sorted(rejected.items()))

    # The real vehicles keep their rate and accuracy within 10 %. What the attack could cost
    # before the recorder (a gateway or the bus choked) shows in the real reads against the calm
    # run's; what it costs after, in ranging and fusion, against the same run's own real reads
    # through a calm ranging + fusion pipeline in process. Two live runs do not read the same
    # phases (the emulated reader hops on its own clock), so their tracks differ without any
    # attack: over 13 calm runs the fused median, mostly the stopped vehicle's one static
    # solution, measured 0.014-0.26 m, and one fuzzed run made 848 tracks against a calm run's
    # 962 while its own reads gave 846 through the calm pipeline. The in-process chain
    # reproduces a live run's track count to 2 and its fused RMSE to 1 mm.
    def real_reads(path: Path, keep) -> int:
        return sum(1 for _, name, payload in mcap_records(path) if name == "rsu_tag_read" and keep(payload))

    reads = real_reads(tmp_path / "fuzzed" / "t.mcap", lambda payload: payload not in fuzzed)
    calm_reads = real_reads(tmp_path / "calm" / "t.mcap", lambda payload: True)
    assert reads >= 0.9 * calm_reads, (reads, calm_reads)
    tracks = report["messages"].get("track", 0)
    baseline = calm_pipeline_on(tmp_path / "fuzzed" / "t.mcap", lambda key, name, payload: payload not in fuzzed)
    assert tracks >= 0.9 * baseline["messages"]["track"], (tracks, baseline["messages"])
    # Accuracy: the fused along-road RMSE and median of the real vehicles within 10 % of what the
    # same real inputs give through a calm pipeline (1 cm allowed for rounding at small errors).
    detail = (report["fused_s"], baseline["fused_s"], sorted(rejected.items()))
    for figure in ("rmse", "median_abs"):
        attacked, calm_figure = report["fused_s"][figure], baseline["fused_s"][figure]
        assert math.isfinite(attacked) and attacked <= 1.1 * calm_figure + 0.01, (figure, detail)
    assert report["fused_s"]["count"] >= 0.9 * baseline["fused_s"]["count"], detail
    for name, peak in rss.items():
        assert peak < RSS_BOUND_MB, (name, peak, calm_rss.get(name))
