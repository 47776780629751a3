"""LLRP messages: the type numbers, their fixed fields, encoding and decoding of whole frames, and
builders of what a client sends and what a reader answers."""

from __future__ import annotations

import struct
from dataclasses import dataclass

from rfidnav.services.reader_gateway.llrp.framing import HEADER, IMPINJ, VERSION, LLRPError
from rfidnav.services.reader_gateway.llrp.parameters import (
    TV,
    Impinj,
    P,
    Param,
    decode_fields,
    decode_params,
    encode_fields,
    encode_param,
    iter_params,
)


class Msg:
    GET_READER_CAPABILITIES = 1
    GET_READER_CONFIG = 2
    SET_READER_CONFIG = 3
    CLOSE_CONNECTION_RESPONSE = 4
    GET_READER_CAPABILITIES_RESPONSE = 11
    GET_READER_CONFIG_RESPONSE = 12
    SET_READER_CONFIG_RESPONSE = 13
    CLOSE_CONNECTION = 14
    ADD_ROSPEC = 20
    DELETE_ROSPEC = 21
    START_ROSPEC = 22
    STOP_ROSPEC = 23
    ENABLE_ROSPEC = 24
    DISABLE_ROSPEC = 25
    GET_ROSPECS = 26
    ADD_ROSPEC_RESPONSE = 30
    DELETE_ROSPEC_RESPONSE = 31
    START_ROSPEC_RESPONSE = 32
    STOP_ROSPEC_RESPONSE = 33
    ENABLE_ROSPEC_RESPONSE = 34
    DISABLE_ROSPEC_RESPONSE = 35
    GET_ROSPECS_RESPONSE = 36
    ADD_ACCESSSPEC = 40
    DELETE_ACCESSSPEC = 41
    ENABLE_ACCESSSPEC = 42
    DISABLE_ACCESSSPEC = 43
    GET_ACCESSSPECS = 44
    ADD_ACCESSSPEC_RESPONSE = 50
    DELETE_ACCESSSPEC_RESPONSE = 51
    ENABLE_ACCESSSPEC_RESPONSE = 52
    DISABLE_ACCESSSPEC_RESPONSE = 53
    GET_ACCESSSPECS_RESPONSE = 54
    GET_REPORT = 60
    RO_ACCESS_REPORT = 61
    KEEPALIVE = 62
    READER_EVENT_NOTIFICATION = 63
    ENABLE_EVENTS_AND_REPORTS = 64
    KEEPALIVE_ACK = 72
    ERROR_MESSAGE = 100
    CUSTOM_MESSAGE = 1023


RESPONSE_OF = {
    Msg.GET_READER_CAPABILITIES: Msg.GET_READER_CAPABILITIES_RESPONSE,
    Msg.GET_READER_CONFIG: Msg.GET_READER_CONFIG_RESPONSE,
    Msg.SET_READER_CONFIG: Msg.SET_READER_CONFIG_RESPONSE,
    Msg.ADD_ROSPEC: Msg.ADD_ROSPEC_RESPONSE,
    Msg.DELETE_ROSPEC: Msg.DELETE_ROSPEC_RESPONSE,
    Msg.START_ROSPEC: Msg.START_ROSPEC_RESPONSE,
    Msg.STOP_ROSPEC: Msg.STOP_ROSPEC_RESPONSE,
    Msg.ENABLE_ROSPEC: Msg.ENABLE_ROSPEC_RESPONSE,
    Msg.DISABLE_ROSPEC: Msg.DISABLE_ROSPEC_RESPONSE,
    Msg.GET_ROSPECS: Msg.GET_ROSPECS_RESPONSE,
    Msg.ADD_ACCESSSPEC: Msg.ADD_ACCESSSPEC_RESPONSE,
    Msg.DELETE_ACCESSSPEC: Msg.DELETE_ACCESSSPEC_RESPONSE,
    Msg.ENABLE_ACCESSSPEC: Msg.ENABLE_ACCESSSPEC_RESPONSE,
    Msg.DISABLE_ACCESSSPEC: Msg.DISABLE_ACCESSSPEC_RESPONSE,
    Msg.GET_ACCESSSPECS: Msg.GET_ACCESSSPECS_RESPONSE,
    Msg.CLOSE_CONNECTION: Msg.CLOSE_CONNECTION_RESPONSE,
}


# Message fixed fields before parameters (custom messages: vendor u32, subtype u8, then per subtype)
MESSAGE_FIELDS: dict[int, tuple[str, ...]] = {
    Msg.GET_READER_CAPABILITIES: ("u8",),
    Msg.GET_READER_CONFIG: ("u16", "u8", "u16", "u16"),  # antenna, requested data, GPI port, GPO port
    Msg.SET_READER_CONFIG: ("u8",),
    Msg.DELETE_ROSPEC: ("u32",),
    Msg.START_ROSPEC: ("u32",),
    Msg.STOP_ROSPEC: ("u32",),
    Msg.ENABLE_ROSPEC: ("u32",),
    Msg.DISABLE_ROSPEC: ("u32",),
    Msg.DELETE_ACCESSSPEC: ("u32",),
    Msg.ENABLE_ACCESSSPEC: ("u32",),
    Msg.DISABLE_ACCESSSPEC: ("u32",),
}
IMPINJ_MESSAGE_FIELDS = {Impinj.ENABLE_EXTENSIONS: ("u32",), Impinj.ENABLE_EXTENSIONS_RESPONSE: ()}


@dataclass(frozen=True)
class Message:
    type: int
    id: int = 0
    fields: tuple = ()
    params: tuple = ()
    vendor: int | None = None
    subtype: int | None = None

    def find(self, type_: int, subtype: int | None = None) -> Param | TV | None:
        return next(iter(iter_params(self.params, type_, subtype)), None)


# -- messages ----------------------------------------------------------------------------------
# Message types whose body is fixed fields (MESSAGE_FIELDS) then parameters; others stay raw.
# fmt: off
PARAMETER_MESSAGES = {
    1, 2, 3, 4, 11, 12, 13, 14, 20, 21, 22, 23, 24, 25, 26, 30, 31, 32, 33, 34, 35, 36,
    40, 41, 42, 43, 44, 50, 51, 52, 53, 54, 60, 61, 62, 63, 64, 72, 100,
}
# fmt: on


def encode_message(m: Message) -> bytes:
    if m.type == Msg.CUSTOM_MESSAGE:
        head = struct.pack(">IB", m.vendor, m.subtype)
        if m.vendor != IMPINJ or m.subtype not in IMPINJ_MESSAGE_FIELDS:
            body = head + (m.fields[0] if m.fields else b"")
        else:
            body = head + encode_fields(IMPINJ_MESSAGE_FIELDS[m.subtype], m.fields)
    elif m.type not in PARAMETER_MESSAGES:
        body = m.fields[0] if m.fields else b""
    else:
        body = encode_fields(MESSAGE_FIELDS.get(m.type, ()), m.fields)
    body += b"".join(map(encode_param, m.params))
    return HEADER.pack((VERSION << 10) | m.type, len(body) + HEADER.size, m.id) + body


def decode_message(data: bytes) -> Message:
    if len(data) < HEADER.size:
        raise LLRPError("shorter than an LLRP header")
    word, length, msg_id = HEADER.unpack_from(data, 0)
    if (word >> 10) & 0x7 != VERSION or word >> 13:
        raise LLRPError(f"unsupported LLRP version {(word >> 10) & 0x7}")
    if length != len(data):
        raise LLRPError(f"header says {length} bytes, frame has {len(data)}")
    kind = word & 0x3FF
    pos = HEADER.size
    if kind == Msg.CUSTOM_MESSAGE:
        if len(data) < pos + 5:
            raise LLRPError("custom message too short")
        vendor, subtype = struct.unpack_from(">IB", data, pos)
        spec = IMPINJ_MESSAGE_FIELDS.get(subtype, ()) if vendor == IMPINJ else ()
        fields, pos = decode_fields(spec, data, pos + 5, len(data))
        if vendor != IMPINJ or subtype not in IMPINJ_MESSAGE_FIELDS:
            return Message(kind, msg_id, (bytes(data[pos:]),), (), vendor, subtype)
        return Message(kind, msg_id, fields, decode_params(data, pos, len(data)), vendor, subtype)
    if kind not in PARAMETER_MESSAGES:
        return Message(kind, msg_id, (bytes(data[pos:]),))
    fields, pos = decode_fields(MESSAGE_FIELDS.get(kind, ()), data, pos, len(data))
    return Message(kind, msg_id, fields, decode_params(data, pos, len(data)))


# -- what a client sends -------------------------------------------------------------------------
def status(code: int = 0, text: str = "") -> Param:
    return Param(P.LLRP_STATUS, (code, text))


def status_of(m: Message) -> tuple[int, str]:
    st = m.find(P.LLRP_STATUS)
    return (st.fields[0], st.fields[1]) if isinstance(st, Param) and st.fields else (0, "")


def impinj_enable_extensions(msg_id: int) -> Message:
    return Message(Msg.CUSTOM_MESSAGE, msg_id, (0,), (), IMPINJ, Impinj.ENABLE_EXTENSIONS)


def get_reader_capabilities(msg_id: int) -> Message:
    return Message(Msg.GET_READER_CAPABILITIES, msg_id, (0,))  # 0: all capabilities


ROSPEC_EVENTS = 2  # EventNotificationState type of ROSpec start and end events


def set_reader_config(
    msg_id: int, reset: bool = True, keepalive_ms: int = 5000, events: tuple[int, ...] = ()
) -> Message:
    """Reset (optionally), periodic keepalives, and the reader event types to enable."""
    params: tuple[Param, ...] = (Param(P.KEEPALIVE_SPEC, (1, keepalive_ms)),)  # 1: periodic
    if events:
        states = tuple(Param(P.EVENT_NOTIFICATION_STATE, (kind, 0x80)) for kind in events)
        params += (Param(P.READER_EVENT_NOTIFICATION_SPEC, (), states),)
    return Message(Msg.SET_READER_CONFIG, msg_id, (0x80 if reset else 0,), params)


def simple(kind: int, msg_id: int, spec_id: int | None = None) -> Message:
    return Message(kind, msg_id, () if spec_id is None else (spec_id,))


def rospec(
    rospec_id: int,
    antennas: tuple[int, ...] = (0,),
    report_every_n: int = 1,
    phase: bool = True,
    peak_rssi: bool = True,
    doppler: bool = True,
    power_index: int | None = None,
    start: Param | None = None,
    stop: Param | None = None,
) -> Param:
    """A ROSpec that inventories until stopped and reports every read with what ranging needs.

    Start trigger Null (0) and START_ROSPEC sent explicitly: some readers ignore Immediate.
    ``power_index`` (an index of the reader's transmit power table) adds an AntennaConfiguration
    with an RFTransmitter for each antenna (0: all of them). ``start`` and ``stop`` replace the
    triggers (see ``attempt_rospec``).
    """
    boundary = Param(
        P.RO_BOUNDARY_SPEC,
        children=(start or Param(P.ROSPEC_START_TRIGGER, (0,)), stop or Param(P.ROSPEC_STOP_TRIGGER, (0, 0))),
    )
    configs = (
        ()
        if power_index is None
        else tuple(
            Param(P.ANTENNA_CONFIGURATION, (antenna,), (Param(P.RF_TRANSMITTER, (1, 1, power_index)),))
            for antenna in antennas
        )
    )
    inventory = Param(P.INVENTORY_PARAMETER_SPEC, (1, 1), configs)  # protocol 1: EPCglobal C1G2
    aispec = Param(P.AISPEC, (tuple(antennas),), (Param(P.AISPEC_STOP_TRIGGER, (0, 0)), inventory))
    # AntennaID, ChannelIndex, PeakRSSI, FirstSeenTimestamp, AccessSpecID: bits of the u16 selector
    selector_bits = (1 << 12) | (1 << 11) | (1 << 10) | (1 << 9) | (1 << 6)
    selector = Param(P.TAG_REPORT_CONTENT_SELECTOR, (selector_bits,), (Param(P.C1G2_EPC_MEMORY_SELECTOR, (0,)),))
    impinj = Param(
        P.CUSTOM,
        (),
        (
            Param(P.CUSTOM, (1 if phase else 0,), (), IMPINJ, Impinj.ENABLE_RF_PHASE_ANGLE),
            Param(P.CUSTOM, (1 if peak_rssi else 0,), (), IMPINJ, Impinj.ENABLE_PEAK_RSSI),
            Param(P.CUSTOM, (1 if doppler else 0,), (), IMPINJ, Impinj.ENABLE_RF_DOPPLER),
        ),
        IMPINJ,
        Impinj.TAG_REPORT_CONTENT_SELECTOR,
    )
    report = Param(P.RO_REPORT_SPEC, (2, report_every_n), (selector, impinj))  # 2: upon N tags or end of ROSpec
    return Param(P.ROSPEC, (rospec_id, 0, 0), (boundary, aispec, report))


def attempt_rospec(
    rospec_id: int,
    antennas: tuple[int, ...],
    duration_ms: int,
    period_ms: int,
    first_start_utc_us: int | None = None,
    power_index: int | None = None,
) -> Param:
    """Timed read attempts, scheduled by the reader itself: a Periodic start trigger (first at
    ``first_start_utc_us`` on the reader's UTC clock, or when enabled if None; then every
    ``period_ms``, 0: once) and a Duration stop trigger of ``duration_ms``. Each read is reported
    as it is made (N = 1). The reader's own timer, not a START_ROSPEC per attempt, so that the
    start does not wait on the host or the network (at 30 m/s 10 ms is 0.3 m of road)."""
    utc = () if first_start_utc_us is None else (Param(P.UTC_TIMESTAMP, (first_start_utc_us,)),)
    start = Param(P.ROSPEC_START_TRIGGER, (2,), (Param(P.PERIODIC_TRIGGER_VALUE, (0, period_ms), utc),))
    stop = Param(P.ROSPEC_STOP_TRIGGER, (1, duration_ms))
    return rospec(rospec_id, antennas, 1, power_index=power_index, start=start, stop=stop)


def add_rospec(msg_id: int, spec: Param) -> Message:
    return Message(Msg.ADD_ROSPEC, msg_id, (), (spec,))


def accessspec(
    accessspec_id: int, rospec_id: int, word_count: int, word_pointer: int = 0, op_spec_id: int = 1
) -> Param:
    """Read ``word_count`` words of user memory (bank 3) with every singulation."""
    # MB=1 (EPC bank), match, pointer 0, empty mask and data: matches every tag
    target = Param(P.C1G2_TARGET_TAG, (0x40 | 0x20, 0, (0, b""), (0, b"")))
    tag_spec = Param(P.C1G2_TAG_SPEC, (), (target,))
    read = Param(P.C1G2_READ, (op_spec_id, 0, 3 << 6, word_pointer, word_count))
    command = Param(P.ACCESS_COMMAND, (), (tag_spec, read))
    stop = Param(P.ACCESSSPEC_STOP_TRIGGER, (0, 0))  # 0: never stop
    report = Param(P.ACCESS_REPORT_SPEC, (1,))  # 1: with the RO report
    return Param(P.ACCESSSPEC, (accessspec_id, 0, 1, 0, rospec_id), (stop, command, report))


def add_accessspec(msg_id: int, spec: Param) -> Message:
    return Message(Msg.ADD_ACCESSSPEC, msg_id, (), (spec,))


# -- what a reader sends -------------------------------------------------------------------------
class Status:
    """LLRPStatus codes (LLRP 1.0.1 section 14.2.2.1)."""

    SUCCESS = 0
    PARAMETER_ERROR = 100
    FIELD_ERROR = 101
    UNEXPECTED_PARAMETER = 102
    MISSING_PARAMETER = 103
    DUPLICATE_PARAMETER = 104
    OVERFLOW_PARAMETER = 105
    OVERFLOW_FIELD = 106
    UNKNOWN_PARAMETER = 107
    UNKNOWN_FIELD = 108
    UNSUPPORTED_MESSAGE = 109
    UNSUPPORTED_VERSION = 110
    UNSUPPORTED_PARAMETER = 111
    DEVICE_ERROR = 401


def response(request: Message, code: int = 0, text: str = "") -> Message:
    if request.type == Msg.CUSTOM_MESSAGE:
        return Message(
            Msg.CUSTOM_MESSAGE, request.id, (), (status(code, text),), IMPINJ, Impinj.ENABLE_EXTENSIONS_RESPONSE
        )
    kind = RESPONSE_OF.get(request.type)
    if kind is None:
        return Message(
            Msg.ERROR_MESSAGE, request.id, (), (status(code or Status.UNSUPPORTED_MESSAGE, text or "unsupported"),)
        )
    return Message(kind, request.id, (), (status(code, text),))


@dataclass(frozen=True)
class ReaderIdentity:
    """What a reader says about itself in its capabilities (the emulator's defaults: an
    Impinj-like four-port reader; numbers a client may check, not claims about a product)."""

    antennas: int = 4
    gpis: int = 4
    gpos: int = 4
    manufacturer: int = IMPINJ  # IANA private enterprise number
    model: int = 2001002
    firmware: str = "rfidnav-emulator-1.0"
    max_rospecs: int = 8
    max_accessspecs: int = 8
    # (mode id, Miller M: 0 FM0 .. 3 M8, backscatter rate bps, PIE x1000, min Tari ns, max Tari ns)
    rf_modes: tuple[tuple[int, int, int, int, int, int], ...] = (
        (0, 0, 640_000, 1500, 6250, 6250),
        (1, 1, 640_000, 1500, 6250, 6250),
        (2, 2, 274_000, 2000, 20_000, 20_000),
        (3, 3, 170_600, 2000, 20_000, 20_000),
    )


class Capability:
    """GET_READER_CAPABILITIES RequestedData values."""

    ALL = 0
    GENERAL_DEVICE = 1
    LLRP = 2
    REGULATORY = 3
    AIR_PROTOCOL = 4


def capabilities_response(
    request: Message,
    hop_table_hz: tuple[float, ...],
    power_table_dbm: tuple[float, ...] = (),
    identity: ReaderIdentity = ReaderIdentity(),
) -> Message:
    """The answer to GET_READER_CAPABILITIES, with the sections its RequestedData asks for."""
    requested = request.fields[0] if request.fields else Capability.ALL
    if requested > Capability.AIR_PROTOCOL:
        return Message(
            Msg.GET_READER_CAPABILITIES_RESPONSE,
            request.id,
            (),
            (status(Status.FIELD_ERROR, f"RequestedData {requested} is not defined"),),
        )
    sections: list[Param] = []
    if requested in (Capability.ALL, Capability.GENERAL_DEVICE):
        antennas = range(1, identity.antennas + 1)
        sensitivity = (Param(P.RECEIVE_SENSITIVITY_TABLE_ENTRY, (1, 0)),)  # index 1: the reader's maximum
        per_antenna = tuple(Param(P.PER_ANTENNA_AIR_PROTOCOL, (a, b"\x01")) for a in antennas)  # C1G2
        gpio = Param(P.GPIO_CAPABILITIES, (identity.gpis, identity.gpos))
        flags = 0x8000 | 0x4000  # CanSetAntennaProperties, HasUTCClockCapability
        sections.append(
            Param(
                P.GENERAL_DEVICE_CAPABILITIES,
                (identity.antennas, flags, identity.manufacturer, identity.model, identity.firmware),
                sensitivity + (gpio,) + per_antenna,
            )
        )
    if requested in (Capability.ALL, Capability.LLRP):
        sections.append(
            Param(
                P.LLRP_CAPABILITIES,
                # flags: none of RF survey, buffer warning, client op specs, state-aware singulation,
                # event holding; 8 priority levels; ROSpecs, specs per ROSpec, InventoryParameterSpecs
                # per AISpec, AccessSpecs, OpSpecs per AccessSpec
                (0, 8, 0, identity.max_rospecs, 1, 1, identity.max_accessspecs, 1),
            )
        )
    if requested in (Capability.ALL, Capability.REGULATORY):
        table = Param(P.FREQUENCY_HOP_TABLE, (1, 0, tuple(int(round(f / 1000)) for f in hop_table_hz)))
        powers = tuple(
            Param(P.TRANSMIT_POWER_LEVEL_TABLE_ENTRY, (i + 1, int(round(dbm * 100))))
            for i, dbm in enumerate(power_table_dbm)
        )
        modes = tuple(
            # DR 64/3, M, PR-ASK forward link, multi-interrogator spectral mask, BDR, PIE, Tari min/max/step
            Param(P.UHF_C1G2_RF_MODE_TABLE_ENTRY, (mode, 0x80, m, 0, 2, bdr, pie, tari_min, tari_max, 0))
            for mode, m, bdr, pie, tari_min, tari_max in identity.rf_modes
        )
        band = Param(
            P.UHF_BAND_CAPABILITIES,
            (),
            powers + (Param(P.FREQUENCY_INFORMATION, (0x80,), (table,)), Param(P.UHF_C1G2_RF_MODE_TABLE, (), modes)),
        )
        sections.append(Param(P.REGULATORY_CAPABILITIES, (840, 1), (band,)))  # USA, FCC part 15
    if requested in (Capability.ALL, Capability.AIR_PROTOCOL):
        sections.append(Param(P.C1G2_LLRP_CAPABILITIES, (0, 1)))  # no block ops, one Select filter per query
    return Message(Msg.GET_READER_CAPABILITIES_RESPONSE, request.id, (), (status(), *sections))


def hop_table_hz(m: Message) -> tuple[float, ...]:
    """The first frequency hop table of a GET_READER_CAPABILITIES_RESPONSE, in Hz."""

    def walk(params):
        for p in params:
            if isinstance(p, Param):
                if p.type == P.FREQUENCY_HOP_TABLE:
                    return tuple(k * 1000.0 for k in p.fields[2])
                found = walk(p.children)
                if found:
                    return found
        return ()

    return walk(m.params)


def power_table_dbm(m: Message) -> dict[int, float]:
    """Transmit power table of a GET_READER_CAPABILITIES_RESPONSE: index -> dBm."""
    table: dict[int, float] = {}

    def walk(params) -> None:
        for p in params:
            if isinstance(p, Param):
                if p.type == P.TRANSMIT_POWER_LEVEL_TABLE_ENTRY:
                    table[p.fields[0]] = p.fields[1] / 100
                walk(p.children)

    walk(m.params)
    return table


def connection_event(msg_id: int, utc_us: int, status_code: int = 0) -> Message:
    data = Param(
        P.READER_EVENT_NOTIFICATION_DATA,
        (),
        (Param(P.UTC_TIMESTAMP, (utc_us,)), Param(P.CONNECTION_ATTEMPT_EVENT, (status_code,))),
    )
    return Message(Msg.READER_EVENT_NOTIFICATION, msg_id, (), (data,))
