"""Reader gateway core: tag reports in reader units -> TagRead messages in physical units.

The same conversion serves every reader link (the sim-mode air interface today, LLRP bytes
decoded by the codec tomorrow): scaling of Impinj phase/RSSI/Doppler, ChannelIndex -> Hz via the
reader's own hop table, and a common time base that stays monotonic per reader.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

from pydantic import BaseModel

from rfidnav.schemas.messages import SimReaderReport, TagRead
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


@dataclass
class _ReaderClock:
    last_time_s: float = -math.inf
    offset_s: float = 0.0  # added to the reader's time after it stepped back (see _to_tag_read)


@dataclass
class ReaderGatewayCore(CoreBase):
    readers: dict[str, ReaderBinding] = field(default_factory=dict)
    reads_published: int = 0
    clock_steps: int = 0
    no_phase: int = 0
    _clocks: dict[str, _ReaderClock] = field(default_factory=dict, init=False)

    def set_hop_table(self, reader_id: str, table_hz: tuple[float, ...]) -> None:
        """The reader's own frequency table, as its capabilities reported it."""
        binding = self.readers.get(reader_id)
        if binding is not None and table_hz:
            self.readers[reader_id] = ReaderBinding(
                binding.reader_id, binding.kind, binding.owner, tuple(table_hz), binding.antennas
            )

    def handle(self, topic: str, fields: dict[str, str], message: BaseModel) -> list[Output]:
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
        clock.last_time_s = time_s
        return TagRead(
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
            peak_rssi_dbm=report.rssi_centi_dbm / 100,
            doppler_hz=None if report.doppler_raw is None else report.doppler_raw / 16,
            user_memory=report.user_memory,
        )

    def diagnostics(self) -> dict[str, float | int | str]:
        return {
            "reads_published": self.reads_published,
            "reader_clock_steps": self.clock_steps,
            "reads_without_phase": self.no_phase,
            "readers": len(self.readers),
        }
