"""Multi-frequency phase ranging: rfidnav's default estimator (``method = "multifreq"``).

Why the thesis method fails on a moving tag: it needs the displacement between reads from an
injected velocity, but the carrier phase moves 4*pi/lambda (~38 rad) per metre, so the
integrated displacement must be right to ~lambda/8 over the whole window. Here the motion comes
from the phase itself and the injected speed is only a prior.

Phase is doubled (psi = 2*phi mod 2*pi), which removes the reader's theta / theta+pi ambiguity
at the cost of halving the unambiguous step to lambda/4. Then:

- a moving tag goes to ``tracker.PhaseTracker``: EKFs in road coordinates on the wrapped phase;
- a stopped tag (its vehicle reports standstill) goes to ``StaticRanger`` here: every read gives
  psi_n - 2*m*f_n = -K*f_n*R + phi0 (mod 2*pi), K = 8*pi/c, with phi0 common to all channels,
  and R is the maximum of the frequency periodogram |sum_n w_n exp(j(psi'_n + K f_n R))| (an FFT
  over the channel grid, refined locally): the maximum-likelihood estimate, which reaches the
  Cramer-Rao bound at good SNR. No chain, nothing to drift (a zero-velocity update).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from schemas.rf_bands import SPEED_OF_LIGHT_MPS as C
from services.ranging.multipath import GroundPath

if TYPE_CHECKING:
    from services.ranging.tracker import PhaseTracker

K = 8 * math.pi / C  # doubled phase per metre per hertz
TWO_PI = 2 * math.pi
FFT_SIZE = 4096


def crlb_range_variance(frequencies_hz: np.ndarray, phase_sigmas_rad: np.ndarray,
                        ground: GroundPath | None = None, range_m: float | None = None,
                        channel_jitter_rad: float = 0.0) -> float:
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
    w = 1.0 / np.square(np.asarray(phase_sigmas_rad, dtype=float))
    if f.size < 2:
        return math.inf
    channels, inverse = np.unique(f, return_inverse=True)
    info_per_channel = np.bincount(inverse, weights=w, minlength=channels.size)  # sum 1/sigma^2 (reported)
    w_psi = 1.0 / (4.0 * (channel_jitter_rad ** 2 + 1.0 / info_per_channel))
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


def crlb_moving_range_variance(times_s: np.ndarray, frequencies_hz: np.ndarray, phase_sigmas_rad: np.ndarray,
                               along_m: np.ndarray, lane_offset_m: float, at_s: np.ndarray,
                               speed_prior_sigma_mps: float | None, channel_jitter_rad: float = 0.0,
                               ground: GroundPath | None = None, *, acceleration_sigma_mps2: float | None = None,
                               acceleration_knot_s: float = 0.5,
                               speed_reports: SpeedReports | None = None) -> np.ndarray:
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
    knots = (np.arange(t[0], t_end + acceleration_knot_s, acceleration_knot_s)
             if acceleration_sigma_mps2 is not None else np.zeros(0))
    use_reports = acceleration_sigma_mps2 is not None and speed_reports is not None
    first_knot = 3
    scale_index = first_knot + knots.size
    first_channel = scale_index + (1 if use_reports else 0)
    n_par = first_channel + (channels.size if jittered else 0)

    def displacement_gradient(at: np.ndarray) -> np.ndarray:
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
        prior[1] = 1.0 / speed_prior_sigma_mps ** 2
    if knots.size:
        prior[first_knot:scale_index] = 1.0 / acceleration_sigma_mps2 ** 2
    if use_reports:
        prior[scale_index] = 1.0 / speed_reports.scale_sigma ** 2
    if jittered:
        prior[first_channel:] = 1.0 / (4.0 * channel_jitter_rad ** 2)
    events = [(float(x), 0, i) for i, x in enumerate(t)]
    if use_reports:
        report_t = np.asarray(speed_reports.times_s, dtype=float)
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
                J += np.outer(grad_v_reports[i], grad_v_reports[i]) / speed_reports.white_sigma_mps ** 2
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


# What the stopped-tag ranger and the moving-tag tracker both assume of reader and tag (the
# ranger hands its own values on to the tracker it builds):
# the random per-channel offset (reported phase) that repeated reads on a channel share;
# Impinj-class readers show a few hundredths of a radian between channels after calibration
CHANNEL_OFFSET_SIGMA_RAD = 0.05
RSSI_AT_1M_DBM = -16.0  # coarse RSSI ranging: P(r) = P1 - 40 log10 r


@dataclass(frozen=True)
class MultiFreqParams:
    phase_sigma_rad: float = 0.1  # at good signal
    good_signal_dbm: float = -65.0  # below it phase noise grows as 1/amplitude
    max_phase_sigma_rad: float = 1.0
    channel_offset_sigma_rad: float = CHANNEL_OFFSET_SIGMA_RAD
    max_window_s: float = 20.0  # a stopped tag's reads kept for the periodogram
    min_interval_s: float = 0.05  # a stopped tag is solved again at most at 20 Hz
    min_channels: int = 3
    offset_slope_rad_per_hz: float = 0.0  # calibrated m of phi_o(f) = m f + b
    rssi_at_1m_dbm: float = RSSI_AT_1M_DBM
    rssi_sigma_db: float = 6.0
    ground: GroundPath | None = None  # calibrated two-ray ground reflection (None: free space)


def phase_sigma(params: MultiFreqParams, rssi_dbm: float | None) -> float:
    """Reported-phase noise for a read of this RSSI (grows as 1/amplitude below good signal)."""
    if rssi_dbm is None:
        return params.phase_sigma_rad
    sigma = params.phase_sigma_rad * 10 ** ((params.good_signal_dbm - rssi_dbm) / 20)
    return min(max(sigma, params.phase_sigma_rad), params.max_phase_sigma_rad)


@dataclass(frozen=True)
class MotionPrior:
    """What the site and an injected speed say about the tag's motion."""

    speed_mps: float | None  # along-road speed magnitude (None: phase only)
    speed_sigma_mps: float
    radial_sign: float  # -1: approaching the antenna (it faces oncoming traffic)
    lane_offsets_m: tuple[float, ...]  # closest-approach distance for each lane
    speed_time_s: float | None = None  # when the injected speed was measured

    @property
    def stopped(self) -> bool:
        return self.speed_mps == 0.0 and self.speed_sigma_mps <= 0.02


@dataclass
class MultiFreqResult:
    range_m: float
    sigma_m: float
    range_rate_mps: float
    reads_used: int
    channels: int
    warming_up: bool
    ambiguous: bool
    crlb_sigma_m: float
    lane_index: int | None = None  # index into the motion prior's lane offsets
    lane_probability: float | None = None


@dataclass
class StaticRanger:
    """A stopped tag: one frequency periodogram over every read of the window."""

    params: MultiFreqParams = field(default_factory=MultiFreqParams)
    # the window's reads, each as (time, channel, its terms of the channel sums below)
    reads: deque = field(default_factory=deque, init=False)
    # per channel: [frequency, sum w e^{j psi}, sum w, sum w' e^{j psi}, sum w', reads] with w the
    # read's weight 1/sigma^2 and w' that weight with the channel's offset jitter added: the
    # periodogram, the bound and the fit need only these, so a solve costs O(channels), not O(reads)
    _channels: dict = field(default_factory=dict, init=False)
    _rssi: deque = field(default_factory=lambda: deque(maxlen=50), init=False)
    last_range_m: float | None = field(default=None, init=False)
    _last: "MultiFreqResult | None" = field(default=None, init=False)
    _last_time: float = field(default=-math.inf, init=False)

    def phase_sigma(self, rssi_dbm: float | None) -> float:
        return phase_sigma(self.params, rssi_dbm)

    def reset(self) -> None:
        self.reads.clear()
        self._channels.clear()
        self._rssi.clear()
        self._last = None

    def update(self, time_s: float, frequency_hz: float, phase_rad: float, rssi_dbm: float | None,
               range_limits: tuple[float, float] = (0.0, 80.0)) -> MultiFreqResult | None:
        sigma_psi = 2.0 * self.phase_sigma(rssi_dbm)
        w = 1.0 / sigma_psi ** 2
        w_jitter = 1.0 / (sigma_psi ** 2 + 4.0 * self.params.channel_offset_sigma_rad ** 2)
        phasor = complex(math.cos(2.0 * phase_rad), math.sin(2.0 * phase_rad))
        terms = (w * phasor, w, w_jitter * phasor, w_jitter)
        channel = round(frequency_hz / 1e5)
        sums = self._channels.setdefault(channel, [frequency_hz, 0j, 0.0, 0j, 0.0, 0])
        for k, term in enumerate(terms):
            sums[1 + k] += term
        sums[5] += 1
        self.reads.append((time_s, channel, terms))
        if rssi_dbm is not None:
            self._rssi.append(rssi_dbm)
        while self.reads and time_s - self.reads[0][0] > self.params.max_window_s:
            _, old_channel, old_terms = self.reads.popleft()
            sums = self._channels[old_channel]
            sums[5] -= 1
            if sums[5] == 0:
                del self._channels[old_channel]  # (no rounding residue left behind)
            else:
                for k, term in enumerate(old_terms):
                    sums[1 + k] -= term
        last = self._last
        if last is not None and time_s - self._last_time < self.params.min_interval_s:
            # a stopped tag's range does not change between solves: report it at >= 20 Hz
            return MultiFreqResult(**{**last.__dict__, "reads_used": len(self.reads)})
        result = self._solve(range_limits)
        self._last, self._last_time = result, time_s
        return result

    def _solve(self, range_limits: tuple[float, float]) -> MultiFreqResult | None:
        sums = [self._channels[key] for key in sorted(self._channels)]
        f = np.array([c[0] for c in sums])
        slope = np.exp(-2j * self.params.offset_slope_rad_per_hz * f)  # the calibrated offset slope
        z = np.array([c[1] for c in sums]) * slope
        w = np.array([c[2] for c in sums])
        z_jitter = np.array([c[3] for c in sums]) * slope
        w_jitter = float(sum(c[4] for c in sums))
        reads = len(self.reads)
        peak = channel_periodogram_peak(f, z, range_limits[0], range_limits[1], self._log_prior, self.params.ground)
        r0, ambiguous, plateau_m = peak
        if r0 is None:
            return None
        self.last_range_m = r0
        crlb = crlb_range_variance(f, 1.0 / np.sqrt(w) / 2.0, self.params.ground, r0,
                                   self.params.channel_offset_sigma_rad)
        # Honest sigma: the bound, scaled by how well the reads fit the one range: chi-square of
        # the residual angles (2 - 2 cos, ~angle^2, from the channel sums), each read weighted
        # with its channel's offset jitter added, as the bound counts it.
        model = K * f * r0
        if self.params.ground is not None:
            model = model - self.params.ground.doubled_phase(f, r0)
        coherent = abs(complex(np.sum(z_jitter * np.exp(1j * model))))
        chi2 = 2.0 * max(w_jitter - coherent, 0.0) / max(reads - 2, 1)
        var = crlb * max(chi2, 1.0) if math.isfinite(crlb) else 1e4  # one channel: no range yet
        var = max(var, plateau_m ** 2)  # a two-ray plateau is wider than the local bound
        warming = f.size < self.params.min_channels
        if warming or ambiguous:
            var = max(var, 1.0)
        return MultiFreqResult(range_m=max(r0, 0.0), sigma_m=math.sqrt(var), range_rate_mps=0.0,
                               reads_used=reads, channels=f.size, warming_up=warming, ambiguous=ambiguous,
                               crlb_sigma_m=math.sqrt(crlb) if math.isfinite(crlb) else 100.0)

    def _log_prior(self, ranges: np.ndarray) -> np.ndarray:
        """Coarse RSSI ranging as soft evidence, to break near-ties between periodogram lobes."""
        if not self._rssi:
            return np.zeros_like(ranges)
        mean = sum(self._rssi) / len(self._rssi)
        model = self.params.rssi_at_1m_dbm - 40 * np.log10(np.maximum(ranges, 0.5))
        return -0.5 * ((mean - model) / self.params.rssi_sigma_db) ** 2


class Peak(NamedTuple):
    range_m: float | None
    ambiguous: bool
    spread_m: float = 0.0  # posterior 1-sigma over the refinement window (two-ray model only)


def periodogram_peak(f: np.ndarray, residual: np.ndarray, w: np.ndarray, lo: float, hi: float,
                     log_prior=None, ground: GroundPath | None = None) -> Peak:
    """argmax over R in [lo, hi] of |sum w exp(j(residual + K f R))| + log_prior(R), and whether
    it is ambiguous. With w = 1/sigma^2, the modulus is the phase log-likelihood profiled over
    the common offset phi0, so a log-prior adds to it directly. With a ``ground`` path the final
    refinement fits the two-ray model (the reflection's phase subtracted at each candidate R):
    the coarse peak is then biased by up to ~0.3 m, so the refinement looks further."""
    # one phasor per channel: every later step costs O(channels), not O(reads)
    f, inverse = np.unique(f, return_inverse=True)
    z = np.zeros(f.size, dtype=complex)
    np.add.at(z, inverse, w * np.exp(1j * residual))
    return channel_periodogram_peak(f, z, lo, hi, log_prior, ground)


def channel_periodogram_peak(f: np.ndarray, z: np.ndarray, lo: float, hi: float, log_prior=None,
                             ground: GroundPath | None = None) -> Peak:
    """``periodogram_peak`` from per-channel sums: ``f`` the distinct channel frequencies, ``z``
    each channel's sum of w exp(j residual)."""
    lo = max(lo, -5.0)
    if hi <= lo or f.size == 0:
        return Peak(None, True)
    f0 = float(f.min())
    step = 0.5e6
    index = np.round((f - f0) / step)
    if np.all(np.abs((f - f0) / step - index) < 1e-3) and index.max() < FFT_SIZE // 4:
        grid_z = np.zeros(FFT_SIZE, dtype=complex)
        np.add.at(grid_z, index.astype(int), z)
        spectrum = np.abs(np.fft.ifft(grid_z)) * FFT_SIZE
        # bin m <-> u = m / N cycles per channel index, R = u * c / (4 * step)
        r_bins = np.arange(FFT_SIZE) * C / (4 * step * FFT_SIZE)
        unambiguous = C / (4 * step)
        r_bins = np.concatenate([r_bins - unambiguous, r_bins])
        spectrum = np.concatenate([spectrum, spectrum])
    else:
        r_bins = np.arange(lo, hi, 0.02)
        spectrum = np.abs(np.exp(1j * K * np.outer(r_bins, f)) @ z)
    inside = (r_bins >= lo) & (r_bins <= hi)
    if not np.any(inside):
        return Peak(None, True)
    rb, sp = r_bins[inside], spectrum[inside]
    if log_prior is not None:
        sp = sp + log_prior(rb)
    best = int(np.argmax(sp))
    coarse = float(rb[best])
    # main lobe half-width ~ c / (4 * frequency span); second peak outside it signals ambiguity
    span = max(float(f.max() - f.min()), step)
    lobe = C / (4 * span)
    outside = np.abs(rb - coarse) > lobe
    # ambiguous when another lobe is within 3 log-likelihood units of the best
    ambiguous = bool(np.any(outside) and sp[outside].max() > sp[best] - 3.0)
    if ground is not None and ground.active:
        # Near the antenna the reflection's phase turns with range fast enough that the apparent
        # range R + b(R) folds (db/dR ~ 1.6 at 2 m for Gamma = -0.3, 1.2 m heights): a plateau of
        # ranges ~0.5 m wide explains the phases almost equally. The posterior mean over the
        # plateau (flat prior) is then the estimate that errs least; on a sharp peak it is the ML.
        fine = np.linspace(coarse - 0.4, coarse + 0.4, 81)
        model = K * np.outer(fine, f) - ground.doubled_phase(f[None, :], fine[:, None])
        log_like = np.abs(np.exp(1j * model) @ z)
        weight = np.exp(log_like - log_like.max())
        weight /= weight.sum()
        mean = float(weight @ fine)
        return Peak(mean, ambiguous, math.sqrt(max(float(weight @ (fine - mean) ** 2), 0.0)))
    fine = np.linspace(coarse - 0.05, coarse + 0.05, 41)
    fine_power = np.abs(np.exp(1j * K * np.outer(fine, f)) @ z)
    i = int(np.argmax(fine_power))
    if 0 < i < len(fine) - 1:
        a, b, c = fine_power[i - 1], fine_power[i], fine_power[i + 1]
        denom = a - 2 * b + c
        offset = 0.5 * (a - c) / denom if denom != 0 else 0.0
        return Peak(float(fine[i] + offset * (fine[1] - fine[0])), ambiguous)
    return Peak(float(fine[i]), ambiguous)


@dataclass
class MultiFreqEstimator:
    """rfidnav's default ranging: a stopped tag gets the zero-velocity periodogram of
    ``StaticRanger``; a moving one the road-coordinate EKF bank of ``tracker.PhaseTracker``."""

    params: MultiFreqParams = field(default_factory=MultiFreqParams)
    static: StaticRanger = field(init=False)
    tracker: "PhaseTracker | None" = field(default=None, init=False)

    def __post_init__(self) -> None:
        self.static = StaticRanger(self.params)

    @property
    def last_range_m(self) -> float | None:
        if self.tracker is not None and self.tracker.x is not None:
            return self.tracker._result().range_m
        return self.static.last_range_m

    def update(self, time_s: float, frequency_hz: float, phase_rad: float, rssi_dbm: float | None,
               motion: MotionPrior, range_limits: tuple[float, float],
               doppler_hz: float | None = None) -> MultiFreqResult | None:
        from services.ranging.tracker import PhaseTracker, TrackerParams

        if motion.stopped:
            self.tracker = None
            return self.static.update(time_s, frequency_hz, phase_rad, rssi_dbm, range_limits)
        self.static.reset()  # the tag moves: the stopped tag's reads belong to another range
        if self.tracker is None:
            self.tracker = PhaseTracker(motion.lane_offsets_m, motion.radial_sign < 0, range_limits,
                                        TrackerParams(offset_slope_rad_per_hz=self.params.offset_slope_rad_per_hz,
                                                      rssi_at_1m_dbm=self.params.rssi_at_1m_dbm,
                                                      channel_offset_sigma_rad=self.params.channel_offset_sigma_rad,
                                                      ground=self.params.ground))
        speed = None if motion.speed_mps is None else (motion.speed_mps, motion.speed_sigma_mps)
        result = self.tracker.update(time_s, frequency_hz, phase_rad, self.static.phase_sigma(rssi_dbm), speed,
                                     motion.speed_time_s, rssi_dbm, doppler_hz)
        if result is None:
            return None
        channels = len(self.tracker.channels)
        return MultiFreqResult(range_m=result.range_m, sigma_m=result.sigma_m, range_rate_mps=result.range_rate_mps,
                               reads_used=self.tracker.reads, channels=channels, warming_up=channels < 3,
                               ambiguous=result.ambiguous, crlb_sigma_m=result.sigma_m,
                               lane_index=result.lane_index, lane_probability=result.lane_probability)
