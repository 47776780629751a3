"""Reader gateway core: tag reports in reader units -> TagRead messages in physical units, and
lane positioning's read commands -> what a bumper reader is to do.

The same conversion serves every reader link (the simulator's air interface on the bus, or LLRP
bytes decoded by the codec): scaling of Impinj phase/RSSI/Doppler, ChannelIndex -> Hz via the
reader's own hop table, and a common time base that stays monotonic per reader. A bumper
reader's read command becomes an ``AttemptPlan`` on the reader's own clock (the LLRP client runs
it as a timed ROSpec), and each attempt the reader reports running becomes a ``ReadAttempt``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

from pydantic import BaseModel

from rfidnav.schemas.messages import MAX_TIME_S, ReadAttempt, ReadCommand, SimReaderReport, TagRead
from rfidnav.schemas.rf_bands import PHASE_RAW_FULL_SCALE
from rfidnav.services.common.core import CoreBase, Output


class TagReportLike(Protocol):
    """A reader's tag report in its own units: the simulator's ``RawTagReport`` or the LLRP
    codec's ``TagReport`` tuple (parsed straight from the bytes, no model on the hot path)."""

    @property
    def antenna_id(self) -> int: ...
    @property
    def epc(self) -> str: ...
    @property
    def first_seen_us(self) -> int: ...
    @property
    def channel_index(self) -> int: ...
    @property
    def phase_raw(self) -> int | None: ...
    @property
    def rssi_centi_dbm(self) -> int: ...
    @property
    def doppler_raw(self) -> int | None: ...
    @property
    def user_memory(self) -> list[int] | None: ...


_HEX = re.compile(r"^[0-9a-f]{4,64}$")


@dataclass(frozen=True)
class ReaderBinding:
    """Where one reader's reads go on the bus."""

    reader_id: str
    kind: Literal["rsu", "vehicle"]
    owner: str  # rsu id or vehicle id
    hop_table_hz: tuple[float, ...]
    antennas: frozenset[int] = frozenset()


CLOCK_STEP_S = 0.5  # a reader time this far behind its last is a clock step, not reordering
MAX_PLAN_AHEAD_S = 60.0  # a plan whose first attempt is further ahead than this is not believed


@dataclass(frozen=True)
class AttemptPlan:
    """What one bumper reader is to do, on its own clock: nothing (``reading`` false), or timed
    attempts of ``duration_ms``, the first at ``first_start_us`` (None: at once) and then every
    ``period_ms`` (0: once). ``count``: how many attempts a plan aimed at ``target_epc`` holds
    (None: a search, until the next command)."""

    reading: bool
    duration_ms: int = 0
    period_ms: int = 0
    first_start_us: int | None = None
    count: int | None = None
    target_epc: str | None = None

    @property
    def planned(self) -> bool:
        return self.count is not None

    def continues(self, running: AttemptPlan) -> bool:
        """Whether this plan is, within a tenth of its spacing, what is left of ``running``: the
        same attempts, less those already due. Then the running plan stays, because replacing a
        reader's ROSpec can end an attempt under way; a scheduler re-plans on every speed
        report, and most of those plans move the attempts by millimetres of road."""
        if (self.reading, self.duration_ms, self.target_epc) != (
            running.reading,
            running.duration_ms,
            running.target_epc,
        ):
            return False
        if not self.reading:
            return True
        last_one = self.count == 1  # the last attempt left has no spacing of its own to compare
        if not last_one and abs(self.period_ms - running.period_ms) > max(1, 0.02 * running.period_ms):
            return False
        if self.count is None and running.count is None:
            return True  # one search, its period as good as the same: its phase is its own
        if self.first_start_us is None or running.first_start_us is None:
            return self.first_start_us is None and running.first_start_us is None and not self.planned
        if self.count is None or running.count is None or running.period_ms == 0:
            return self.first_start_us == running.first_start_us and self.count == running.count
        period_us = running.period_ms * 1000
        skipped = round((self.first_start_us - running.first_start_us) / period_us)
        drift_us = self.first_start_us - (running.first_start_us + skipped * period_us)
        return 0 <= skipped and self.count == running.count - skipped and abs(drift_us) <= period_us / 10


@dataclass
class _ReaderClock:
    last_time_s: float = -math.inf
    offset_s: float = 0.0  # added to the reader's time after it stepped back (see _to_tag_read)


@dataclass
class ReaderGatewayCore(CoreBase):
    readers: dict[str, ReaderBinding] = field(default_factory=dict)
    attempt_duration_s: float = 0.025  # the site's T (eq. 17), for commands that do not say
    reads_published: int = 0
    clock_steps: int = 0
    no_phase: int = 0
    plans: int = 0
    attempts: int = 0
    attempts_read: int = 0
    _clocks: dict[str, _ReaderClock] = field(default_factory=dict, init=False)
    _last_read: dict[str, str] = field(default_factory=dict, init=False)  # bumper reader -> last EPC read
    _last_start_us: dict[str, int] = field(default_factory=dict, init=False)  # bumper reader -> last attempt start

    def bumper_reader_of(self, vehicle_id: str) -> str | None:
        return next((b.reader_id for b in self.readers.values() if b.kind == "vehicle" and b.owner == vehicle_id), None)

    def plan_for(self, command: ReadCommand, key_vehicle: str | None = None) -> tuple[str, AttemptPlan] | None:
        """A read command -> (its vehicle's bumper reader, what that reader is to do), or None:
        not a reader of ours or not the vehicle its key names (counted), or a plan for the tag
        the reader has just read (moot: the command was sent before that read reached the
        scheduler)."""
        if key_vehicle is not None and key_vehicle != command.vehicle_id:
            self.reject("vehicle_mismatch", f"key {key_vehicle}, command {command.vehicle_id}")
            return None
        reader_id = self.bumper_reader_of(command.vehicle_id)
        if reader_id is None:
            self.reject("unknown_vehicle", command.vehicle_id)
            return None
        if not command.reading:
            self.plans += 1
            return reader_id, AttemptPlan(False)
        duration_ms = max(1, round((command.attempt_duration_s or self.attempt_duration_s) * 1000))
        offset_s = self._clocks.get(reader_id, _ReaderClock()).offset_s
        times = sorted(t for t in command.attempt_times_s if t >= command.time_s - 1e-6)
        if command.attempt_times_s:
            if command.target_epc is not None and self._last_read.get(reader_id) == command.target_epc:
                return None
            if not times or times[0] - command.time_s > MAX_PLAN_AHEAD_S:
                self.reject("stale_or_far_plan", f"{command.vehicle_id} t={command.time_s} first={times[:1]}")
                return None
            spacing_s = (times[-1] - times[0]) / (len(times) - 1) if len(times) > 1 else 0.0
            # One reader runs one attempt at a time: a spacing shorter than an attempt is not a plan
            # it can keep, so the attempts follow each other back to back.
            period_ms = max(round(spacing_s * 1000), duration_ms) if len(times) > 1 else 0
            first_us = round((times[0] - offset_s) * 1e6)
            self.plans += 1
            return reader_id, AttemptPlan(True, duration_ms, period_ms, first_us, len(times), command.target_epc)
        period_s = command.attempt_period_s
        period_ms = max(round(period_s * 1000), duration_ms) if period_s else duration_ms
        self.plans += 1
        # a search keeps its phase: its next attempt one period after the last one, not at once
        # (a vehicle pulling away re-sent its search at every 10 % of speed, and each new one
        # started with an attempt: 14 attempts in 1.4 s that could read nothing)
        last = self._last_start_us.get(reader_id)
        next_us = None if last is None else last + period_ms * 1000
        return reader_id, AttemptPlan(True, duration_ms, period_ms, next_us)

    def attempt(
        self, reader_id: str, start_us: int, stop_us: int, epcs: Sequence[str], plan: AttemptPlan | None
    ) -> list[Output]:
        """The reader ran an attempt from ``start_us`` to ``stop_us`` (its clock) and read ``epcs``."""
        binding = self.readers.get(reader_id)
        if binding is None or binding.kind != "vehicle":
            return self.reject("unknown_reader", reader_id)
        offset_s = self._clocks.get(reader_id, _ReaderClock()).offset_s
        read = sorted({e.lower() for e in epcs if _HEX.match(e.lower())})
        self.attempts += 1
        self.attempts_read += bool(read)
        self._last_start_us[reader_id] = start_us
        if read:
            self._last_read[reader_id] = read[-1]
        message = ReadAttempt(
            vehicle_id=binding.owner,
            reader_id=reader_id,
            time_s=start_us / 1e6 + offset_s,
            duration_s=max(stop_us - start_us, 0) / 1e6,
            epcs=read[:64],
            planned=plan is not None and plan.planned,
            target_epc=None if plan is None else plan.target_epc,
        )
        return [Output("read_attempt", {"vehicle": binding.owner}, message)]

    def set_hop_table(self, reader_id: str, table_hz: tuple[float, ...]) -> None:
        """The reader's own frequency table, as its capabilities reported it."""
        binding = self.readers.get(reader_id)
        if binding is not None and table_hz:
            self.readers[reader_id] = ReaderBinding(
                binding.reader_id, binding.kind, binding.owner, tuple(table_hz), binding.antennas
            )

    def handle(self, topic: str, fields: dict[str, str], message: BaseModel) -> list[Output]:
        if topic == "read_command":
            return []  # on the bus link the simulator's air interface carries read commands out
        if topic != "sim_reader_raw" or not isinstance(message, SimReaderReport):
            return self.reject("unexpected_topic", topic)
        return self.convert(message.reader_id, message.reports, host_time_s=message.time_s)

    def convert(self, reader_id: str, reports: Sequence[TagReportLike], host_time_s: float) -> list[Output]:
        binding = self.readers.get(reader_id)
        if binding is None:
            return self.reject("unknown_reader", reader_id)
        clock = self._clocks.setdefault(reader_id, _ReaderClock())
        outputs = []
        for report in sorted(reports, key=lambda r: r.first_seen_us):
            read = self._to_tag_read(binding, clock, report, host_time_s)
            if read is None:
                continue
            if binding.kind == "rsu":
                outputs.append(Output("rsu_tag_read", {"rsu": binding.owner, "antenna": read.antenna_id}, read))
            else:
                self._last_read[reader_id] = read.epc
                outputs.append(Output("bumper_tag_read", {"vehicle": binding.owner}, read))
        self.reads_published += len(outputs)
        return outputs

    def _to_tag_read(
        self, binding: ReaderBinding, clock: _ReaderClock, report: TagReportLike, host_time_s: float
    ) -> TagRead | None:
        epc = report.epc.lower()
        if not _HEX.match(epc):
            self.reject("bad_epc", report.epc)
            return None
        if binding.antennas and report.antenna_id not in binding.antennas:
            self.reject("unknown_antenna", f"{binding.reader_id}/{report.antenna_id}")
            return None
        if not 1 <= report.channel_index <= len(binding.hop_table_hz):
            self.reject("bad_channel_index", f"{binding.reader_id} channel {report.channel_index}")
            return None
        phase_missing = report.phase_raw is None
        if not phase_missing and not 0 <= report.phase_raw < PHASE_RAW_FULL_SCALE:  # type: ignore[operator]
            self.reject("bad_phase", str(report.phase_raw))
            return None
        if phase_missing:
            self.no_phase += 1  # still published (its user memory may hold a velocity), flagged
        time_s = report.first_seen_us / 1e6 + clock.offset_s
        if time_s <= clock.last_time_s:
            if clock.last_time_s - time_s > CLOCK_STEP_S:
                # The reader's clock stepped back (NTP correction, reboot): re-base it so its reads
                # keep their spacing (forcing each to last + 1 us collapsed 10 s of reads into
                # microseconds).
                clock.offset_s += clock.last_time_s - time_s + 1e-3
                self.clock_steps += 1
                time_s = report.first_seen_us / 1e6 + clock.offset_s
            else:  # reads reported a little out of order (antennas, report batching)
                time_s = clock.last_time_s + 1e-6
        rssi_dbm = report.rssi_centi_dbm / 100
        doppler_ok = report.doppler_raw is None or abs(report.doppler_raw) <= 16 * 10_000
        in_range = -200.0 <= rssi_dbm <= 50.0 and 1 <= report.antenna_id <= 65535 and abs(time_s) <= MAX_TIME_S
        if not (in_range and doppler_ok and report.first_seen_us >= 0):
            self.reject("bad_report", f"{binding.reader_id}: antenna {report.antenna_id}, {rssi_dbm} dBm, t={time_s}")
            return None
        clock.last_time_s = time_s
        # Every field is checked above or comes typed from the codec (u16 words, s16 Doppler), so
        # the model is built without validating it again: that was a fifth of the gateway's time
        # at 20,000 reads/s. (Consumers validate what they receive.)
        return TagRead.model_construct(
            reader_id=binding.reader_id,
            antenna_id=report.antenna_id,
            epc=epc,
            reader_time_us=report.first_seen_us,
            host_time_s=host_time_s,
            time_s=time_s,
            channel_index=report.channel_index,
            frequency_hz=binding.hop_table_hz[report.channel_index - 1],
            phase_rad=0.0 if report.phase_raw is None else report.phase_raw * 2 * math.pi / PHASE_RAW_FULL_SCALE,
            phase_missing=True if phase_missing else None,
            peak_rssi_dbm=rssi_dbm,
            doppler_hz=None if report.doppler_raw is None else report.doppler_raw / 16,
            user_memory=report.user_memory,
        )

    def diagnostics(self) -> dict[str, float | int | str]:
        return {
            "reads_published": self.reads_published,
            "reader_clock_steps": self.clock_steps,
            "reads_without_phase": self.no_phase,
            "readers": len(self.readers),
            "bumper_plans": self.plans,
            "bumper_attempts": self.attempts,
            "bumper_attempts_read": self.attempts_read,
        }
