"""Cramer-Rao bounds on range: a stopped tag (offset unknown) and a passing tag (position, speed,
offset and a smooth acceleration unknown). The benchmark's bound column and the stopped-tag
solver's honest sigma rest on these."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rfidnav.services.ranging.model import K
from rfidnav.services.ranging.multipath import GroundPath


def crlb_range_variance(
    frequencies_hz: np.ndarray,
    phase_sigmas_rad: np.ndarray,
    ground: GroundPath | None = None,
    range_m: float | None = None,
    channel_jitter_rad: float = 0.0,
) -> float:
    """Cramer-Rao bound on range variance from reads at these frequencies, given each read's
    reported-phase noise sigma_phi (radians, not doubled).

    For psi = -K f R + phi0 + noise (doubled phase, sigma 2*sigma_phi) with phi0 unknown:
    var(R) >= (c / (4 pi))^2 / sum_n (f_n - fbar_w)^2 / sigma_n^2   (fbar_w: 1/sigma^2-weighted mean).
    With a two-ray ``ground`` path (and the true ``range_m``), the derivative of the model phase
    d psi_n / dR = -K f_n + d mp(f_n, R) / dR replaces -K f_n. With ``channel_jitter_rad``, each
    channel also carries a random offset of that sigma that repeated reads on the channel do not
    average away: the reads of a channel then count as one measurement of variance
    4 (jitter^2 + 1 / sum 1/sigma_n^2).
    """
    f = np.asarray(frequencies_hz, dtype=float)
    if f.size < 2:
        return math.inf
    per_channel = channel_set(f, np.asarray(phase_sigmas_rad, dtype=float), range_m)
    channels = per_channel.frequencies_hz
    w_psi = 1.0 / (4.0 * (channel_jitter_rad**2 + 1.0 / per_channel.information))
    if ground is not None and ground.active and range_m is not None:
        slope = -K * channels + ground.doubled_phase_slope(channels, range_m)
    else:
        slope = -K * channels
    mean = float(np.sum(w_psi * slope) / np.sum(w_psi))
    info = float(np.sum(w_psi * (slope - mean) ** 2))
    return math.inf if info <= 0 else 1.0 / info


@dataclass(frozen=True)
class SpeedReports:
    """Injected speed reports as the pass bound sees them: each measures v(t) (1 + s) plus white
    noise, with s the speedometer's scale error, one value for the whole pass."""

    times_s: np.ndarray
    white_sigma_mps: float
    scale_sigma: float


def crlb_moving_range_variance(
    times_s: np.ndarray,
    frequencies_hz: np.ndarray,
    phase_sigmas_rad: np.ndarray,
    along_m: np.ndarray,
    lane_offset_m: float,
    at_s: np.ndarray,
    speed_prior_sigma_mps: float | None,
    channel_jitter_rad: float = 0.0,
    ground: GroundPath | None = None,
    *,
    acceleration_sigma_mps2: float | None = None,
    acceleration_knot_s: float = 0.5,
    speed_reports: SpeedReports | None = None,
) -> np.ndarray:
    """Cramer-Rao bound on the range variance of a passing tag, at each time of ``at_s`` from
    the reads (and speed reports) before it, with position, speed and the common offset unknown.

    Model: psi_n = -K f_n r(u_n) + phi0 + e_c(n) + noise along the true track ``along_m`` (metres
    from the antenna's foot at each read; its direction of travel gives du/dt), r = sqrt(u^2 + d^2)
    with d = ``lane_offset_m`` known; e_c the channel's random offset (prior sigma
    ``channel_jitter_rad``). The trajectory is u(t) = u_0 + (du/dt) (v_0 (t - t_0) + double
    integral of a), with:

    - ``acceleration_sigma_mps2`` None: a = 0 (constant speed), v_0 with a prior of
      ``speed_prior_sigma_mps`` (None: phase only). Real passes accelerate, so for them this is
      optimistic, most of all near the antenna, where a long constant-speed history pins u;
    - otherwise a unknown, piecewise linear between knots ``acceleration_knot_s`` apart, each knot
      with a prior of ``acceleration_sigma_mps2``: the smooth accelerations of real driving;
      ``speed_reports`` then measure v(t_k) (1 + s) each (else ``speed_prior_sigma_mps`` is a
      prior on v_0 as above).

    The bound for the range at time t_k is grad^T J^-1 grad with grad = (u_k / r_k) du(t_k)/dtheta.
    """
    t = np.asarray(times_s, dtype=float)
    f = np.asarray(frequencies_hz, dtype=float)
    u = np.asarray(along_m, dtype=float)
    w = 1.0 / (4.0 * np.square(np.asarray(phase_sigmas_rad, dtype=float)))  # doubled phase
    out = np.full(len(at_s), math.inf)
    if t.size < 3:
        return out
    direction = 1.0 if u[-1] >= u[0] else -1.0
    r = np.hypot(u, lane_offset_m)
    dpsi_dr = -K * f
    if ground is not None and ground.active:
        dpsi_dr = dpsi_dr + ground.doubled_phase_slope(f, r)
    dpsi_du = dpsi_dr * u / np.maximum(r, 1e-3)
    channels, channel_of = np.unique(np.round(f / 1e5), return_inverse=True)
    jittered = channel_jitter_rad > 0
    # parameters: u_0, v_0, phi0, [acceleration knots], [scale s], [channel offsets]
    t_end = max(float(t[-1]), float(np.max(at_s)))
    knots = (
        np.arange(t[0], t_end + acceleration_knot_s, acceleration_knot_s)
        if acceleration_sigma_mps2 is not None
        else np.zeros(0)
    )
    # the reports count only with the acceleration unknown (a constant-speed pass has no use for them)
    reports = speed_reports if acceleration_sigma_mps2 is not None else None
    use_reports = reports is not None
    first_knot = 3
    scale_index = first_knot + knots.size
    first_channel = scale_index + (1 if use_reports else 0)
    n_par = first_channel + (channels.size if jittered else 0)

    def displacement_gradient(at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """d(along-road displacement)/d(v_0, knots) at times ``at``, and d(speed)/d(...) as well."""
        grad_u = np.zeros((at.size, n_par))
        grad_v = np.zeros((at.size, n_par))
        grad_u[:, 1] = direction * (at - t[0])
        grad_v[:, 1] = 1.0
        if knots.size:
            # hat function j's first and second integrals from t_0, on a fine grid
            step = min(acceleration_knot_s / 20.0, 0.01)
            grid = np.arange(t[0], t_end + 2 * step, step)
            for j, knot in enumerate(knots):
                hat = np.maximum(1.0 - np.abs(grid - knot) / acceleration_knot_s, 0.0)
                first = np.concatenate([[0.0], np.cumsum((hat[1:] + hat[:-1]) / 2 * step)])
                second = np.concatenate([[0.0], np.cumsum((first[1:] + first[:-1]) / 2 * step)])
                grad_v[:, first_knot + j] = np.interp(at, grid, first)
                grad_u[:, first_knot + j] = direction * np.interp(at, grid, second)
        return grad_u, grad_v

    grad_u_reads, _ = displacement_gradient(t)
    G = dpsi_du[:, None] * grad_u_reads
    G[:, 0] = dpsi_du
    G[:, 2] = 1.0
    if jittered:
        G[np.arange(t.size), first_channel + channel_of] = 1.0
    prior = np.zeros(n_par)
    if not use_reports and speed_prior_sigma_mps is not None and speed_prior_sigma_mps > 0:
        prior[1] = 1.0 / speed_prior_sigma_mps**2
    if knots.size and acceleration_sigma_mps2 is not None:
        prior[first_knot:scale_index] = 1.0 / acceleration_sigma_mps2**2
    if reports is not None:
        prior[scale_index] = 1.0 / reports.scale_sigma**2
    if jittered:
        prior[first_channel:] = 1.0 / (4.0 * channel_jitter_rad**2)
    events = [(float(x), 0, i) for i, x in enumerate(t)]
    if reports is not None:
        report_t = np.asarray(reports.times_s, dtype=float)
        report_t = report_t[(report_t >= t[0]) & (report_t <= t_end)]
        _, grad_v_reports = displacement_gradient(report_t)
        # v(t) (1 + s): d/ds = v(t), the speed along the true track
        speed_true = np.abs(np.gradient(u, t))
        grad_v_reports[:, scale_index] = np.interp(report_t, t, speed_true)
        events += [(float(x), 1, i) for i, x in enumerate(report_t)]
    events.sort()
    grad_u_at, _ = displacement_gradient(np.asarray(at_s, dtype=float))
    order = np.argsort(at_s)
    J = np.diag(prior)
    n = reads = 0
    for k in order:
        while n < len(events) and events[n][0] <= at_s[k]:
            _, kind, i = events[n]
            if kind == 0:
                J += w[i] * np.outer(G[i], G[i])
                reads += 1
            else:
                assert reports is not None  # (only they add events of this kind)
                J += np.outer(grad_v_reports[i], grad_v_reports[i]) / reports.white_sigma_mps**2
            n += 1
        if reads < 3:
            continue
        u_k = float(np.interp(at_s[k], t, u))
        r_k = math.hypot(u_k, lane_offset_m)
        grad = grad_u_at[k].copy()
        grad[0] = 1.0
        try:
            var_u = float(grad @ np.linalg.solve(J, grad))
        except np.linalg.LinAlgError:
            continue
        out[k] = (u_k / max(r_k, 1e-3)) ** 2 * var_u
    return out


@dataclass(frozen=True)
class ChannelSet:
    """One static recording as a bound sees it: its distinct channel frequencies, each channel's
    information sum 1/sigma^2 (reported phase), and the tag's range (for the ranged tag: its true
    range, where the bound is taken)."""

    frequencies_hz: np.ndarray
    information: np.ndarray
    range_m: float | None = None


def channel_set(frequencies_hz: np.ndarray, phase_sigmas_rad: np.ndarray, range_m: float | None = None) -> ChannelSet:
    channels, inverse = np.unique(np.asarray(frequencies_hz, dtype=float), return_inverse=True)
    info = np.bincount(inverse, weights=1.0 / np.square(np.asarray(phase_sigmas_rad, dtype=float)))
    return ChannelSet(channels, info, range_m)


# What the estimator assumes of a ground before any recording, as a Gaussian prior on each
# nuisance parameter (the calibration ensemble's span: tag heights 0.3-2 m, Gamma within +-0.9,
# permittivity 1.5-40): it keeps the information matrix invertible where a parameter has no
# effect (a ground too weak to show its height) and the bound is a Bayesian (van Trees) one there.
PRIOR_TAG_HEIGHT_SIGMA_M = 0.4
PRIOR_GAMMA_SIGMA = 0.5
PRIOR_LOG_PERMITTIVITY_SIGMA = 1.0
# the phases are modelled about the band's centre: a frequency-independent part is any c_j, and
# the information matrix stays well conditioned
REFERENCE_FREQUENCY_HZ = 915e6


def crlb_calibrated_static_variance(
    tag: ChannelSet,
    calibration: tuple[ChannelSet, ...],
    antenna_height_m: float,
    tag_height_m: float,
    reflection: float,
    permittivity: float | None,
    channel_jitter_rad: float = 0.0,
) -> float:
    """Cramer-Rao bound on a stopped tag's range when the offset slope, the tag height and the
    ground (a constant Gamma, or a Fresnel ground's permittivity) are unknown too, and known only
    through static calibration recordings at known ranges, as `rfidnav calibrate` learns them.

    Every recording j (the tag's own and each calibration one) has its own common offset c_j; the
    doubled phase of channel n is -K f_n d_j + 2 m f_n + c_j + mp(f_n, d_j; h, ground), with
    noise of variance 4 (jitter^2 + 1 / information) per channel mean, as in
    ``crlb_range_variance``. The parameters are (R, m, h, ground, c_0..c_J); the bound is the
    range's entry of the inverse Fisher information. This is what the phases can say once the
    estimator's own two-ray family is the truth: a ground it cannot fit (rough, lossy, a tilted
    dipole) adds a bias that no bound of this kind shows."""
    sets = (tag, *calibration)
    distances = [s.range_m for s in sets if s.range_m is not None]
    if len(distances) != len(sets):
        raise ValueError("every recording of the bound needs its range (the ranged tag: its true one)")
    fresnel = permittivity is not None
    ground_value = math.log(permittivity) if permittivity is not None else reflection

    def model(index: int, theta: np.ndarray) -> np.ndarray:
        s = sets[index]
        distance = float(theta[0]) if index == 0 else distances[index]
        slope, height, value = theta[1], theta[2], theta[3]
        f = s.frequencies_hz
        centred = f - REFERENCE_FREQUENCY_HZ  # what is constant across the band joins c_j
        ground = GroundPath(
            antenna_height_m, float(height), 0.0 if fresnel else float(value), math.exp(value) if fresnel else None
        )
        mp = ground.doubled_phase(f, distance) if ground.active else np.zeros_like(f)
        return -K * centred * distance + 2.0e-9 * slope * centred + mp

    theta0 = np.array([distances[0], 0.0, tag_height_m, ground_value])
    # central differences: metres, 1e-9 rad/Hz (the slope's unit here), metres, Gamma or log eps
    steps = np.array([1e-4, 1e-3, 1e-4, 1e-4])
    n_params = 4 + len(sets)
    info = np.zeros((n_params, n_params))
    for j, s in enumerate(sets):
        if s.frequencies_hz.size < 2:
            continue
        w = 1.0 / (4.0 * (channel_jitter_rad**2 + 1.0 / s.information))
        jac = np.zeros((s.frequencies_hz.size, n_params))
        for p in range(4):
            if p == 0 and j > 0:
                continue  # a calibration recording's range is known
            delta = np.zeros(4)
            delta[p] = steps[p]
            jac[:, p] = (model(j, theta0 + delta) - model(j, theta0 - delta)) / (2.0 * delta[p])
        jac[:, 4 + j] = 1.0  # this recording's common offset
        info += jac.T @ (w[:, None] * jac)
    info[2, 2] += 1.0 / PRIOR_TAG_HEIGHT_SIGMA_M**2
    info[3, 3] += 1.0 / (PRIOR_LOG_PERMITTIVITY_SIGMA if fresnel else PRIOR_GAMMA_SIGMA) ** 2
    used = [i for i in range(n_params) if info[i, i] > 0]
    if not used or used[0] != 0:
        return math.inf
    try:
        variance = float(np.linalg.inv(info[np.ix_(used, used)])[0, 0])
    except np.linalg.LinAlgError:
        return math.inf
    return variance if variance > 0 else math.inf
