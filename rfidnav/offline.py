"""``rfidnav calibrate`` and ``rfidnav range``: the service cores run over logged CSV data."""

from __future__ import annotations

import csv
import json
import math
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

from rfidnav.progress import REPORT_EVERY, counting
from rfidnav.schemas.messages import FusedTrack, RangeEstimate, TagRead, VelocityReport, VelocitySource
from rfidnav.schemas.site import Site
from rfidnav.services.fusion.core import FusionCore
from rfidnav.services.ranging.calibration import calibrate, load_calibration, read_reads_csv, read_velocity_csv
from rfidnav.services.ranging.core import RangingCore
from rfidnav.services.ranging.multipath import RayPattern
from rfidnav.services.ranging.tracker import Hindsight

OUT_HEADER = ("time_s", "antenna", "epc", "range_m", "sigma_m", "s_m", "s_sigma_m", "lane", "quality", "method")


def run_calibrate(
    recordings: list[tuple[str, float]],
    out: str,
    per_tag: bool = False,
    heights: dict[int, tuple[float, float]] | None = None,
    progress: Callable[[int, int], None] | None = None,
    patterns: dict[int, RayPattern] | None = None,
) -> dict:
    """Calibrate every antenna in the CSVs (static recordings at known distances). With
    ``heights`` (antenna id -> antenna and tag height, from the site) the ground reflection is
    fitted too, both rays through the antenna's ``patterns`` (antenna id -> its beam).
    ``progress(done, total)`` is told after each fit (an antenna, or a tag with ``per_tag``; each
    takes a few seconds with the ground ensemble)."""
    data = [(read_reads_csv(path), distance) for path, distance in recordings]
    result: dict[str, Any] = {
        "recordings": [{"source": str(p), "distance_m": d} for p, d in recordings],
        "antennas": {},
        "tags": {},
    }

    def fit(select) -> dict:
        parts = [([r for r in reads if select(r)], distance) for reads, distance in data]
        parts = [(rows, distance) for rows, distance in parts if rows]
        antenna = next(r.antenna for rows, _ in parts for r in rows)
        cal = calibrate(
            parts[0][0], parts[0][1], (heights or {}).get(antenna), tuple(parts[1:]), (patterns or {}).get(antenna)
        )
        return asdict(cal)

    antennas = sorted({r.antenna for reads, _ in data for r in reads})
    tags = {
        a: sorted({r.epc for reads, _ in data for r in reads if r.antenna == a}) if per_tag else [] for a in antennas
    }
    total, done = len(antennas) + sum(len(t) for t in tags.values()), 0
    if progress is not None:
        progress(0, total)
    for antenna in antennas:
        result["antennas"][str(antenna)] = fit(lambda r, a=antenna: r.antenna == a)
        done += 1
        if progress is not None:
            progress(done, total)
        for epc in tags[antenna]:
            result["tags"][f"{antenna}/{epc}"] = fit(lambda r, a=antenna, e=epc: r.antenna == a and r.epc == e)
            done += 1
            if progress is not None:
                progress(done, total)
    Path(out).write_text(json.dumps(result, indent=2) + "\n")
    return result


def run_range(
    reads_csv: str,
    site: Site,
    out: str,
    velocity_csv: str | None = None,
    calibration: str | None = None,
    method: str = "multifreq",
    rsu_id: str | None = None,
    speed_sigma_mps: float = 0.15,
    static: bool = False,
    causal: bool = False,
) -> int:
    """Range every read of the CSV with the ranging core (and fuse it). A velocity row's sigma is
    its ``speed_sigma_mps`` column, else ``speed_sigma_mps`` + 1 % of the speed; ``static`` says
    every tag is stopped (the stopped-tag solver); without either a tag whose phases stand still
    is found stopped from the reads themselves. The whole recording is at hand, so a moving tag's
    acquisition is revised in hindsight (``tracker.Hindsight``: three passes over the reads)
    unless ``causal``, which reports every estimate as the live service would have."""
    rsu = site.rsu(rsu_id) if rsu_id else site.rsus[0]
    reads = read_reads_csv(reads_csv)
    velocities = read_velocity_csv(velocity_csv) if velocity_csv else []
    # (time, kind, index): at one time a velocity (kind 0) goes in before a read (kind 1)
    events = [(r.time_s, 1, i) for i, r in enumerate(reads)] + [(v.time_s, 0, i) for i, v in enumerate(velocities)]
    events.sort(key=lambda e: (e[0], e[1]))
    cal = load_calibration(calibration)

    def ranged(hindsight: Hindsight | None, what: str) -> Iterator[tuple[RangeEstimate, list[FusedTrack]]]:
        """One pass over the events: each range estimate with the fused tracks it gave."""
        ranging = RangingCore(site=site, method=method, calibration=cal, assume_static=static, hindsight=hindsight)
        fusion = FusionCore(site=site)
        sequence = 0
        with counting(what, len(events)) as report_progress:
            for done, (_, kind, index) in enumerate(events):
                if done % REPORT_EVERY == 0:
                    report_progress(done)
                if kind == 0:
                    row = velocities[index]
                    sequence += 1
                    sigma = row.speed_sigma_mps
                    report = VelocityReport(
                        vehicle_id=row.epc,
                        epc=row.epc,
                        time_s=row.time_s,
                        speed_mps=row.speed_mps,
                        speed_sigma_mps=speed_sigma_mps + 0.01 * row.speed_mps if sigma is None else sigma,
                        source=VelocitySource.V2X,
                        sequence=sequence,
                    )
                    ranging.handle("velocity", {}, report)
                    fusion.handle("velocity", {}, report)
                    continue
                item = reads[index]
                read = TagRead(
                    reader_id=rsu.reader_id,
                    antenna_id=item.antenna,
                    epc=item.epc,
                    reader_time_us=int(round(item.time_s * 1e6)),
                    host_time_s=item.time_s,
                    time_s=item.time_s,
                    channel_index=1,
                    frequency_hz=item.frequency_hz,
                    phase_rad=item.phase_rad % 6.283185307179586,
                    peak_rssi_dbm=item.rssi_dbm,
                    doppler_hz=item.doppler_hz,
                )
                for output in ranging.handle("rsu_tag_read", {"rsu": rsu.rsu_id, "antenna": str(item.antenna)}, read):
                    estimate = output.message
                    assert isinstance(estimate, RangeEstimate)
                    tracks = [
                        o.message for o in fusion.handle("range", {}, estimate) if isinstance(o.message, FusedTrack)
                    ]
                    yield estimate, tracks

    hindsight = None
    if not causal and method == "multifreq" and not static:
        hindsight = Hindsight.prepared(
            lambda pass_hindsight, number: deque(ranged(pass_hindsight, f"ranging {reads_csv}, pass {number} of 3"), 0)
        )
    written = 0
    final = f"ranging {reads_csv}" if hindsight is None else f"ranging {reads_csv}, pass 3 of 3"
    with open(out, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(OUT_HEADER)
        for estimate, tracks in ranged(hindsight, final):
            s_m = f"{tracks[-1].s_m:.4f}" if tracks else ""
            s_sigma_m = f"{math.sqrt(max(tracks[-1].covariance[0][0], 0.0)):.4f}" if tracks else ""
            lane = str(tracks[-1].lane) if tracks else ""
            writer.writerow(
                [
                    f"{estimate.time_s:.6f}",
                    estimate.antenna_id,
                    estimate.epc,
                    f"{estimate.range_m:.4f}",
                    f"{estimate.sigma_m:.4f}",
                    s_m,
                    s_sigma_m,
                    lane,
                    "|".join(q.value for q in estimate.quality),
                    estimate.method,
                ]
            )
            written += 1
    return written
