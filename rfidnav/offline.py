"""``rfidnav calibrate`` and ``rfidnav range``: the service cores run over logged CSV data."""
from __future__ import annotations

import csv
import json
from dataclasses import asdict
from pathlib import Path

from schemas.messages import RangeEstimate, TagRead, VelocityReport, VelocitySource
from schemas.site import Site
from services.fusion.core import FusionCore
from services.ranging.calibration import calibrate, read_reads_csv, read_velocity_csv
from services.ranging.core import RangingCore

OUT_HEADER = ("time_s", "antenna", "epc", "range_m", "sigma_m", "s_m", "lane", "quality", "method")


def run_calibrate(reads_csv: str, distance_m: float, out: str, per_tag: bool = False) -> dict:
    reads = read_reads_csv(reads_csv)
    result: dict[str, dict] = {"distance_m": distance_m, "source": str(reads_csv), "antennas": {}, "tags": {}}
    for antenna in sorted({r.antenna for r in reads}):
        result["antennas"][str(antenna)] = asdict(calibrate([r for r in reads if r.antenna == antenna], distance_m))
        if per_tag:
            for epc in sorted({r.epc for r in reads if r.antenna == antenna}):
                rows = [r for r in reads if r.antenna == antenna and r.epc == epc]
                result["tags"][f"{antenna}/{epc}"] = asdict(calibrate(rows, distance_m))
    Path(out).write_text(json.dumps(result, indent=2) + "\n")
    return result


def load_calibration(path: str | None) -> dict[str, float]:
    """antenna id (or 'antenna/epc') -> calibrated slope m, rad/Hz."""
    if not path:
        return {}
    data = json.loads(Path(path).read_text())
    slopes = {k: v["slope_rad_per_hz"] for k, v in data.get("antennas", {}).items()}
    slopes.update({k: v["slope_rad_per_hz"] for k, v in data.get("tags", {}).items()})
    return slopes


def run_range(reads_csv: str, site: Site, out: str, velocity_csv: str | None = None, calibration: str | None = None,
              method: str = "multifreq", rsu_id: str | None = None, speed_sigma_mps: float = 0.15) -> int:
    rsu = site.rsu(rsu_id) if rsu_id else site.rsus[0]
    ranging = RangingCore(site=site, method=method, calibration=load_calibration(calibration))
    fusion = FusionCore(site=site)
    events = [(r.time_s, 1, r) for r in read_reads_csv(reads_csv)]
    if velocity_csv:
        events += [(t, 0, (t, epc, speed)) for t, epc, speed in read_velocity_csv(velocity_csv)]
    events.sort(key=lambda e: (e[0], e[1]))
    written = 0
    sequence = 0
    with open(out, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(OUT_HEADER)
        for _, kind, item in events:
            if kind == 0:
                t, epc, speed = item
                sequence += 1
                report = VelocityReport(vehicle_id=epc, epc=epc, time_s=t, speed_mps=speed,
                                        speed_sigma_mps=speed_sigma_mps + 0.01 * abs(speed),
                                        source=VelocitySource.V2X, sequence=sequence)
                ranging.handle("velocity", {}, report)
                fusion.handle("velocity", {}, report)
                continue
            read = TagRead(reader_id=rsu.reader_id, antenna_id=item.antenna, epc=item.epc,
                           reader_time_us=int(round(item.time_s * 1e6)), host_time_s=item.time_s, time_s=item.time_s,
                           channel_index=1, frequency_hz=item.frequency_hz, phase_rad=item.phase_rad % 6.283185307179586,
                           peak_rssi_dbm=item.rssi_dbm, doppler_hz=item.doppler_hz)
            for output in ranging.handle("rsu_tag_read", {"rsu": rsu.rsu_id, "antenna": str(item.antenna)}, read):
                estimate: RangeEstimate = output.message
                tracks = [o.message for o in fusion.handle("range", {}, estimate) if o.topic == "track"]
                s_m = f"{tracks[-1].s_m:.4f}" if tracks else ""
                lane = str(tracks[-1].lane) if tracks else ""
                writer.writerow([f"{estimate.time_s:.6f}", estimate.antenna_id, estimate.epc, f"{estimate.range_m:.4f}",
                                 f"{estimate.sigma_m:.4f}", s_m, lane, "|".join(q.value for q in estimate.quality),
                                 estimate.method])
                written += 1
    return written
