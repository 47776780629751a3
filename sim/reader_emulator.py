"""An LLRP reader emulator: answers the conversation like an Impinj reader and streams reports.

``EmulatedReader`` is the pure state machine (decoded client messages in, frames out; tag reads
in, RO_ACCESS_REPORT frames out), honouring the client's own ROSpec (antennas, report batching,
content selector, Impinj phase/RSSI/Doppler switches) and AccessSpec (which user-memory words to
read). ``serve`` is the asyncio TCP shell; tag reads come from a ``TagSource``: the simulator's
RF model in the sim profile, or a small built-in field of tags for ``rfidnav sim reader``.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from rfidnav.schemas import velocity_block
from rfidnav.schemas.rf_bands import FCC_HOP_TABLE_HZ
from rfidnav.schemas.scenario import RfParams
from rfidnav.services.reader_gateway import llrp
from rfidnav.services.reader_gateway.llrp import IMPINJ, Impinj, Message, Msg, P, Param
from rfidnav.sim.rf import RoadsideLink

log = logging.getLogger("rfidnav.emulator")


@dataclass
class _ReportConfig:
    antennas: frozenset[int] = frozenset()  # empty: all
    every_n: int = 1
    phase: bool = False
    peak_rssi: bool = False
    doppler: bool = False


@dataclass
class _AccessConfig:
    access_spec_id: int
    op_spec_id: int
    word_pointer: int
    word_count: int
    enabled: bool = False


@dataclass
class EmulatedReader:
    hop_table_hz: tuple[float, ...] = FCC_HOP_TABLE_HZ
    refuse_delete_all: bool = False  # a quirk some readers have: DELETE_ROSPEC 0 is refused
    refuse_rf_transmitter: bool = False  # another: an RFTransmitter in the ROSpec is refused
    power_table_dbm: tuple[float, ...] = tuple(10.0 + 0.25 * i for i in range(91))  # 10 .. 32.5 dBm
    transmit_power_dbm: dict[int, float] = field(default_factory=dict)  # antenna -> set power
    extensions: bool = False
    rospecs: dict[int, tuple[_ReportConfig, bool]] = field(default_factory=dict)  # id -> (config, enabled)
    running: int | None = None
    access: dict[int, _AccessConfig] = field(default_factory=dict)
    keepalive_ms: int = 0
    _next_id: int = 1000
    _pending: list[bytes] = field(default_factory=list)

    def _msg_id(self) -> int:
        self._next_id += 1
        return self._next_id

    def connected(self, utc_us: int) -> bytes:
        return llrp.encode_message(llrp.connection_event(self._msg_id(), utc_us))

    def handle(self, m: Message) -> list[bytes]:
        """One client message -> the frames a reader answers with."""
        out = self._answer(m)
        return [llrp.encode_message(out)] if out is not None else []

    def _answer(self, m: Message) -> Message | None:
        if m.type == Msg.KEEPALIVE_ACK:
            return None
        if m.type == Msg.CUSTOM_MESSAGE and m.vendor == IMPINJ and m.subtype == Impinj.ENABLE_EXTENSIONS:
            self.extensions = True
            return llrp.response(m)
        if m.type == Msg.GET_READER_CAPABILITIES:
            return llrp.capabilities_response(m, self.hop_table_hz, self.power_table_dbm)
        if m.type == Msg.SET_READER_CONFIG:
            if m.fields and m.fields[0] & 0x80:
                self.rospecs.clear()
                self.access.clear()
                self.running = None
            spec = m.find(P.KEEPALIVE_SPEC)
            if isinstance(spec, Param) and spec.fields[0] == 1:
                self.keepalive_ms = spec.fields[1]
            return llrp.response(m)
        if m.type == Msg.ADD_ROSPEC:
            spec = m.find(P.ROSPEC)
            if not isinstance(spec, Param):
                return llrp.response(m, 101, "ADD_ROSPEC without a ROSpec")
            powers = self._transmit_powers(spec)
            if powers and self.refuse_rf_transmitter:
                return llrp.response(m, 101, "RFTransmitter not supported")
            if any(not 1 <= index <= len(self.power_table_dbm) for index in powers.values()):
                return llrp.response(m, 101, "TransmitPower index out of the table")
            self.transmit_power_dbm.update({a: self.power_table_dbm[i - 1] for a, i in powers.items()})
            self.rospecs[spec.fields[0]] = (self._report_config(spec), False)
            return llrp.response(m)
        if m.type in (Msg.ENABLE_ROSPEC, Msg.START_ROSPEC, Msg.DISABLE_ROSPEC, Msg.STOP_ROSPEC, Msg.DELETE_ROSPEC):
            spec_id = m.fields[0]
            if m.type == Msg.DELETE_ROSPEC and spec_id == 0:
                if self.refuse_delete_all:
                    return llrp.response(m, 100, "ROSpec 0 not supported")
                self.rospecs.clear()
                self.running = None
                return llrp.response(m)
            if spec_id not in self.rospecs:
                return llrp.response(m, 100, f"no ROSpec {spec_id}")
            config, enabled = self.rospecs[spec_id]
            if m.type == Msg.ENABLE_ROSPEC:
                self.rospecs[spec_id] = (config, True)
            elif m.type == Msg.START_ROSPEC:
                if not enabled:
                    return llrp.response(m, 100, "ROSpec not enabled")
                self.running = spec_id
            elif m.type in (Msg.STOP_ROSPEC, Msg.DISABLE_ROSPEC):
                self.running = None if self.running == spec_id else self.running
                if m.type == Msg.DISABLE_ROSPEC:
                    self.rospecs[spec_id] = (config, False)
            else:
                del self.rospecs[spec_id]
                self.running = None if self.running == spec_id else self.running
            return llrp.response(m)
        if m.type == Msg.ADD_ACCESSSPEC:
            spec = m.find(P.ACCESSSPEC)
            read = None
            if isinstance(spec, Param):
                command = spec.find(P.ACCESS_COMMAND)
                read = command.find(P.C1G2_READ) if isinstance(command, Param) else None
            if not isinstance(read, Param) or (read.fields[2] >> 6) != 3:
                return llrp.response(m, 100, "only C1G2Read of user memory is supported")
            assert isinstance(spec, Param)  # (the command was found inside it)
            op_spec_id, _, _, pointer, count = read.fields
            self.access[spec.fields[0]] = _AccessConfig(spec.fields[0], op_spec_id, pointer, count)
            return llrp.response(m)
        if m.type in (Msg.ENABLE_ACCESSSPEC, Msg.DELETE_ACCESSSPEC):
            spec_id = m.fields[0]
            if m.type == Msg.DELETE_ACCESSSPEC and spec_id == 0:
                self.access.clear()
            elif spec_id not in self.access:
                return llrp.response(m, 100, f"no AccessSpec {spec_id}")
            elif m.type == Msg.ENABLE_ACCESSSPEC:
                self.access[spec_id].enabled = True
            else:
                del self.access[spec_id]
            return llrp.response(m)
        if m.type == Msg.ENABLE_EVENTS_AND_REPORTS:
            return None  # no response is defined for it
        if m.type == Msg.CLOSE_CONNECTION:
            self.running = None
            return llrp.response(m)
        return Message(Msg.ERROR_MESSAGE, m.id, (), (llrp.status(108, f"message type {m.type} unsupported"),))

    @staticmethod
    def _transmit_powers(spec: Param) -> dict[int, int]:
        """antenna -> power table index, from the ROSpec's AntennaConfiguration parameters."""
        powers = {}
        ai = spec.find(P.AISPEC)
        inventory = ai.find(P.INVENTORY_PARAMETER_SPEC) if isinstance(ai, Param) else None
        for config in inventory.children if isinstance(inventory, Param) else ():
            if isinstance(config, Param) and config.type == P.ANTENNA_CONFIGURATION:
                transmitter = config.find(P.RF_TRANSMITTER)
                if isinstance(transmitter, Param):
                    powers[config.fields[0]] = transmitter.fields[2]
        return powers

    def _report_config(self, spec: Param) -> _ReportConfig:
        config = _ReportConfig()
        ai = spec.find(P.AISPEC)
        if isinstance(ai, Param):
            antennas = ai.fields[0]
            config.antennas = frozenset() if 0 in antennas else frozenset(antennas)
        report = spec.find(P.RO_REPORT_SPEC)
        if isinstance(report, Param):
            config.every_n = max(int(report.fields[1]), 1)
            impinj = report.find(P.CUSTOM, Impinj.TAG_REPORT_CONTENT_SELECTOR)
            if isinstance(impinj, Param):
                for child in impinj.children:
                    on = bool(child.fields and child.fields[0])
                    if child.subtype == Impinj.ENABLE_RF_PHASE_ANGLE:
                        config.phase = on
                    elif child.subtype == Impinj.ENABLE_PEAK_RSSI:
                        config.peak_rssi = on
                    elif child.subtype == Impinj.ENABLE_RF_DOPPLER:
                        config.doppler = on
        return config

    def reports(self, reads: list) -> list[bytes]:
        """Tag reads (with the tag's whole user memory) -> RO_ACCESS_REPORT frames per the ROSpec."""
        if self.running is None or not reads:
            return []
        config, _ = self.rospecs[self.running]
        access = next((a for a in self.access.values() if a.enabled), None)
        ext = self.extensions
        encoded = []
        for r in reads:
            if config.antennas and r.antenna_id not in config.antennas:
                continue
            memory = None
            if access is not None and r.user_memory is not None:
                words = list(r.user_memory[access.word_pointer : access.word_pointer + access.word_count])
                memory = words + [0] * (access.word_count - len(words))
            view = llrp.TagReport(
                r.antenna_id,
                r.epc,
                r.first_seen_us,
                r.channel_index,
                r.phase_raw,
                r.rssi_centi_dbm,
                r.doppler_raw,
                memory,
            )
            encoded.append(
                llrp.encode_tag_report(
                    view,
                    phase=ext and config.phase,
                    peak_rssi=ext and config.peak_rssi,
                    doppler=ext and config.doppler,
                    access_spec_id=None if access is None else access.access_spec_id,
                    op_spec_id=1 if access is None else access.op_spec_id,
                )
            )
        n = config.every_n
        return [llrp.ro_access_report(self._msg_id(), encoded[i : i + n]) for i in range(0, len(encoded), n)]

    def keepalive(self) -> bytes:
        return llrp.encode_message(Message(Msg.KEEPALIVE, self._msg_id()))


class TagSource(Protocol):
    def take(self, now_us: int) -> list: ...


@dataclass
class QueueTagSource:
    """Reads pushed by the simulator's world (its thread), taken by the emulator's report loop."""

    pending: deque = field(default_factory=deque)

    def push(self, reads: list) -> None:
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
        dt = (now_us - self._last_us) / 1e6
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


async def serve_connection(
    reader: asyncio.StreamReader,
    writer: asyncio.StreamWriter,
    state: EmulatedReader,
    source: TagSource,
    clock_us: Callable[[], int],
    report_period_s: float = 0.02,
) -> None:
    frames = llrp.FrameBuffer()
    writer.write(state.connected(clock_us()))
    await writer.drain()
    stop = asyncio.Event()

    async def stream() -> None:
        last_keepalive = time.monotonic()
        while not stop.is_set():
            await asyncio.sleep(report_period_s)
            for frame in state.reports(source.take(clock_us())):
                writer.write(frame)
            if state.keepalive_ms and time.monotonic() - last_keepalive > state.keepalive_ms / 1000:
                last_keepalive = time.monotonic()
                writer.write(state.keepalive())
            await writer.drain()

    task = asyncio.create_task(stream())
    try:
        while True:
            data = await reader.read(65536)
            if not data:
                break
            try:
                for frame in frames.feed(data):
                    for answer in state.handle(llrp.decode_message(frame)):
                        writer.write(answer)
            except llrp.LLRPError as exc:
                log.warning("emulator: malformed frame from client (%s); closing", exc)
                break
            await writer.drain()
    except (ConnectionError, asyncio.IncompleteReadError):
        pass
    finally:
        stop.set()
        task.cancel()
        try:
            await task
        except (asyncio.CancelledError, ConnectionError):
            pass
        writer.close()


@dataclass
class EmulatorServer:
    """A listening emulated reader; ``kill`` drops every connection the way a power cut would."""

    server: asyncio.base_events.Server
    writers: set = field(default_factory=set)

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
    source: TagSource,
    clock_us: Callable[[], int] | None = None,
    reader_factory: Callable[[], EmulatedReader] = EmulatedReader,
) -> EmulatorServer:
    """Listen like a reader on host:port (5084 is LLRP's port). One state machine per connection."""
    clock = clock_us or (lambda: int(time.time() * 1e6))
    writers: set = set()

    async def on_client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writers.add(writer)
        try:
            await serve_connection(reader, writer, reader_factory(), source, clock)
        finally:
            writers.discard(writer)

    return EmulatorServer(await asyncio.start_server(on_client, host, port), writers)


def run_standalone(host: str, port: int, tags: int = 3, rate_hz: float = 30.0, flood_hz: float = 0.0) -> None:
    """``rfidnav sim reader``: a reader with static tags in view, for any LLRP client."""
    distances = (
        tuple([4.0, 12.0, 27.0, 35.0, 8.0, 18.0][:tags])
        if tags <= 6
        else tuple(float(d) for d in np.linspace(3, 40, tags))
    )
    source: TagFieldSource | FloodSource = (
        FloodSource(flood_hz) if flood_hz else TagFieldSource(distances_m=distances, rate_hz=rate_hz)
    )

    async def main() -> None:
        server = await serve(host, port, source)
        print(
            f"LLRP reader emulator on {host}:{port}: "
            + (
                f"{flood_hz:.0f} reads/s flood"
                if isinstance(source, FloodSource)
                else f"{len(distances)} tags, velocity record in {source.epcs[0]}"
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
