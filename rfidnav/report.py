"""Accuracy and traffic summary of a run, computed from the recording alone.

Ground truth travels on the bus (``truth`` topic), so any MCAP file of a sim run carries what is
needed to score it: ranging error against true antenna-to-tag range, fused along-road error,
lane-positioning error and the lane-correct rate.
"""

from __future__ import annotations

import json
from bisect import bisect_left
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rfidnav.recording import mcap_messages
from rfidnav.schemas.topics import match_key


@dataclass
class ErrorStats:
    count: int
    rmse: float
    median_abs: float
    p95_abs: float
    max_abs: float

    @classmethod
    def of(cls, errors: Iterable[float]) -> ErrorStats | None:
        e = np.abs(np.asarray(list(errors), dtype=float))
        if e.size == 0:
            return None
        return cls(
            int(e.size), float(np.sqrt(np.mean(e**2))), float(np.median(e)), float(np.percentile(e, 95)), float(e.max())
        )


@dataclass
class BumperStats:
    """One vehicle's bumper reader, from the attempts its gateway reported (``read_attempt``)
    and, in a simulation, the tags the simulator says it passed."""

    attempts: int = 0
    attempts_read: int = 0
    planned: int = 0
    planned_read: int = 0
    tags_read: int = 0
    tags_passed: int | None = None
    tags_passed_read: int | None = None  # of the tags passed, those read (the simulator's final status)

    @property
    def success(self) -> float | None:
        return self.attempts_read / self.attempts if self.attempts else None

    @property
    def planned_success(self) -> float | None:
        return self.planned_read / self.planned if self.planned else None


@dataclass
class RunReport:
    messages: Counter = field(default_factory=Counter)
    rejected: dict[str, dict[str, int]] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    ranging: dict[str, ErrorStats | None] = field(default_factory=dict)
    fused_s: ErrorStats | None = None
    fused_lane_correct: float | None = None
    lane_s: ErrorStats | None = None
    lane_correct: float | None = None
    lane_within_bound: float | None = None
    bumper: dict[str, BumperStats] = field(default_factory=dict)
    sim_finished: bool = False

    def as_dict(self) -> dict[str, Any]:
        def stats(s: ErrorStats | None) -> dict[str, float] | None:
            return None if s is None else s.__dict__

        return {
            "messages": dict(self.messages),
            "rejected": self.rejected,
            "dropped": self.dropped,
            "ranging": {k: stats(v) for k, v in self.ranging.items()},
            "fused_s": stats(self.fused_s),
            "fused_lane_correct": self.fused_lane_correct,
            "lane_s": stats(self.lane_s),
            "lane_correct": self.lane_correct,
            "lane_within_bound": self.lane_within_bound,
            "bumper": {v: b.__dict__ for v, b in self.bumper.items()},
            "sim_finished": self.sim_finished,
        }


class Truth:
    """Ground truth per vehicle, interpolated to any time."""

    def __init__(self, samples: list[dict[str, Any]]):
        self.by_epc: dict[str, list[dict[str, Any]]] = defaultdict(list)
        self.by_vehicle: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for sample in sorted(samples, key=lambda m: m["time_s"]):
            self.by_epc[sample["epc"]].append(sample)
            self.by_vehicle[sample["vehicle_id"]].append(sample)
        self._times = {id(v): [x["time_s"] for x in v] for d in (self.by_epc, self.by_vehicle) for v in d.values()}

    def _around(self, series: list[dict[str, Any]] | None, t: float) -> tuple[dict, dict, float] | None:
        if not series:
            return None
        times = self._times[id(series)]
        i = bisect_left(times, t)
        if i == 0 or i >= len(series):
            return None
        a, b = series[i - 1], series[i]
        w = (t - a["time_s"]) / max(b["time_s"] - a["time_s"], 1e-9)
        return a, b, w

    def value(self, series: list[dict[str, Any]] | None, t: float, pick) -> float | None:
        around = self._around(series, t)
        if around is None:
            return None
        a, b, w = around
        va, vb = pick(a), pick(b)
        if va is None or vb is None:
            return None
        return va + (vb - va) * w

    def nearest(self, series: list[dict[str, Any]] | None, t: float) -> dict[str, Any] | None:
        around = self._around(series, t)
        if around is None:
            return None
        a, b, w = around
        return a if w < 0.5 else b


def range_errors_against(estimates: Iterable[dict[str, Any]], truth: Truth) -> Iterator[tuple[dict, float, float]]:
    """(estimate, range error, true speed) of each range estimate past its warm-up that the
    truth covers."""
    for est in estimates:
        if "warming_up" in est.get("quality", []):
            continue
        series = truth.by_epc.get(est["epc"])
        key = f"{est['rsu_id']}/{est['antenna_id']}"
        true_range = truth.value(series, est["time_s"], lambda m, key=key: m["ranges_m"].get(key))
        if true_range is None:
            continue
        speed = truth.value(series, est["time_s"], lambda m: m["speed_mps"]) or 0.0
        yield est, est["range_m"] - true_range, speed


def track_errors_against(tracks: Iterable[dict[str, Any]], truth: Truth) -> Iterator[tuple[dict, float, dict]]:
    """(track, along-road error, the nearest truth sample) of each fused track point that is
    not coasting and that the truth covers."""
    for trk in tracks:
        series = truth.by_epc.get(trk["epc"])
        true_s = truth.value(series, trk["time_s"], lambda m: m["s_m"])
        near = truth.nearest(series, trk["time_s"])
        if true_s is None or near is None or trk.get("coasting"):
            continue
        yield trk, trk["s_m"] - true_s, near


def lane_position_errors_against(
    positions: Iterable[dict[str, Any]], truth: Truth
) -> Iterator[tuple[dict, float, dict]]:
    """(lane position, along-road error, the nearest truth sample) of each vehicle's position
    that the truth covers."""
    for pos in positions:
        series = truth.by_vehicle.get(pos["vehicle_id"])
        true_s = truth.value(series, pos["time_s"], lambda m: m["s_m"])
        near = truth.nearest(series, pos["time_s"])
        if true_s is None or near is None:
            continue
        yield pos, pos["s_m"] - true_s, near


def summarize(records: Iterable[tuple[str, dict[str, Any]]]) -> RunReport:
    """records: (topic-table name, decoded JSON message) in any order."""
    report = RunReport()
    by_topic: dict[str, list[dict[str, Any]]] = defaultdict(list)
    health: dict[str, dict[str, Any]] = {}
    tags_read: dict[str, set[str]] = defaultdict(set)
    tags_passed: dict[str, list[str]] = {}
    for name, message in records:
        report.messages[name] += 1
        if name in ("truth", "range", "track", "lane_position"):
            by_topic[name].append(message)
        elif name == "read_attempt":
            bumper = report.bumper.setdefault(message["vehicle_id"], BumperStats())
            read = bool(message.get("epcs"))
            bumper.attempts += 1
            bumper.attempts_read += read
            bumper.planned += bool(message.get("planned"))
            bumper.planned_read += bool(message.get("planned")) and read
            tags_read[message["vehicle_id"]].update(message.get("epcs", []))
        elif name == "health":
            health[f"{message['service']}/{message['instance']}"] = message
        elif name == "sim_status" and message.get("finished"):
            report.sim_finished = True
            tags_passed = message.get("bumper_tags_passed") or tags_passed
    for who, h in sorted(health.items()):
        report.rejected[who] = dict(h.get("rejected", {}))
        report.dropped[who] = int(h.get("dropped", 0))
        if who.startswith("sim/"):
            for key, value in h.get("detail", {}).items():
                vehicle, _, what = key.partition(".")
                if what == "bumper_tags_passed" and vehicle in report.bumper:
                    report.bumper[vehicle].tags_passed = int(value)
    for vehicle, epcs in tags_read.items():
        report.bumper[vehicle].tags_read = len(epcs)
        if vehicle in tags_passed:  # (the final status's list, over the health's last count)
            report.bumper[vehicle].tags_passed = len(tags_passed[vehicle])
            report.bumper[vehicle].tags_passed_read = len(epcs & set(tags_passed[vehicle]))
    truth = Truth(by_topic["truth"])

    range_errors: dict[str, list[float]] = defaultdict(list)
    for est, error, true_speed in range_errors_against(by_topic["range"], truth):
        regime = "static" if abs(true_speed) < 0.05 else "moving"
        range_errors[f"{est['method']} all"].append(error)
        range_errors[f"{est['method']} {regime}"].append(error)
        if "ambiguous" not in est.get("quality", []):
            range_errors[f"{est['method']} {regime}, not ambiguous"].append(error)
    report.ranging = {k: ErrorStats.of(v) for k, v in sorted(range_errors.items())}

    s_errors, lane_hits = [], []
    for trk, error, near in track_errors_against(by_topic["track"], truth):
        s_errors.append(error)
        lane_hits.append(trk["lane"] == near["lane"])
    report.fused_s = ErrorStats.of(s_errors)
    report.fused_lane_correct = float(np.mean(lane_hits)) if lane_hits else None

    lane_errors, lane_ok, within = [], [], []
    for pos, error, near in lane_position_errors_against(by_topic["lane_position"], truth):
        lane_errors.append(error)
        lane_ok.append(pos["lane"] == near["lane"])
        within.append(abs(error) <= pos["error_bound_m"] + 1e-6)
    report.lane_s = ErrorStats.of(lane_errors)
    report.lane_correct = float(np.mean(lane_ok)) if lane_ok else None
    report.lane_within_bound = float(np.mean(within)) if within else None
    return report


@dataclass
class TimedRecord:
    name: str  # topic-table name
    message: dict[str, Any]
    log_time_s: float


def read_mcap_timed(path: str | Path, progress: Callable[[int], None] | None = None) -> Iterator[TimedRecord]:
    """Every message of an rfidnav MCAP file in log-time order, with its log time, via mcap's own
    reader; ``progress`` is told the bytes read so far now and then (``rfidnav.progress``)."""
    for channel, message in mcap_messages(path, progress):
        matched = match_key(channel.topic)
        name = matched[0].name if matched else channel.topic
        yield TimedRecord(name, json.loads(message.data), message.log_time / 1e9)


def read_mcap(path: str | Path, progress: Callable[[int], None] | None = None) -> Iterable[tuple[str, dict[str, Any]]]:
    """Every message of an rfidnav MCAP file as (topic-table name, JSON)."""
    for record in read_mcap_timed(path, progress):
        yield record.name, record.message


def records_from_pipeline(log) -> Iterable[tuple[str, dict[str, Any]]]:
    for output in log:
        yield output.topic, json.loads(output.message.model_dump_json())
