"""Compiled per-read steps of the moving-tag tracker (``tracker.PhaseTracker``).

One read updates every hypothesis of the bank with the same few small-matrix operations. As numpy
calls over ~100 hypotheses each operation cost more in call overhead than in arithmetic (about
60 calls a read); compiled with numba, the loop over hypotheses does the same arithmetic once,
in one call per step. The maths is that of the tracker's docstring, state
x = [u, v, a, phi0, e, b, tau]; every function works in place on the bank's arrays.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from rfidnav.services.ranging import ground_kernels

TWO_PI = 2.0 * math.pi
N_STATE = 7


@njit(cache=True)
def _log_read_likelihood(innovation: float, S: float, outlier_probability: float, wrapped: bool) -> float:
    if wrapped:
        # the wrapped normal (innovation already in [-pi, pi]): with a predicted sigma near a
        # radian or more the plain Gaussian would call a read less likely than a uniform one
        density = 0.0
        for turn in range(-2, 3):
            z = innovation + TWO_PI * turn
            density += math.exp(-0.5 * z * z / S)
        density /= math.sqrt(TWO_PI * S)
    else:
        density = math.exp(-0.5 * innovation * innovation / S) / math.sqrt(TWO_PI * S)
    return math.log((1.0 - outlier_probability) * density + outlier_probability / TWO_PI)


@njit(cache=True)
def _innovation_variance(P, i: int, H, r_var: float, PH) -> float:
    """S = H P H^T + r_var for hypothesis i, leaving P H^T in PH."""
    for j in range(N_STATE):
        acc = 0.0
        for k in range(N_STATE):
            acc += P[i, j, k] * H[k]
        PH[j] = acc
    S = r_var
    for j in range(N_STATE):
        S += H[j] * PH[j]
    return S


@njit(cache=True)
def _innovation_variance_2(P, i: int, a: int, ha: float, b: int, hb: float, r_var: float, PH) -> float:
    """``_innovation_variance`` for an H whose only non-zeros are H[a] = ha and H[b] = hb (a < b):
    the same sums in the same order without the zero terms, so the same numbers, at a seventh of
    the multiplications (the phase read's H is (h0, 0, 0, 1, 1, 0, 0): ``_phase_variance``)."""
    for j in range(N_STATE):
        PH[j] = P[i, j, a] * ha + P[i, j, b] * hb
    return r_var + ha * PH[a] + hb * PH[b]


@njit(cache=True)
def _phase_variance(P, i: int, h0: float, r_var: float, PH) -> float:
    """``_innovation_variance`` for the phase read's H = (h0, 0, 0, 1, 1, 0, 0), term for term."""
    for j in range(N_STATE):
        PH[j] = P[i, j, 0] * h0 + P[i, j, 3] + P[i, j, 4]
    return r_var + h0 * PH[0] + PH[3] + PH[4]


@njit(cache=True)
def _phase_innovation(x, i: int, d, offset, K_f: float, psi: float):
    """Hypothesis i's predicted doubled phase against the read's ``psi``: (the innovation wrapped
    to [-pi, pi], the phase's slope in u, h0 = -K f u / r); H = (h0, 0, 0, 1, 1, 0, 0)."""
    u = x[i, 0]
    r = math.sqrt(u * u + d[i] * d[i])
    predicted = -K_f * r + x[i, 3] + x[i, 4] + offset[i]
    return (psi - predicted + math.pi) % TWO_PI - math.pi, -K_f * u / max(r, 1e-3)


@njit(cache=True)
def _apply_gain(x, P, i: int, PH, S: float, innovation: float) -> None:
    """x += G innovation, P -= G (P H^T)^T with the Kalman gain G = P H^T / S (G, not K: K is the
    doubled wavenumber everywhere in ranging)."""
    for j in range(N_STATE):
        x[i, j] += PH[j] / S * innovation
    for j in range(N_STATE):
        gain = PH[j] / S
        for k in range(N_STATE):
            P[i, j, k] -= gain * PH[k]


@njit(cache=True)
def predict_and_report(
    x,
    P,
    ll,
    dt: float,
    sign: float,
    jerk: float,
    speed_report: bool,
    speed: float,
    speed_var: float,
    age: float,
    hop: bool,
    channel_offset_var: float,
    outlier_probability: float,
) -> None:
    """Constant-acceleration prediction over dt (clipped at rest: a vehicle does not reverse
    through the zone), then an injected speed report (a measurement of v at its own time, less
    the speedometer's unknown lag tau, plus the reports' persistent error: v - a (age + tau) + b;
    ``speed_var`` its white part only), then, at a channel hop, a fresh draw of the channel's own
    offset e."""
    n = x.shape[0]
    u_v, u_a, v_a = sign * dt, sign * dt * dt / 2.0, dt
    g0, g1, g2 = sign * dt**3 / 6.0, dt * dt / 2.0, dt
    q = jerk * jerk
    H = np.zeros(N_STATE)
    H[1], H[5] = 1.0, 1.0
    PH = np.zeros(N_STATE)
    for i in range(n):
        if dt > 0.0:
            x[i, 0] += u_v * x[i, 1] + u_a * x[i, 2]
            x[i, 1] += v_a * x[i, 2]
            for k in range(N_STATE):  # F P, then (F P) F^T: F is the identity but for three entries
                P[i, 0, k] += u_v * P[i, 1, k] + u_a * P[i, 2, k]
                P[i, 1, k] += v_a * P[i, 2, k]
            for j in range(N_STATE):
                P[i, j, 0] += u_v * P[i, j, 1] + u_a * P[i, j, 2]
                P[i, j, 1] += v_a * P[i, j, 2]
            G = (g0, g1, g2)
            for j in range(3):
                for k in range(3):
                    P[i, j, k] += G[j] * G[k] * q
            if x[i, 1] < 0.0:
                x[i, 1] = 0.0
                x[i, 2] = max(x[i, 2], 0.0)
        if speed_report:
            lag = age + x[i, 6]
            H[2], H[6] = -lag, -x[i, 2]
            innovation = speed - (x[i, 1] - lag * x[i, 2] + x[i, 5])
            S = _innovation_variance(P, i, H, speed_var, PH)
            ll[i] += _log_read_likelihood(innovation, S, outlier_probability, False)
            if innovation * innovation < 16.0 * S:
                _apply_gain(x, P, i, PH, S, innovation)
        if hop:
            x[i, 4] = 0.0
            for k in range(N_STATE):
                P[i, 4, k] = 0.0
                P[i, k, 4] = 0.0
            P[i, 4, 4] = channel_offset_var


@njit(cache=True)
def phase_read(
    x,
    P,
    ll,
    d,
    offset,
    K_f: float,
    psi: float,
    r_var: float,
    max_state_var: float,
    outlier_probability: float,
    has_rssi: bool,
    rssi: float,
    rssi_at_1m: float,
    rssi_sigma: float,
    has_doppler: bool,
    sign: float,
    measured_radial: float,
    doppler_var: float,
) -> None:
    """The read's phase (psi = -K f r + phi0 + e + offset), its RSSI (weak ranging evidence) and
    its Doppler (a coarse radial-speed measurement), for every hypothesis."""
    n = x.shape[0]
    PH = np.zeros(N_STATE)
    for i in range(n):
        innovation, h0 = _phase_innovation(x, i, d, offset, K_f, psi)
        r = math.sqrt(x[i, 0] * x[i, 0] + d[i] * d[i])
        S = _phase_variance(P, i, h0, r_var, PH)
        ll[i] += _log_read_likelihood(innovation, S, outlier_probability, True)
        if S - r_var > max_state_var:
            # No better than ~a radian of predicted phase: which turn the phase made is unknown,
            # so u and v learn nothing; phi0 re-anchors on this read and, as at spawn, inherits
            # u's uncertainty (phi0 = psi + K f r(u), d phi0 / du = gain).
            gain = -h0
            x[i, 3] += innovation
            for k in range(N_STATE):
                PH[k] = gain * P[i, 0, k]
            PH[3] = gain * gain * P[i, 0, 0] + r_var
            for k in range(N_STATE):
                P[i, 3, k] = PH[k]
                P[i, k, 3] = PH[k]
        elif innovation * innovation < 16.0 * S:
            _apply_gain(x, P, i, PH, S, innovation)
        if has_rssi:
            z = (rssi - (rssi_at_1m - 40.0 * math.log10(max(r, 0.5)))) / rssi_sigma
            ll[i] -= 0.5 * z * z
        if has_doppler:
            u, v = x[i, 0], x[i, 1]
            rr = max(math.sqrt(u * u + d[i] * d[i]), 1e-3)
            innovation = measured_radial - sign * v * u / rr
            S = _innovation_variance_2(P, i, 0, sign * v * d[i] * d[i] / rr**3, 1, sign * u / rr, doppler_var, PH)
            ll[i] += _log_read_likelihood(innovation, S, outlier_probability, False)
            if innovation * innovation < 16.0 * S:
                _apply_gain(x, P, i, PH, S, innovation)
        x[i, 3] %= TWO_PI


@njit(cache=True)
def _best_of_each(keys, score, rows):
    """Of ``rows``, the highest-scoring row of each distinct key (ties: the first), in row order."""
    order = np.argsort(keys[rows], kind="mergesort")
    chosen = np.empty(rows.size, dtype=np.int64)
    count = 0
    start = 0
    while start < order.size:
        best = rows[order[start]]
        key = keys[best]
        stop = start + 1
        while stop < order.size and keys[rows[order[stop]]] == key:
            row = rows[order[stop]]
            if score[row] > score[best]:
                best = row
            stop += 1
        chosen[count] = best
        count += 1
        start = stop
    return np.sort(chosen[:count])


@njit(cache=True)
def prune_rows(
    x,
    ll,
    lane,
    lane_offsets,
    keeper_group,
    prune_log_likelihood: float,
    diversity_bin_m: float,
    u_limit: float,
    v_limit: float,
    max_hypotheses: int,
    merge_u_m: float,
    merge_v_mps: float,
    side_log_likelihood: float,
):
    """The hypotheses to keep, in order: those within ``prune_log_likelihood`` of the best, plus
    the best of each (``keeper_group`` of its lane, side of the antenna, range bin) however far
    behind (on a side whose
    best is within ``side_log_likelihood`` of the best), inside the
    physical limits (|u| below ``u_limit``: approach and departure alike), at most
    ``max_hypotheses``; then of those that converged onto the same (lane, u, v) cell, the best."""
    n = x.shape[0]
    best = ll.max()
    keep = ll > best - prune_log_likelihood
    if not keep.all():
        # Keep one hypothesis per range bin even when it is behind: a lobe that wins early at long
        # range (few, noisy channels) can be overturned near the antenna, where the geometry
        # separates ranges strongly, but only if the true one is still there.
        bins = np.empty(n, dtype=np.int64)
        for i in range(n):
            d = lane_offsets[lane[i]]
            side = 1 if x[i, 0] >= 0.0 else 0
            range_bin = int(math.floor(math.sqrt(x[i, 0] ** 2 + d * d) / diversity_bin_m + 0.5))
            bins[i] = (keeper_group[i] * 2 + side) * 1000 + range_bin
        # ... on a side of the antenna that is still in the running: once the range's rate of change
        # has told approach from departure, the other side's keepers would only double the bank
        # (a pass crosses to the other side by moving through u = 0, not by a rival there)
        side_best = np.full(2, -np.inf)
        for i in range(n):
            side = 1 if x[i, 0] >= 0.0 else 0
            side_best[side] = max(side_best[side], ll[i])
        for i in _best_of_each(bins, ll, np.arange(n)):
            if side_best[1 if x[i, 0] >= 0.0 else 0] > best - side_log_likelihood:
                keep[i] = True
    for i in range(n):
        if not (-u_limit < x[i, 0] < u_limit and -1.0 < x[i, 1] < v_limit):
            keep[i] = False
    rows = np.nonzero(keep)[0]
    if rows.size > max_hypotheses:
        rows = np.sort(rows[np.argsort(-ll[rows], kind="mergesort")[:max_hypotheses]])
    if rows.size > 1:  # hypotheses that converged onto each other are one: keep the best
        keys = np.empty(n, dtype=np.int64)
        for row in rows:
            u_cell = int(math.floor(x[row, 0] / merge_u_m + 0.5)) + 100_000
            v_cell = int(math.floor(x[row, 1] / merge_v_mps + 0.5)) + 100_000
            keys[row] = (lane[row] * 1_000_000 + u_cell) * 1_000_000 + v_cell
        rows = _best_of_each(keys, ll, rows)
    return rows


@njit(cache=True)
def keep_rows(x, P, lane, ll, rows) -> int:
    """Move the ``rows`` kept (ascending) to the front of the bank's arrays, in place, and return
    how many: the caller keeps the leading slices. A fancy-indexed copy of x, P (n x 7 x 7), lane
    and ll on every prune cost ~25-55 us a read."""
    for k in range(rows.size):
        row = rows[k]
        if row == k:
            continue
        for j in range(N_STATE):
            x[k, j] = x[row, j]
            for m in range(N_STATE):
                P[k, j, m] = P[row, j, m]
        lane[k] = lane[row]
        ll[k] = ll[row]
    return rows.size


@njit(cache=True)
def bank_summary(x, P, ll, lane, lane_offsets, geometry_lane, best: int, rival_log_likelihood: float):
    """What an estimate reports of the whole bank, in one pass: the posterior-mean range over
    the hypotheses (weights exp(ll - ll[best])), the mixture's range variance (each one's own,
    (u / r)^2 var(u), plus its distance from the mean), the posterior weight of the best
    hypothesis' lane (``geometry_lane`` maps a hypothesis' geometry to its lane), how far in
    range the rivals within ``rival_log_likelihood`` of the best lie from it, and the posterior
    mean of u with the mixture's variance of it."""
    n = x.shape[0]
    r_best = math.sqrt(x[best, 0] ** 2 + lane_offsets[lane[best]] ** 2)
    best_lane = geometry_lane[lane[best]]
    total = 0.0
    mean = 0.0
    along = 0.0
    same_lane = 0.0
    spread = 0.0
    ranges = np.empty(n)
    weights = np.empty(n)
    for i in range(n):
        r = math.sqrt(x[i, 0] ** 2 + lane_offsets[lane[i]] ** 2)
        w = math.exp(ll[i] - ll[best])
        ranges[i], weights[i] = r, w
        total += w
        mean += w * r
        along += w * x[i, 0]
        if geometry_lane[lane[i]] == best_lane:
            same_lane += w
        if ll[i] > ll[best] - rival_log_likelihood:
            spread = max(spread, abs(r - r_best))
    mean /= total
    along /= total
    variance = 0.0
    along_variance = 0.0
    for i in range(n):
        ratio = x[i, 0] / max(ranges[i], 1e-3)
        variance += weights[i] * (P[i, 0, 0] * ratio * ratio + (ranges[i] - mean) ** 2)
        along_variance += weights[i] * (P[i, 0, 0] + (x[i, 0] - along) ** 2)
    return mean, variance / total, min(same_lane / total, 1.0), spread, along, along_variance / total


@njit(cache=True)
def predicted_misfit(x, P, d, offset, best: int, k_f: float, psi: float, r_var: float, max_spread: float) -> bool:
    """Whether a read's doubled phase ``psi`` falls beyond 3 sigma of the best hypothesis'
    prediction (before the read updates it); a prediction looser than ``max_spread`` (variance)
    cannot be unwrapped and tests nothing."""
    innovation, h0 = _phase_innovation(x, best, d, offset, k_f, psi)
    spread = _phase_variance(P, best, h0, 0.0, np.empty(N_STATE))  # H P H^T
    if spread > max_spread:
        return False
    return innovation * innovation > 9.0 * (spread + r_var)


@njit(cache=True)
def _radial_speed_at(u: float, d: float, v: float, sign: float, t: float) -> float:
    """The radial speed (positive receding) at time t of a tag at (u, d) at t = 0 moving at road
    speed v (du/dt = sign v)."""
    along = u + sign * v * t
    return sign * v * along / max(math.sqrt(along * along + d * d), 1e-3)


@njit(cache=True)
def _acquisition_score(
    u: float, d: float, v: float, sign: float, times, psis, weights, k_f: float, radial_doppler, doppler_var: float
) -> float:
    """How well one place (u, d) and road speed v explain the first dwell's reads: the phase
    coherence |sum w exp(j(psi + K f r(t)))| along the exact track r(t) = |(u + sign v t, d)|
    (the phase log-likelihood profiled over the unknown offset), less the reader's Doppler misfit
    of the same track when the reads carry it (``doppler_var`` > 0)."""
    re = 0.0
    im = 0.0
    misfit = 0.0
    for i in range(times.size):
        along = u + sign * v * times[i]
        r = math.sqrt(along * along + d * d)
        theta = psis[i] + k_f * r
        re += weights[i] * math.cos(theta)
        im += weights[i] * math.sin(theta)
        if doppler_var > 0.0:
            misfit += (sign * v * along / max(r, 1e-3) - radial_doppler[i]) ** 2
    score = math.sqrt(re * re + im * im)
    if doppler_var > 0.0:
        score -= 0.5 * misfit / doppler_var
    return score


@njit(cache=True)
def acquisition_speeds(
    u,
    d,
    sign: float,
    times,
    psis,
    weights,
    k_f: float,
    radial_doppler,
    doppler_var: float,
    t_mid: float,
    max_speed: float,
    radial_step: float,
    separation: float,
    shared_radial,
    chirp_limit_rad: float,
    out,
) -> None:
    """For each place (u[h], d[h]) at the first read, the road speeds (``out[h]``, best first)
    at which the dwell's reads cohere along that place's own track, at least ``separation`` apart
    in radial speed at ``t_mid``.

    The shared periodogram over radial speed (its peaks ``shared_radial``, |m/s|) assumes the
    radial speed constant through the dwell; within a few metres of closest approach it turns by
    v^2 d^2 / r^3 (~100 m/s^2 at 27 m/s, 1.5 m past a closest approach of 5.8 m), the true radial
    speed does not cohere, and every speed spawned at the true place was wrong. So where the turn
    could bend the dwell's phase by more than ``chirp_limit_rad`` (at ``max_speed``), the place
    searches its own exact track: on a grid of ``radial_step`` in radial speed (a quarter of the
    peak width suffices), each peak refined by a parabola through its neighbours.
    Elsewhere (most places, and the costly ones: far away a radial step is a road step) the
    shared peaks are turned into road speed through the place's geometry at ``t_mid``."""
    n_peaks = out.shape[1]
    span = times[times.size - 1] - times[0]
    for h in range(u.size):
        r0 = math.sqrt(u[h] * u[h] + d[h] * d[h])
        turn = max_speed * max_speed * d[h] * d[h] / max(r0 * r0 * r0, 1e-6)
        if k_f * turn * span * span / 8.0 <= chirp_limit_rad:
            for peak in range(n_peaks):
                radial = shared_radial[min(peak, shared_radial.size - 1)]
                u_mid = u[h]
                v = 0.0
                for _ in range(5):  # fixed point of v = |v_r| r(u_mid) / |u_mid|, u_mid = u + sign v t
                    v = radial * math.sqrt(u_mid * u_mid + d[h] * d[h]) / max(abs(u_mid), 0.5)
                    u_mid = u[h] + sign * min(v, max_speed) * t_mid
                out[h, peak] = v
            continue
        # the grid in road speed: radial_step of radial speed at the middle of the dwell
        step = min(radial_step * (r0 / max(abs(u[h]), 0.5)), 1.0)
        count = int(max_speed / step) + 1
        scores = np.empty(count)
        radial = np.empty(count)
        for k in range(count):
            v = k * step
            scores[k] = _acquisition_score(u[h], d[h], v, sign, times, psis, weights, k_f, radial_doppler, doppler_var)
            radial[k] = _radial_speed_at(u[h], d[h], v, sign, t_mid)
        for peak in range(n_peaks):
            best = -1
            for k in range(count):
                if best >= 0 and scores[k] <= scores[best]:
                    continue
                free = True
                for q in range(peak):
                    if abs(radial[k] - _radial_speed_at(u[h], d[h], out[h, q], sign, t_mid)) < separation:
                        free = False
                        break
                if free:
                    best = k
            if best < 0:  # fewer distinct peaks than asked: repeat the best
                out[h, peak] = out[h, 0]
                continue
            # refined by the parabola through the peak and its neighbours, kept within half a
            # step of it: a wider move would walk a side lobe's peak up the main lobe's flank
            offset = 0.0
            if 0 < best < count - 1:
                curvature = scores[best - 1] - 2.0 * scores[best] + scores[best + 1]
                if curvature < 0.0:
                    offset = min(max(0.5 * (scores[best - 1] - scores[best + 1]) / curvature, -0.5), 0.5)
            out[h, peak] = min((best + offset) * step, max_speed)


def warm_up() -> None:
    """Run every kernel once on a tiny bank, with the argument types the tracker passes: numba
    compiles on first call (~10 s on a fresh install, then loads its cache in well under a
    second), and a service should pay that at start rather than stall on its first read."""
    n = 2
    x = np.zeros((n, N_STATE))
    x[:, 0], x[:, 1] = 10.0, 5.0
    P = np.tile(np.eye(N_STATE), (n, 1, 1))
    ll = np.zeros(n)
    lane = np.zeros(n, dtype=np.int64)
    offsets = np.array([3.0])
    d = offsets[lane]
    predict_and_report(x, P, ll, 0.03, -1.0, 8.0, True, 5.0, 0.04, 0.01, True, 0.01, 0.02)
    phase_read(x, P, ll, d, np.zeros(n), 150.0, 1.0, 0.04, 1.0, 0.02, True, -60.0, -16.0, 12.0, True, -1.0, -4.0, 0.25)
    prune_rows(x, ll, lane, offsets, lane, 25.0, 1.0, 70.0, 50.0, 4000, 0.03, 0.03, 30.0)
    bank_summary(x, P, ll, lane, offsets, lane, 0, 3.0)
    keep_rows(x, P, lane.copy(), ll, np.arange(n))
    predicted_misfit(x, P, d, np.zeros(n), 0, 150.0, 1.0, 0.04, 1.0)
    speeds = np.zeros((n, 2))
    dwell = np.linspace(0.0, 0.1, 5)
    acquisition_speeds(
        x[:, 0].copy(), d, 1.0, dwell, np.zeros(5), np.ones(5), 150.0, np.zeros(5), 0.0, 0.05, 45.0, 0.4, 0.6,
        np.array([10.0, 20.0]), 0.3, speeds,
    )  # fmt: skip
    ground_kernels.warm_up()  # the two-ray terms of the bank's hypotheses and the stopped-tag solver
