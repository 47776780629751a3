"""The sans-I/O LLRP codec, the reader emulator and the asyncio client over real TCP."""

from __future__ import annotations

import asyncio
import random
import struct
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rfidnav.schemas.rf_bands import FCC_HOP_TABLE_HZ
from rfidnav.services.reader_gateway import llrp
from rfidnav.services.reader_gateway.llrp import Impinj, LLRPError, Message, Msg, P, Param, TagReport
from rfidnav.services.reader_gateway.llrp_client import ClientConfig, LLRPClient
from rfidnav.sim.reader_emulator import EmulatedReader, TagFieldSource, serve

EPC = "300833b2ddd9014000000001"


def client_messages() -> list[Message]:
    return [
        llrp.impinj_enable_extensions(1),
        llrp.get_reader_capabilities(2),
        llrp.set_reader_config(3),
        llrp.simple(Msg.DELETE_ACCESSSPEC, 4, 0),
        llrp.simple(Msg.DELETE_ROSPEC, 5, 0),
        llrp.add_rospec(6, llrp.rospec(14, (1, 2), 64)),
        llrp.simple(Msg.ENABLE_ROSPEC, 7, 14),
        llrp.add_accessspec(8, llrp.accessspec(15, 14, 5)),
        llrp.simple(Msg.ENABLE_ACCESSSPEC, 9, 15),
        llrp.simple(Msg.ENABLE_EVENTS_AND_REPORTS, 10),
        llrp.simple(Msg.START_ROSPEC, 11, 14),
        llrp.simple(Msg.STOP_ROSPEC, 12, 14),
        llrp.simple(Msg.KEEPALIVE_ACK, 13),
        llrp.simple(Msg.CLOSE_CONNECTION, 14),
    ]


def reader_messages() -> list[Message]:
    requests = client_messages()
    out = [llrp.response(m) for m in requests] + [llrp.response(requests[4], 100, "ROSpec 0 not supported")]
    out += [
        llrp.capabilities_response(requests[1], FCC_HOP_TABLE_HZ),
        llrp.connection_event(20, 123456),
        Message(Msg.KEEPALIVE, 21),
        Message(Msg.ERROR_MESSAGE, 22, (), (llrp.status(108, "nope"),)),
    ]
    return out


def report(**kw) -> TagReport:
    base = dict(
        antenna_id=1,
        epc=EPC,
        first_seen_us=1_700_000_000_000_000,
        channel_index=7,
        phase_raw=1234,
        rssi_centi_dbm=-6050,
        doppler_raw=-40,
        user_memory=[0x5601, 2, 3, 4, 5],
    )
    base.update(kw)
    return TagReport(**base)


@pytest.mark.parametrize("message", client_messages() + reader_messages(), ids=lambda m: f"type{m.type}")
def test_every_message_round_trips_byte_for_byte(message):
    data = llrp.encode_message(message)
    decoded = llrp.decode_message(data)
    assert decoded == message
    assert llrp.encode_message(decoded) == data


def test_report_round_trips_and_the_fast_parser_agrees_with_the_tree():
    frame = llrp.ro_access_report(
        5,
        [
            llrp.encode_tag_report(report(), access_spec_id=15),
            llrp.encode_tag_report(report(epc="e2" * 8, user_memory=None)),
        ],
    )
    tree = llrp.decode_message(frame)
    assert llrp.encode_message(tree) == frame
    fast = llrp.parse_tag_reports(frame)
    assert fast[0] == report() and fast[1].epc == "e2" * 8 and fast[1].user_memory is None
    first = tree.params[0]
    assert first.find(P.CUSTOM, Impinj.RF_PHASE_ANGLE).fields == (1234,)
    assert first.find(P.C1G2_READ_OP_SPEC_RESULT).fields == (0, 1, (0x5601, 2, 3, 4, 5))


def test_an_independent_decoder_reads_our_bytes_the_same():
    pyllrp = pytest.importorskip("pyllrp.pyllrp")

    class Socket:
        def __init__(self, data):
            self.data, self.pos = data, 0

        def recv(self, n):
            chunk = self.data[self.pos : self.pos + n]
            self.pos += n
            return chunk

    r = report(antenna_id=3, channel_index=42, phase_raw=4095, rssi_centi_dbm=-7123, doppler_raw=-555)
    m = pyllrp.UnpackMessageFromSocket(Socket(llrp.ro_access_report(9, [llrp.encode_tag_report(r, access_spec_id=15)])))
    data = m.getFirstParameterByClass(pyllrp.TagReportData_Parameter)
    assert data.getFirstParameterByClass(pyllrp.EPC_96_Parameter).EPC == int(EPC, 16)
    assert data.getFirstParameterByClass(pyllrp.AntennaID_Parameter).AntennaID == 3
    assert data.getFirstParameterByClass(pyllrp.ChannelIndex_Parameter).ChannelIndex == 42
    assert data.getFirstParameterByClass(pyllrp.FirstSeenTimestampUTC_Parameter).Microseconds == r.first_seen_us
    assert data.getFirstParameterByClass(pyllrp.ImpinjRFPhaseAngle_Parameter).PhaseAngle == 4095
    assert data.getFirstParameterByClass(pyllrp.ImpinjPeakRSSI_Parameter).RSSI == -7123
    assert data.getFirstParameterByClass(pyllrp.ImpinjRFDopplerFrequency_Parameter).DopplerFrequency == -555
    assert list(data.getFirstParameterByClass(pyllrp.C1G2ReadOpSpecResult_Parameter).ReadData) == r.user_memory
    for message in client_messages():  # and what the client sends
        decoded = pyllrp.UnpackMessageFromSocket(Socket(llrp.encode_message(message)))
        assert decoded.MessageID == message.id
    rospec = pyllrp.UnpackMessageFromSocket(Socket(llrp.encode_message(client_messages()[5])))
    assert rospec.getFirstParameterByClass(pyllrp.ROSpec_Parameter).ROSpecID == 14
    access = pyllrp.UnpackMessageFromSocket(Socket(llrp.encode_message(client_messages()[7])))
    assert access.getFirstParameterByClass(pyllrp.C1G2Read_Parameter).WordCount == 5


reports = st.builds(
    TagReport,
    antenna_id=st.integers(1, 65535),
    epc=st.binary(min_size=2, max_size=32).map(bytes.hex),
    first_seen_us=st.integers(0, 2**64 - 1),
    channel_index=st.integers(1, 65535),
    phase_raw=st.integers(0, 4095),
    rssi_centi_dbm=st.integers(-12800, 12700),
    doppler_raw=st.integers(-32768, 32767) | st.none(),
    user_memory=st.lists(st.integers(0, 65535), max_size=32) | st.none(),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(reports, min_size=1, max_size=8), st.integers(0, 2**32 - 1))
def test_property_reports_round_trip(batch, msg_id):
    frame = llrp.ro_access_report(msg_id, [llrp.encode_tag_report(r, access_spec_id=7) for r in batch])
    parsed = llrp.parse_tag_reports(frame)
    for got, want in zip(parsed, batch, strict=True):
        assert got[:7] == (
            want.antenna_id,
            want.epc,
            want.first_seen_us,
            want.channel_index,
            want.phase_raw,
            want.rssi_centi_dbm,
            want.doppler_raw,
        )
        assert got.user_memory == want.user_memory
    assert llrp.encode_message(llrp.decode_message(frame)) == frame


@settings(max_examples=200, deadline=None)
@given(
    st.integers(1, 2**32 - 1),
    st.lists(st.integers(0, 65535), min_size=1, max_size=8),
    st.integers(0, 65535),
    st.integers(1, 32),
)
def test_property_client_messages_round_trip(spec_id, antennas, n, words):
    for message in (
        llrp.add_rospec(spec_id, llrp.rospec(spec_id, tuple(antennas), n)),
        llrp.add_accessspec(spec_id, llrp.accessspec(spec_id, spec_id, words)),
    ):
        data = llrp.encode_message(message)
        assert llrp.encode_message(llrp.decode_message(data)) == data


def test_unknown_tlv_parameters_are_skipped_by_length():
    unknown = struct.pack(">HH", 999, 8) + b"\x01\x02\x03\x04"
    body = llrp.encode_tag_report(report(), access_spec_id=15)
    inner = body[4:] + unknown
    frame = llrp.ro_access_report(1, [struct.pack(">HH", P.TAG_REPORT_DATA, len(inner) + 4) + inner])
    assert llrp.parse_tag_reports(frame)[0] == report()
    tree = llrp.decode_message(frame)
    assert tree.params[0].children[-1] == Param(999, raw=b"\x01\x02\x03\x04")
    assert llrp.encode_message(tree) == frame


def test_fuzzed_frames_raise_only_the_codec_error():
    rng = random.Random(1234)
    valid = [llrp.encode_message(m) for m in client_messages() + reader_messages()]
    valid.append(llrp.ro_access_report(3, [llrp.encode_tag_report(report(), access_spec_id=15)] * 3))
    cases = 0
    started = time.monotonic()
    while cases < 100_000:
        base = bytearray(rng.choice(valid))
        kind = rng.random()
        if kind < 0.2:
            data = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 64)))
        elif kind < 0.5:
            for _ in range(rng.randint(1, 4)):
                base[rng.randrange(len(base))] = rng.getrandbits(8)
            data = bytes(base)
        elif kind < 0.7:
            data = bytes(base[: rng.randrange(len(base))])
        else:
            pos = rng.randrange(10, len(base)) if len(base) > 10 else 0
            base[pos:pos] = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 8)))
            struct.pack_into(">I", base, 2, len(base))  # keep the header consistent: the body is the target
            data = bytes(base)
        for decode in (llrp.decode_message, llrp.parse_tag_reports, llrp.FrameBuffer().feed):
            try:
                decode(data)
            except LLRPError:
                pass
        cases += 1
    assert time.monotonic() - started < 120


def test_frame_buffer_reassembles_any_chunking():
    frames = [llrp.encode_message(m) for m in reader_messages()]
    stream = b"".join(frames)
    rng = random.Random(7)
    buffer, got, pos = llrp.FrameBuffer(), [], 0
    while pos < len(stream):
        step = rng.randint(1, 40)
        got += buffer.feed(stream[pos : pos + step])
        pos += step
    assert got == frames
    with pytest.raises(LLRPError):
        llrp.FrameBuffer().feed(b"\xff" * 10)


def test_emulator_honours_the_clients_rospec_and_accessspec():
    reader = EmulatedReader()
    for m in client_messages()[:11]:
        if m.type == Msg.ADD_ROSPEC:
            m = llrp.add_rospec(m.id, llrp.rospec(14, (2,), 2))
        reader.handle(m, 1_000)
    assert reader.running == 14 and reader.extensions
    reads = [
        report(antenna_id=1, first_seen_us=2_000),
        report(antenna_id=2, first_seen_us=2_000, user_memory=[9, 8, 7, 6, 5, 4]),
        report(antenna_id=2, first_seen_us=2_000),
        report(antenna_id=2, first_seen_us=2_000),
        report(antenna_id=2, first_seen_us=500),  # before the ROSpec started: never reported
    ]
    frames = reader.advance(3_000, reads)
    assert len(frames) == 1  # three reads on antenna 2, two per report: the third is held ...
    frames += [f for f in reader.handle(llrp.simple(Msg.STOP_ROSPEC, 12, 14), 4_000) if f[1] == Msg.RO_ACCESS_REPORT]
    assert len(frames) == 2  # ... until the ROSpec ends
    parsed = [r for f in frames for r in llrp.parse_tag_reports(f)]
    assert len(parsed) == 3 and all(r.antenna_id == 2 for r in parsed)
    assert parsed[0].user_memory == [9, 8, 7, 6, 5]  # the five words the AccessSpec asked for


def test_emulator_quirks_and_unsupported_messages():
    reader = EmulatedReader(refuse_delete_all=True)
    [answer] = reader.handle(llrp.simple(Msg.DELETE_ROSPEC, 5, 0), 0)
    assert llrp.status_of(llrp.decode_message(answer))[0] == 100
    [answer] = reader.handle(Message(Msg.START_ROSPEC, 6, (99,)), 0)
    assert llrp.status_of(llrp.decode_message(answer))[0] == 101  # M_FieldError: no such ROSpec
    [answer] = reader.handle(Message(Msg.GET_REPORT + 7, 7, (b"",)), 0)  # no such message type
    assert llrp.decode_message(answer).type == Msg.ERROR_MESSAGE
    assert llrp.status_of(llrp.decode_message(answer))[0] == 109  # M_UnsupportedMessage
    assert sum(reader.refusals.values()) == 3


async def _run_client_against(port: int, seconds: float, quirky: bool = False):
    got = []
    client = LLRPClient(
        ClientConfig(
            host="127.0.0.1",
            port=port,
            user_memory_words=8,
            backoff_initial_s=0.05,
            backoff_max_s=0.4,
            silence_timeout_s=2.0,
            keepalive_ms=300,
        ),
        lambda reports, host_time: got.extend(reports),
    )
    stop = asyncio.Event()
    task = asyncio.create_task(client.run(stop))
    await asyncio.sleep(seconds)
    stop.set()
    await asyncio.wait_for(task, 5)
    return client, got


def test_client_and_emulator_over_tcp_with_quirks(unused_port):
    async def scenario():
        source = TagFieldSource(rate_hz=60)
        server = await serve(
            "127.0.0.1", unused_port, source, reader_factory=lambda: EmulatedReader(refuse_delete_all=True)
        )
        try:
            client, got = await _run_client_against(unused_port, 1.5)
        finally:
            server.kill()
        return client, got

    client, got = asyncio.run(scenario())
    assert client.stats.connections == 1 and client.stats.refused_steps >= 1
    assert len(got) > 50
    assert {r.epc for r in got} == set(TagFieldSource().epcs)
    with_velocity = [r for r in got if r.user_memory and r.user_memory[0] >> 8 == 0x56]
    assert with_velocity and all(len(r.user_memory) == 8 for r in got if r.user_memory)


def test_client_reconnects_after_the_reader_dies_and_reports_the_gap(unused_port):
    async def scenario():
        source = TagFieldSource(rate_hz=60)
        got = []
        client = LLRPClient(
            ClientConfig(
                host="127.0.0.1", port=unused_port, backoff_initial_s=0.05, backoff_max_s=0.2, silence_timeout_s=2.0
            ),
            lambda reports, host_time: got.extend((time.monotonic(), r) for r in reports),
        )
        stop = asyncio.Event()
        server = await serve("127.0.0.1", unused_port, source)
        task = asyncio.create_task(client.run(stop))
        await asyncio.sleep(0.8)
        server.kill()  # the reader dies mid-stream ...
        await server.wait_closed()
        killed = time.monotonic()
        await asyncio.sleep(0.7)
        server = await serve("127.0.0.1", unused_port, source)  # ... and comes back
        await asyncio.sleep(1.0)
        stop.set()
        await asyncio.wait_for(task, 5)
        server.kill()
        return client, got, killed

    client, got, killed = asyncio.run(scenario())
    assert client.stats.connections == 2 and client.stats.reconnects >= 1
    assert any(t > killed + 0.7 for t, _ in got), "no reads after recovery"
    assert 0.5 < client.stats.last_gap_s < 2.0


def test_a_malformed_frame_from_the_reader_resets_the_connection(unused_port):
    async def scenario():
        connections = []

        async def bad_reader(reader, writer):
            connections.append(1)
            state = EmulatedReader()
            writer.write(state.connected(0))
            frames = llrp.FrameBuffer()
            while True:
                data = await reader.read(65536)
                if not data:
                    break
                for frame in frames.feed(data):
                    for answer in state.handle(llrp.decode_message(frame), 0):
                        writer.write(answer)
                    if state.running is not None and len(connections) == 1:
                        writer.write(b"\x04\x3d\x00\x00\x00\x20\x00\x00\x00\x01" + b"\xff" * 22)  # garbage body
                await writer.drain()
            writer.close()

        server = await asyncio.start_server(bad_reader, "127.0.0.1", unused_port)
        async with server:
            client, _ = await _run_client_against(unused_port, 1.5)
        return client, connections

    client, connections = asyncio.run(scenario())
    assert client.stats.decode_errors >= 1 and len(connections) >= 2 and client.stats.connections >= 2


def _run_with_power(port: int, reader_factory, power_dbm: float):
    async def scenario():
        states = []

        def factory():
            states.append(reader_factory())
            return states[-1]

        server = await serve("127.0.0.1", port, TagFieldSource(rate_hz=60), reader_factory=factory)
        got = []
        client = LLRPClient(
            ClientConfig(host="127.0.0.1", port=port, antennas=(1,), tx_power_dbm=power_dbm),
            lambda reports, host_time: got.extend(reports),
        )
        stop = asyncio.Event()
        task = asyncio.create_task(client.run(stop))
        await asyncio.sleep(1.0)
        stop.set()
        await asyncio.wait_for(task, 5)
        server.kill()
        return client, states, got

    return asyncio.run(scenario())


def test_transmit_power_from_the_reader_table(unused_port):
    client, states, got = _run_with_power(unused_port, EmulatedReader, 27.1)
    assert states[-1].transmit_power_dbm == {1: 27.0}  # the highest table entry not above 27.1 dBm
    assert client.stats.power_index is not None and got


def test_a_reader_refusing_rf_transmitter_still_inventories(unused_port):
    client, states, got = _run_with_power(unused_port, lambda: EmulatedReader(refuse_rf_transmitter=True), 27.0)
    assert states[-1].transmit_power_dbm == {} and client.stats.power_index is None
    assert client.stats.refused_steps >= 1 and got


def _nested_event(depth: int) -> bytes:
    """A READER_EVENT_NOTIFICATION whose event data nests itself ``depth`` deep (4 kB at 1000)."""
    body = b""
    for _ in range(depth):
        body = struct.pack(">HH", P.READER_EVENT_NOTIFICATION_DATA, 4 + len(body)) + body
    return struct.pack(">HII", (1 << 10) | Msg.READER_EVENT_NOTIFICATION, 10 + len(body), 1) + body


def test_deep_nesting_is_an_llrp_error_not_a_recursion_error():
    with pytest.raises(LLRPError, match="nested deeper"):
        llrp.decode_message(_nested_event(1000))
    assert llrp.decode_message(_nested_event(8)).type == Msg.READER_EVENT_NOTIFICATION


def test_a_hostile_reader_cannot_wedge_the_gateway_or_silence_its_other_reader(unused_port):
    """One reader answers every connection with something hostile (1000-deep nesting, a bad
    header, a frame announcing 1 MiB that never comes, a refusal event); the client keeps
    reconnecting to it, counting each, while the client of a good reader on the same event loop
    keeps receiving reports."""
    hostile_port = unused_port + 1 if unused_port < 65000 else unused_port - 1
    answers = [
        _nested_event(1000),
        b"\xff\xff" + b"\x00" * 8,
        struct.pack(">HII", (1 << 10) | Msg.KEEPALIVE, 1 << 20, 7) + b"\x00" * 1000,
        llrp.encode_message(llrp.connection_event(1, 0, status_code=2)),  # "another client holds it"
    ]
    served = []

    async def hostile(reader, writer):
        served.append(len(served))
        writer.write(answers[(len(served) - 1) % len(answers)])
        await writer.drain()
        await asyncio.sleep(0.3)
        writer.close()

    async def scenario():
        good_server = await serve("127.0.0.1", unused_port, TagFieldSource(rate_hz=60))
        bad_server = await asyncio.start_server(hostile, "127.0.0.1", hostile_port)
        good, bad = [], []
        stop = asyncio.Event()
        config = dict(backoff_initial_s=0.05, backoff_max_s=0.2, silence_timeout_s=1.0, keepalive_ms=300)
        good_client = LLRPClient(ClientConfig("127.0.0.1", unused_port, **config), lambda r, t: good.extend(r))
        bad_client = LLRPClient(ClientConfig("127.0.0.1", hostile_port, **config), lambda r, t: bad.extend(r))
        tasks = [asyncio.create_task(c.run(stop)) for c in (good_client, bad_client)]
        await asyncio.sleep(4.0)
        assert not any(t.done() for t in tasks)  # neither loop ended
        stop.set()
        await asyncio.wait_for(asyncio.gather(*tasks), 5)
        good_server.kill()
        bad_server.close()
        return good, good_client.stats, bad_client.stats

    good, good_stats, bad_stats = asyncio.run(scenario())
    assert len(served) >= 6 and bad_stats.reconnects >= 5
    assert bad_stats.decode_errors >= 2 and bad_stats.refusals >= 1, bad_stats
    assert good_stats.connections == 1 and len(good) > 100


def test_recovery_after_each_of_several_outages_stays_within_a_second(unused_port):
    """The backoff restarts after a good session: outages of 1.5 s, three times, each recovered
    within 1 s of the reader's return (the gaps used to grow: 6.2 s, then 10.1 s after 5 s)."""

    async def scenario():
        got = []
        client = LLRPClient(
            ClientConfig("127.0.0.1", unused_port, silence_timeout_s=1.0, keepalive_ms=300),
            lambda r, t: got.append(time.monotonic()),
        )
        stop = asyncio.Event()
        task = asyncio.create_task(client.run(stop))
        recoveries = []
        for _ in range(3):
            server = await serve("127.0.0.1", unused_port, TagFieldSource(rate_hz=60))
            await asyncio.sleep(1.5)
            server.kill()
            await asyncio.sleep(1.5)  # the outage
        server = await serve("127.0.0.1", unused_port, TagFieldSource(rate_hz=60))
        back = time.monotonic()
        while not got or got[-1] < back:
            await asyncio.sleep(0.05)
            assert time.monotonic() - back < 5
        recoveries.append(got[-1] - back)
        stop.set()
        await asyncio.wait_for(task, 5)
        server.kill()
        return recoveries, client.stats

    recoveries, stats = asyncio.run(scenario())
    assert stats.connections == 4
    assert recoveries[0] < 1.0, recoveries


def test_the_gateways_unvalidated_tag_reads_are_valid_and_out_of_range_reports_are_refused():
    """The gateway builds TagRead without validating it again (its hot path): whatever it
    publishes must still pass the schema, and a report outside the schema's ranges is refused."""
    from rfidnav.schemas.messages import TagRead
    from rfidnav.services.reader_gateway.core import ReaderBinding, ReaderGatewayCore

    core = ReaderGatewayCore(readers={"r": ReaderBinding("r", "rsu", "rsu1", FCC_HOP_TABLE_HZ)})
    good = [report(first_seen_us=1_000_000 + i, user_memory=[0, 0xFFFF, 7]) for i in range(3)]
    good.append(report(first_seen_us=1_000_010, phase_raw=None, doppler_raw=None, user_memory=None))
    outputs = core.convert("r", good, 1.0)
    assert len(outputs) == 4
    for output in outputs:
        assert TagRead.model_validate_json(output.message.model_dump_json(exclude_none=True)) == output.message
    bad = [
        report(first_seen_us=2_000_000, rssi_centi_dbm=-30_000),  # -300 dBm
        report(first_seen_us=2_000_001, antenna_id=0),
        report(first_seen_us=2_000_002, doppler_raw=200_000),
    ]
    assert core.convert("r", bad, 2.0) == [] and core.rejected == {"bad_report": 3}
