"""RFID-ANS reader design calculator: supplement eqs. (1)-(14) and a search over h, alpha, theta.

Metres and radians inside; the CLI accepts feet. Section 4 of the supplement sets delta to the
60 % effective read length ("current RFID readers' effective read length is only about 60 % of
its theoretical value"); its simulation (section 5) uses delta = 1 %.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from rfidnav.schemas.site import FEET, read_area_edges

MPH = 0.44704


@dataclass(frozen=True)
class DesignInputs:
    lane_width_m: float = 12 * FEET
    min_vehicle_length_m: float = 8.8 * FEET  # Smart car (supplement section 4)
    min_vehicle_width_m: float = 5.1 * FEET
    tag_data_bits: int = 64
    tag_rate_bps: float = 256_000.0  # EM4222
    speed_limit_mps: float = 75 * MPH
    loss_ratio: float = 0.6
    read_interval_m: float = 60 * FEET  # "read a tag once every 60 feet"


@dataclass(frozen=True)
class Bounds:
    """The design bounds: W_read in (w_min, w_max), L_read in (l_min, l_max), W^2 + L^2 < diag_max^2."""

    w_min_m: float  # eq. (8): W_lane - W_Vmin
    w_max_m: float  # eq. (10): W_lane (tighter than eq. 9)
    l_min_m: float  # eqs. (3)-(5): V * S / (R * delta)
    l_max_m: float  # eq. (14): L_Vmin
    diagonal_max_m: float  # eq. (12): W_lane
    tag_spacing_max_m: float  # the navigation requirement on read interval

    def tag_spacing_min_m(self, width_m: float, length_m: float) -> float:
        return math.hypot(width_m, length_m)  # eq. (13)


def bounds(inputs: DesignInputs) -> Bounds:
    t_min = inputs.tag_data_bits / inputs.tag_rate_bps  # eq. (3)
    l_min_theoretical = inputs.speed_limit_mps * t_min  # eq. (4)
    return Bounds(
        w_min_m=inputs.lane_width_m - inputs.min_vehicle_width_m,
        w_max_m=inputs.lane_width_m,
        l_min_m=l_min_theoretical / inputs.loss_ratio,  # eq. (5)
        l_max_m=inputs.min_vehicle_length_m,
        diagonal_max_m=inputs.lane_width_m,
        tag_spacing_max_m=inputs.read_interval_m,
    )


def read_area(height_m: float, read_angle_rad: float, pitch_rad: float) -> tuple[float, float]:
    """(L_read, W_read) of eqs. (1) and (2); pitch must satisfy |theta| < (pi - alpha) / 2."""
    half_gap = (math.pi - read_angle_rad) / 2
    if not -half_gap < pitch_rad < half_gap:
        raise ValueError("pitch out of range: |theta| < (pi - alpha) / 2")
    rear, front, width = read_area_edges(height_m, read_angle_rad, pitch_rad)
    return float(front - rear), float(width)


def check(b: Bounds, length_m: float, width_m: float) -> dict[str, bool]:
    return {
        "eq. 8: W_read > W_lane - W_Vmin": width_m > b.w_min_m,
        "eq. 10: W_read < W_lane": width_m < b.w_max_m,
        "eq. 14: L_read > V S / (R delta)": length_m > b.l_min_m,
        "eq. 14: L_read < L_Vmin": length_m < b.l_max_m,
        "eq. 12: W_read^2 + L_read^2 < W_lane^2": width_m**2 + length_m**2 < b.diagonal_max_m**2,
        "eq. 13: sqrt(W^2 + L^2) < D_tag max": math.hypot(width_m, length_m) < b.tag_spacing_max_m,
    }


@dataclass(frozen=True)
class Design:
    height_m: float
    read_angle_deg: float
    pitch_deg: float
    read_length_m: float
    read_width_m: float


SEARCH_HEIGHTS_M = np.linspace(0.15, 1.5, 136)
SEARCH_ANGLES_DEG = np.linspace(60, 170, 221)


def search(
    b: Bounds,
    heights_m: np.ndarray = SEARCH_HEIGHTS_M,
    angles_deg: np.ndarray = SEARCH_ANGLES_DEG,
    pitches: int = 121,
    margin: float = 0.01,
) -> Design | None:
    """Grid search of h, alpha, theta for the longest read area that meets every bound with a margin."""
    best: Design | None = None
    h = np.asarray(heights_m)[:, None, None]
    alpha = np.radians(np.asarray(angles_deg))[None, :, None]
    half_gap = (np.pi - alpha) / 2
    fraction = np.linspace(-0.95, 0.95, pitches)[None, None, :]
    theta = fraction * half_gap
    rear, front, width = read_area_edges(h, alpha, theta)
    length = front - rear
    width = np.broadcast_to(width, length.shape)
    ok = (
        (width > b.w_min_m * (1 + margin))
        & (width < b.w_max_m * (1 - margin))
        & (length > b.l_min_m * (1 + margin))
        & (length < b.l_max_m * (1 - margin))
        & (width**2 + length**2 < (b.diagonal_max_m * (1 - margin)) ** 2)
        & (np.hypot(width, length) < b.tag_spacing_max_m)
    )
    if not ok.any():
        return best
    index = np.unravel_index(np.argmax(np.where(ok, length, -np.inf)), length.shape)
    i, j, k = index
    return Design(
        float(h[i, 0, 0]),
        float(np.degrees(alpha[0, j, 0])),
        float(np.degrees(theta[0, j, k])),
        float(length[index]),
        float(width[index]),
    )


def report(inputs: DesignInputs, height_m: float | None, angle_deg: float | None, pitch_deg: float | None) -> str:
    b = bounds(inputs)
    ft = lambda m: m / FEET  # noqa: E731
    lines = [
        "RFID-ANS reader design (supplement eqs. 1-14)",
        "",
        "inputs: " + ", ".join(f"{k}={v:.4g}" for k, v in asdict(inputs).items()),
        "",
        f"{'bound':<40}{'feet':>12}{'metres':>12}",
        f"{'W_read >  W_lane - W_Vmin   (eq. 8)':<40}{ft(b.w_min_m):>12.3f}{b.w_min_m:>12.3f}",
        f"{'W_read <  W_lane            (eq. 10)':<40}{ft(b.w_max_m):>12.3f}{b.w_max_m:>12.3f}",
        f"{'L_read >  V S / (R delta)   (eq. 14)':<40}{ft(b.l_min_m):>12.3f}{b.l_min_m:>12.3f}",
        f"{'L_read <  L_Vmin            (eq. 14)':<40}{ft(b.l_max_m):>12.3f}{b.l_max_m:>12.3f}",
        f"{'W^2 + L^2 < W_lane^2        (eq. 12)':<40}{ft(b.diagonal_max_m) ** 2:>12.1f}{b.diagonal_max_m**2:>12.3f}",
        f"{'D_tag <   read interval':<40}{ft(b.tag_spacing_max_m):>12.3f}{b.tag_spacing_max_m:>12.3f}",
    ]
    if height_m is not None and angle_deg is not None and pitch_deg is not None:
        length, width = read_area(height_m, math.radians(angle_deg), math.radians(pitch_deg))
        lines += [
            "",
            f"read area for h={ft(height_m):.3f} ft, alpha={angle_deg:.2f} deg, theta={pitch_deg:.2f} deg:",
            f"  L_read = {ft(length):.3f} ft ({length:.3f} m), W_read = {ft(width):.3f} ft ({width:.3f} m), "
            f"D_tag > {ft(b.tag_spacing_min_m(width, length)):.2f} ft (eq. 13)",
        ]
        lines += [f"  {'ok  ' if good else 'FAIL'} {name}" for name, good in check(b, length, width).items()]
    design = search(b)
    if design is None:
        lines += ["", "search: no h/alpha/theta meets every bound"]
    else:
        lines += [
            "",
            "search (longest read area meeting every bound with a 1 % margin):",
            f"  h = {ft(design.height_m):.3f} ft ({design.height_m:.3f} m), alpha = {design.read_angle_deg:.2f} deg, "
            f"theta = {design.pitch_deg:.2f} deg -> L_read = {ft(design.read_length_m):.3f} ft, "
            f"W_read = {ft(design.read_width_m):.3f} ft",
        ]
    return "\n".join(lines)


def parse_length(text: str) -> float:
    """'12ft', '3.66m' or a bare number of metres."""
    text = text.strip().lower()
    if text.endswith("ft"):
        return float(text[:-2]) * FEET
    if text.endswith("m"):
        return float(text[:-1])
    return float(text)


def parse_speed(text: str) -> float:
    text = text.strip().lower()
    if text.endswith("mph"):
        return float(text[:-3]) * MPH
    if text.endswith("km/h"):
        return float(text[:-4]) / 3.6
    return float(text.removesuffix("m/s"))
