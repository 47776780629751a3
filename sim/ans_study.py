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
- The paper's rule: after a read, the vehicle places itself with eq. (18) and, for the next tag
  of the map, makes attempts when the expected tag is at the front of the read area and every
  D' after, while it is still in the read area (two attempts), stopping at the first success.
  Until its first read (and after a missed tag it keeps its estimate) it attempts every D'.
- Ours ("interval"): the vehicle keeps the set of positions consistent with everything it knows
  (eq. (18)'s strip, the tag survey error E, and the attempts that failed), places each attempt so
  the attempts cover that set with as few as possible, and reports the set's centre.
Position error is the estimate's error at each successful read.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.site import FEET
from services.lane_positioning.design import MPH

MS = 0.001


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

    def read_area_ft(self) -> tuple[float, float]:
        half_gap = (math.pi - math.radians(self.read_angle_deg)) / 2
        theta = math.radians(self.pitch_deg)
        return -self.height_ft / math.tan(half_gap + theta), self.height_ft / math.tan(half_gap - theta)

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
    steady_error_max_ft: float  # after each run's first read (the one that locates the vehicle)
    steady_error_p95_ft: float


def speed_on_grid(cfg: StudyConfig, limit_mph: float, length_ft: float, rng: np.random.Generator,
                  grid_ft: float = 1.0) -> np.ndarray:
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


def run_point(cfg: StudyConfig, limit_mph: float, error_fraction: float, scheduler: str,
              rng: np.random.Generator, speeds: np.ndarray | None = None) -> PointResult:
    """One point of Fig. 7/8 for one scheduler ("paper" or "interval"), all runs vectorized.

    Notation: error = estimated - true vehicle position (exact odometry keeps it constant between
    reads); an attempt at offset o starts when the expected tag is at front - o of the estimate,
    so with the tag's deployment error d the tag is at x = front - o + d + error, and the attempt
    succeeds iff -L_success <= d + error - o <= 0.
    """
    rear, front = cfg.read_area_ft()
    l_read = front - rear
    nominal = tag_layout(cfg)
    runs = cfg.runs
    if speeds is None:
        speeds = speed_on_grid(cfg, limit_mph, float(nominal[-1]) + 20.0, rng)
    e_max = error_fraction * l_read
    deployment = rng.uniform(-e_max, e_max, (runs, cfg.tags))
    start = rng.uniform(0.0, 18.0, runs)
    rows = np.arange(runs)

    # The vehicle starts believing it is at 9 ft, the middle of where it may start.
    error = 9.0 - start
    lo, hi = np.full(runs, -9.0), np.full(runs, 9.0)  # what "interval" knows of its error
    first = np.ones(runs, dtype=bool)  # no read yet: the paper's rule searches every D'
    reads = np.zeros(runs)
    attempts = np.zeros(runs)
    position_errors: list[np.ndarray] = []
    steady_errors: list[np.ndarray] = []
    for k in range(cfg.tags):
        n, d = nominal[k], deployment[:, k]
        index = np.clip((n - front - error).astype(int), 0, speeds.shape[1] - 1)
        l_min = speeds[rows, index] * cfg.attempt_time_s  # eq. (17), from the vehicle's own speed
        l_success = np.maximum(l_read - l_min, 1e-6)
        if scheduler == "paper":
            d_prime = cfg.attempt_spacing_fraction * l_success
            searching = np.ceil((18.0 + 2 * e_max) / d_prime).astype(int) + 1
            count = np.where(first, searching, 2)
            base = np.where(first, -9.0 - e_max, 0.0)
            step = d_prime
        else:
            u_lo, u_hi = lo - e_max, hi + e_max
            step = 0.98 * l_success
            count = np.maximum(1, np.ceil((u_hi - u_lo - l_success) / step).astype(int) + 1)
            base = u_lo + l_success
        done = np.zeros(runs, dtype=bool)
        for i in range(int(count.max())):
            active = ~done & (i < count)
            if not active.any():
                break
            o = base + i * step
            u = d + error - o
            success = active & (u >= -l_success) & (u <= 0.0)
            attempts += active
            if scheduler == "paper":
                new_error = error + l_success / 2 - o  # eq. (18): the centre of the success strip
            else:
                keep_lo = np.maximum(lo, o - l_success - e_max)
                keep_hi = np.minimum(hi, o + e_max)
                mid = (keep_lo + keep_hi) / 2
                new_error = error - mid
                lo = np.where(success, keep_lo - mid, lo)
                hi = np.where(success, keep_hi - mid, hi)
                # a failure rules out the errors for which the attempt succeeds whatever d is
                failed = active & ~success
                z_lo, z_hi = o - l_success + e_max, o - e_max
                cut_low = failed & (z_lo <= lo) & (z_hi > lo) & (z_hi < hi)
                cut_high = failed & (z_hi >= hi) & (z_lo < hi) & (z_lo > lo)
                lo = np.where(cut_low, z_hi, lo)
                hi = np.where(cut_high, z_lo, hi)
            error = np.where(success, new_error, error)
            position_errors.append(np.abs(error[success]))
            steady_errors.append(np.abs(error[success & ~first]))
            done |= success
            reads += success
        first &= ~done
    all_errors = np.concatenate(position_errors + [np.zeros(1)])
    steady = np.concatenate(steady_errors + [np.zeros(1)])
    total = runs * cfg.tags
    return PointResult(scheduler, limit_mph, error_fraction, float(reads.sum() / total),
                       float(reads.sum() / max(attempts.sum(), 1)), float(all_errors.max()),
                       float(np.percentile(all_errors, 95)), float(all_errors.mean()),
                       float(attempts.sum() / total), float(steady.max()), float(np.percentile(steady, 95)))


def write_outputs(results: list[PointResult], out: Path, elapsed_s: float) -> list[Path]:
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
    fig7 = [r for r in results if r.error_fraction == 0.1 and r is not None][: 2 * len(SPEED_LIMITS_MPH)]
    fig8 = results[2 * len(SPEED_LIMITS_MPH):]
    lines = [f"RFID-ANS study: {len(results)} points, 100 runs each, {elapsed_s:.1f} s", ""]
    for title, rows, key in (("Fig. 7: 10 % deployment error", fig7, "speed_limit_mph"),
                             ("Fig. 8: 70 mph", fig8, "error_fraction")):
        lines += [f"### {title}", "",
                  "| scheduler | speed limit mph | deployment error (x L_read) | tags read | attempts successful "
                  "| attempts/tag | position error max ft | p95 ft | mean ft | after first read: max ft | p95 ft |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for r in rows:
            lines.append(f"| {r.scheduler} | {r.speed_limit_mph:g} | {r.error_fraction:.0%} | {r.tags_read:.2%} | "
                         f"{r.attempts_successful:.2%} | {r.attempts_per_tag:.2f} | {r.position_error_max_ft:.2f} | "
                         f"{r.position_error_p95_ft:.2f} | {r.position_error_mean_ft:.2f} | {r.steady_error_max_ft:.2f} | "
                         f"{r.steady_error_p95_ft:.2f} |")
        lines.append("")
        fig, ax = plt.subplots(figsize=(6, 4))
        for scheduler, style in (("paper", "-"), ("interval", "--")):
            sub = [r for r in rows if r.scheduler == scheduler]
            x = [getattr(r, key) * (100 if key == "error_fraction" else 1) for r in sub]
            ax.plot(x, [r.tags_read for r in sub], "o" + style, label=f"tags read ({scheduler})")
            ax.plot(x, [r.attempts_successful for r in sub], "s" + style, label=f"attempts successful ({scheduler})")
        ax.set_xlabel("speed limit (mph)" if key == "speed_limit_mph" else "max deployment error (% of L_read)")
        ax.set_ylabel("ratio")
        ax.set_ylim(0.0, 1.05)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="lower left")
        ax.set_title(title)
        name = "fig7_speed_limit.png" if key == "speed_limit_mph" else "fig8_deployment_error.png"
        fig.tight_layout()
        fig.savefig(out / name, dpi=120)
        plt.close(fig)
        written.append(out / name)
    (out / "ans_study.md").write_text("\n".join(lines) + "\n")
    written.append(out / "ans_study.md")
    return written


SPEED_LIMITS_MPH = (50, 60, 70, 80, 90, 100)
ERROR_FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6)


def run_study(cfg: StudyConfig = StudyConfig(), seed: int = 2024) -> list[PointResult]:
    """Fig. 7 (speed limits at 10 % deployment error) and Fig. 8 (errors at 70 mph), both schedulers
    on the same vehicles and tags."""
    results = []
    length = float(tag_layout(cfg)[-1]) + 20.0
    for limit in SPEED_LIMITS_MPH:
        speeds = speed_on_grid(cfg, limit, length, np.random.default_rng([seed, limit]))
        for scheduler in ("paper", "interval"):
            results.append(run_point(cfg, limit, 0.1, scheduler, np.random.default_rng([seed, limit, 1]), speeds))
    speeds = speed_on_grid(cfg, 70, length, np.random.default_rng([seed, 70]))
    for fraction in ERROR_FRACTIONS:
        for scheduler in ("paper", "interval"):
            results.append(run_point(cfg, 70, fraction, scheduler,
                                     np.random.default_rng([seed, 70, int(fraction * 100)]), speeds))
    return results
