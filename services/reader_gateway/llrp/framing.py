"""LLRP framing: the 10-byte header (version, type, length, id) and a byte stream cut into
complete frames. A header that cannot be right raises ``LLRPError``, the codec's only error."""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

VERSION = 1
HEADER = struct.Struct(">HII")
MAX_MESSAGE_BYTES = 1 << 20
IMPINJ = 25882


class LLRPError(ValueError):
    """Malformed or unsupported LLRP bytes."""


@dataclass
class FrameBuffer:
    """Byte stream -> complete LLRP frames. A header that cannot be right raises LLRPError."""

    max_bytes: int = MAX_MESSAGE_BYTES  # a frame announcing more is refused before it arrives
    _buffer: bytearray = field(default_factory=bytearray)

    def feed(self, data: bytes) -> list[bytes]:
        self._buffer += data
        frames = []
        while len(self._buffer) >= HEADER.size:
            word, length, _ = HEADER.unpack_from(self._buffer, 0)
            if (word >> 10) & 0x7 != VERSION or word >> 13:
                raise LLRPError(f"bad LLRP header word 0x{word:04x}")
            if not HEADER.size <= length <= self.max_bytes:
                raise LLRPError(f"implausible LLRP length {length}")
            if len(self._buffer) < length:
                break
            frames.append(bytes(self._buffer[:length]))
            del self._buffer[:length]
        return frames

    def clear(self) -> None:
        self._buffer.clear()
