"""Sans-I/O LLRP 1.0.1 codec: bytes in, messages out; messages in, bytes out. No sockets here.

Both directions (what a client sends and what a reader sends), TV and TLV parameters, custom
parameters and messages, and the Impinj extensions. Unknown TLV parameters are kept raw and
skipped by their length, so a reader newer than this table does not break the stream; an
unknown TV parameter cannot be skipped (TV has no length) and is a decode error. Every decode
failure raises ``LLRPError`` and nothing else.

Numbers are from ../shared/notes/llrp.md and the LLRP 1.0.1 parameter table.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass, field

VERSION = 1
HEADER = struct.Struct(">HII")
MAX_MESSAGE_BYTES = 1 << 20
IMPINJ = 25882


class LLRPError(ValueError):
    """Malformed or unsupported LLRP bytes."""


class Msg:
    GET_READER_CAPABILITIES = 1
    SET_READER_CONFIG = 3
    CLOSE_CONNECTION_RESPONSE = 4
    GET_READER_CAPABILITIES_RESPONSE = 11
    SET_READER_CONFIG_RESPONSE = 13
    CLOSE_CONNECTION = 14
    ADD_ROSPEC = 20
    DELETE_ROSPEC = 21
    START_ROSPEC = 22
    STOP_ROSPEC = 23
    ENABLE_ROSPEC = 24
    DISABLE_ROSPEC = 25
    ADD_ROSPEC_RESPONSE = 30
    DELETE_ROSPEC_RESPONSE = 31
    START_ROSPEC_RESPONSE = 32
    STOP_ROSPEC_RESPONSE = 33
    ENABLE_ROSPEC_RESPONSE = 34
    DISABLE_ROSPEC_RESPONSE = 35
    ADD_ACCESSSPEC = 40
    DELETE_ACCESSSPEC = 41
    ENABLE_ACCESSSPEC = 42
    ADD_ACCESSSPEC_RESPONSE = 50
    DELETE_ACCESSSPEC_RESPONSE = 51
    ENABLE_ACCESSSPEC_RESPONSE = 52
    RO_ACCESS_REPORT = 61
    KEEPALIVE = 62
    READER_EVENT_NOTIFICATION = 63
    ENABLE_EVENTS_AND_REPORTS = 64
    KEEPALIVE_ACK = 72
    ERROR_MESSAGE = 100
    CUSTOM_MESSAGE = 1023


RESPONSE_OF = {
    Msg.GET_READER_CAPABILITIES: Msg.GET_READER_CAPABILITIES_RESPONSE,
    Msg.SET_READER_CONFIG: Msg.SET_READER_CONFIG_RESPONSE,
    Msg.ADD_ROSPEC: Msg.ADD_ROSPEC_RESPONSE,
    Msg.DELETE_ROSPEC: Msg.DELETE_ROSPEC_RESPONSE,
    Msg.START_ROSPEC: Msg.START_ROSPEC_RESPONSE,
    Msg.STOP_ROSPEC: Msg.STOP_ROSPEC_RESPONSE,
    Msg.ENABLE_ROSPEC: Msg.ENABLE_ROSPEC_RESPONSE,
    Msg.DISABLE_ROSPEC: Msg.DISABLE_ROSPEC_RESPONSE,
    Msg.ADD_ACCESSSPEC: Msg.ADD_ACCESSSPEC_RESPONSE,
    Msg.DELETE_ACCESSSPEC: Msg.DELETE_ACCESSSPEC_RESPONSE,
    Msg.ENABLE_ACCESSSPEC: Msg.ENABLE_ACCESSSPEC_RESPONSE,
    Msg.CLOSE_CONNECTION: Msg.CLOSE_CONNECTION_RESPONSE,
}


class P:
    """Parameter type numbers."""

    ANTENNA_ID = 1
    FIRST_SEEN_UTC = 2
    FIRST_SEEN_UPTIME = 3
    LAST_SEEN_UTC = 4
    LAST_SEEN_UPTIME = 5
    PEAK_RSSI = 6
    CHANNEL_INDEX = 7
    TAG_SEEN_COUNT = 8
    ROSPEC_ID = 9
    INVENTORY_PARAMETER_SPEC_ID = 10
    C1G2_CRC = 11
    C1G2_PC = 12
    EPC_96 = 13
    SPEC_INDEX = 14
    ACCESSSPEC_ID = 16
    UTC_TIMESTAMP = 128
    GENERAL_DEVICE_CAPABILITIES = 137
    REGULATORY_CAPABILITIES = 143
    UHF_BAND_CAPABILITIES = 144
    FREQUENCY_INFORMATION = 146
    TRANSMIT_POWER_LEVEL_TABLE_ENTRY = 145
    FREQUENCY_HOP_TABLE = 147
    ROSPEC = 177
    RO_BOUNDARY_SPEC = 178
    ROSPEC_START_TRIGGER = 179
    ROSPEC_STOP_TRIGGER = 182
    AISPEC = 183
    AISPEC_STOP_TRIGGER = 184
    INVENTORY_PARAMETER_SPEC = 186
    ACCESSSPEC = 207
    ACCESSSPEC_STOP_TRIGGER = 208
    ACCESS_COMMAND = 209
    KEEPALIVE_SPEC = 220
    ANTENNA_CONFIGURATION = 222
    RF_TRANSMITTER = 224
    RO_REPORT_SPEC = 237
    TAG_REPORT_CONTENT_SELECTOR = 238
    ACCESS_REPORT_SPEC = 239
    TAG_REPORT_DATA = 240
    EPC_DATA = 241
    READER_EVENT_NOTIFICATION_DATA = 246
    CONNECTION_ATTEMPT_EVENT = 256
    LLRP_STATUS = 287
    C1G2_TAG_SPEC = 338
    C1G2_TARGET_TAG = 339
    C1G2_READ = 341
    C1G2_EPC_MEMORY_SELECTOR = 348
    C1G2_READ_OP_SPEC_RESULT = 349
    CUSTOM = 1023


class Impinj:
    ENABLE_EXTENSIONS = 21
    ENABLE_EXTENSIONS_RESPONSE = 22
    TAG_REPORT_CONTENT_SELECTOR = 50
    ENABLE_RF_PHASE_ANGLE = 52
    ENABLE_PEAK_RSSI = 53
    RF_PHASE_ANGLE = 56
    PEAK_RSSI = 57
    ENABLE_RF_DOPPLER = 67
    RF_DOPPLER = 68


TV_SIZES = {
    1: 2,
    2: 8,
    3: 8,
    4: 8,
    5: 8,
    6: 1,
    7: 2,
    8: 2,
    9: 4,
    10: 2,
    11: 2,
    12: 2,
    13: 12,
    14: 2,
    15: 2,
    16: 4,
    17: 2,
    18: 4,
    19: 2,
    20: 2,
}
_TV_FORMATS = {2: "H", 8: "Q", 1: "b", 4: "I", 12: "12s"}

# Fixed fields of TLV parameters, decoded before any sub-parameters.
# u8 u16 u32 u64 s16 | u16v: u16 count + u16 items | u32v | utf8v: u16 length + text | bitv: u16 bit
# count + bytes | rest: all remaining bytes (leaf parameters whose body we keep opaque)
FIELDS: dict[int, tuple[str, ...]] = {
    P.UTC_TIMESTAMP: ("u64",),
    P.REGULATORY_CAPABILITIES: ("u16", "u16"),
    P.UHF_BAND_CAPABILITIES: (),
    P.TRANSMIT_POWER_LEVEL_TABLE_ENTRY: ("u16", "s16"),
    P.FREQUENCY_INFORMATION: ("u8",),
    P.FREQUENCY_HOP_TABLE: ("u8", "u8", "u32v"),
    P.GENERAL_DEVICE_CAPABILITIES: ("rest",),
    P.ROSPEC: ("u32", "u8", "u8"),
    P.RO_BOUNDARY_SPEC: (),
    P.ROSPEC_START_TRIGGER: ("u8",),
    P.ROSPEC_STOP_TRIGGER: ("u8", "u32"),
    P.AISPEC: ("u16v",),
    P.AISPEC_STOP_TRIGGER: ("u8", "u32"),
    P.INVENTORY_PARAMETER_SPEC: ("u16", "u8"),
    P.ACCESSSPEC: ("u32", "u16", "u8", "u8", "u32"),
    P.ACCESSSPEC_STOP_TRIGGER: ("u8", "u16"),
    P.ACCESS_COMMAND: (),
    P.KEEPALIVE_SPEC: ("u8", "u32"),
    P.ANTENNA_CONFIGURATION: ("u16",),
    P.RF_TRANSMITTER: ("u16", "u16", "u16"),
    P.RO_REPORT_SPEC: ("u8", "u16"),
    P.TAG_REPORT_CONTENT_SELECTOR: ("u16",),
    P.ACCESS_REPORT_SPEC: ("u8",),
    P.TAG_REPORT_DATA: (),
    P.EPC_DATA: ("bitv",),
    P.READER_EVENT_NOTIFICATION_DATA: (),
    P.CONNECTION_ATTEMPT_EVENT: ("u16",),
    P.LLRP_STATUS: ("u16", "utf8v"),
    P.C1G2_TAG_SPEC: (),
    P.C1G2_TARGET_TAG: ("rest",),
    P.C1G2_READ: ("u16", "u32", "u8", "u16", "u16"),
    P.C1G2_EPC_MEMORY_SELECTOR: ("u8",),
    P.C1G2_READ_OP_SPEC_RESULT: ("u8", "u16", "u16v"),
}
# Impinj custom parameters: subtype -> fields (after vendor and subtype)
IMPINJ_FIELDS: dict[int, tuple[str, ...]] = {
    Impinj.TAG_REPORT_CONTENT_SELECTOR: (),
    Impinj.ENABLE_RF_PHASE_ANGLE: ("u16",),
    Impinj.ENABLE_PEAK_RSSI: ("u16",),
    Impinj.ENABLE_RF_DOPPLER: ("u16",),
    Impinj.RF_PHASE_ANGLE: ("u16",),
    Impinj.PEAK_RSSI: ("s16",),
    Impinj.RF_DOPPLER: ("s16",),
}
# Message fixed fields before parameters (custom messages: vendor u32, subtype u8, then per subtype)
MESSAGE_FIELDS: dict[int, tuple[str, ...]] = {
    Msg.GET_READER_CAPABILITIES: ("u8",),
    Msg.SET_READER_CONFIG: ("u8",),
    Msg.DELETE_ROSPEC: ("u32",),
    Msg.START_ROSPEC: ("u32",),
    Msg.STOP_ROSPEC: ("u32",),
    Msg.ENABLE_ROSPEC: ("u32",),
    Msg.DISABLE_ROSPEC: ("u32",),
    Msg.DELETE_ACCESSSPEC: ("u32",),
    Msg.ENABLE_ACCESSSPEC: ("u32",),
}
IMPINJ_MESSAGE_FIELDS = {Impinj.ENABLE_EXTENSIONS: ("u32",), Impinj.ENABLE_EXTENSIONS_RESPONSE: ()}
_SCALAR = {
    "u8": struct.Struct(">B"),
    "u16": struct.Struct(">H"),
    "u32": struct.Struct(">I"),
    "u64": struct.Struct(">Q"),
    "s16": struct.Struct(">h"),
}


@dataclass(frozen=True)
class TV:
    type: int
    value: int | bytes


@dataclass(frozen=True)
class Param:
    type: int
    fields: tuple = ()
    children: tuple = ()
    vendor: int | None = None
    subtype: int | None = None
    raw: bytes | None = None  # an unknown parameter, kept as it came

    def find(self, type_: int, subtype: int | None = None) -> Param | TV | None:
        return next(iter(iter_params(self.children, type_, subtype)), None)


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


def iter_params(params, type_: int, subtype: int | None = None) -> Iterator[Param | TV]:
    for p in params:
        if p.type == type_ and (subtype is None or getattr(p, "subtype", None) == subtype):
            yield p


# -- fields ------------------------------------------------------------------------------------
def _decode_fields(spec: tuple[str, ...], body: bytes, pos: int, end: int) -> tuple[tuple, int]:
    values = []
    try:
        for kind in spec:
            if kind in _SCALAR:
                s = _SCALAR[kind]
                if pos + s.size > end:
                    raise LLRPError("field runs past its parameter")
                values.append(s.unpack_from(body, pos)[0])
                pos += s.size
            elif kind in ("u16v", "u32v"):
                (count,) = struct.unpack_from(">H", body, pos)
                size = 2 if kind == "u16v" else 4
                if pos + 2 + count * size > end:
                    raise LLRPError("array runs past its parameter")
                values.append(tuple(struct.unpack_from(f">{count}{'H' if size == 2 else 'I'}", body, pos + 2)))
                pos += 2 + count * size
            elif kind == "utf8v":
                (count,) = struct.unpack_from(">H", body, pos)
                if pos + 2 + count > end:
                    raise LLRPError("string runs past its parameter")
                values.append(body[pos + 2 : pos + 2 + count].decode("utf-8", errors="replace"))
                pos += 2 + count
            elif kind == "bitv":
                (bits,) = struct.unpack_from(">H", body, pos)
                size = (bits + 7) // 8
                if pos + 2 + size > end:
                    raise LLRPError("bit field runs past its parameter")
                values.append((bits, bytes(body[pos + 2 : pos + 2 + size])))
                pos += 2 + size
            elif kind == "rest":
                values.append(bytes(body[pos:end]))
                pos = end
    except struct.error as exc:
        raise LLRPError(f"truncated field: {exc}") from None
    return tuple(values), pos


def _encode_fields(spec: tuple[str, ...], values: tuple) -> bytes:
    if len(spec) != len(values):
        raise LLRPError(f"expected {len(spec)} fields, got {len(values)}")
    out = bytearray()
    for kind, value in zip(spec, values):
        if kind in _SCALAR:
            out += _SCALAR[kind].pack(value)
        elif kind == "u16v":
            out += struct.pack(f">H{len(value)}H", len(value), *value)
        elif kind == "u32v":
            out += struct.pack(f">H{len(value)}I", len(value), *value)
        elif kind == "utf8v":
            data = value.encode()
            out += struct.pack(">H", len(data)) + data
        elif kind == "bitv":
            bits, data = value
            out += struct.pack(">H", bits) + data
        elif kind == "rest":
            out += value
    return bytes(out)


# -- parameters --------------------------------------------------------------------------------
def decode_params(body: bytes, pos: int, end: int) -> tuple:
    params = []
    while pos < end:
        first = body[pos]
        if first & 0x80:
            kind = first & 0x7F
            size = TV_SIZES.get(kind)
            if size is None:
                raise LLRPError(f"unknown TV parameter {kind}: cannot be skipped")
            if pos + 1 + size > end:
                raise LLRPError(f"TV parameter {kind} runs past its container")
            raw = body[pos + 1 : pos + 1 + size]
            fmt = _TV_FORMATS[size]
            value = struct.unpack(">" + fmt, raw)[0] if fmt != "12s" else bytes(raw)
            if kind == P.PEAK_RSSI:
                value = struct.unpack(">b", raw)[0]
            params.append(TV(kind, value))
            pos += 1 + size
            continue
        if pos + 4 > end:
            raise LLRPError("truncated TLV header")
        type_word, length = struct.unpack_from(">HH", body, pos)
        kind = type_word & 0x3FF
        if type_word >> 10:
            raise LLRPError(f"TLV {kind} has reserved bits set")
        if length < 4 or pos + length > end:
            raise LLRPError(f"TLV {kind} length {length} does not fit its container")
        params.append(_decode_tlv(kind, body, pos + 4, pos + length))
        pos += length
    return tuple(params)


def _decode_tlv(kind: int, body: bytes, start: int, end: int) -> Param:
    if kind == P.CUSTOM:
        if start + 8 > end:
            raise LLRPError("custom parameter too short")
        vendor, subtype = struct.unpack_from(">II", body, start)
        spec = IMPINJ_FIELDS.get(subtype) if vendor == IMPINJ else None
        if spec is None:
            return Param(kind, vendor=vendor, subtype=subtype, raw=bytes(body[start + 8 : end]))
        fields, pos = _decode_fields(spec, body, start + 8, end)
        return Param(kind, fields, decode_params(body, pos, end), vendor, subtype)
    spec = FIELDS.get(kind)
    if spec is None:
        return Param(kind, raw=bytes(body[start:end]))  # unknown: skipped by its length, kept raw
    fields, pos = _decode_fields(spec, body, start, end)
    return Param(kind, fields, decode_params(body, pos, end))


def encode_param(p: Param | TV) -> bytes:
    if isinstance(p, TV):
        size = TV_SIZES[p.type]
        if p.type == P.EPC_96:
            value = p.value if isinstance(p.value, bytes) else int(p.value).to_bytes(12, "big")
            return bytes([0x80 | p.type]) + value
        fmt = ">b" if p.type == P.PEAK_RSSI else ">" + _TV_FORMATS[size]
        return bytes([0x80 | p.type]) + struct.pack(fmt, p.value)
    if p.type == P.CUSTOM:
        head = struct.pack(">II", p.vendor, p.subtype)
        if p.raw is not None:
            body = head + p.raw
        else:
            body = head + _encode_fields(IMPINJ_FIELDS[p.subtype], p.fields) + b"".join(map(encode_param, p.children))
    elif p.raw is not None:
        body = p.raw
    else:
        body = _encode_fields(FIELDS[p.type], p.fields) + b"".join(map(encode_param, p.children))
    return struct.pack(">HH", p.type, len(body) + 4) + body


# -- messages ----------------------------------------------------------------------------------
# Message types whose body is fixed fields (MESSAGE_FIELDS) then parameters; others stay raw.
PARAMETER_MESSAGES = {
    1,
    3,
    4,
    11,
    13,
    14,
    20,
    21,
    22,
    23,
    24,
    25,
    30,
    31,
    32,
    33,
    34,
    35,
    40,
    41,
    42,
    50,
    51,
    52,
    61,
    62,
    63,
    64,
    72,
    100,
}


def encode_message(m: Message) -> bytes:
    if m.type == Msg.CUSTOM_MESSAGE:
        head = struct.pack(">IB", m.vendor, m.subtype)
        if m.vendor != IMPINJ or m.subtype not in IMPINJ_MESSAGE_FIELDS:
            body = head + (m.fields[0] if m.fields else b"")
        else:
            body = head + _encode_fields(IMPINJ_MESSAGE_FIELDS[m.subtype], m.fields)
    elif m.type not in PARAMETER_MESSAGES:
        body = m.fields[0] if m.fields else b""
    else:
        body = _encode_fields(MESSAGE_FIELDS.get(m.type, ()), m.fields)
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
        fields, pos = _decode_fields(spec, data, pos + 5, len(data))
        if vendor != IMPINJ or subtype not in IMPINJ_MESSAGE_FIELDS:
            return Message(kind, msg_id, (bytes(data[pos:]),), (), vendor, subtype)
        return Message(kind, msg_id, fields, decode_params(data, pos, len(data)), vendor, subtype)
    if kind not in PARAMETER_MESSAGES:
        return Message(kind, msg_id, (bytes(data[pos:]),))
    fields, pos = _decode_fields(MESSAGE_FIELDS.get(kind, ()), data, pos, len(data))
    return Message(kind, msg_id, fields, decode_params(data, pos, len(data)))


@dataclass
class FrameBuffer:
    """Byte stream -> complete LLRP frames. A header that cannot be right raises LLRPError."""

    _buffer: bytearray = field(default_factory=bytearray)

    def feed(self, data: bytes) -> list[bytes]:
        self._buffer += data
        frames = []
        while len(self._buffer) >= HEADER.size:
            word, length, _ = HEADER.unpack_from(self._buffer, 0)
            if (word >> 10) & 0x7 != VERSION or word >> 13:
                raise LLRPError(f"bad LLRP header word 0x{word:04x}")
            if not HEADER.size <= length <= MAX_MESSAGE_BYTES:
                raise LLRPError(f"implausible LLRP length {length}")
            if len(self._buffer) < length:
                break
            frames.append(bytes(self._buffer[:length]))
            del self._buffer[:length]
        return frames

    def clear(self) -> None:
        self._buffer.clear()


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


def set_reader_config(msg_id: int, reset: bool = True, keepalive_ms: int = 5000) -> Message:
    keepalive = Param(P.KEEPALIVE_SPEC, (1, keepalive_ms))  # 1: periodic
    return Message(Msg.SET_READER_CONFIG, msg_id, (0x80 if reset else 0,), (keepalive,))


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
) -> Param:
    """A ROSpec that inventories until stopped and reports every read with what ranging needs.

    Start trigger Null (0) and START_ROSPEC sent explicitly: some readers ignore Immediate.
    ``power_index`` (an index of the reader's transmit power table) adds an AntennaConfiguration
    with an RFTransmitter for each antenna (0: all of them).
    """
    boundary = Param(
        P.RO_BOUNDARY_SPEC, children=(Param(P.ROSPEC_START_TRIGGER, (0,)), Param(P.ROSPEC_STOP_TRIGGER, (0, 0)))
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


def add_rospec(msg_id: int, spec: Param) -> Message:
    return Message(Msg.ADD_ROSPEC, msg_id, (), (spec,))


def accessspec(
    accessspec_id: int, rospec_id: int, word_count: int, word_pointer: int = 0, op_spec_id: int = 1
) -> Param:
    """Read ``word_count`` words of user memory (bank 3) with every singulation."""
    # MB=1 (EPC bank), match, pointer 0, empty mask and data: matches every tag
    target = Param(P.C1G2_TARGET_TAG, (bytes([0x40 | 0x20, 0, 0, 0, 0, 0, 0]),))
    tag_spec = Param(P.C1G2_TAG_SPEC, (), (target,))
    read = Param(P.C1G2_READ, (op_spec_id, 0, 3 << 6, word_pointer, word_count))
    command = Param(P.ACCESS_COMMAND, (), (tag_spec, read))
    stop = Param(P.ACCESSSPEC_STOP_TRIGGER, (0, 0))  # 0: never stop
    report = Param(P.ACCESS_REPORT_SPEC, (1,))  # 1: with the RO report
    return Param(P.ACCESSSPEC, (accessspec_id, 0, 1, 0, rospec_id), (stop, command, report))


def add_accessspec(msg_id: int, spec: Param) -> Message:
    return Message(Msg.ADD_ACCESSSPEC, msg_id, (), (spec,))


# -- what a reader sends -------------------------------------------------------------------------
def response(request: Message, code: int = 0, text: str = "") -> Message:
    if request.type == Msg.CUSTOM_MESSAGE:
        return Message(
            Msg.CUSTOM_MESSAGE, request.id, (), (status(code, text),), IMPINJ, Impinj.ENABLE_EXTENSIONS_RESPONSE
        )
    kind = RESPONSE_OF.get(request.type)
    if kind is None:
        return Message(Msg.ERROR_MESSAGE, request.id, (), (status(108 if code == 0 else code, text or "unsupported"),))
    return Message(kind, request.id, (), (status(code, text),))


def capabilities_response(
    request: Message, hop_table_hz: tuple[float, ...], power_table_dbm: tuple[float, ...] = ()
) -> Message:
    table = Param(P.FREQUENCY_HOP_TABLE, (1, 0, tuple(int(round(f / 1000)) for f in hop_table_hz)))
    powers = tuple(
        Param(P.TRANSMIT_POWER_LEVEL_TABLE_ENTRY, (i + 1, int(round(dbm * 100))))
        for i, dbm in enumerate(power_table_dbm)
    )
    band = Param(P.UHF_BAND_CAPABILITIES, (), powers + (Param(P.FREQUENCY_INFORMATION, (0x80,), (table,)),))
    regulatory = Param(P.REGULATORY_CAPABILITIES, (840, 1), (band,))  # USA, FCC part 15
    return Message(Msg.GET_READER_CAPABILITIES_RESPONSE, request.id, (), (status(), regulatory))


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


# -- tag reports: the hot path, straight from bytes ---------------------------------------------
class TagReport(tuple):
    """One TagReportData in reader units (the fields RawTagReport has), cheap to build."""

    __slots__ = ()
    _fields = (
        "antenna_id",
        "epc",
        "first_seen_us",
        "channel_index",
        "phase_raw",
        "rssi_centi_dbm",
        "doppler_raw",
        "user_memory",
    )

    def __new__(
        cls,
        antenna_id,
        epc,
        first_seen_us,
        channel_index,
        phase_raw,
        rssi_centi_dbm,
        doppler_raw=None,
        user_memory=None,
    ):
        return tuple.__new__(
            cls, (antenna_id, epc, first_seen_us, channel_index, phase_raw, rssi_centi_dbm, doppler_raw, user_memory)
        )

    antenna_id = property(lambda self: self[0])
    epc = property(lambda self: self[1])
    first_seen_us = property(lambda self: self[2])
    channel_index = property(lambda self: self[3])
    phase_raw = property(lambda self: self[4])
    rssi_centi_dbm = property(lambda self: self[5])
    doppler_raw = property(lambda self: self[6])
    user_memory = property(lambda self: self[7])


_U16 = struct.Struct(">H")
_HH = struct.Struct(">HH")
_II = struct.Struct(">II")


def parse_tag_reports(frame: bytes) -> list[TagReport]:
    """Every TagReportData of an RO_ACCESS_REPORT frame, without building a parameter tree."""
    if len(frame) < HEADER.size:
        raise LLRPError("shorter than an LLRP header")
    end = len(frame)
    pos = HEADER.size
    reports = []
    try:
        while pos < end:
            type_word, length = _HH.unpack_from(frame, pos)
            if type_word & 0x8000 or length < 4 or pos + length > end:
                raise LLRPError("malformed parameter in RO_ACCESS_REPORT")
            if type_word & 0x3FF == P.TAG_REPORT_DATA:
                reports.append(_parse_tag_report(frame, pos + 4, pos + length))
            pos += length
    except struct.error as exc:
        raise LLRPError(f"truncated report: {exc}") from None
    return reports


def _parse_tag_report(b: bytes, pos: int, end: int) -> TagReport:
    antenna = channel = phase = 0
    first_seen = rssi = 0
    doppler = memory = None
    epc = ""
    rssi_tv = impinj_rssi = None
    while pos < end:
        first = b[pos]
        if first & 0x80:
            kind = first & 0x7F
            size = TV_SIZES.get(kind)
            if size is None or pos + 1 + size > end:
                raise LLRPError(f"bad TV parameter {kind} in TagReportData")
            if kind == P.ANTENNA_ID:
                antenna = _U16.unpack_from(b, pos + 1)[0]
            elif kind == P.FIRST_SEEN_UTC:
                first_seen = struct.unpack_from(">Q", b, pos + 1)[0]
            elif kind == P.PEAK_RSSI:
                rssi_tv = struct.unpack_from(">b", b, pos + 1)[0]
            elif kind == P.CHANNEL_INDEX:
                channel = _U16.unpack_from(b, pos + 1)[0]
            elif kind == P.EPC_96:
                epc = b[pos + 1 : pos + 13].hex()
            pos += 1 + size
            continue
        type_word, length = _HH.unpack_from(b, pos)
        kind = type_word & 0x3FF
        if length < 4 or pos + length > end:
            raise LLRPError(f"TLV {kind} does not fit its TagReportData")
        if kind == P.EPC_DATA:
            bits = _U16.unpack_from(b, pos + 4)[0]
            nbytes = (bits + 7) // 8
            if 6 + nbytes > length:
                raise LLRPError("EPCData longer than its parameter")
            epc = b[pos + 6 : pos + 6 + nbytes].hex()
        elif kind == P.C1G2_READ_OP_SPEC_RESULT:
            count = _U16.unpack_from(b, pos + 7)[0]
            if 9 + 2 * count > length:
                raise LLRPError("read result longer than its parameter")
            if b[pos + 4] == 0:  # 0: success
                memory = list(struct.unpack_from(f">{count}H", b, pos + 9))
        elif kind == P.CUSTOM and length >= 14:
            vendor, subtype = _II.unpack_from(b, pos + 4)
            if vendor == IMPINJ:
                if subtype == Impinj.RF_PHASE_ANGLE:
                    phase = _U16.unpack_from(b, pos + 12)[0]
                elif subtype == Impinj.PEAK_RSSI:
                    impinj_rssi = struct.unpack_from(">h", b, pos + 12)[0]  # dBm x 100
                elif subtype == Impinj.RF_DOPPLER:
                    doppler = struct.unpack_from(">h", b, pos + 12)[0]
        pos += length
    if impinj_rssi is not None:
        rssi = impinj_rssi
    elif rssi_tv is not None:
        rssi = rssi_tv * 100
    if not epc:
        raise LLRPError("TagReportData without an EPC")
    return TagReport(antenna, epc, first_seen, channel, phase, rssi, doppler, memory)


def encode_tag_report(
    r,
    phase: bool = True,
    peak_rssi: bool = True,
    doppler: bool = True,
    access_spec_id: int | None = None,
    op_spec_id: int = 1,
) -> bytes:
    """One TagReportData as an Impinj reader sends it (EPC-96 when the EPC is 96 bits)."""
    epc = bytes.fromhex(r.epc)
    parts = [
        b"\x8d" + epc if len(epc) == 12 else struct.pack(">HHH", P.EPC_DATA, 6 + len(epc), len(epc) * 8) + epc,
        struct.pack(">BH", 0x80 | P.ANTENNA_ID, r.antenna_id),
        struct.pack(">Bb", 0x80 | P.PEAK_RSSI, max(-128, min(127, round(r.rssi_centi_dbm / 100)))),
        struct.pack(">BH", 0x80 | P.CHANNEL_INDEX, r.channel_index),
        struct.pack(">BQ", 0x80 | P.FIRST_SEEN_UTC, r.first_seen_us),
    ]
    if access_spec_id is not None:
        parts.append(struct.pack(">BI", 0x80 | P.ACCESSSPEC_ID, access_spec_id))
        if r.user_memory is not None:
            words = r.user_memory
            parts.append(
                struct.pack(
                    f">HHBHH{len(words)}H",
                    P.C1G2_READ_OP_SPEC_RESULT,
                    9 + 2 * len(words),
                    0,
                    op_spec_id,
                    len(words),
                    *words,
                )
            )
    if phase:
        parts.append(struct.pack(">HHIIH", P.CUSTOM, 14, IMPINJ, Impinj.RF_PHASE_ANGLE, r.phase_raw))
    if peak_rssi:
        parts.append(struct.pack(">HHIIh", P.CUSTOM, 14, IMPINJ, Impinj.PEAK_RSSI, r.rssi_centi_dbm))
    if doppler and r.doppler_raw is not None:
        parts.append(
            struct.pack(">HHIIh", P.CUSTOM, 14, IMPINJ, Impinj.RF_DOPPLER, max(-32768, min(32767, r.doppler_raw)))
        )
    body = b"".join(parts)
    return struct.pack(">HH", P.TAG_REPORT_DATA, len(body) + 4) + body


def ro_access_report(msg_id: int, encoded_reports: list[bytes]) -> bytes:
    body = b"".join(encoded_reports)
    return HEADER.pack((VERSION << 10) | Msg.RO_ACCESS_REPORT, len(body) + HEADER.size, msg_id) + body
