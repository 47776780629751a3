"""Ranging on worlds drawn from families, through the README's flow, reported on held-out seeds.

    python -m rfidnav.benchmarks.ranging_worlds [--worlds 24] [--seed-base 1000] [--hindsight] [--ray-pattern]
        [--json]

One simulated world is one choice of everything the estimator was not told: each world draws its
antenna mounting (facing oncoming or departing traffic, across the road, or on a gantry over
the lane looking down at oncoming traffic: 5-7.5 m up, down-tilt 20-60 deg), antenna height
1-7 m and lateral offset 0-8 m from the lane (a gantry's: up to 1.8 m from the lane centre),
the tag's real height 0.5-1.6 m (the site file keeps saying 1.2 m), the link (RSSI at 1 m -5 to
-25 dBm, reader sensitivity -80 to -88 dBm), the ground (a Fresnel ground of permittivity 3-15
and 0-3 cm roughness, or a constant Gamma), the hardware (offset slope up to 3e-7 rad/Hz either
sign, per-channel jitter 0-0.08 rad), whether the reader reports Doppler, and its read rate
(20-300 reads/s). Then, as a user would: calibrate from static recordings at 3, 5, 7 and 12 m
(with the site's heights), range static tags at 3, 10, 20 and 35 m (after 2 s), passes at 5 and
30 m/s with injected speed and a 30 m/s pass without it (an across antenna: static tags within a
few metres of its foot, on both sides). Ranged causally, as the live service does, or with
``--hindsight`` as ``rfidnav range`` does (``tracker.Hindsight``); with ``--ray-pattern`` calibrated
through the antenna's beam as ``rfidnav calibrate --ray-pattern`` does (the simulator's own rays
share one gain: this measures that flag on a world it does not fit). Seeds from ``--seed-base``
on are the report set; tune on others (the code's defaults were set on seeds below 1000).

Per family (mounting) and for all worlds: RMSE of the unflagged estimates, their share, that
RMSE over the root-mean-square Cramer-Rao bound at those estimates (from the reads' phases and
the world's per-channel jitter, with the ground left out: a ground whose parameters are known
would add range information from its frequency pattern that no calibration delivers, up to 100x
under a gantry; for a pass with position, speed, offset and acceleration unknown, as in
``ranging_accuracy``), the share within 2 sigma, and the share of unflagged
estimates off by more than both 0.5 m and 3 sigma (flagged ok and far off: the failure that
matters most).
"""

from __future__ import annotations

import argparse
import json
import math
import os
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from rfidnav.benchmarks.ranging_accuracy import as_csv_reads, range_bounds, read_channels_and_sigmas
from rfidnav.progress import pool_map
from rfidnav.schemas.messages import FusedTrack, RangeEstimate
from rfidnav.schemas.scenario import RfParams
from rfidnav.schemas.site import Site
from rfidnav.services.common.config import load_profile
from rfidnav.services.fusion.core import FusionCore
from rfidnav.services.ranging.bounds import ChannelSet, channel_set, crlb_calibrated_static_variance
from rfidnav.services.ranging.calibration import AntennaCalibration, calibrate
from rfidnav.services.ranging.core import RangingCore
from rfidnav.services.ranging.multipath import RayPattern
from rfidnav.services.ranging.tracker import Hindsight
from rfidnav.sim.ranging_scenarios import (
    MOUNTINGS,
    Recording,
    as_outputs,
    bench_site,
    moving_recording,
    static_recording,
)

CALIBRATION_DISTANCES_M = (3.0, 5.0, 7.0, 12.0)
STATIC_DISTANCES_M = (3.0, 10.0, 20.0, 35.0)
# An antenna across the road sees the lane only near its foot: its static tags stand there,
# on both sides (metres along the road before the antenna; negative: past it).
ACROSS_CALIBRATION_M = (3.0, 1.5, -1.5, -3.0)
ACROSS_STATIC_M = (4.0, 2.0, -2.0, -5.0)


@dataclass(frozen=True)
class World:
    seed: int
    mounting: str
    site: Site
    tag_height_m: float
    rf: RfParams

    def describe(self) -> str:
        antenna = self.site.rsus[0].antennas[0]
        ground = (
            f"Fresnel eps {self.rf.ground_permittivity:.0f}"
            if self.rf.ground_permittivity
            else f"Gamma {self.rf.two_ray_reflection:+.2f}"
        )
        doppler = "Doppler" if self.rf.report_doppler else "no Doppler"
        tilt = f", tilt {antenna.down_tilt_deg:.0f} deg" if antenna.down_tilt_deg is not None else ""
        return (
            f"{self.mounting}, h {antenna.height_m:.1f} m{tilt}, tag {self.tag_height_m:.2f} m, "
            f"P1 {self.rf.rssi_at_1m_dbm:.0f} dBm, {ground}, m {self.rf.offset_slope_rad_per_hz:.1e}, {doppler}, "
            f"{self.rf.read_rate_hz:.0f} reads/s"
        )


def _along(world: World, distances: tuple[float, ...], across: tuple[float, ...]) -> tuple[float, ...]:
    """Where a user would stand static tags: where the antenna looks (before it when it faces
    oncoming traffic, past it when it faces departing traffic, beside it when across)."""
    if world.mounting == "across":
        return across
    return tuple(-d for d in distances) if world.mounting == "facing_departing" else distances


def draw_world(base: Site, seed: int) -> World:
    rng = np.random.default_rng(seed)
    mounting = MOUNTINGS[int(rng.integers(len(MOUNTINGS)))]
    site = bench_site(base, in_lane=False, mounting=mounting)
    road = site.roads[0]
    lane = road.lane(0)
    antenna = site.rsus[0].antennas[0]
    lateral = lane.center_offset_m - float(rng.uniform(0.0, 8.0)) * (
        1 if antenna.lateral_m < lane.center_offset_m else -1
    )
    height = float(rng.uniform(1.0, 7.0))
    update: dict[str, Any] = {"height_m": height, "lateral_m": lateral}
    if mounting == "gantry":
        # over the lane (up to a half lane off its centre) on a sign gantry's truss, looking down
        # at oncoming traffic
        update = {
            "height_m": float(rng.uniform(5.0, 7.5)),
            "lateral_m": lane.center_offset_m + float(rng.uniform(-1.8, 1.8)),
            "down_tilt_deg": float(rng.uniform(20.0, 60.0)),
        }
    antenna = antenna.model_copy(update=update)
    site = site.model_copy(update={"rsus": [site.rsus[0].model_copy(update={"antennas": [antenna]})]})
    fresnel = bool(rng.random() < 0.7)
    rf = RfParams(
        read_rate_hz=float(rng.uniform(20.0, 300.0)),
        rssi_at_1m_dbm=float(rng.uniform(-25.0, -5.0)),
        sensitivity_dbm=float(rng.uniform(-88.0, -80.0)),
        channel_jitter_rad=float(rng.uniform(0.0, 0.08)),
        offset_slope_rad_per_hz=float(rng.uniform(-3e-7, 3e-7)),
        two_ray_reflection=0.0 if fresnel else float(rng.uniform(-0.6, 0.0)),
        ground_permittivity=float(rng.uniform(3.0, 15.0)) if fresnel else None,
        ground_roughness_m=float(rng.uniform(0.0, 0.03)),
        report_doppler=bool(rng.random() < 0.5),
    )
    return World(seed, mounting, site, float(rng.uniform(0.5, 1.6)), rf)


def calibration_recordings(
    world: World, base: Site, distances: tuple[float, ...] = CALIBRATION_DISTANCES_M
) -> list[tuple[Recording, float]]:
    """The static recordings a user would calibrate this world's antenna from, each with its
    true (slant) range; those the antenna barely heard are left out."""
    antenna = world.site.rsus[0].antennas[0]
    recordings = []
    across = ACROSS_CALIBRATION_M if distances == CALIBRATION_DISTANCES_M else ACROSS_CALIBRATION_M[: len(distances)]
    for i, along in enumerate(_along(world, distances, across)):
        recording = static_recording(
            base,
            along,
            world.seed * 100 + i,
            duration_s=20.0,
            rf=world.rf,
            site=world.site,
            tag_height_m=world.tag_height_m,
            tag_seen_from_behind=world.mounting != "facing_oncoming",
        )
        if len(recording.reads) >= 10:
            key = f"{world.site.rsus[0].rsu_id}/{antenna.antenna_id}"
            distance = float(recording.true_range(np.array([recording.reads[0].time_s]), key)[0])
            recordings.append((recording, distance))
    return recordings


def calibrate_recordings(world: World, recordings: list[tuple[Recording, float]]) -> AntennaCalibration:
    """`rfidnav calibrate` on the recordings, with the site's heights (not the world's)."""
    if not recordings:  # the antenna never heard the calibration tag: ranging runs uncalibrated
        return AntennaCalibration(calibrated=False)
    antenna = world.site.rsus[0].antennas[0]
    rows = [(as_csv_reads(recording), distance) for recording, distance in recordings]
    heights = (antenna.height_m, world.site.vehicle_tag_height_m)
    pattern = RayPattern.of(antenna) if OPTIONS["ray_pattern"] else None
    cal = calibrate(rows[0][0], rows[0][1], heights, tuple(rows[1:]), pattern)
    return cal.for_ranging()


def calibrate_world(
    world: World, base: Site, distances: tuple[float, ...] = CALIBRATION_DISTANCES_M
) -> AntennaCalibration:
    return calibrate_recordings(world, calibration_recordings(world, base, distances))


# Estimator parameters to try instead of the defaults (``--set name=value``): for tuning, on
# training seeds only.
OVERRIDES: dict[str, Any] = {}
# ``--hindsight``: range as ``rfidnav range`` does by default, in three passes (``tracker.Hindsight``)
# rather than causally, as the live service does; ``--ray-pattern``: calibrate through the beam
OPTIONS: dict[str, Any] = {"hindsight": False, "ray_pattern": False}


def init_worker(overrides: dict[str, Any], options: dict[str, Any]) -> None:
    """A pool worker takes the parent's ``--set`` overrides and options (fusion_worlds's too)."""
    OVERRIDES.update(overrides)
    OPTIONS.update(options)


def range_recording(
    recording: Recording, calibration: AntennaCalibration, use_velocity: bool, tracks: list[FusedTrack] | None = None
) -> list[RangeEstimate]:
    """The recording's range estimates; with ``tracks``, also fused as the RSU's fusion would
    (its velocity reports too when they are injected), the fused tracks appended there."""
    if not OPTIONS["hindsight"]:
        return _range_pass(recording, calibration, use_velocity, tracks, None)
    hindsight = Hindsight.prepared(
        lambda pass_hindsight, _: _range_pass(recording, calibration, use_velocity, None, pass_hindsight)
    )
    return _range_pass(recording, calibration, use_velocity, tracks, hindsight)


def _range_pass(
    recording: Recording,
    calibration: AntennaCalibration,
    use_velocity: bool,
    tracks: list[FusedTrack] | None,
    hindsight: Hindsight | None,
) -> list[RangeEstimate]:
    antenna = recording.site.rsus[0].antennas[0]
    core = RangingCore(
        site=recording.site,
        use_velocity=use_velocity,
        calibration={str(antenna.antenna_id): calibration},
        hindsight=hindsight,
    )
    if OVERRIDES:
        core.multifreq = replace(core.multifreq, **OVERRIDES)
    fusion = FusionCore(site=recording.site) if tracks is not None else None
    out: list[RangeEstimate] = []
    for output in as_outputs(recording):
        produced = [
            p.message
            for p in core.handle(output.topic, {k: str(v) for k, v in output.fields.items()}, output.message)
            if isinstance(p.message, RangeEstimate)
        ]
        out += produced
        if fusion is None or tracks is None:
            continue
        if output.topic == "velocity" and use_velocity:
            fusion.handle("velocity", {}, output.message)
        for estimate in produced:
            tracks += [o.message for o in fusion.handle("range", {}, estimate) if isinstance(o.message, FusedTrack)]
    return out


def score_fused(recording: Recording, tracks: list[FusedTrack]) -> dict[str, list]:
    """Each fused track point's along-road error against the truth and its published sigma
    (coasting points left out: they are predictions, flagged as such)."""
    truth_t = np.array([x.time_s for x in recording.truth])
    truth_s = np.array([x.s_m for x in recording.truth])
    points = [t for t in tracks if not t.coasting]
    return {
        "fused_err": [t.s_m - float(np.interp(t.time_s, truth_t, truth_s)) for t in points],
        "fused_sigma": [math.sqrt(max(t.covariance[0][0], 0.0)) for t in points],
    }


BOUND_SAMPLES = 200  # estimates per case the Cramer-Rao bound is evaluated at (it is smooth in time)


def score(
    recording: Recording,
    estimates: list[RangeEstimate],
    after_s: float,
    max_range_m: float,
    world: World | None = None,
    moving: bool = False,
    use_velocity: bool = True,
    calibration_sets: tuple[ChannelSet, ...] | None = None,
) -> dict[str, list]:
    """Each estimate's error, sigma and flag in the zone; with the ``world``, also the bound
    (variance) at a sample of the unflagged ones, and for a stopped tag with the
    ``calibration_sets`` the bound with its slope and ground known only from them."""
    if not estimates or not recording.reads:
        return {"err": [], "sigma": [], "valid": [], "bound": []}
    t0 = recording.reads[0].time_s
    times = np.array([e.time_s for e in estimates])
    truth = recording.true_range(times)
    zone = (times - t0 >= after_s) & (truth <= max_range_m)
    valid = np.array(["ok" in e.quality for e in estimates])
    err = np.array([e.range_m for e in estimates]) - truth
    sigma = np.array([e.sigma_m for e in estimates])
    bound: list[float] = []
    picked = np.flatnonzero(zone & valid)
    if world is not None and picked.size:
        picked = picked[np.linspace(0, picked.size - 1, min(BOUND_SAMPLES, picked.size)).astype(int)]
        bound = range_bounds(
            recording,
            times[picked],
            truth[picked],
            moving=moving,
            use_velocity=use_velocity,
            ground=None,
            channel_jitter_rad=world.rf.channel_jitter_rad,
        ).tolist()
    result = {"err": err[zone].tolist(), "sigma": sigma[zone].tolist(), "valid": valid[zone].tolist(), "bound": bound}
    if world is not None and calibration_sets is not None and not moving and picked.size:
        result["bound_ground"] = ground_unknown_bounds(recording, world, times[picked], truth[picked], calibration_sets)
    return result


def ground_unknown_bounds(
    recording: Recording,
    world: World,
    times: np.ndarray,
    ranges: np.ndarray,
    calibration_sets: tuple[ChannelSet, ...],
) -> list[float]:
    """The stopped tag's range bound at each time from its reads so far, with the offset slope,
    the tag height and the ground unknown but for what the calibration recordings say of them
    (the world's own ground taken as the estimator's two-ray family: roughness left out)."""
    freqs, sig = read_channels_and_sigmas(recording)
    read_t = np.array([r.time_s for r in recording.reads])
    antenna = world.site.rsus[0].antennas[0]
    return [
        crlb_calibrated_static_variance(
            channel_set(freqs[read_t <= t], sig[read_t <= t], float(r)),
            calibration_sets,
            antenna.height_m,
            world.tag_height_m,
            world.rf.two_ray_reflection,
            world.rf.ground_permittivity,
            world.rf.channel_jitter_rad,
        )
        for t, r in zip(times, ranges)
    ]


def world_pass(world: World, base: Site, speed_mps: float, seed: int, inject_velocity: bool) -> Recording:
    """A whole pass through the world's antenna (30 m beyond it too), its tag at the world's height."""
    return moving_recording(
        base,
        speed_mps,
        seed,
        inject_velocity=inject_velocity,
        rf=world.rf,
        mounting=world.mounting,
        past_m=30.0,
        site=world.site,
        tag_height_m=world.tag_height_m,
    )


def world_static_recording(world: World, base: Site, nominal_m: float, along_m: float) -> Recording:
    """The stopped tag of one static case: ``along_m`` before the antenna (the place ``_along``
    gives for the case's ``nominal_m``), 12 s of reads, its seed from the case."""
    return static_recording(
        base,
        along_m,
        world.seed * 100 + 50 + int(nominal_m),
        rf=world.rf,
        site=world.site,
        tag_height_m=world.tag_height_m,
        duration_s=12.0,
        tag_seen_from_behind=world.mounting != "facing_oncoming",
    )


def run_world(
    world: World, base: Site, calibration_distances: tuple[float, ...] = CALIBRATION_DISTANCES_M
) -> dict[str, dict[str, list]]:
    recordings = calibration_recordings(world, base, calibration_distances)
    calibration = calibrate_recordings(world, recordings)
    sets = tuple(channel_set(*read_channels_and_sigmas(recording), distance) for recording, distance in recordings)
    cases: dict[str, dict[str, list]] = {}
    for nominal, distance in zip(STATIC_DISTANCES_M, _along(world, STATIC_DISTANCES_M, ACROSS_STATIC_M)):
        rec = world_static_recording(world, base, nominal, distance)
        cases[f"static {nominal:g} m"] = score(
            rec, range_recording(rec, calibration, True), 2.0, 45.0, world, calibration_sets=sets
        )
    for speed, inject, name in (
        (5.0, True, "moving 5 m/s"),
        (30.0, True, "moving 30 m/s"),
        (30.0, False, "phase only 30 m/s"),
    ):
        rec = world_pass(world, base, speed, world.seed * 100 + 80 + int(speed) + inject, inject)
        tracks: list[FusedTrack] = []
        cases[name] = score(rec, range_recording(rec, calibration, inject, tracks), 0.0, 40.0, world, True, inject)
        cases[name].update(score_fused(rec, tracks))
    return cases


def summarize(scores: list[dict[str, list]]) -> dict[str, float]:
    err = np.concatenate([np.asarray(s["err"], dtype=float) for s in scores]) if scores else np.zeros(0)
    sigma = np.concatenate([np.asarray(s["sigma"], dtype=float) for s in scores]) if scores else np.zeros(0)
    valid = np.concatenate([np.asarray(s["valid"], dtype=bool) for s in scores]) if scores else np.zeros(0, bool)
    e, s = err[valid], sigma[valid]
    bounds = np.concatenate([np.asarray(x.get("bound", []), dtype=float) for x in scores]) if scores else np.zeros(0)
    bounds = bounds[np.isfinite(bounds)]
    ground = [np.asarray(x["bound_ground"], dtype=float) for x in scores if "bound_ground" in x]
    ground_bounds = np.concatenate(ground) if ground else np.zeros(0)
    ground_bounds = ground_bounds[np.isfinite(ground_bounds)]
    return {
        "rmse_over_bound": (
            float(np.sqrt(np.mean(e**2)) / np.sqrt(np.mean(bounds))) if e.size and bounds.size else math.nan
        ),
        # static only: the bound with the slope and ground known just from the calibration
        "ground_bound_m": float(np.sqrt(np.mean(ground_bounds))) if ground_bounds.size else math.nan,
        "rmse_over_ground_bound": (
            float(np.sqrt(np.mean(e**2) / np.mean(ground_bounds))) if e.size and ground_bounds.size else math.nan
        ),
        "estimates": int(err.size),
        "unflagged": float(valid.mean()) if valid.size else math.nan,
        "rmse": float(np.sqrt(np.mean(e**2))) if e.size else math.nan,
        "within_2_sigma": float(np.mean(np.abs(e) <= 2 * s)) if e.size else math.nan,
        "ok_far_off": float(np.mean((np.abs(e) > 0.5) & (np.abs(e) > 3 * s))) if e.size else math.nan,
    }


def summarize_fused(scores: list[dict[str, list]], prefix: str = "fused_") -> dict[str, float]:
    """Fused along-road position: RMSE, the share of points off by more than 1 m and the share
    within 2 published sigma, over every point of the passes (``prefix + "err"`` and
    ``prefix + "sigma"`` of each score)."""
    err = (
        np.concatenate([np.asarray(s.get(prefix + "err", []), dtype=float) for s in scores]) if scores else np.zeros(0)
    )
    sigma = (
        np.concatenate([np.asarray(s.get(prefix + "sigma", []), dtype=float) for s in scores])
        if scores
        else np.zeros(0)
    )
    return {
        "points": int(err.size),
        "rmse": float(np.sqrt(np.mean(err**2))) if err.size else math.nan,
        "off_1m": float(np.mean(np.abs(err) > 1.0)) if err.size else math.nan,
        "within_2_sigma": float(np.mean(np.abs(err) <= 2 * sigma)) if err.size else math.nan,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--worlds", type=int, default=24)
    parser.add_argument("--seed-base", type=int, default=1000, help="first seed of the report set")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worlds run in parallel")
    parser.add_argument(
        "--calibrate-at",
        default=",".join(f"{d:g}" for d in CALIBRATION_DISTANCES_M),
        help="distances of the static calibration recordings, m (e.g. 10: one recording, as a hurried user)",
    )
    parser.add_argument(
        "--set", action="append", default=[], help="estimator parameter NAME=VALUE instead of its default (tuning)"
    )
    parser.add_argument(
        "--hindsight",
        action="store_true",
        help="range in two passes, as `rfidnav range` does (default: causally, as the live service)",
    )
    parser.add_argument("--ray-pattern", action="store_true", help="calibrate through the antenna's beam")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    OPTIONS["hindsight"] = args.hindsight
    OPTIONS["ray_pattern"] = args.ray_pattern
    for setting in args.set:
        name, _, value = setting.partition("=")
        OVERRIDES[name] = float(value)
    calibration_distances = tuple(float(x) for x in args.calibrate_at.split(","))
    base = load_profile("sim").site
    by_family: dict[tuple[str, str], list] = defaultdict(list)
    by_case: dict[str, list] = defaultdict(list)
    worlds = [draw_world(base, args.seed_base + i) for i in range(args.worlds)]
    for world in worlds:
        print(f"world {world.seed}: {world.describe()}", flush=True)
    with ProcessPoolExecutor(
        max_workers=max(args.jobs, 1), initializer=init_worker, initargs=(OVERRIDES, OPTIONS)
    ) as pool:
        results = pool_map(
            pool, run_world, worlds, [base] * len(worlds), [calibration_distances] * len(worlds), description="worlds"
        )
    for world, cases in zip(worlds, results):
        for case, score_ in cases.items():
            kind = case.split(" ")[0] if not case.startswith("phase") else "phase only"
            by_family[(world.mounting, kind)].append((world.seed, score_))
            by_case[case].append((world.seed, score_))
    rows = [(f"{m} / {k}", summarize([x for _, x in v]), worst(v)) for (m, k), v in sorted(by_family.items())]
    rows += [(f"all worlds / {case}", summarize([x for _, x in v]), worst(v)) for case, v in by_case.items()]
    moving = lambda name: "static" not in name  # noqa: E731
    fused_rows = [
        (f"{m} / {k}", summarize_fused([x for _, x in v])) for (m, k), v in sorted(by_family.items()) if moving(k)
    ]
    fused_rows += [(f"all worlds / {c}", summarize_fused([x for _, x in v])) for c, v in by_case.items() if moving(c)]
    if args.json:
        print(
            json.dumps(
                {
                    "ranging": {name: {**row, "worst": bad} for name, row, bad in rows},
                    "fused": dict(fused_rows),
                },
                indent=2,
            )
        )
        return
    print()
    print(
        "| family / case | estimates | unflagged | RMSE of unflagged m | RMSE / sqrt(CRLB) "
        "| bound, ground unknown m | RMSE / that bound | within 2 sigma "
        "| ok but > 0.5 m and 3 sigma | worst world: ok but far off, RMSE m |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, row, bad in rows:
        worst_text = "-" if bad is None else f"{bad[0]}: {100 * bad[1]['ok_far_off']:.1f} %, {bad[1]['rmse']:.3f}"
        print(
            f"| {name} | {row['estimates']} | {100 * row['unflagged']:.0f} % | {row['rmse']:.3f} | "
            f"{row['rmse_over_bound']:.2f} | {_figure(row['ground_bound_m'], 3)} | "
            f"{_figure(row['rmse_over_ground_bound'], 2)} | "
            f"{100 * row['within_2_sigma']:.0f} % | {100 * row['ok_far_off']:.1f} % | {worst_text} |"
        )
    print()
    print("Fused along-road position (the RSU's fusion on the same passes' ranges, coasting points left out):")
    print()
    print("| family / case | points | RMSE m | off by > 1 m | within 2 sigma |")
    print("| --- | --- | --- | --- | --- |")
    for name, row in fused_rows:
        print(
            f"| {name} | {row['points']} | {row['rmse']:.3f} | {100 * row['off_1m']:.1f} % | "
            f"{100 * row['within_2_sigma']:.0f} % |"
        )


def _figure(value: float, digits: int) -> str:
    return "-" if math.isnan(value) else f"{value:.{digits}f}"


def worst(scores: list[tuple[int, dict[str, list]]]) -> tuple[int, dict[str, float]] | None:
    """The world of a family that does worst: most estimates flagged ok and far off, then the
    largest unflagged RMSE (worlds with no unflagged estimate do not count)."""
    rated = [(seed, summarize([s])) for seed, s in scores]
    rated = [(seed, row) for seed, row in rated if row["estimates"] and not math.isnan(row["rmse"])]
    if not rated:
        return None
    return max(rated, key=lambda item: (item[1]["ok_far_off"], item[1]["rmse"]))


if __name__ == "__main__":
    main()
