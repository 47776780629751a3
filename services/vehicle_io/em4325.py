"""The EM4325's SPI slave interface: command framing, a driver over any SPI transport, and a
byte-level model of the chip for tests and the simulator.

Framing (SPI mode 0, MSB first, chip select held for the whole command): the host clocks out a
command byte and its arguments (a word address byte; for writes the data word, MSB first), then
dummy 0x00 bytes until the chip answers. The answer starts with a status byte whose top bit is 1;
the chip keeps MISO at 0x00 until then. A read's status byte is followed by the data word.
A write returns once the EEPROM cycle is done (up to ~16 ms), or earlier with the memory-busy bit
set, in which case the host polls RequestStatus until it clears.

Status byte: bit 7 the answer marker, bit 6 transponder enabled, bits 5-3 device state, bit 2
memory busy, bits 1-0 command result (0: success; anything else a failure, reported by number).

Memory map (``MemoryMap``): the chip's physical word addresses. User memory word 0 at 0x2C is what
public drivers for the chip use; where the Gen2 access password and the lock word sit is set per
datasheet revision in the profile. **Untested on hardware**: the framing and the timing follow
public driver code and the datasheet's command list; nothing here has run against a real chip.

Access control: a tag's user memory is writable over the air by any reader unless it is locked
behind an access password. ``Em4325.secure`` writes a password and sets the user-memory write
lock; from then on RF writes need the password (the model enforces it), while the vehicle's own
SPI writes are not subject to Gen2 access control.
"""

from __future__ import annotations

import secrets
import time
from dataclasses import dataclass, field
from typing import Protocol


class Command:
    REQUEST_STATUS = 0xE0
    BOOT = 0xE1
    ENABLE_TRANSPONDER = 0xE2
    DISABLE_TRANSPONDER = 0xE3
    READ_WORD = 0xE7
    WRITE_WORD = 0xE8


MARKER = 0x80
TRANSPONDER_ON = 0x40
MEMORY_BUSY = 0x04
RESULT_MASK = 0x03
RESULT_INVALID_ADDRESS = 2  # the model's code for an address outside the memory map
RESULT_LOCKED = 1  # the model's code for a write to a locked word


@dataclass(frozen=True)
class MemoryMap:
    user_word0: int = 0x2C
    user_words: int = 64  # words of user memory the vehicle may use from user_word0 on
    access_password: tuple[int, int] = (0x02, 0x03)  # Gen2 reserved bank words 2-3
    lock_word: int = 0x04  # where the user-memory write-lock bit lives
    lock_user_bit: int = 0x0001
    size: int = 256  # physical words addressable with one address byte


class SpiTransport(Protocol):
    def transfer(self, tx: bytes) -> bytes:
        """Clock ``tx`` out with chip select held; the bytes clocked in, as many as sent."""
        ...


class Em4325Error(IOError):
    def __init__(self, what: str, status: int | None = None):
        super().__init__(what if status is None else f"{what} (status 0x{status:02x})")
        self.status = status


@dataclass
class Em4325:
    """The driver. ``answer_bytes``: dummy bytes clocked after a command to collect the answer
    (at 1 MHz, 64 bytes are ~0.5 ms); a write still busy after them is polled for ``write_timeout_s``."""

    transport: SpiTransport
    memory: MemoryMap = field(default_factory=MemoryMap)
    answer_bytes: int = 64
    write_timeout_s: float = 0.05
    poll_interval_s: float = 0.0005

    def _command(self, out: bytes, payload: int = 0) -> tuple[int, bytes]:
        rx = self.transport.transfer(out + b"\x00" * (self.answer_bytes + payload))
        for i in range(len(out), len(rx)):
            if rx[i] & MARKER:
                data = rx[i + 1 : i + 1 + payload]
                if len(data) < payload:
                    raise Em4325Error("answer cut short")
                return rx[i], data
        raise Em4325Error(f"no answer to command 0x{out[0]:02x} (wiring, power, or chip select)")

    def request_status(self) -> int:
        return self._command(bytes([Command.REQUEST_STATUS]))[0]

    def read_word(self, address: int) -> int:
        self._check_address(address)
        status, data = self._command(bytes([Command.READ_WORD, address]), payload=2)
        self._check(status, f"read of word 0x{address:02x}")
        return int.from_bytes(data, "big")

    def write_word(self, address: int, word: int) -> None:
        self._check_address(address)
        if not 0 <= word <= 0xFFFF:
            raise ValueError(f"not a 16-bit word: {word}")
        status, _ = self._command(bytes([Command.WRITE_WORD, address]) + word.to_bytes(2, "big"))
        deadline = time.monotonic() + self.write_timeout_s
        while status & MEMORY_BUSY:  # the EEPROM cycle outlasted the answer bytes: poll
            if time.monotonic() > deadline:
                raise Em4325Error(f"write of word 0x{address:02x} still busy after {self.write_timeout_s} s", status)
            time.sleep(self.poll_interval_s)
            status = self.request_status()
        self._check(status, f"write of word 0x{address:02x}")

    def write_user(self, offset: int, words: list[int], verify: bool = True) -> None:
        """Words into user memory from ``offset``, each read back when ``verify`` (a torn or
        refused write is an error, not a silent difference the RSU would find later)."""
        if offset < 0 or offset + len(words) > self.memory.user_words:
            raise Em4325Error(f"user words {offset}..{offset + len(words) - 1} outside the {self.memory.user_words}")
        for i, word in enumerate(words):
            address = self.memory.user_word0 + offset + i
            self.write_word(address, word)
            if verify and self.read_word(address) != word:
                raise Em4325Error(f"word 0x{address:02x} reads back differently")

    def secure(self, access_password: int) -> None:
        """Set the Gen2 access password and lock user memory against writes without it."""
        if not 0 < access_password <= 0xFFFFFFFF:
            raise ValueError("the access password must be a non-zero 32-bit value (zero means none)")
        high, low = self.memory.access_password
        self.write_word(high, access_password >> 16)
        self.write_word(low, access_password & 0xFFFF)
        lock = self.read_word(self.memory.lock_word)
        self.write_word(self.memory.lock_word, lock | self.memory.lock_user_bit)
        if self.read_word(self.memory.lock_word) & self.memory.lock_user_bit == 0:
            raise Em4325Error("the user-memory lock did not take")

    def _check_address(self, address: int) -> None:
        if not 0 <= address < self.memory.size:
            raise Em4325Error(f"word address 0x{address:x} outside the chip")

    @staticmethod
    def _check(status: int, what: str) -> None:
        if status & RESULT_MASK:
            raise Em4325Error(f"{what} failed with result {status & RESULT_MASK}", status)


@dataclass
class SpidevTransport:
    """Linux spidev (``/dev/spidevB.D``), mode 0, MSB first. Needs the ``spidev`` package
    (``pip install 'rfidnav[hardware]'``) and access to the device node."""

    bus: int = 0
    device: int = 0
    max_speed_hz: int = 1_000_000

    def __post_init__(self) -> None:
        import spidev  # type: ignore[import-not-found]  # only on a vehicle host with the hardware

        self._spi = spidev.SpiDev()
        self._spi.open(self.bus, self.device)
        self._spi.mode = 0
        self._spi.max_speed_hz = self.max_speed_hz

    def transfer(self, tx: bytes) -> bytes:
        return bytes(self._spi.xfer2(list(tx)))

    def close(self) -> None:
        self._spi.close()


@dataclass
class Em4325Model:
    """The chip, byte by byte, behind the ``SpiTransport`` interface: MISO 0x00 for ``latency``
    bytes after the command, then status (and data); a write keeps the memory busy for
    ``busy_polls`` status requests. ``rf_read``/``rf_write`` are the air side (what a reader
    sees and may do), with the lock enforced."""

    memory_map: MemoryMap = field(default_factory=MemoryMap)
    latency: int = 3
    busy_polls: int = 0
    words: list[int] = field(default_factory=list)
    transfers: int = 0
    _busy: int = 0

    def __post_init__(self) -> None:
        if not self.words:
            self.words = [0] * self.memory_map.size  # factory state: no password, nothing locked

    def _status(self, result: int = 0) -> int:
        return MARKER | TRANSPONDER_ON | (MEMORY_BUSY if self._busy else 0) | result

    def transfer(self, tx: bytes) -> bytes:
        self.transfers += 1
        rx = bytearray(len(tx))
        if not tx:
            return bytes(rx)
        command, answer = tx[0], b""
        if command == Command.REQUEST_STATUS:
            if self._busy:
                self._busy -= 1
            answer, used = bytes([self._status()]), 1
        elif command == Command.READ_WORD and len(tx) >= 2:
            address, used = tx[1], 2
            if address >= len(self.words):
                answer = bytes([self._status(RESULT_INVALID_ADDRESS), 0, 0])
            else:
                answer = bytes([self._status()]) + self.words[address].to_bytes(2, "big")
        elif command == Command.WRITE_WORD and len(tx) >= 4:
            address, used = tx[1], 4
            if address >= len(self.words):
                answer = bytes([self._status(RESULT_INVALID_ADDRESS)])
            else:
                self.words[address] = int.from_bytes(tx[2:4], "big")
                self._busy = self.busy_polls
                answer = bytes([self._status()])
        else:
            return bytes(rx)  # an unknown or truncated command: the chip never answers
        start = used + self.latency
        for i, byte in enumerate(answer):
            if start + i < len(rx):
                rx[start + i] = byte
        return bytes(rx)

    # -- the air side --------------------------------------------------------------------------
    @property
    def locked(self) -> bool:
        return bool(self.words[self.memory_map.lock_word] & self.memory_map.lock_user_bit)

    @property
    def access_password(self) -> int:
        high, low = self.memory_map.access_password
        return (self.words[high] << 16) | self.words[low]

    def rf_read(self, offset: int, count: int) -> list[int]:
        start = self.memory_map.user_word0 + offset
        return list(self.words[start : start + count])

    def rf_write(self, offset: int, words: list[int], password: int = 0) -> bool:
        """A reader's C1G2 Write of user memory: refused while locked unless the password matches."""
        if self.locked and (password == 0 or password != self.access_password):
            return False
        start = self.memory_map.user_word0 + offset
        self.words[start : start + len(words)] = list(words)
        return True


def new_access_password() -> int:
    """A random non-zero 32-bit access password."""
    while True:
        value = secrets.randbits(32)
        if value:
            return value
