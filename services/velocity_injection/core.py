"""Velocity injection: the vehicle's speed reaches the roadside through its tag or V2X.

Two pure cores, one per side of the air gap:
- ``VehicleVelocityCore`` (vehicle host): odometry -> EM4325 user-memory write + V2X report.
- ``RsuVelocityCore`` (RSU host): tag reads carrying user memory -> decoded velocity reports.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pydantic import BaseModel

from rfidnav.schemas import velocity_block
from rfidnav.schemas.messages import TagMemoryWrite, TagRead, VehicleOdometry, VelocityReport, VelocitySource
from rfidnav.services.common.core import CoreBase, Output

VELOCITY_BLOCK_WORD_OFFSET = 0
MAX_BLOCK_AGE_S = 2.0


@dataclass
class VehicleVelocityCore(CoreBase):
    vehicle_epcs: dict[str, str] = field(default_factory=dict)  # vehicle id -> its tag's EPC
    write_interval_s: float = 0.1  # SPI writes and V2X messages at 10 Hz
    tag_memory: bool = True
    v2x: bool = True
    _last_time: dict[str, float] = field(default_factory=dict, init=False)
    _last_sent: dict[str, float] = field(default_factory=dict, init=False)
    _sequence: dict[str, int] = field(default_factory=dict, init=False)

    def handle(self, topic: str, fields: dict[str, str], message: BaseModel) -> list[Output]:
        if not isinstance(message, VehicleOdometry):
            return self.reject("unexpected_topic", topic)
        vehicle = message.vehicle_id
        epc = self.vehicle_epcs.get(vehicle)
        if epc is None:
            return self.reject("unknown_vehicle", vehicle)
        if message.time_s <= self._last_time.get(vehicle, -math.inf):
            return self.reject("out_of_order", f"{vehicle} t={message.time_s}")
        self._last_time[vehicle] = message.time_s
        if message.time_s - self._last_sent.get(vehicle, -math.inf) < self.write_interval_s - 1e-9:
            return []
        self._last_sent[vehicle] = message.time_s
        seq = self._sequence.get(vehicle, -1) + 1
        self._sequence[vehicle] = seq
        outputs: list[Output] = []
        if self.tag_memory:
            words = velocity_block.encode(seq, message.speed_mps, message.speed_sigma_mps, message.time_s)
            outputs.append(
                Output(
                    "tag_memory_write",
                    {"vehicle": vehicle},
                    TagMemoryWrite(
                        vehicle_id=vehicle,
                        epc=epc,
                        time_s=message.time_s,
                        word_offset=VELOCITY_BLOCK_WORD_OFFSET,
                        words=words,
                    ),
                )
            )
        if self.v2x:
            outputs.append(
                Output(
                    "velocity",
                    {"vehicle": vehicle, "source": VelocitySource.V2X.value},
                    VelocityReport(
                        vehicle_id=vehicle,
                        epc=epc,
                        time_s=message.time_s,
                        speed_mps=message.speed_mps,
                        speed_sigma_mps=message.speed_sigma_mps,
                        source=VelocitySource.V2X,
                        sequence=seq,
                    ),
                )
            )
        return outputs


@dataclass
class RsuVelocityCore(CoreBase):
    fleet: dict[str, str] = field(default_factory=dict)  # EPC -> vehicle id (enrolled vehicles)
    decoded: int = 0
    _last_sequence: dict[str, int] = field(default_factory=dict, init=False)
    _last_time: dict[str, float] = field(default_factory=dict, init=False)

    def handle(self, topic: str, fields: dict[str, str], message: BaseModel) -> list[Output]:
        if not isinstance(message, TagRead):
            return self.reject("unexpected_topic", topic)
        if not message.user_memory:
            return []  # a plain inventory read: nothing to decode
        try:
            block = velocity_block.decode(message.user_memory)
        except velocity_block.VelocityBlockError as exc:
            return self.reject("bad_velocity_block", f"{message.epc}: {exc}")
        epc = message.epc
        if block.sequence == self._last_sequence.get(epc):
            return []  # the same record read again: the vehicle has not written a new one yet
        measured_at = velocity_block.unwrap_time(block.time_ms_mod, message.time_s)
        if message.time_s - measured_at > MAX_BLOCK_AGE_S:
            return self.reject("stale_velocity_block", f"{epc} age {message.time_s - measured_at:.2f}s")
        if measured_at <= self._last_time.get(epc, -math.inf):
            return self.reject("out_of_order", f"{epc} t={measured_at}")
        self._last_sequence[epc] = block.sequence
        self._last_time[epc] = measured_at
        self.decoded += 1
        vehicle = self.fleet.get(epc, epc)
        return [
            Output(
                "velocity",
                {"vehicle": vehicle, "source": VelocitySource.TAG_MEMORY.value},
                VelocityReport(
                    vehicle_id=vehicle,
                    epc=epc,
                    time_s=measured_at,
                    speed_mps=block.speed_mps,
                    speed_sigma_mps=max(block.sigma_mps, 0.001),
                    source=VelocitySource.TAG_MEMORY,
                    sequence=block.sequence,
                ),
            )
        ]

    def diagnostics(self) -> dict[str, float | int | str]:
        return {"velocity_blocks_decoded": self.decoded}


@dataclass
class VelocityInjectionCore(CoreBase):
    """One process may serve both sides (the sim profile); a real host runs one of them."""

    vehicle: VehicleVelocityCore | None = None
    rsu: RsuVelocityCore | None = None

    def handle(self, topic: str, fields: dict[str, str], message: BaseModel) -> list[Output]:
        part = self.vehicle if topic == "odometry" else self.rsu if topic == "rsu_tag_read" else None
        if part is None:
            return self.reject("unexpected_topic", topic)
        outputs = part.handle(topic, fields, message)
        for rejection in part.drain_rejections():
            self.reject(rejection.reason, rejection.detail)
        return outputs

    def diagnostics(self) -> dict[str, float | int | str]:
        return self.rsu.diagnostics() if self.rsu else {}
