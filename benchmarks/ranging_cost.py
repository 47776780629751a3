"""Ranging cost: reads per second one core keeps up with, many tags at once.

    python -m rfidnav.benchmarks.ranging_cost [--tags 50] [--repeat 5]

Interleaves the reads of many tags (stopped tags from the static scenario, moving tags from
30 m/s passes with and without velocity reports, each tag with its own EPC) into one stream and
times the ranging core alone (no zenoh), for the multifreq method and the thesis baseline in the
same process. Without velocity reports each pass starts with the phase-only acquisition search.
The tracker kernels are loaded before timing, as the service does at start (numba: ~0.3 s, or a
compile of ~10 s on a fresh install).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rfidnav.benchmarks.ranging_accuracy import as_csv_reads
from rfidnav.schemas.messages import TagRead, VelocityReport
from rfidnav.services.common.config import load_profile
from rfidnav.services.common.core import Output
from rfidnav.services.ranging.calibration import AntennaCalibration, calibrate
from rfidnav.services.ranging.core import RangingCore
from rfidnav.services.ranging.multipath import RayPattern
from rfidnav.services.ranging.tracker_kernels import warm_up
from rfidnav.sim.ranging_scenarios import as_outputs, moving_recording, static_recording


def _time_s(output: Output) -> float:
    message = output.message
    assert isinstance(message, (TagRead, VelocityReport))  # what a recording's outputs carry
    return message.time_s


def stream(recordings, tags: int) -> list[Output]:
    items = []
    for n in range(tags):
        recording = recordings[n % len(recordings)]
        epc = f"300833b2ddd9014000{n:06x}"
        for output in as_outputs(recording):
            moved = Output(output.topic, output.fields, output.message.model_copy(update={"epc": epc}))
            items.append((_time_s(moved) + 0.001 * n, moved))
    items.sort(key=lambda x: x[0])
    return [o for _, o in items]


def measure(
    outputs: list[Output], site, method: str, calibration: dict[str, AntennaCalibration] | None = None
) -> tuple[float, int, float]:
    core = RangingCore(site=site, method=method, calibration=calibration or {})
    reads = sum(1 for o in outputs if o.topic == "rsu_tag_read")
    started = time.process_time()
    estimates = 0
    for output in outputs:
        estimates += len(core.handle(output.topic, {k: str(v) for k, v in output.fields.items()}, output.message))
    cpu = time.process_time() - started
    duration = max(map(_time_s, outputs)) - min(map(_time_s, outputs))
    return reads / cpu, estimates, estimates / max(duration, 1e-9)


def ground_calibration(site, ray_pattern: bool = False) -> dict[str, AntennaCalibration]:
    """What ``rfidnav calibrate`` gives from static recordings at 3, 5, 7 and 12 m with the
    site's heights: a fitted ground and its ensemble, so the stopped-tag solver marginalizes over
    the ensemble and the tracker carries its tag-height hypotheses (the deployed cost). With
    ``ray_pattern``, as ``--ray-pattern`` gives it: both rays through the antenna's beam."""
    antenna = site.rsus[0].antennas[0]
    recordings = []
    for seed, distance in enumerate((3.0, 5.0, 7.0, 12.0)):
        recording = static_recording(site, distance, 500 + seed, duration_s=10.0)
        true_range = float(recording.true_range(np.array([recording.reads[0].time_s]))[0])
        recordings.append((as_csv_reads(recording), true_range))
    heights = (antenna.height_m, site.vehicle_tag_height_m)
    pattern = RayPattern.of(antenna) if ray_pattern else None
    fitted = calibrate(recordings[0][0], recordings[0][1], heights, tuple(recordings[1:]), pattern)
    return {str(antenna.antenna_id): fitted.for_ranging()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tags", type=int, default=50)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    warm_up()  # numba's kernel loading (or compile) is a start-up cost, not a per-read one
    site = load_profile("sim").site
    cases = {
        "stopped tags": [static_recording(site, d, seed, duration_s=10.0) for seed, d in enumerate((8, 15, 25, 35))],
        "moving tags (30 m/s passes)": [moving_recording(site, 30.0, seed) for seed in range(4)],
        # no velocity reports: each pass starts with the phase-only acquisition search
        "moving tags, phase only (30 m/s, no velocity)": [
            moving_recording(site, 30.0, seed, inject_velocity=False) for seed in range(4)
        ],
    }
    print("| tags in view | method | reads/s on one core (best of runs) | median | estimates/s per tag |")
    print("| --- | --- | --- | --- | --- |")
    for label, recordings in cases.items():
        outputs = stream(recordings, args.tags)
        site_used = recordings[0].site
        for method, calibration in (
            ("multifreq", None),
            ("multifreq, calibrated ground", ground_calibration(site_used)),
            ("multifreq, calibrated ground through the beam", ground_calibration(site_used, ray_pattern=True)),
            ("thesis", None),
        ):
            # the best of a few runs: on a shared (virtual) machine the slow runs measure the
            # neighbours; the median is printed too
            runs = [measure(outputs, site_used, method.split(",")[0], calibration) for _ in range(args.repeat)]
            rates = sorted(run[0] for run in runs)
            per_second = runs[0][2]
            print(
                f"| {args.tags} {label} | {method} | {rates[-1]:,.0f} | {rates[len(rates) // 2]:,.0f} | "
                f"{per_second / args.tags:.1f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
