"""Tag reports, the hot path: RO_ACCESS_REPORT frames parsed straight from bytes into
``TagReport`` tuples (no parameter objects), and encoded the same way for the emulator."""

from __future__ import annotations

import struct

from rfidnav.services.reader_gateway.llrp.framing import HEADER, IMPINJ, VERSION, LLRPError
from rfidnav.services.reader_gateway.llrp.messages import Msg
from rfidnav.services.reader_gateway.llrp.parameters import TV_SIZES, Impinj, P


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
    antenna = channel = 0
    phase: int | None = None  # None: the reader sent no Impinj phase (extensions off, another reader)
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


# TagReportContentSelector bits (the u16 of parameter 238): which optional fields a report carries
class Content:
    ROSPEC_ID = 1 << 15
    SPEC_INDEX = 1 << 14
    INVENTORY_PARAMETER_SPEC_ID = 1 << 13
    ANTENNA_ID = 1 << 12
    CHANNEL_INDEX = 1 << 11
    PEAK_RSSI = 1 << 10
    FIRST_SEEN = 1 << 9
    LAST_SEEN = 1 << 8
    TAG_SEEN_COUNT = 1 << 7
    ACCESSSPEC_ID = 1 << 6


# What the gateway asks for, and what a report carries when no selector is given
GATEWAY_CONTENT = Content.ANTENNA_ID | Content.CHANNEL_INDEX | Content.PEAK_RSSI | Content.FIRST_SEEN


def encode_tag_report(
    r,
    phase: bool = True,
    peak_rssi: bool = True,
    doppler: bool = True,
    access_spec_id: int | None = None,
    op_spec_id: int = 1,
    content: int = GATEWAY_CONTENT | Content.ACCESSSPEC_ID,
    rospec_id: int = 0,
    inventory_spec_id: int = 1,
    read_result: int = 0,
    pc_and_crc: tuple[int, int] | None = None,
) -> bytes:
    """One TagReportData as an Impinj reader sends it (EPC-96 when the EPC is 96 bits), with the
    optional fields ``content`` selects, in the order LLRP lays them out.

    ``access_spec_id`` set: an AccessSpec ran, and its C1G2ReadOpSpecResult follows (``read_result``
    0 with the words of ``r.user_memory``, or an error code with none). ``pc_and_crc``: the tag's
    PC and CRC, for a C1G2EPCMemorySelector that asked for them.
    """
    epc = bytes.fromhex(r.epc)
    parts = [b"\x8d" + epc if len(epc) == 12 else struct.pack(">HHH", P.EPC_DATA, 6 + len(epc), len(epc) * 8) + epc]
    if content & Content.ROSPEC_ID:
        parts.append(struct.pack(">BI", 0x80 | P.ROSPEC_ID, rospec_id))
    if content & Content.SPEC_INDEX:
        parts.append(struct.pack(">BH", 0x80 | P.SPEC_INDEX, 1))
    if content & Content.INVENTORY_PARAMETER_SPEC_ID:
        parts.append(struct.pack(">BH", 0x80 | P.INVENTORY_PARAMETER_SPEC_ID, inventory_spec_id))
    if content & Content.ANTENNA_ID:
        parts.append(struct.pack(">BH", 0x80 | P.ANTENNA_ID, r.antenna_id))
    if content & Content.PEAK_RSSI:
        parts.append(struct.pack(">Bb", 0x80 | P.PEAK_RSSI, max(-128, min(127, round(r.rssi_centi_dbm / 100)))))
    if content & Content.CHANNEL_INDEX:
        parts.append(struct.pack(">BH", 0x80 | P.CHANNEL_INDEX, r.channel_index))
    if content & Content.FIRST_SEEN:
        parts.append(struct.pack(">BQ", 0x80 | P.FIRST_SEEN_UTC, r.first_seen_us))
    if content & Content.LAST_SEEN:  # one singulation per report: last seen is first seen
        parts.append(struct.pack(">BQ", 0x80 | P.LAST_SEEN_UTC, r.first_seen_us))
    if content & Content.TAG_SEEN_COUNT:
        parts.append(struct.pack(">BH", 0x80 | P.TAG_SEEN_COUNT, 1))
    if pc_and_crc is not None:
        parts.append(struct.pack(">BHBH", 0x80 | P.C1G2_PC, pc_and_crc[0], 0x80 | P.C1G2_CRC, pc_and_crc[1]))
    if access_spec_id is not None:
        if content & Content.ACCESSSPEC_ID:
            parts.append(struct.pack(">BI", 0x80 | P.ACCESSSPEC_ID, access_spec_id))
        words = r.user_memory if read_result == 0 and r.user_memory is not None else []
        if read_result != 0 or r.user_memory is not None:
            parts.append(
                struct.pack(
                    f">HHBHH{len(words)}H",
                    P.C1G2_READ_OP_SPEC_RESULT,
                    9 + 2 * len(words),
                    read_result,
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
