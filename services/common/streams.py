"""Time checks and bounded per-stream state, shared by every core (pure: times come from messages).

A core keeps state per stream (per antenna and tag, per vehicle). Left alone that state grows
with every EPC anyone cares to send and trusts every time stamp: one read dated +1000 s made
every later real read of its tag "out of order" until restart. ``StreamClock`` admits one
message at a time and says why it will not:

- ``future_dated``: more than ``future_tolerance_s`` ahead of the newest time the core has
  accepted. A real clock step forward (a reader rebooted onto GNSS time, or only a road quiet for
  longer than the tolerance) is confirmed by ``confirmations`` consecutive future messages that
  agree with one another, and re-bases; a caller that passes the message (``hold``) gets the
  ones before the confirmation back (``released``) instead of losing them, or, when the present
  resumes, back as outliers to count (``dropped``).
- ``duplicate``: the same stream at exactly its last time (a read or range delivered twice).
- ``out_of_order``: older than the stream's last time. A stream that keeps arriving more than
  ``step_back_s`` in its own past (``confirmations`` times in a row) has had its clock stepped
  back, or was wedged by one bad message: its state is dropped and it starts again
  (``Admission.rebased``).
- ``table_full``: a new stream while ``max_streams`` are live and even the least recently seen
  of them was heard within ``reclaim_idle_s``. Otherwise that one makes room (``reclaimed``,
  handed back as ``last_reclaimed``): a flood of fake EPCs then churns through the table among
  itself, while a real tag, read many times a second, is never the least recent and a new real
  tag still finds a place.

Streams idle for ``idle_s`` of message time are evicted (``evictions_due`` hands their keys back
so the core drops what it holds for them).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Generic, TypeVar

K = TypeVar("K", bound=Hashable)


class Admission(str, Enum):
    ACCEPTED = "accepted"
    REBASED = "rebased"  # accepted, after a confirmed clock step: the stream's old state is void
    FUTURE_DATED = "future_dated"
    DUPLICATE = "duplicate"
    OUT_OF_ORDER = "out_of_order"
    TABLE_FULL = "table_full"

    @property
    def admitted(self) -> bool:
        return self in (Admission.ACCEPTED, Admission.REBASED)


@dataclass
class StreamClock(Generic[K]):
    future_tolerance_s: float = 5.0
    step_back_s: float = 2.0
    confirmations: int = 5
    max_streams: int = 5000
    idle_s: float = 60.0
    reclaim_idle_s: float = 1.0
    now_s: float | None = field(default=None, init=False)
    clock_steps: int = field(default=0, init=False)
    evicted: int = field(default=0, init=False)
    reclaimed: int = field(default=0, init=False)
    last_reclaimed: K | None = field(default=None, init=False)  # the stream the last admit dropped, if any
    _last: OrderedDict[K, float] = field(default_factory=OrderedDict, init=False)  # least recently heard first
    _behind: dict[K, int] = field(default_factory=dict, init=False)  # consecutive reads far in the stream's past
    _ahead: list[float] = field(default_factory=list, init=False)  # consecutive future-dated times
    # the messages behind those times, when the caller gave them (``admit(..., hold=...)``): once
    # the step is confirmed they are released in order, else dropped as the outliers they were
    _held: list[tuple[K, float, Any]] = field(default_factory=list, init=False)
    _released: list[Any] = field(default_factory=list, init=False)
    _dropped: list[Any] = field(default_factory=list, init=False)
    _since_sweep: int = field(default=0, init=False)
    # How many admitted messages stand within the tolerance of the present since it last leapt
    # (the first message, or a confirmed step), and the consecutive admitted ones far behind
    # it. A present that few messages vouch for and the traffic keeps arriving far behind was
    # one message's doing: the core's first message, dated 1e6 s by a forger, had set it, and
    # every real stream was then "idle" by it, due for eviction at the next sweep.
    _support: int = field(default=0, init=False)
    _far_behind: list[float] = field(default_factory=list, init=False)
    _voided: list[K] = field(default_factory=list, init=False)  # streams dated ahead of a re-based present
    # the first message's time and what the caller held it as: if the present it set is voided,
    # it comes back from ``dropped`` (it was future-dated after all: count it)
    _founder: tuple[float, Any] | None = field(default=None, init=False)

    def __len__(self) -> int:
        return len(self._last)

    def admit(self, key: K, time_s: float, hold: Any = None) -> Admission:
        """Whether a message of stream ``key`` at ``time_s`` may be used now. With ``hold`` (the
        message), a future-dated one is kept rather than lost: a quiet road longer than the
        tolerance makes the next vehicle's first reads look like a clock step, and once
        ``confirmations`` agreeing ones confirm it, the held ones come back from ``released``
        (use them before this message); if the present resumes instead they come back from
        ``dropped`` (count them as rejected then)."""
        self.last_reclaimed = None
        if self.now_s is not None and time_s > self.now_s + self.future_tolerance_s:
            self._ahead.append(time_s)
            agreeing = max(self._ahead) - min(self._ahead) <= self.future_tolerance_s
            if len(self._ahead) < self.confirmations or not agreeing:
                if not agreeing:
                    self._ahead = [time_s]
                    self._drop_held()
                if hold is not None:
                    self._held.append((key, time_s, hold))
                return Admission.FUTURE_DATED
            self.now_s = min(self._ahead)  # a confirmed step forward: the clock moved, not one message
            self.clock_steps += 1
            self._support = len(self._ahead)
            self._ahead.clear()
            held, self._held = self._held, []
            for held_key, held_time, message in held:
                (self._released if self._admit_stream(held_key, held_time).admitted else self._dropped).append(message)
            return self._admit_stream(key, time_s)
        self._ahead.clear()
        self._drop_held()  # the present goes on: the future-dated ones were outliers
        if self.now_s is None:
            self._founder = (time_s, hold)
        return self._admit_stream(key, time_s)

    def follow(self, now_s: float | None) -> None:
        """Another clock of the same core (its reads', say) has admitted ``now_s``: this one's
        present is at least that. A core's velocity reports fall silent while a vehicle is out
        of range and resume with its reads, which already moved the core's present on; held
        messages that are no longer ahead of it are released (``released``)."""
        if now_s is None or (self.now_s is not None and now_s <= self.now_s):
            return
        if self.now_s is None or now_s > self.now_s + self.future_tolerance_s:
            self._support = 0  # a leap none of this clock's own messages vouch for (yet)
        self.now_s = now_s
        keep = []
        for key, time_s, message in self._held:
            if time_s <= now_s + self.future_tolerance_s:
                (self._released if self._admit_stream(key, time_s).admitted else self._dropped).append(message)
            else:
                keep.append((key, time_s, message))
        self._held = keep
        self._ahead = [time_s for _, time_s, _ in keep]

    def _drop_held(self) -> None:
        self._dropped += [message for _, _, message in self._held]
        self._held.clear()

    def released(self) -> list[Any]:
        """Held messages whose clock step was confirmed, oldest first (taken: each once)."""
        out, self._released = self._released, []
        return out

    def dropped(self) -> list[Any]:
        """Held messages that turned out to be outliers (taken: each once)."""
        out, self._dropped = self._dropped, []
        return out

    def _admit_stream(self, key: K, time_s: float) -> Admission:
        last = self._last.get(key)
        verdict = Admission.ACCEPTED
        if last is not None and time_s <= last:
            if time_s == last:
                return Admission.DUPLICATE
            if last - time_s <= self.step_back_s:
                return Admission.OUT_OF_ORDER
            behind = self._behind.get(key, 0) + 1
            if behind < self.confirmations:
                self._behind[key] = behind
                return Admission.OUT_OF_ORDER
            self.clock_steps += 1
            verdict = Admission.REBASED
        elif last is None and len(self._last) >= self.max_streams:
            oldest_key, oldest = next(iter(self._last.items()))
            if self.now_s is not None and oldest >= self.now_s - self.reclaim_idle_s:
                return Admission.TABLE_FULL
            self.forget(oldest_key)
            self.reclaimed += 1
            self.last_reclaimed = oldest_key
        self._behind.pop(key, None)
        self._last[key] = time_s
        self._last.move_to_end(key)
        self._follow_present(time_s)
        return verdict

    def _follow_present(self, time_s: float) -> None:
        """The core's present after admitting a message at ``time_s`` (see ``_support``)."""
        if self.now_s is None:
            self.now_s, self._support = time_s, 1
            return
        if time_s >= self.now_s - self.future_tolerance_s:
            self._support += 1
            self._far_behind.clear()
            self.now_s = max(self.now_s, time_s)
            return
        if self._support >= self.confirmations:
            self._founder = None
            return  # a well-founded present: a stream behind it is that stream's business
        self._far_behind.append(time_s)
        if len(self._far_behind) < self.confirmations:
            return
        self.now_s = max(self._far_behind)
        self._support = len(self._far_behind)
        self._far_behind.clear()
        self.clock_steps += 1
        # the streams the void present came from are void too: the core forgets them
        # (``evictions_due`` hands them back)
        void = [key for key, last in self._last.items() if last > self.now_s + self.future_tolerance_s]
        for key in void:
            self.forget(key)
        self._voided += void
        founder, self._founder = self._founder, None
        if founder is not None and founder[1] is not None and founder[0] > self.now_s + self.future_tolerance_s:
            self._dropped.append(founder[1])

    def evictions_due(self, every: int = 1000) -> list[K]:
        """Call before each ``admit``: every ``every`` messages, or when the table is full, the
        streams to evict (see ``sweep``); otherwise nothing."""
        self._since_sweep += 1
        if self._voided:
            void, self._voided = self._voided, []
            return void
        full = len(self._last) >= self.max_streams
        if self._since_sweep >= (every // 10 if full else every):  # full: sweep sooner, never per message
            return self.sweep()
        return []

    def sweep(self) -> list[K]:
        """Evict every stream idle for ``idle_s``; the keys evicted, for the core to forget."""
        self._since_sweep = 0
        if self.now_s is None:
            return []
        cutoff = self.now_s - self.idle_s
        gone = [key for key, last in self._last.items() if last < cutoff]
        for key in gone:
            del self._last[key]
            self._behind.pop(key, None)
        self.evicted += len(gone)
        return gone

    def forget(self, key: K) -> None:
        self._last.pop(key, None)
        self._behind.pop(key, None)
