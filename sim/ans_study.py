"""The RFID-ANS simulation study (supplement section 5), reproduced, and a better scheduler.

Setup as the supplement states it: 1000 tags on a line, spacing 18 ft and 36 ft alternating every
50 tags (~5 miles), deployment error uniform in (-E, E) with E a fraction of L_read, a vehicle
starting uniformly in (0, 18) ft whose speed changes every 1 ms by an acceleration uniform in
(-20, 20) mph/s, speed limits 50-100 mph, delta = 1 %, h = 1.23 ft, alpha = 141.3 deg,
theta = 6.7 deg (W_read = 7 ft, L_read = 8 ft), D' = 0.9 L_success, 100 runs per point.

Assumptions where the supplement is silent (its main paper is not available):
- Speed starts at the limit and is reflected there (v = limit - |random walk|); odometry is exact.
- An attempt started with the tag at x (ahead of the antenna foot point) succeeds iff the tag stays
  in the read area for the attempt, i.e. x in [rear + L'_min, front]: L_success = L_read - L'_min.
- The paper's rule, read from what the supplement states: after a read the vehicle places itself
  with eq. (18) (|error| <= L_success / 2); for the next tag of the map the first attempt covers
  the rear of +-(L_success / 2 + E), E the deployment-error bound, and retries follow D' apart
  until the tag is read or the window has passed; before its first read the window is the start
  uncertainty, +-9 ft. ``two-attempt`` is the earlier reading (first attempt with the expected
  tag at the read area's front edge, one retry), kept for comparison.
- Ours ("interval"): the vehicle keeps the set of positions consistent with everything it knows
  (eq. (18)'s strip, the tag survey error E, and the attempts that failed), places each attempt so
  the attempts cover that set with as few as possible, and reports the set's centre.
- Ours ("bayes"): a grid posterior over the position error, ``PositionPosterior``, shared with
  the live lane-positioning service.
- Beyond the supplement: the bumper reader wanders across its lane (lane keeping, 1 ft sigma)
  past a second lane of tags 12 ft away; a tag is read only when it is within W_read / 2 of the
  reader sideways, so reads can miss for a reason no scheduler models, and each read's lane is
  checked against the vehicle's. Optionally (``lane_changes_per_mile``) vehicles change lanes,
  see ``_LaneTraffic``.
Position error is the estimate's error at each successful read.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from rfidnav.schemas.site import FEET, read_area_edges
from rfidnav.services.lane_positioning.design import MPH
from rfidnav.services.lane_positioning.schedule import PositionPosterior, paper_offsets, two_attempt_offsets

MS = 0.001
SETTLE_READS = 30
WIDE_POSTERIOR_FT = 0.25  # the posterior's 1-sigma above which its first attempt probes deeper


@dataclass(frozen=True)
class StudyConfig:
    tags: int = 1000
    spacings_ft: tuple[float, float] = (18.0, 36.0)
    switch_every: int = 50
    runs: int = 100
    height_ft: float = 1.23
    read_angle_deg: float = 141.3
    pitch_deg: float = 6.7
    data_bits: int = 64
    tag_rate_bps: float = 256_000.0
    loss_ratio: float = 0.01
    accel_mph_s: float = 20.0
    attempt_spacing_fraction: float = 0.9  # D' = 0.9 L_success
    lane_width_ft: float = 12.0  # a second lane of tags beside the vehicle's, at the same spacing
    lateral_sigma_ft: float = 1.0  # lane-keeping wander of the bumper reader about the lane centre
    lane_changes_per_mile: float = 0.0  # the supplement's study is single-lane; `--lane-changes-per-mile`
    lane_change_s: float = 3.0  # from one lane centre to the next

    def _edges(self) -> tuple[float, float, float]:
        return read_area_edges(self.height_ft, math.radians(self.read_angle_deg), math.radians(self.pitch_deg))

    def read_width_ft(self) -> float:
        return float(self._edges()[2])

    def read_area_ft(self) -> tuple[float, float]:
        rear, front, _ = self._edges()
        return float(rear), float(front)

    @property
    def attempt_time_s(self) -> float:
        return self.data_bits / self.tag_rate_bps / self.loss_ratio


@dataclass
class PointResult:
    scheduler: str
    speed_limit_mph: float
    error_fraction: float
    tags_read: float
    attempts_successful: float
    position_error_max_ft: float
    position_error_p95_ft: float
    position_error_mean_ft: float
    attempts_per_tag: float
    steady_error_max_ft: float  # after each run's first SETTLE_READS reads (locating the vehicle)
    steady_error_p95_ft: float
    lane_correct: float  # share of successful reads whose tag is in the lane the vehicle is in
    lane_estimate_correct: float  # share of tag passages with the vehicle's lane estimate right
    lane_estimate_correct_steered: float  # the same, switching lanes mid-manoeuvre as the vehicle steers
    lane_changes: float  # per run, on average


def speed_on_grid(
    cfg: StudyConfig, limit_mph: float, length_ft: float, rng: np.random.Generator, grid_ft: float = 1.0
) -> np.ndarray:
    """Speed (ft/s) at every grid_ft of road for each run: a 1 ms random walk reflected at the limit."""
    limit = limit_mph * MPH / FEET
    steps = int(length_ft / (limit * 0.5) / MS) + 1000  # enough time even at half the limit
    grid = np.arange(0.0, length_ft + 50.0, grid_ft)
    speeds = np.empty((cfg.runs, grid.size))
    accel = cfg.accel_mph_s * MPH / FEET  # ft/s^2
    for run in range(cfg.runs):
        walk = np.cumsum(rng.uniform(-accel, accel, steps) * MS)
        v = np.maximum(limit - np.abs(walk), 0.05 * limit)
        position = np.cumsum(v * MS)
        speeds[run] = np.interp(grid, position, v)
    return speeds


def tag_layout(cfg: StudyConfig) -> np.ndarray:
    gaps = [cfg.spacings_ft[(i // cfg.switch_every) % len(cfg.spacings_ft)] for i in range(cfg.tags - 1)]
    return 18.0 + np.concatenate([[0.0], np.cumsum(gaps)])


@dataclass(frozen=True)
class TagPass:
    """What a scheduler faces at one tag, for every run at once."""

    index: int  # which tag of the layout
    deployment_error: np.ndarray  # d: the tag in reach's survey error, ft
    l_success: np.ndarray  # ft, from the vehicle's own speed (eq. 17)
    e_max: float  # the deployment-error bound E, ft
    visible: np.ndarray  # some tag is in reach sideways
    manoeuvre: np.ndarray  # the vehicle is changing lanes


class Scheduler(Protocol):
    """When to attempt reads near the next expected tag, and what a read says of the position.

    ``error`` is each run's believed-minus-true position before the tag (the vehicle's own speed
    is looked up where it believes it is); ``read_tag`` returns, per run, whether the tag was read,
    how many attempts it took, and |position error| after the read (used where it was read).
    """

    error: np.ndarray

    def read_tag(self, tag: TagPass) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


class PaperRule:
    """The supplement's rule (``services/lane_positioning/schedule.py``, shared with the live
    service): before the first read a search over the whole start uncertainty (+-9 ft), then at
    each tag attempts D' = 0.9 L_success apart from the rear of +-(L_success/2 + E) until the tag
    is read; a read puts the vehicle at the centre of the success strip (eq. 18)."""

    two_attempts = False

    def __init__(self, cfg: StudyConfig, start: np.ndarray):
        self.cfg = cfg
        self.error = 9.0 - start  # the vehicle believes it starts at 9 ft, the middle of (0, 18)
        self.first = np.ones(start.size, dtype=bool)  # no read yet: search the start uncertainty
        self.uncertainty = np.full(start.size, 9.0)  # |error| bound: +-9 ft, then L_success / 2

    def read_tag(self, tag: TagPass) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        fraction = self.cfg.attempt_spacing_fraction
        first, step, count = paper_offsets(tag.l_success, tag.e_max, self.uncertainty, fraction)
        if self.two_attempts:
            after_first, step_two, two = two_attempt_offsets(tag.l_success, fraction)
            first = np.where(self.first, first, after_first)
            step = np.where(self.first, step, step_two)
            count = np.where(self.first, count, two)

        def locate(o: np.ndarray, success: np.ndarray, failed: np.ndarray) -> np.ndarray:
            return self.error + tag.l_success / 2 - o  # eq. (18): the centre of the success strip

        done, attempts = _attempt_series(self, tag, first, step, count, locate)
        self.uncertainty = np.where(done, tag.l_success / 2, self.uncertainty)
        self.first &= ~done
        return done, attempts, np.abs(self.error)


class TwoAttemptRule(PaperRule):
    """The earlier reading of the paper's rule, kept for comparison: after the first read, the
    first attempt when the expected tag reaches the read area's front edge and exactly one retry
    D' later (attempt success fixed at 1 / (1 + (0.5 - c/L_s)/0.9), and no search after a miss)."""

    two_attempts = True


class IntervalScheduler:
    """Keeps an interval [lo, hi] that must hold the position error; attempts tile it (plus the
    deployment-error bound) 0.98 L_success apart, a read narrows it and a failure cuts off what
    would certainly have succeeded."""

    def __init__(self, cfg: StudyConfig, start: np.ndarray):
        self.error = 9.0 - start
        self.lo, self.hi = np.full(start.size, -9.0), np.full(start.size, 9.0)

    def read_tag(self, tag: TagPass) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        e_max, l_success = tag.e_max, tag.l_success
        u_lo, u_hi = self.lo - e_max, self.hi + e_max
        step = 0.98 * l_success
        count = np.maximum(1, np.ceil((u_hi - u_lo - l_success) / step).astype(int) + 1)
        base = u_lo + l_success
        lo_before, hi_before = self.lo.copy(), self.hi.copy()

        def locate(o: np.ndarray, success: np.ndarray, failed: np.ndarray) -> np.ndarray:
            keep_lo = np.maximum(self.lo, o - l_success - e_max)
            keep_hi = np.minimum(self.hi, o + e_max)
            mid = (keep_lo + keep_hi) / 2
            lo = np.where(success, keep_lo - mid, self.lo)
            hi = np.where(success, keep_hi - mid, self.hi)
            # a failure rules out the errors for which the attempt succeeds whatever d is
            z_lo, z_hi = o - l_success + e_max, o - e_max
            cut_low = failed & (z_lo <= lo) & (z_hi > lo) & (z_hi < hi)
            cut_high = failed & (z_hi >= hi) & (z_lo < hi) & (z_lo > lo)
            self.lo = np.where(cut_low, z_hi, lo)
            self.hi = np.where(cut_high, z_lo, hi)
            return self.error - mid

        done, attempts = _attempt_series(self, tag, base, step, count, locate)
        # a tag missed entirely may have been missed for a reason the interval does not know
        # (the reader off to the side): undo what its failures cut, widened by the survey error
        missed = ~done
        self.lo = np.where(missed, lo_before - e_max, self.lo)
        self.hi = np.where(missed, hi_before + e_max, self.hi)
        return done, attempts, np.abs(self.error)


class BayesScheduler:
    """The grid posterior over the position error of ``_PositionPosterior``."""

    def __init__(self, cfg: StudyConfig, start: np.ndarray):
        # (its own estimate lives in the posterior; ``error`` stays the belief it started with,
        # which is what the vehicle's speed is looked up by)
        self.error = 9.0 - start
        rear, front = cfg.read_area_ft()
        self.posterior = _PositionPosterior(start.size, 9.0 - start, front - rear)

    def read_tag(self, tag: TagPass) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.posterior.read_tag(
            tag.deployment_error, tag.l_success, tag.e_max, tag.index, tag.visible, tag.manoeuvre
        )


def _attempt_series(
    scheduler: PaperRule | IntervalScheduler,
    tag: TagPass,
    base: np.ndarray,
    step: np.ndarray,
    count: np.ndarray,
    locate: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
) -> tuple[np.ndarray, np.ndarray]:
    """Attempts at offsets base + i * step (i < count) until the tag is read. Notation: error =
    estimated - true vehicle position (exact odometry keeps it constant between reads); an attempt
    at offset o starts when the expected tag is at front - o of the estimate, so with the tag's
    deployment error d the tag is at x = front - o + d + error, and the attempt succeeds iff
    -L_success <= d + error - o <= 0. ``locate(o, success, failed)`` gives the error a read at o
    leaves (and updates what the scheduler knows)."""
    runs = base.shape[0]
    done = np.zeros(runs, dtype=bool)
    attempts = np.zeros(runs)
    for i in range(int(count.max())):
        active = ~done & (i < count)
        if not active.any():
            break
        o = base + i * step
        u = tag.deployment_error + scheduler.error - o
        in_strip = (u >= -tag.l_success) & (u <= 0.0)
        success = active & in_strip & tag.visible
        attempts += active
        new_error = locate(o, success, active & ~success)
        scheduler.error = np.where(success, new_error, scheduler.error)
        done |= success
    return done, attempts


SCHEDULER_TYPES: dict[str, type[PaperRule] | type[IntervalScheduler] | type[BayesScheduler]] = {
    "paper": PaperRule,
    "two-attempt": TwoAttemptRule,
    "interval": IntervalScheduler,
    "bayes": BayesScheduler,
}


def run_point(
    cfg: StudyConfig,
    limit_mph: float,
    error_fraction: float,
    scheduler_name: str,
    rng: np.random.Generator,
    speeds: np.ndarray | None = None,
) -> PointResult:
    """One point of Fig. 7/8 for one scheduler (``SCHEDULER_TYPES``), all runs vectorized."""
    rear, front = cfg.read_area_ft()
    l_read = front - rear
    nominal = tag_layout(cfg)
    runs = cfg.runs
    if speeds is None:
        speeds = speed_on_grid(cfg, limit_mph, float(nominal[-1]) + 20.0, rng)
    e_max = error_fraction * l_read
    deployment = rng.uniform(-e_max, e_max, (runs, cfg.tags))
    lanes = _LaneTraffic.draw(cfg, limit_mph, nominal, np.random.default_rng(rng.integers(2**63)), e_max)
    start = rng.uniform(0.0, 18.0, runs)
    rows = np.arange(runs)
    scheduler: Scheduler = SCHEDULER_TYPES[scheduler_name](cfg, start)

    reads = np.zeros(runs)
    attempts = np.zeros(runs)
    read_count = np.zeros(runs, dtype=int)
    position_errors: list[np.ndarray] = []
    steady_errors: list[np.ndarray] = []
    for k in range(cfg.tags):
        n = nominal[k]
        visible, seen_lane = lanes.visible[:, k], lanes.seen_lane[:, k]
        # the tag in reach is the one of the lane the reader is over, with that tag's survey error
        d = np.where(seen_lane == 1, lanes.other_deployment[:, k], deployment[:, k])
        index = np.clip((n - front - scheduler.error).astype(int), 0, speeds.shape[1] - 1)
        l_min = speeds[rows, index] * cfg.attempt_time_s  # eq. (17), from the vehicle's own speed
        l_success = np.maximum(l_read - l_min, 1e-6)
        read, tried, errors = scheduler.read_tag(TagPass(k, d, l_success, e_max, visible, lanes.manoeuvre[:, k]))
        lanes.after_tag(k, read)
        reads += read
        attempts += tried
        position_errors.append(errors[read])
        steady_errors.append(errors[read & (read_count >= SETTLE_READS)])
        read_count += read
    all_errors = np.concatenate(position_errors + [np.zeros(1)])
    steady = np.concatenate(steady_errors + [np.zeros(1)])
    total = runs * cfg.tags
    return PointResult(
        scheduler_name,
        limit_mph,
        error_fraction,
        float(reads.sum() / total),
        float(reads.sum() / max(attempts.sum(), 1)),
        float(all_errors.max()),
        float(np.percentile(all_errors, 95)),
        float(all_errors.mean()),
        float(attempts.sum() / total),
        float(steady.max()),
        float(np.percentile(steady, 95)),
        lanes.read_lane_correct(),
        lanes.estimate_lane_correct(),
        lanes.steered_lane_correct(),
        lanes.changes,
    )


@dataclass
class _LaneTraffic:
    """Where the bumper reader is across the road at each tag, and what that lets it read.

    Lane 0's tags lie on y = 0, lane 1's on y = W_lane (the same nominal stations, their own
    survey errors). The reader keeps its lane with a wander of lateral_sigma and changes lanes
    at lane_changes_per_mile (Poisson), moving across at a constant rate over lane_change_s.
    A tag is in reach only within W_read / 2 sideways, so while the reader straddles the line it
    reads nothing. The vehicle's lane is the lane of its last read tag (the supplement's 2.3).
    """

    visible: np.ndarray  # (runs, tags): some tag is in reach sideways
    seen_lane: np.ndarray  # (runs, tags): the lane of the tag in reach
    true_lane: np.ndarray  # (runs, tags): the lane whose centre the reader is nearer
    other_deployment: np.ndarray  # survey error of lane 1's tags
    changes: float  # lane changes per run, on average
    manoeuvre: np.ndarray  # (runs, tags): mid lane change, which the vehicle knows (it steers)
    steered_lane: np.ndarray  # (runs, tags): the lane nearer the path the vehicle steers
    estimate: np.ndarray  # the vehicle's lane after each tag (-1: no read yet)
    reads_right: int = 0
    reads_total: int = 0
    passages_right: int = 0
    passages_total: int = 0
    steered_right: int = 0

    @classmethod
    def draw(
        cfg_cls, cfg: StudyConfig, limit_mph: float, nominal: np.ndarray, rng: np.random.Generator, e_max: float
    ) -> _LaneTraffic:
        runs, width = cfg.runs, cfg.lane_width_ft
        wander = np.clip(rng.normal(0.0, cfg.lateral_sigma_ft, (runs, nominal.size)), -width / 2, width / 2)
        crossing_ft = cfg.lane_change_s * limit_mph * MPH / FEET
        miles = (nominal[-1] - nominal[0]) / 5280.0
        centre = np.zeros((runs, nominal.size))
        manoeuvre = np.zeros((runs, nominal.size), dtype=bool)
        changes = 0
        for run in range(runs):
            count = rng.poisson(cfg.lane_changes_per_mile * miles)
            starts = np.sort(rng.uniform(nominal[0], nominal[-1], count))
            # keep changes at least two crossings apart, so each one completes
            kept = [x for i, x in enumerate(starts) if i == 0 or x - starts[i - 1] > 2 * crossing_ft]
            changes += len(kept)
            lane = 0
            for start in kept:
                target = 1 - lane
                progress = np.clip((nominal - start) / crossing_ft, 0.0, 1.0)
                centre[run] = np.where(nominal >= start, (lane + (target - lane) * progress) * width, centre[run])
                manoeuvre[run] |= (progress > 0.0) & (progress < 1.0)
                lane = target
        y = centre + wander
        half = cfg.read_width_ft() / 2
        on_lane1 = np.abs(y - width) <= half
        return cfg_cls(
            visible=(np.abs(y) <= half) | on_lane1,
            seen_lane=on_lane1.astype(int),
            true_lane=(y > width / 2).astype(int),
            other_deployment=rng.uniform(-e_max, e_max, (runs, nominal.size)),
            changes=changes / runs,
            manoeuvre=manoeuvre,
            steered_lane=(centre > width / 2).astype(int),
            estimate=np.full(runs, -1),
        )

    def after_tag(self, k: int, read: np.ndarray) -> None:
        seen, truth = self.seen_lane[:, k], self.true_lane[:, k]
        self.reads_right += int(np.sum(read & (seen == truth)))
        self.reads_total += int(np.sum(read))
        self.estimate = np.where(read, seen, self.estimate)
        known = self.estimate >= 0
        self.passages_right += int(np.sum(known & (self.estimate == truth)))
        self.passages_total += int(np.sum(known))
        # a vehicle that knows its own manoeuvre can switch lanes when its path crosses the line
        steered = np.where(self.manoeuvre[:, k], self.steered_lane[:, k], self.estimate)
        self.steered_right += int(np.sum(known & (steered == truth)))

    def read_lane_correct(self) -> float:
        return self.reads_right / max(self.reads_total, 1)

    def estimate_lane_correct(self) -> float:
        return self.passages_right / max(self.passages_total, 1)

    def steered_lane_correct(self) -> float:
        return self.steered_right / max(self.passages_total, 1)


def write_outputs(results: list[PointResult], out: Path, elapsed_s: float, runs: int) -> list[Path]:
    """Tables (markdown, CSV) and PNG plots in the style of Figs. 7 and 8."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written = []
    fields = list(PointResult.__dataclass_fields__)
    with open(out / "ans_study.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(fields)
        for r in results:
            writer.writerow([getattr(r, k) for k in fields])
    written.append(out / "ans_study.csv")
    fig7 = results[: len(SCHEDULERS) * len(SPEED_LIMITS_MPH)]
    fig8 = results[len(SCHEDULERS) * len(SPEED_LIMITS_MPH) :]
    lines = [f"RFID-ANS study: {len(results)} points, {runs} runs each, {elapsed_s:.1f} s", ""]
    for title, rows, key in (
        ("Fig. 7: 10 % deployment error", fig7, "speed_limit_mph"),
        ("Fig. 8: 70 mph", fig8, "error_fraction"),
    ):
        lines += [
            f"### {title}",
            "",
            "| scheduler | speed limit mph | deployment error (x L_read) | tags read | attempts successful "
            f"| attempts/tag | position error max ft | p95 ft | mean ft | after {SETTLE_READS} reads: max ft | p95 ft "
            "| reads in own lane | lane estimate right | with the manoeuvre known | lane changes/run |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for r in rows:
            lines.append(
                f"| {r.scheduler} | {r.speed_limit_mph:g} | {r.error_fraction:.0%} | {r.tags_read:.2%} | "
                f"{r.attempts_successful:.2%} | {r.attempts_per_tag:.2f} | {r.position_error_max_ft:.2f} | "
                f"{r.position_error_p95_ft:.2f} | {r.position_error_mean_ft:.2f} | {r.steady_error_max_ft:.2f} | "
                f"{r.steady_error_p95_ft:.2f} | {r.lane_correct:.3%} | {r.lane_estimate_correct:.3%} | "
                f"{r.lane_estimate_correct_steered:.3%} | {r.lane_changes:.1f} |"
            )
        lines.append("")
        xlabel = "speed limit (mph)" if key == "speed_limit_mph" else "max deployment error (% of L_read)"
        stem = "fig7_speed_limit" if key == "speed_limit_mph" else "fig8_deployment_error"
        # one colour per scheduler, one marker per measure, so that lines on top of each other
        # (several schedulers read every tag) can still be told apart
        colours = {"paper": "tab:blue", "two-attempt": "tab:gray", "interval": "tab:orange", "bayes": "tab:green"}
        fig, (ax, ax_err) = plt.subplots(1, 2, figsize=(11, 4.2))
        for scheduler in SCHEDULERS:
            sub = [r for r in rows if r.scheduler == scheduler]
            x = [getattr(r, key) * (100 if key == "error_fraction" else 1) for r in sub]
            colour = colours.get(scheduler, "black")
            ax.plot(x, [r.tags_read for r in sub], "-o", color=colour, label=f"tags read ({scheduler})")
            ax.plot(x, [r.attempts_successful for r in sub], "--s", color=colour, mfc="none",
                    label=f"attempts successful ({scheduler})")  # fmt: skip
            ax_err.plot(x, [r.position_error_mean_ft for r in sub], "-o", color=colour, label=f"mean ({scheduler})")
            ax_err.plot(x, [r.position_error_max_ft for r in sub], ":^", color=colour, mfc="none",
                        label=f"max ({scheduler})")  # fmt: skip
        ax.set_xlabel(xlabel)
        ax.set_ylabel("ratio")
        ax.set_ylim(0.0, 1.05)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="lower left")
        ax.set_title(title)
        ax_err.axhline(2.0, color="black", lw=0.8, ls="--")
        ax_err.text(x[0], 2.05, 'supplement: "error < 2 ft"', fontsize=7)
        ax_err.set_xlabel(xlabel)
        ax_err.set_ylabel("position error at reads (ft)")
        ax_err.grid(True, alpha=0.3)
        ax_err.legend(fontsize=7, loc="upper left", ncol=2)
        ax_err.set_title("position error: mean and maximum")
        fig.tight_layout()
        for suffix in (".png", ".svg"):
            fig.savefig(out / f"{stem}{suffix}", dpi=130)
            written.append(out / f"{stem}{suffix}")
        plt.close(fig)
    (out / "ans_study.md").write_text("\n".join(lines) + "\n")
    written.append(out / "ans_study.md")
    return written


class _PositionPosterior(PositionPosterior):
    """The shared "bayes" posterior (``services/lane_positioning/schedule.py``), in feet, with the
    study's air interface: each run's true error is known, so each attempt's outcome is drawn
    here (exact odometry keeps the error constant between tags)."""

    def __init__(
        self, runs: int, true_error: np.ndarray, l_read: float, half_width_ft: float = 16.0, cell_ft: float = 0.08
    ):
        super().__init__(runs, half_width_ft, cell_ft, 9.0, 0.15, WIDE_POSTERIOR_FT)  # starts within +-9 ft
        self.l_read = l_read
        self.error = true_error  # estimate - truth, before correction; the estimate is p_hat - mean

    def read_tag(
        self,
        d: np.ndarray,
        l_success: np.ndarray,
        e_max: float,
        k: int,
        visible: np.ndarray | None = None,
        manoeuvre: np.ndarray | None = None,
    ):
        """Attempts at one tag for every run: (read?, attempts made, |position error| after it).

        During a lane change (``manoeuvre``) the reader may straddle the lanes, out of reach of
        every tag: the vehicle still tries (twice, as the paper's rule), but a failure then says
        nothing about its position.
        """
        runs = d.size
        done = np.zeros(runs, dtype=bool)
        attempts = np.zeros(runs)
        earliest = np.full(runs, -np.inf)  # the vehicle only moves forward: later attempts, larger o
        l_min = np.maximum(self.l_read - l_success, 0.0)
        limit = np.full(runs, 12) if manoeuvre is None else np.where(manoeuvre, 2, 12)
        # what this tag's attempts said of U = error + d (they share its d): the position error
        # is conditioned on all of them together once the tag is behind
        outcomes = np.ones((runs, self.grid.size))
        for i in range(12):
            # only the runs still trying at this tag are computed (after the first attempt, few)
            rows = np.nonzero(~done & (i < limit))[0]
            if rows.size == 0:
                break
            ls = l_success[rows]
            o = self.choose(rows, ls, e_max, earliest[rows], tag_likelihood=outcomes[rows])
            u = d[rows] + self.error[rows] - o
            success = (u >= -ls) & (u <= 0.0)
            if visible is not None:
                success &= visible[rows]
            attempts[rows] += 1
            learn = None if manoeuvre is None else success | ~manoeuvre[rows]
            outcomes[rows] *= self.tag_outcomes(o, ls, e_max, success, learn)
            earliest[rows] = o + l_min[rows] + 1e-6
            done[rows] |= success
        tried = np.nonzero(attempts > 0)[0]
        self.condition_on_tag(tried, outcomes[tried], e_max)
        return done, attempts, np.abs(self.error - self.mean())


SPEED_LIMITS_MPH = (50, 60, 70, 80, 90, 100)
ERROR_FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
SCHEDULERS = tuple(SCHEDULER_TYPES)


def _point(args: tuple) -> list[PointResult]:
    """One point of a figure for every scheduler, on the same vehicles and the same tags."""
    cfg, limit, fraction, seed, key = args
    length = float(tag_layout(cfg)[-1]) + 20.0
    speeds = speed_on_grid(cfg, limit, length, np.random.default_rng([seed, limit]))
    return [
        run_point(cfg, limit, fraction, scheduler, np.random.default_rng([seed, *key]), speeds)
        for scheduler in SCHEDULERS
    ]


def run_study(
    cfg: StudyConfig = StudyConfig(),
    seed: int = 2024,
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> list[PointResult]:
    """Fig. 7 (speed limits at 10 % deployment error) and Fig. 8 (errors at 70 mph), every
    scheduler on the same vehicles and tags; ``progress(done, total)`` after each point."""
    jobs = [(cfg, limit, 0.1, seed, (limit, 1)) for limit in SPEED_LIMITS_MPH]
    jobs += [(cfg, 70, fraction, seed, (70, int(fraction * 100))) for fraction in ERROR_FRACTIONS]
    results: list[list[PointResult] | None] = [None] * len(jobs)
    if workers <= 1:
        for i, job in enumerate(jobs):
            results[i] = _point(job)
            if progress is not None:
                progress(i + 1, len(jobs))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(_point, job): i for i, job in enumerate(jobs)}
            for done, future in enumerate(as_completed(futures), 1):
                results[futures[future]] = future.result()
                if progress is not None:
                    progress(done, len(jobs))
    return [r for point in results if point is not None for r in point]
