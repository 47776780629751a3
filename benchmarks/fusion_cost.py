"""Fusion cost: CPU per range for many tracks at once, against the filter arithmetic alone.

    python -m rfidnav.benchmarks.fusion_cost [--tags 1,10,100] [--seconds 10] [--repeat 3]

N stopped tags in the near lane of the demo site's rsu1, 3 m apart from 3 m upstream of its
antenna (as the pipeline benchmark's emulator places them), each ranged 20 times a second with
0.05 m of noise. Each range goes through what the fusion service does with it in process: the
key parsed, the JSON validated, the core's handle, every output encoded (a track, a location fix,
and the 3D scene at most every 0.1 s). The baseline in the same process is the filter alone: for
each range, the same two lane filters predicted and updated with filterpy's own
``predict``/``update`` (the service's arithmetic, none of its bookkeeping or messages). Printed:
microseconds of CPU per range (best of ``--repeat``), outputs per range, and the ratio.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from rfidnav.schemas.messages import RangeEstimate, RangeQuality
from rfidnav.schemas.site import perpendicular_offset
from rfidnav.schemas.topics import TOPICS_BY_NAME
from rfidnav.services.common.config import LoadedProfile, load_profile
from rfidnav.services.registry import build_core
from rfidnav.services.shell.bus import encode

RATE_HZ = 20.0
SPACING_M = 3.0
RANGE_NOISE_M = 0.05


def range_stream(profile: LoadedProfile, tags: int, seconds: float, seed: int = 1) -> list[tuple[str, bytes]]:
    """(key, JSON payload) of every range, in time order, as ranging publishes them."""
    site = profile.site
    rsu = site.rsus[0]
    antenna = rsu.antennas[0]
    lane = site.road(rsu.road_id).lanes[0]
    d_perp = perpendicular_offset(antenna, lane.center_offset_m, site.vehicle_tag_height_m)
    rng = np.random.default_rng(seed)
    topic = TOPICS_BY_NAME["range"]
    stream = []
    for step in range(int(seconds * RATE_HZ)):
        for i in range(tags):
            estimate = RangeEstimate(
                rsu_id=rsu.rsu_id,
                antenna_id=antenna.antenna_id,
                epc=f"300833b2ddd90140000e{i:04x}",
                time_s=1000.0 + (step + i / tags) / RATE_HZ,
                range_m=math.hypot(SPACING_M * (i + 1), d_perp) + float(rng.normal(0.0, RANGE_NOISE_M)),
                sigma_m=RANGE_NOISE_M,
                method="multifreq",
                reads_used=50,
                quality=[RangeQuality.OK],
            )
            key = topic.key(site=site.site_id, rsu=rsu.rsu_id, antenna=antenna.antenna_id, epc=estimate.epc)
            stream.append((key, encode(estimate)))
    return stream


def service_cost(profile: LoadedProfile, stream: list[tuple[str, bytes]]) -> tuple[float, int]:
    """CPU seconds for the whole stream through parse, validate, core and encode; outputs."""
    topic = TOPICS_BY_NAME["range"]
    core = build_core("fusion", profile, live=False)
    outputs = 0
    started = time.process_time()
    for key, payload in stream:
        fields = topic.parse_key(key) or {}
        message = topic.model.model_validate_json(payload)
        for output in core.handle("range", fields, message):
            encode(output.message)
            outputs += 1
    return time.process_time() - started, outputs


def filter_cost(stream: list[tuple[str, bytes]], tags: int) -> float:
    """CPU seconds for the filter arithmetic alone: per range, two lane filters ([s, v, b], as
    fusion's) predicted over the time since the tag's last range and updated with it."""
    ranges = [float(payload.split(b'"range_m":')[1].split(b",")[0]) for _, payload in stream]
    filters = []
    for _ in range(tags):
        pair = []
        for _ in range(2):
            ekf = ExtendedKalmanFilter(dim_x=3, dim_z=1)
            ekf.x = np.array([[10.0], [0.0], [0.0]])
            ekf.P = np.diag([1.0, 1.0, 1e-4])
            ekf.R = np.array([[RANGE_NOISE_M**2]])
            pair.append(ekf)
        filters.append(pair)
    dt = 1.0 / RATE_HZ
    f = np.array([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    q = 2.25 * np.array([[dt**3 / 3, dt**2 / 2, 0.0], [dt**2 / 2, dt, 0.0], [0.0, 0.0, 0.0]])

    def jacobian(x: np.ndarray) -> np.ndarray:
        return np.array([[1.0, 0.0, 0.0]])

    def hx(x: np.ndarray) -> np.ndarray:
        return np.array([[float(x[0, 0])]])

    started = time.process_time()
    for n, z in enumerate(ranges):
        for ekf in filters[n % tags]:
            ekf.F, ekf.Q = f, q
            ekf.predict()
            ekf.update(np.array([[z]]), jacobian, hx)
    return time.process_time() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tags", default="1,10,100", help="tag counts, comma-separated")
    parser.add_argument("--seconds", type=float, default=10.0, help="ranges of this much time per tag")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    profile = load_profile("sim")
    print(
        "| tags | ranges | fusion service, us of CPU per range (best of runs) | outputs / range "
        "| filter alone, us per range | ratio |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for tags in (int(t) for t in args.tags.split(",")):
        stream = range_stream(profile, tags, args.seconds)
        runs = [service_cost(profile, stream) for _ in range(args.repeat)]
        service = min(cpu for cpu, _ in runs)
        baseline = min(filter_cost(stream, tags) for _ in range(args.repeat))
        per_range, per_range_filter = service / len(stream) * 1e6, baseline / len(stream) * 1e6
        print(
            f"| {tags} | {len(stream):,} | {per_range:.1f} | {runs[0][1] / len(stream):.2f} | "
            f"{per_range_filter:.1f} | {per_range / per_range_filter:.2f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
