"""Builders for the messages many tests need, with the defaults a test rarely cares about."""

from __future__ import annotations

from typing import Any

from rfidnav.schemas.messages import TagRead

EPC = "300833b2ddd9014000000001"


def tag_read_fields(time_s: float, **overrides: Any) -> dict[str, Any]:
    """A valid TagRead as a dict: read at ``time_s`` on reader "r", antenna 1, channel 1 (900 MHz),
    with the reader's and the host's clocks agreeing with it."""
    fields: dict[str, Any] = dict(
        reader_id="r",
        antenna_id=1,
        epc=EPC,
        reader_time_us=round(time_s * 1e6),
        host_time_s=time_s,
        time_s=time_s,
        channel_index=1,
        frequency_hz=9e8,
        phase_rad=0.1,
        peak_rssi_dbm=-60.0,
    )
    fields.update(overrides)
    return fields


def tag_read(time_s: float, **overrides: Any) -> TagRead:
    return TagRead(**tag_read_fields(time_s, **overrides))
