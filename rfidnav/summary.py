"""The end-of-run summary table, computed from the MCAP file the run left behind."""

from __future__ import annotations

import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

from rfidnav.progress import one_file, reading
from rfidnav.report import ErrorStats, RunReport, read_mcap, summarize
from rfidnav.schemas.topics import TOPICS


def _stats_row(table: Table, label: str, stats: ErrorStats | None) -> None:
    if stats is None:
        table.add_row(label, "0", "-", "-", "-", "-")
    else:
        table.add_row(
            label,
            str(stats.count),
            f"{stats.rmse:.3f}",
            f"{stats.median_abs:.3f}",
            f"{stats.p95_abs:.3f}",
            f"{stats.max_abs:.3f}",
        )


# Counted by the services but not errors: what a newcomer should not read as something wrong
BENIGN = {
    "superseded_velocity": "a speed report that arrived after a newer one (tag memory and V2X race): the newer is used",
}
# What an estimate's quality flags mean, one line each
FLAGS = (
    ("ok", "unambiguous, with a sigma that covers its error: use it"),
    ("ambiguous", "the reads fit more than one range (a phase lobe, the antenna's other side, another lane): "
     "shown, with a sigma as wide as they are apart, not to be used as a position"),
    ("warming_up", "fewer than 3 channels seen yet: the range is not yet pinned down"),
    ("no_velocity", "ranged from the phases alone, without the vehicle's injected speed"),
)  # fmt: skip


def render(report: RunReport, console: Console) -> None:
    traffic = Table(title="messages per topic")
    traffic.add_column("topic")
    traffic.add_column("messages", justify="right")
    for t in TOPICS:
        if t.logged:
            traffic.add_row(t.name, str(report.messages.get(t.name, 0)))
    console.print(traffic)

    problems = Table(title="rejected / dropped per service")
    problems.add_column("service")
    problems.add_column("rejected (by reason)")
    problems.add_column("dropped", justify="right")
    problems.add_column("benign (not errors)")
    benign_seen: set[str] = set()
    for who in sorted(set(report.rejected) | set(report.dropped)):
        counts = report.rejected.get(who, {})
        reasons = ", ".join(f"{k}={v}" for k, v in sorted(counts.items()) if k not in BENIGN) or "0"
        benign = ", ".join(f"{k}={v}" for k, v in sorted(counts.items()) if k in BENIGN)
        benign_seen |= {k for k in counts if k in BENIGN}
        problems.add_row(who, reasons, str(report.dropped.get(who, 0)), benign or "-")
    if report.rejected or report.dropped:
        console.print(problems)
        for reason in sorted(benign_seen):
            console.print(f"  {reason}: {BENIGN[reason]}")
    else:
        console.print("no service health in this recording: rejections and drops unknown")

    if not report.ranging and report.fused_s is None and report.lane_s is None:
        console.print("no simulator ground truth in this recording (a field run): no accuracy table")
        _bumper_lines(report, console)  # (from the gateways' own attempt reports: a field run has them)
        return
    accuracy = Table(title="accuracy against simulator ground truth (metres)")
    for col in ("estimate", "n", "RMSE", "median |e|", "p95 |e|", "max |e|"):
        accuracy.add_column(col, justify="left" if col == "estimate" else "right")
    for label, stats in report.ranging.items():
        _stats_row(accuracy, f"range ({label})", stats)
    _stats_row(accuracy, "fused track along-road s", report.fused_s)
    _stats_row(accuracy, "lane positioning along-road s", report.lane_s)
    console.print(accuracy)
    console.print("quality flags of the range estimates:")
    for flag, meaning in FLAGS:
        console.print(f"  {flag}: {meaning}")

    console.print(
        f"lane-correct rate: lane positioning {_pct(report.lane_correct)}, "
        f"fused tracks {_pct(report.fused_lane_correct)}; "
        f"lane positions within their error bound {_pct(report.lane_within_bound)}; "
        f"scenario finished: {'yes' if report.sim_finished else 'no'}"
    )
    _bumper_lines(report, console)


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _bumper_lines(report: RunReport, console: Console) -> None:
    """One line per bumper reader: its attempts, and the tags it read (of those passed, when a
    simulator says which it passed)."""
    for vehicle, bumper in sorted(report.bumper.items()):
        if bumper.tags_passed is not None and bumper.tags_passed_read is not None:
            ahead = bumper.tags_read - bumper.tags_passed_read
            tags = f"{bumper.tags_passed_read} of {bumper.tags_passed} tags passed read" + (
                f" (+{ahead} read ahead of their station)" if ahead else ""
            )
        else:
            tags = f"{bumper.tags_read} tags read" + (
                f" of {bumper.tags_passed} passed" if bumper.tags_passed is not None else ""
            )
        console.print(
            f"bumper reader {vehicle}: {bumper.attempts} attempts, {_pct(bumper.success)} read a tag "
            f"(planned {_pct(bumper.planned_success)}); {tags}"
        )


def print_summary(path: str | Path, *more: str | Path) -> RunReport:
    """The summary of one recording, or of several files of one run read as one (a run whose
    recorder was restarted or rotated writes more than one)."""
    paths = (path, *more)
    with reading("reading the recording", *paths) as report_progress:
        report = summarize(record for i, p in enumerate(paths) for record in read_mcap(p, one_file(report_progress, i)))
    render(report, Console(width=None if sys.stdout.isatty() else 140))
    return report
