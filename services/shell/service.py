"""The thin shell every service shares (``ServiceShell``).

Open a session, declare a liveliness token, subscribe to the core's input topics, hand each
valid message to the core, publish what it returns, and publish health once a second. Invalid
payloads become counted, logged rejections; the loop never dies on bad input. The order the
core got its inputs in goes out as an input journal (digests, in batches) so that a recording
can be replayed through the core in exactly that order. SIGINT/SIGTERM
(or the parent launcher disappearing) end it cleanly, with a final health and the session closed.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from rfidnav.schemas.messages import InputJournal, ServiceHealth, input_digest
from rfidnav.schemas.topics import MAX_PAYLOAD_BYTES, liveliness_key, topic
from rfidnav.services.common.core import CoreBase, Output
from rfidnav.services.shell.bus import Bus, Inbox, Received, ZenohSettings, open_session

log = logging.getLogger("rfidnav")
HEALTH_PERIOD_S = 1.0
LOG_FIRST_REJECTIONS = 10
JOURNAL_BATCH = 500  # digests per input_journal message at most (~10 kB of JSON)
WANTED_PERIOD_S = 0.2  # how often the on-demand subscriptions follow what the core wants
WANTED_LINGER_S = 5.0  # ... and how long one is kept after it is no longer wanted
MAX_WANTED = 5000
_T = TypeVar("_T")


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
            bus.put(
                "input_journal",
                InputJournal(
                    service=self.name, instance=self.instance, first_index=self.journal_published, entries=batch
                ),
                service=self.name,
                instance=self.instance,
            )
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

    def health(
        self, core: CoreBase, bus: Bus, inbox: Inbox | None, state: str, last_input: float | None
    ) -> ServiceHealth:
        return ServiceHealth(
            service=self.name,
            instance=self.instance,
            host_time_s=time.time(),
            uptime_s=time.monotonic() - self.started,
            state=state,
            received=dict(self.received),
            published=dict(bus.published),
            rejected=dict(core.rejected),
            dropped=inbox.dropped if inbox else 0,
            last_input_time_s=last_input,
            detail=core.diagnostics(),
        )


class ServiceShell:
    """The one shell every service runs in: it owns the zenoh session, the liveliness token, the
    health cadence (and a final health on stop), the input journal and exception isolation (a
    core error is a counted rejection, never the end of the service). Each service adds only its
    own input source on top: bus subscriptions (``pump``), an LLRP link, the recorder's wildcard
    subscriber or the simulator's clock.

    ``health_hook`` lets a service add what only it knows (per-reader link state, say) to every
    health message, the final one included.
    """

    def __init__(
        self,
        ctx: ServiceContext,
        core: CoreBase,
        inputs: tuple[str, ...] = (),
        *,
        journal: bool = True,
        health_hook: Callable[[ServiceHealth], ServiceHealth] | None = None,
        selectors: dict[str, tuple[str, ...]] | None = None,
        on_demand: tuple[str, ...] = (),
    ):
        self.ctx, self.core, self.inputs = ctx, core, inputs
        # per input: the key expressions subscribed to (default: the topic on every RSU, vehicle, ...)
        self.selectors = selectors or {}
        # inputs subscribed per vehicle, for the vehicles the core wants (see ``_follow_wanted``)
        self.on_demand = on_demand
        self._wanted: dict[tuple[str, str], tuple[Any, float]] = {}  # (topic, vehicle) -> (subscriber, last wanted)
        self._next_wanted = 0.0
        self.journal = journal
        self.health_hook = health_hook
        self.last_input: float | None = None
        self._next_health = time.monotonic()
        self._stack = contextlib.ExitStack()

    # -- lifetime --------------------------------------------------------------------------
    def __enter__(self) -> ServiceShell:
        ctx = self.ctx
        with contextlib.ExitStack() as stack:
            self.session = stack.enter_context(open_session(ctx.zenoh))
            self.bus = Bus(self.session, ctx.site_id)
            stack.callback(self.bus.close)
            self.inbox = Inbox(self.session)
            stack.callback(self.inbox.close)
            token = self.session.liveliness().declare_token(liveliness_key(ctx.site_id, ctx.name, ctx.instance))
            stack.callback(token.undeclare)
            for name in self.inputs:
                for selector in self.selectors.get(name, (topic(name).selector(site=ctx.site_id),)):
                    self.inbox.subscribe(topic(name), selector)
            self._stack = stack.pop_all()
        log.info("%s/%s running, inputs %s", ctx.name, ctx.instance, ", ".join(self.inputs) or "none")
        return self

    def __exit__(self, *exc_info: object) -> None:
        try:
            self.ctx.log_rejections(self.core)
            if self.journal:
                self.ctx.publish_journal(self.bus)
            self.publish_health("stopping")
        finally:
            self._stack.close()  # token, subscriptions, publishers, session: in reverse order

    def running(self) -> bool:
        """False once asked to stop (signal) or when the launcher that started it is gone."""
        if self.ctx.stop.is_set():
            return False
        if self.ctx.parent_gone():
            log.warning("%s: launcher is gone, stopping", self.ctx.name)
            self.ctx.stop.set()
            return False
        return True

    # -- inputs ----------------------------------------------------------------------------
    def next_input(self, timeout_s: float | None = None) -> Received | None:
        try:
            if timeout_s is None:
                return self.inbox.queue.get_nowait()
            return self.inbox.queue.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def accept(self, item: Received) -> tuple[dict[str, str], BaseModel] | None:
        """The key's fields and the validated message, journalled; or None, counted as rejected."""
        self.ctx.received[item.topic.name] += 1
        if len(item.payload) > MAX_PAYLOAD_BYTES:
            self.core.reject("too_large", f"{item.key}: {len(item.payload)} bytes")
            return None
        fields = item.topic.parse_key(item.key)
        if fields is None:
            self.core.reject("unexpected_key", item.key)
            return None
        try:
            message = item.topic.model.model_validate_json(item.payload)
        except ValidationError as exc:
            first = exc.errors()[0]
            self.core.reject("invalid_payload", f"{item.key}: {first.get('loc')} {first.get('msg')}")
            return None
        if self.journal:
            self.ctx.journal.append(input_digest(item.key, item.payload))
        return fields, message

    def dispatch(self, item: Received) -> None:
        """One bus message through the core, its outputs published."""
        accepted = self.accept(item)
        if accepted is None:
            return
        fields, message = accepted
        outputs = self.guarded(item.key, self.core.handle, item.topic.name, fields, message)
        if outputs is not None:
            self.publish(outputs)
            self.last_input = getattr(message, "time_s", None) or self.last_input

    def pump(self, timeout_s: float = 0.05, batch: int = 1000, budget_s: float = 0.25) -> None:
        """Wait up to ``timeout_s`` for a message, then handle what is already queued (at most
        ``batch``, for at most ``budget_s``) before the caller looks at the clock again: a flood
        keeps the service busy, never silent (its health, once a second, is how the launcher
        tells busy from hung)."""
        item = self.next_input(timeout_s)
        handled = 0
        until = time.monotonic() + budget_s
        while item is not None:
            self.dispatch(item)
            handled += 1
            item = self.next_input() if handled < batch and time.monotonic() < until else None

    def guarded(self, what: str, call: Callable[..., _T], *args: Any) -> _T | None:
        """``call(*args)``, or None when it raises: a bug in a core must not take the service down."""
        try:
            return call(*args)
        except Exception as exc:
            log.exception("%s: core failed on %s", self.ctx.name, what)
            self.core.reject("core_error", f"{type(exc).__name__}: {exc}")
            return None

    # -- outputs ---------------------------------------------------------------------------
    def publish(self, outputs: list[Output]) -> None:
        for output in outputs:
            self.bus.put(output.topic, output.message, **output.fields)

    def publish_health(self, state: str) -> None:
        health = self.ctx.health(self.core, self.bus, self.inbox, state, self.last_input)
        if self.health_hook is not None:
            health = self.health_hook(health)
        self.bus.put("health", health, service=self.ctx.name, instance=self.ctx.instance)

    def _follow_wanted(self) -> None:
        """The on-demand inputs' subscriptions follow what the core wants: one per wanted vehicle,
        declared when it is first wanted and undeclared ``WANTED_LINGER_S`` after it no longer is
        (at most ``MAX_WANTED`` at a time)."""
        now = time.monotonic()
        if not self.on_demand or now < self._next_wanted:
            return
        self._next_wanted = now + WANTED_PERIOD_S
        for name in self.on_demand:
            entry = topic(name)
            for vehicle in sorted(self.guarded("wanted", self.core.wanted, name) or ()):
                key = (name, vehicle)
                if key in self._wanted:
                    self._wanted[key] = (self._wanted[key][0], now)
                elif len(self._wanted) < MAX_WANTED:
                    selector = entry.selector(site=self.ctx.site_id, vehicle=vehicle)
                    self._wanted[key] = (self.inbox.subscribe(entry, selector), now)
        for key, (subscriber, last) in list(self._wanted.items()):
            if now - last > WANTED_LINGER_S:
                self.inbox.unsubscribe(subscriber)
                del self._wanted[key]

    def tick(self) -> None:
        """Housekeeping between inputs: rejections logged, the journal sent in batches, health once
        per ``HEALTH_PERIOD_S``, the on-demand subscriptions brought up to date."""
        self._follow_wanted()
        self.ctx.log_rejections(self.core)
        if self.journal and len(self.ctx.journal) >= JOURNAL_BATCH:
            self.ctx.publish_journal(self.bus)
        if time.monotonic() >= self._next_health:
            self._next_health += HEALTH_PERIOD_S
            if self.journal:
                self.ctx.publish_journal(self.bus)
            self.publish_health("running")


def run_message_service(
    ctx: ServiceContext,
    core: CoreBase,
    inputs: tuple[str, ...],
    on_idle: Callable[[Bus], None] | None = None,
    selectors: dict[str, tuple[str, ...]] | None = None,
    on_demand: tuple[str, ...] = (),
) -> None:
    """Drive a message-driven core from the bus until asked to stop."""
    with ServiceShell(ctx, core, inputs, selectors=selectors, on_demand=on_demand) as shell:
        while shell.running():
            shell.pump()
            if on_idle is not None:
                on_idle(shell.bus)
            shell.tick()
