"""The measurement model the multi-frequency estimators share: constants, reader/tag parameters,
per-read phase noise, what the site and the injected speed say about a tag's motion, and the
result both estimators return."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from rfidnav.schemas.rf_bands import SPEED_OF_LIGHT_MPS as C
from rfidnav.schemas.site import off_boresight_rad, parabolic_gain_db
from rfidnav.services.ranging.multipath import GroundPath

K = 8 * math.pi / C  # doubled phase per metre per hertz
# An uncalibrated reader's offset slope: group delay of the reader, cable and antenna, seen from
# 2e-9 to 3e-7 rad/Hz (up to ~7 m of range); without a calibration ranging says so in its sigma
UNCALIBRATED_SLOPE_SIGMA_RAD_PER_HZ = 1.5e-7
TWO_PI = 2 * math.pi


# What the stopped-tag ranger and the moving-tag tracker both assume of reader and tag (the
# ranger hands its own values on to the tracker it builds):
# the random per-channel offset (reported phase) that repeated reads on a channel share;
# Impinj-class readers show a few hundredths of a radian between channels after calibration
CHANNEL_OFFSET_SIGMA_RAD = 0.05
# Coarse RSSI ranging, P(r) = P1 - 40 log10 r, needs P1 of this reader, antenna, cable and tag:
# link budgets differ by 10-20 dB between installations, so P1 comes from a calibration
# (`rfidnav calibrate`) or not at all; a constant here would be evidence for the wrong range.


@dataclass(frozen=True)
class GroundMember:
    """One explanation of the calibration recordings (``calibration.GroundHypothesis``) as the
    stopped-tag solver uses it: its ground path (with its tag height), its slope, its weight."""

    ground: GroundPath
    slope_rad_per_hz: float
    weight: float


def from_one_distance(separable: bool, distances_m: Iterable[float]) -> bool:
    """A calibration that could not separate ground and slope, all of whose recordings stood at
    one distance (``rfidnav calibrate``'s warning and ranging's rules after it share this)."""
    return not separable and len(set(distances_m)) <= 1


@dataclass(frozen=True)
class MultiFreqParams:
    phase_sigma_rad: float = 0.1  # at good signal
    good_signal_dbm: float = -65.0  # below it phase noise grows as 1/amplitude
    max_phase_sigma_rad: float = 1.0
    # A moving tag's reads are weighted as if no phase were better than this: the model's own
    # error (a tag height or lateral offset a centimetre off, the ground, the antenna's phase
    # centre) drifts along a pass, and a filter that trusts 0.1 rad reads that far locked
    # a departing 30 m/s pass 3.7 m off, in the wrong lane and sure of it (sigma 0.26 m), when
    # the tag rode 1 cm above the site's height; at exactly the site's height the same pass
    # ranged to 0.08 m. 0.2 was the best of 0.1 / 0.2 / 0.3 on training seeds 0-11.
    tracker_phase_floor_rad: float = 0.2
    channel_offset_sigma_rad: float = CHANNEL_OFFSET_SIGMA_RAD
    max_window_s: float = 20.0  # a stopped tag's reads kept for the periodogram
    # a stopped tag is solved again at most at 5 Hz (its range does not change; the last solve is
    # reported with every read between): the periodogram is most of a stopped tag's cost
    min_interval_s: float = 0.2
    min_channels: int = 3
    offset_slope_rad_per_hz: float = 0.0  # calibrated m of phi_o(f) = m f + b
    rssi_at_1m_dbm: float | None = None  # calibrated P1; None: RSSI says nothing of the range
    rssi_sigma_db: float = 6.0
    ground: GroundPath | None = None  # calibrated two-ray ground reflection (None: free space)
    # what else explains the calibration as well; the stopped-tag solver marginalizes over it
    ground_ensemble: tuple[GroundMember, ...] = ()
    ground_separable: bool = True  # False: the calibration could not tell its ground from its slope
    calibration_distances_m: tuple[float, ...] = ()  # where that calibration's recordings were made
    # the offset slope that explains that calibration with no ground at all (None: an older file).
    # After a calibration that could not separate the two, the stopped-tag solver ranges with it
    # in free space: exact where the calibration was recorded, off elsewhere only by how much the
    # ground's bias changes, which its sigma floor covers (see ``StaticRanger._solve``)
    free_space_slope_rad_per_hz: float | None = None
    # what is known of the offset slope m beyond its value: 0 when calibrated, else the spread of
    # readers and cables (UNCALIBRATED_SLOPE_SIGMA_RAD_PER_HZ), counted in every sigma as range
    offset_slope_sigma_rad_per_hz: float = 0.0

    @property
    def one_calibration_distance(self) -> bool:
        """Whether the calibration could not tell its ground from its slope because all its
        recordings stood at one distance: its ground and its link are known there only."""
        return from_one_distance(self.ground_separable, self.calibration_distances_m)

    @property
    def slope_range_sigma_m(self) -> float:
        """The offset slope's uncertainty as range: m c / (4 pi) (thesis eq. 3.2)."""
        return self.offset_slope_sigma_rad_per_hz * C / (4 * math.pi)

    # how far the fitted ground's Gamma may be from the real one (relative): a real road is rough,
    # lossy and not flat, none of which a one-parameter fit holds; the stopped-tag solver turns it
    # into per-channel phase uncertainty (largest near a two-ray null)
    ground_model_error: float = 0.25
    # the stopped-tag range is the mean of the ground posterior's main mode, the run of ranges
    # around its peak above this share of it (0: the whole posterior's mean; see static_solver)
    posterior_mode_floor: float = 0.05
    # the share of the reflection's range bias bound (``GroundPath.range_bias_bound``) that stays
    # after calibration: the reflected path's carrier phase turns once per ~0.1 m of tag height
    # under a high antenna, and no vehicle's tag height is known to centimetres
    ground_range_error: float = 0.3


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
    # the geometry behind the offsets, so that other tag heights can be tried: each lane centre's
    # horizontal distance from the antenna, the antenna's height and the site's tag height
    lane_laterals_m: tuple[float, ...] = ()  # signed: lane centre minus antenna, across the road
    antenna_height_m: float | None = None
    tag_height_m: float | None = None
    # where the antenna looks, to say what it could hear: its yaw in road coordinates (0: along +s),
    # its half-power beamwidth, and which way the road's traffic runs (+1: towards +s)
    antenna_yaw_deg: float | None = None
    antenna_down_tilt_deg: float | None = None
    beamwidth_deg: float | None = None
    road_direction: int = 1

    def off_boresight_rad(self, along_m: float, lane_index: int) -> float | None:
        """The angle off the antenna's boresight of a tag at the tracker's along-road coordinate u
        in this lane: u runs against traffic for an antenna facing it (``radial_sign`` -1), with it
        otherwise. In the road plane, or in 3-D for an antenna with a down-tilt."""
        if self.antenna_yaw_deg is None or not self.lane_laterals_m:
            return None
        ds = self.radial_sign * self.road_direction * along_m
        dz = (self.tag_height_m or 0.0) - (self.antenna_height_m or 0.0)
        dy = self.lane_laterals_m[lane_index]
        return off_boresight_rad(self.antenna_yaw_deg, self.antenna_down_tilt_deg, ds, dy, dz)

    def pattern_gain_db(self, along_m: float, lane_index: int) -> float:
        """The antenna's gain there relative to boresight, from the standard parabolic pattern
        (``site.parabolic_gain_db``): a bound a real patch meets or beats off-axis, not a model of
        this antenna's lobes."""
        angle = self.off_boresight_rad(along_m, lane_index)
        if angle is None or not self.beamwidth_deg:
            return 0.0
        return float(parabolic_gain_db(math.degrees(angle), self.beamwidth_deg))

    def lane_offset(self, lane_index: int, tag_height_m: float) -> float:
        """Closest-approach distance to a lane for a tag at this height."""
        if self.antenna_height_m is None or not self.lane_laterals_m:
            return self.lane_offsets_m[lane_index]
        return math.hypot(self.lane_laterals_m[lane_index], self.antenna_height_m - tag_height_m)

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
    along_m: float | None = None  # a moving tag's along-road distance from the antenna's foot (tracker's u)
    speed_mps: float | None = None  # ... and its along-road speed (tracker's v)
    offset_m: float | None = None  # ... and its closest-approach distance from the antenna
    along_mean_m: float | None = None  # the tracker's posterior mean of u, and its sigma
    along_sigma_m: float | None = None
