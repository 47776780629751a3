"""Phase-offset calibration (thesis section 3.1.1, eqs. 3.1-3.2) and the CSV formats of the
offline tools. Pure functions: rows in, numbers out.

From a static recording at a known distance D, every read gives the offset
phi_o = phi + 4 pi D / lambda (mod pi, eq. 3.1). Doubling removes the mod-pi ambiguity; the
per-channel circular mean of the doubled offset, unwrapped across frequency, is regressed on
frequency: its slope is 2m (eq. 3.2: phi_o = m f + b), equivalent to a range bias m c / (4 pi).
Beyond the thesis: with the antenna and tag heights, recordings at several distances also give
the road's two-ray reflection coefficient (``multipath.py``), which ranging then models.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rfidnav.schemas.rf_bands import SPEED_OF_LIGHT_MPS as C
from rfidnav.services.ranging.model import K
from rfidnav.services.ranging.multipath import RayPattern, doubled_phase, fresnel_reflection, pattern_ratio

READS_HEADER = ("time_s", "antenna", "epc", "frequency_hz", "phase_rad", "rssi_dbm")
VELOCITY_HEADER = ("time_s", "epc", "speed_mps")  # optional: speed_sigma_mps


class CsvFormatError(ValueError):
    pass


@dataclass(frozen=True)
class CsvRead:
    time_s: float
    antenna: int
    epc: str
    frequency_hz: float
    phase_rad: float
    rssi_dbm: float
    doppler_hz: float | None = None


def _rows(path: str | Path, header: tuple[str, ...]):
    """(line number, row) of a CSV file that has at least the given columns."""
    with open(path, newline="") as f:
        try:
            reader = csv.DictReader(f)
            missing = set(header) - set(reader.fieldnames or ())
            if missing:
                raise CsvFormatError(f"{path}: missing columns {sorted(missing)}; expected {','.join(header)}")
            yield from enumerate(reader, start=2)
        except (UnicodeDecodeError, csv.Error) as exc:
            raise CsvFormatError(f"{path}: not a text CSV file ({exc})") from None


def read_reads_csv(path: str | Path) -> list[CsvRead]:
    rows: list[CsvRead] = []
    for line, row in _rows(path, READS_HEADER):
        try:
            doppler = row.get("doppler_hz")
            values = CsvRead(
                float(row["time_s"]),
                int(row["antenna"]),
                row["epc"].strip().lower(),
                float(row["frequency_hz"]),
                float(row["phase_rad"]),
                float(row["rssi_dbm"]),
                float(doppler) if doppler not in (None, "") else None,
            )
        except (TypeError, ValueError) as exc:
            raise CsvFormatError(f"{path}:{line}: {exc}") from None
        if not all(math.isfinite(v) for v in (values.time_s, values.frequency_hz, values.phase_rad)):
            raise CsvFormatError(f"{path}:{line}: non-finite value")
        rows.append(values)
    if not rows:
        raise CsvFormatError(f"{path}: no reads (a header and nothing else)")
    return sorted(rows, key=lambda r: r.time_s)


@dataclass(frozen=True)
class CsvVelocity:
    time_s: float
    epc: str
    speed_mps: float
    speed_sigma_mps: float | None = None  # the optional column; None: the caller's default


def read_velocity_csv(path: str | Path) -> list[CsvVelocity]:
    rows = []
    for line, row in _rows(path, VELOCITY_HEADER):
        try:
            sigma = row.get("speed_sigma_mps")
            values = CsvVelocity(
                float(row["time_s"]),
                row["epc"].strip().lower(),
                float(row["speed_mps"]),
                float(sigma) if sigma not in (None, "") else None,
            )
        except (TypeError, ValueError) as exc:
            raise CsvFormatError(f"{path}:{line}: {exc}") from None
        numbers = (values.time_s, values.speed_mps, 0.0 if values.speed_sigma_mps is None else values.speed_sigma_mps)
        if not all(math.isfinite(v) for v in numbers) or values.speed_mps < 0 or (values.speed_sigma_mps or 0.0) < 0:
            raise CsvFormatError(f"{path}:{line}: speeds and sigmas must be finite and not negative")
        rows.append(values)
    return sorted(rows, key=lambda v: v.time_s)


@dataclass(frozen=True)
class GroundHypothesis:
    """One way to explain the calibration recordings: a tag height, a ground (constant Gamma, or
    Fresnel with a permittivity) and the offset slope that goes with them. Recordings at one or
    two distances fit many of these almost equally well (each slope absorbs its ground's bias at
    those distances) and they part ways at other ranges, so ranging keeps all that fit."""

    slope_rad_per_hz: float
    tag_height_m: float
    reflection: float  # constant Gamma, or the Fresnel ground's value at 10 m
    permittivity: float | None
    weight: float  # exp(-delta chi-square / 2) against the best fit


@dataclass(frozen=True)
class AntennaCalibration:
    """What ranging takes from a calibration file, per antenna (or per antenna and tag)."""

    slope_rad_per_hz: float = 0.0
    ground_reflection: float = 0.0
    rssi_at_1m_dbm: float | None = None  # P1 of P(r) = P1 - 40 log10 r (None: RSSI not used for range)
    ground_permittivity: float | None = None  # a Fresnel ground (then ground_reflection is its 10 m value)
    ensemble: tuple[GroundHypothesis, ...] = ()  # every explanation of the recordings that fits (may be empty)
    separable: bool = True  # False: the recordings could not tell the slope from the ground
    calibrated: bool = True  # False: nothing measured this antenna's offset slope (see model.UNCALIBRATED_...)
    distances_m: tuple[float, ...] = ()  # the recordings' distances (where the fitted slope holds its ground)
    free_space_slope_rad_per_hz: float | None = None  # the slope fitted with no ground (None: an older file)
    ray_pattern: RayPattern | None = None  # the antenna pattern the grounds were fitted through (None: none)


@dataclass(frozen=True)
class OffsetCalibration:
    slope_rad_per_hz: float
    slope_sigma_rad_per_hz: float
    intercept_rad: float
    range_bias_m: float
    channels: int
    reads: int
    ground_reflection: float = 0.0  # two-ray Gamma, fitted when the heights are known
    ground_reflection_sigma: float = 0.0
    residual_rad: float = 0.0  # rms of the per-channel offsets about the fitted model
    rssi_at_1m_dbm: float | None = None  # this link's P1: mean of RSSI + 40 log10 d over the recordings
    rssi_spread_db: float = 0.0  # how far the recordings' own P1 values scatter about it
    ground_model: str = "none"  # "constant" Gamma, "fresnel" (permittivity) or "none" (no heights)
    ground_permittivity: float | None = None
    residual_constant_rad: float | None = None  # each ground model's residual, to compare them
    residual_fresnel_rad: float | None = None
    separable: bool = True  # False: the recordings cannot tell the slope from the ground
    ensemble: tuple[GroundHypothesis, ...] = ()  # the (tag height, ground, slope) sets that fit as well
    distances_m: tuple[float, ...] = ()  # the recordings' distances
    # the slope fitted with no ground (Gamma 0): the whole of the recordings' frequency tilt
    free_space_slope_rad_per_hz: float | None = None
    ray_pattern: RayPattern | None = None  # the antenna pattern both rays were weighed by

    def for_ranging(self) -> AntennaCalibration:
        return AntennaCalibration(
            self.slope_rad_per_hz,
            self.ground_reflection,
            self.rssi_at_1m_dbm,
            self.ground_permittivity,
            self.ensemble,
            self.separable,
            distances_m=self.distances_m,
            free_space_slope_rad_per_hz=self.free_space_slope_rad_per_hz,
            ray_pattern=self.ray_pattern,
        )


@dataclass(frozen=True)
class _Recording:
    """One static recording reduced to what every fit needs: per channel, the sum of the doubled
    offset's phasor once the free-space range is removed, and the read count."""

    frequencies: np.ndarray
    phasor: np.ndarray
    counts: np.ndarray
    distance_m: float


def _reduce(reads: list[CsvRead], distance_m: float) -> _Recording:
    f = np.array([r.frequency_hz for r in reads])
    doubled = 2 * np.array([r.phase_rad for r in reads]) + K * f * distance_m  # eq. 3.1 x 2
    freqs, inverse = np.unique(f, return_inverse=True)
    phasor = np.zeros(freqs.size, dtype=complex)
    np.add.at(phasor, inverse, np.exp(1j * doubled))
    counts = np.bincount(inverse, minlength=freqs.size).astype(float)
    return _Recording(freqs, phasor, counts, distance_m)


def _channel_offsets(recording: _Recording, heights, reflection, pattern: RayPattern | None):
    """Per-channel circular mean of the doubled offset once the range (and the two-ray term)
    is removed: (frequencies, unwrapped offsets, read counts)."""
    phasor = recording.phasor
    gamma = reflection(recording.distance_m) if callable(reflection) else reflection
    if gamma:
        gamma = gamma * pattern_ratio(pattern, recording.distance_m, heights[0], heights[1])
        ground = doubled_phase(recording.frequencies, recording.distance_m, heights[0], heights[1], gamma)
        phasor = phasor * np.exp(-1j * ground)
    return recording.frequencies, np.unwrap(np.angle(phasor)), recording.counts


def _fit_slope(
    recordings: list[_Recording],
    tag_height_m: float,
    antenna_height_m: float,
    gammas: np.ndarray,
    pattern: RayPattern | None,
):
    """One slope 2m for every recording and an intercept each, for many grounds at once:
    ``gammas`` is (grounds, recordings), each ground's reflection coefficient at each recording's
    distance (0: no ground), seen through the antenna's ``pattern``. Returns (slope2, weighted RSS)
    per ground, dof, and the slope's normal-equation denominator and channel count (for its
    sigma)."""
    num = np.zeros(gammas.shape[0])
    den = 0.0
    centred = []
    channels = 0
    for j, recording in enumerate(recordings):
        gain = pattern_ratio(pattern, recording.distance_m, antenna_height_m, tag_height_m)
        ground = doubled_phase(
            recording.frequencies[None, :],
            recording.distance_m,
            antenna_height_m,
            tag_height_m,
            gammas[:, j : j + 1] * gain,
        )
        offsets = np.unwrap(np.angle(recording.phasor[None, :] * np.exp(-1j * ground)), axis=1)
        w = recording.counts
        fc = recording.frequencies - np.average(recording.frequencies, weights=w)
        yc = offsets - (offsets @ w / w.sum())[:, None]
        centred.append((fc, yc, w))
        num += yc @ (w * fc)
        den += float(np.sum(w * fc * fc))
        channels += fc.size
    slope2 = num / den if den > 0 else np.zeros_like(num)
    rss = sum(((y - slope2[:, None] * x[None, :]) ** 2) @ w for x, y, w in centred)
    return slope2, rss, max(channels - len(recordings) - 1, 1), den, channels


GAMMA_GRID = np.round(np.arange(-0.95, 0.951, 0.01), 2)
PERMITTIVITY_GRID = np.geomspace(1.5, 40.0, 80)
# Tag heights the ensemble tries: a low bumper to a truck's windscreen (the site's one height is
# a guess for the calibration tag and for every vehicle after it)
# a low bumper to a truck's windscreen (the site's one height is a guess for the calibration tag
# and for every vehicle after it). The step is fine because the reflected path's carrier phase
# turns fast with tag height: d(d2)/dh = (h_a + h_t) / d2, so at 3 m from a 1.2 m antenna 0.1 m of
# height is 2.4 rad of round-trip reflected phase, and under a gantry 3.6 rad; a 0.1 m grid could
# miss the true (height, ground) valley and fit a wrong pair with confidence (a gantry world's
# static tag 1.5 m off, flagged ok). At 0.025 m the worst case is under 1 rad.
ENSEMBLE_HEIGHT_STEP_M = 0.025
ENSEMBLE_TAG_HEIGHTS_M = tuple(round(0.3 + ENSEMBLE_HEIGHT_STEP_M * i, 3) for i in range(69))
ENSEMBLE_REFINED_HEIGHTS = 4  # per ground model, the best-fitting heights refined between grid points
ENSEMBLE_REFINE_STEPS = 12  # golden-section steps: one grid step narrowed to ~0.2 mm
ENSEMBLE_SAME_HEIGHT_M = 0.005  # refined heights closer than this are one explanation
ENSEMBLE_MAX_DELTA_CHI2 = 6.0  # ~95 % for the two or three parameters a member sets
# The members' misfits are not independent across channels: a ground the one-parameter models
# cannot hold (rough, lossy, uneven) leaves a smooth residual that every channel shares, and a
# plain chi-square then picks one wrong height with confidence (across-road calibrations, where
# every distance sees the ground at the same angle). Differences are counted as if from this
# many times fewer independent channels.
ENSEMBLE_TEMPERATURE = 10.0
# a fit that runs to the end of the Gamma grid is the valley leaving it, not a ground: one
# recording at one distance fits every height best at +-0.95, whose near-null phase then
# throws a tracker that uses it
ENSEMBLE_MAX_GAMMA = 0.9
ENSEMBLE_MIN_WEIGHT = 1e-3  # a height the calibration fits poorly stays in, at this weight
ENSEMBLE_MAX_MEMBERS = 16  # what the stopped-tag solver can afford to try on every solve
ENSEMBLE_KEEP_WEIGHT = 0.05  # a member fitting this well is kept before the valley is thinned


def _fresnel_at(antenna_height_m: float, tag_height_m: float, permittivity: float) -> Callable[[float], float]:
    return lambda d: float(fresnel_reflection(d, antenna_height_m, tag_height_m, permittivity))


_Row = tuple[float, float, float, float, float | None]  # rss, slope2, tag height, Gamma at 10 m, permittivity


def _height_group(
    recordings: list[_Recording], antenna_height_m: float, height: float, fresnel: bool, pattern: RayPattern | None
):
    """Every ground of one model at one tag height, fitted: (rows, dof)."""
    if fresnel:
        distances = np.array([r.distance_m for r in recordings])
        gammas = fresnel_reflection(distances[None, :], antenna_height_m, height, PERMITTIVITY_GRID[:, None])
        labels = fresnel_reflection(10.0, antenna_height_m, height, PERMITTIVITY_GRID)
        params: list[float | None] = [float(e) for e in PERMITTIVITY_GRID]
    else:
        labels = GAMMA_GRID[np.abs(GAMMA_GRID) <= ENSEMBLE_MAX_GAMMA]
        gammas = np.repeat(labels[:, None], len(recordings), axis=1)
        params = [None] * labels.size
    slopes, rss_values, dof, _, _ = _fit_slope(recordings, height, antenna_height_m, gammas, pattern)
    rows: list[_Row] = [
        (float(r), float(m), height, float(g), e) for r, m, g, e in zip(rss_values, slopes, labels, params)
    ]
    return rows, dof


def _refine_height(
    recordings: list[_Recording], antenna_height_m: float, group: list[_Row], fresnel: bool, pattern: RayPattern | None
):
    """The group's height moved to the best within one grid step either side (golden section on
    the best fit over the model's parameter): a 7 mm height error under a 5 m antenna can cost a
    true Fresnel ground more misfit than a wrong (height, constant Gamma) alias has."""
    height = group[0][2]
    lo, hi = max(height - ENSEMBLE_HEIGHT_STEP_M, 0.1), height + ENSEMBLE_HEIGHT_STEP_M
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    cache: dict[float, list[_Row]] = {}

    def misfit(h: float) -> float:
        if h not in cache:
            cache[h] = _height_group(recordings, antenna_height_m, h, fresnel, pattern)[0]
        return min(row[0] for row in cache[h])

    a, b = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    for _ in range(ENSEMBLE_REFINE_STEPS):
        if misfit(a) < misfit(b):
            hi, b = b, a
            a = hi - ratio * (hi - lo)
        else:
            lo, a = a, b
            b = lo + ratio * (hi - lo)
    best_height = min(cache, key=misfit)
    refined = cache[best_height]
    return refined if min(r[0] for r in refined) < min(r[0] for r in group) else group


def _ground_ensemble(
    recordings: list[_Recording], antenna_height_m: float, pattern: RayPattern | None
) -> tuple[GroundHypothesis, ...]:
    """Every (tag height, ground model and parameter, slope) whose fit is within
    ``ENSEMBLE_MAX_DELTA_CHI2`` of the best: per height and model the best parameter and the
    lowest and highest that still fit, so that the set spans the valley the recordings leave open.
    The best-fitting heights of each model are refined between grid points."""
    several_distances = len({round(r.distance_m, 3) for r in recordings}) >= 2
    models = (False, True) if several_distances else (False,)  # at one distance Fresnel is one more constant
    fits: list[list[_Row]] = []
    dof = 1
    for fresnel in models:
        groups = []
        for height in ENSEMBLE_TAG_HEIGHTS_M:
            rows, dof = _height_group(recordings, antenna_height_m, height, fresnel, pattern)
            groups.append(rows)
        ranked = sorted(range(len(groups)), key=lambda i: min(row[0] for row in groups[i]))
        refined: list[list[_Row]] = []
        for i in ranked[:ENSEMBLE_REFINED_HEIGHTS]:
            group = _refine_height(recordings, antenna_height_m, groups[i], fresnel, pattern)
            # neighbouring grid heights often refine into the same valley: one member for it
            if any(abs(group[0][2] - other[0][2]) < ENSEMBLE_SAME_HEIGHT_M for other in refined):
                groups[i] = []
                continue
            groups[i] = group
            refined.append(group)
        fits.extend(g for g in groups if g)
    fits.sort(key=lambda group: group[0][2])  # along the valley: by height, as the thinning below expects
    best = min(row[0] for group in fits for row in group)
    # the noise scale from the best fit's own residual (the site's height may fit far worse)
    scale = max(best / dof, 1e-12) * ENSEMBLE_TEMPERATURE
    members = []
    for group in fits:
        inside = [row for row in group if (row[0] - best) / scale < ENSEMBLE_MAX_DELTA_CHI2]
        # every height keeps its best fit, however poor: the tags ranged later need not sit where
        # the calibration tag did, and their own phases may favour a height it disfavoured
        chosen = {min(group, key=lambda row: row[0])}
        if inside:
            chosen |= {inside[0], inside[-1]}
        for rss, slope2, height, gamma, eps in sorted(chosen, key=lambda row: (row[3], row[0])):
            weight = max(math.exp(-0.5 * (rss - best) / scale), ENSEMBLE_MIN_WEIGHT)
            members.append(GroundHypothesis(slope2 / 2, height, gamma, eps, weight))
    if len(members) > ENSEMBLE_MAX_MEMBERS:
        # keep the explanations that fit (up to half the slots, best first: an alias height with
        # the opposite Gamma can fit nearly as well as the truth), then thin the rest evenly along
        # the valley's length (heights, then parameters)
        fitting = sorted((m for m in members if m.weight >= ENSEMBLE_KEEP_WEIGHT), key=lambda m: -m.weight)
        kept = set(fitting[: max(ENSEMBLE_MAX_MEMBERS // 2, 1)])
        rest = [m for m in members if m not in kept]
        slots = ENSEMBLE_MAX_MEMBERS - len(kept)
        step = len(rest) / slots
        kept |= {rest[int(i * step)] for i in range(slots)}
        members = [m for m in members if m in kept]
    return tuple(members)


def calibrate(
    reads: list[CsvRead],
    distance_m: float,
    heights: tuple[float, float] | None = None,
    more: tuple[tuple[list[CsvRead], float], ...] = (),
    pattern: RayPattern | None = None,
) -> OffsetCalibration:
    """Fit the offset slope m (thesis eq. 3.2) from static recordings at known distances.

    With ``heights`` (antenna, tag, metres, from the site) the two-ray ground reflection Gamma is
    fitted too: both tilt the phase with frequency, but Gamma's tilt depends on the distance
    (``multipath.py``) and m's does not, so recordings at two or more distances (``more``)
    separate them; Gamma is searched on a grid, m solved in closed form for each. Two ground models
    are fitted, a constant Gamma and a Fresnel ground (Gamma by grazing angle, from one
    permittivity, ``multipath.fresnel_reflection``); the one with the smaller residual is kept,
    both residuals are reported, and ``separable`` says False when the recordings cannot tell the
    slope from the ground (one distance, or a flat residual). ``pattern`` (the antenna's beamwidth
    and down-tilt, from the site) weighs the reflected ray by the antenna's vertical pattern; the
    fitted grounds hold for ranging that applies the same pattern (``ray_pattern`` in the result).
    The pattern is the caller's to give (``rfidnav calibrate --ray-pattern``): the recordings
    cannot tell whether the antenna's beam has that shape, and a wrong choice decides how the
    grounds extrapolate beyond them (docs/measurements.md, "Both rays through the antenna's
    pattern").
    """
    for rows, _ in ((reads, distance_m), *more):
        if len(rows) < 10:
            raise ValueError("need at least 10 reads to calibrate")
        if len({r.frequency_hz for r in rows}) < 3:
            raise ValueError("need reads on at least 3 channels")
    recordings = [_reduce(rows, distance) for rows, distance in ((reads, distance_m), *more)]
    grid = GAMMA_GRID if heights is not None else np.zeros(1)
    antenna_h, tag_h = heights if heights is not None else (0.0, 0.0)
    pattern = pattern if heights is not None else None
    slopes, rss, dof, den, channels = _fit_slope(
        recordings, tag_h, antenna_h, np.repeat(grid[:, None], len(recordings), axis=1), pattern
    )
    best = int(np.argmin(rss))
    slope2, rss_best = float(slopes[best]), float(rss[best])
    sigma2 = rss_best / dof
    gamma_sigma = 0.0
    if 0 < best < grid.size - 1:
        curvature = (rss[best - 1] - 2 * rss[best] + rss[best + 1]) / (grid[1] - grid[0]) ** 2
        gamma_sigma = math.sqrt(2 * sigma2 / curvature) if curvature > 0 else float("inf")
    reads_total = sum(len(rows) for rows, _ in ((reads, distance_m), *more))
    model, permittivity = ("constant" if heights is not None else "none"), None
    reflection: float | Callable[[float], float] = float(grid[best])
    residual_constant = math.sqrt(rss_best / reads_total) if heights is not None else None
    residual_fresnel = None
    distances = {round(r.distance_m, 3) for r in recordings}
    if heights is not None and len(distances) >= 2:
        eps_grid = PERMITTIVITY_GRID
        at_distances = np.array([r.distance_m for r in recordings])
        f_slopes, f_rss, *_ = _fit_slope(
            recordings,
            tag_h,
            antenna_h,
            fresnel_reflection(at_distances[None, :], antenna_h, tag_h, eps_grid[:, None]),
            pattern,
        )
        f_best = int(np.argmin(f_rss))
        residual_fresnel = math.sqrt(float(f_rss[f_best]) / reads_total)
        # the Fresnel ground only where it explains the phases clearly better (both have one
        # parameter; on a near tie the constant keeps what earlier calibrations gave)
        if f_rss[f_best] < 0.95 * rss_best:
            model, permittivity = "fresnel", float(eps_grid[f_best])
            reflection = _fresnel_at(*heights, permittivity)
            slope2, rss_best = float(f_slopes[f_best]), float(f_rss[f_best])
            sigma2 = rss_best / dof
            gamma_sigma = 0.0
    separable = heights is None or (len(distances) >= 2 and gamma_sigma < 0.3)
    slope = slope2 / 2  # the doubled offset has slope 2m
    first = _channel_offsets(recordings[0], heights, reflection, pattern)
    intercept2 = float(
        np.average(first[1] - slope2 * (first[0] - np.average(first[0], weights=first[2])), weights=first[2])
    )
    rssi_at_1m, rssi_spread = _rssi_at_1m(((reads, distance_m), *more))
    ensemble = _ground_ensemble(recordings, heights[0], pattern) if heights is not None else ()
    return OffsetCalibration(
        slope_rad_per_hz=float(slope),
        slope_sigma_rad_per_hz=math.sqrt(sigma2 / den) / 2,
        intercept_rad=intercept2 / 2,
        range_bias_m=float(slope * C / (4 * math.pi)),
        channels=channels,
        reads=reads_total,
        ground_reflection=float(grid[best]) if permittivity is None else float(reflection(10.0)),  # type: ignore[operator]
        ground_reflection_sigma=gamma_sigma,
        residual_rad=math.sqrt(rss_best / reads_total),
        rssi_at_1m_dbm=rssi_at_1m,
        rssi_spread_db=rssi_spread,
        ground_model=model,
        ground_permittivity=permittivity,
        residual_constant_rad=residual_constant,
        residual_fresnel_rad=residual_fresnel,
        separable=separable,
        ensemble=ensemble,
        distances_m=(float(distance_m), *(float(d) for _, d in more)),
        free_space_slope_rad_per_hz=float(slopes[int(np.argmin(np.abs(grid)))]) / 2,  # the grid holds Gamma 0
        ray_pattern=pattern,
    )


def _rssi_at_1m(recordings: tuple[tuple[list[CsvRead], float], ...]) -> tuple[float | None, float]:
    """P1 of the two-way path-loss line P(r) = P1 - 40 log10 r, from each recording's mean RSSI
    at its known distance (the mean of dB values: fading averages out over the channels)."""
    values = [
        float(np.mean([r.rssi_dbm for r in rows if math.isfinite(r.rssi_dbm)])) + 40.0 * math.log10(distance)
        for rows, distance in recordings
        if distance > 0 and any(math.isfinite(r.rssi_dbm) for r in rows)
    ]
    if not values:
        return None, 0.0
    return float(np.mean(values)), float(np.std(values))


def load_calibration(path: str | Path | None) -> dict[str, AntennaCalibration]:
    """A file of `rfidnav calibrate`: antenna id (or 'antenna/epc') -> offset slope m and
    ground reflection Gamma."""
    if not path:
        return {}
    data = json.loads(Path(path).read_text())
    entries = {**data.get("antennas", {}), **data.get("tags", {})}
    return {
        key: AntennaCalibration(
            value["slope_rad_per_hz"],
            value.get("ground_reflection", 0.0),
            value.get("rssi_at_1m_dbm"),
            value.get("ground_permittivity"),
            tuple(GroundHypothesis(**member) for member in value.get("ensemble", ())),
            value.get("separable", True),
            distances_m=tuple(value.get("distances_m", ())),
            free_space_slope_rad_per_hz=value.get("free_space_slope_rad_per_hz"),
            ray_pattern=RayPattern(**value["ray_pattern"]) if value.get("ray_pattern") else None,
        )
        for key, value in entries.items()
    }
