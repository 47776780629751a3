"""The vehicle host's hardware side, pure: which tag-memory writes to make, and how they went.

``TagWriterCore`` takes ``tag_memory_write`` messages from velocity injection and keeps, per
vehicle, only the newest record not yet written: a velocity record is worth writing only while
it is the latest, so a slow SPI bus or a stuck chip makes records be superseded (counted), never
a growing queue. The shell's writer thread ``take``s a write, performs it on the backend, and
reports back with ``completed``; health then carries the writes made, failed, superseded and
their latency.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from pydantic import BaseModel

from rfidnav.schemas.messages import TagMemoryWrite
from rfidnav.services.common.core import CoreBase, Output


@dataclass
class TagWriterCore(CoreBase):
    vehicle_epcs: dict[str, str] = field(default_factory=dict)  # vehicle id -> its own tag's EPC
    user_words: int = 64  # user memory the writer may touch
    written: int = 0
    failed: int = 0
    superseded: int = 0
    last_error: str = ""
    _pending: dict[str, TagMemoryWrite] = field(default_factory=dict, init=False)
    _last_time: dict[str, float] = field(default_factory=dict, init=False)
    _latencies_ms: deque = field(default_factory=lambda: deque(maxlen=200), init=False)

    def handle(self, topic: str, fields: dict[str, str], message: BaseModel) -> list[Output]:
        if not isinstance(message, TagMemoryWrite):
            return self.reject("unexpected_topic", topic)
        vehicle = message.vehicle_id
        epc = self.vehicle_epcs.get(vehicle)
        if epc is None:
            return self.reject("unknown_vehicle", vehicle)
        if message.epc != epc:
            return self.reject("not_our_tag", f"{vehicle}: {message.epc} is not its tag {epc}")
        if message.word_offset + len(message.words) > self.user_words:
            return self.reject("outside_user_memory", f"{message.word_offset}+{len(message.words)}")
        if any(not 0 <= w <= 0xFFFF for w in message.words):
            return self.reject("not_words", vehicle)
        if message.time_s <= self._last_time.get(vehicle, float("-inf")):
            return self.reject("out_of_order", f"{vehicle} t={message.time_s}")
        self._last_time[vehicle] = message.time_s
        if vehicle in self._pending:
            self.superseded += 1  # the older record was never written: the newer one is what counts
        self._pending[vehicle] = message
        return []

    def take(self) -> TagMemoryWrite | None:
        """The next write to make (the newest record of some vehicle), or None."""
        if not self._pending:
            return None
        vehicle = next(iter(self._pending))
        return self._pending.pop(vehicle)

    def completed(self, write: TagMemoryWrite, latency_s: float, error: str | None = None) -> None:
        if error is None:
            self.written += 1
            self._latencies_ms.append(latency_s * 1000)
        else:
            self.failed += 1
            self.last_error = error[:200]
            self.reject("write_failed", f"{write.vehicle_id}: {error}")

    def diagnostics(self) -> dict[str, float | int | str]:
        latencies = sorted(self._latencies_ms)
        out: dict[str, float | int | str] = {
            "tag_writes": self.written,
            "tag_write_failures": self.failed,
            "tag_writes_superseded": self.superseded,
        }
        if latencies:
            out["tag_write_ms_median"] = round(latencies[len(latencies) // 2], 2)
            out["tag_write_ms_max"] = round(latencies[-1], 2)
        if self.last_error:
            out["tag_write_last_error"] = self.last_error
        return out
