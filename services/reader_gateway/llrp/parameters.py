"""LLRP parameters: the type numbers, the fixed-field tables of TLV and TV parameters (and the
Impinj custom ones), and their encoding and decoding. Unknown TLV parameters are kept raw and
skipped by their length; an unknown TV parameter cannot be skipped and is a decode error."""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass

from rfidnav.services.reader_gateway.llrp.framing import IMPINJ, LLRPError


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
    UPTIME = 129
    GENERAL_DEVICE_CAPABILITIES = 137
    RECEIVE_SENSITIVITY_TABLE_ENTRY = 139
    PER_ANTENNA_AIR_PROTOCOL = 140
    GPIO_CAPABILITIES = 141
    LLRP_CAPABILITIES = 142
    REGULATORY_CAPABILITIES = 143
    UHF_BAND_CAPABILITIES = 144
    FREQUENCY_INFORMATION = 146
    TRANSMIT_POWER_LEVEL_TABLE_ENTRY = 145
    FREQUENCY_HOP_TABLE = 147
    ROSPEC = 177
    RO_BOUNDARY_SPEC = 178
    ROSPEC_START_TRIGGER = 179
    PERIODIC_TRIGGER_VALUE = 180
    GPI_TRIGGER_VALUE = 181
    ROSPEC_STOP_TRIGGER = 182
    AISPEC = 183
    AISPEC_STOP_TRIGGER = 184
    TAG_OBSERVATION_TRIGGER = 185
    INVENTORY_PARAMETER_SPEC = 186
    RF_SURVEY_SPEC = 187
    LOOP_SPEC = 355
    ACCESSSPEC = 207
    ACCESSSPEC_STOP_TRIGGER = 208
    ACCESS_COMMAND = 209
    LLRP_CONFIGURATION_STATE_VALUE = 217
    IDENTIFICATION = 218
    GPO_WRITE_DATA = 219
    KEEPALIVE_SPEC = 220
    ANTENNA_PROPERTIES = 221
    ANTENNA_CONFIGURATION = 222
    RF_RECEIVER = 223
    RF_TRANSMITTER = 224
    GPI_PORT_CURRENT_STATE = 225
    EVENTS_AND_REPORTS = 226
    RO_REPORT_SPEC = 237
    TAG_REPORT_CONTENT_SELECTOR = 238
    ACCESS_REPORT_SPEC = 239
    TAG_REPORT_DATA = 240
    EPC_DATA = 241
    READER_EVENT_NOTIFICATION_SPEC = 244
    EVENT_NOTIFICATION_STATE = 245
    READER_EVENT_NOTIFICATION_DATA = 246
    GPI_EVENT = 248
    ROSPEC_EVENT = 249
    AISPEC_EVENT = 254
    CONNECTION_ATTEMPT_EVENT = 256
    CONNECTION_CLOSE_EVENT = 257
    LLRP_STATUS = 287
    FIELD_ERROR = 288
    PARAMETER_ERROR = 289
    C1G2_LLRP_CAPABILITIES = 327
    UHF_C1G2_RF_MODE_TABLE = 328
    UHF_C1G2_RF_MODE_TABLE_ENTRY = 329
    C1G2_INVENTORY_COMMAND = 330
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
# u8 u16 u32 u64 s16 | u8v: u16 count + bytes | u16v: u16 count + u16 items | u32v | utf8v: u16
# length + text | bitv: u16 bit count + bytes | rest: all remaining bytes (leaf parameters whose body we keep opaque)
FIELDS: dict[int, tuple[str, ...]] = {
    P.UTC_TIMESTAMP: ("u64",),
    P.REGULATORY_CAPABILITIES: ("u16", "u16"),
    P.UHF_BAND_CAPABILITIES: (),
    P.TRANSMIT_POWER_LEVEL_TABLE_ENTRY: ("u16", "s16"),
    P.FREQUENCY_INFORMATION: ("u8",),
    P.FREQUENCY_HOP_TABLE: ("u8", "u8", "u32v"),
    P.UPTIME: ("u64",),
    # max antennas, flags (CanSetAntennaProperties, HasUTCClock), manufacturer, model, firmware
    P.GENERAL_DEVICE_CAPABILITIES: ("u16", "u16", "u32", "u32", "utf8v"),
    P.RECEIVE_SENSITIVITY_TABLE_ENTRY: ("u16", "s16"),
    P.PER_ANTENNA_AIR_PROTOCOL: ("u16", "u8v"),
    P.GPIO_CAPABILITIES: ("u16", "u16"),
    P.LLRP_CAPABILITIES: ("u8", "u8", "u16", "u32", "u32", "u32", "u32", "u32"),
    P.PERIODIC_TRIGGER_VALUE: ("u32", "u32"),
    P.GPI_TRIGGER_VALUE: ("u16", "u8", "u32"),
    P.TAG_OBSERVATION_TRIGGER: ("u8", "u8", "u16", "u16", "u16", "u32"),
    P.LLRP_CONFIGURATION_STATE_VALUE: ("u32",),
    P.IDENTIFICATION: ("u8", "u8v"),
    P.GPO_WRITE_DATA: ("u16", "u8"),
    P.ANTENNA_PROPERTIES: ("u8", "u16", "s16"),
    P.RF_RECEIVER: ("u16",),
    P.GPI_PORT_CURRENT_STATE: ("u16", "u8", "u8"),
    P.EVENTS_AND_REPORTS: ("u8",),
    P.READER_EVENT_NOTIFICATION_SPEC: (),
    P.EVENT_NOTIFICATION_STATE: ("u16", "u8"),
    P.GPI_EVENT: ("u16", "u8"),
    P.ROSPEC_EVENT: ("u8", "u32", "u32"),
    P.AISPEC_EVENT: ("u8", "u32", "u16"),
    P.CONNECTION_CLOSE_EVENT: (),
    P.FIELD_ERROR: ("u16", "u16"),
    P.PARAMETER_ERROR: ("u16", "u16"),
    P.C1G2_LLRP_CAPABILITIES: ("u8", "u16"),
    P.UHF_C1G2_RF_MODE_TABLE: (),
    # mode id, DR/EPC HAG T&C bits, M, forward link modulation, spectral mask, BDR, PIE, Tari min/max/step
    P.UHF_C1G2_RF_MODE_TABLE_ENTRY: ("u32", "u8", "u8", "u8", "u8", "u32", "u32", "u32", "u32", "u32"),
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
    P.C1G2_TARGET_TAG: ("u8", "u16", "bitv", "bitv"),  # MB and Match bits, bit pointer, mask, data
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


def iter_params(params, type_: int, subtype: int | None = None) -> Iterator[Param | TV]:
    for p in params:
        if p.type == type_ and (subtype is None or getattr(p, "subtype", None) == subtype):
            yield p


# -- fields ------------------------------------------------------------------------------------
def decode_fields(spec: tuple[str, ...], body: bytes, pos: int, end: int) -> tuple[tuple, int]:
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
            elif kind == "u8v":
                (count,) = struct.unpack_from(">H", body, pos)
                if pos + 2 + count > end:
                    raise LLRPError("byte array runs past its parameter")
                values.append(bytes(body[pos + 2 : pos + 2 + count]))
                pos += 2 + count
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


def encode_fields(spec: tuple[str, ...], values: tuple) -> bytes:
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
        elif kind == "u8v":
            out += struct.pack(">H", len(value)) + bytes(value)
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
MAX_DEPTH = 16  # LLRP's deepest real nesting is about 7 (ROSpec > AISpec > InventoryParameterSpec > ...)


def decode_params(body: bytes, pos: int, end: int, depth: int = 0) -> tuple:
    """The parameters in body[pos:end]; a frame nested deeper than MAX_DEPTH is refused (a 4 kB
    frame nested 1000 deep used to end the connection loop with a RecursionError)."""
    if depth > MAX_DEPTH:
        raise LLRPError(f"parameters nested deeper than {MAX_DEPTH}")
    params: list[Param | TV] = []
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
        params.append(_decode_tlv(kind, body, pos + 4, pos + length, depth))
        pos += length
    return tuple(params)


def _decode_tlv(kind: int, body: bytes, start: int, end: int, depth: int) -> Param:
    if kind == P.CUSTOM:
        if start + 8 > end:
            raise LLRPError("custom parameter too short")
        vendor, subtype = struct.unpack_from(">II", body, start)
        spec = IMPINJ_FIELDS.get(subtype) if vendor == IMPINJ else None
        if spec is None:
            return Param(kind, vendor=vendor, subtype=subtype, raw=bytes(body[start + 8 : end]))
        fields, pos = decode_fields(spec, body, start + 8, end)
        return Param(kind, fields, decode_params(body, pos, end, depth + 1), vendor, subtype)
    spec = FIELDS.get(kind)
    if spec is None:
        return Param(kind, raw=bytes(body[start:end]))  # unknown: skipped by its length, kept raw
    fields, pos = decode_fields(spec, body, start, end)
    return Param(kind, fields, decode_params(body, pos, end, depth + 1))


def encode_param(p: Param | TV) -> bytes:
    if isinstance(p, TV):
        size = TV_SIZES[p.type]
        if p.type == P.EPC_96:
            value = p.value if isinstance(p.value, bytes) else int(p.value).to_bytes(12, "big")
            return bytes([0x80 | p.type]) + value
        fmt = ">b" if p.type == P.PEAK_RSSI else ">" + _TV_FORMATS[size]
        return bytes([0x80 | p.type]) + struct.pack(fmt, p.value)
    if p.type == P.CUSTOM:
        if p.vendor is None or p.subtype is None:
            raise LLRPError("a custom parameter needs its vendor and subtype")
        head = struct.pack(">II", p.vendor, p.subtype)
        if p.raw is not None:
            body = head + p.raw
        else:
            body = head + encode_fields(IMPINJ_FIELDS[p.subtype], p.fields) + b"".join(map(encode_param, p.children))
    elif p.raw is not None:
        body = p.raw
    else:
        body = encode_fields(FIELDS[p.type], p.fields) + b"".join(map(encode_param, p.children))
    return struct.pack(">HH", p.type, len(body) + 4) + body
