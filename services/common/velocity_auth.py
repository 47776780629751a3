"""Signing and checking V2X velocity reports with the vehicle's key (pure).

The tag-memory path carries its MAC inside the EM4325 record (``schemas/velocity_block.py``);
over V2X the report itself carries ``key_id`` and a 128-bit ``mac`` over every field that
matters. The consumers of V2X velocity (ranging, fusion) check it before they use it; reports
decoded from tag memory are produced by the RSU's own velocity service after their record's MAC
was checked, and only the RSU may publish under their keys (the access-control rules in
``rfidnav security``).
"""

from __future__ import annotations

import hmac

from rfidnav.schemas.messages import VelocityReport, VelocitySource
from rfidnav.schemas.velocity_block import Refusal, report_mac
from rfidnav.services.common.fleet_keys import FleetKeys


def _signed_fields(report: VelocityReport) -> tuple[object, ...]:
    return (
        report.vehicle_id,
        report.epc,
        repr(report.time_s),
        repr(report.speed_mps),
        repr(report.speed_sigma_mps),
        report.sequence,
        report.key_id,
    )


def sign_report(report: VelocityReport, key_id: int, key: bytes) -> VelocityReport:
    unsigned = report.model_copy(update={"key_id": key_id, "mac": None})
    return unsigned.model_copy(update={"mac": report_mac(key, _signed_fields(unsigned))})


def check_report(report: VelocityReport, keys: FleetKeys | None) -> Refusal | None:
    """None when the report may be used; otherwise why not. Without fleet keys (offline tools,
    benchmarks feeding a core directly) nothing is checked."""
    if keys is None or report.source is not VelocitySource.V2X:
        return None
    key = keys.key(report.vehicle_id, report.key_id) if report.key_id is not None else None
    if key is None or report.mac is None:
        return Refusal.UNKNOWN_KEY
    if not hmac.compare_digest(report_mac(key, _signed_fields(report)), report.mac):
        return Refusal.FORGED
    return None
