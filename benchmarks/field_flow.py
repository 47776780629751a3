"""The README's offline flow on recordings from a second physical model (``sim.field_model``,
written apart from the simulator the estimators were tuned on): per drawn installation, one
static calibration recording (``rfidnav calibrate --site``, at 10 m unless ``--calibrate-at``),
then ``rfidnav range`` on static recordings at 2-40 m (no velocity file), on passes at 5, 15
and 30 m/s with their VEL.csv, and on a 30 m/s pass without one (phase only). Every step runs
the CLI's own entry point on CSV files in a scratch directory, as a user types it (``rfidnav
range`` in hindsight, its default, or with ``--causal`` every estimate as the live service
gives it). With ``--ray-pattern`` the calibration weighs the ground-reflected ray by the site
antenna's vertical pattern (``rfidnav calibrate --ray-pattern``), as this model's rays are.

The installations are drawn from families (antenna 1-3 m high and 3.5-7 m beside the near lane,
facing oncoming traffic; the tag 0.9-1.5 m high, as the site says; a Fresnel ground of
permittivity 3-15 with conductivity and roughness, seen through a tilted linear tag; RSSI at 1 m
-4 to -12 dBm; offset slope 0.5-3e-7 rad/Hz of either sign; 40-150 reads/s; dwell 0.2-0.4 s);
world 0 of every run is the one the ranging issue describes (the demo site's antenna, a link
8 dB stronger than the simulator's, a slope of 2e-7 rad/Hz). Seeds below 1000 are for looking
into failures; the README reports seeds 1000 and up.

    python -m rfidnav.benchmarks.field_flow [--worlds 6] [--seed-base 1000] [--calibrate-at 10] [--causal]
        [--ray-pattern]
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import math
import os
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rfidnav.cli import main as rfidnav
from rfidnav.progress import pool_map
from rfidnav.sim.field_model import (
    FieldGeometry,
    FieldLink,
    FieldReader,
    Pass,
    pass_reads,
    static_reads,
    velocity_rows,
    write_reads,
    write_velocity,
)

STATIC_DISTANCES_M = (2.0, 3.0, 5.0, 8.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0)
SPEEDS_MPS = (5.0, 15.0, 30.0)
STATIC_DURATION_S = 8.0
CALIBRATION_DURATION_S = 10.0
SETTLE_S = 2.0
ANTENNA_S_M = 500.0
NEAR_LANE_M = -1.83
EPC = "e28011700000020a0b0c0d01"

SITE_TEMPLATE = """site_id = "field"
vehicle_tag_height_m = {tag_height}

[[roads]]
road_id = 101
name = "field"
length_m = 2500.0
heading_deg = 90.0
origin = {{ latitude_deg = 30.6280, longitude_deg = -96.3344, altitude_m = 100.0 }}
lanes = [
  {{ index = 0, center_offset_m = -1.83, width_m = 3.66, direction = 1, direction_code = 2 }},
  {{ index = 1, center_offset_m = 1.83, width_m = 3.66, direction = 1, direction_code = 2 }},
]

[[rsus]]
rsu_id = "rsu1"
road_id = 101
antennas = [
  {{ antenna_id = 1, s_m = {s}, lateral_m = {lateral}, height_m = {height}, yaw_deg = 180.0, beamwidth_deg = 63.0 }},
]
"""


@dataclass(frozen=True)
class Installation:
    seed: int
    geometry: FieldGeometry
    link: FieldLink

    def describe(self) -> str:
        g, k = self.geometry, self.link
        return (
            f"world {self.seed}: h {g.antenna_xyz[2]:.1f} m, {g.antenna_xyz[1]:.1f} m lateral, "
            f"tag {g.tag_height_m:.2f} m, "
            f"eps {k.ground_permittivity:.0f}, rough {k.ground_roughness_m * 100:.1f} cm, "
            f"tilt {k.tag_tilt_deg:.0f} deg, "
            f"P1 {k.rssi_at_1m_dbm:.0f} dBm, m {k.offset_slope_rad_per_hz:.1e}, {k.read_rate_hz:.0f} reads/s, "
            f"dwell {k.dwell_s:.2f} s"
        )


def draw_installation(seed: int, index: int) -> Installation:
    if index == 0:  # the ranging issue's description
        geometry = FieldGeometry((0.0, -5.5, 1.2), 180.0, 1.2)
        return Installation(seed, geometry, FieldLink(rssi_at_1m_dbm=-8.0, offset_slope_rad_per_hz=2e-7))
    rng = np.random.default_rng(seed)
    geometry = FieldGeometry(
        (0.0, NEAR_LANE_M - rng.uniform(3.5, 7.0), rng.uniform(1.0, 3.0)), 180.0, rng.uniform(0.9, 1.5)
    )
    link = FieldLink(
        ground_permittivity=rng.uniform(3.0, 15.0),
        ground_conductivity_s_per_m=rng.uniform(0.001, 0.03),
        ground_roughness_m=rng.uniform(0.0, 0.03),
        tag_tilt_deg=rng.uniform(0.0, 60.0),
        rssi_at_1m_dbm=rng.uniform(-12.0, -4.0),
        offset_slope_rad_per_hz=float(rng.choice([-1, 1]) * rng.uniform(0.5e-7, 3e-7)),
        channel_offset_sigma_rad=rng.uniform(0.0, 0.06),
        read_rate_hz=rng.uniform(40.0, 150.0),
        dwell_s=float(rng.choice([0.2, 0.25, 0.3, 0.4])),
    )
    return Installation(seed, geometry, link)


def _run(*argv: str) -> None:
    errors = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(errors):
        code = rfidnav(list(argv))
    if code:
        raise RuntimeError(f"rfidnav {' '.join(argv)} exited {code}: {errors.getvalue().strip()}")


def _estimates(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def score_rows(rows: list[dict], truth, start_s: float, settle_s: float, max_range_m: float) -> dict[str, list]:
    """Per estimate after the settle (and within ``max_range_m`` of truth): its error, sigma and
    whether it was flagged ok; fused along-road errors where fusion gave a position."""
    out: dict[str, list] = {"err": [], "sigma": [], "ok": [], "s_err": [], "s_sigma": []}
    for row in rows:
        t = float(row["time_s"])
        if t < start_s + settle_s:
            continue
        true_range, true_s = truth(t)
        if true_range > max_range_m:
            continue
        out["err"].append(float(row["range_m"]) - true_range)
        out["sigma"].append(float(row["sigma_m"]))
        out["ok"].append("ok" in row["quality"].split("|"))
        if row["s_m"]:
            out["s_err"].append(float(row["s_m"]) - true_s)
            out["s_sigma"].append(float(row["s_sigma_m"]))
    return out


def run_installation(
    index: int,
    seed: int,
    calibrate_at: tuple[float, ...],
    only: tuple[str, ...] | None = None,
    static_doppler_hz: float = 0.0,
    causal: bool = False,
    ray_pattern: bool = False,
) -> tuple[str, dict[str, dict]]:
    """Every case of one installation (or the cases named in ``only``: the recordings are drawn
    all the same, so each case sees the reads it sees in a full run). ``static_doppler_hz`` > 0:
    the static tags' recordings carry a reader's Doppler column, noise of that sigma (from their
    own generator, so every other read is as without it)."""
    world = draw_installation(seed, index)
    rng = np.random.default_rng(seed + 7919)
    reader = FieldReader(world.link, world.geometry, rng)
    antenna = np.asarray(world.geometry.antenna_xyz)
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as scratch:
        d = Path(scratch)
        site = d / "site.toml"
        site.write_text(
            SITE_TEMPLATE.format(
                tag_height=world.geometry.tag_height_m, s=ANTENNA_S_M, lateral=antenna[1], height=antenna[2]
            )
        )
        cal_files = []
        for i, distance in enumerate(calibrate_at):
            path = d / f"cal{i}.csv"
            write_reads(path, static_reads(reader, EPC, distance, 0.0, CALIBRATION_DURATION_S))
            cal_files.append(str(path))
        distances = [f"{x:g}" for x in calibrate_at]
        site_args = ["--site", str(site)] + (["--ray-pattern"] if ray_pattern else [])
        _run("calibrate", *cal_files, "--distance", *distances, *site_args, "--out", str(d / "cal.json"))
        common = ("--site", str(site), "--calibration", str(d / "cal.json")) + (("--causal",) if causal else ())
        for distance in STATIC_DISTANCES_M:
            reads = d / "static.csv"
            rows = static_reads(reader, EPC, distance, 100.0, STATIC_DURATION_S)
            doppler = None
            if static_doppler_hz:
                doppler = (np.random.default_rng(seed + int(distance * 100)), static_doppler_hz)
            write_reads(reads, rows, doppler)
            name = f"static {distance:g} m"
            if only is not None and name not in only:
                continue
            if not rows:  # out of the link's reach: no estimate to score
                results[name] = score_rows([], None, 0.0, 0.0, 0.0)
                continue
            _run("range", str(reads), *common, "--out", str(d / "out.csv"))
            results[name] = score_rows(
                _estimates(d / "out.csv"), lambda t, r=distance: (r, math.nan), 100.0, SETTLE_S, 1e9
            )
        for speed, inject in [(v, True) for v in SPEEDS_MPS] + [(30.0, False)]:
            drive = Pass(speed, NEAR_LANE_M, -45.0)
            rows, duration = pass_reads(reader, EPC, drive, 100.0, 45.0)
            reads, vel = d / "pass.csv", d / "vel.csv"
            write_reads(reads, rows)
            argv = ["range", str(reads), *common, "--out", str(d / "out.csv")]
            if inject:
                write_velocity(vel, velocity_rows(EPC, drive, 100.0, duration, rng))
                argv += ["--velocity", str(vel)]
            name = f"moving {speed:g} m/s" if inject else f"phase only {speed:g} m/s"
            if only is not None and name not in only:
                continue
            if not rows:
                results[name] = score_rows([], None, 0.0, 0.0, 0.0)
                continue
            _run(*argv)

            def truth(t: float, drive: Pass = drive) -> tuple[float, float]:
                x = float(drive.x(np.array([t - 100.0]))[0])
                tag = np.array([x, drive.lateral_m, world.geometry.tag_height_m])
                return float(np.linalg.norm(tag - antenna)), ANTENNA_S_M + x

            results[name] = score_rows(_estimates(d / "out.csv"), truth, 100.0, 0.0, 40.0)
    return world.describe(), results


def summarize(parts: list[dict]) -> dict[str, float]:
    err = np.concatenate([np.asarray(p["err"], dtype=float) for p in parts]) if parts else np.zeros(0)
    sigma = np.concatenate([np.asarray(p["sigma"], dtype=float) for p in parts]) if parts else np.zeros(0)
    ok = np.concatenate([np.asarray(p["ok"], dtype=bool) for p in parts]) if parts else np.zeros(0, bool)
    s_err = np.concatenate([np.asarray(p["s_err"], dtype=float) for p in parts]) if parts else np.zeros(0)
    s_sigma = np.concatenate([np.asarray(p["s_sigma"], dtype=float) for p in parts]) if parts else np.zeros(0)
    e, s = err[ok], sigma[ok]
    nan = float("nan")
    return {
        "estimates": float(err.size),
        "unflagged": float(ok.mean()) if ok.size else nan,
        "rmse_ok": float(np.sqrt(np.mean(e**2))) if e.size else nan,
        "rmse_all": float(np.sqrt(np.mean(err**2))) if err.size else nan,
        "within_2sigma": float(np.mean(np.abs(e) <= 2 * s)) if e.size else nan,
        "ok_far_off": float(np.mean((np.abs(e) > 0.5) & (np.abs(e) > 3 * s))) if e.size else nan,
        "fused_rmse": float(np.sqrt(np.mean(s_err**2))) if s_err.size else nan,
        "fused_over_1m": float(np.mean(np.abs(s_err) > 1.0)) if s_err.size else nan,
        "fused_within_2sigma": float(np.mean(np.abs(s_err) <= 2 * s_sigma)) if s_err.size else nan,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--worlds", type=int, default=6)
    parser.add_argument("--seed-base", type=int, default=1000, help="first seed of the report set")
    parser.add_argument("--calibrate-at", default="10", help="distances of the static calibration recordings, m")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--per-world", action="store_true", help="also each world's RMSE of unflagged estimates")
    parser.add_argument(
        "--static-doppler-hz",
        type=float,
        default=0.0,
        help="the static recordings carry a reader's Doppler column of this noise (the model writes none)",
    )
    parser.add_argument(
        "--causal", action="store_true", help="`rfidnav range --causal`: every estimate as the live service gives it"
    )
    parser.add_argument(
        "--ray-pattern", action="store_true", help="`rfidnav calibrate --ray-pattern`: both rays through the beam"
    )
    args = parser.parse_args()
    calibrate_at = tuple(float(x) for x in args.calibrate_at.split(","))
    indices = list(range(args.worlds))
    seeds = [args.seed_base + i for i in indices]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        runs = pool_map(
            pool,
            run_installation,
            indices,
            seeds,
            [calibrate_at] * len(indices),
            [None] * len(indices),
            [args.static_doppler_hz] * len(indices),
            [args.causal] * len(indices),
            [args.ray_pattern] * len(indices),
            description="worlds",
        )
    for description, _ in runs:
        print(" ", description)
    cases = list(runs[0][1])
    print()
    print(
        "| case | estimates | unflagged | RMSE of unflagged m | RMSE of all m | within 2 sigma "
        "| ok but > 0.5 m and 3 sigma | fused s RMSE m | fused s > 1 m off | fused s within 2 sigma "
        "| worst world: RMSE of unflagged m |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for case in cases:
        parts = [results[case] for _, results in runs]
        row = summarize(parts)
        per_world = [(summarize([p])["rmse_ok"], seed) for p, seed in zip(parts, seeds)]
        finite = [(r, s) for r, s in per_world if math.isfinite(r)]
        worst = max(finite) if finite else (math.nan, "-")
        print(
            f"| {case} | {row['estimates']:.0f} | {row['unflagged']:.0%} | {row['rmse_ok']:.3f} "
            f"| {row['rmse_all']:.3f} "
            f"| {row['within_2sigma']:.0%} | {row['ok_far_off']:.1%} | {row['fused_rmse']:.3f} "
            f"| {row['fused_over_1m']:.1%} | {row['fused_within_2sigma']:.0%} | {worst[1]}: {worst[0]:.3f} |"
        )
    if args.per_world:
        print()
        print("| case | " + " | ".join(str(s) for s in seeds) + " |")
        print("| --- |" + " --- |" * len(seeds))
        for case in cases:
            cells = []
            for _, results in runs:
                row = summarize([results[case]])
                far = f", {row['ok_far_off']:.0%} ok far off" if row["ok_far_off"] > 0 else ""
                cells.append(f"{row['rmse_ok']:.2f} ({row['unflagged']:.0%}{far})")
            print(f"| {case} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
