"""The stopped-tag solver: every read gives psi_n - 2*m*f_n = -K*f_n*R + phi0 (mod 2*pi), with
phi0 common to all channels, and R is the maximum of the frequency periodogram
|sum_n w_n exp(j(psi'_n + K f_n R))| (an FFT over the channel grid, refined locally): the
maximum-likelihood estimate, which reaches the Cramer-Rao bound at good SNR. No chain, nothing
to drift (a zero-velocity update)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from rfidnav.schemas.rf_bands import SPEED_OF_LIGHT_MPS as C
from rfidnav.services.ranging.bounds import crlb_range_variance
from rfidnav.services.ranging.ground_kernels import ensemble_profiles
from rfidnav.services.ranging.model import GroundMember, K, MultiFreqParams, MultiFreqResult, phase_sigma
from rfidnav.services.ranging.multipath import GroundPath

FFT_SIZE = 4096
# a solve over a calibration ensemble tries every member: a parked tag is solved once a second then
ENSEMBLE_INTERVAL_S = 1.0
GROUND_WINDOW_M = 1.5  # the ground bias the coarse (free-space) peak may carry, at least
GROUND_WINDOW_MAX_M = 4.0
GROUND_STEP_M = 0.02
# after a calibration that could not tell ground from slope, a static range's sigma is at least this
# share of the reflection's excess path: |Gamma| / (1 - |Gamma|) for a ground of |Gamma| = 0.5
UNSEPARATED_GROUND_SHARE = 1.0
# Even a calibration that does separate them fits a one-parameter ground, which a real road (and
# the way a tilted tag dipole and a circularly polarized antenna see it) need not follow between
# the recorded distances: on the second physical model's training worlds, calibrated at 3, 5, 7 and
# 12 m, every explanation of one world put a tag at 8 m 0.38 m short with sigma 0.11 m (8 m: 92 %
# of errors within 2 sigma). This share of the reflection's excess path, in quadrature, took every
# distance there to 100 %, for a median sigma of 0.33 m instead of 0.20 m (errors unchanged).
SEPARATED_GROUND_SHARE = 0.5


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
    _last: MultiFreqResult | None = field(default=None, init=False)
    _last_time: float = field(default=-math.inf, init=False)

    def phase_sigma(self, rssi_dbm: float | None) -> float:
        return phase_sigma(self.params, rssi_dbm)

    def reset(self) -> None:
        self.reads.clear()
        self._channels.clear()
        self._rssi.clear()
        self._last = None

    def update(
        self,
        time_s: float,
        frequency_hz: float,
        phase_rad: float,
        rssi_dbm: float | None,
        range_limits: tuple[float, float] = (0.0, 80.0),
    ) -> MultiFreqResult | None:
        sigma_psi = 2.0 * self.phase_sigma(rssi_dbm)
        w = 1.0 / sigma_psi**2
        w_jitter = 1.0 / (sigma_psi**2 + 4.0 * self.params.channel_offset_sigma_rad**2)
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
        interval = self.params.min_interval_s
        if self.params.ground_ensemble:
            interval = max(interval, ENSEMBLE_INTERVAL_S)
        if last is not None and time_s - self._last_time < interval:
            # a stopped tag's range does not change between solves: report it at >= 20 Hz
            return MultiFreqResult(**{**last.__dict__, "reads_used": len(self.reads)})
        result = self._solve(range_limits)
        self._last, self._last_time = result, time_s
        return result

    def _solve(self, range_limits: tuple[float, float]) -> MultiFreqResult | None:
        sums = [self._channels[key] for key in sorted(self._channels)]
        f = np.array([c[0] for c in sums])
        # After a calibration that could not tell its ground from its slope (one distance), every
        # (tag height, ground) explains it with its own slope, and they part ways elsewhere. The
        # free-space slope holds the whole tilt the ground gave at the calibration's distance, so
        # ranging in free space with it is exact there and off elsewhere only by how much the
        # ground's bias changes (which the sigma floor below covers). On the second physical
        # model's training worlds (one recording at 10 m) it gave 0.03-0.34 m RMSE by distance
        # against 0.27-0.59 m for the posterior over the calibration's explanations, whose
        # likelihood a mis-modelled ground flattens (tempered by its chi-square) until the window
        # shape sets the mean: 0.2-0.5 m off at the calibration's own distance.
        # (With recordings at several distances the free-space slope is only their compromise,
        # exact at none of them: there the posterior stays, 0.01 m better on the simulator's worlds.)
        free_slope = self.params.free_space_slope_rad_per_hz if self.params.one_calibration_distance else None
        free_space = free_slope is not None
        offset_slope = self.params.offset_slope_rad_per_hz if free_slope is None else free_slope
        slope = np.exp(-2j * offset_slope * f)  # the calibrated offset slope
        z = np.array([c[1] for c in sums]) * slope
        w = np.array([c[2] for c in sums])
        z_jitter = np.array([c[3] for c in sums]) * slope
        w_jitter = float(sum(c[4] for c in sums))
        reads = len(self.reads)
        # the lobe search weighs each channel as the bound does: its reads share one offset
        # jitter, so a channel's weight saturates at 1 / jitter^2 however many reads it holds
        # (with full read weights six channels of 200 reads made a lobe 26 m off look 3
        # log-likelihood units clear of the truth: ranged 3.6 m for 29.4, flagged ok)
        saturated = 1.0 / (1.0 / w + 4.0 * self.params.channel_offset_sigma_rad**2)
        peak = channel_periodogram_peak(
            f,
            z * (saturated / w),
            range_limits[0],
            range_limits[1],
            self._log_prior,
            None if free_space else self.params.ground,
        )
        r0, ambiguous, plateau_m = peak
        if r0 is None:
            return None
        ground = self.params.ground
        if (ground is None or not ground.active) and self.params.ground_ensemble:
            # the site's tag height fitted no ground, but the calibration's other explanations
            # did: the posterior over them still applies (before, a primary Gamma of exactly 0
            # dropped the whole ensemble, and a tag under a 5.9 m antenna over a wet road was
            # ranged 0.8 m short with sigma 0.25 m)
            ground = max(self.params.ground_ensemble, key=lambda m: m.weight).ground
        if ground is not None and ground.active and not free_space:
            # channel means with their own weight: reads on one channel share its offset jitter,
            # so a channel's weight saturates at 1 / jitter^2 however many reads it holds
            raw_mean = np.array([c[1] for c in sums]) / w
            model_sigma = np.minimum(self.params.ground_model_error * ground.phase_sensitivity(f, r0), math.pi)
            channel_weight = 1.0 / (1.0 / w + 4.0 * self.params.channel_offset_sigma_rad**2 + model_sigma**2)
            members = self.params.ground_ensemble or (GroundMember(ground, self.params.offset_slope_rad_per_hz, 1.0),)
            r0, plateau_m = ground_posterior_range(
                f, raw_mean, channel_weight, r0, members, self.params.posterior_mode_floor
            )
        self.last_range_m = r0
        crlb = crlb_range_variance(
            f, 1.0 / np.sqrt(w) / 2.0, self.params.ground, r0, self.params.channel_offset_sigma_rad
        )
        # Honest sigma: the bound, scaled by how well the reads fit the one range: chi-square of
        # the residual angles (2 - 2 cos, ~angle^2, from the channel sums), each read weighted
        # with its channel's offset jitter added, as the bound counts it.
        model = K * f * r0
        if ground is not None and not free_space:
            model = model - ground.doubled_phase(f, r0)
        coherent = abs(complex(np.sum(z_jitter * np.exp(1j * model))))
        chi2 = 2.0 * max(w_jitter - coherent, 0.0) / max(reads - 2, 1)
        var = crlb * max(chi2, 1.0) if math.isfinite(crlb) else 1e4  # one channel: no range yet
        var = max(var, plateau_m**2)  # a two-ray plateau is wider than the local bound
        if ground is not None and ground.active:
            # what no fit of a one-parameter ground removes: a share of the reflection's reach
            # (as the calibration's explanations see it, weighted: the primary alone may be a
            # poor one that the ensemble outweighs)
            members = self.params.ground_ensemble
            if members:
                total = sum(m.weight for m in members)
                reach = sum(m.weight * m.ground.range_bias_bound(r0) for m in members) / total
            else:
                reach = ground.range_bias_bound(r0)
            var += (self.params.ground_range_error * reach) ** 2
            if not self.params.ground_separable:
                # One calibration distance: every member was fitted to say the calibration's range
                # at the calibration's place, so they agree near it and say nothing of the ground
                # elsewhere: a tag at the same range seen at another angle (an across-road antenna
                # 6.7 m up) was ranged 2.3 m short by all of them alike, sigma 0.28 m, flagged ok.
                # The reflection's excess path bounds what an unknown ground of |Gamma| <= 0.5
                # can do to the apparent range.
                floor = unseparated_ground_sigma_m(self.params, ground, r0)
                var = max(var, floor**2)
            else:
                var += (SEPARATED_GROUND_SHARE * excess_path_m(self.params.ground_ensemble, ground, r0)) ** 2
        var += self.params.slope_range_sigma_m**2  # an uncalibrated offset slope is a range bias
        warming = f.size < self.params.min_channels
        if warming or ambiguous:
            var = max(var, 1.0)
        return MultiFreqResult(
            range_m=max(r0, 0.0),
            sigma_m=math.sqrt(var),
            range_rate_mps=0.0,
            reads_used=reads,
            channels=f.size,
            warming_up=warming,
            ambiguous=ambiguous,
            crlb_sigma_m=math.sqrt(crlb) if math.isfinite(crlb) else 100.0,
        )

    def _log_prior(self, ranges: np.ndarray) -> np.ndarray:
        """Coarse RSSI ranging as soft evidence, to break near-ties between periodogram lobes."""
        if not self._rssi or self.params.rssi_at_1m_dbm is None:
            return np.zeros_like(ranges)
        mean = sum(self._rssi) / len(self._rssi)
        model = self.params.rssi_at_1m_dbm - 40 * np.log10(np.maximum(ranges, 0.5))
        return -0.5 * ((mean - model) / self.params.rssi_sigma_db) ** 2


def excess_path_m(members: tuple[GroundMember, ...], ground: GroundPath, range_m: float) -> float:
    """The reflected path's excess length d2 - d1 at this range, weighted over the calibration's
    explanations (each its own tag height), or of the one ground without an ensemble."""
    paths = [(m.ground, m.weight) for m in members] or [(ground, 1.0)]
    total = sum(w for _, w in paths) or 1.0
    r = max(range_m, 1e-3)
    return sum(w * (math.sqrt(r * r + 4.0 * g.antenna_height_m * g.tag_height_m) - r) for g, w in paths) / total


def unseparated_ground_sigma_m(params: MultiFreqParams, ground: GroundPath, range_m: float) -> float:
    """After a calibration that could not tell ground from slope, what the unknown ground can do
    to a range: at the range itself (the reflection's excess path there), and through the slope,
    which absorbed whatever the ground did at the calibration's own distance (a departing pass at
    27 m, where the excess is 0.19 m, was ranged 2.0 m long with sigma 0.68 m, flagged ok: its
    slope was fitted at 10 m, where the excess is 0.51 m and the ground strong)."""
    here = excess_path_m(params.ground_ensemble, ground, range_m)
    there = max((excess_path_m(params.ground_ensemble, ground, d) for d in params.calibration_distances_m), default=0.0)
    return UNSEPARATED_GROUND_SHARE * math.hypot(here, there)


class Peak(NamedTuple):
    range_m: float | None
    ambiguous: bool
    spread_m: float = 0.0  # posterior 1-sigma over the refinement window (two-ray model only)


def periodogram_peak(
    f: np.ndarray,
    residual: np.ndarray,
    w: np.ndarray,
    lo: float,
    hi: float,
    log_prior=None,
    ground: GroundPath | None = None,
) -> Peak:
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


def channel_periodogram_peak(
    f: np.ndarray, z: np.ndarray, lo: float, hi: float, log_prior=None, ground: GroundPath | None = None
) -> Peak:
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
        r_bins, spectrum = _fft_bins_within(spectrum, step, lo, hi)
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
    # ambiguous when another lobe is within 3 log-likelihood units of the best, or when the best
    # is the searched interval's end: a flank still rising there belongs to a lobe outside it
    # (a stopped tag 20.8 m from a gantry antenna, looked for up to 65 m, was ranged 65.0 m, sigma
    # 3.7 m, flagged ok, for its first 3 s)
    ambiguous = bool(np.any(outside) and sp[outside].max() > sp[best] - 3.0) or best in (0, sp.size - 1)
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


def _fft_bins_within(spectrum: np.ndarray, step: float, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    """The periodogram's FFT bins near [lo, hi] (a margin of a bin each side; the caller masks)
    and their ranges. Bin m is u = m / N cycles per channel index, R = u c / (4 step); the FFT
    is periodic in R with period c / (4 step) = 150 m, so over two periods each R in [-150, 150)
    m has one bin: R = m c / (4 step N) - 150 m for the first, without the 150 m for the second.
    Only the window's bins are formed, each as the whole two-period grid would give it, to the
    bit (forming and masking all 8,192 was a fifth of a stopped tag's solve)."""
    n = spectrum.size
    delta = C / (4 * step * n)
    first = max(int(math.floor(lo / delta)) - 1 + n, 0)
    last = min(int(math.ceil(hi / delta)) + 2 + n, 2 * n)
    j = np.arange(first, last)
    m = np.where(j < n, j, j - n)
    r = m * C / (4 * step * n)
    r = np.where(j < n, r - C / (4 * step), r)
    return r, spectrum[m]


def grid_phasors(phase_per_hz: np.ndarray, f: np.ndarray) -> np.ndarray:
    """exp(j outer(phase_per_hz, f)), shape (rows, channels). Channels on a common grid (a
    reader's hop table: the FCC band's 500 kHz) are raised from two exponentials per row by
    repeated multiplication, equal to the direct form to ~1e-12 with a tenth of its
    transcendental calls; frequencies on no grid take np.exp element by element."""
    steps = _grid_index(f)
    if steps is None:
        return np.exp(1j * np.outer(phase_per_hz, f))
    low, spacing, index = steps
    step = np.exp(1j * phase_per_hz * spacing)
    powers = np.empty((phase_per_hz.size, int(index.max()) + 1), dtype=complex)
    powers[:, 0] = np.exp(1j * phase_per_hz * low)
    for k in range(1, powers.shape[1]):
        powers[:, k] = powers[:, k - 1] * step
    return powers[:, index]


def _grid_index(f: np.ndarray, sparse_ok: bool = False) -> tuple[float, float, np.ndarray] | None:
    """(lowest frequency, spacing, each channel's index on the grid) when the channels lie on one
    grid no more than four times as wide as there are channels (any width if ``sparse_ok``),
    else None."""
    if f.size < 2:
        return None
    low = float(f.min())
    gaps = np.diff(np.unique(f))
    spacing = float(gaps.min()) if gaps.size else 0.0
    if spacing <= 0.0:
        return None
    position = (f - low) / spacing
    index = np.rint(position).astype(np.int64)
    if np.max(np.abs(position - index)) > 1e-6 or (index.max() > 4 * f.size and not sparse_ok):
        return None
    return low, spacing, index


def _member_models(members: tuple[GroundMember, ...], ranges: np.ndarray, f: np.ndarray) -> np.ndarray:
    """exp(j model) of every member over ``ranges`` x ``f``, shape (members, ranges, channels),
    the member's offset slope folded in. In complex arithmetic: the reflection's doubled phase
    -4 arg(1 + g e^{-j turn}) enters as conj(z)^4 / |z|^4, with no transcendental call but the
    turn's phasor (``grid_phasors``), instead of the four of ``doubled_phase`` (this is most of a
    solve: 83 % of a calibrated stopped tag's cost before the grid phasors)."""
    direct = grid_phasors(K * ranges, f)
    models = np.empty((len(members), ranges.size, f.size), dtype=complex)
    for i, member in enumerate(members):
        ground = member.ground
        reflected = np.sqrt(ranges**2 + 4.0 * ground.antenna_height_m * ground.tag_height_m)
        g = np.asarray(ground.coefficient(ranges), dtype=float) * ranges / reflected
        z = 1.0 + g[:, None] * grid_phasors((-2.0 * math.pi / C) * (reflected - ranges), f)
        norm = z.real * z.real + z.imag * z.imag
        z = np.conj(z)
        z *= z
        z *= z
        z /= np.maximum(norm * norm, 1e-36)
        models[i] = direct * z * np.exp(-2j * member.slope_rad_per_hz * f)[None, :]
    return models


def member_log_likelihoods(
    members: tuple[GroundMember, ...], ranges: np.ndarray, f: np.ndarray, weighted_mean: np.ndarray
) -> np.ndarray:
    """|models @ weighted_mean| over ``_member_models``: each member's phase log-likelihood at
    each range, profiled over the common offset, shape (members, ranges). Channels on the hop
    grid go through the compiled kernel (``ground_kernels``, ~10x faster, equal to 1e-9 relative);
    frequencies on no grid through numpy."""
    steps = _grid_index(f, sparse_ok=True)  # the kernel's cost is the grid's width, at most the band's
    if steps is None:
        return np.abs(_member_models(members, ranges, f) @ weighted_mean)
    low, spacing, index = steps
    order = np.argsort(f, kind="stable")
    coefficients = np.empty((len(members), ranges.size))
    for i, member in enumerate(members):
        coefficients[i] = member.ground.coefficient(ranges)
    slopes = np.array([member.slope_rad_per_hz for member in members])
    means = (weighted_mean[None, :] * np.exp(-2j * slopes[:, None] * f[None, :]))[:, order]
    return ensemble_profiles(
        np.ascontiguousarray(ranges, dtype=float),
        np.ascontiguousarray(index[order], dtype=np.int64),
        low,
        spacing,
        K,
        2.0 * math.pi / C,
        np.array([4.0 * m.ground.antenna_height_m * m.ground.tag_height_m for m in members]),
        coefficients,
        np.ascontiguousarray(means),
    )


def ground_posterior_range(
    f: np.ndarray,
    raw_mean: np.ndarray,
    weight: np.ndarray,
    coarse_m: float,
    members: tuple[GroundMember, ...],
    mode_floor: float = 0.05,
) -> tuple[float, float]:
    """The range (the mean of the posterior's main mode, ``main_mode_mean``) and its sigma (the
    posterior's spread about it, every mode counted) under the two-ray model near ``coarse_m``, over
    every explanation of the calibration (each member its own tag height, ground and slope,
    weighted by how well it fit the calibration). ``raw_mean`` is each channel's mean doubled
    phasor before any slope is removed, ``weight`` its weight. The likelihood is the channel-mean
    fit profiled over the common offset, tempered by its reduced chi-square when the best member
    fits worse than the noise says (a lossy or rough ground, an unmodelled path): model error then
    widens the posterior instead of hiding in a sharp wrong peak. A calibration that could not
    separate slope and ground leaves members that agree near its distances and part ways
    elsewhere: the sigma grows where the calibration did not look."""
    # the coarse peak carries up to a member's reflection reach of bias: look that far and more
    # (under a gantry the reach is over a metre at 10 m, and a 1.5 m window left the truth at
    # its edge, the posterior narrow beside it)
    reach = max(member.ground.range_bias_bound(coarse_m) for member in members)
    window = min(max(GROUND_WINDOW_M, 1.0 + 1.5 * reach), GROUND_WINDOW_MAX_M)
    ranges = np.arange(coarse_m - window, coarse_m + window + 1e-9, GROUND_STEP_M)
    ranges = ranges[ranges > 0.1]
    if ranges.size == 0:
        return coarse_m, 0.0
    log_like = member_log_likelihoods(members, ranges, f, weight * raw_mean)  # (members, ranges)
    best = float(log_like.max())
    dof = max(f.size - 3, 1)  # range, common offset, and what the member's ground leaves free
    reduced_chi2 = 2.0 * max(float(weight.sum()) - best, 0.0) / dof
    prior = np.array([member.weight for member in members])[:, None]
    posterior = (prior * np.exp((log_like - best) / max(reduced_chi2, 1.0))).sum(axis=0)
    posterior /= posterior.sum()
    mean = main_mode_mean(posterior, ranges, mode_floor)
    return mean, math.sqrt(max(float(posterior @ (ranges - mean) ** 2), 0.0))


def main_mode_mean(posterior: np.ndarray, ranges: np.ndarray, floor: float = 0.05) -> float:
    """The posterior mean over its main mode: the run of ranges around the peak where the
    posterior stays at or above ``floor`` of the peak's value (0: the whole posterior's mean).

    Why: near the antenna the posterior over the whole window is often two- or three-moded
    (members a few hundredths apart in Gamma put a tag 1.2 m apart under a gantry; each member's
    profile has side lobes ~1 m off), and its mean fell between the modes, where no explanation
    puts the tag. On the simulator's training worlds (`python -m rfidnav.benchmarks.ranging_worlds
    --seed-base 200`, against `--set posterior_mode_floor=0`) static RMSE at 3 / 10 / 20 / 35 m
    went 0.349 / 0.328 / 0.254 / 0.264 -> 0.167 / 0.170 / 0.144 / 0.312 m, honesty unchanged; on
    the report seeds far less (README, "The main mode"). The sigma still spans every mode.
    Holding on to the previous solve's mode did worse there: a tag's early solves keep a wrong
    one."""
    peak = int(np.argmax(posterior))
    below = np.flatnonzero(posterior < floor * float(posterior[peak]))
    lo = int(below[below < peak].max()) + 1 if np.any(below < peak) else 0
    hi = int(below[below > peak].min()) if np.any(below > peak) else posterior.size
    mode = posterior[lo:hi]
    return float(mode @ ranges[lo:hi] / mode.sum())
