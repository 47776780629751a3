"""The bumper reader's schedulers on the sim profile's 60 s demo, in process and deterministic:
the paper's rule against the bayes scheduler, per vehicle.

    python -m rfidnav.benchmarks.lane_schedulers [--seed N]
    python -m rfidnav.benchmarks.lane_schedulers --seeds 11-18 [--speedometer-sigma 0.03]

The simulator's world starts each planned attempt at its planned time, as the live reader does
on its own clock over LLRP (``rfidnav up --profile sim`` prints the same lines for a live run).
``--seeds`` runs a world per seed (each draws the vehicles' speedometer errors, the tags'
deployment errors and the radio's noise anew) and prints the bayes scheduler's figures per seed,
then the worst vehicle and the mean over all of them. ``--speedometer-sigma`` draws the vehicles'
speedometer scale errors with that sigma instead of the scenario's 1 % (the scheduler's prior
stays 2 %, its rows +-6 %): how it fares with speedometers further off than it expects.
"""

from __future__ import annotations

import argparse
import json
from functools import partial

from rfidnav.report import BumperStats, RunReport, summarize
from rfidnav.services.common.config import load_profile
from rfidnav.sim.in_process import run_scenario

SCHEDULERS = ("paper", "bayes")


def compare(seed: int | None = None) -> dict[str, RunReport]:
    """Each scheduler's run of the same world (the scenario's seed unless ``seed``)."""
    profile = load_profile("sim")
    reports = {}
    for scheduler in SCHEDULERS:
        pipeline = run_scenario(profile.with_options("lane_positioning", scheduler=scheduler), seed=seed)
        assert getattr(pipeline.cores["lane_positioning"], "scheduler", None) == scheduler
        reports[scheduler] = summarize((o.topic, json.loads(o.message.model_dump_json())) for o in pipeline.log)
    return reports


def bayes_on(seed: int, speedometer_sigma: float | None = None) -> RunReport:
    profile = load_profile("sim").with_options("lane_positioning", scheduler="bayes")
    pipeline = run_scenario(profile, seed=seed, speedometer_sigma=speedometer_sigma)
    return summarize((o.topic, json.loads(o.message.model_dump_json())) for o in pipeline.log)


def tags_passed_read(bumper: BumperStats) -> str:
    """Of the tags the vehicle passed, those read: ``137/138`` (the simulator names those it
    passed; a tag read ahead of its station at the run's end is no tag passed)."""
    if bumper.tags_passed is None or bumper.tags_passed_read is None:
        return str(bumper.tags_read)
    return f"{bumper.tags_passed_read}/{bumper.tags_passed}"


def seed_list(text: str) -> list[int]:
    """``11-18`` or ``1,4,9``."""
    if "-" in text:
        first, last = (int(part) for part in text.split("-", 1))
        return list(range(first, last + 1))
    return [int(part) for part in text.split(",")]


def across_seeds(seeds: list[int], speedometer_sigma: float | None = None) -> None:
    from concurrent.futures import ProcessPoolExecutor

    from rfidnav.progress import pool_map

    with ProcessPoolExecutor(2) as pool:
        reports = pool_map(pool, partial(bayes_on, speedometer_sigma=speedometer_sigma), seeds, description="worlds")
    print("| seed | attempts that read a tag (per vehicle) | tags passed read | lane position RMSE m | within bound |")
    print("| --- | --- | --- | --- | --- |")
    rates = []
    for seed, report in zip(seeds, reports):
        vehicles = sorted(report.bumper)
        rates += [report.bumper[v].success or 0.0 for v in vehicles]
        success = " / ".join(f"{100 * (report.bumper[v].success or 0):.1f}" for v in vehicles)
        tags = ", ".join(tags_passed_read(report.bumper[v]) for v in vehicles)
        rmse = "-" if report.lane_s is None else f"{report.lane_s.rmse:.3f}"
        within = "-" if report.lane_within_bound is None else f"{100 * report.lane_within_bound:.1f} %"
        print(f"| {seed} | {success} % | {tags} | {rmse} | {within} |")
    print(f"worst vehicle {100 * min(rates):.1f} %, mean {100 * sum(rates) / len(rates):.1f} % of attempts read a tag")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, help="the world's seed (default: the scenario's)")
    parser.add_argument("--seeds", type=seed_list, help="the bayes scheduler on a world per seed: 11-18 or 1,4,9")
    parser.add_argument(
        "--speedometer-sigma", type=float, help="with --seeds: draw the speedometer scale errors with this sigma"
    )
    args = parser.parse_args()
    if args.seeds:
        across_seeds(args.seeds, args.speedometer_sigma)
        return
    reports = compare(args.seed)
    vehicles = sorted(reports["bayes"].bumper)
    print("| scheduler | attempts that read a tag (" + " / ".join(vehicles) + ") | tags passed read"
          " | lane position RMSE m (median) | within bound |")  # fmt: skip
    print("| --- | --- | --- | --- | --- |")
    for scheduler, report in reports.items():
        success = " / ".join(f"{100 * (report.bumper[v].success or 0):.1f}" for v in vehicles)
        tags = ", ".join(tags_passed_read(report.bumper[v]) for v in vehicles)
        lane = report.lane_s
        rmse = "-" if lane is None else f"{lane.rmse:.3f} ({lane.median_abs:.3f})"
        within = "-" if report.lane_within_bound is None else f"{100 * report.lane_within_bound:.1f} %"
        print(f"| {scheduler} | {success} % | {tags} | {rmse} | {within} |")


if __name__ == "__main__":
    main()
