"""The thin shell every message-driven service shares.

Open a session, declare a liveliness token, subscribe to the core's input topics, hand each
valid message to the core, publish what it returns, and publish health once a second. Invalid
payloads become counted, logged rejections; the loop never dies on bad input. The order the
core got its inputs in goes out as an input journal (digests, in batches) so that a recording
can be replayed through the core in exactly that order. SIGINT/SIGTERM
(or the parent launcher disappearing) end it cleanly, closing the session.
"""
from __future__ import annotations

import logging
import os
import queue
import signal
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

from pydantic import ValidationError

from rfidnav.schemas.messages import InputJournal, ServiceHealth, input_digest
from rfidnav.schemas.topics import liveliness_key, topic
from rfidnav.services.shell.bus import Bus, Inbox, Received, ZenohSettings, open_session
from rfidnav.services.common.core import CoreBase, Output

log = logging.getLogger("rfidnav")
HEALTH_PERIOD_S = 1.0
LOG_FIRST_REJECTIONS = 10
JOURNAL_BATCH = 500  # digests per input_journal message at most (~10 kB of JSON)


@dataclass
class ServiceContext:
    name: str
    instance: str
    site_id: str
    zenoh: ZenohSettings
    parent_pid: int | None = None
    stop: threading.Event = field(default_factory=threading.Event)
    started: float = field(default_factory=time.monotonic)
    received: Counter = field(default_factory=Counter)
    rejected_logged: Counter = field(default_factory=Counter)
    journal: list[str] = field(default_factory=list)  # digests of inputs handed to the core, not yet published
    journal_published: int = 0

    def publish_journal(self, bus: Bus) -> None:
        while self.journal:
            batch, self.journal = self.journal[:JOURNAL_BATCH], self.journal[JOURNAL_BATCH:]
            bus.put("input_journal", InputJournal(service=self.name, instance=self.instance,
                                                  first_index=self.journal_published, entries=batch),
                    service=self.name, instance=self.instance)
            self.journal_published += len(batch)

    def install_signal_handlers(self) -> None:
        def on_signal(signum, _frame):
            log.info("%s/%s: signal %s, stopping", self.name, self.instance, signum)
            self.stop.set()

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)

    def parent_gone(self) -> bool:
        return self.parent_pid is not None and os.getppid() != self.parent_pid

    def log_rejections(self, core: CoreBase) -> None:
        for rejection in core.drain_rejections():
            seen = self.rejected_logged[rejection.reason]
            self.rejected_logged[rejection.reason] += 1
            if seen < LOG_FIRST_REJECTIONS or seen % 1000 == 0:
                log.warning("%s rejected (%s #%d): %s", self.name, rejection.reason, seen + 1, rejection.detail)

    def health(self, core: CoreBase, bus: Bus, inbox: Inbox | None, state: str,
               last_input: float | None) -> ServiceHealth:
        return ServiceHealth(
            service=self.name, instance=self.instance, host_time_s=time.time(),
            uptime_s=time.monotonic() - self.started, state=state, received=dict(self.received),
            published=dict(bus.published), rejected=dict(core.rejected),
            dropped=inbox.dropped if inbox else 0, last_input_time_s=last_input,
            detail=core.diagnostics())


def publish_outputs(bus: Bus, outputs: list[Output]) -> None:
    for output in outputs:
        bus.put(output.topic, output.message, **output.fields)


def run_message_service(ctx: ServiceContext, core: CoreBase, inputs: tuple[str, ...],
                        on_idle: Callable[[Bus], None] | None = None) -> None:
    """Drive a message-driven core from the bus until asked to stop."""
    with open_session(ctx.zenoh) as session:
        bus = Bus(session, ctx.site_id)
        inbox = Inbox(session)
        token = session.liveliness().declare_token(liveliness_key(ctx.site_id, ctx.name, ctx.instance))
        for name in inputs:
            inbox.subscribe(topic(name), topic(name).selector(site=ctx.site_id))
        last_input: float | None = None
        next_health = time.monotonic()
        log.info("%s/%s running, inputs %s", ctx.name, ctx.instance, ", ".join(inputs) or "none")
        try:
            while not ctx.stop.is_set():
                if ctx.parent_gone():
                    log.warning("%s: launcher is gone, stopping", ctx.name)
                    break
                try:
                    item = inbox.queue.get(timeout=0.05)
                except queue.Empty:
                    item = None
                if item is not None:
                    last_input = _dispatch(ctx, core, bus, item) or last_input
                    # Drain what is already queued before looking at the clock again.
                    for _ in range(1000):
                        try:
                            item = inbox.queue.get_nowait()
                        except queue.Empty:
                            break
                        last_input = _dispatch(ctx, core, bus, item) or last_input
                if on_idle is not None:
                    on_idle(bus)
                ctx.log_rejections(core)
                if len(ctx.journal) >= JOURNAL_BATCH:
                    ctx.publish_journal(bus)
                if time.monotonic() >= next_health:
                    next_health += HEALTH_PERIOD_S
                    ctx.publish_journal(bus)
                    bus.put("health", ctx.health(core, bus, inbox, "running", last_input),
                            service=ctx.name, instance=ctx.instance)
        finally:
            ctx.publish_journal(bus)
            bus.put("health", ctx.health(core, bus, inbox, "stopping", last_input),
                    service=ctx.name, instance=ctx.instance)
            inbox.close()
            token.undeclare()
            bus.close()


def _dispatch(ctx: ServiceContext, core: CoreBase, bus: Bus, item: Received) -> float | None:
    ctx.received[item.topic.name] += 1
    fields = item.topic.parse_key(item.key)
    if fields is None:
        core.reject("unexpected_key", item.key)
        return None
    try:
        message = item.topic.model.model_validate_json(item.payload)
    except ValidationError as exc:
        first = exc.errors()[0]
        core.reject("invalid_payload", f"{item.key}: {first.get('loc')} {first.get('msg')}")
        return None
    ctx.journal.append(input_digest(item.key, item.payload))
    try:
        outputs = core.handle(item.topic.name, fields, message)
    except Exception as exc:  # a core bug must not take the service down with it
        log.exception("%s: core failed on %s", ctx.name, item.key)
        core.reject("core_error", f"{type(exc).__name__}: {exc}")
        return None
    publish_outputs(bus, outputs)
    return getattr(message, "time_s", None)
