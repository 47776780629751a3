"""The pipeline benchmark's tags in process: cost and honesty of ranging many stopped tags.

    python -m rfidnav.benchmarks.reader_tags [--tags 100] [--seconds 30] [--rate 20]

The tags of ``rfidnav bench``'s emulated reader (``rfidnav sim reader``: N stopped tags from 3
to 40 m, each read ``--rate`` times a second on the FCC hop table, the simulator's link model)
turned into TagReads by the reader gateway's own core and fed, JSON and all, through the
ranging core of the benchmark's RSU profile (every tag ranged, no speed reported: each tag's
stillness is found from its phases). Printed per method (multifreq, and the thesis method in the same process
as the baseline of cost): CPU per read, the share of estimates flagged ok, the share flagged ok
but off by more than both 0.5 m and 3 sigma, and the RMSE of the ok estimates by distance.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from rfidnav.benchmarks.pipeline import _bench_profile
from rfidnav.schemas.messages import RangeEstimate, RangeQuality
from rfidnav.schemas.topics import TOPICS_BY_NAME
from rfidnav.services.common.config import LoadedProfile, load_profile
from rfidnav.services.ranging.core import RangingCore
from rfidnav.services.ranging.tracker_kernels import warm_up
from rfidnav.services.reader_gateway.core import ReaderGatewayCore
from rfidnav.services.registry import build_core
from rfidnav.services.shell.bus import encode
from rfidnav.sim.reader_emulator import TagFieldSource

STEP_US = 10_000  # the emulator is polled every 10 ms


def tag_reads(
    profile: LoadedProfile, distances: tuple[float, ...], seconds: float, rate_hz: float
) -> tuple[list[bytes], dict[str, float]]:
    """The emulated reader's reports of stopped tags at these distances, through the profile's
    own reader gateway core (its phase and Doppler scaling, its reader clock) as rsu1's reader,
    as TagRead JSON; and each tag's distance by EPC."""
    source = TagFieldSource(distances_m=distances, rate_hz=rate_hz, velocity_key=bytes(32))
    gateway = build_core("reader_gateway", profile, live=False)
    assert isinstance(gateway, ReaderGatewayCore)
    reader_id = profile.site.rsu("rsu1").reader_id
    payloads = []
    for step in range(int(seconds * 1e6 / STEP_US)):
        now_us = 10_000_000 + step * STEP_US
        for output in gateway.convert(reader_id, source.take(now_us), host_time_s=now_us / 1e6):
            payloads.append(encode(output.message))
    return payloads, dict(zip(source.epcs, distances))


def measure(profile: LoadedProfile, payloads: list[bytes], method: str) -> tuple[float, list[RangeEstimate]]:
    """CPU seconds through validate, core and encode; every range estimate."""
    topic = TOPICS_BY_NAME["rsu_tag_read"]
    core = RangingCore(site=profile.site, method=method)  # as the benchmark's profile: any tag, no calibration
    fields = {"rsu": "rsu1", "antenna": "1"}
    estimates = []
    started = time.process_time()
    for payload in payloads:
        for output in core.handle("rsu_tag_read", fields, topic.model.model_validate_json(payload)):
            encode(output.message)
            if isinstance(output.message, RangeEstimate):
                estimates.append(output.message)
    return time.process_time() - started, estimates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tags", type=int, default=100)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--rate", type=float, default=20.0, help="reads/s per tag")
    args = parser.parse_args()
    warm_up()
    with tempfile.TemporaryDirectory() as scratch:
        profile = load_profile(str(_bench_profile(Path(scratch), "tcp/127.0.0.1:7447")))
    # as ``rfidnav sim reader --tags N`` places them (N > 6)
    distances_m = tuple(float(d) for d in np.linspace(3, 40, args.tags))
    payloads, distances = tag_reads(profile, distances_m, args.seconds, args.rate)
    bands = sorted({int(d // 10) * 10 for d in distances.values()})
    print(
        f"{args.tags} stopped tags at 3-40 m, {args.rate:g} reads/s each: {len(payloads):,} reads in {args.seconds:g} s"
    )
    print(
        "| method | us of CPU per read | estimates | ok | ok but > 0.5 m and 3 sigma | "
        + " | ".join(f"ok RMSE {b}-{b + 10} m" for b in bands)
        + " |"
    )
    print("| --- " * (5 + len(bands)) + "|")
    for method in ("multifreq", "thesis"):
        cpu, estimates = measure(profile, payloads, method)
        ok = [e for e in estimates if RangeQuality.OK in e.quality]
        errors = defaultdict(list)
        far_off = 0
        for e in ok:
            error = e.range_m - distances[e.epc]
            errors[int(distances[e.epc] // 10) * 10].append(error)
            far_off += abs(error) > max(0.5, 3 * e.sigma_m)
        rmse = [
            f"{math.sqrt(np.mean(np.square(errors[b]))):.3f} ({len(errors[b]):,})" if errors[b] else "-" for b in bands
        ]
        print(
            f"| {method} | {cpu / len(payloads) * 1e6:.1f} | {len(estimates):,} | "
            f"{len(ok) / max(len(estimates), 1):.1%} | {far_off / max(len(ok), 1):.2%} | " + " | ".join(rmse) + " |",
            flush=True,
        )


if __name__ == "__main__":
    main()
