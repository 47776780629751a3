"""Velocity injection: the vehicle's speed reaches the roadside through its tag or V2X.

Two pure cores, one per side of the air gap:
- ``VehicleVelocityCore`` (vehicle host): odometry -> EM4325 user-memory write + V2X report,
  both signed with the vehicle's key.
- ``RsuVelocityCore`` (RSU host): tag reads carrying user memory -> verified velocity reports.
  Records are refused, each reason counted apart: ``velocity_torn`` (CRC), ``velocity_forged``
  (MAC), ``velocity_unknown_key``, ``velocity_replayed`` (a sequence at or behind the replay
  window), ``velocity_stale`` (measured more than MAX_BLOCK_AGE_S before the read).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pydantic import BaseModel

from rfidnav.schemas import velocity_block
from rfidnav.schemas.messages import TagMemoryWrite, TagRead, VehicleOdometry, VelocityReport, VelocitySource
from rfidnav.services.common.core import CoreBase, Output
from rfidnav.services.common.fleet_keys import FleetKeys
from rfidnav.services.common.velocity_auth import sign_report

VELOCITY_BLOCK_WORD_OFFSET = 0
MAX_BLOCK_AGE_S = 2.0
REPLAY_WINDOW_RESET_S = 60.0


@dataclass
class VehicleVelocityCore(CoreBase):
    vehicle_epcs: dict[str, str] = field(default_factory=dict)  # vehicle id -> its tag's EPC
    write_interval_s: float = 0.1  # SPI writes and V2X messages at 10 Hz
    tag_memory: bool = True
    v2x: bool = True
    keys: FleetKeys = field(default_factory=FleetKeys)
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
        signing = self.keys.signing_key(vehicle)
        if signing is None:
            return self.reject("no_vehicle_key", f"{vehicle}: no key provisioned, nothing sent unsigned")
        key_id, key = signing
        self._last_time[vehicle] = message.time_s
        if message.time_s - self._last_sent.get(vehicle, -math.inf) < self.write_interval_s - 1e-9:
            return []
        self._last_sent[vehicle] = message.time_s
        # the counter starts from the clock (0.1 s units), so a restarted vehicle computer goes on
        # ahead of what the RSU has seen instead of replaying its own old sequence numbers
        seq = self._sequence.get(vehicle, int(message.time_s * 10) - 1) + 1
        self._sequence[vehicle] = seq
        outputs: list[Output] = []
        if self.tag_memory:
            words = velocity_block.encode(
                key, epc, seq, message.speed_mps, message.speed_sigma_mps, message.time_s, key_id
            )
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
                    sign_report(
                        VelocityReport(
                            vehicle_id=vehicle,
                            epc=epc,
                            time_s=message.time_s,
                            speed_mps=message.speed_mps,
                            speed_sigma_mps=message.speed_sigma_mps,
                            source=VelocitySource.V2X,
                            sequence=seq % velocity_block.SEQUENCE_WRAP,
                        ),
                        key_id,
                        key,
                    ),
                )
            )
        return outputs


@dataclass
class RsuVelocityCore(CoreBase):
    fleet: dict[str, str] = field(default_factory=dict)  # EPC -> vehicle id (enrolled vehicles)
    keys: FleetKeys | None = field(default_factory=FleetKeys)  # None: MACs unchecked (a replay without the keys)
    decoded: int = 0
    _last_sequence: dict[str, int] = field(default_factory=dict, init=False)
    _last_time: dict[str, float] = field(default_factory=dict, init=False)

    def handle(self, topic: str, fields: dict[str, str], message: BaseModel) -> list[Output]:
        if not isinstance(message, TagRead):
            return self.reject("unexpected_topic", topic)
        if not message.user_memory:
            return []  # a plain inventory read: nothing to decode
        epc = message.epc
        vehicle = self.fleet.get(epc)
        claimed = velocity_block.key_id_of(message.user_memory)
        key = self.keys.key(vehicle, claimed) if self.keys and vehicle is not None and claimed is not None else None
        try:
            block = velocity_block.decode(message.user_memory, epc, key, check_mac=self.keys is not None)
        except velocity_block.VelocityBlockError as exc:
            if exc.reason is velocity_block.Refusal.NO_RECORD and not any(message.user_memory):
                return []  # blank memory: the vehicle has written nothing yet
            return self.reject(f"velocity_{exc.reason.value}", f"{epc}: {exc}")
        last = self._last_sequence.get(epc)
        if block.sequence == last:
            return []  # the same record read again: the vehicle has not written a new one yet
        measured_at = velocity_block.unwrap_time(block.time_ms_mod, message.time_s)
        if message.time_s - measured_at > MAX_BLOCK_AGE_S:
            return self.reject("velocity_stale", f"{epc} age {message.time_s - measured_at:.2f}s")
        # The window needs to span only the freshness bound (an older copy is stale anyway): a
        # vehicle back after a long absence, its counter wrapped, starts a new one.
        if measured_at - self._last_time.get(epc, -math.inf) > REPLAY_WINDOW_RESET_S:
            last = None
        if last is not None and not velocity_block.sequence_newer(block.sequence, last):
            return self.reject("velocity_replayed", f"{epc}: sequence {block.sequence} after {last}")
        if measured_at <= self._last_time.get(epc, -math.inf):
            return self.reject("velocity_replayed", f"{epc}: measured t={measured_at}, not after the last")
        self._last_sequence[epc] = block.sequence
        self._last_time[epc] = measured_at
        self.decoded += 1
        if vehicle is None:  # (only when MACs go unchecked: a replay)
            vehicle = epc
        # Published under this RSU's key (its reader's id where the key gave none: a replay), so
        # that access control lets each RSU write only what it decoded itself.
        rsu = fields.get("rsu") or message.reader_id
        return [
            Output(
                "rsu_velocity",
                {"rsu": rsu, "vehicle": vehicle},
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
