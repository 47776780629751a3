"""Speed sources for the ``odometry`` topic, as pure decoders (bytes or text in, odometry out).

- ``CanSpeedDecoder``: one signal of one CAN frame, decoded with the vehicle's DBC (cantools);
  its unit comes from the DBC (km/h, m/s, mph, kn) unless the profile sets a scale.
- ``NmeaSpeedDecoder``: GNSS speed over ground from NMEA 0183 RMC or VTG sentences (pynmea2), as a
  receiver or gpsd's raw NMEA stream gives them.

Every frame or sentence that does not yield a speed is a counted rejection with its reason
(wrong frame, undecodable, checksum, no fix, implausible, out of order), never an exception.
The shells (``rfidnav.services.vehicle_io.main``) own the buses, sockets and clocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import UTC, datetime

from rfidnav.schemas.messages import VehicleOdometry
from rfidnav.services.common.core import CoreBase

UNIT_TO_MPS = {"km/h": 1 / 3.6, "kph": 1 / 3.6, "m/s": 1.0, "mph": 0.44704, "kn": 0.514444, "knots": 0.514444}
MAX_SPEED_MPS = 100.0  # the odometry schema's bound
KNOTS = 0.514444


@dataclass(kw_only=True)
class SpeedSource(CoreBase):
    """What every speed decoder shares: the bounds, the time order, the odometry it makes."""

    vehicle_id: str
    sigma_mps: float = 0.1
    decoded: int = 0
    _last_time: float = field(default=-math.inf, init=False)

    def _odometry(self, speed: float, time_s: float) -> VehicleOdometry | None:
        if not math.isfinite(speed) or abs(speed) > MAX_SPEED_MPS:
            self.reject("implausible", f"{speed} m/s")
            return None
        if not math.isfinite(time_s) or time_s <= self._last_time:
            self.reject("out_of_order", f"t={time_s}")
            return None
        self._last_time = time_s
        self.decoded += 1
        return VehicleOdometry(
            vehicle_id=self.vehicle_id, time_s=time_s, speed_mps=abs(speed), speed_sigma_mps=self.sigma_mps
        )

    def diagnostics(self) -> dict[str, float | int | str]:
        return {"speeds_decoded": self.decoded}


@dataclass(kw_only=True)
class CanSpeedDecoder(SpeedSource):
    """``database``: a cantools database; ``message``: the frame's name in it; ``signal``: the speed."""

    database: object
    message: str
    signal: str
    scale: float | None = None  # m/s per DBC unit; None: from the signal's unit
    sigma_mps: float = 0.05
    _frame_id: int = field(init=False)

    def __post_init__(self) -> None:
        frame = self.database.get_message_by_name(self.message)  # type: ignore[attr-defined]
        self._frame = frame
        self._frame_id = frame.frame_id
        if self.scale is None:
            unit = (frame.get_signal_by_name(self.signal).unit or "").strip().lower()
            if unit not in UNIT_TO_MPS:
                raise ValueError(f"signal {self.signal} has unit {unit!r}: set a scale (m/s per unit) in the profile")
            self.scale = UNIT_TO_MPS[unit]

    @property
    def frame_id(self) -> int:
        return self._frame_id

    def decode(self, frame_id: int, data: bytes, time_s: float) -> VehicleOdometry | None:
        if frame_id != self._frame_id:
            self.reject("other_frame", f"0x{frame_id:x}")
            return None
        try:
            value = self._frame.decode(bytes(data), decode_choices=False)[self.signal]
        except Exception as exc:  # noqa: BLE001 - cantools raises many kinds for a bad frame
            self.reject("undecodable", f"0x{frame_id:x}: {exc}"[:200])
            return None
        return self._odometry(float(value) * float(self.scale or 1.0), time_s)


@dataclass(kw_only=True)
class NmeaSpeedDecoder(SpeedSource):
    """RMC gives speed over ground in knots with the UTC time and date (used as the measurement
    time); VTG gives km/h without a time (the host's receive time is used). ``sigma_mps``: a
    typical receiver's speed accuracy (NMEA carries none)."""

    def decode(self, line: str, received_s: float) -> VehicleOdometry | None:
        import pynmea2  # type: ignore[import-untyped]

        text = line.strip()
        if not text.startswith("$"):
            self.reject("not_nmea", text[:40])
            return None
        try:
            sentence = pynmea2.parse(text, check=True)
        except pynmea2.ChecksumError:
            self.reject("checksum", text[:40])
            return None
        except pynmea2.ParseError as exc:
            self.reject("undecodable", str(exc)[:200])
            return None
        kind = getattr(sentence, "sentence_type", "")
        if kind == "RMC":
            if getattr(sentence, "status", "") != "A":
                self.reject("no_fix", text[:40])
                return None
            knots = _number(getattr(sentence, "spd_over_grnd", None))
            stamp, day = getattr(sentence, "timestamp", None), getattr(sentence, "datestamp", None)
            if knots is None or stamp is None or day is None:
                self.reject("incomplete", text[:40])
                return None
            measured = datetime.combine(day, stamp).replace(tzinfo=UTC).timestamp()
            return self._odometry(knots * KNOTS, measured)
        if kind == "VTG":
            kmh = _number(getattr(sentence, "spd_over_grnd_kmph", None))
            if kmh is None:
                self.reject("incomplete", text[:40])
                return None
            return self._odometry(kmh / 3.6, received_s)
        self.reject("other_sentence", kind)
        return None


def _number(value: object) -> float | None:
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None
