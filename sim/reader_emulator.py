"""An LLRP reader emulator over TCP: one client at a time, like a reader, with the state machine
of ``rfidnav.sim.emulated_reader`` behind it.

``serve`` listens (5084 is LLRP's port). A second client while one is connected gets the standard
ConnectionAttemptEvent refusal (status 2) and is closed; the connected one is told (status 4).
A client that sends nothing for ``idle_timeout_s`` while no ROSpec runs, that stops answering
keepalives, or that stops reading its reports, is disconnected, so a dead or hostile peer cannot
hold the reader. Frames larger than ``max_frame_bytes`` or nested deeper than the codec allows are
refused and logged. Tag reads come from a ``TagSource`` and are generated in real time for the
connection that is inventorying: a client never receives reads from before its ROSpec started.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from rfidnav.schemas import velocity_block
from rfidnav.schemas.scenario import RfParams
from rfidnav.services.reader_gateway import llrp
from rfidnav.services.reader_gateway.llrp import Msg
from rfidnav.sim.emulated_reader import EmulatedReader
from rfidnav.sim.rf import RoadsideLink

__all__ = [
    "EmulatedReader",
    "EmulatorServer",
    "FloodSource",
    "QueueTagSource",
    "ShellLimits",
    "TagFieldSource",
    "serve",
]

log = logging.getLogger("rfidnav.emulator")

# A reader reads only while it inventories: a source asked after a long pause generates at most
# this much catch-up, never the whole pause.
MAX_CATCH_UP_S = 0.25


class TagSource(Protocol):
    def take(self, now_us: int) -> list: ...


@dataclass
class QueueTagSource:
    """Reads pushed by the simulator's world (its thread), taken by the emulator's report loop.
    Bounded: with no client taking them, the oldest go (counted in ``dropped``). Reads from
    before a client's ROSpec started are the state machine's to drop, not this queue's: the
    world's thread may run ahead of the emulator's by more than a report period."""

    pending: deque = field(default_factory=lambda: deque(maxlen=100_000))
    dropped: int = 0

    def push(self, reads: list) -> None:
        overflow = len(self.pending) + len(reads) - (self.pending.maxlen or 0)
        if overflow > 0:
            self.dropped += overflow
        self.pending.extend(reads)

    def take(self, now_us: int) -> list:
        taken = []
        while self.pending:
            taken.append(self.pending.popleft())
        return taken


@dataclass
class TagFieldSource:
    """A few static tags in front of a stand-alone emulator; one carries a velocity record,
    signed with ``velocity_key`` (random unless given: an LLRP client sees the words either way,
    and a test that gives the key can verify them)."""

    distances_m: tuple[float, ...] = (4.0, 12.0, 27.0)
    rate_hz: float = 30.0
    seed: int = 1
    epcs: tuple[str, ...] = ()
    velocity_key: bytes = field(default_factory=lambda: secrets.token_bytes(32))
    _link: RoadsideLink = field(init=False)
    _rng: np.random.Generator = field(init=False)
    _last_us: int | None = field(default=None, init=False)
    _memory: dict[str, list[int]] = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._link = RoadsideLink(RfParams(read_rate_hz=self.rate_hz), self._rng)
        if not self.epcs:
            self.epcs = tuple(f"300833b2ddd90140000e{i:04x}" for i in range(len(self.distances_m)))
        for epc in self.epcs:
            self._memory[epc] = [0] * velocity_block.WORDS
        self._memory[self.epcs[0]] = velocity_block.encode(self.velocity_key, self.epcs[0], 0, 0.0, 0.005, 0.0)
        self._sequence = 0
        self._last_write_us = -(10**12)

    def take(self, now_us: int) -> list:
        if now_us - self._last_write_us >= 100_000:  # the first tag's vehicle rewrites its record at 10 Hz
            self._last_write_us = now_us
            self._sequence += 1
            self._memory[self.epcs[0]] = velocity_block.encode(
                self.velocity_key, self.epcs[0], self._sequence, 0.0, 0.005, now_us / 1e6
            )
        if self._last_us is None:
            self._last_us = now_us
            return []
        dt = min((now_us - self._last_us) / 1e6, MAX_CATCH_UP_S)
        self._last_us = now_us
        reads = []
        for epc, distance in zip(self.epcs, self.distances_m):
            count = self._rng.poisson(self.rate_hz * dt)
            for _ in range(count):
                t_us = now_us - int(self._rng.uniform(0, dt) * 1e6)
                channel = self._link.channel_at(t_us / 1e6)
                rssi = self._link.rssi_dbm(distance, 0.0, 0.55)
                phase, doppler = self._link.measure(epc, channel, distance, 0.0, rssi)
                reads.append(
                    llrp.TagReport(1, epc, t_us, channel, phase, int(round(rssi * 100)), doppler, self._memory[epc])
                )
        reads.sort(key=lambda r: r.first_seen_us)
        return reads


@dataclass
class FloodSource:
    """For throughput tests: ``rate_hz`` reads per second cycled from a pre-generated set."""

    rate_hz: float
    template: list = field(default_factory=list)
    _last_us: int | None = field(default=None, init=False)
    _index: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if not self.template:
            field_source = TagFieldSource(distances_m=(4.0, 9.0, 15.0, 22.0, 30.0, 38.0), rate_hz=1000.0)
            field_source.take(0)
            self.template = field_source.take(2_000_000)

    def take(self, now_us: int) -> list:
        if self._last_us is None:
            self._last_us = now_us
            return []
        self._last_us = max(self._last_us, now_us - int(MAX_CATCH_UP_S * 1e6))
        count = int((now_us - self._last_us) / 1e6 * self.rate_hz)
        if count <= 0:
            return []
        self._last_us += int(count / self.rate_hz * 1e6)
        out = []
        n = len(self.template)
        for i in range(count):
            r = self.template[(self._index + i) % n]
            out.append(
                llrp.TagReport(
                    r.antenna_id,
                    r.epc,
                    now_us - (count - i),
                    r.channel_index,
                    r.phase_raw,
                    r.rssi_centi_dbm,
                    r.doppler_raw,
                    r.user_memory,
                )
            )
        self._index = (self._index + count) % n
        return out


@dataclass(frozen=True)
class ShellLimits:
    idle_timeout_s: float = 30.0  # silence from a client with no ROSpec running
    keepalive_misses: int = 3  # keepalives a client may leave unanswered
    drain_timeout_s: float = 5.0  # a client that stops reading its reports for this long is dropped
    max_frame_bytes: int = 65536  # no client message is near this; a reader's reports are not limited
    report_period_s: float = 0.02


@dataclass
class EmulatorStats:
    connections: int = 0
    refused_connections: int = 0  # a second client while one was connected
    disconnects: Counter = field(default_factory=Counter)  # why the emulator ended a connection
    refused_requests: Counter = field(default_factory=Counter)  # "message type:status" summed over connections


async def serve_connection(
    reader: asyncio.StreamReader,
    writer: asyncio.StreamWriter,
    state: EmulatedReader,
    source: TagSource,
    clock_us: Callable[[], int],
    limits: ShellLimits = ShellLimits(),
) -> str:
    """Serve one client until it goes or must go; returns why the connection ended."""
    frames = llrp.FrameBuffer(max_bytes=limits.max_frame_bytes)
    last_input = time.monotonic()
    closing = asyncio.Event()
    reason = "client closed"

    async def send(chunks: list[bytes]) -> None:
        for chunk in chunks:
            writer.write(chunk)
        await asyncio.wait_for(writer.drain(), limits.drain_timeout_s)

    async def stream() -> None:
        nonlocal reason
        last_keepalive = time.monotonic()
        while not closing.is_set():
            # wake for the reader's next timer too (a timed attempt's start or end is an event
            # the client waits for), never later than the report period
            timer_us = state.next_timer_us()
            wait_s = limits.report_period_s
            if timer_us is not None:
                wait_s = min(wait_s, max((timer_us - clock_us()) / 1e6, 0.001))
            await asyncio.sleep(wait_s)
            now = time.monotonic()
            out = state.advance(clock_us(), source.take(clock_us()))
            if state.keepalive_ms and now - last_keepalive > state.keepalive_ms / 1000:
                last_keepalive = now
                out.append(state.keepalive())
            try:
                await send(out)
            except TimeoutError:
                reason = "client stopped reading"
                break
            silent = now - last_input
            if state.keepalive_ms and silent > limits.keepalive_misses * state.keepalive_ms / 1000 + 1.0:
                reason = "keepalives unanswered"
                break
            if not state.keepalive_ms and state.running is None and silent > limits.idle_timeout_s:
                reason = "idle"
                break
        closing.set()

    await send([state.connected(clock_us())])
    task = asyncio.create_task(stream())
    reading = None
    try:
        while not closing.is_set():
            reading = asyncio.ensure_future(reader.read(65536))
            done, _ = await asyncio.wait({reading, task}, return_when=asyncio.FIRST_COMPLETED)
            if reading not in done:
                break
            data = reading.result()
            if not data:
                break
            last_input = time.monotonic()
            try:
                chunks = frames.feed(data)
            except llrp.LLRPError as exc:  # the stream cannot be re-synchronised: end it
                log.warning("emulator: unframeable bytes from the client (%s); closing", exc)
                reason = "unframeable bytes"
                break
            out: list[bytes] = []
            for frame in chunks:
                try:
                    message = llrp.decode_message(frame)
                except llrp.LLRPError as exc:  # framed but not decodable: refuse it, keep serving
                    out.append(state.refuse_frame(llrp.HEADER.unpack_from(frame, 0)[2], str(exc)))
                    continue
                out += state.handle(message, clock_us())
                if message.type == Msg.CLOSE_CONNECTION:
                    closing.set()
                    reason = "client closed"
            await send(out)
    except (ConnectionError, asyncio.IncompleteReadError, TimeoutError):
        reason = "connection lost"
    finally:
        closing.set()
        for pending in (task, reading):
            if pending is not None and not pending.done():
                pending.cancel()
        await asyncio.gather(task, return_exceptions=True)
        writer.close()
    return reason


@dataclass
class EmulatorServer:
    """A listening emulated reader; ``kill`` drops every connection the way a power cut would."""

    server: asyncio.base_events.Server
    writers: set = field(default_factory=set)
    stats: EmulatorStats = field(default_factory=EmulatorStats)

    def kill(self) -> None:
        self.server.close()
        for writer in list(self.writers):
            writer.transport.abort()

    def close(self) -> None:
        self.kill()

    async def wait_closed(self) -> None:
        await self.server.wait_closed()

    async def serve_forever(self) -> None:
        await self.server.serve_forever()


async def serve(
    host: str,
    port: int,
    source: TagSource | Callable[[], TagSource],
    clock_us: Callable[[], int] | None = None,
    reader_factory: Callable[[], EmulatedReader] = EmulatedReader,
    limits: ShellLimits = ShellLimits(),
) -> EmulatorServer:
    """Listen like a reader on host:port. Each connection starts from factory defaults (as after
    a reboot) with its own state machine, and its own tag source when ``source`` is a factory."""
    clock = clock_us or (lambda: int(time.time() * 1e6))
    current: list[tuple[asyncio.StreamWriter, EmulatedReader]] = []
    emulator = EmulatorServer(None)  # type: ignore[arg-type]

    async def on_client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        emulator.writers.add(writer)
        try:
            if current:  # one client at a time: the standard refusal, and the holder is told
                emulator.stats.refused_connections += 1
                holder_writer, holder = current[0]
                log.warning("emulator: refused a second client from %s", writer.get_extra_info("peername"))
                writer.write(llrp.encode_message(llrp.connection_event(1, clock(), 2)))
                holder_writer.write(llrp.encode_message(llrp.connection_event(holder._msg_id(), clock(), 4)))
                await asyncio.wait_for(writer.drain(), 1.0)
                return
            state = reader_factory()
            current.append((writer, state))
            emulator.stats.connections += 1
            own_source = source if hasattr(source, "take") else source()
            try:
                why = await serve_connection(reader, writer, state, own_source, clock, limits)
            except Exception:  # noqa: BLE001 - one connection's failure never stops the reader
                log.exception("emulator: connection failed")
                why = "emulator error"
            finally:
                current.clear()
                emulator.stats.refused_requests.update(state.refusals)
            emulator.stats.disconnects[why] += 1
            if why not in ("client closed", "connection lost"):
                log.warning("emulator: ended the connection: %s", why)
        except (ConnectionError, TimeoutError):
            pass
        finally:
            emulator.writers.discard(writer)
            writer.close()

    emulator.server = await asyncio.start_server(on_client, host, port)
    return emulator


def run_standalone(host: str, port: int, tags: int = 3, rate_hz: float = 30.0, flood_hz: float = 0.0) -> None:
    """``rfidnav sim reader``: a reader with static tags in view, for any LLRP client."""
    distances = (
        tuple([4.0, 12.0, 27.0, 35.0, 8.0, 18.0][:tags])
        if tags <= 6
        else tuple(float(d) for d in np.linspace(3, 40, tags))
    )
    key = secrets.token_bytes(32)
    first = TagFieldSource(distances_m=distances, rate_hz=rate_hz, velocity_key=key)

    def new_source() -> TagSource:  # each connection's reads start when it connects
        if flood_hz:
            return FloodSource(flood_hz)
        return TagFieldSource(distances_m=distances, rate_hz=rate_hz, velocity_key=key)

    async def main() -> None:
        server = await serve(host, port, new_source)
        print(
            f"LLRP reader emulator on {host}:{port}: "
            + (
                f"{flood_hz:.0f} reads/s flood"
                if flood_hz
                else f"{len(distances)} tags, velocity record in {first.epcs[0]}"
            )
            + "; Ctrl-C stops",
            flush=True,
        )
        try:
            await server.serve_forever()
        finally:
            server.kill()

    try:
        asyncio.run(main())
    except KeyboardInterrupt:
        pass
