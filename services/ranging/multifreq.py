"""Motion-aware multi-frequency phase ranging: rfidnav's default estimator.

Why the thesis method fails on a moving tag: it needs the displacement between reads from an
injected velocity, but the carrier phase moves 4*pi/lambda (~38 rad) per metre, so the
integrated displacement must be right to ~lambda/8 over the whole window. Here the displacement
comes from the phase itself, and the injected speed is only a prior.

1. Phase is doubled (psi = 2*phi mod 2*pi), which removes the reader's theta / theta+pi ambiguity
   at the cost of halving the unambiguous step to lambda/4.
2. A relative-range chain: a 3-state Kalman filter [r, dr/dt, d2r/dt2] unwraps psi read to read
   within each channel dwell (psi = psi_ref - K*f*(r - r_ref), K = 8*pi/c). At a hop the new
   channel's phase reference is unknown, so the chain is carried across the hop by the motion
   model alone; the prediction variance at each hop accumulates, and the window is trimmed so
   the chain stays coherent (accumulated hop sigma below lambda/16).
3. The absolute range R0 at the chain's origin then solves a static problem: every read gives
   psi_n + K*f_n*r_rel_n - 2*m*f_n = -K*f_n*R0 + phi0 (mod 2*pi), with phi0 common to all
   channels (per-channel offsets cancel only to the extent the calibrated slope m describes them).
   R0 is the maximum of the frequency periodogram |sum_n w_n exp(j(psi'_n + K f_n R))|: an FFT
   over the channel grid, refined locally; this is the maximum-likelihood estimate and reaches
   the Cramer-Rao bound at good SNR.
4. Velocity acquisition: the first dwell's reads are searched over radial speed (a Doppler
   periodogram over the random read times), restricted by the injected speed's prior when there
   is one. With no injected speed the full +-45 m/s span is searched: phase-only ranging.

The radial-speed prior from an along-road speed uses the site geometry (antenna pose, lane
offset, tag height) and the current absolute estimate: v_r = v * (s - s_a) / r.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from schemas.rf_bands import SPEED_OF_LIGHT_MPS as C

K = 8 * math.pi / C  # doubled phase per metre per hertz
TWO_PI = 2 * math.pi
FFT_SIZE = 4096


def wrap(x: float) -> float:
    return (x + math.pi) % TWO_PI - math.pi


def crlb_range_variance(frequencies_hz: np.ndarray, phase_sigmas_rad: np.ndarray) -> float:
    """Cramer-Rao bound on range variance from reads at these frequencies, given each read's
    reported-phase noise sigma_phi (radians, not doubled).

    For psi = -K f R + phi0 + noise (doubled phase, sigma 2*sigma_phi) with phi0 unknown:
    var(R) >= (c / (4 pi))^2 / sum_n (f_n - fbar_w)^2 / sigma_n^2   (fbar_w: 1/sigma^2-weighted mean).
    """
    f = np.asarray(frequencies_hz, dtype=float)
    w = 1.0 / np.square(np.asarray(phase_sigmas_rad, dtype=float))
    if f.size < 2:
        return math.inf
    fbar = float(np.sum(w * f) / np.sum(w))
    spread = float(np.sum(w * (f - fbar) ** 2))
    return math.inf if spread <= 0 else (C / (4 * math.pi)) ** 2 / spread


@dataclass(frozen=True)
class MultiFreqParams:
    phase_sigma_rad: float = 0.1  # at good signal
    good_signal_dbm: float = -65.0  # below it phase noise grows as 1/amplitude
    max_phase_sigma_rad: float = 1.0
    jerk_floor_mps3: float = 3.0  # along-road acceleration changes (stopped tags use no chain)
    relock_after_outliers: int = 3
    max_gap_s: float = 1.0  # a longer silence breaks the chain
    chain_sigma_limit_m: float = 0.33 / 16  # ~lambda/16 at 910 MHz
    max_window_s: float = 20.0
    min_channels: int = 3
    range_max_m: float = 80.0
    gate_sigma: float = 4.0
    acquisition_reads: int = 4
    max_radial_speed_mps: float = 45.0
    ambiguity_ratio: float = 0.85
    offset_slope_rad_per_hz: float = 0.0  # calibrated m of phi_o(f) = m f + b
    rssi_at_1m_dbm: float = -16.0  # coarse RSSI ranging prior: P(r) = P1 - 40 log10 r
    rssi_sigma_db: float = 6.0


@dataclass(frozen=True)
class MotionPrior:
    """What the site and an injected speed say about the tag's motion."""

    speed_mps: float | None  # along-road speed magnitude (None: phase only)
    speed_sigma_mps: float
    radial_sign: float  # -1: approaching the antenna (it faces oncoming traffic)
    lane_offsets_m: tuple[float, ...]  # closest-approach distance for each lane
    speed_time_s: float | None = None  # when the injected speed was measured

    def radial(self, range_m: float, offset_m: float) -> float:
        along = math.sqrt(max(0.0, 1.0 - (offset_m / max(range_m, offset_m)) ** 2))
        return self.radial_sign * (self.speed_mps or 0.0) * along

    @property
    def stopped(self) -> bool:
        return self.speed_mps == 0.0 and self.speed_sigma_mps <= 0.02


@dataclass
class _Read:
    time_s: float
    frequency_hz: float
    psi: float  # doubled phase
    weight: float  # 1 / sigma_psi^2
    r_rel: float  # chain coordinate after the update
    dwell: int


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


@dataclass
class MultiFreqRanger:
    params: MultiFreqParams = field(default_factory=MultiFreqParams)
    x: np.ndarray | None = field(default=None, init=False)  # chain state [r_rel, v_r, a_r]
    P: np.ndarray | None = field(default=None, init=False)
    reads: deque = field(default_factory=deque, init=False)
    hop_variances: deque = field(default_factory=deque, init=False)  # (dwell id, variance added)
    outliers: int = 0
    chain_breaks: int = 0
    _time: float = field(default=0.0, init=False)
    _dwell: int = field(default=-1, init=False)
    _dwell_frequency: float = field(default=0.0, init=False)
    _dwell_ref: tuple[float, float] = field(default=(0.0, 0.0), init=False)  # (psi_ref, r_ref)
    _pending: list[tuple[float, float, float, float]] = field(default_factory=list, init=False)
    _absolute: tuple[float, float, float] | None = field(default=None, init=False)  # (time, range, var)
    _r0: float | None = field(default=None, init=False)
    _last_var: float = field(default=1.0, init=False)
    _absolute_rate: float = field(default=0.0, init=False)
    _static_mode: bool = field(default=False, init=False)
    _motion: MotionPrior | None = field(default=None, init=False)
    _consecutive_outliers: int = field(default=0, init=False)
    _rssi: deque = field(default_factory=lambda: deque(maxlen=200), init=False)

    @property
    def last_range_m(self) -> float | None:
        if self._r0 is not None and self.x is not None:
            return self._r0 + float(self.x[0])
        return self._absolute[1] if self._absolute else None

    # -- noise model -----------------------------------------------------------------------
    def phase_sigma(self, rssi_dbm: float | None) -> float:
        p = self.params
        if rssi_dbm is None:
            return p.phase_sigma_rad
        sigma = p.phase_sigma_rad * 10 ** ((p.good_signal_dbm - rssi_dbm) / 20)
        return min(max(sigma, p.phase_sigma_rad), p.max_phase_sigma_rad)

    # -- public ------------------------------------------------------------------------------
    def update(self, time_s: float, frequency_hz: float, phase_rad: float, rssi_dbm: float | None = None,
               motion: MotionPrior | None = None,
               range_limits: tuple[float, float] = (0.0, 80.0)) -> MultiFreqResult | None:
        """One read. ``motion``: the site geometry and, when injected, the vehicle's speed."""
        psi = (2.0 * phase_rad) % TWO_PI
        sigma_psi = 2.0 * self.phase_sigma(rssi_dbm)
        self._motion = motion
        if rssi_dbm is not None:
            self._rssi.append(rssi_dbm)
        radial_prior = None
        if motion is not None and motion.speed_mps is not None:
            r = self.last_range_m or range_limits[1]
            offsets = motion.lane_offsets_m or (0.0,)
            values = [motion.radial(r, d) for d in offsets]
            spread = (max(values) - min(values)) / 2
            radial_prior = (sum(values) / len(values), math.hypot(motion.speed_sigma_mps, spread))
        if motion is not None and motion.stopped:
            return self._static(time_s, frequency_hz, psi, sigma_psi, range_limits)
        if self._static_mode:
            self._leave_static()
        if self.x is not None and time_s - self._time > self.params.max_gap_s:
            self._break_chain()  # too long to carry the chain across on the motion model
        if self.x is None:
            return self._acquire(time_s, frequency_hz, psi, sigma_psi, radial_prior, range_limits)
        self._step(time_s, frequency_hz, psi, sigma_psi, radial_prior)
        if self.x is None:
            return None
        return self._estimate(range_limits)

    # -- stopped tag: no chain needed ----------------------------------------------------------
    def _static(self, t: float, f: float, psi: float, sigma_psi: float, limits) -> MultiFreqResult | None:
        """Zero-velocity update: a stopped tag's range is the same for every read, so every read
        in the window joins the periodogram directly, with no chain to drift."""
        if not self._static_mode:
            self._break_chain()
            self._absolute = None  # a fresh start: the moving chain's doubt does not carry over
            self._static_mode = True
        self._time = t
        self.x = np.zeros(3)
        self.P = np.diag([1e-10, 1e-10, 1e-10])
        self._dwell += 1 if abs(f - self._dwell_frequency) > 1.0 else 0
        self._dwell_frequency = f
        self.reads.append(_Read(t, f, psi, 1.0 / sigma_psi ** 2, 0.0, self._dwell))
        while self.reads and t - self.reads[0].time_s > self.params.max_window_s:
            self.reads.popleft()
        return self._estimate(limits)

    def _leave_static(self) -> None:
        self._static_mode = False
        self._break_chain()

    # -- chain ---------------------------------------------------------------------------------
    def _break_chain(self) -> None:
        if self._r0 is not None and self.x is not None:
            self._absolute = (self._time, self._r0 + float(self.x[0]), max(self._last_var, 1e-4))
            self._absolute_rate = float(self.x[1])
        self.x = self.P = None
        self.reads.clear()
        self.hop_variances.clear()
        self._pending.clear()
        self._r0 = None
        self.chain_breaks += 1

    def _acquire(self, t: float, f: float, psi: float, sigma_psi: float, prior, limits) -> MultiFreqResult | None:
        """Collect the first reads on one channel, then pick the radial speed that makes them coherent."""
        if self._pending and abs(self._pending[0][1] - f) > 1.0:
            self._pending.clear()  # hopped before enough reads: start again on this channel
        self._pending.append((t, f, psi, sigma_psi))
        span = t - self._pending[0][0]
        if len(self._pending) < self.params.acquisition_reads or span < 0.05:
            return None
        times = np.array([p[0] for p in self._pending]) - self._pending[0][0]
        psis = np.array([p[2] for p in self._pending])
        weights = 1.0 / np.square([p[3] for p in self._pending])
        vmax = self.params.max_radial_speed_mps
        if prior is not None:
            lo, hi = prior[0] - 4 * prior[1] - 0.3, prior[0] + 4 * prior[1] + 0.3
        else:
            lo, hi = -vmax, vmax
        grid = np.arange(lo, hi, 0.02)
        # psi_n - psi_0 = -K f v t_n (mod 2 pi): the coherent sum peaks at the true v
        phasors = weights[None, :] * np.exp(1j * (psis[None, :] + K * f * grid[:, None] * times[None, :]))
        power = np.abs(phasors.sum(axis=1))
        v0 = float(grid[int(np.argmax(power))])
        t0 = self._pending[0][0]
        pending, self._pending = self._pending, []
        self.x = np.array([0.0, v0, 0.0])
        self.P = np.diag([1e-8, 0.05 ** 2, 2.0 ** 2])
        self._time = t0
        self._dwell += 1
        self._dwell_frequency = f
        self._dwell_ref = (pending[0][2], 0.0)
        self.reads.append(_Read(t0, f, pending[0][2], 1 / pending[0][3] ** 2, 0.0, self._dwell))
        result = None
        for (tn, fn, psin, sn) in pending[1:]:
            self._step(tn, fn, psin, sn, prior)
            if self.x is None:
                return None  # lost the lock while replaying: acquisition starts over
            result = self._estimate(limits)
        return result

    def _predict(self, dt: float) -> None:
        F = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        v = abs(float(self.x[1]))
        r = max(self._current_range(), 2.0)
        jerk = self.params.jerk_floor_mps3 + v ** 3 / r ** 2  # geometric jerk of a straight pass
        G = np.array([[dt ** 3 / 6], [dt ** 2 / 2], [dt]])
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + (G @ G.T) * jerk ** 2

    def _current_range(self) -> float:
        if self._r0 is not None and self.x is not None:
            return self._r0 + float(self.x[0])
        return self._absolute[1] if self._absolute else 30.0

    def _step(self, t: float, f: float, psi: float, sigma_psi: float, prior) -> None:
        dt = max(t - self._time, 0.0)
        self._time = t
        self._predict(dt)
        if prior is not None:  # the injected speed keeps the chain honest through noise, weakly
            self._scalar_update(np.array([0.0, 1.0, 0.0]), prior[0] - float(self.x[1]), (3 * prior[1]) ** 2)
        lost_lock = float(self.P[0, 0]) > (self.params.chain_sigma_limit_m * 2) ** 2
        if abs(f - self._dwell_frequency) > 1.0 or lost_lock:
            # New channel (or a silence too long to unwrap across): its phase reference is
            # unknown, so carry the chain across on the motion model and count the doubt.
            self._dwell += 1
            self._dwell_frequency = f
            self._dwell_ref = (psi, float(self.x[0]))
            self.hop_variances.append((self._dwell, float(self.P[0, 0])))
            # The chain coordinate is re-anchored at this read: its doubt so far is booked as a
            # hop variance, and the filter carries on relative to the new reference.
            self.P[0, :] = 0.0
            self.P[:, 0] = 0.0
            self.P[0, 0] = 1e-10
        else:
            psi_ref, r_ref = self._dwell_ref
            predicted = psi_ref - K * f * (float(self.x[0]) - r_ref)
            innovation = wrap(psi - predicted)
            H = np.array([-K * f, 0.0, 0.0])
            s = float(H @ self.P @ H) + sigma_psi ** 2
            if innovation ** 2 > (self.params.gate_sigma ** 2) * s:
                self.outliers += 1
                self._consecutive_outliers += 1
                if self._consecutive_outliers >= self.params.relock_after_outliers:
                    self._break_chain()  # lost the phase: acquire the speed again
                return
            self._consecutive_outliers = 0
            self._scalar_update(H, innovation, sigma_psi ** 2)
        self.reads.append(_Read(t, f, psi, 1.0 / sigma_psi ** 2, float(self.x[0]), self._dwell))
        self._trim()

    def _scalar_update(self, H: np.ndarray, innovation: float, r_var: float) -> None:
        s = float(H @ self.P @ H) + r_var
        k = (self.P @ H) / s
        self.x = self.x + k * innovation
        self.P = self.P - np.outer(k, H @ self.P)

    def _trim(self) -> None:
        p = self.params
        limit = p.chain_sigma_limit_m ** 2
        while self.hop_variances and (sum(v for _, v in self.hop_variances) > limit
                                      or self._time - self.reads[0].time_s > p.max_window_s):
            first_dwell, _ = self.hop_variances.popleft()
            while self.reads and self.reads[0].dwell < first_dwell:
                self.reads.popleft()
        while self.reads and self._time - self.reads[0].time_s > p.max_window_s:
            self.reads.popleft()

    # -- absolute range -------------------------------------------------------------------------
    def _log_prior(self, ranges: np.ndarray) -> np.ndarray:
        """Soft evidence on the current range besides the phase: coarse RSSI ranging, and the
        consistency of the chain's radial speed with the injected speed through the geometry."""
        p = self.params
        r = np.maximum(ranges, 0.5)
        out = np.zeros_like(r)
        if self._rssi:
            recent = list(self._rssi)[-20:]
            mean = sum(recent) / len(recent)
            out -= 0.5 * ((mean - (p.rssi_at_1m_dbm - 40 * np.log10(r))) / p.rssi_sigma_db) ** 2
        m = self._motion
        if m is not None and m.speed_mps and self.x is not None and not self._static_mode:
            v_r = float(self.x[1])
            sigma = math.hypot(m.speed_sigma_mps, 0.02)
            penalties = []
            for d in m.lane_offsets_m or (0.0,):
                along = np.sqrt(np.maximum(0.0, 1.0 - (d / np.maximum(r, d)) ** 2))
                penalties.append(0.5 * ((v_r - m.radial_sign * m.speed_mps * along) / sigma) ** 2)
            out -= np.min(penalties, axis=0)
        return out

    def _estimate(self, limits: tuple[float, float]) -> MultiFreqResult | None:
        reads = list(self.reads)
        if not reads:
            return None
        f = np.array([r.frequency_hz for r in reads])
        w = np.array([r.weight for r in reads])
        residual = np.array([r.psi for r in reads]) + K * f * np.array([r.r_rel for r in reads]) \
            - 2 * self.params.offset_slope_rad_per_hz * f
        channels = np.unique(np.round(f / 1e5))
        r_now_rel = float(self.x[0])
        lo, hi = limits
        if self._absolute is not None:  # continuity with the chain before the last break
            t_abs, r_abs, var_abs = self._absolute
            dt = self._time - t_abs
            predicted = r_abs + self._absolute_rate * dt
            spread = 3 * math.sqrt(var_abs + (1.0 * dt) ** 2) + 0.5
            lo, hi = max(lo, predicted - spread), min(hi, predicted + spread)
        r0, ambiguous = periodogram_peak(f, residual, w, lo - r_now_rel, hi - r_now_rel,
                                         lambda r0s: self._log_prior(r0s + r_now_rel))
        if r0 is None:
            return None
        self._r0 = r0
        crlb = crlb_range_variance(f, 1.0 / np.sqrt(w) / 2.0)
        # Honest sigma: the bound, scaled by how well the residuals fit, plus the chain's own doubt.
        fit = residual + K * f * r0
        phasor = np.sum(w * np.exp(1j * fit))
        spread = np.angle(np.exp(1j * (fit - np.angle(phasor))))
        chi2 = float(np.sum(w * spread ** 2) / max(len(reads) - 2, 1))
        hop_var = sum(v for _, v in self.hop_variances)
        var = crlb * max(chi2, 1.0) + hop_var + float(self.P[0, 0])
        warming = len(channels) < self.params.min_channels
        if not math.isfinite(var):
            var = 1e4  # one channel: no absolute range information yet
        if warming or ambiguous:
            var = max(var, 1.0)
        self._last_var = var
        return MultiFreqResult(range_m=max(r0 + r_now_rel, 0.0), sigma_m=math.sqrt(var),
                               range_rate_mps=float(self.x[1]), reads_used=len(reads), channels=len(channels),
                               warming_up=warming, ambiguous=ambiguous, crlb_sigma_m=math.sqrt(crlb))


def periodogram_peak(f: np.ndarray, residual: np.ndarray, w: np.ndarray, lo: float, hi: float,
                     log_prior=None) -> tuple[float | None, bool]:
    """argmax over R in [lo, hi] of |sum w exp(j(residual + K f R))| + log_prior(R), and whether
    it is ambiguous. With w = 1/sigma^2, the modulus is the phase log-likelihood profiled over
    the common offset phi0, so a log-prior adds to it directly."""
    lo = max(lo, -5.0)
    if hi <= lo:
        return None, True
    z = w * np.exp(1j * residual)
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
        return None, True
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
    fine = np.linspace(coarse - 0.05, coarse + 0.05, 41)
    fine_power = np.abs(np.exp(1j * K * np.outer(fine, f)) @ z)
    i = int(np.argmax(fine_power))
    if 0 < i < len(fine) - 1:
        a, b, c = fine_power[i - 1], fine_power[i], fine_power[i + 1]
        denom = a - 2 * b + c
        offset = 0.5 * (a - c) / denom if denom != 0 else 0.0
        return float(fine[i] + offset * (fine[1] - fine[0])), ambiguous
    return float(fine[i]), ambiguous


@dataclass
class MultiFreqEstimator:
    """rfidnav's default ranging: a stopped tag gets the zero-velocity periodogram of
    ``MultiFreqRanger``; a moving one the road-coordinate EKF bank of ``tracker.PhaseTracker``."""

    params: MultiFreqParams = field(default_factory=MultiFreqParams)
    static: MultiFreqRanger = field(init=False)
    tracker: "PhaseTracker | None" = field(default=None, init=False)

    def __post_init__(self) -> None:
        self.static = MultiFreqRanger(self.params)

    @property
    def last_range_m(self) -> float | None:
        if self.tracker is not None and self.tracker.x is not None:
            return self.tracker._result().range_m
        return self.static.last_range_m

    def update(self, time_s: float, frequency_hz: float, phase_rad: float, rssi_dbm: float | None,
               motion: MotionPrior, range_limits: tuple[float, float]) -> MultiFreqResult | None:
        from services.ranging.tracker import PhaseTracker, TrackerParams

        if motion.stopped:
            self.tracker = None
            return self.static.update(time_s, frequency_hz, phase_rad, rssi_dbm, motion, range_limits)
        if self.tracker is None:
            self.tracker = PhaseTracker(motion.lane_offsets_m, motion.radial_sign < 0, range_limits,
                                        TrackerParams(offset_slope_rad_per_hz=self.params.offset_slope_rad_per_hz,
                                                      rssi_at_1m_dbm=self.params.rssi_at_1m_dbm))
        speed = None if motion.speed_mps is None else (motion.speed_mps, motion.speed_sigma_mps)
        result = self.tracker.update(time_s, frequency_hz, phase_rad, self.static.phase_sigma(rssi_dbm), speed,
                                     motion.speed_time_s, rssi_dbm)
        if result is None:
            return None
        channels = len(self.tracker.channels)
        return MultiFreqResult(range_m=result.range_m, sigma_m=result.sigma_m, range_rate_mps=result.range_rate_mps,
                               reads_used=self.tracker.reads, channels=channels, warming_up=channels < 3,
                               ambiguous=result.ambiguous, crlb_sigma_m=result.sigma_m)
