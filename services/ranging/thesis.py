"""Leiker (2019) phase-difference ranging, faithfully: eqs. 2.3-2.11 and the Kalman filter 2.12-2.18.

Readers report phase modulo pi (theta or theta + pi), so the cycle period here is pi rather than
the 2*pi written in eq. 2.3; the thesis's own calibration (eq. 3.1) works modulo pi for the same
reason. With that period, for reads i (now), j and k (earlier, other channels):

    phi_i + pi*n_i = -4*pi*f_i*D_i/c + phi_o(f_i)                                  (2.3)
    D_j = D_i - Delta_ij,  Delta_ij = sum of v_m * dt between j and i               (2.6)
    phi_o(f_i) - phi_o(f_j) = m * (f_i - f_j)                                       (2.7)
    D_i = -(c/(4*pi)) * (phi_i - phi_j + pi*n_ij - m*(f_i - f_j) + 4*pi*f_j*Delta_ij/c) / (f_i - f_j)   (2.9)
    n_ik = [ -4*pi*(f_k*D_k - f_i*D_i)/c + m*(f_k - f_i) - (phi_k - phi_i) ] / pi   (2.10)
    S    = |round(n_ik) - n_ik| + beta * |D_i - moving_average(D)|                  (2.11)

(The sign of eq. 2.9 as printed is absorbed by n running over all integers; we keep the sign
that follows from eq. 2.3 so the three equations stay consistent.) Each read is solved for
several (j, k) pairs and the winners averaged, then smoothed by the 2-state filter of
eqs. 2.12-2.18 (filterpy's KalmanFilter; its update is the covariance form of eq. 2.18's
information form, algebraically the same).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import KalmanFilter

from rfidnav.schemas.messages import RangeQuality
from rfidnav.schemas.rf_bands import SPEED_OF_LIGHT_MPS as C
from rfidnav.services.ranging.model import MotionPrior
from rfidnav.services.ranging.ranger import Estimate, PhaseRead, ReadContext

PHASE_PERIOD = math.pi


@dataclass(frozen=True)
class ThesisParams:
    max_range_m: float = 60.0
    beta: float = 0.05  # cost per metre of distance from the moving average (eq. 2.11)
    moving_average_length: int = 10
    pairs: int = 5  # (j, k) pairs solved and averaged per read
    # The thesis checks each n_ij candidate against one third read k. With 50 channels and a
    # 60 m search the candidate grid has aliases a single k cannot separate under 0.1 rad noise
    # (measured: 4 of 10 static runs at 2 m lock on an alias), so each candidate is checked
    # against the two best-separating k; set 1 for the literal thesis algorithm.
    checks_per_pair: int = 2
    min_channel_separation_hz: float = 1.0e6
    target_separation_hz: float = 8.0e6
    history_s: float = 4.0
    offset_slope_rad_per_hz: float = 0.0  # m of eq. 2.7, from calibration
    min_channels: int = 6  # distinct channels before the first estimate: early guesses anchor the average
    process_noise: float = 0.5  # sigma_w of eq. 2.14, m/s per sqrt(s)
    range_noise_m: float = 0.5  # sigma_z1 of eq. 2.16
    velocity_noise_mps: float = 0.3  # sigma_z2 of eq. 2.16


@dataclass
class _Read:
    time_s: float
    frequency_hz: float
    phase_rad: float
    displacement_m: float  # cumulative radial displacement since the first read (eq. 2.6)


@dataclass
class ThesisResult:
    raw_range_m: float | None
    range_m: float
    sigma_m: float
    range_rate_mps: float
    pairs_used: int
    warming_up: bool


def radial_velocity(
    motion: MotionPrior, time_s: float, range_m: float | None, max_range_m: float
) -> tuple[float, float] | None:
    """(v_r, sigma) projected from the injected road speed, or None without one: the thesis
    needs the radial velocity itself, v_r = -v * sqrt(1 - d_perp^2 / r^2) on the approach."""
    if motion.speed_mps is None:
        return None
    if motion.speed_mps == 0.0:
        return 0.0, motion.speed_sigma_mps  # standstill is reported until the vehicle moves again
    d_perp = sum(motion.lane_offsets_m) / len(motion.lane_offsets_m)
    r = range_m if range_m is not None else max_range_m
    along = math.sqrt(max(0.0, 1.0 - (d_perp / max(r, d_perp)) ** 2))
    age = max(time_s - (motion.speed_time_s or time_s), 0.0)
    sigma = math.hypot(motion.speed_sigma_mps * along, 2.0 * age)  # up to 2 m/s^2 since the report
    return motion.radial_sign * motion.speed_mps * along, sigma


@dataclass
class ThesisRanger:
    params: ThesisParams = field(default_factory=ThesisParams)
    ok_without_velocity = False  # without the injected velocity the displacement chain is a guess
    _history: deque = field(default_factory=deque, init=False)
    _recent: deque = field(default_factory=deque, init=False)
    _kf: KalmanFilter | None = field(default=None, init=False)
    _last_velocity: float = field(default=0.0, init=False)
    _kf_time: float = field(default=0.0, init=False)

    @property
    def last_range_m(self) -> float | None:
        return None if self._kf is None else float(self._kf.x[0])

    def estimate(self, read: PhaseRead, context: ReadContext) -> Estimate | None:
        radial = radial_velocity(context.motion, read.time_s, self.last_range_m, context.max_range_m)
        result = self.update(read.time_s, read.frequency_hz, read.phase_rad, radial[0] if radial else 0.0)
        if result is None:
            return None
        flags = ((RangeQuality.WARMING_UP,) if result.warming_up else ()) + (
            (RangeQuality.COASTING,) if result.raw_range_m is None else ()
        )
        return Estimate(
            range_m=result.range_m,
            sigma_m=result.sigma_m,
            range_rate_mps=result.range_rate_mps,
            reads_used=result.pairs_used,
            flags=flags,
            used_velocity=radial is not None,
            raw_range_m=result.raw_range_m,
        )

    def update(
        self, time_s: float, frequency_hz: float, phase_rad: float, radial_velocity_mps: float
    ) -> ThesisResult | None:
        p = self.params
        phase = phase_rad % PHASE_PERIOD
        if self._history:
            last = self._history[-1]
            displacement = last.displacement_m + self._last_velocity * (time_s - last.time_s)
        else:
            displacement = 0.0
        self._last_velocity = radial_velocity_mps
        read = _Read(time_s, frequency_hz, phase, displacement)
        while self._history and time_s - self._history[0].time_s > p.history_s:
            self._history.popleft()
        raw = self._solve(read)
        self._history.append(read)
        if raw is not None:
            self._recent.append(raw[0])
            while len(self._recent) > p.moving_average_length:
                self._recent.popleft()
        return self._filter(time_s, raw, radial_velocity_mps)

    # -- eqs. 2.3-2.11 -------------------------------------------------------------------------
    def _latest_per_channel(self, exclude_hz: float) -> list[_Read]:
        latest: dict[float, _Read] = {}
        for r in self._history:
            if abs(r.frequency_hz - exclude_hz) >= self.params.min_channel_separation_hz:
                latest[r.frequency_hz] = r
        return list(latest.values())

    def _solve(self, i: _Read) -> tuple[float, int] | None:
        p = self.params
        others = self._latest_per_channel(i.frequency_hz)
        if len(others) + 1 < p.min_channels:
            return None
        # j: channels near the target separation (a coarse candidate grid has few aliases within
        # the read range, a fine one is less noisy); k: the channel whose integer check best
        # separates every candidate of that grid (the thesis leaves both choices open).
        others.sort(key=lambda r: abs(abs(r.frequency_hz - i.frequency_hz) - p.target_separation_hz))
        average = float(np.mean(self._recent)) if self._recent else None
        estimates = []
        for j in others[: p.pairs]:
            ks = self._pick_k(i, j, others)
            if not ks:
                continue
            best = self._best_candidate(i, j, ks, average)
            if best is not None:
                estimates.append(best)
        if not estimates:
            return None
        return float(np.mean(estimates)), len(estimates)

    def _pick_k(self, i: _Read, j: _Read, others: list[_Read]) -> list[_Read]:
        dij = j.frequency_hz - i.frequency_hz
        candidates = max(int(self.params.max_range_m * 4 * abs(dij) / C) + 1, 2)
        steps = np.arange(1, candidates + 1)
        scored = []
        for k in others:
            if k is j:
                continue
            shifts = steps * (k.frequency_hz - i.frequency_hz) / dij
            scored.append((float(np.min(np.abs(shifts - np.round(shifts)))), id(k), k))
        scored.sort(key=lambda x: -x[0])
        return [k for _, _, k in scored[: self.params.checks_per_pair]]

    def _best_candidate(self, i: _Read, j: _Read, ks: list[_Read], average: float | None) -> float | None:
        p = self.params
        m = p.offset_slope_rad_per_hz
        dfij = i.frequency_hz - j.frequency_hz
        delta_ij = i.displacement_m - j.displacement_m
        # D_i = a + b*n  (eq. 2.9 rearranged), so the candidates for D in [0, max] are a range of n
        base = i.phase_rad - j.phase_rad - m * dfij + 4 * math.pi * j.frequency_hz * delta_ij / C
        scale = -C / (4 * math.pi * dfij)
        a, b = scale * base, scale * PHASE_PERIOD
        n_lo, n_hi = sorted(((0.0 - a) / b, (p.max_range_m - a) / b))
        ns = np.arange(math.ceil(n_lo), math.floor(n_hi) + 1)
        if ns.size == 0:
            return None
        d_i = a + b * ns
        cost = np.zeros_like(d_i)
        for k in ks:
            d_k = d_i - (i.displacement_m - k.displacement_m)
            n_ik = (
                -4 * math.pi * (k.frequency_hz * d_k - i.frequency_hz * d_i) / C
                + m * (k.frequency_hz - i.frequency_hz)
                - (k.phase_rad - i.phase_rad)
            ) / PHASE_PERIOD
            cost += np.abs(np.round(n_ik) - n_ik)
        if average is not None:
            cost = cost + p.beta * np.abs(d_i - average)
        return float(d_i[int(np.argmin(cost))])

    # -- eqs. 2.12-2.18 ------------------------------------------------------------------------
    def _filter(self, time_s: float, raw: tuple[float, int] | None, radial_velocity: float) -> ThesisResult | None:
        p = self.params
        if raw is None and self._kf is None:
            return None
        if self._kf is None:
            assert raw is not None  # (returned above otherwise)
            kf = KalmanFilter(dim_x=2, dim_z=2)
            kf.x = np.array([raw[0], radial_velocity])
            kf.P = np.diag([p.range_noise_m**2 * 4, p.velocity_noise_mps**2])
            kf.H = np.eye(2)
            kf.R = np.diag([p.range_noise_m**2, p.velocity_noise_mps**2])
            self._kf, self._kf_time = kf, time_s
        else:
            kf = self._kf
            dt = max(time_s - self._kf_time, 0.0)
            self._kf_time = time_s
            kf.F = np.array([[1.0, dt], [0.0, 1.0]])
            g = np.array([[0.0], [1.0]])
            kf.Q = g @ g.T * p.process_noise**2 * max(dt, 1e-3)
            kf.predict()
            if raw is not None:
                kf.update(np.array([raw[0], radial_velocity]))
        return ThesisResult(
            raw_range_m=None if raw is None else raw[0],
            range_m=max(float(kf.x[0]), 0.0),
            sigma_m=float(math.sqrt(max(kf.P[0, 0], 1e-6))),
            range_rate_mps=float(kf.x[1]),
            pairs_used=0 if raw is None else raw[1],
            warming_up=len(self._recent) < p.moving_average_length,
        )
