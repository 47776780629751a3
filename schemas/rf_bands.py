"""Regulatory hop tables. A real reader reports its own table in its capabilities; the simulated
reader advertises this one, which is what an Impinj reader set to the FCC region uses."""

from __future__ import annotations

SPEED_OF_LIGHT_MPS = 299_792_458.0
FCC_CHANNEL_COUNT = 50
FCC_FIRST_CHANNEL_HZ = 902.75e6
FCC_CHANNEL_SPACING_HZ = 0.5e6
FCC_HOP_TABLE_HZ: tuple[float, ...] = tuple(
    FCC_FIRST_CHANNEL_HZ + i * FCC_CHANNEL_SPACING_HZ for i in range(FCC_CHANNEL_COUNT)
)
PHASE_RAW_FULL_SCALE = 4096  # Impinj RFPhaseAngle: 12 bits for 0..2pi
