"""Fusion along a corridor of two RSUs drawn from the world families, reported on held-out seeds.

    python -m rfidnav.benchmarks.fusion_worlds [--corridors 24] [--seed-base 1000] [--layout pole] [--ray-pattern]
        [--json]

Each corridor puts two roadside units 40-100 m apart on the demo road, each antenna drawn as one
world of ``benchmarks.ranging_worlds`` draws it (mounting, height, offset, tilt), with one link,
ground, hardware and tag height for the corridor (the first world's). Each antenna is
calibrated from its own static recordings, as a deployment would; then a vehicle drives
through both at 5 and 30 m/s with injected speed and at 30 m/s without it. Each RSU ranges
its own reads (as its host would) and one fusion core takes both RSUs' ranges and the vehicle's
speed, as the sim profile's fusion does, so a track is handed over from one RSU to the next.

Printed per case: the fused along-road error of every track point that a range updated (RMSE,
share off by more than 1 m, share within 2 published sigma), the same for the handover (the
first such point at the second RSU, where the track arrives on the motion model and the
speed reports alone), and how many passes kept one track from the first RSU through the second.

``--fusion per-rsu`` gives each RSU its own fusion core instead, as one service set per RSU
runs (`rsu_service_sets`, or one host per RSU): the second RSU's track starts from the first's
latest track (the handover; both take the vehicle's speed), and ``per-rsu-no-handover`` shows what
the second RSU does when it starts from its own first range alone.

``--ray-pattern`` calibrates each antenna through its beam (``rfidnav calibrate --ray-pattern``).

``--layout pole`` puts both antennas on one RSU at the same place along the road instead (one
ranging core, two antennas, two calibrations): a track then fuses two antennas' estimates of
one pass at once, each its own estimator's output (no handover).
"""

from __future__ import annotations

import argparse
import json
import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from rfidnav.benchmarks.ranging_worlds import (
    OPTIONS,
    World,
    calibrate_world,
    draw_world,
    init_worker,
    score_fused,
    summarize_fused,
)
from rfidnav.progress import pool_map
from rfidnav.schemas.messages import FusedTrack, RangeEstimate
from rfidnav.schemas.site import Antenna, Site
from rfidnav.services.common.config import load_profile
from rfidnav.services.fusion.core import FusionCore
from rfidnav.services.ranging.calibration import AntennaCalibration
from rfidnav.services.ranging.core import RangingCore
from rfidnav.sim.ranging_scenarios import Recording, as_outputs, moving_recording

SECOND_WORLD_SEED_OFFSET = 7919  # the second RSU's antenna is drawn from another seed's world
SPACING_M = (40.0, 100.0)
CASES = ((5.0, True, "5 m/s"), (30.0, True, "30 m/s"), (30.0, False, "phase only 30 m/s"))


@dataclass(frozen=True)
class Corridor:
    seed: int
    site: Site  # both RSUs (or, on one pole, one RSU with both antennas)
    worlds: tuple[World, World]  # each antenna as a one-antenna world, for its calibration
    spacing_m: float  # 0: both antennas on one RSU's pole

    @property
    def antennas(self) -> tuple[tuple[str, int], ...]:
        """(RSU, antenna id) of each antenna, in the order of ``worlds``."""
        return tuple((rsu.rsu_id, a.antenna_id) for rsu in self.site.rsus for a in rsu.antennas)

    def describe(self) -> str:
        first, second = self.worlds
        where = "on one pole" if self.spacing_m == 0 else f"{self.spacing_m:.0f} m on"
        return f"{first.mounting} + {second.mounting} {where}; {first.describe()}"


def _two_antennas(base: Site, seed: int, update: dict[str, Any]) -> tuple[World, World, Antenna]:
    """The first world, and a second antenna drawn from another seed's world (moved by
    ``update``) as its own one-antenna world for its calibration: with the first world's link,
    ground and tag, as one reader model and one vehicle would have."""
    first = draw_world(base, seed)
    drawn = draw_world(base, seed + SECOND_WORLD_SEED_OFFSET)
    rsu1 = first.site.rsus[0]
    antenna2 = drawn.site.rsus[0].antennas[0].model_copy(update=update)
    second = World(
        drawn.seed,
        drawn.mounting,
        first.site.model_copy(update={"rsus": [rsu1.model_copy(update={"antennas": [antenna2]})]}),
        first.tag_height_m,
        first.rf,
    )
    return first, second, antenna2


def draw_corridor(base: Site, seed: int) -> Corridor:
    spacing = float(np.random.default_rng(seed).uniform(*SPACING_M))
    s_m = draw_world(base, seed).site.rsus[0].antennas[0].s_m
    first, second, antenna2 = _two_antennas(base, seed, {"s_m": s_m + spacing})
    rsu1 = first.site.rsus[0]
    rsu2 = base.rsus[1].model_copy(update={"antennas": [antenna2], "road_id": rsu1.road_id})
    site = first.site.model_copy(update={"rsus": [rsu1, rsu2]})
    return Corridor(seed, site, (first, second), spacing)


def draw_pole(base: Site, seed: int) -> Corridor:
    """One RSU with two antennas at the same place along the road, each drawn as a world draws it
    (mounting, height, offset, tilt: e.g. one facing oncoming and one departing traffic, or a
    pole antenna and a gantry one), sharing the first world's link, ground and tag."""
    antenna1 = draw_world(base, seed).site.rsus[0].antennas[0]
    first, second, antenna2 = _two_antennas(base, seed, {"s_m": antenna1.s_m, "antenna_id": antenna1.antenna_id + 1})
    rsu1 = first.site.rsus[0]
    site = first.site.model_copy(update={"rsus": [rsu1.model_copy(update={"antennas": [antenna1, antenna2]})]})
    return Corridor(seed, site, (first, second), 0.0)


def corridor_pass(corridor: Corridor, base: Site, speed_mps: float, seed: int, inject: bool) -> Recording:
    first = corridor.worlds[0]
    return moving_recording(
        base,
        speed_mps,
        seed,
        inject_velocity=inject,
        rf=first.rf,
        mounting="across",  # (any mounting but facing oncoming: the tag is read from behind too)
        past_m=1.6 * (corridor.spacing_m + 30.0),  # (at least 30 m past the second RSU, whatever the speed does)
        site=corridor.site,
        tag_height_m=first.tag_height_m,
        max_duration_s=120.0,  # a slow pass whose speed dips takes up to ~60 s to clear the second RSU
    )


FUSION_MODES = ("site", "per-rsu", "per-rsu-no-handover")


def fuse_corridor(
    recording: Recording,
    calibrations: dict[tuple[str, int], AntennaCalibration],
    use_velocity: bool,
    fusion_mode: str = "site",
) -> list[FusedTrack]:
    """Each RSU's ranging core on its own reads; one fusion core on all of their ranges
    (``fusion_mode`` "site"), or one per RSU, each publishing under its RSU and (unless
    "per-rsu-no-handover") taking the other's tracks. ``calibrations``: per (RSU, antenna id)."""
    rangers = {
        rsu.rsu_id: RangingCore(
            site=recording.site,
            use_velocity=use_velocity,
            calibration={str(a.antenna_id): calibrations[(rsu.rsu_id, a.antenna_id)] for a in rsu.antennas},
        )
        for rsu in recording.site.rsus
    }
    if fusion_mode == "site":
        site_wide = FusionCore(site=recording.site)
        fusions = {rsu.rsu_id: site_wide for rsu in recording.site.rsus}
    else:
        fusions = {rsu.rsu_id: FusionCore(site=recording.site, publisher_rsu=rsu.rsu_id) for rsu in recording.site.rsus}
    tracks: list[FusedTrack] = []

    def fuse(rsu_id: str, topic: str, message: Any) -> None:
        for o in fusions[rsu_id].handle(topic, {}, message):
            if isinstance(o.message, FusedTrack):
                tracks.append(o.message)
                if fusion_mode == "per-rsu":  # (as the bus delivers it to the neighbours' fusion)
                    for other, core in fusions.items():
                        if other != rsu_id:
                            core.handle("track", {"rsu": rsu_id, "epc": o.message.epc}, o.message)

    for output in as_outputs(recording):
        fields = {k: str(v) for k, v in output.fields.items()}
        if output.topic == "velocity":
            if use_velocity:
                for rsu_id in {id(f): rsu_id for rsu_id, f in fusions.items()}.values():
                    fuse(rsu_id, "velocity", output.message)
            rsus = list(rangers)
        else:
            rsus = [fields["rsu"]]
        for rsu_id in rsus:
            for produced in rangers[rsu_id].handle(output.topic, fields, output.message):
                if isinstance(produced.message, RangeEstimate):
                    fuse(rsu_id, "range", produced.message)
    return tracks


def score_tracks(recording: Recording, tracks: list[FusedTrack]) -> dict[str, list]:
    """Every track point a range updated: its along-road error and published sigma (as the
    worlds benchmark scores them); the first such point past the midpoint between the RSUs (the
    handover: the track arrives at the second RSU on the motion model and the speed reports
    alone); and whether one track went through."""
    fused = score_fused(recording, tracks)
    points = [t for t in tracks if not t.coasting]  # (the points score_fused scored, in order)
    handover: int | None = None
    if len(recording.site.rsus) > 1:
        s1, s2 = (rsu.antennas[0].s_m for rsu in recording.site.rsus)
        handover = next((i for i, t in enumerate(points) if t.s_m > (s1 + s2) / 2), None)
    picked = [] if handover is None else [handover]
    one_rsu = len(recording.site.rsus) == 1
    return {
        "err": fused["fused_err"],
        "sigma": fused["fused_sigma"],
        "handover_err": [fused["fused_err"][i] for i in picked],
        "handover_sigma": [fused["fused_sigma"][i] for i in picked],
        "one_track_through": [len({t.track_id for t in points}) == 1 and (one_rsu or handover is not None)],
    }


def run_corridor(corridor: Corridor, base: Site, fusion_mode: str = "site") -> dict[str, dict[str, list]]:
    calibrations = {antenna: calibrate_world(world, base) for antenna, world in zip(corridor.antennas, corridor.worlds)}
    cases = {}
    for speed, inject, name in CASES:
        recording = corridor_pass(corridor, base, speed, corridor.seed * 100 + 60 + int(speed) + inject, inject)
        cases[name] = score_tracks(recording, fuse_corridor(recording, calibrations, inject, fusion_mode))
    return cases


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--corridors", type=int, default=24)
    parser.add_argument("--seed-base", type=int, default=1000, help="first seed of the report set")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="corridors run in parallel")
    parser.add_argument(
        "--layout",
        choices=("corridor", "pole"),
        default="corridor",
        help="two RSUs 40-100 m apart, or one RSU with both antennas on one pole",
    )
    parser.add_argument(
        "--fusion",
        choices=FUSION_MODES,
        default="site",
        help="one fusion core for the corridor, or one per RSU (with or without the handover)",
    )
    parser.add_argument("--ray-pattern", action="store_true", help="calibrate each antenna through its beam")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    OPTIONS["ray_pattern"] = args.ray_pattern
    base = load_profile("sim").site
    draw = draw_corridor if args.layout == "corridor" else draw_pole
    corridors = [draw(base, args.seed_base + i) for i in range(args.corridors)]
    for corridor in corridors:
        print(f"corridor {corridor.seed}: {corridor.describe()}", flush=True)
    with ProcessPoolExecutor(max_workers=max(args.jobs, 1), initializer=init_worker, initargs=({}, OPTIONS)) as pool:
        results = pool_map(
            pool,
            run_corridor,
            corridors,
            [base] * len(corridors),
            [args.fusion] * len(corridors),
            description="corridors",
        )
    rows: dict[str, dict[str, Any]] = {}
    for _, _, name in CASES:
        scores = [r[name] for r in results]
        rated = [(c.seed, summarize_fused([s], "")["rmse"]) for c, s in zip(corridors, scores)]
        rated = [(seed, rmse) for seed, rmse in rated if not math.isnan(rmse)]
        rows[name] = {
            "worst": max(rated, key=lambda item: item[1]) if rated else None,
            "updated": summarize_fused(scores, ""),
            "handover": summarize_fused(scores, "handover_"),
            "passes_with_one_track_through": sum(1 for s in scores if s["one_track_through"] == [True]),
            "passes": len(scores),
        }
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print()
    if args.layout == "pole":
        print("| case | points | RMSE m | off by > 1 m | within 2 sigma | passes with one track | worst pole: RMSE m |")
        print("| --- | --- | --- | --- | --- | --- | --- |")
    else:
        print(
            "| case | points | RMSE m | off by > 1 m | within 2 sigma | handovers | handover RMSE m "
            "| handover within 2 sigma | passes with one track through both RSUs | worst corridor: RMSE m |"
        )
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, row in rows.items():
        u, h = row["updated"], row["handover"]
        worst = "-" if row["worst"] is None else f"{row['worst'][0]}: {row['worst'][1]:.3f}"
        if args.layout == "pole":
            print(
                f"| {name} | {u['points']} | {u['rmse']:.3f} | {100 * u['off_1m']:.1f} % | "
                f"{100 * u['within_2_sigma']:.0f} % | {row['passes_with_one_track_through']} / {row['passes']} "
                f"| {worst} |"
            )
            continue
        print(
            f"| {name} | {u['points']} | {u['rmse']:.3f} | {100 * u['off_1m']:.1f} % | "
            f"{100 * u['within_2_sigma']:.0f} % | {h['points']} | {h['rmse']:.3f} | "
            f"{100 * h['within_2_sigma']:.0f} % | {row['passes_with_one_track_through']} / {row['passes']} | "
            f"{worst} |"
        )


if __name__ == "__main__":
    main()
