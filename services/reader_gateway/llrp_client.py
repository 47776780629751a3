"""asyncio LLRP client for Impinj-class readers: a thin shell over the sans-I/O codec.

Connect (port 5084), wait for the reader's connection event, enable Impinj extensions, read
capabilities (the hop table, so ChannelIndex maps to Hz), reset the reader's configuration,
clear old specs, add/enable a ROSpec reporting phase/RSSI/channel/Doppler/first-seen time, an
optional AccessSpec reading N words of user memory, enable events, and always send START_ROSPEC.
Then: reports go to ``on_reports``, KEEPALIVEs are answered, silence longer than
``silence_timeout_s`` or a malformed frame resets the connection, and it reconnects with
exponential backoff, re-applying the configuration. Optional steps that a reader refuses are
warnings (see ../shared/notes/llrp.md "Real readers differ").

A bumper reader (``timed_attempts``) gets no inventory ROSpec: it waits for an ``AttemptPlan``
(``set_plan``, from the loop's thread) and runs it as one timed ROSpec that the reader starts by
its own clock (``llrp.attempt_rospec``). ROSpec start and end events mark each attempt: the reads
between them are its result (``on_attempt``), and a plan ends after its count of attempts or once
its target tag is read.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from rfidnav.services.reader_gateway import llrp
from rfidnav.services.reader_gateway.core import AttemptPlan
from rfidnav.services.reader_gateway.llrp import Message, Msg

log = logging.getLogger("rfidnav.llrp")

# A plan is not replaced when the reader's next attempt is due within this: DELETE, ADD and
# ENABLE take a few round trips, and an attempt started meanwhile would be cut short. At least
# this; more when the replacements measured take longer (``LLRPClient.replace_guard_us``).
REPLACE_GUARD_US = 15_000
REPLACE_GUARD_MARGIN = 1.5  # the guard: the slowest of the recent replacements, times this
RATE_SPAN_US = 500_000  # the reader's clock rate is measured over events at least this far apart
MIN_CLOCK_RATE, MAX_CLOCK_RATE = 0.25, 8.0  # reader seconds per host second believed


@dataclass(frozen=True)
class ClientConfig:
    host: str
    port: int = 5084
    antennas: tuple[int, ...] = (0,)  # 0: all antennas
    user_memory_words: int = 0
    tx_power_dbm: float | None = None  # None: leave the reader's own setting
    report_every_n: int = 1
    rospec_id: int = 14
    accessspec_id: int = 15
    keepalive_ms: int = 2000
    silence_timeout_s: float = 6.0
    response_timeout_s: float = 5.0
    backoff_initial_s: float = 0.2
    # a TCP connect every second costs a LAN nothing and bounds recovery after an outage to ~1 s
    backoff_max_s: float = 1.0
    timed_attempts: bool = False  # a bumper reader: attempts as lane positioning plans them


@dataclass
class ClientStats:
    connected: bool = False
    connections: int = 0
    reconnects: int = 0
    decode_errors: int = 0
    refused_steps: int = 0
    power_index: int | None = None  # the transmit power table entry in use, if one was set
    reports: int = 0
    reader_errors: int = 0  # ERROR_MESSAGEs the reader sent unasked (e.g. to ENABLE_EVENTS_AND_REPORTS)
    session_errors: int = 0  # sessions ended by anything unexpected (caught, counted, reconnected)
    refusals: int = 0  # the reader refused the connection (another client holds it)
    intrusions: int = 0  # the reader said another client tried to connect while we held it
    last_gap_s: float = 0.0
    last_input_at: float | None = None  # monotonic time of the last bytes from the reader
    disconnected_at: float | None = None
    last_error: str = ""
    plans_applied: int = 0
    attempts: int = 0  # attempts the reader reported running (ROSpec start/end events)
    attempts_read: int = 0  # of those, attempts that read a tag
    # of those, attempts that ended before their duration (their ROSpec deleted as they ran), by
    # what the last DELETE was for: a new plan (after the replace guard), or a plan done
    attempts_cut_by_new_plan: int = 0
    attempts_cut_by_plan_done: int = 0
    moot_plans: int = 0  # plans dropped because their target was read since they were sent


class SessionError(Exception):
    pass


@dataclass
class LLRPClient:
    config: ClientConfig
    on_reports: Callable[[list, float], None]
    on_hop_table: Callable[[tuple[float, ...]], None] = lambda table: None
    # (start, end reader-clock microseconds, EPCs read, the plan it belonged to) per attempt
    on_attempt: Callable[[int, int, list[str], AttemptPlan | None], None] = lambda *attempt: None
    stats: ClientStats = field(default_factory=ClientStats)
    _next_id: int = 1
    _waiting: dict[int, asyncio.Future] = field(default_factory=dict)
    _writer: asyncio.StreamWriter | None = None
    _plan: AttemptPlan | None = None
    _plan_done: bool = False  # its attempts ran, or its target was read: the reader is to stop
    _target_read: str | None = None  # the last plan's target, once read
    _plan_wake: asyncio.Event | None = None
    _attempts_in_plan: int = 0
    _open_attempt: tuple[int, list[str], AttemptPlan | None] | None = None
    _rospec_added: bool = False
    _power_index: int | None = None
    _applied: AttemptPlan | None = None  # the plan the reader holds
    _last_start_us: int | None = None  # the reader's time of the last attempt start
    # (host time, reader time) of recent events, us: each a lower bound of the reader's time then
    # (events arrive late)
    _clock_samples: deque = field(default_factory=lambda: deque(maxlen=16))
    _deleted_for: str = ""  # what the last DELETE_ROSPEC of the attempt ROSpec was for
    # wall seconds the recent replacements of the attempt ROSpec took (DELETE to ENABLE answered)
    _replace_s: deque = field(default_factory=lambda: deque(maxlen=8))

    def set_plan(self, plan: AttemptPlan) -> None:
        """A new plan replaces the last (call on the client's event loop); carried out at once
        if connected, else once the reader is."""
        if self._plan is not None and not self._plan_done and plan.continues(self._plan):
            return  # the same attempts again (a scheduler re-sends its plan): the running ones stay
        if plan.planned and plan.target_epc is not None and plan.target_epc == self._target_read:
            # sent before the read reached the scheduler (it re-plans on every speed report):
            # run, it would re-read a tag already read and hold the reader from the next one
            self.stats.moot_plans += 1
            return
        self._plan, self._plan_done, self._attempts_in_plan = plan, False, 0
        self._target_read = None
        if self._plan_wake is not None:
            self._plan_wake.set()

    async def run(self, stop: asyncio.Event) -> None:
        """Connect, configure, receive, until ``stop``; whatever ends a session (a reader going
        away, a malformed or hostile frame, a bug) is counted and followed by a reconnect: no
        reader can end this loop. After a session that ran, the first retry comes at once."""
        backoff = self.config.backoff_initial_s
        while not stop.is_set():
            ran = False
            try:
                await self._session(stop)
                ran = True
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # noqa: BLE001 - every failure of a session is a reconnect
                ran = self.stats.connected
                self.stats.last_error = f"{type(exc).__name__}: {exc}"[:300]
                if isinstance(exc, llrp.LLRPError):
                    self.stats.decode_errors += 1
                elif not isinstance(exc, (TimeoutError, OSError, SessionError)):
                    self.stats.session_errors += 1
                    log.exception("LLRP %s:%d: session failed unexpectedly", self.config.host, self.config.port)
                if ran:
                    backoff = self.config.backoff_initial_s
                log.warning(
                    "LLRP %s:%d: %s; reconnecting in %.1f s",
                    self.config.host,
                    self.config.port,
                    self.stats.last_error,
                    backoff,
                )
            if self.stats.connected:
                self.stats.connected = False
                self.stats.disconnected_at = time.monotonic()
            if stop.is_set():
                break
            try:
                await asyncio.wait_for(stop.wait(), timeout=backoff)
            except TimeoutError:
                pass
            backoff = min(backoff * 2, self.config.backoff_max_s)
            self.stats.reconnects += 1

    def _id(self) -> int:
        self._next_id += 1
        return self._next_id

    def _send(self, message: Message) -> None:
        if self._writer is None:
            raise SessionError("not connected")
        self._writer.write(llrp.encode_message(message))

    async def _request(self, message: Message, optional: bool = False) -> Message | None:
        future = asyncio.get_running_loop().create_future()
        self._waiting[message.id] = future
        self._send(message)
        assert self._writer is not None
        await self._writer.drain()
        try:
            answer = await asyncio.wait_for(future, self.config.response_timeout_s)
        except TimeoutError:
            if optional:
                self.stats.refused_steps += 1
                log.warning("LLRP: no answer to optional message %d", message.type)
                return None
            raise SessionError(f"no answer to message type {message.type}") from None
        finally:
            self._waiting.pop(message.id, None)
        code, text = llrp.status_of(answer)
        if answer.type == Msg.ERROR_MESSAGE or code != 0:
            if optional:
                self.stats.refused_steps += 1
                log.warning("LLRP: reader refused optional message %d: %s (%d)", message.type, text, code)
                return answer
            raise SessionError(f"reader refused message type {message.type}: {text} ({code})")
        return answer

    async def _session(self, stop: asyncio.Event) -> None:
        c = self.config
        reader, writer = await asyncio.wait_for(asyncio.open_connection(c.host, c.port), c.response_timeout_s)
        self._writer = writer
        frames = llrp.FrameBuffer()
        listener = asyncio.create_task(self._listen(reader, frames))
        listener.add_done_callback(self._fail_waiting)
        planner: asyncio.Task | None = None
        try:
            await self._configure()
            if c.timed_attempts:
                self._plan_wake = asyncio.Event()
                self._plan_wake.set()  # the plan that came while disconnected, if any
                planner = asyncio.create_task(self._carry_out_plans())
            self.stats.connected = True
            self.stats.connections += 1
            if self.stats.disconnected_at is not None:
                self.stats.last_gap_s = time.monotonic() - self.stats.disconnected_at
                self.stats.disconnected_at = None
            log.info("LLRP %s:%d: inventory running", c.host, c.port)
            stopper = asyncio.create_task(stop.wait())
            watched = {listener, stopper} | ({planner} if planner is not None else set())
            done, _ = await asyncio.wait(watched, return_when=asyncio.FIRST_COMPLETED)
            stopper.cancel()
            if listener in done:
                listener.result()  # re-raise what ended the stream
                raise SessionError("reader closed the connection")
            if planner is not None and planner in done:
                planner.result()
                raise SessionError("the plan task ended")
            try:  # a polite goodbye, like a real client
                writer.write(llrp.encode_message(llrp.simple(Msg.CLOSE_CONNECTION, self._id())))
                await asyncio.wait_for(writer.drain(), 0.5)
            except (TimeoutError, OSError):
                pass
        finally:
            self._plan_wake, self._open_attempt, self._rospec_added = None, None, False
            self._applied = None
            for task in (listener, planner):
                if task is None:
                    continue
                task.cancel()
                try:
                    await task
                except BaseException:  # noqa: BLE001 - the task's fate is already accounted for
                    pass
            for future in self._waiting.values():
                future.cancel()
            self._waiting.clear()
            writer.close()
            self._writer = None

    async def _configure(self) -> None:
        c = self.config
        await self._request(llrp.impinj_enable_extensions(self._id()), optional=True)
        caps = await self._request(llrp.get_reader_capabilities(self._id()))
        hop_table = llrp.hop_table_hz(caps) if caps is not None else ()
        if hop_table:
            self.on_hop_table(hop_table)
        events = (llrp.ROSPEC_EVENTS,) if c.timed_attempts else ()
        await self._request(
            llrp.set_reader_config(self._id(), reset=True, keepalive_ms=c.keepalive_ms, events=events), optional=True
        )
        await self._request(llrp.simple(Msg.DELETE_ACCESSSPEC, self._id(), 0), optional=True)
        answer = await self._request(llrp.simple(Msg.DELETE_ROSPEC, self._id(), 0), optional=True)
        if answer is None or llrp.status_of(answer)[0] != 0:  # some readers refuse "all": delete ours
            await self._request(llrp.simple(Msg.DELETE_ROSPEC, self._id(), c.rospec_id), optional=True)
        power_index: int | None = None
        if c.tx_power_dbm is not None and caps is not None:
            power_table = llrp.power_table_dbm(caps)
            if power_table:  # the highest entry not above the request (the lowest if all are above)
                below = [i for i, dbm in power_table.items() if dbm <= c.tx_power_dbm + 1e-6]
                power_index = (
                    max(below, key=power_table.__getitem__) if below else min(power_table, key=power_table.__getitem__)
                )
        if c.timed_attempts:  # nothing runs until a plan comes (``_carry_out_plans``)
            self._power_index = power_index
            self.stats.power_index = power_index
            self._send(llrp.simple(Msg.ENABLE_EVENTS_AND_REPORTS, self._id()))
            return
        answer = await self._request(
            llrp.add_rospec(
                self._id(), llrp.rospec(c.rospec_id, c.antennas, c.report_every_n, power_index=power_index)
            ),
            optional=power_index is not None,
        )
        refused = power_index is not None and (answer is None or llrp.status_of(answer)[0] != 0)
        if refused:
            log.warning("LLRP: reader refused the ROSpec with a transmit power; using the reader's own power")
            power_index = None
            await self._request(llrp.add_rospec(self._id(), llrp.rospec(c.rospec_id, c.antennas, c.report_every_n)))
        self.stats.power_index = power_index
        await self._request(llrp.simple(Msg.ENABLE_ROSPEC, self._id(), c.rospec_id))
        if c.user_memory_words:
            await self._request(
                llrp.add_accessspec(self._id(), llrp.accessspec(c.accessspec_id, c.rospec_id, c.user_memory_words)),
                optional=True,
            )
            await self._request(llrp.simple(Msg.ENABLE_ACCESSSPEC, self._id(), c.accessspec_id), optional=True)
        self._send(llrp.simple(Msg.ENABLE_EVENTS_AND_REPORTS, self._id()))
        await self._request(llrp.simple(Msg.START_ROSPEC, self._id(), c.rospec_id))

    async def _carry_out_plans(self) -> None:
        """Apply the latest plan whenever it changes or ends: the old attempt ROSpec goes, the new
        one is added and enabled, and the reader starts each attempt by its own clock. A plan the
        reader refuses is counted and logged, and the session goes on."""
        c = self.config
        assert self._plan_wake is not None
        while True:
            await self._plan_wake.wait()
            self._plan_wake.clear()
            if not self._plan_done and self._plan is not None and self._plan.reading:
                await self._not_during_an_attempt()  # (a plan that is done stops at once: the rest is moot)
            plan = self._plan
            if plan is None:
                continue
            started = time.monotonic()
            if self._rospec_added:
                self._deleted_for = "plan_done" if self._plan_done else "new_plan"
                await self._request(llrp.simple(Msg.DELETE_ROSPEC, self._id(), c.rospec_id), optional=True)
                self._rospec_added, self._applied = False, None
            # Each await above and below lets a new plan or a read in: only the latest plan, not
            # done, goes to the reader (the wake is set again, and the next pass takes what came).
            # A plan captured before the DELETE and added after it, its target read meanwhile,
            # ran its periodic ROSpec on with no one counting: the demo's runaway attempts.
            if plan is not self._plan or not plan.reading or self._plan_done:
                continue
            spec = llrp.attempt_rospec(
                c.rospec_id, c.antennas, plan.duration_ms, plan.period_ms, plan.first_start_us, self._power_index
            )
            answer = await self._request(llrp.add_rospec(self._id(), spec), optional=True)
            if answer is None or llrp.status_of(answer)[0] != 0:
                continue
            self._rospec_added = True
            if plan is not self._plan or self._plan_done:
                continue  # added, not enabled: the next pass deletes it
            await self._request(llrp.simple(Msg.ENABLE_ROSPEC, self._id(), c.rospec_id), optional=True)
            self._replace_s.append(time.monotonic() - started)
            self._applied = plan
            self.stats.plans_applied += 1

    def replace_guard_us(self) -> float:
        """How long before the reader's next attempt a plan is not replaced, in reader time: the
        slowest recent replacement (wall time, times the reader's clock rate), with a margin.
        A fixed 15 ms was too little for the emulated reader's 2x clock with a busy gateway: a
        plan replaced 31 ms of reader time before its first attempt was in place after it, its
        periodic ROSpec then ran from its next slot 300 ms on, and the demo's veh3 lost a tag."""
        slowest = max(self._replace_s, default=0.0)
        rate = self._reader_clock_rate() if self._clock_samples else 1.0
        return max(REPLACE_GUARD_US, REPLACE_GUARD_MARGIN * slowest * 1e6 * rate)

    def _reader_now_us(self) -> int | None:
        """The reader's time now: each recent event's time carried forward at the reader's clock
        rate, the latest of those bounds."""
        if not self._clock_samples:
            return None
        now_us = int(time.time() * 1e6)
        rate = self._reader_clock_rate()
        return max(int(reader_us + rate * (now_us - host_us)) for host_us, reader_us in self._clock_samples)

    def _reader_clock_rate(self) -> float:
        """Reader seconds per host second over the recent events (1 until they span
        ``RATE_SPAN_US``). A reader's crystal keeps 1 to within parts per million; an emulated
        reader keeps simulated time, 2x in the sim profile. Carried forward at 1 there, the
        estimate of its time fell behind by half the time since its last event (0.5 s after a
        second without one), the guard against replacing a ROSpec just before its attempt saw
        no attempt due, and a planned attempt could be deleted as it came due (most likely how
        the demo's veh3 lost its 41.28 s attempt and missed the tag)."""
        (host_0, reader_0), (host_1, reader_1) = self._clock_samples[0], self._clock_samples[-1]
        if host_1 - host_0 < RATE_SPAN_US:
            return 1.0
        return min(max((reader_1 - reader_0) / (host_1 - host_0), MIN_CLOCK_RATE), MAX_CLOCK_RATE)

    def _next_start_us(self, now_us: int) -> int | None:
        """When the reader's running plan starts its next attempt (or started the one that may
        be under way), by its clock; None if nothing is due."""
        plan = self._applied
        if plan is None or not plan.reading or not self._rospec_added:
            return None
        anchor = plan.first_start_us if plan.first_start_us is not None else self._last_start_us
        if anchor is None:
            return None
        period_us = plan.period_ms * 1000
        if period_us <= 0:
            return anchor if anchor + plan.duration_ms * 1000 >= now_us else None
        k = max(0, -(-(now_us - plan.duration_ms * 1000 - anchor) // period_us))
        return anchor + k * period_us

    async def _not_during_an_attempt(self) -> None:
        """Replacing the reader's ROSpec ends the attempt it runs, and a read it was about to make
        is lost: wait while one is under way (its start event came) or due within the time the
        replacement takes (by the reader's clock, estimated from its events)."""
        deadline = time.monotonic() + 0.2
        while time.monotonic() < deadline:
            if self._open_attempt is not None:
                await asyncio.sleep(0.002)
                continue
            now_us = self._reader_now_us()
            start_us = None if now_us is None else self._next_start_us(now_us)
            if now_us is None or start_us is None or not (start_us - now_us < self.replace_guard_us()):
                return
            duration_us = self._applied.duration_ms * 1000 if self._applied is not None else 0
            await asyncio.sleep(max(start_us + duration_us - now_us, 0) / 1e6 + 0.002)

    def _on_rospec_event(self, utc_us: int, kind: int, spec_id: int) -> None:
        """Start (0) and end (1; 2: preempted) of the attempt ROSpec: one attempt each."""
        if spec_id != self.config.rospec_id or not self.config.timed_attempts:
            return
        self._clock_samples.append((int(time.time() * 1e6), utc_us))
        if kind == 0:
            self._open_attempt, self._last_start_us = (utc_us, [], self._applied), utc_us
            return
        if self._open_attempt is None:
            return
        start_us, epcs, plan = self._open_attempt
        self._open_attempt = None
        self.stats.attempts += 1
        self.stats.attempts_read += bool(epcs)
        if plan is not None and utc_us - start_us < plan.duration_ms * 1000 - 1000:
            if self._deleted_for == "plan_done":
                self.stats.attempts_cut_by_plan_done += 1
            else:
                self.stats.attempts_cut_by_new_plan += 1
        self.on_attempt(start_us, utc_us, epcs, plan)
        if plan is not None and plan is self._plan and plan.count is not None:
            self._attempts_in_plan += 1
            if self._attempts_in_plan >= plan.count:
                self._finish_plan()

    def _finish_plan(self) -> None:
        if not self._plan_done:
            self._plan_done = True
            if self._plan_wake is not None:
                self._plan_wake.set()

    def _fail_waiting(self, listener: asyncio.Task) -> None:
        """The stream ended (a refusal, a bad frame, the reader gone): every request still
        waiting for an answer fails now with the same reason, instead of at its timeout."""
        if listener.cancelled() or listener.exception() is None:
            return
        for future in self._waiting.values():
            if not future.done():
                future.set_exception(listener.exception())  # type: ignore[arg-type]

    def _on_event(self, message: Message) -> None:
        """A ConnectionAttemptEvent refusal (status 1-3: another client holds the reader): reconnect
        later instead of waiting out a response timeout. Status 4 tells the client that holds the
        reader that someone else tried: logged and counted, the session goes on."""
        for data in llrp.iter_params(message.params, llrp.P.READER_EVENT_NOTIFICATION_DATA):
            children = getattr(data, "children", ())
            stamps: list[tuple] = [
                tuple(getattr(p, "fields", ())) for p in llrp.iter_params(children, llrp.P.UTC_TIMESTAMP)
            ]
            utc_us = int(stamps[0][0]) if stamps and stamps[0] else 0
            for event in llrp.iter_params(children, llrp.P.ROSPEC_EVENT):
                values: tuple = tuple(getattr(event, "fields", ()))
                if len(values) >= 2:
                    self._on_rospec_event(utc_us, int(values[0]), int(values[1]))
            for event in llrp.iter_params(children, llrp.P.CONNECTION_ATTEMPT_EVENT):
                fields = getattr(event, "fields", ())
                status = int(fields[0]) if fields else 0
                if status == 4:
                    self.stats.intrusions += 1
                    log.warning("LLRP %s:%d: another client tried to connect to the reader",
                                self.config.host, self.config.port)  # fmt: skip
                elif status != 0:
                    self.stats.refusals += 1
                    raise SessionError(f"reader refused the connection (ConnectionAttemptEvent status {status})")

    async def _listen(self, reader: asyncio.StreamReader, frames: llrp.FrameBuffer) -> None:
        while True:
            try:
                data = await asyncio.wait_for(reader.read(262144), self.config.silence_timeout_s)
            except TimeoutError:
                raise SessionError(f"reader silent for {self.config.silence_timeout_s:.0f} s") from None
            if not data:
                raise SessionError("reader closed the connection")
            host_time = time.time()
            self.stats.last_input_at = time.monotonic()
            # A reader reporting every read (N = 1) sends many small frames per TCP read: they go
            # on as one batch, so the per-batch cost downstream is paid once per read() call.
            batch: list = []
            for frame in frames.feed(data):
                kind = ((frame[0] << 8) | frame[1]) & 0x3FF
                if kind == Msg.RO_ACCESS_REPORT:
                    batch += llrp.parse_tag_reports(frame)
                    continue
                if batch:  # keep reports and other messages in the order they came
                    self._deliver(batch, host_time)
                    batch = []
                message = llrp.decode_message(frame)
                if message.type == Msg.KEEPALIVE:
                    self._send(llrp.simple(Msg.KEEPALIVE_ACK, message.id))
                elif message.type == Msg.READER_EVENT_NOTIFICATION:
                    self._on_event(message)
                elif message.type == Msg.ERROR_MESSAGE and message.id not in self._waiting:
                    self.stats.reader_errors += 1
                    code, text = llrp.status_of(message)
                    log.warning("LLRP %s:%d: reader error for message %d: %s (%d)",
                                self.config.host, self.config.port, message.id, text, code)  # fmt: skip
                elif message.id in self._waiting and message.type != Msg.READER_EVENT_NOTIFICATION:
                    future = self._waiting[message.id]
                    if not future.done():
                        future.set_result(message)
            if batch:
                self._deliver(batch, host_time)

    def _deliver(self, reports: list, host_time: float) -> None:
        self.stats.reports += len(reports)
        if self._open_attempt is not None:
            epcs = self._open_attempt[1]
            epcs.extend(r.epc for r in reports)
            plan = self._open_attempt[2]
            latest = self._plan
            if (
                plan is not None
                and latest is not None
                and latest.target_epc == plan.target_epc
                and plan.target_epc in epcs
            ):
                self._target_read = plan.target_epc
                self._finish_plan()  # the tag it was sent for is read: the rest is moot
        self.on_reports(reports, host_time)
