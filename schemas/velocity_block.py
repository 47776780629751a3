"""The velocity record the vehicle writes into its EM4325 tag's user memory (thesis section 4.2).

Five 16-bit words, read back by the roadside reader's AccessSpec with every singulation:

    word 0  0x56 (ASCII 'V') << 8 | sequence (8 bits, wraps)
    word 1  speed along the direction of travel, cm/s, signed 16 bit
    word 2  1-sigma of the speed, mm/s, unsigned 16 bit
    word 3  measurement time, milliseconds modulo 65536 (GNSS-disciplined vehicle clock)
    word 4  CRC-16/CCITT-FALSE over words 0..3 (big-endian bytes)

A partial write caught mid-read fails the CRC and is discarded rather than misread.
"""

from __future__ import annotations

from dataclasses import dataclass

MAGIC = 0x56
WORDS = 5
TIME_WRAP_MS = 65536


class VelocityBlockError(ValueError):
    pass


def crc16_ccitt(data: bytes) -> int:
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def _words_to_bytes(words: list[int]) -> bytes:
    return b"".join(w.to_bytes(2, "big") for w in words)


@dataclass(frozen=True)
class VelocityBlock:
    sequence: int
    speed_mps: float
    sigma_mps: float
    time_ms_mod: int


def encode(sequence: int, speed_mps: float, sigma_mps: float, time_s: float) -> list[int]:
    speed_cm = max(-32768, min(32767, round(speed_mps * 100)))
    sigma_mm = max(1, min(65535, round(sigma_mps * 1000)))
    words = [(MAGIC << 8) | (sequence & 0xFF), speed_cm & 0xFFFF, sigma_mm, round(time_s * 1000) % TIME_WRAP_MS]
    return words + [crc16_ccitt(_words_to_bytes(words))]


def decode(words: list[int]) -> VelocityBlock:
    if len(words) < WORDS:
        raise VelocityBlockError(f"need {WORDS} words, got {len(words)}")
    words = list(words[:WORDS])
    if words[0] >> 8 != MAGIC:
        raise VelocityBlockError("no velocity record in user memory")
    if crc16_ccitt(_words_to_bytes(words[:4])) != words[4]:
        raise VelocityBlockError("velocity record CRC mismatch")
    speed_cm = words[1] - 0x10000 if words[1] & 0x8000 else words[1]
    return VelocityBlock(words[0] & 0xFF, speed_cm / 100, words[2] / 1000, words[3])


def unwrap_time(time_ms_mod: int, reference_s: float) -> float:
    """The measurement time nearest at or before ``reference_s`` with the given low 16 bits."""
    ref_ms = round(reference_s * 1000)
    return (ref_ms - ((ref_ms - time_ms_mod) % TIME_WRAP_MS)) / 1000
