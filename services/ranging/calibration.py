"""Phase-offset calibration (thesis section 3.1.1, eqs. 3.1-3.2) and the CSV formats of the
offline tools. Pure functions: rows in, numbers out.

From a static recording at a known distance D, every read gives the offset
phi_o = phi + 4 pi D / lambda (mod pi, eq. 3.1). Doubling removes the mod-pi ambiguity; the
per-channel circular mean of the doubled offset, unwrapped across frequency, is regressed on
frequency: its slope is 2m (eq. 3.2: phi_o = m f + b), equivalent to a range bias m c / (4 pi).
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.rf_bands import SPEED_OF_LIGHT_MPS as C

READS_HEADER = ("time_s", "antenna", "epc", "frequency_hz", "phase_rad", "rssi_dbm")
VELOCITY_HEADER = ("time_s", "epc", "speed_mps")


class CsvFormatError(ValueError):
    pass


@dataclass(frozen=True)
class CsvRead:
    time_s: float
    antenna: int
    epc: str
    frequency_hz: float
    phase_rad: float
    rssi_dbm: float
    doppler_hz: float | None = None


def _rows(path: str | Path, header: tuple[str, ...]):
    """(line number, row) of a CSV file that has at least the given columns."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = set(header) - set(reader.fieldnames or ())
        if missing:
            raise CsvFormatError(f"{path}: missing columns {sorted(missing)}; expected {','.join(header)}")
        yield from enumerate(reader, start=2)


def read_reads_csv(path: str | Path) -> list[CsvRead]:
    rows = []
    for line, row in _rows(path, READS_HEADER):
        try:
            doppler = row.get("doppler_hz")
            values = CsvRead(float(row["time_s"]), int(row["antenna"]), row["epc"].strip().lower(),
                             float(row["frequency_hz"]), float(row["phase_rad"]), float(row["rssi_dbm"]),
                             float(doppler) if doppler not in (None, "") else None)
        except (TypeError, ValueError) as exc:
            raise CsvFormatError(f"{path}:{line}: {exc}") from None
        if not all(math.isfinite(v) for v in (values.time_s, values.frequency_hz, values.phase_rad)):
            raise CsvFormatError(f"{path}:{line}: non-finite value")
        rows.append(values)
    return sorted(rows, key=lambda r: r.time_s)


def read_velocity_csv(path: str | Path) -> list[tuple[float, str, float]]:
    rows = []
    for line, row in _rows(path, VELOCITY_HEADER):
        try:
            rows.append((float(row["time_s"]), row["epc"].strip().lower(), float(row["speed_mps"])))
        except (TypeError, ValueError) as exc:
            raise CsvFormatError(f"{path}:{line}: {exc}") from None
    return sorted(rows)


@dataclass(frozen=True)
class OffsetCalibration:
    slope_rad_per_hz: float
    slope_sigma_rad_per_hz: float
    intercept_rad: float
    range_bias_m: float
    channels: int
    reads: int


def calibrate(reads: list[CsvRead], distance_m: float) -> OffsetCalibration:
    if len(reads) < 10:
        raise ValueError("need at least 10 reads to calibrate")
    by_channel: dict[float, list[float]] = {}
    for r in reads:
        doubled = (2 * r.phase_rad + 8 * math.pi * r.frequency_hz * distance_m / C) % (2 * math.pi)  # eq. 3.1 x 2
        by_channel.setdefault(r.frequency_hz, []).append(doubled)
    if len(by_channel) < 3:
        raise ValueError("need reads on at least 3 channels")
    freqs = np.array(sorted(by_channel))
    means = np.array([np.angle(np.mean(np.exp(1j * np.array(by_channel[f])))) for f in freqs])
    counts = np.array([len(by_channel[f]) for f in freqs])
    unwrapped = np.unwrap(means)
    centred = freqs - np.average(freqs, weights=counts)
    slope2, intercept2 = np.polyfit(centred, unwrapped, 1, w=np.sqrt(counts))
    residual = unwrapped - (slope2 * centred + intercept2)
    dof = max(len(freqs) - 2, 1)
    slope2_sigma = math.sqrt(float(np.sum(counts * residual ** 2)) / dof / float(np.sum(counts * centred ** 2)))
    slope = slope2 / 2  # the doubled offset has slope 2m
    return OffsetCalibration(slope_rad_per_hz=float(slope), slope_sigma_rad_per_hz=slope2_sigma / 2,
                             intercept_rad=float(intercept2 / 2), range_bias_m=float(slope * C / (4 * math.pi)),
                             channels=len(freqs), reads=len(reads))
