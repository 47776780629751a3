"""Compiled two-ray likelihood profiles for the stopped-tag solver's calibration ensemble.

``static_solver.ground_posterior_range`` scores every explanation of the calibration (a tag
height, a ground and a slope each) at every range of a window of up to +-4 m in 2 cm steps:
16 members x 401 ranges x ~50 channels, once a second per tag. In numpy that was ~14 passes
over a (ranges, channels) array per member, each allocating its result, and 83 % of a
calibrated stopped tag's cost (``python -m rfidnav.benchmarks.ranging_cost``). Compiled, one
pass does the same arithmetic per element with no temporary arrays, and no transcendental call
but one sine and cosine pair per (member, range): the carrier and the reflection's turn are
raised channel by channel along the reader's hop grid by multiplication.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from rfidnav.schemas.site import PATTERN_FLOOR_DB


@njit(cache=True, fastmath=True)
def ensemble_profiles(
    ranges: np.ndarray,
    grid_index: np.ndarray,
    low_hz: float,
    spacing_hz: float,
    wavenumber: float,
    two_pi_over_c: float,
    height_products: np.ndarray,
    coefficients: np.ndarray,
    weighted_means: np.ndarray,
) -> np.ndarray:
    """|sum_n y_mn exp(j K f_n R) (conj(z) / |z|)^4| for every member m and range R, with
    z = 1 + g e^{-j 2 pi f_n (d2 - d1) / c} the one-way two-ray factor (g = Gamma d1 / d2), as
    ``static_solver._member_models`` forms it.

    ``grid_index``: each channel's (ascending) position on the hop grid, f_n = low + index *
    spacing; ``height_products``: each member's 4 h_a h_t (d2^2 = R^2 + 4 h_a h_t);
    ``coefficients``: (members, ranges), each member's Gamma at each range; ``weighted_means``:
    (members, channels), each channel's weighted mean doubled phasor with
    the member's offset slope already removed. Returns (members, ranges)."""
    members = weighted_means.shape[0]
    channels = grid_index.size
    n = ranges.size
    # how many grid steps lead to each channel from the one before (the first: from ``low_hz``)
    gaps = np.empty(channels, dtype=np.int64)
    previous = 0
    for c in range(channels):
        gaps[c] = grid_index[c] - previous
        previous = grid_index[c]
    # Every loop below runs over the ranges innermost: each range's phasors advance on their own,
    # so the compiler can do several ranges at once (channel by channel, one range's recurrence
    # is a chain of dependent multiplications and runs at the multiplier's latency).
    direct_re = np.empty((channels, n))
    direct_im = np.empty((channels, n))
    step_re = np.empty(n)
    step_im = np.empty(n)
    re = np.empty(n)
    im = np.empty(n)
    for i in range(n):
        phase = wavenumber * ranges[i]  # the direct path's doubled carrier exp(j K f R)
        step_re[i], step_im[i] = math.cos(phase * spacing_hz), math.sin(phase * spacing_hz)
        re[i], im[i] = math.cos(phase * low_hz), math.sin(phase * low_hz)
    for c in range(channels):
        for _ in range(gaps[c]):
            _advance(re, im, step_re, step_im)
        direct_re[c] = re
        direct_im[c] = im
    g = np.empty(n)
    total_re = np.empty(n)
    total_im = np.empty(n)
    out = np.empty((members, n))
    for m in range(members):
        for i in range(n):
            r = ranges[i]
            reflected = math.sqrt(r * r + height_products[m])
            g[i] = coefficients[m, i] * r / reflected
            turn = -two_pi_over_c * (reflected - r)  # the reflection's extra turn per hertz
            step_re[i], step_im[i] = math.cos(turn * spacing_hz), math.sin(turn * spacing_hz)
            re[i], im[i] = math.cos(turn * low_hz), math.sin(turn * low_hz)
            total_re[i] = 0.0
            total_im[i] = 0.0
        for c in range(channels):
            for _ in range(gaps[c]):
                _advance(re, im, step_re, step_im)
            y_re = weighted_means[m, c].real
            y_im = weighted_means[m, c].imag
            for i in range(n):
                zr = 1.0 + g[i] * re[i]
                zi = g[i] * im[i]
                norm = zr * zr + zi * zi
                # conj(z)^4 / |z|^4, as two squarings
                ar = zr * zr - zi * zi
                ai = -2.0 * zr * zi
                scale = 1.0 / max(norm * norm, 1e-36)
                br = (ar * ar - ai * ai) * scale
                bi = 2.0 * ar * ai * scale
                # the direct carrier x that factor x the channel's weighted mean
                dr = direct_re[c, i] * br - direct_im[c, i] * bi
                di = direct_re[c, i] * bi + direct_im[c, i] * br
                total_re[i] += dr * y_re - di * y_im
                total_im[i] += dr * y_im + di * y_re
        for i in range(n):
            out[m, i] = math.sqrt(total_re[i] * total_re[i] + total_im[i] * total_im[i])
    return out


@njit(cache=True, fastmath=True)
def _advance(re: np.ndarray, im: np.ndarray, step_re: np.ndarray, step_im: np.ndarray) -> None:
    """Each phasor (re, im) times its own step, in place."""
    for i in range(re.size):
        a, b = re[i], im[i]
        re[i] = a * step_re[i] - b * step_im[i]
        im[i] = a * step_im[i] + b * step_re[i]


def warm_up() -> None:
    """Compile (or load from numba's cache) with the argument types the solver and the tracker
    pass."""
    doubled_phase_each(915e6, np.array([5.0]), 3.0, np.array([1.2]), np.array([-0.3]), np.array([0.0]), 2e-8, 63.0, 0.0)
    ensemble_profiles(
        np.array([5.0, 5.02]),
        np.array([0, 1, 3], dtype=np.int64),
        902.75e6,
        0.5e6,
        4.0 * math.pi / 299_792_458.0,
        2.0 * math.pi / 299_792_458.0,
        np.array([14.4]),
        np.array([[-0.3, -0.3]]),
        np.ones((1, 3), dtype=np.complex128),
    )


@njit(cache=True)
def doubled_phase_each(
    frequency_hz: float,
    ranges: np.ndarray,
    antenna_height_m: float,
    tag_heights_m: np.ndarray,
    gammas: np.ndarray,
    permittivities: np.ndarray,
    two_pi_over_c: float,
    beamwidth_deg: float,
    down_tilt_deg: float,
) -> np.ndarray:
    """``multipath.doubled_phase_rows`` at one frequency for 1-D arrays of one length: each
    element its own range, tag height and ground (a Fresnel permittivity, or 0 for the constant
    Gamma), both rays through the antenna's vertical pattern (``site.two_ray_gain_ratio``;
    ``beamwidth_deg`` 0: no pattern). The tracker asks it for every hypothesis on every read; in
    numpy that was ~20 array calls, each a fixed cost larger than the arithmetic of a few hundred
    hypotheses, and the Fresnel coefficient was computed for the constant grounds too."""
    out = np.empty(ranges.size)
    for i in range(ranges.size):
        r = max(ranges[i], 1e-3)
        h = tag_heights_m[i]
        gamma = gammas[i]
        eps = permittivities[i]
        if eps > 0.0:
            # the grazing angle's sine and squared cosine from its triangle, without the angle
            horizontal2 = max(r * r - (antenna_height_m - h) ** 2, 1e-6)
            vertical = antenna_height_m + h
            hypotenuse2 = horizontal2 + vertical * vertical
            sin = vertical / math.sqrt(hypotenuse2)
            root = math.sqrt(eps - horizontal2 / hypotenuse2)
            gamma = (sin - root) / (sin + root)
        reflected = math.sqrt(r * r + 4.0 * antenna_height_m * h)
        g = gamma * r / reflected
        if beamwidth_deg > 0.0:
            direct_deg = math.degrees(math.asin(min(max((h - antenna_height_m) / r, -1.0), 1.0)))
            reflected_deg = -math.degrees(math.asin(min((antenna_height_m + h) / reflected, 1.0)))
            direct_db = -min(12.0 * ((direct_deg + down_tilt_deg) / beamwidth_deg) ** 2, PATTERN_FLOOR_DB)
            reflected_db = -min(12.0 * ((reflected_deg + down_tilt_deg) / beamwidth_deg) ** 2, PATTERN_FLOOR_DB)
            g *= 10.0 ** ((reflected_db - direct_db) / 20.0)
        turn = two_pi_over_c * frequency_hz * (reflected - r)
        out[i] = 4.0 * math.atan2(-g * math.sin(turn), 1.0 + g * math.cos(turn))
    return out
