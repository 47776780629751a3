"""RFID-ANS road tags: the 64-bit tag data of supplement section 4, inside a 96-bit EPC.

The 64 bits are 50 bits of coordinates (two 25-bit fields, each a sign bit and the magnitude
``degrees * 60000 + thousandths of a minute``, i.e. the ``xxx-xx.xxx`` notation of the
supplement), 3 bits of lane direction and 11 bits of road name. The EPC adds what the vehicle
also needs:

    bits 95..88  header 0x3A (RFID-ANS v1)
    bits 87..24  the 64-bit tag data:  latitude(25) | longitude(25) | direction(3) | road(11)
    bits 23..16  lane index
    bits 15..0   tag serial along the road
"""

from __future__ import annotations

from dataclasses import dataclass

HEADER = 0x3A
_COORD_BITS = 25
_MAG_MASK = (1 << (_COORD_BITS - 1)) - 1


class RoadTagError(ValueError):
    pass


def _encode_coordinate(degrees: float) -> int:
    sign = 1 if degrees < 0 else 0
    milli_minutes = round(abs(degrees) * 60_000)
    if milli_minutes > _MAG_MASK:
        raise RoadTagError(f"coordinate {degrees} out of range")
    return (sign << (_COORD_BITS - 1)) | milli_minutes


def _decode_coordinate(field: int) -> float:
    value = (field & _MAG_MASK) / 60_000
    return -value if field >> (_COORD_BITS - 1) else value


@dataclass(frozen=True)
class RoadTag:
    latitude_deg: float
    longitude_deg: float
    direction: int
    road_id: int
    lane: int
    serial: int

    def tag_data(self) -> int:
        """The supplement's 64-bit tag data word."""
        if not 0 <= self.direction < 8 or not 0 <= self.road_id < 2048:
            raise RoadTagError("direction needs 3 bits and road id 11 bits")
        return (
            (_encode_coordinate(self.latitude_deg) << 39)
            | (_encode_coordinate(self.longitude_deg) << 14)
            | (self.direction << 11)
            | self.road_id
        )

    def epc(self) -> str:
        if not 0 <= self.lane < 256 or not 0 <= self.serial < 65536:
            raise RoadTagError("lane needs 8 bits and serial 16 bits")
        value = (HEADER << 88) | (self.tag_data() << 24) | (self.lane << 16) | self.serial
        return f"{value:024x}"


def is_road_tag(epc: str) -> bool:
    return len(epc) == 24 and epc[:2] == f"{HEADER:02x}"


def decode_epc(epc: str) -> RoadTag:
    if not is_road_tag(epc):
        raise RoadTagError(f"{epc} is not an RFID-ANS road tag")
    value = int(epc, 16)
    data = (value >> 24) & ((1 << 64) - 1)
    return RoadTag(
        latitude_deg=_decode_coordinate((data >> 39) & ((1 << 25) - 1)),
        longitude_deg=_decode_coordinate((data >> 14) & ((1 << 25) - 1)),
        direction=(data >> 11) & 0x7,
        road_id=data & 0x7FF,
        lane=(value >> 16) & 0xFF,
        serial=value & 0xFFFF,
    )
