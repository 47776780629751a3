"""Ranging accuracy benchmark: thesis method vs multifreq, same recordings, printed as a table.

    python -m rfidnav.benchmarks.ranging_accuracy [--seeds N] [--moving-seeds N]
        [--distances 2,10,20,30,40] [--speeds 1,5,15,30]

First, as a deployment would once per site, a calibration from static recordings at 3, 5, 7 and
12 m (their own seeds) fits the offset slope m and the ground reflection Gamma; the thesis method
gets the slope (its own eq. 3.2), multifreq both. Static: thesis layout (antenna and tag at one
height on a line), 20 s per distance, optional off-axis antenna; also multifreq with only the
slope (free-space model) to show what the two-ray model buys. Moving: a pass through a 45 m zone
with accelerations up to 2 m/s^2, injected speed through the tag's user memory (1 % scale error,
0.1 m/s noise, 50 ms latency), and without it. Impairments: phase noise growing at weak signal,
pi flips, per-channel offset jitter (0.05 rad), an offset slope (2e-9 rad/Hz, ~5 cm bias),
two-ray ground multipath (Gamma = -0.3), the read-rate model and 12-bit quantization. Error
statistics use estimates made after the first 2 s of reads (static) or all estimates within
40 m (moving) that are neither warming up nor flagged ambiguous; "valid estimates" is that share
of all estimates. "Error within 2 sigma" checks each estimate's stated 1-sigma: an honest sigma
puts ~95 % of the errors inside two of it ("fused s within 2 sigma": the same for the fused
track's published covariance). The bound column compares with the Cramer-Rao bound of the reads so far under
the simulated physics (two-ray reflection, per-channel offset jitter): for a static tag with its
offset unknown; for a pass with position, speed, offset and acceleration unknown (acceleration
piecewise linear between knots 0.5 s apart, 1.5 m/s^2 RMS prior, as smooth as the simulated
driving), the injected speed reports counted as what they are (20 Hz, 0.1 m/s white noise, one
1 % scale error for the pass), or no reports at all without injected speed.

A second table takes every estimate of the moving multifreq cases, flagged ones too, by true
range: what a reader of "all reads within 40 m" would count, with the bound at each estimate's
time. Early in a fast pass too few channels have been visited to range at all (the bound is
metres, or infinite on one channel), which is why the first table counts valid estimates and
says what share they are.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from rfidnav.schemas.messages import FusedTrack, RangeEstimate
from rfidnav.schemas.scenario import OdometryParams
from rfidnav.services.common.config import load_profile
from rfidnav.services.fusion.core import FusionCore
from rfidnav.services.ranging.bounds import SpeedReports, crlb_moving_range_variance, crlb_range_variance
from rfidnav.services.ranging.calibration import AntennaCalibration, CsvRead, calibrate
from rfidnav.services.ranging.core import RangingCore
from rfidnav.services.ranging.multipath import GroundPath
from rfidnav.services.ranging.static_solver import StaticRanger
from rfidnav.sim.ranging_scenarios import (
    REALISTIC_RF,
    Recording,
    as_outputs,
    bench_site,
    moving_recording,
    static_recording,
)

CALIBRATION_DISTANCES_M = (3.0, 3.5, 4.0, 4.5, 5.0, 6.0, 7.0, 8.0, 10.0, 12.0)
# The pass bound's acceleration model: piecewise linear between knots 0.5 s apart, each knot
# unknown with this prior. The simulated passes accelerate as a sinusoid of amplitude 2 m/s^2
# (RMS 1.4) and period 2-6 s, which knots 0.5 s apart follow closely.
PASS_ACCELERATION_RMS_MPS2 = 1.5
PASS_ACCELERATION_KNOT_S = 0.5


def as_csv_reads(recording: Recording) -> list[CsvRead]:
    return [
        CsvRead(r.time_s, r.antenna_id, r.epc, r.frequency_hz, r.phase_rad, r.peak_rssi_dbm) for r in recording.reads
    ]


def read_channels_and_sigmas(recording: Recording) -> tuple[np.ndarray, np.ndarray]:
    """Each read's frequency and reported-phase sigma (the estimator's noise model of its RSSI)."""
    phase_sigma = StaticRanger().phase_sigma
    return (
        np.array([r.frequency_hz for r in recording.reads]),
        np.array([phase_sigma(r.peak_rssi_dbm) for r in recording.reads]),
    )


def range_bounds(
    recording: Recording,
    times: np.ndarray,
    true_ranges: np.ndarray,
    *,
    moving: bool,
    use_velocity: bool,
    ground: GroundPath | None,
    channel_jitter_rad: float = REALISTIC_RF.channel_jitter_rad,
) -> np.ndarray:
    """The Cramer-Rao bound on range variance at each of ``times`` from every read before it.
    Static: the offset unknown. A pass: position, speed, offset and a smooth acceleration unknown
    (the tracker knows none of them), the injected speed reports as what they are, along the
    true track."""
    freqs, sig = read_channels_and_sigmas(recording)
    read_t = np.array([r.time_s for r in recording.reads])
    if not moving:
        return np.array(
            [
                crlb_range_variance(freqs[read_t <= t], sig[read_t <= t], ground, float(r), channel_jitter_rad)
                for t, r in zip(times, true_ranges)
            ]
        )
    antenna = recording.site.rsus[0].antennas[0]
    truth_t = np.array([x.time_s for x in recording.truth])
    truth_s = np.array([x.s_m for x in recording.truth])
    along = antenna.s_m - np.interp(read_t, truth_t, truth_s)
    ranges = recording.true_range(read_t)
    offset = float(np.median(np.sqrt(np.maximum(ranges**2 - along**2, 0.0))))
    odometry = OdometryParams()
    reports = (
        SpeedReports(np.array([v.time_s for v in recording.velocities]), odometry.noise_mps, odometry.scale_error)
        if use_velocity and recording.velocities
        else None
    )
    return crlb_moving_range_variance(
        read_t,
        freqs,
        sig,
        along,
        offset,
        times,
        None,
        channel_jitter_rad,
        ground,
        acceleration_sigma_mps2=PASS_ACCELERATION_RMS_MPS2,
        acceleration_knot_s=PASS_ACCELERATION_KNOT_S,
        speed_reports=reports,
    )


def ground_path(recording: Recording, reflection: float = REALISTIC_RF.two_ray_reflection) -> GroundPath:
    """The recording's antenna's view of the ground (default: the simulated reflection)."""
    antenna = recording.site.rsus[0].antennas[0]
    return GroundPath(antenna.height_m, recording.site.vehicle_tag_height_m, reflection)


def site_calibration(site, seed: int = 1000) -> AntennaCalibration:
    """What a deployment does once per site: static recordings at known distances (other seeds
    than the benchmark's), fitted with the antenna and tag heights: offset slope m and Gamma."""
    recordings = [
        (as_csv_reads(static_recording(site, distance, seed + i, duration_s=20.0)), distance)
        for i, distance in enumerate(CALIBRATION_DISTANCES_M)
    ]
    antenna = bench_site(site).rsus[0].antennas[0]
    cal = calibrate(
        recordings[0][0], recordings[0][1], (antenna.height_m, site.vehicle_tag_height_m), tuple(recordings[1:])
    )
    print(
        f"site calibration from {', '.join(f'{d:g}' for d in CALIBRATION_DISTANCES_M)} m: "
        f"m = {cal.slope_rad_per_hz:.2e} +- {cal.slope_sigma_rad_per_hz:.1e} rad/Hz (simulated "
        f"{REALISTIC_RF.offset_slope_rad_per_hz:.1e}), Gamma = {cal.ground_reflection:+.2f} +- "
        f"{cal.ground_reflection_sigma:.2f} (simulated {REALISTIC_RF.two_ray_reflection:+.2f})\n",
        flush=True,
    )
    return cal.for_ranging()


def evaluate(
    recording: Recording,
    method: str,
    use_velocity: bool,
    after_s: float,
    max_range: float,
    calibration: AntennaCalibration | None = None,
):
    cals = {} if calibration is None else {str(recording.site.rsus[0].antennas[0].antenna_id): calibration}
    core = RangingCore(site=recording.site, method=method, use_velocity=use_velocity, calibration=cals)
    fusion = FusionCore(site=recording.site)
    estimates: list[RangeEstimate] = []
    tracks: list[FusedTrack] = []
    cost = 0.0  # ranging only: fusion is not part of the per-read cost
    for output in as_outputs(recording):
        fields = {k: str(v) for k, v in output.fields.items()}
        tick = time.perf_counter()
        outputs = core.handle(output.topic, fields, output.message)
        cost += time.perf_counter() - tick
        produced = [o.message for o in outputs if isinstance(o.message, RangeEstimate)]
        estimates += produced
        if output.topic == "velocity" and use_velocity:
            fusion.handle("velocity", {}, output.message)
        for estimate in produced:
            tracks += [o.message for o in fusion.handle("range", {}, estimate) if isinstance(o.message, FusedTrack)]
    if not recording.reads:
        return None
    t0 = recording.reads[0].time_s
    valid_flags = np.array(
        [("warming_up" not in e.quality and "ambiguous" not in e.quality) for e in estimates], dtype=np.bool_
    )
    first_valid = (estimates[int(np.argmax(valid_flags))].time_s - t0) if valid_flags.any() else float("nan")
    # every estimate in the zone (after after_s, within max_range), valid or flagged
    if not estimates:
        return None
    times = np.array([e.time_s for e in estimates])
    truth = recording.true_range(times)
    zone = (times - t0 >= after_s) & (truth <= max_range)
    if not np.any(zone & valid_flags):
        return None
    times, truth, valid = times[zone], truth[zone], valid_flags[zone]
    err_all = np.array([e.range_m for e, z in zip(estimates, zone) if z]) - truth
    sigma_all = np.array([e.sigma_m for e, z in zip(estimates, zone) if z])
    err, sigma_m = err_all[valid], sigma_all[valid]
    # Cramer-Rao bound from every read up to each estimate, for the simulated physics (the true
    # two-ray reflection at the true range, the channel offset jitter)
    bounds = range_bounds(
        recording, times, truth, moving=max_range < 1e9, use_velocity=use_velocity, ground=ground_path(recording)
    )
    truth_t = np.array([x.time_s for x in recording.truth])
    truth_s = np.array([x.s_m for x in recording.truth])
    finite = bounds[valid][np.isfinite(bounds[valid])]
    moving_tracks = [t for t in tracks if not t.coasting and t.time_s - t0 >= after_s]
    fused = np.array([t.s_m - np.interp(t.time_s, truth_t, truth_s) for t in moving_tracks])
    fused_sigma = np.array([math.sqrt(max(t.covariance[0][0], 0.0)) for t in moving_tracks])
    return dict(
        rmse=float(np.sqrt(np.mean(err**2))),
        p95=float(np.percentile(np.abs(err), 95)),
        max=float(np.abs(err).max()),
        first=first_valid,
        outliers=float(np.mean(np.abs(err) > 1.0)),
        us_per_read=cost / len(recording.reads) * 1e6,
        n=int(err.size),
        coverage=err.size / max(err_all.size, 1),
        honest=float(np.mean(np.abs(err) <= 2 * sigma_m)),
        crlb=float(np.sqrt(np.mean(finite))) if finite.size else float("nan"),
        fused=float(np.sqrt(np.mean(fused**2))) if fused.size else float("nan"),
        fused_outliers=float(np.mean(np.abs(fused) > 1.0)) if fused.size else float("nan"),
        fused_honest=float(np.mean(np.abs(fused) <= 2 * fused_sigma)) if fused.size else float("nan"),
        every=dict(truth=truth, err=err_all, valid=valid, bound=bounds),
    )


DISTANCE_BINS_M = ((0.0, 10.0), (10.0, 20.0), (20.0, 30.0), (30.0, 40.0))


def by_distance_rows(label: str, results: list[dict | None]) -> list[str]:
    """Every estimate of a moving case by true range: the flagged ones too, with the bound."""
    good = [r["every"] for r in results if r]
    if not good:
        return []
    truth = np.concatenate([g["truth"] for g in good])
    err = np.concatenate([g["err"] for g in good])
    valid = np.concatenate([g["valid"] for g in good])
    bound = np.concatenate([g["bound"] for g in good])
    rows = []
    for lo, hi in DISTANCE_BINS_M:
        inside = (truth >= lo) & (truth < hi)
        if not inside.any():
            continue
        b = bound[inside]
        finite = b[np.isfinite(b)]
        rmse = lambda mask: f"{float(np.sqrt(np.mean(err[mask] ** 2))):.3f}" if mask.any() else "-"  # noqa: E731
        rows.append(
            f"| {label} | {lo:g}-{hi:g} m | {int(inside.sum())} | {100 * float(valid[inside].mean()):.0f} % | "
            f"{rmse(inside & valid)} | {rmse(inside)} | "
            f"{float(np.sqrt(np.mean(finite))) if finite.size else float('nan'):.3f} | "
            f"{100 * float(np.mean(~np.isfinite(b))):.0f} % |"
        )
    return rows


def row(label: str, results: list[dict | None]) -> str:
    good = [r for r in results if r]
    if not good:
        return f"| {label} | - | - | - | - | - | - | - | - | - | - | - | - |"
    mean = lambda k: float(np.mean([r[k] for r in good]))  # noqa: E731
    rmse = float(np.sqrt(np.mean([r["rmse"] ** 2 for r in good])))
    crlb = float(np.sqrt(np.mean([r["crlb"] ** 2 for r in good])))
    fused = [r["fused"] for r in good if np.isfinite(r["fused"])]
    fused_rmse = f"{float(np.sqrt(np.mean(np.square(fused)))):.3f}" if fused else "-"
    fused_out = [r["fused_outliers"] for r in good if np.isfinite(r["fused_outliers"])]
    fused_outliers = f"{100 * float(np.mean(fused_out)):.1f} %" if fused_out else "-"
    fused_in = [r["fused_honest"] for r in good if np.isfinite(r["fused_honest"])]
    fused_honest = f"{100 * float(np.mean(fused_in)):.0f} %" if fused_in else "-"
    return (
        f"| {label} | {rmse:.3f} | {mean('p95'):.3f} | {max(r['max'] for r in good):.2f} | {mean('first'):.2f} | "
        f"{100 * mean('outliers'):.1f} % | {100 * mean('coverage'):.0f} % | {100 * mean('honest'):.0f} % | "
        f"{rmse / crlb:.2f} | {fused_rmse} | "
        f"{fused_outliers} | {fused_honest} | {mean('us_per_read'):.0f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--distances", default="2,4,6,8,10,15,20,25,30,35,40")
    parser.add_argument("--angles", default="22,45")
    parser.add_argument("--speeds", default="1,5,15,30")
    parser.add_argument(
        "--moving-seeds",
        type=int,
        default=None,
        help="passes per moving case (default: --seeds); a pass's outcome varies more than a static run's",
    )
    args = parser.parse_args()
    site = load_profile("sim").site
    seeds = range(args.seeds)
    cal = site_calibration(site)
    slope_only = AntennaCalibration(cal.slope_rad_per_hz, 0.0)
    print(
        "| case / method | RMSE m | p95 m | max m | first valid s | outliers >1 m | valid estimates "
        "| error within 2 sigma | RMSE / sqrt(CRLB) | fused s RMSE m | fused outliers >1 m | fused s within 2 sigma "
        "| us/read |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    static_methods = (
        ("thesis", "thesis", slope_only),
        ("multifreq", "multifreq", cal),
        ("multifreq, free-space model", "multifreq", slope_only),
    )
    for distance in [float(d) for d in args.distances.split(",") if d]:
        recordings = [static_recording(site, distance, seed) for seed in seeds]
        for label, method, calibration in static_methods:
            print(
                row(
                    f"static {distance:g} m, {label}",
                    [evaluate(r, method, True, 2.0, 1e9, calibration) for r in recordings],
                ),
                flush=True,
            )
    for angle in [float(a) for a in args.angles.split(",") if a]:
        recordings = [static_recording(site, 30.0, seed, yaw_offset_deg=angle) for seed in seeds]
        for label, method, calibration in static_methods[:2]:
            print(
                row(
                    f"static 30 m, {angle:g} deg off-axis, {label}",
                    [evaluate(r, method, True, 2.0, 1e9, calibration) for r in recordings],
                ),
                flush=True,
            )
    distance_rows = []
    for speed in [float(s) for s in args.speeds.split(",") if s]:
        recordings = [moving_recording(site, speed, seed) for seed in range(args.moving_seeds or args.seeds)]
        for method, injected in (("thesis", True), ("multifreq", True), ("multifreq", False)):
            label = f"moving {speed:g} m/s, {method}{'' if injected else ', no injected speed'}"
            calibration = slope_only if method == "thesis" else cal
            results = [evaluate(r, method, injected, 0.0, 40.0, calibration) for r in recordings]
            print(row(label, results), flush=True)
            if method == "multifreq":
                distance_rows += by_distance_rows(label, results)
    if distance_rows:
        print(
            "\nEvery estimate of the moving cases by true range, flagged ones too (the table above counts the "
            "valid ones); the bound's RMS over the bin's finite values, and the share where it is infinite "
            "(too few channels yet to range at all):\n"
        )
        print(
            "| case | true range | estimates | valid | RMSE valid m | RMSE every estimate m | sqrt(CRLB) m | "
            "bound infinite |"
        )
        print("| --- | --- | --- | --- | --- | --- | --- | --- |")
        print("\n".join(distance_rows))


if __name__ == "__main__":
    main()
