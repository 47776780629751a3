"""The reader emulator against LLRP 1.0.1: what a conformant reader answers, its triggers and
reports, its refusals with the right status codes, one client at a time over TCP, and an
independent client (sllurp, in its own environment) running its inventory against it."""

from __future__ import annotations

import asyncio
import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rfidnav.services.reader_gateway import llrp
from rfidnav.services.reader_gateway.llrp import Message, Msg, P, Param, TagReport
from rfidnav.services.reader_gateway.llrp.messages import Status
from rfidnav.services.reader_gateway.llrp_client import ClientConfig, LLRPClient
from rfidnav.sim.emulated_reader import ConfigData, EmulatedReader, Event
from rfidnav.sim.reader_emulator import ShellLimits, TagFieldSource, serve

ROOT = Path(__file__).resolve().parents[1]
EPCS = ("300833b2ddd9014000000001", "300833b2ddd9014000000002", "e28011700000020000000003")


def read(t_us: int, epc: str = EPCS[0], antenna: int = 1, memory=(0x5601, 2, 3, 4, 5, 6, 7, 8)) -> TagReport:
    return TagReport(antenna, epc, t_us, 3, 1000, -5500, 12, list(memory) if memory is not None else None)


def ask(reader: EmulatedReader, m: Message, now_us: int = 0) -> tuple[Message, list[Message]]:
    """The response to ``m`` decoded, and every other frame it caused (reports, events)."""
    frames = [llrp.decode_message(f) for f in reader.handle(m, now_us)]
    answers = [f for f in frames if f.id == m.id and f.type not in (Msg.RO_ACCESS_REPORT,)]
    return (answers[0] if answers else None), [f for f in frames if f not in answers]  # type: ignore[return-value]


def code(reader: EmulatedReader, m: Message, now_us: int = 0) -> int:
    answer, _ = ask(reader, m, now_us)
    return llrp.status_of(answer)[0]


NULL_START = Param(P.ROSPEC_START_TRIGGER, (0,))
NULL_STOP = Param(P.ROSPEC_STOP_TRIGGER, (0, 0))
NULL_AI_STOP = Param(P.AISPEC_STOP_TRIGGER, (0, 0))


def rospec(
    spec_id: int = 7,
    start: Param = NULL_START,
    stop: Param = NULL_STOP,
    ai_stop: Param = NULL_AI_STOP,
    report: tuple[int, int] = (2, 1),
    priority: int = 0,
    antennas: tuple[int, ...] = (0,),
    extra: tuple = (),
) -> Message:
    boundary = Param(P.RO_BOUNDARY_SPEC, (), (start, stop))
    ai = Param(P.AISPEC, (antennas,), (ai_stop, Param(P.INVENTORY_PARAMETER_SPEC, (1, 1))))
    selector = Param(P.TAG_REPORT_CONTENT_SELECTOR, (1 << 12 | 1 << 9,), ())
    spec = Param(P.ROSPEC, (spec_id, priority, 0), (boundary, ai, *extra, Param(P.RO_REPORT_SPEC, report, (selector,))))
    return llrp.add_rospec(spec_id * 10, spec)


def reports(frames: list[Message]) -> list[Message]:
    return [f for f in frames if f.type == Msg.RO_ACCESS_REPORT]


def epcs_of(frames) -> list[str]:
    return [r.epc for f in frames for r in llrp.parse_tag_reports(llrp.encode_message(f))]


# -- what a client may ask -------------------------------------------------------------------------
def test_capabilities_carry_every_section_a_client_reads():
    reader = EmulatedReader()
    answer, _ = ask(reader, llrp.get_reader_capabilities(1))
    kinds = [p.type for p in answer.params]
    assert kinds == [
        P.LLRP_STATUS,
        P.GENERAL_DEVICE_CAPABILITIES,
        P.LLRP_CAPABILITIES,
        P.REGULATORY_CAPABILITIES,
        P.C1G2_LLRP_CAPABILITIES,
    ]
    general = answer.find(P.GENERAL_DEVICE_CAPABILITIES)
    assert general.fields[0] == 4 and general.fields[4].startswith("rfidnav")
    assert len([c for c in general.children if c.type == P.PER_ANTENNA_AIR_PROTOCOL]) == 4
    assert len(llrp.hop_table_hz(answer)) == 50 and len(llrp.power_table_dbm(answer)) == 91
    band = answer.find(P.REGULATORY_CAPABILITIES).find(P.UHF_BAND_CAPABILITIES)
    assert len(band.find(P.UHF_C1G2_RF_MODE_TABLE).children) == 4
    only, _ = ask(reader, Message(Msg.GET_READER_CAPABILITIES, 2, (1,)))
    assert [p.type for p in only.params] == [P.LLRP_STATUS, P.GENERAL_DEVICE_CAPABILITIES]
    assert code(reader, Message(Msg.GET_READER_CAPABILITIES, 3, (9,))) == Status.FIELD_ERROR


def test_reader_config_sections_and_what_set_reader_config_changes():
    reader = EmulatedReader()
    events = Param(P.READER_EVENT_NOTIFICATION_SPEC, (), (Param(P.EVENT_NOTIFICATION_STATE, (Event.ROSPEC, 0x80)),))
    setting = Message(
        Msg.SET_READER_CONFIG,
        1,
        (0,),
        (events, Param(P.KEEPALIVE_SPEC, (1, 1500)), Param(P.GPO_WRITE_DATA, (2, 0x80))),
    )
    assert code(reader, setting) == Status.SUCCESS
    answer, _ = ask(reader, Message(Msg.GET_READER_CONFIG, 2, (0, ConfigData.ALL, 0, 0)))
    kinds = {p.type for p in answer.params}
    assert {
        P.IDENTIFICATION, P.ANTENNA_PROPERTIES, P.ANTENNA_CONFIGURATION, P.READER_EVENT_NOTIFICATION_SPEC,
        P.RO_REPORT_SPEC, P.ACCESS_REPORT_SPEC, P.LLRP_CONFIGURATION_STATE_VALUE, P.KEEPALIVE_SPEC,
        P.GPI_PORT_CURRENT_STATE, P.GPO_WRITE_DATA, P.EVENTS_AND_REPORTS,
    } <= kinds  # fmt: skip
    assert answer.find(P.KEEPALIVE_SPEC).fields == (1, 1500)
    gpo = [p.fields for p in answer.params if p.type == P.GPO_WRITE_DATA]
    assert (2, 0x80) in gpo and (1, 0) in gpo
    one, _ = ask(reader, Message(Msg.GET_READER_CONFIG, 3, (2, ConfigData.ANTENNA_CONFIGURATION, 0, 0)))
    assert [p.type for p in one.params] == [P.LLRP_STATUS, P.ANTENNA_CONFIGURATION] and one.params[1].fields == (2,)
    # a parameter that does not belong is refused, and nothing of the message is applied
    bad = Message(Msg.SET_READER_CONFIG, 4, (0,), (Param(P.KEEPALIVE_SPEC, (1, 99)), Param(P.ROSPEC, (1, 0, 0))))
    assert code(reader, bad) == Status.UNEXPECTED_PARAMETER and reader.keepalive_ms == 1500
    assert code(reader, Message(Msg.GET_READER_CONFIG, 5, (9, 0, 0, 0))) == Status.FIELD_ERROR  # no antenna 9
    # factory reset empties the specs and restores the defaults
    assert code(reader, rospec()) == 0
    assert code(reader, llrp.set_reader_config(6, reset=True, keepalive_ms=0)) == 0
    assert reader.rospecs == {} and not reader.events[Event.ROSPEC]


@pytest.mark.parametrize(
    "request_, expected",
    [
        (rospec(spec_id=0), Status.FIELD_ERROR),  # ROSpecID 0 is reserved
        (
            llrp.add_rospec(1, Param(P.ROSPEC, (3, 0, 2), rospec().params[0].children)),
            Status.FIELD_ERROR,
        ),  # not added disabled
        (rospec(priority=9), Status.FIELD_ERROR),
        (llrp.add_rospec(1, Param(P.ROSPEC, (3, 0, 0), ())), Status.MISSING_PARAMETER),
        (rospec(start=Param(P.ROSPEC_START_TRIGGER, (2,))), Status.MISSING_PARAMETER),  # periodic, no period
        (rospec(start=Param(P.ROSPEC_START_TRIGGER, (7,))), Status.FIELD_ERROR),
        (rospec(ai_stop=Param(P.AISPEC_STOP_TRIGGER, (3, 0))), Status.MISSING_PARAMETER),  # no observation
        (rospec(antennas=(9,)), Status.FIELD_ERROR),
        (rospec(extra=(Param(P.LOOP_SPEC, raw=b"\x00\x00\x00\x01"),)), Status.UNSUPPORTED_PARAMETER),
        (rospec(extra=(rospec().params[0].children[1],)), Status.OVERFLOW_PARAMETER),  # two AISpecs
        (rospec(report=(5, 1)), Status.FIELD_ERROR),
        (llrp.simple(Msg.ENABLE_ROSPEC, 1, 99), Status.FIELD_ERROR),
        (llrp.simple(Msg.STOP_ROSPEC, 1, 99), Status.FIELD_ERROR),
        (Message(Msg.CUSTOM_MESSAGE, 1, (b"",), (), 4242, 1), Status.UNSUPPORTED_MESSAGE),
        (Message(99, 1, (b"",)), Status.UNSUPPORTED_MESSAGE),
    ],
)
def test_refusals_carry_the_llrp_status_code_and_are_counted(request_, expected):
    reader = EmulatedReader()
    assert code(reader, request_) == expected
    assert sum(reader.refusals.values()) == 1


def test_a_disabled_rospec_cannot_start_and_a_second_spec_id_is_refused():
    reader = EmulatedReader()
    assert code(reader, rospec()) == 0
    assert code(reader, llrp.simple(Msg.START_ROSPEC, 2, 7)) == Status.FIELD_ERROR  # still disabled
    assert code(reader, rospec()) == Status.FIELD_ERROR  # ROSpec 7 exists
    assert code(reader, llrp.simple(Msg.ENABLE_ROSPEC, 3, 7)) == 0 and reader.running is None  # Null start
    assert code(reader, llrp.simple(Msg.START_ROSPEC, 4, 7)) == 0 and reader.running == 7
    specs, _ = ask(reader, llrp.simple(Msg.GET_ROSPECS, 5))
    assert [p.fields[2] for p in specs.params if p.type == P.ROSPEC] == [2]  # reported Active


# -- triggers ----------------------------------------------------------------------------------
def test_immediate_start_and_duration_stop_with_rospec_events():
    reader = EmulatedReader()
    ask(reader, Message(Msg.SET_READER_CONFIG, 1, (0,), (Param(P.READER_EVENT_NOTIFICATION_SPEC, (), (
        Param(P.EVENT_NOTIFICATION_STATE, (Event.ROSPEC, 0x80)),)),)))  # fmt: skip
    ask(reader, rospec(start=Param(P.ROSPEC_START_TRIGGER, (1,)), stop=Param(P.ROSPEC_STOP_TRIGGER, (1, 200))))
    _, caused = ask(reader, llrp.simple(Msg.ENABLE_ROSPEC, 2, 7), 1_000_000)
    assert reader.running == 7
    started = [e for e in caused if e.type == Msg.READER_EVENT_NOTIFICATION]
    assert started and started[0].params[0].find(P.ROSPEC_EVENT).fields == (0, 7, 0)
    assert reader.advance(1_100_000, [read(1_050_000)]) and reader.running == 7
    out = [llrp.decode_message(f) for f in reader.advance(1_200_000, [])]
    assert reader.running is None  # 200 ms elapsed
    assert any(f.type == Msg.READER_EVENT_NOTIFICATION and f.params[0].find(P.ROSPEC_EVENT).fields[0] == 1 for f in out)


def test_periodic_start_runs_each_period():
    reader = EmulatedReader()
    start = Param(P.ROSPEC_START_TRIGGER, (2,), (Param(P.PERIODIC_TRIGGER_VALUE, (100, 500)),))
    ask(reader, rospec(start=start, stop=Param(P.ROSPEC_STOP_TRIGGER, (1, 50))))
    ask(reader, llrp.simple(Msg.ENABLE_ROSPEC, 2, 7), 0)
    active = []
    for t_ms in range(0, 1300, 10):
        reader.advance(t_ms * 1000, [])
        active.append(reader.running is not None)
    starts = [i * 10 for i in range(1, len(active)) if active[i] and not active[i - 1]]
    assert starts == [100, 600, 1100]
    assert sum(active) == 15  # 50 ms of each period, in 10 ms steps


def test_gpi_start_and_stop_triggers():
    reader = EmulatedReader()
    start = Param(P.ROSPEC_START_TRIGGER, (3,), (Param(P.GPI_TRIGGER_VALUE, (1, 0x80, 0)),))
    stop = Param(P.ROSPEC_STOP_TRIGGER, (2, 0), (Param(P.GPI_TRIGGER_VALUE, (1, 0, 5000)),))
    ask(reader, rospec(start=start, stop=stop))
    ask(reader, llrp.simple(Msg.ENABLE_ROSPEC, 2, 7))
    reader.set_gpi(1, True, 1000)
    assert reader.running == 7
    reader.set_gpi(1, False, 2000)
    assert reader.running is None
    reader.set_gpi(1, True, 3000)
    reader.advance(3000 + 5_000_000, [])  # the stop trigger's timeout
    assert reader.running is None


def test_aispec_tag_observation_loops_under_a_null_stop_and_ends_a_duration_rospec():
    looping = EmulatedReader()
    unique_two = Param(P.AISPEC_STOP_TRIGGER, (3, 0), (Param(P.TAG_OBSERVATION_TRIGGER, (3, 0, 2, 0, 0, 0)),))
    ask(looping, rospec(ai_stop=unique_two, report=(1, 0)))  # report at the end of each AISpec
    ask(looping, llrp.simple(Msg.ENABLE_ROSPEC, 2, 7))
    ask(looping, llrp.simple(Msg.START_ROSPEC, 3, 7))
    frames = [
        llrp.decode_message(f) for f in looping.advance(10_000, [read(1, EPCS[0]), read(2, EPCS[0]), read(3, EPCS[1])])
    ]
    assert epcs_of(reports(frames)) == [EPCS[0], EPCS[0], EPCS[1]] and looping.running == 7  # ran again
    once = EmulatedReader()
    ask(once, rospec(ai_stop=unique_two, stop=Param(P.ROSPEC_STOP_TRIGGER, (1, 60_000))))
    ask(once, llrp.simple(Msg.ENABLE_ROSPEC, 2, 7))
    ask(once, llrp.simple(Msg.START_ROSPEC, 3, 7))
    once.advance(10_000, [read(1, EPCS[0]), read(3, EPCS[1]), read(4, EPCS[2])])
    assert once.running is None  # the spec list ran to its end before the duration


def test_report_trigger_none_holds_reads_until_get_report():
    reader = EmulatedReader()
    ask(reader, rospec(report=(0, 0)))
    ask(reader, llrp.simple(Msg.ENABLE_ROSPEC, 2, 7))
    ask(reader, llrp.simple(Msg.START_ROSPEC, 3, 7))
    assert reader.advance(10_000, [read(1), read(2)]) == []
    _, caused = ask(reader, Message(Msg.GET_REPORT, 4))
    assert len(epcs_of(reports(caused))) == 2


def test_a_higher_priority_rospec_preempts():
    reader = EmulatedReader()
    ask(reader, rospec(spec_id=7, priority=3))
    ask(reader, rospec(spec_id=8, priority=1))
    for spec_id in (7, 8):
        ask(reader, llrp.simple(Msg.ENABLE_ROSPEC, 1, spec_id))
    ask(reader, llrp.simple(Msg.START_ROSPEC, 2, 7))
    ask(reader, llrp.simple(Msg.START_ROSPEC, 3, 8))
    assert reader.running == 8 and reader.rospecs[7].state == 1  # preempted: inactive
    assert code(reader, llrp.simple(Msg.START_ROSPEC, 4, 7)) == Status.FIELD_ERROR  # lower priority waits


def test_accessspec_target_filter_operation_count_and_memory_overrun():
    reader = EmulatedReader()
    ask(reader, rospec())
    ask(reader, llrp.simple(Msg.ENABLE_ROSPEC, 2, 7))
    # only tags whose EPC starts 0x3008 (EPC bank bit 32 on): read 4 words, twice, then the spec goes
    target = Param(P.C1G2_TARGET_TAG, (0x40 | 0x20, 32, (16, b"\xff\xff"), (16, b"\x30\x08")))
    spec = Param(
        P.ACCESSSPEC,
        (21, 0, 1, 0, 0),
        (
            Param(P.ACCESSSPEC_STOP_TRIGGER, (1, 2)),
            Param(
                P.ACCESS_COMMAND, (), (Param(P.C1G2_TAG_SPEC, (), (target,)), Param(P.C1G2_READ, (4, 0, 3 << 6, 2, 4)))
            ),
        ),
    )
    assert code(reader, llrp.add_accessspec(3, spec)) == 0
    ask(reader, llrp.simple(Msg.ENABLE_ACCESSSPEC, 4, 21))
    ask(reader, llrp.simple(Msg.START_ROSPEC, 5, 7))
    frames = [llrp.decode_message(f) for f in reader.advance(10_000, [read(1, EPCS[2]), read(2), read(3), read(4)])]
    parsed = [r for f in reports(frames) for r in llrp.parse_tag_reports(llrp.encode_message(f))]
    assert [r.user_memory for r in parsed] == [None, [3, 4, 5, 6], [3, 4, 5, 6], None]
    assert 21 not in reader.access  # deleted after its two operations
    # a read past the end of the tag's memory: result 4 (memory overrun), no words
    command = Param(P.ACCESS_COMMAND, (), (Param(P.C1G2_TAG_SPEC, (), ()), Param(P.C1G2_READ, (5, 0, 3 << 6, 6, 4))))
    overrun = Param(P.ACCESSSPEC, (22, 0, 1, 0, 0), (Param(P.ACCESSSPEC_STOP_TRIGGER, (0, 0)), command))
    ask(reader, llrp.add_accessspec(6, overrun))
    ask(reader, llrp.simple(Msg.ENABLE_ACCESSSPEC, 7, 22))
    [frame] = [llrp.decode_message(f) for f in reader.advance(20_000, [read(15_000)])]
    assert frame.params[0].find(P.C1G2_READ_OP_SPEC_RESULT).fields == (4, 5, ())
    assert code(reader, llrp.add_accessspec(8, Param(P.ACCESSSPEC, (23, 0, 1, 0, 0), ()))) == Status.MISSING_PARAMETER


# -- over TCP ------------------------------------------------------------------------------------
def _client(port: int, got: list, **kw) -> LLRPClient:
    config = dict(backoff_initial_s=0.05, backoff_max_s=0.2, silence_timeout_s=2.0, keepalive_ms=300)
    config.update(kw)
    return LLRPClient(ClientConfig("127.0.0.1", port, user_memory_words=8, **config), lambda r, t: got.extend(r))


async def _raw_until_closed(port: int, send: bytes = b"", timeout: float = 5.0) -> tuple[list[Message], float]:
    """Connect, send ``send``, collect what the reader says until it closes; and how long that took."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    started = time.monotonic()
    if send:
        writer.write(send)
    frames, buffer = [], llrp.FrameBuffer()
    try:
        while True:
            data = await asyncio.wait_for(reader.read(65536), timeout)
            if not data:
                break
            frames += [llrp.decode_message(f) for f in buffer.feed(data)]
    finally:
        writer.close()
    return frames, time.monotonic() - started


def _connection_status(frames: list[Message]) -> list[int]:
    return [
        e.fields[0]
        for f in frames
        if f.type == Msg.READER_EVENT_NOTIFICATION
        for e in f.params[0].children
        if e.type == P.CONNECTION_ATTEMPT_EVENT
    ]


def test_one_client_at_a_time_with_the_standard_refusal(unused_port):
    async def scenario():
        server = await serve("127.0.0.1", unused_port, TagFieldSource(rate_hz=60))
        got: list = []
        stop = asyncio.Event()
        holder = _client(unused_port, got)
        task = asyncio.create_task(holder.run(stop))
        await asyncio.sleep(0.7)
        frames, _ = await _raw_until_closed(unused_port)
        before = len(got)
        await asyncio.sleep(0.5)
        stop.set()
        await asyncio.wait_for(task, 5)
        server.kill()
        return server, holder, frames, before, len(got)

    server, holder, frames, before, after = asyncio.run(scenario())
    assert _connection_status(frames) == [2]  # "a client-initiated connection already exists"
    assert server.stats.refused_connections == 1 and server.stats.connections == 1
    assert holder.stats.intrusions == 1 and holder.stats.connections == 1  # told, and kept its session
    assert after > before + 10


def test_silent_clients_are_disconnected_and_big_or_deep_frames_refused(unused_port):
    limits = ShellLimits(idle_timeout_s=0.3)

    async def scenario():
        server = await serve("127.0.0.1", unused_port, TagFieldSource(rate_hz=60), limits=limits)
        idle, idle_s = await _raw_until_closed(unused_port)  # says nothing
        keepalive = llrp.encode_message(llrp.set_reader_config(1, reset=False, keepalive_ms=100))
        deaf, deaf_s = await _raw_until_closed(unused_port, keepalive)  # asks for keepalives, never answers
        huge = struct.pack(">HII", (1 << 10) | Msg.GET_READER_CAPABILITIES, 1 << 20, 3) + b"\x00" * 100
        _, huge_s = await _raw_until_closed(unused_port, huge)
        nested = b""
        for _ in range(200):
            nested = struct.pack(">HH", P.ROSPEC, 4 + len(nested)) + nested
        deep = struct.pack(">HII", (1 << 10) | Msg.ADD_ROSPEC, 10 + len(nested), 4) + nested
        then = llrp.encode_message(llrp.get_reader_capabilities(5)) + llrp.encode_message(
            llrp.simple(Msg.CLOSE_CONNECTION, 6)
        )
        answered, _ = await _raw_until_closed(unused_port, deep + then)
        server.kill()
        return server, (idle, idle_s), (deaf, deaf_s), huge_s, answered

    server, (idle, idle_s), (deaf, deaf_s), huge_s, answered = asyncio.run(scenario())
    assert _connection_status(idle) == [0] and 0.3 <= idle_s < 2.0
    assert sum(f.type == Msg.KEEPALIVE for f in deaf) >= 2 and deaf_s < 3.0
    assert huge_s < 1.0  # refused at its header, not after a megabyte
    kinds = [f.type for f in answered]
    assert Msg.ERROR_MESSAGE in kinds and Msg.GET_READER_CAPABILITIES_RESPONSE in kinds  # refused, then served
    assert Msg.CLOSE_CONNECTION_RESPONSE in kinds
    why = server.stats.disconnects
    assert why["idle"] == 1 and why["keepalives unanswered"] == 1 and why["unframeable bytes"] == 1
    assert server.stats.refused_requests["undecodable"] == 1


def test_reads_are_generated_for_the_connection_in_real_time(unused_port):
    """A client that connects after a pause gets reads from its own ROSpec on, never a backlog."""

    async def scenario():
        server = await serve("127.0.0.1", unused_port, TagFieldSource(rate_hz=60))
        sessions = []
        for _ in range(2):
            got: list = []
            stop = asyncio.Event()
            client = _client(unused_port, got)
            started_us = int(time.time() * 1e6)
            task = asyncio.create_task(client.run(stop))
            await asyncio.sleep(0.8)
            stop.set()
            await asyncio.wait_for(task, 5)
            sessions.append((started_us, got))
            await asyncio.sleep(1.5)  # nobody connected
        server.kill()
        return sessions

    for started_us, got in asyncio.run(scenario()):
        assert len(got) > 40
        assert min(r.first_seen_us for r in got) >= started_us
        assert max(r.first_seen_us for r in got) - min(r.first_seen_us for r in got) < 1_000_000


def _sllurp_python() -> Path | None:
    candidate = Path(os.environ.get("RFIDNAV_SLLURP_PYTHON", ROOT / ".venv-sllurp" / "bin" / "python"))
    return candidate if candidate.exists() else None


def test_sllurp_inventories_the_emulator_with_phase_rssi_channel_and_user_memory(unused_port):
    """sllurp 3.0.5 (GPL-3.0, its own environment: `make test` creates .venv-sllurp) runs its
    client against ``rfidnav sim reader``: capabilities, reader config, its Immediate-start ROSpec
    with a tag-observation AISpec, and an AccessSpec reading the velocity record."""
    python = _sllurp_python()
    if python is None:
        if os.environ.get("CI"):
            pytest.fail("sllurp's environment is missing: `make test` creates .venv-sllurp")
        pytest.skip("no .venv-sllurp (make .venv-sllurp/bin/.installed)")
    emulator = subprocess.Popen(
        [sys.executable, "-m", "rfidnav", "sim", "reader", "--port", str(unused_port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert "LLRP reader emulator" in emulator.stdout.readline()
        run = subprocess.run(
            [str(python), str(ROOT / "tests" / "independent" / "sllurp_inventory.py"), "127.0.0.1", str(unused_port),
             "3", "8"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    finally:
        emulator.terminate()
        _, emulator_log = emulator.communicate(timeout=10)
    lines = [json.loads(line) for line in run.stdout.splitlines() if line.startswith("{")]
    assert lines and lines[-1].get("summary"), run.stderr[-2000:]
    tags = lines[:-1]
    assert "STATE_INVENTORYING" in lines[-1]["states"] and len(tags) > 100, run.stderr[-2000:]
    assert all({"ImpinjRFPhaseAngle", "ImpinjPeakRSSI", "ChannelIndex", "AntennaID"} <= tag.keys() for tag in tags)
    memory = [tag["C1G2ReadOpSpecResult"] for tag in tags if "C1G2ReadOpSpecResult" in tag]
    assert memory and all(m["Result"] == 0 and m["ReadDataWordCount"] == 8 for m in memory)
    assert any(m["ReadData"].startswith("56") for m in memory)  # the velocity record's magic byte 'V'
    assert "Traceback" not in run.stderr and "refused" not in emulator_log, (run.stderr[-2000:], emulator_log[-2000:])


def test_tshark_decodes_emulator_and_gateway_traffic_without_malformed_packets(unused_port, tmp_path):
    """Wireshark's LLRP dissector (tshark, from Debian's packages) reads a live capture of the
    gateway's whole conversation with the emulator, of a second client asking for the
    configuration and specs, and of a third running a bumper reader's timed attempts (Periodic
    start with a UTCTimestamp, Duration stop, ROSpec events): nothing malformed, except reports
    carrying the Impinj Doppler parameter, which the dissector does not know (the capture is
    taken on loopback, as root)."""
    import shutil

    if shutil.which("tshark") is None or os.geteuid() != 0:
        if os.environ.get("CI"):
            pytest.fail("tshark (and root, to capture on loopback) are needed: .ci/run installs tshark")
        pytest.skip("needs tshark and root")
    capture = tmp_path / "llrp.pcapng"
    tshark = subprocess.Popen(
        ["tshark", "-i", "lo", "-f", f"tcp port {unused_port}", "-w", str(capture), "-q"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 20
        line = ""
        while "Capturing on" not in line and time.monotonic() < deadline:
            line = tshark.stderr.readline()
        assert "Capturing on" in line, line
        time.sleep(2.0)  # dumpcap says so a moment before its filter is live

        async def conversation():
            server = await serve("127.0.0.1", unused_port, TagFieldSource(rate_hz=60))
            got: list = []
            stop = asyncio.Event()
            task = asyncio.create_task(_client(unused_port, got).run(stop))  # stream 0: the gateway
            await asyncio.sleep(1.0)
            stop.set()
            await asyncio.wait_for(task, 5)
            requests = [  # stream 1: configuration, specs, and reports without Doppler
                Message(Msg.GET_READER_CONFIG, 1, (0, ConfigData.ALL, 0, 0)),
                llrp.add_rospec(2, llrp.rospec(9, (1,), 1, doppler=False)),
                llrp.simple(Msg.ENABLE_ROSPEC, 3, 9),
                llrp.simple(Msg.GET_ROSPECS, 4),
                llrp.impinj_enable_extensions(5),
                llrp.simple(Msg.START_ROSPEC, 6, 9),
            ]
            reader, writer = await asyncio.open_connection("127.0.0.1", unused_port)
            writer.write(b"".join(llrp.encode_message(m) for m in requests))
            await asyncio.sleep(0.6)
            writer.write(llrp.encode_message(llrp.simple(Msg.CLOSE_CONNECTION, 7)))
            frames, buffer = [], llrp.FrameBuffer()
            while data := await asyncio.wait_for(reader.read(65536), 5):
                frames += buffer.feed(data)
            writer.close()
            # stream 2: a bumper reader's timed attempt (Periodic start with a UTCTimestamp,
            # Duration stop) and the ROSpec events that bound it
            await asyncio.sleep(0.2)
            reader, writer = await asyncio.open_connection("127.0.0.1", unused_port)
            first_start = int(time.time() * 1e6) + 100_000
            writer.write(
                b"".join(
                    llrp.encode_message(m)
                    for m in (
                        llrp.set_reader_config(1, events=(llrp.ROSPEC_EVENTS,)),
                        llrp.add_rospec(2, llrp.attempt_rospec(10, (1,), 25, 50, first_start)),
                        llrp.simple(Msg.ENABLE_ROSPEC, 3, 10),
                    )
                )
            )
            await asyncio.sleep(0.4)
            writer.write(llrp.encode_message(llrp.simple(Msg.CLOSE_CONNECTION, 4)))
            timed, buffer = [], llrp.FrameBuffer()
            while data := await asyncio.wait_for(reader.read(65536), 5):
                timed += buffer.feed(data)
            writer.close()
            server.kill()
            return got, frames, timed, first_start

        got, frames, timed, first_start_us = asyncio.run(conversation())
        time.sleep(0.5)  # let the capture catch the last packets
    finally:
        tshark.terminate()
        tshark.wait(timeout=10)
    ours = sum(len(llrp.parse_tag_reports(f)) for f in frames if f[1] == Msg.RO_ACCESS_REPORT)
    fields = subprocess.run(
        ["tshark", "-r", str(capture), "-d", f"tcp.port=={unused_port},llrp", "-T", "fields", "-E", "occurrence=a",
         "-E", "aggregator=|", "-e", "tcp.stream", "-e", "llrp.type", "-e", "_ws.malformed",
         "-e", "llrp.param.phase_angle", "-e", "_ws.expert.message"],
        capture_output=True, text=True, timeout=60, check=True,
    ).stdout  # fmt: skip
    rows = [line.split("\t") for line in fields.splitlines() if line.split("\t")[1:2] != [""]]
    types = {(stream, int(t)) for stream, kinds, *_ in rows for t in kinds.split("|")}
    malformed = [(stream, kinds, expert) for stream, kinds, bad, _, expert in rows if bad]
    phases = [p for stream, _, _, angle, _ in rows if stream == "1" for p in angle.split("|") if p]
    assert got and ours > 10
    for kind in (Msg.GET_READER_CAPABILITIES_RESPONSE, Msg.SET_READER_CONFIG_RESPONSE, Msg.ADD_ROSPEC_RESPONSE,
                 Msg.ADD_ACCESSSPEC_RESPONSE, Msg.START_ROSPEC_RESPONSE, Msg.RO_ACCESS_REPORT,
                 Msg.READER_EVENT_NOTIFICATION):  # fmt: skip
        assert ("0", kind) in types, (kind, sorted(types))
    for kind in (Msg.GET_READER_CONFIG_RESPONSE, Msg.GET_ROSPECS_RESPONSE, Msg.RO_ACCESS_REPORT):
        assert ("1", kind) in types, (kind, sorted(types))
    for kind in (Msg.ADD_ROSPEC_RESPONSE, Msg.ENABLE_ROSPEC_RESPONSE, Msg.READER_EVENT_NOTIFICATION):
        assert ("2", kind) in types, (kind, sorted(types))
    starts = []  # the timed attempt's start events: on the planned UTC time, then every 50 ms
    for frame in timed:
        if ((frame[0] << 8) | frame[1]) & 0x3FF != Msg.READER_EVENT_NOTIFICATION:
            continue
        data = llrp.decode_message(frame).params[0]
        utc = next(llrp.iter_params(data.children, P.UTC_TIMESTAMP)).fields[0]
        starts += [utc for e in llrp.iter_params(data.children, P.ROSPEC_EVENT) if e.fields[:2] == (0, 10)]
    assert len(starts) >= 3 and [t - first_start_us for t in starts[:3]] == [0, 50_000, 100_000], starts
    # What tshark 4.0 flags, and why it is the dissector's gap, not our bytes:
    # - the Impinj Doppler parameter (14 bytes), a subtype it does not know: it decodes the 12 of
    #   the custom header only (only the gateway's stream asks for Doppler);
    # - Identification: it skips the ReaderID byte count that LLRP's u8v encoding carries (and
    #   that sllurp's decoder and Wireshark's current dissector source read).
    known = {
        (str(Msg.RO_ACCESS_REPORT), "Incorrect length of parameter: 12 bytes decoded, but 14 bytes claimed."),
        (str(Msg.GET_READER_CONFIG_RESPONSE), "Incorrect length of parameter: 13 bytes decoded, but 15 bytes claimed."),
    }
    unexplained = [
        (stream, kinds, message)
        for stream, kinds, experts in malformed
        for message in experts.split("|")
        if not message.startswith(("Connection ", "This frame"))  # TCP's notes, not LLRP's
        and not any((k, message) in known for k in kinds.split("|"))
    ]
    assert not unexplained, unexplained
    assert not [m for m in malformed if m[0] == "1" and str(Msg.RO_ACCESS_REPORT) in m[1]]  # no Doppler: clean
    assert len(phases) == ours  # tshark found every report's Impinj phase


def test_the_decode_benchmark_checks_both_decoders_agree_and_prints_the_ratio(capsys):
    """`python -m rfidnav.benchmarks.llrp_decode`: sllurp's decoder and rfidnav's read the same
    frames to the same first report, and the table carries all three decoders (figures not
    judged)."""
    if _sllurp_python() is None:
        if os.environ.get("CI"):
            pytest.fail("sllurp's environment is missing: `make test` creates .venv-sllurp")
        pytest.skip("no .venv-sllurp (make .venv-sllurp/bin/.installed)")
    from rfidnav.benchmarks import llrp_decode

    assert llrp_decode.main(["--seconds", "0.2", "--runs", "1"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| rfidnav") or "sllurp 3" in line]
    assert len(rows) == 3 and all(float(row.split("|")[2].replace(",", "")) > 100 for row in rows)
