"""Deterministic replay: a recording's inputs fed through a service core, outputs compared.

The recorder keeps every logged topic with its receive time, so the inputs a service saw can be
played back through the same pure core (no zenoh, no clock). Where the core is deterministic its
outputs come out again; comparing them field by field against the recorded outputs turns any
recording into a regression test, and an edited recording (a sensor dropped, spikes injected, a
clock shifted) into a scenario test.

The order matters for a core with two inputs, and the recorder receives interleaved topics in a
slightly different order than the service did. Every service shell publishes the order it
consumed its inputs in (``input_journal``: digests of key and payload); when the recording
holds one for the service, replay follows it, else the recorder's receive order (an in-process
pipeline's log is already in processing order).
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from pydantic import ValidationError

from rfidnav.recording import mcap_messages
from rfidnav.schemas.messages import InputJournal, input_digest
from rfidnav.schemas.topics import TOPICS_BY_NAME, match_key
from rfidnav.services.common.config import LoadedProfile
from rfidnav.services.registry import SERVICES, build_core


@dataclass
class ReplayResult:
    service: str
    inputs: int = 0
    recorded: int = 0
    produced: int = 0
    matched: int = 0
    mismatches: list[str] = field(default_factory=list)
    order: str = "receive"  # or "input journal (INSTANCE)"
    missing_inputs: int = 0  # journalled inputs the recording does not hold (the recorder missed them)
    invalid_inputs: int = 0  # recorded inputs the service would have rejected as invalid

    @property
    def match_ratio(self) -> float:
        return self.matched / self.recorded if self.recorded else 1.0


def _close(a: Any, b: Any, tolerance: float) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        try:
            return math.isclose(float(a), float(b), rel_tol=tolerance, abs_tol=tolerance)
        except (TypeError, ValueError):
            return False
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k], tolerance) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y, tolerance) for x, y in zip(a, b))
    return a == b


def _journal_order(
    records: list[tuple[str, str, bytes]],
    inputs: list[tuple[str, str, bytes]],
    service: str,
    instance: str | None,
    result: ReplayResult,
) -> list[tuple[str, str, bytes]]:
    """The service's inputs in the order its journal gives (its first instance's, or
    ``instance``'s), or ``inputs`` unchanged when the recording holds no journal for it."""
    batches: dict[str, list[InputJournal]] = {}
    for _key, name, payload in records:
        if name == "input_journal":
            journal = InputJournal.model_validate_json(payload)
            if journal.service == service:
                batches.setdefault(journal.instance, []).append(journal)
    if not batches:
        return inputs
    chosen = instance if instance is not None else next(iter(batches))
    if chosen not in batches:
        raise ValueError(
            f"no input journal of {service} instance {chosen!r} in the recording (it has: {', '.join(sorted(batches))})"
        )
    by_digest: dict[str, deque] = {}
    for record in inputs:
        by_digest.setdefault(input_digest(record[0], record[2]), deque()).append(record)
    ordered = []
    for journal in sorted(batches.get(chosen, []), key=lambda j: j.first_index):
        for digest in journal.entries:
            queue = by_digest.get(digest)
            if queue:
                ordered.append(queue.popleft())
            else:
                result.missing_inputs += 1
    result.order = f"input journal ({chosen})"
    return ordered


def journal_ordered(
    records: list[tuple[str, str, bytes]], service: str, instance: str | None = None
) -> list[tuple[str, str, bytes]]:
    """``records`` with ``service``'s inputs put in the order its journal gives, each in a place
    one of them held (everything else stays where it was received): a chain replay
    (``replay_chain``) then feeds that service what it consumed live, in the order it did.
    Inputs the journal does not name (its message was lost) are left out."""
    inputs = SERVICES[service].inputs
    consumed = [r for r in records if r[1] in inputs]
    ordered = iter(_journal_order(records, consumed, service, instance, ReplayResult(service)))
    out = []
    for record in records:
        if record[1] not in inputs:
            out.append(record)
        elif (consumed_next := next(ordered, None)) is not None:
            out.append(consumed_next)
    return out


def replay(
    records: Iterable[tuple[str, str, bytes]],
    profile: LoadedProfile,
    service: str,
    tolerance: float = 1e-6,
    instance: str | None = None,
) -> ReplayResult:
    """records: (key, topic name, payload) in receive order. The service's inputs are fed in its
    input journal's order when the records hold one (``instance``: whose, when several
    instances of the service ran), else in receive order."""
    entry = SERVICES[service]
    if not entry.replayable:
        raise ValueError(f"{service} cannot be replayed: its inputs are not in a recording")
    core = build_core(service, profile, live=False)
    result = ReplayResult(service)
    expected: dict[tuple[str, float], list[dict]] = {}
    produced: list[tuple[str, dict]] = []
    records = list(records)
    for key, name, payload in records:
        if name in SERVICES[service].outputs:
            message = json.loads(payload)
            expected.setdefault((key, round(message.get("time_s", 0.0), 9)), []).append(message)
            result.recorded += 1
    inputs = _journal_order(records, [r for r in records if r[1] in entry.inputs], service, instance, result)
    for key, name, payload in inputs:
        topic = TOPICS_BY_NAME[name]
        fields = topic.parse_key(key) or {}
        try:
            message = topic.model.model_validate_json(payload)
        except ValidationError:
            result.invalid_inputs += 1  # the live service rejected it too, and its core never saw it
            continue
        result.inputs += 1
        for output in core.handle(name, fields, message):
            if output.topic in SERVICES[service].outputs:
                out_key = TOPICS_BY_NAME[output.topic].key(site=profile.site.site_id, **output.fields)
                produced.append((out_key, json.loads(output.message.model_dump_json(exclude_none=True))))
    result.produced = len(produced)
    for out_key, message in produced:
        candidates = expected.get((out_key, round(message.get("time_s", 0.0), 9)), [])
        hit = next((i for i, c in enumerate(candidates) if _close(c, message, tolerance)), None)
        if hit is not None:
            candidates.pop(hit)
            result.matched += 1
        elif len(result.mismatches) < 5:
            result.mismatches.append(f"{out_key} t={message.get('time_s')}: no recorded output matches")
    return result


def check_replayable(services: Iterable[str]) -> None:
    """ValueError naming every one of ``services`` whose core cannot be replayed, and those that can."""
    unknown = [name for name in services if name not in SERVICES or not SERVICES[name].replayable]
    if unknown:
        replayable = ", ".join(name for name, entry in SERVICES.items() if entry.replayable)
        raise ValueError(f"{', '.join(unknown)} cannot be replayed (these can: {replayable})")


class ChainOutput(NamedTuple):
    key: str
    topic: str
    message: dict[str, Any]
    input_index: int  # the recorded input (its index in ``records``) that this output followed


def replay_chain(
    records: Iterable[tuple[str, str, bytes]],
    profile: LoadedProfile,
    services: tuple[str, ...],
    keep: Callable[[str, str, bytes], bool] | None = None,
) -> list[ChainOutput]:
    """Feed a recording through several service cores in turn, in receive order, each core's
    outputs straight into the later ones (``("ranging", "fusion")``: recorded reads to tracks).
    A topic that a core of the chain produces is taken from the chain, never from the recording;
    ``keep`` chooses which recorded inputs are fed (say, all but a test's injected traffic).
    Returns every output of the chain, in the order produced.

    Unlike ``replay`` this reproduces no recorded output exactly (the receive order differs a
    little from each service's own); it answers what the same recorded inputs give through a
    calm pipeline, or through a changed profile."""
    check_replayable(services)
    cores = [(SERVICES[name], build_core(name, profile, live=False)) for name in services]
    produced_here = {topic for entry, _ in cores for topic in entry.outputs}
    outputs: list[ChainOutput] = []

    def feed(start: int, name: str, fields: dict[str, str], message: Any, input_index: int) -> None:
        for index in range(start, len(cores)):
            entry, core = cores[index]
            if name not in entry.inputs:
                continue
            for output in core.handle(name, fields, message):
                key = TOPICS_BY_NAME[output.topic].key(site=profile.site.site_id, **output.fields)
                as_json = json.loads(output.message.model_dump_json(exclude_none=True))
                outputs.append(ChainOutput(key, output.topic, as_json, input_index))
                feed(index + 1, output.topic, output.fields, output.message, input_index)

    for input_index, (key, name, payload) in enumerate(records):
        if name in produced_here or not any(name in entry.inputs for entry, _ in cores):
            continue
        if keep is not None and not keep(key, name, payload):
            continue
        topic = TOPICS_BY_NAME[name]
        try:
            message = topic.model.model_validate_json(payload)
        except ValidationError:
            continue  # a live service refuses it at its shell; its core never sees it
        feed(0, name, topic.parse_key(key) or {}, message, input_index)
    return outputs


def mcap_records(path: str | Path, progress: Callable[[int], None] | None = None) -> Iterable[tuple[str, str, bytes]]:
    for channel, message in mcap_messages(path, progress):
        matched = match_key(channel.topic)
        if matched:
            yield channel.topic, matched[0].name, message.data


# -- replay onto the bus ---------------------------------------------------------------------


@dataclass(frozen=True)
class Recorded:
    """One logged message: when it was logged (ns), its key and topic, its payload."""

    log_time_ns: int
    key: str
    topic: str
    payload: bytes


def recorded_messages(
    path: str | Path, topics: set[str] | None = None, progress: Callable[[int], None] | None = None
) -> list[Recorded]:
    """Every message of a recording on a key of the topic table, in log-time order (``topics``:
    only those table names). Keys outside the table are left out: nothing would know them."""
    out = []
    for channel, message in mcap_messages(path, progress):
        matched = match_key(channel.topic)
        if matched and (topics is None or matched[0].name in topics):
            out.append(Recorded(message.log_time, channel.topic, matched[0].name, message.data))
    return out


def due_times(messages: list[Recorded], speed: float) -> list[float]:
    """When each message is due, in seconds after the replay starts: the recorded gaps divided
    by ``speed`` (0: all at once, as fast as the bus takes them)."""
    if not messages:
        return []
    first = messages[0].log_time_ns
    if speed <= 0:
        return [0.0] * len(messages)
    return [(m.log_time_ns - first) / 1e9 / speed for m in messages]


def publish_recording(
    session: Any,
    messages: list[Recorded],
    speed: float = 1.0,
    prefix: str = "",
    loops: int = 1,
    stop: Any = None,
    clock=None,
    sleep=None,
) -> int:
    """Put ``messages`` on the bus on their recorded keys (under ``prefix`` when given), with the
    recorded timing scaled by ``speed``, ``loops`` times (0: until ``stop`` is set). Each put
    carries the topic's declared encoding. One priority for all: the table's priorities would
    let zenoh reorder messages of different topics, and a replay keeps the recorded order.
    Returns how many messages were put."""
    import time

    import zenoh

    clock = clock or time.monotonic
    sleep = sleep or time.sleep
    due = due_times(messages, speed)
    publishers: dict[str, Any] = {}
    sent = 0
    loop = 0
    while (loops == 0 or loop < loops) and not (stop is not None and stop.is_set()):
        started = clock()
        for message, at in zip(messages, due):
            if stop is not None and stop.is_set():
                return sent
            wait = started + at - clock()
            if wait > 0:
                sleep(wait)
            key = f"{prefix.rstrip('/')}/{message.key}" if prefix else message.key
            publisher = publishers.get(key)
            if publisher is None:
                publisher = publishers[key] = session.declare_publisher(
                    key,
                    encoding=zenoh.Encoding(TOPICS_BY_NAME[message.topic].encoding),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
            publisher.put(message.payload)
            sent += 1
        loop += 1
    return sent
