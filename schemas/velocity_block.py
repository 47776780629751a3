"""The velocity record the vehicle writes into its EM4325 tag's user memory (thesis section 4.2),
authenticated with the vehicle's key.

Eight 16-bit words, read back by the roadside reader's AccessSpec with every singulation:

    word 0  0x56 (ASCII 'V') << 8 | format 2 << 4 | key id (4 bits: keys can be rotated)
    word 1  sequence (16 bits, wraps; the RSU keeps a replay window on it)
    word 2  speed along the direction of travel, cm/s, signed 16 bit
    word 3  1-sigma of the speed, mm/s, unsigned 16 bit
    word 4  measurement time, milliseconds modulo 65536 (GNSS-disciplined vehicle clock)
    words 5-6  MAC: HMAC-SHA256(vehicle key, "rfidnav-velocity-v2" | EPC | words 0-4), first 32 bits
    word 7  CRC-16/CCITT-FALSE over words 0..6 (big-endian bytes)

Why each part: the CRC tells a torn record (a read caught mid-write) from a forged one, so the
two are counted apart; the EPC is inside the MAC, so a record copied onto another tag fails.

The MAC costs two words (the whole record 8 words of the chip's 256). Truncation to 32 bits is
safe enough here because a forger gets one try per singulation of a tag in the beam, a few
hundred a second at most, each failure counted (``forged``) and visible in health: 2^32 tries
take months of continuous, conspicuous attempts, and each success would be one speed report,
fresh for 2 s. A record that is only replayed (copied from an earlier read) carries a valid MAC:
the RSU's replay window on the sequence and the freshness bound on the time refuse it.
"""

from __future__ import annotations

import binascii
import hashlib
import hmac
from dataclasses import dataclass
from enum import Enum

MAGIC = 0x56
FORMAT = 2
WORDS = 8
MAC_WORDS = 2
TIME_WRAP_MS = 65536
SEQUENCE_WRAP = 65536
_MAC_CONTEXT = b"rfidnav-velocity-v2"


class Refusal(str, Enum):
    """Why a record is not a velocity (the RSU counts each apart)."""

    NO_RECORD = "no_record"  # the memory holds no velocity record (never written, or another format)
    TORN = "torn"  # CRC mismatch: read mid-write, or damaged
    UNKNOWN_KEY = "unknown_key"  # no key for this tag, or a key id the RSU does not hold
    FORGED = "forged"  # intact record whose MAC is wrong for this tag's key


class VelocityBlockError(ValueError):
    def __init__(self, reason: Refusal, detail: str):
        super().__init__(detail)
        self.reason = reason


def crc16_ccitt(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF), as the EM4325 and EPC Gen2 use it."""
    return binascii.crc_hqx(data, 0xFFFF)


def _words_to_bytes(words: list[int]) -> bytes:
    return b"".join(w.to_bytes(2, "big") for w in words)


def mac_words(key: bytes, epc: str, body: list[int]) -> list[int]:
    digest = hmac.new(key, _MAC_CONTEXT + bytes.fromhex(epc) + _words_to_bytes(body), hashlib.sha256).digest()
    return [int.from_bytes(digest[2 * i : 2 * i + 2], "big") for i in range(MAC_WORDS)]


@dataclass(frozen=True)
class VelocityBlock:
    key_id: int
    sequence: int
    speed_mps: float
    sigma_mps: float
    time_ms_mod: int


def encode(
    key: bytes, epc: str, sequence: int, speed_mps: float, sigma_mps: float, time_s: float, key_id: int = 0
) -> list[int]:
    speed_cm = max(-32768, min(32767, round(speed_mps * 100)))
    sigma_mm = max(1, min(65535, round(sigma_mps * 1000)))
    body = [
        (MAGIC << 8) | (FORMAT << 4) | (key_id & 0xF),
        sequence % SEQUENCE_WRAP,
        speed_cm & 0xFFFF,
        sigma_mm,
        round(time_s * 1000) % TIME_WRAP_MS,
    ]
    signed = body + mac_words(key, epc, body)
    return signed + [crc16_ccitt(_words_to_bytes(signed))]


def key_id_of(words: list[int]) -> int | None:
    """The key id a record claims, or None if the words hold no record of this format."""
    if len(words) < WORDS or words[0] >> 8 != MAGIC or (words[0] >> 4) & 0xF != FORMAT:
        return None
    return words[0] & 0xF


def decode(words: list[int], epc: str, key: bytes | None, check_mac: bool = True) -> VelocityBlock:
    """The record, verified: raises VelocityBlockError with the reason it is refused
    (``check_mac`` False only to replay a recording without its keys)."""
    if len(words) < WORDS:
        raise VelocityBlockError(Refusal.NO_RECORD, f"need {WORDS} words, got {len(words)}")
    words = list(words[:WORDS])
    if words[0] >> 8 != MAGIC or (words[0] >> 4) & 0xF != FORMAT:
        raise VelocityBlockError(Refusal.NO_RECORD, "no velocity record in user memory")
    if crc16_ccitt(_words_to_bytes(words[:7])) != words[7]:
        raise VelocityBlockError(Refusal.TORN, "velocity record CRC mismatch (torn or damaged)")
    if check_mac and key is None:
        raise VelocityBlockError(Refusal.UNKNOWN_KEY, f"no key {words[0] & 0xF} for tag {epc}")
    if (
        check_mac
        and key is not None
        and not hmac.compare_digest(_words_to_bytes(mac_words(key, epc, words[:5])), _words_to_bytes(words[5:7]))
    ):
        raise VelocityBlockError(Refusal.FORGED, f"MAC mismatch for tag {epc}")
    speed_cm = words[2] - 0x10000 if words[2] & 0x8000 else words[2]
    return VelocityBlock(words[0] & 0xF, words[1], speed_cm / 100, words[3] / 1000, words[4])


def unwrap_time(time_ms_mod: int, reference_s: float) -> float:
    """The measurement time nearest at or before ``reference_s`` with the given low 16 bits."""
    ref_ms = round(reference_s * 1000)
    return (ref_ms - ((ref_ms - time_ms_mod) % TIME_WRAP_MS)) / 1000


def sequence_newer(sequence: int, than: int) -> bool:
    """Serial-number order on 16 bits (RFC 1982): ``sequence`` is after ``than`` if it is less
    than half the space ahead."""
    return 0 < (sequence - than) % SEQUENCE_WRAP < SEQUENCE_WRAP // 2


def report_mac(key: bytes, fields: tuple[object, ...]) -> str:
    """The MAC of a V2X velocity report (no space limit over V2X: 128 bits, hex)."""
    text = "|".join(str(f) for f in ("rfidnav-v2x-velocity-v1", *fields)).encode()
    return hmac.new(key, text, hashlib.sha256).hexdigest()[:32]
