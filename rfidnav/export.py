"""``rfidnav export``: a recording's reads and velocities as the CSV files ``rfidnav calibrate``
and ``rfidnav range`` take (READS.csv, VEL.csv), so a field run goes through the offline flow
as it was recorded. Every file of a run may be given (restarts and rotations), in any order."""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

from rfidnav.progress import one_file, reading
from rfidnav.report import read_mcap
from rfidnav.services.ranging.calibration import READS_HEADER, VELOCITY_HEADER


@dataclass
class Exported:
    reads: int = 0
    velocities: int = 0
    skipped: dict[str, int] = field(default_factory=dict)  # why a message was left out
    paths: list[Path] = field(default_factory=list)


def export_csv(
    recordings: list[str | Path], out_dir: str | Path, reader: str | None = None, antenna: int | None = None
) -> Exported:
    """Write ``reads.csv`` (every RSU tag read with phase, optionally one reader's or one antenna's)
    and ``velocity.csv`` (every velocity report, tag-memory and V2X alike) into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result = Exported()
    reads: list[list[str]] = []
    velocities: list[list[str]] = []
    with reading("reading the recording", *recordings) as report_progress:
        _collect(recordings, report_progress, reader, antenna, result, reads, velocities)
    _write(out, reads, velocities, result)
    return result


def _collect(
    recordings: list[str | Path],
    report_progress,
    reader: str | None,
    antenna: int | None,
    result: Exported,
    reads: list[list[str]],
    velocities: list[list[str]],
) -> None:
    for index, recording in enumerate(recordings):
        for name, message in read_mcap(recording, one_file(report_progress, index)):
            if name == "rsu_tag_read":
                if reader is not None and message.get("reader_id") != reader:
                    result.skipped["other_reader"] = result.skipped.get("other_reader", 0) + 1
                    continue
                if antenna is not None and message.get("antenna_id") != antenna:
                    result.skipped["other_antenna"] = result.skipped.get("other_antenna", 0) + 1
                    continue
                if message.get("phase_missing"):
                    result.skipped["no_phase"] = result.skipped.get("no_phase", 0) + 1
                    continue
                doppler = message.get("doppler_hz")
                reads.append(
                    [
                        f"{message['time_s']:.6f}",
                        str(message["antenna_id"]),
                        message["epc"],
                        f"{message['frequency_hz']:.0f}",
                        f"{message['phase_rad']:.6f}",
                        f"{message['peak_rssi_dbm']:.2f}",
                        "" if doppler is None else f"{doppler:.4f}",
                    ]
                )
            elif name in ("velocity", "rsu_velocity"):
                velocities.append(
                    [
                        f"{message['time_s']:.6f}",
                        message["epc"],
                        f"{message['speed_mps']:.4f}",
                        f"{message['speed_sigma_mps']:.4f}",
                    ]
                )


def _write(out: Path, reads: list[list[str]], velocities: list[list[str]], result: Exported) -> None:
    reads.sort(key=lambda row: float(row[0]))
    velocities.sort(key=lambda row: float(row[0]))
    for filename, header, rows in (
        ("reads.csv", (*READS_HEADER, "doppler_hz"), reads),
        ("velocity.csv", (*VELOCITY_HEADER, "speed_sigma_mps"), velocities),
    ):
        path = out / filename
        with open(path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(header)
            writer.writerows(rows)
        result.paths.append(path)
    result.reads, result.velocities = len(reads), len(velocities)
