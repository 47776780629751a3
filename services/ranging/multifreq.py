"""Multi-frequency phase ranging: rfidnav's default estimator (``method = "multifreq"``).

Why the thesis method fails on a moving tag: it needs the displacement between reads from an
injected velocity, but the carrier phase moves 4*pi/lambda (~38 rad) per metre, so the
integrated displacement must be right to ~lambda/8 over the whole window. Here the motion comes
from the phase itself and the injected speed is only a prior.

Phase is doubled (psi = 2*phi mod 2*pi), which removes the reader's theta / theta+pi ambiguity
at the cost of halving the unambiguous step to lambda/4. Then:

- a moving tag goes to ``tracker.PhaseTracker``: EKFs in road coordinates on the wrapped phase;
- a stopped tag (its vehicle reports standstill) goes to ``static_solver.StaticRanger``, the
  zero-velocity frequency periodogram.

The shared measurement model is in ``model``, the Cramer-Rao bounds in ``bounds``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from rfidnav.schemas.messages import RangeQuality
from rfidnav.schemas.rf_bands import FCC_HOP_TABLE_HZ
from rfidnav.services.ranging.model import GroundMember, K, MotionPrior, MultiFreqParams, MultiFreqResult
from rfidnav.services.ranging.multipath import GroundPath, doubled_phase_rows
from rfidnav.services.ranging.ranger import Estimate, PhaseRead, ReadContext
from rfidnav.services.ranging.static_solver import StaticRanger, unseparated_ground_sigma_m
from rfidnav.services.ranging.stillness import StillnessDetector
from rfidnav.services.ranging.tracker import (
    Geometry,
    Hindsight,
    PhaseTracker,
    Resolution,
    TrackerParams,
    doppler_to_radial_mps,
)

NEAREST_STOPPED_TAG_M = 0.5
MAX_ALONG_STRETCH = 3.0  # of a range error into along-road error (r / |u|), near closest approach
# Shadowing and calibration spread a read may exceed the path-loss line by (on top of what the
# ground adds there). 10 dB before the ground term; with it, 8 is the widest of 8 / 9 / 10 dB that
# left nothing flagged ok and far off on training worlds 200-223 and 300-347 (at 9 and 10 dB
# world 303's 5 m/s lock 3 m long, 12 dB too loud for it, went through).
RSSI_MARGIN_DB = 8.0
# The most the ground's reflection adds in phase with the direct path: 20 log10((1 + |Gamma|)^2)
# on the round trip, 12 dB as |Gamma| -> 1 at grazing angles
GROUND_GAIN_BOUND_DB = 12.0
# ... and where no calibrated ground says what it adds: the check as it was before the ground
# term (10 dB in all). A one-distance calibration leaves the tracker in free space, and 8 dB there
# flagged good estimates of the second model's README flow (5 m/s: 62 -> 60 % unflagged)
UNKNOWN_GROUND_GAIN_DB = 2.0
QUIET_MARGIN_DB = 15.0  # what a read may fall below the line by (fading, polarization, the pattern bound's error)
DOPPLER_SLACK_MPS = 0.75  # range-rate model error a lock may show against the reader's Doppler
DOPPLER_SPREAD_SIGMAS = 3.0  # median |Doppler residual| of a lock, in the reads' sigmas, beyond which it is wrong
# a tag whose recent reads' mean Doppler radial speed is within this (m/s) is not seen moving by it
STILL_DOPPLER_MPS = 0.3
# With no speed report, a tag whose reader's Doppler stays within DOPPLER_STILL_MPS in each of the
# DOPPLER_STILL_CHUNKS parts of the last DOPPLER_STILL_S (at least DOPPLER_STILL_MIN_READS reads,
# every one with a Doppler) is stopped. A part's mean of 20 reads at 2 Hz of Doppler noise
# (0.33 m/s a read) scatters 0.07 m/s; a pass at 1 m/s 4 m out turns its radial speed by 0.25 m/s
# a second at closest approach, where its range changes least.
DOPPLER_STILL_S = 3.0
DOPPLER_STILL_CHUNKS = 3
DOPPLER_STILL_MPS = 0.15
# ... and stays stopped while each part's mean stays within DOPPLER_STAY_STILL_MPS: at 0.15 m/s
# (2 sigma of a part's mean) one judgement in eight of a truly stopped tag failed, its three
# parts being judged every DOPPLER_STILL_EVERY_S, and each failure handed the tag to the tracker
# (a fresh acquisition, its reads unranged, the stopped-tag solver's window lost): the pipeline
# benchmark's far tags, which only their Doppler holds, flipped 14-28 times a minute and a half
# and 3 % of the soak's reads got no range. 0.3 m/s is 4 sigma of a part's mean; a vehicle that
# pulls away at 1 m/s^2, its radial speed near its road speed, takes its last part's mean over
# it 0.8 s after it starts (over 0.15 m/s: 0.65 s), 0.3 m on.
DOPPLER_STAY_STILL_MPS = 0.3
DOPPLER_STILL_MIN_READS = 30
RECENT_READS = 400  # the reads a tag's estimator keeps for its checks: ~2 s at 200 reads/s, and more
DOPPLER_STILL_EVERY_S = 0.25
# Tag heights the tracker tries about the site's one, when no calibration ensemble gives its own
TAG_HEIGHT_OFFSETS_M = (-0.6, -0.3, 0.0, 0.3, 0.6)
TRACKER_MAX_HEIGHTS = 5  # heights from a calibration ensemble (each multiplies the bank)
TRACKER_FITTING_HEIGHTS = 3  # of them, the best-fitting; the others spread over the ensemble's range
SAME_OFFSET_M = 0.05


def ensemble_spread_m(members: tuple[GroundMember, ...], range_m: float) -> float:
    """How far apart the calibration's explanations put a tag the tracker ranges at ``range_m``.
    A pass's range comes from the phase's slope across frequency, psi = -K f R + 2 m f + G(f, R),
    so had member k been the truth the same phases would say R_k = R + [2 m_k + dG_k/df] / K + c
    (the ground's slope over the hop band at R; c common to all). Near the calibration's
    distances the members agree (that is how they were fitted); elsewhere their weighted spread
    is model uncertainty that no hypothesis of the bank holds (one recording at 10 m leaves every
    ground possible, and a pass runs from 2 to 40 m)."""
    if len(members) < 2:
        return 0.0
    heights, gammas, permittivities, slopes, weights = _member_arrays(members)
    low, high = FCC_HOP_TABLE_HZ[0], FCC_HOP_TABLE_HZ[-1]
    antenna_h = members[0].ground.antenna_height_m
    pattern = members[0].ground.pattern  # one calibration's: every member was fitted through it
    at_low, at_high = (
        doubled_phase_rows(f, range_m, antenna_h, heights, gammas, permittivities, pattern) for f in (low, high)
    )
    shifts = (2.0 * slopes + (at_high - at_low) / (high - low)) / K
    mean = float(weights @ shifts)
    return math.sqrt(max(float(weights @ (shifts - mean) ** 2), 0.0))


# per ensemble (by identity: a calibration's tuple lives as long as the params that hold it)
_MEMBER_ARRAYS: dict[int, tuple[tuple[GroundMember, ...], tuple[np.ndarray, ...]]] = {}
_MEMBER_ARRAYS_MAX = 256


def _member_arrays(members: tuple[GroundMember, ...]) -> tuple[np.ndarray, ...]:
    """(tag heights, constant Gammas, permittivities (0: constant), slopes, normalised weights)
    of an ensemble, built once per ensemble rather than on every read."""
    cached = _MEMBER_ARRAYS.get(id(members))
    if cached is not None and cached[0] is members:
        return cached[1]
    if len(_MEMBER_ARRAYS) >= _MEMBER_ARRAYS_MAX:
        _MEMBER_ARRAYS.clear()
    weights = np.array([m.weight for m in members], dtype=float)
    arrays = (
        np.array([m.ground.tag_height_m for m in members], dtype=float),
        np.array([m.ground.reflection for m in members], dtype=float),
        np.array([m.ground.permittivity or 0.0 for m in members], dtype=float),
        np.array([m.slope_rad_per_hz for m in members], dtype=float),
        weights / weights.sum(),
    )
    _MEMBER_ARRAYS[id(members)] = (members, arrays)
    return arrays


def tracking_slope(params: MultiFreqParams) -> float:
    """The offset slope a pass is tracked with when no calibrated ground goes with it. After one
    calibration distance the ground cannot be told from the slope, so the tracker runs in free
    space, and the slope fitted with no ground is the one that ranges the calibration's own
    distance right (as the stopped-tag solver does then): the slope fitted together with a
    ground, without that ground, leaves its tilt at the calibration's distance as a bias on every
    range. A fresh installation of the second physical model (an antenna 1.4 m up over a wet
    road, calibrated at 10 m) was tracked 1.3 m short over whole passes at 5, 15 and 30 m/s,
    sigma 0.5 m, flagged ok."""
    if params.one_calibration_distance and params.free_space_slope_rad_per_hz is not None:
        return params.free_space_slope_rad_per_hz
    return params.offset_slope_rad_per_hz


def tracker_geometries(params: MultiFreqParams, motion: MotionPrior) -> tuple[Geometry, ...]:
    """The (lane, tag height, slope, ground) hypotheses for a pass. From a calibration ensemble:
    per tag height its best-fitting member (at most ``TRACKER_MAX_HEIGHTS`` heights, evenly
    spread, the best always in), with its fit as the prior. Without one: the site's height and
    ``TAG_HEIGHT_OFFSETS_M`` about it, each with the calibrated slope and ground. Without the
    geometry behind the lane offsets (an old caller): one hypothesis per lane, as given."""
    if motion.antenna_height_m is None or not motion.lane_laterals_m or motion.tag_height_m is None:
        return ()
    best_at: dict[float, GroundMember] = {}
    # a calibration that could not separate ground and slope (one distance) fits every height
    # with some ground: none of them is a ground to track with, only a spread to report
    for member in params.ground_ensemble if params.ground_separable else ():
        height = member.ground.tag_height_m
        if height not in best_at or member.weight > best_at[height].weight:
            best_at[height] = member
    options: list[tuple[float, float, GroundPath | None, float]] = []
    if best_at:
        heights = sorted(best_at)
        if len(heights) > TRACKER_MAX_HEIGHTS:
            # the heights the calibration fits best (an alias with the opposite Gamma can fit as
            # well as the truth: both must be in), then the rest evenly spread, for vehicles
            # whose tag sits elsewhere than the calibration tag did
            by_fit = sorted(heights, key=lambda h: -best_at[h].weight)
            picked = list(by_fit[:TRACKER_FITTING_HEIGHTS])
            # ... each next one where the picked leave the widest gap (farthest from all of
            # them): the ends of the range alone left a hole between them and the best fits,
            # and a tag 0.8 m lower than the best-fitting aliases (1.55-1.79 m, truth 0.76 m)
            # was ranged 0.5-0.8 m short near the antenna's foot with sigma 0.1 m, flagged ok
            while len(picked) < TRACKER_MAX_HEIGHTS:
                rest = [h for h in heights if h not in picked]
                picked.append(max(rest, key=lambda h: min(abs(h - p) for p in picked)))
            heights = sorted(picked)
        options = [
            (h, best_at[h].slope_rad_per_hz, best_at[h].ground, math.log(max(best_at[h].weight, 1e-12)))
            for h in heights
        ]
    else:
        ground = params.ground if params.ground_separable else None
        for delta in TAG_HEIGHT_OFFSETS_M:
            h = max(motion.tag_height_m + delta, 0.2)
            path = (
                None
                if ground is None
                else GroundPath(ground.antenna_height_m, h, ground.reflection, ground.permittivity, ground.pattern)
            )
            options.append((h, tracking_slope(params), path, 0.0))
    # the site's height first: a height whose offset is within SAME_OFFSET_M of one already in,
    # with no ground to tell them apart, is the same hypothesis (an antenna at tag height sees
    # 0.6 m lower and 0.6 m higher tags at one offset) and would only double the bank
    site_height = motion.tag_height_m
    options.sort(key=lambda o: abs(o[0] - site_height))
    geometries: list[Geometry] = []
    for lane in range(len(motion.lane_offsets_m)):
        kept: list[Geometry] = []
        for h, slope, ground, log_prior in options:
            offset = motion.lane_offset(lane, h)
            grounded = ground is not None and ground.active
            if not grounded and any(abs(g.offset_m - offset) < SAME_OFFSET_M and g.ground is None for g in kept):
                continue
            kept.append(Geometry(lane, offset, h, slope, ground if grounded else None, log_prior))
        geometries += kept
    return tuple(geometries)


def stopped_limits(range_limits: tuple[float, float]) -> tuple[float, float]:
    """The ranges a stopped tag may be at: a moving tag is on the road, no nearer than its
    lanes, but a stopped one may be anywhere in the beam (a tag on the verge 2 m from the antenna,
    searched only beyond the lanes' 4 m, took the best of the wrong ranges, 30-50 m, flagged ok),
    though not inside the antenna's own near field."""
    return (NEAREST_STOPPED_TAG_M, range_limits[1])


@dataclass
class MultiFreqEstimator:
    """rfidnav's default ranging: a stopped tag gets the zero-velocity periodogram of
    ``StaticRanger``; a moving one the road-coordinate EKF bank of ``tracker.PhaseTracker``."""

    params: MultiFreqParams = field(default_factory=MultiFreqParams)
    hindsight: Hindsight | None = None  # offline ranging in three passes (``tracker.Hindsight``)
    ok_without_velocity = True  # the motion comes from the phase; the injected speed is a prior
    static: StaticRanger = field(init=False)
    stillness: StillnessDetector = field(default_factory=StillnessDetector, init=False)
    _recent: deque[PhaseRead] = field(default_factory=lambda: deque(maxlen=RECENT_READS), init=False)  # ~2 s and more
    # the same reads' (time, Doppler or NaN, frequency), a ring written at ``_doppler_next``: the
    # Doppler stillness test reads them as arrays (walking the deque was a seventh of the
    # pipeline benchmark's ranging time)
    _doppler_rows: np.ndarray = field(default_factory=lambda: np.zeros((RECENT_READS, 3)), init=False)
    _doppler_next: int = field(default=0, init=False)
    tracker: PhaseTracker | None = field(default=None, init=False)
    _doppler_still: bool = field(default=False, init=False)
    _doppler_judged_s: float = field(default=-math.inf, init=False)
    # pass 1 of a hindsight: the ok estimate waiting to be confirmed (bank, its best, when, hops then)
    _candidate: tuple[int, int, Resolution, int] | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        self.static = StaticRanger(self.params)

    @property
    def last_range_m(self) -> float | None:
        if self.tracker is not None and self.tracker.x is not None:
            return self.tracker.result().range_m
        return self.static.last_range_m

    def update(
        self,
        time_s: float,
        frequency_hz: float,
        phase_rad: float,
        rssi_dbm: float | None,
        motion: MotionPrior,
        range_limits: tuple[float, float],
        doppler_hz: float | None = None,
    ) -> MultiFreqResult | None:
        if motion.stopped:
            self.tracker = None
            return self.static.update(time_s, frequency_hz, phase_rad, rssi_dbm, stopped_limits(range_limits))
        self.static.reset()  # the tag moves: the stopped tag's reads belong to another range
        if self.tracker is None:
            self.tracker = PhaseTracker(
                motion.lane_offsets_m,
                motion.radial_sign < 0,
                range_limits,
                TrackerParams(
                    offset_slope_rad_per_hz=tracking_slope(self.params),
                    rssi_at_1m_dbm=self.params.rssi_at_1m_dbm,
                    channel_offset_sigma_rad=self.params.channel_offset_sigma_rad,
                    ground=self.params.ground,
                    ground_range_error=self.params.ground_range_error,
                ),
                tracker_geometries(self.params, motion),
                self.hindsight,
            )
        speed = None if motion.speed_mps is None else (motion.speed_mps, motion.speed_sigma_mps)
        result = self.tracker.update(
            time_s,
            frequency_hz,
            phase_rad,
            max(self.static.phase_sigma(rssi_dbm), self.params.tracker_phase_floor_rad),
            speed,
            motion.speed_time_s,
            rssi_dbm,
            doppler_hz,
        )
        if result is None:
            return None
        channels = len(self.tracker.channels)
        spread = ensemble_spread_m(self.params.ground_ensemble, result.range_m)
        sigma = math.sqrt(result.sigma_m**2 + spread**2 + self.params.slope_range_sigma_m**2)
        along_sigma = result.along_sigma_m
        ground = self.params.ground
        if not self.params.ground_separable and (self.params.ground_ensemble or ground is not None):
            # the tracker took no ground from a calibration that could not tell it from the slope:
            # the unknown reflection moves the apparent range by up to its excess path, as for a
            # stopped tag (see the stopped-tag solver)
            first = self.params.ground_ensemble[0].ground if self.params.ground_ensemble else ground
            assert first is not None
            excess = unseparated_ground_sigma_m(self.params, first, result.range_m)
            sigma = max(sigma, excess)
            if along_sigma is not None and result.along_m is not None:
                # a range error dr is an along-road error dr r / |u| (capped near closest approach)
                stretch = min(result.range_m / max(abs(result.along_m), 1e-3), MAX_ALONG_STRETCH)
                along_sigma = max(along_sigma, excess * stretch)
        return MultiFreqResult(
            range_m=result.range_m,
            sigma_m=sigma,
            range_rate_mps=result.range_rate_mps,
            reads_used=self.tracker.reads,
            channels=channels,
            warming_up=channels < 3,
            ambiguous=result.ambiguous,
            crlb_sigma_m=result.sigma_m,
            lane_index=result.lane_index,
            lane_probability=result.lane_probability,
            along_m=result.along_m,
            along_mean_m=result.along_mean_m,
            along_sigma_m=along_sigma,
            speed_mps=result.speed_mps,
            offset_m=result.offset_m,
        )

    def _link_disagrees(self, range_m: float, pattern_gain_db: float = 0.0) -> bool:
        """A sanity check with a calibrated link: the mean RSSI of the recent reads against the
        path-loss line at ``range_m`` with the antenna's off-axis gain bound there,
        P1 - 40 log10 r + gain.

        - Far louder (> RSSI_MARGIN_DB above the line plus what the ground adds there): fading
          only ever makes a read weaker, and the ground's reflection louder only where it arrives
          in phase with the direct path (``_ground_gain_db``: the estimate's own explanation's
          two-ray gain, 0 where it predicts none or a null), so the tag is nearer (or nearer the beam) than
          the estimate. This catches an across-road antenna's pass tracked 45 m down the road, 80
          degrees out of its beam, and a departing pass ranged 3 m long where the beam gives
          -10 dB (training world 303, 15 dB too loud). Without the ground term, departing passes
          25-50 m out under a 4 m high antenna, where the reflection is in phase and adds 11 dB,
          were flagged at the true range: 14 % of the 30 m/s estimates of training worlds 200-223,
          0.03 m RMSE. A bound of 12 dB everywhere (a reflection with |Gamma| -> 1 in phase) let
          world 303's through.
        - Far quieter (> QUIET_MARGIN_DB below): a deep fade averages out over 20 reads on several
          channels (a blocked line of sight is flagged too, which only costs an estimate); e.g. a
          30 m/s phase-only departure tracked at 8 m while 25 m away, 20 dB too quiet.

        Either way the phases have locked on a range the link does not support: the estimate is not
        ok, whatever the phases' own agreement.

        After a calibration at one distance P1 holds the ground's fade there as well, which that
        recording cannot tell apart (every channel fades alike): a recording in a two-ray null
        puts P1 arbitrarily low, one where the reflection arrives in phase up to 12 dB high, and
        no ground is known to predict what the reflection adds where the estimate is. So only the
        quiet side is tested then, its margin widened by those 12 dB. With the full check, on
        the second physical model's README flow (one recording at 10 m), the link alone flagged
        36 % of the 5 m/s estimates of report installations 1000-1023 (the live service's, before
        any hindsight), 79-95 % of them within 0.5 m: single passes ran from 16 dB below the line
        to 19 dB above it."""
        recent = [r.rssi_dbm for r in list(self._recent)[-20:] if r.rssi_dbm is not None]
        if self.params.rssi_at_1m_dbm is None or len(recent) < 5:
            return False
        line = self.params.rssi_at_1m_dbm - 40.0 * math.log10(max(range_m, 0.5)) + pattern_gain_db
        mean = sum(recent) / len(recent)
        if self.params.one_calibration_distance:
            return mean < line - QUIET_MARGIN_DB - GROUND_GAIN_BOUND_DB
        return mean > line + self._ground_gain_db(range_m) + RSSI_MARGIN_DB or mean < line - QUIET_MARGIN_DB

    def _ground_gain_db(self, range_m: float) -> float:
        """What the tracker's best explanation's ground adds to the round trip's power at this
        range, over the recent reads' channels: 0 to GROUND_GAIN_BOUND_DB (a predicted null is not
        trusted to make the link check stricter); UNKNOWN_GROUND_GAIN_DB without a ground."""
        ground = self.tracker.best_ground() if self.tracker is not None else None
        if ground is None:
            return UNKNOWN_GROUND_GAIN_DB
        freqs = np.array([r.frequency_hz for r in list(self._recent)[-20:]], dtype=float)
        gain = float(np.mean(ground.power_gain_db(freqs, range_m)))
        return min(max(gain, 0.0), GROUND_GAIN_BOUND_DB)

    def _doppler_disagrees(self, time_s: float, result: MultiFreqResult) -> bool:
        """The lock's range rate against the reader's Doppler of the last 20 reads, each compared
        with the rate the lock predicts at its own time (the rate swings through zero within a
        few tenths of a second at closest approach). Inside the filter a Doppler read is one
        observation among many, with an outlier floor; a lobe 2-3 m/s off the Doppler (6 sigma
        on every read) kept the lead and was flagged ok. Their mean must agree."""
        if self.tracker is None or result.along_m is None or result.speed_mps is None or result.offset_m is None:
            return False
        recent = self._recent_radial_mps()
        if not recent:
            return False
        sign = -1.0 if self.tracker.approaching else 1.0
        u, v, offset_sq = result.along_m, result.speed_mps, result.offset_m**2
        residuals = []
        for read_time_s, measured in recent:
            u_i = u - sign * v * (time_s - read_time_s)
            r_i = max(math.sqrt(u_i * u_i + offset_sq), 1e-3)
            residuals.append(measured - sign * v * u_i / r_i)
        sigma = abs(float(doppler_to_radial_mps(self.tracker.params.doppler_sigma_hz, FCC_HOP_TABLE_HZ[0])))
        biased = abs(sum(residuals) / len(residuals)) > 3.0 * sigma / math.sqrt(len(residuals)) + DOPPLER_SLACK_MPS
        # ... and so must their spread: across the beam of an across-road antenna the radial speed
        # swings from +7 to -7 m/s within the last 20 reads, so a lock that thought the car was
        # crawling (3 m/s against 28) had a mean residual near zero and was flagged ok 3 m off.
        # The median |residual| of honest reads is 0.67 sigma.
        spread = float(np.median(np.abs(residuals))) > DOPPLER_SPREAD_SIGMAS * sigma + DOPPLER_SLACK_MPS
        return biased or spread

    def _slow_lock_on_a_still_doppler(self, result: MultiFreqResult) -> bool:
        """Phase only, a lock slower than the tracker's least blind speed on a tag whose recent
        reads' Doppler says it does not move radially: nothing has shown the tag moving, and a
        slow lock's range then rests on the lock alone. Stopped tags 35-40 m off that the
        stillness test missed (their phases too weak to cohere a dwell at a time), their Doppler
        ~0, were locked at 7-8 m as if crawling past closest approach and flagged ok: 3.6 % of the
        ok estimates of the pipeline benchmark's 100 emulated tags (``benchmarks.reader_tags``),
        off by 20-32 m. (Without Doppler the tracker's least blind speed holds already; with it, an
        honest slow pass shows its radial speed in its Doppler, ~1 m/s at 1 m/s.)"""
        if self.tracker is None or result.speed_mps is None:
            return False
        if abs(result.speed_mps) >= self.tracker.params.blind_min_speed_mps:
            return False
        recent = self._recent_radial_mps()
        return bool(recent) and abs(sum(radial for _, radial in recent) / len(recent)) < STILL_DOPPLER_MPS

    def _doppler_says_still(self, now_s: float) -> bool:
        """The reader's Doppler of the last DOPPLER_STILL_S: every read of it carries one, they
        span it, and in each of its DOPPLER_STILL_CHUNKS parts the mean radial speed is within
        DOPPLER_STILL_MPS (a tag past closest approach at walking pace turns its radial speed
        from - to + across the window, and its parts say so). Far stopped tags read at -78 to
        -80 dBm never pass the phase test (their dwells too weak to cohere) and stayed with the
        tracker, never ok, at two thirds of the pipeline benchmark's ranging time."""
        if now_s - self._doppler_judged_s < DOPPLER_STILL_EVERY_S:
            return self._doppler_still  # judged a moment ago (the judgement walks every kept read)
        self._doppler_judged_s = now_s
        if not self._recent or self._recent[-1].doppler_hz is None:
            return False
        oldest = self._recent[0].time_s
        full = len(self._recent) == self._recent.maxlen
        if oldest > now_s - DOPPLER_STILL_S and not (full and now_s - oldest >= DOPPLER_STILL_S / 2):
            return False  # the window is not covered yet (at a few hundred reads a second: what is kept)
        start = max(oldest, now_s - DOPPLER_STILL_S)
        # the kept reads since ``start``, newest first (the order the sums below were taken in)
        rows = self._doppler_rows
        kept = len(self._recent)
        if kept == rows.shape[0]:
            rows = np.concatenate((rows[self._doppler_next :], rows[: self._doppler_next]))
        else:
            rows = rows[:kept]
        before = np.flatnonzero(rows[:, 0] < start)
        window = rows[int(before[-1]) + 1 if before.size else 0 :][::-1]
        if np.isnan(window[:, 1]).any():  # a read without the reader's Doppler
            return False
        if window.shape[0] < DOPPLER_STILL_MIN_READS:
            return False
        times, dopplers, frequencies = window[:, 0], window[:, 1], window[:, 2]
        width = max((now_s - start) / DOPPLER_STILL_CHUNKS, 1e-9)
        parts = np.minimum(((times - start) / width).astype(int), DOPPLER_STILL_CHUNKS - 1)
        counts = np.bincount(parts, minlength=DOPPLER_STILL_CHUNKS)
        if counts.min() < 3:
            return False
        radial = doppler_to_radial_mps(dopplers, frequencies)
        means = np.bincount(parts, weights=radial, minlength=DOPPLER_STILL_CHUNKS) / counts
        limit = DOPPLER_STAY_STILL_MPS if self._doppler_still else DOPPLER_STILL_MPS
        return bool(np.all(np.abs(means) <= limit))

    def _note_lock(self, time_s: float, result: MultiFreqResult, ok: bool) -> None:
        """Pass 1 of a ``Hindsight``: a bank's resolution is an ok estimate that a later one, after
        a channel hop (the absolute range tested afresh), confirms: its best hypothesis then is
        the same one, or still lives within two of its sigmas. An ok that none confirmed: a
        30 m/s pass of the second physical model was ok for three reads 1.9 m short (sigma
        0.8 m), then never again; taken as the winner, it put the half second before it 2.1 m
        short too, flagged ok."""
        assert self.hindsight is not None and self.tracker is not None
        bank, best = self.tracker.bank_id, self.tracker.best_id
        if not ok or bank is None or best is None or bank in self.hindsight.found:
            return
        candidate = self._candidate
        if candidate is not None and candidate[0] == bank and self.tracker.hops > candidate[3]:
            winner_range = self.tracker.hypothesis_range(candidate[1])
            if candidate[1] == best or (
                winner_range is not None and abs(winner_range - result.range_m) <= 2.0 * result.sigma_m
            ):
                self.hindsight.found[bank] = (candidate[1], candidate[2])
                return
        if candidate is None or candidate[0] != bank or self.tracker.hops > candidate[3]:
            resolution = Resolution(time_s, result.sigma_m, result.lane_probability or 0.0)
            self._candidate = (bank, best, resolution, self.tracker.hops)

    def _keep(self, read: PhaseRead) -> None:
        """The read among the recent ones the checks look back on (the deque and its Doppler ring)."""
        self._recent.append(read)
        self._doppler_rows[self._doppler_next] = (
            read.time_s,
            math.nan if read.doppler_hz is None else read.doppler_hz,
            read.frequency_hz,
        )
        self._doppler_next = (self._doppler_next + 1) % RECENT_READS

    def _recent_radial_mps(self) -> list[tuple[float, float]]:
        """(time, radial speed) from the reader's Doppler of the last 20 reads that carry one; none
        when fewer than 5 do (too few to test a lock against)."""
        recent = [
            (r.time_s, float(doppler_to_radial_mps(r.doppler_hz, r.frequency_hz)))
            for r in list(self._recent)[-20:]
            if r.doppler_hz is not None
        ]
        return recent if len(recent) >= 5 else []

    def estimate(self, read: PhaseRead, context: ReadContext) -> Estimate | None:
        motion = context.motion
        was_still = self.stillness.still or self._doppler_still
        self._keep(read)
        phases_still = self.stillness.update(read.time_s, read.frequency_hz, read.phase_rad)
        self._doppler_still = motion.speed_mps is None and self._doppler_says_still(read.time_s)
        if (phases_still or self._doppler_still) and motion.speed_mps is None:
            # no speed report, but the phases stand still (or, for a tag too weak for its
            # phases to cohere a dwell at a time, the reader's Doppler does): the stopped-tag
            # solver (still flagged no_velocity), started on the reads of the still streak; a
            # dwell that turns hands the tag back to the tracker
            motion = replace(motion, speed_mps=0.0, speed_sigma_mps=0.0)
            if not was_still:
                start = self.stillness.streak_started_s if phases_still else read.time_s - DOPPLER_STILL_S
                if start is None:
                    start = read.time_s
                self.tracker = None
                self.static.reset()
                for earlier in list(self._recent)[:-1]:
                    if earlier.time_s >= start:
                        self.static.update(
                            earlier.time_s,
                            earlier.frequency_hz,
                            earlier.phase_rad,
                            earlier.rssi_dbm,
                            stopped_limits(context.range_limits_m),
                        )
        result = self.update(
            read.time_s,
            read.frequency_hz,
            read.phase_rad,
            read.rssi_dbm,
            motion,
            context.range_limits_m,
            read.doppler_hz,
        )
        if result is None:
            return None
        # (the stopped-tag solver has its own lobe test; a calibrated P1 also carries the
        # calibration positions' antenna-pattern loss, which would flag good static ranges)
        gain = 0.0
        if result.along_m is not None and result.lane_index is not None:
            gain = motion.pattern_gain_db(result.along_m, result.lane_index)
        ambiguous = result.ambiguous or (self.tracker is not None and self._link_disagrees(result.range_m, gain))
        # Phase alone (no injected speed, no Doppler) is judged by the tracker's own tests, with a
        # stricter fit test and a least speed (``TrackerParams.fit_outliers_blind``,
        # ``blind_min_speed_mps``). It used to be never ok: a lobe 6-10 m off, its speed a few
        # millimetres per hop different, fitted as well as the truth; the fit window, jump and
        # lobe-rival tests since then catch those on the training worlds of both models.
        # Phase only after a calibration that could not tell slope from ground (one recording
        # distance): a departing pass's two lanes then fit alike, and the wrong one was flagged
        # ok 4 m off with sigma 0.3 m (66 % of such estimates on held-out departing worlds).
        # Ranged, but not ok; a calibration at three or more distances lifts this. (Lifted
        # without it, the training worlds showed nothing ok and far off, the second model's
        # report worlds 8 % of the phase-only estimates, up to 3.9 m RMSE in a world.)
        if self.tracker is not None and motion.speed_mps is None and not self.params.ground_separable:
            ambiguous = True
        ambiguous = ambiguous or self._doppler_disagrees(read.time_s, result)
        if motion.speed_mps is None and self._slow_lock_on_a_still_doppler(result):
            ambiguous = True
        flags = ((RangeQuality.WARMING_UP,) if result.warming_up else ()) + (
            (RangeQuality.AMBIGUOUS,) if ambiguous else ()
        )
        if self.hindsight is not None and self.tracker is not None:
            self._note_lock(read.time_s, result, ok=not flags)
        return Estimate(
            range_m=result.range_m,
            sigma_m=max(result.sigma_m, 1e-4),
            range_rate_mps=result.range_rate_mps,
            reads_used=result.reads_used,
            flags=flags,
            used_velocity=context.motion.speed_mps is not None,
            lane_index=result.lane_index,
            lane_probability=result.lane_probability,
            # on the road's own axis (s of the tag minus s of the antenna's foot), as fusion wants it
            along_road_m=(
                None
                if result.along_mean_m is None
                else motion.radial_sign * motion.road_direction * result.along_mean_m
            ),
            along_sigma_m=result.along_sigma_m,
        )
