"""The bumper reader's schedulers on the sim profile's 60 s demo, in process and deterministic:
the paper's rule against the bayes scheduler, per vehicle.

    python -m rfidnav.benchmarks.lane_schedulers [--seed N]

The simulator's world runs each attempt on its 5 ms step (the live system runs them on the
reader's clock over LLRP: ``rfidnav up --profile sim`` prints the same lines for a live run).
"""

from __future__ import annotations

import argparse
import json

from rfidnav.report import RunReport, summarize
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, help="the world's seed (default: the scenario's)")
    args = parser.parse_args()
    reports = compare(args.seed)
    vehicles = sorted(reports["bayes"].bumper)
    print("| scheduler | attempts that read a tag (" + " / ".join(vehicles) + ") | tags read | lane position RMSE m"
          " (median) | within bound |")  # fmt: skip
    print("| --- | --- | --- | --- | --- |")
    for scheduler, report in reports.items():
        success = " / ".join(f"{100 * (report.bumper[v].success or 0):.1f}" for v in vehicles)
        tags = ", ".join(str(report.bumper[v].tags_read) for v in vehicles)
        lane = report.lane_s
        rmse = "-" if lane is None else f"{lane.rmse:.3f} ({lane.median_abs:.3f})"
        within = "-" if report.lane_within_bound is None else f"{100 * report.lane_within_bound:.1f} %"
        print(f"| {scheduler} | {success} % | {tags} | {rmse} | {within} |")


if __name__ == "__main__":
    main()
