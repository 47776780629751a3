"""How a speed report's error splits: the speedometer's scale error, the same in every report of
a pass (tyre wear, pressure, load), and the rest, white from report to report.

Ranging's tracker and fusion both hold the persistent part as a bias in their state and count
only the white part per report; counted as independent, 20 reports a second made a track sure
of its speed (and, coasting, of its place) far beyond what a 1 % scale error allows.
"""

from __future__ import annotations

# a report's white part is never taken as surer than this (m/s): a speedometer's resolution
MIN_WHITE_SIGMA_MPS = 0.02
# the persistent share of a report's variance is at most this fraction of it
MAX_BIAS_SHARE = 0.8


def speed_bias_var(speed_mps: float, sigma_mps: float, scale_sigma: float) -> float:
    """Of a report's stated variance, the part that repeats in every report of the pass: the
    scale error (``scale_sigma`` of the speed, 1 sigma), at most MAX_BIAS_SHARE of the variance."""
    return float(min((scale_sigma * speed_mps) ** 2, MAX_BIAS_SHARE * sigma_mps**2))


def speed_white_var(speed_mps: float, sigma_mps: float, scale_sigma: float) -> float:
    """The rest of the report's variance, independent from report to report."""
    return float(max(sigma_mps**2 - speed_bias_var(speed_mps, sigma_mps, scale_sigma), MIN_WHITE_SIGMA_MPS**2))
