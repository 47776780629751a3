"""Fusion core: per-vehicle tracks in road coordinates from ranges and velocity reports.

The thesis's 2-state filter (eqs. 2.12-2.18) tracks range and range rate. Here the state is kept
in road coordinates instead, x = [s, v] (along-road position and speed), with a
constant-velocity model driven by continuous white-noise acceleration, so velocity reports
(speed along the road) apply directly and several antennas and RSUs feed one track. A moving
tag's estimate says where along the road the estimator has it (``along_road_m``, on the right
side of the antenna and at the tag height it found), and fusion takes that as a measurement of
s; a stopped tag's is a range, h(x) = sqrt((s - s_a)^2 + d_perp^2) from the site's antenna pose.
Each estimate counts for what its estimator learnt since its previous one (the estimates are a
filter's output, not independent measurements). The lane is not observable from one range, but
it is from the shape of r(s) along a pass and from the estimator's lane posterior: each track
runs one extended Kalman filter per lane hypothesis and weights them. Innovations beyond a
chi-square gate are rejected and counted; a track coasts through gaps with growing covariance.

A vehicle that runs RFID-ANS knows its own lane from the road tags under it (right at ~99 % of
tag passages in the lane-positioning study), and its ``lane_position`` reaches the RSU over V2X
(the Zenoh link): its lane weighs in while it is fresh. From the roadside alone the lane can be
unobservable: a vehicle stopped 28 m from the antenna gives ranges that fit both lanes.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from pydantic import BaseModel

from rfidnav.schemas.messages import (
    FoxgloveTime,
    FusedTrack,
    LanePosition,
    LocationFix,
    RangeEstimate,
    RangeQuality,
    SceneUpdate,
    SimStatus,
    VelocityReport,
)
from rfidnav.schemas.site import Antenna, Lane, Road, Site, perpendicular_offset
from rfidnav.services.common.core import CoreBase, Output
from rfidnav.services.common.fleet_keys import FleetKeys
from rfidnav.services.common.speed_report import speed_bias_var, speed_white_var
from rfidnav.services.common.streams import Admission, StreamClock
from rfidnav.services.common.velocity_auth import check_report
from rfidnav.services.fusion.scene import frame_transforms, site_scene, vehicle_entity

GATE_CHI2 = 9.0  # 3 sigma on a 1-D innovation
MIN_RANGE_SIGMA_M = 0.03
LANE_FORGETTING = 0.97  # lets the lane weights follow a lane change
LANE_HINT_WEIGHT = 0.5  # per estimate that names a lane without a probability
LANE_PROBABILITY_RANGE = (0.02, 0.98)  # the estimator's lane posterior is trusted this far, no further
STOPPED_SPEED_MPS = 0.5
REINIT_AFTER_GATED = 15
TRACK_PUBLISH_INTERVAL_S = 0.1  # a track updated by speed reports alone, within 0.5 s of its last range
COASTING_AFTER_S = 0.5  # no range for this long: the track coasts on the motion model and speed
DROP_AFTER_S = 120.0
WANTED_FOR_S = 5.0  # a vehicle's V2X speed is wanted while its track was ranged this recently
NEAR_ANTENNA_M = 60.0  # ... or while a neighbour has it this close to one of this RSU's antennas
MIN_STALE_WINDOW_S, MAX_STALE_WINDOW_S = 0.3, 2.0  # velocity report age against its track, see _stale_window
SITE_SCENE_PERIOD_S = 5.0  # the Foxglove site scene and road frames, resent this often (message time)
VEHICLE_SCENE_INTERVAL_S = 0.1  # the 3D vehicles of an RSU at most this often (10 Hz is smooth to look at)
# ... and at most this many vehicle entities a second per RSU, the scene's interval stretched up
# to MAX_VEHICLE_SCENE_INTERVAL_S (within the entities' 1 s lifetime) for more vehicles: at 100
# tags a 3D vehicle for every second range was 15 % of the fusion process, and fusion fell behind.
# The tracks are what fusion is for; the 3D panel of a busy RSU slows to 2 Hz first.
VEHICLE_ENTITIES_PER_S = 200
MAX_VEHICLE_SCENE_INTERVAL_S = 0.5


@dataclass(frozen=True)
class FusionParams:
    # The vehicle's acceleration as continuous white noise of this spectral density (m^2/s^3):
    # the position and speed uncertainty it adds over a time does not depend on how often the
    # track is predicted. (A piecewise-constant acceleration per prediction step, as before, adds
    # almost nothing at 200 estimates a second, and over a gap between RSUs one random
    # acceleration for the whole gap ties position to speed, so the first speed report after it
    # claimed to know the position to 0.46 m when it was 2.6 m off.) 2.25: +-1.5 m/s^2 held for
    # about a second, as in ordinary driving.
    accel_psd_m2ps3: float = 2.25
    initial_speed_mps: float = 25.0
    initial_speed_sigma_mps: float = 15.0
    velocity_latency_s: float = 0.0
    # how often the vehicle's own RFID-ANS lane is right (the study: 98.6-99.3 % of tag passages
    # with lane changes), and for how long after its time a report still says where it is
    vehicle_lane_reliability: float = 0.98
    vehicle_lane_max_age_s: float = 2.0
    # A ranging estimate is a filter's output: one antenna's successive estimates share most of
    # their error (at 5 m/s a correlation of 0.56 after 1 s), so counted as independent at the
    # read rate they made the fused covariance far too small. Each antenna's stream adds only
    # the information its estimator gained since its previous estimate (its variance shrinking)
    # plus, as the estimator's dynamics forget, one whole estimate's worth per this long.
    estimate_correlation_s: float = 1.0
    # A neighbouring RSU's track of the vehicle seeds this RSU's track when its first range
    # arrives (the vehicle's state travels with it along the corridor), if it is no older than this.
    handover_max_age_s: float = 30.0
    # A speed report's error is mostly the speedometer's scale (tyre wear, pressure, load), the
    # same in every report of a pass: a bias b, a state of the track's filter ([s, v, b]; a report
    # measures v + b), its prior this share of the speed (as ranging's tracker holds it,
    # ``TrackerParams.speed_scale_sigma``), the rest of the report's variance white. Counted as
    # independent, 20 reports a second made a coasting track sure of its place to 0.4 m after
    # 10 s when a 1 % scale error moves it 2.5 m, and the next RSU refused the handover.
    speed_scale_sigma: float = 0.01
    # A coasting track (no range for COASTING_AFTER_S) is published at most this often. It is a
    # prediction, and at 10 Hz, as before, it was ~70 % of a corridor's track and location-fix
    # publications (100 vehicles, 8 RSUs: ~100 of ~140 tracks a second), each received by the
    # recorder, both neighbouring RSUs and any back office: on a virtualised host every message
    # costs its sender and each receiver ~0.3 ms of CPU (`rfidnav bench`'s bare-zenoh rows).
    # The next RSU's handover predicts the neighbour's latest track forward, so an older one costs
    # it only the prediction's growth over the extra half second.
    coast_publish_interval_s: float = 0.5


# The filter's state is [s, v, b]: along-road position, speed, and the speed reports' bias.
_POSITION = np.array([[1.0, 0.0, 0.0]])  # the measurement rows of s and of a speed report (v + b)
_SPEED_REPORT = np.array([[0.0, 1.0, 1.0]])
_IDENTITY = np.eye(3)


def _update_1d(ekf: ExtendedKalmanFilter, h: np.ndarray, z: float, predicted: float, r: float) -> None:
    """filterpy's ``update`` for one scalar measurement (row ``h``, its prediction at the prior
    state, variance ``r``), the same operations in the same order: the gain through 1/S and the
    Joseph-form covariance. Without the general case's overhead (a 1x1 inverse through scipy, the
    callbacks, the bookkeeping arrays) it is ~5x cheaper: a busy RSU's fusion does this for every
    range and every speed report of every lane hypothesis."""
    p = ekf.P
    pht = p @ h.T
    k = pht * (1.0 / (float((h @ pht)[0, 0]) + r))
    ekf.x = ekf.x + k * (z - predicted)
    i_kh = _IDENTITY - k @ h
    ekf.P = (i_kh @ p) @ i_kh.T + (k * r) @ k.T


def _ekf(s: float, v: float, var_s: float, var_v: float, var_b: float) -> ExtendedKalmanFilter:
    ekf = ExtendedKalmanFilter(dim_x=3, dim_z=1)
    ekf.x = np.array([[s], [v], [0.0]])
    ekf.P = np.diag([var_s, var_v, var_b])
    return ekf


@dataclass
class _Hypothesis:
    lane: Lane
    ekf: ExtendedKalmanFilter
    log_weight: float = 0.0  # fusion's own evidence: the fit of the range curve r(s)
    # the ranging estimator's latest lane posterior: it integrates every read of the pass already,
    # so it replaces the previous one instead of adding up (its estimates are not independent)
    estimator_log_weight: float = 0.0


@dataclass
class Track:
    epc: str
    road: Road
    time_s: float
    hypotheses: list[_Hypothesis]
    vehicle_id: str | None = None
    rsu_id: str = ""  # the RSU whose range updated the track last
    updates: int = 0
    consecutive_gated: int = 0
    last_range_time_s: float = -math.inf
    last_publish_time_s: float = -math.inf
    # per (RSU, antenna): when its last estimate updated the track, and that estimate's variance
    # (see estimate_correlation_s)
    last_estimate: dict[tuple[str, int], tuple[float, float]] = field(default_factory=dict)
    # per (RSU, antenna): its latest along-road variance and when (see _along_update)
    along_variance: dict[tuple[str, int], tuple[float, float]] = field(default_factory=dict)
    # the vehicle's own lane report (RFID-ANS over V2X): its log weight per hypothesis, and until when
    vehicle_lane_log_weights: tuple[float, ...] = ()
    vehicle_lane_until_s: float = -math.inf
    handed_over_from: str | None = None  # the neighbouring RSU whose track this one started from

    def _log_weights(self) -> list[float]:
        logs = [h.log_weight + h.estimator_log_weight for h in self.hypotheses]
        if self.vehicle_lane_log_weights and self.time_s <= self.vehicle_lane_until_s:
            logs = [a + b for a, b in zip(logs, self.vehicle_lane_log_weights)]
        return logs

    def probabilities(self) -> np.ndarray:
        logs = np.array(self._log_weights())
        probs: np.ndarray = np.exp(logs - logs.max())
        normalised: np.ndarray = probs / probs.sum()
        return normalised

    def best_hypothesis(self) -> _Hypothesis:
        """The most probable lane's filter (the largest log weight: no normalising needed)."""
        logs = self._log_weights()
        return self.hypotheses[logs.index(max(logs))]

    def best(self, probs: np.ndarray | None = None) -> tuple[_Hypothesis, float]:
        probs = self.probabilities() if probs is None else probs
        index = int(np.argmax(probs))
        return self.hypotheses[index], float(probs[index])

    def mixture(self, probs: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Mean and covariance of [s, v] over the lane hypotheses: while the lane is undecided
        the along-road estimate sits between them, with their spread in its covariance."""
        probs = self.probabilities() if probs is None else probs
        states = np.array([h.ekf.x[:, 0] for h in self.hypotheses])
        mean: np.ndarray = (probs[:, None] * states).sum(axis=0)
        spread = states - mean
        covariances = np.array([h.ekf.P for h in self.hypotheses]) + spread[:, :, None] * spread[:, None, :]
        cov: np.ndarray = (probs[:, None, None] * covariances).sum(axis=0)
        return mean, cov


@dataclass
class _NeighbourTrack:
    rsu: str
    track: FusedTrack
    last_ranged_s: float  # the time of its latest update by a range there (not coasting)


@dataclass
class FusionCore(CoreBase):
    site: Site
    params: FusionParams = field(default_factory=FusionParams)
    tracks: dict[str, Track] = field(default_factory=dict, init=False)
    gated: int = 0
    reinitialized: int = 0
    handovers: int = 0  # tracks started from a neighbouring RSU's track
    handovers_refused: int = 0  # ... whose first range here disagreed with it (started afresh)
    _speed_hint: dict[str, tuple[float, float]] = field(default_factory=dict, init=False)
    _vehicle_ids: dict[str, str] = field(default_factory=dict, init=False)  # EPC -> vehicle id (from V2X)
    _last_velocity_sequence: dict[str, int] = field(default_factory=dict, init=False)
    _vehicle_lanes: dict[str, LanePosition] = field(default_factory=dict, init=False)  # vehicle id -> latest
    # EPC -> the neighbouring RSUs' latest track of the tag (least recently heard first)
    _neighbour_tracks: dict[str, _NeighbourTrack] = field(default_factory=dict, init=False)
    max_tracks: int = 5000  # a new tag beyond it is rejected (table_full), counted
    track_idle_s: float = 60.0  # a track with no range this long (message time) is forgotten
    velocity_keys: FleetKeys | None = None  # V2X velocity must carry a valid MAC (None: not checked)
    # the RSU whose key the tracks are published under: an RSU host's own (its access control lets
    # it write only there, whichever RSU's ranges it fuses); None (one fusion for a whole site, as
    # in the sim profile): the RSU whose range updated the track last
    publisher_rsu: str | None = None
    fleet_vehicles: dict[str, str] = field(default_factory=dict)  # EPC -> vehicle id, where enrolled
    _ranges: StreamClock[tuple[str, int, str]] = field(init=False)
    _velocities: StreamClock[str] = field(init=False)
    _velocity_lags: deque[float] = field(default_factory=lambda: deque(maxlen=200), init=False)
    _stale_window_s: float = field(default=MIN_STALE_WINDOW_S, init=False)
    # (simulated time, wall-clock time, pace) from the live simulator's latest status; None: the
    # messages' time is already wall-clock time (a field run, or a simulation without a clock)
    _sim_clock: tuple[float, float, float] | None = field(default=None, init=False)
    _next_site_scene_s: float = field(default=-math.inf, init=False)
    _site_scene_cache: SceneUpdate | None = field(default=None, init=False)
    # per publishing RSU: the vehicles updated since its last scene (at most one per track), and
    # when the next scene is due
    # (what each entity is made from: built only when the scene goes out, the latest per track)
    _pending_vehicles: dict[str, dict[str, tuple[FusedTrack, Road, float]]] = field(default_factory=dict, init=False)
    _next_vehicle_scene_s: dict[str, float] = field(default_factory=dict, init=False)
    # (antenna, lane centre) -> the lane's perpendicular distance from the antenna at tag height
    _lane_offsets: dict[tuple[int, float], float] = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        self._ranges = StreamClock(max_streams=4 * self.max_tracks, idle_s=self.track_idle_s)
        self._velocities = StreamClock(max_streams=self.max_tracks, idle_s=self.track_idle_s)

    def handle(self, topic: str, fields: dict[str, str], message: BaseModel) -> list[Output]:
        if isinstance(message, RangeEstimate):
            return self._on_range(message)
        if isinstance(message, SimStatus):
            return self._on_sim_status(message)
        if isinstance(message, VelocityReport):
            return self._on_velocity(message)
        if isinstance(message, LanePosition):
            return self._on_lane_position(message)
        if isinstance(message, FusedTrack):
            return self._on_neighbour_track(fields.get("rsu", ""), message)
        return self.reject("unexpected_topic", topic)

    def _on_sim_status(self, status: SimStatus) -> list[Output]:
        if status.wall_time_s is not None and status.speed is not None:
            self._sim_clock = (status.time_s, status.wall_time_s, status.speed)
        return []

    def _site_scene(self, wall_time_s: float) -> SceneUpdate:
        """The site's static scene (built once: the road tags' geodesy is not free), restamped."""
        if self._site_scene_cache is None:
            self._site_scene_cache = site_scene(self.site, 0.0)
        stamp = FoxgloveTime.of(wall_time_s)
        return SceneUpdate(
            entities=[e.model_copy(update={"timestamp": stamp}) for e in self._site_scene_cache.entities]
        )

    def wall_time_s(self, time_s: float) -> float:
        """The wall-clock time of a message time: itself in a field run; in a live simulation,
        mapped through the simulator's last status (its pace, or its offset when unpaced)."""
        if self._sim_clock is None:
            return time_s
        sim_t, wall_t, speed = self._sim_clock
        return wall_t + (time_s - sim_t) / (speed if speed > 0 else 1.0)

    # -- model --------------------------------------------------------------------------------
    def _predict(self, track: Track, time_s: float) -> None:
        dt = time_s - track.time_s
        if dt <= 0:
            return
        q = self.params.accel_psd_m2ps3
        # filterpy's predict, its operations in its order, without the prior copies it keeps
        # (nothing reads them): one F and Q for every lane of the track
        f = np.array([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        q_matrix = q * np.array([[dt**3 / 3, dt**2 / 2, 0.0], [dt**2 / 2, dt, 0.0], [0.0, 0.0, 0.0]])
        for h in track.hypotheses:
            h.ekf.x = np.dot(f, h.ekf.x)
            h.ekf.P = np.dot(f, h.ekf.P).dot(f.T) + q_matrix
        track.time_s = time_s

    @staticmethod
    def _apply_lane_hint(track: Track, estimate: RangeEstimate) -> None:
        """The ranging tracker saw the phase history, which separates lanes far better than the
        range curve alone: its lane (and, when given, its posterior probability) weighs in."""
        if estimate.lane is None:
            return
        if estimate.lane_probability is None:
            for h in track.hypotheses:
                h.log_weight += LANE_HINT_WEIGHT if h.lane.index == estimate.lane else -LANE_HINT_WEIGHT
            return
        p = min(max(estimate.lane_probability, LANE_PROBABILITY_RANGE[0]), LANE_PROBABILITY_RANGE[1])
        for h, weight in zip(track.hypotheses, _lane_log_weights(track.hypotheses, estimate.lane, p)):
            h.estimator_log_weight = weight

    def _new_information_variance(self, track: Track, estimate: RangeEstimate, variance: float) -> float:
        """The variance of the measurement that carries only what this antenna's estimator has
        learnt since its previous estimate (information decorrelation of a filter's output): its
        information gain 1/var - 1/var_previous, and, for what its dynamics forgot meanwhile,
        dt / estimate_correlation_s of a whole estimate's. The first estimate of a stream counts
        whole."""
        key = (estimate.rsu_id, estimate.antenna_id)
        previous = track.last_estimate.get(key)
        track.last_estimate[key] = (estimate.time_s, variance)
        if previous is None or self.params.estimate_correlation_s <= 0:
            return variance
        dt = max(estimate.time_s - previous[0], 0.0)
        information = max(1.0 / variance - 1.0 / previous[1], 0.0)
        information += min(dt / self.params.estimate_correlation_s, 1.0) / variance
        return 1.0 / max(information, 1e-12)

    def _along_update(self, track: Track, antenna: Antenna, estimate: RangeEstimate) -> bool:
        """The estimator's own along-road position of a moving tag: linear in s, on the right side
        of the antenna and at the tag height the estimator found (a range alone is two places on
        the road, and its offset assumes the site's tag height)."""
        assert estimate.along_road_m is not None and estimate.along_sigma_m is not None
        self._apply_lane_hint(track, estimate)
        variance = self._new_information_variance(track, estimate, max(estimate.along_sigma_m, MIN_RANGE_SIGMA_M) ** 2)
        # a late estimate (older than the track, within the out-of-order tolerance: a loaded host
        # delivers ranges after newer speed reports) said where the tag was then: carried to the
        # track's time along its own speed, with that speed's uncertainty over the lag
        lag = max(track.time_s - estimate.time_s, 0.0)
        accepted = False
        for h, (along, along_variance) in zip(
            track.hypotheses, self._along_by_lane(track, antenna, estimate, variance)
        ):
            z = antenna.s_m + along + float(h.ekf.x[1, 0]) * lag
            variance_now = along_variance + float(h.ekf.P[1, 1]) * lag**2
            innovation_var = float(h.ekf.P[0, 0]) + variance_now
            if (z - float(h.ekf.x[0, 0])) ** 2 / innovation_var > GATE_CHI2:
                continue
            _update_1d(h.ekf, _POSITION, z, float(h.ekf.x[0, 0]), variance_now)
            accepted = True
        # One antenna's along-road estimates are one filter's output: they share a bias (a ground
        # or height error that lasts the pass), so fusing many of them must not make the track
        # surer than that filter itself is. The track's position variance is kept at or above
        # the independent combination of its antennas' current variances (those heard within
        # the last correlation time or two).
        key = (estimate.rsu_id, estimate.antenna_id)
        track.along_variance[key] = (estimate.time_s, max(estimate.along_sigma_m, MIN_RANGE_SIGMA_M) ** 2)
        horizon = estimate.time_s - 2 * max(self.params.estimate_correlation_s, 0.1)
        information = sum(1.0 / var for when, var in track.along_variance.values() if when >= horizon)
        floor = 1.0 / information
        for h in track.hypotheses:
            p_ss = float(h.ekf.P[0, 0])
            if 0.0 < p_ss < floor:
                scale = math.sqrt(floor / p_ss)
                h.ekf.P[0, :] *= scale
                h.ekf.P[:, 0] *= scale
        return accepted

    def _lane_offset(self, antenna: Antenna, lane: Lane) -> float:
        """The lane's perpendicular distance from the antenna at the site's tag height: the same
        for every range, looked up instead of computed in each lane's update."""
        key = (id(antenna), lane.center_offset_m)
        offset = self._lane_offsets.get(key)
        if offset is None:
            offset = self._lane_offsets[key] = perpendicular_offset(
                antenna, lane.center_offset_m, self.site.vehicle_tag_height_m
            )
        return offset

    def _along_by_lane(
        self, track: Track, antenna: Antenna, estimate: RangeEstimate, variance: float
    ) -> list[tuple[float, float]]:
        """Each lane's along-road position (s minus the antenna's) for this estimate, with its
        variance. The estimate's along-road position is its best lane's: another lane puts the
        same range elsewhere along the road (1.1 m further out at 38 m for lanes 3.6 m apart), on
        the same side of the antenna, u_k^2 + d_k^2 = u^2 + d_best^2. Given the best lane's
        position, every lane's filter slid onto it, the lanes' spread left the published
        covariance, and a wrong best lane far out (training world 118 of the second model: its
        speedometer 4 % high, which the far lane's lower range rate explains) was fused 1.0-1.3 m
        off with sigma 0.3 m. (Mapped from the estimator's position rather than taken from the
        range: the estimator found the tag's height and the side, the site's geometry gives the
        lanes' difference. Each lane's own range update let a lane sit on the mirror side of
        the antenna, which a range fits as well.)"""
        along = float(estimate.along_road_m or 0.0)
        offsets = {h.lane.index: self._lane_offset(antenna, h.lane) for h in track.hypotheses}
        best = None if estimate.lane is None else offsets.get(estimate.lane)
        if best is None:  # no best lane (or one this road lacks): its position for every lane
            return [(along, variance)] * len(track.hypotheses)
        out: list[tuple[float, float]] = []
        for h in track.hypotheses:
            if h.lane.index == estimate.lane:
                out.append((along, variance))
                continue
            squared = along**2 + best**2 - offsets[h.lane.index] ** 2
            if squared <= 0.0:
                # this lane cannot be at this range (nearer the antenna than the lane passes it):
                # its filter takes the best lane's position, rather than coast off on its own
                # with the weight the estimator's clipped posterior still leaves it (2 % of a
                # drift of metres moved the published position by a decimetre)
                out.append((along, variance))
                continue
            mapped = math.copysign(math.sqrt(squared), along)
            # d u_k / d u = u / u_k: nearer the antenna than the best lane's position, it spreads
            out.append((mapped, variance * max((along / mapped) ** 2, 1.0)))
        return out

    def _range_update(self, track: Track, antenna: Antenna, estimate: RangeEstimate) -> bool:
        if estimate.along_road_m is not None and estimate.along_sigma_m is not None:
            return self._along_update(track, antenna, estimate)
        self._apply_lane_hint(track, estimate)
        sigma = max(estimate.sigma_m, MIN_RANGE_SIGMA_M)
        r_var = np.array([[self._new_information_variance(track, estimate, sigma**2)]])
        accepted = False
        moving = abs(float(track.best_hypothesis().ekf.x[1, 0])) > STOPPED_SPEED_MPS
        for h in track.hypotheses:
            d_perp = self._lane_offset(antenna, h.lane)
            # h(x) = sqrt((s - s_a)^2 + d_perp^2) and its Jacobian row (d/ds only)
            along = float(h.ekf.x[0, 0]) - antenna.s_m
            predicted = math.hypot(along, d_perp)
            jac = np.array([[along / max(predicted, 1e-3), 0.0, 0.0]])
            innovation_var = float((jac @ h.ekf.P @ jac.T + r_var)[0, 0])
            innovation = estimate.range_m - predicted
            nis = innovation**2 / innovation_var
            # A stopped vehicle's ranges fit every lane equally (each filter just slides s): they
            # carry no lane information, so they must not wash out what the approach told us.
            if moving:
                h.log_weight = LANE_FORGETTING * h.log_weight - 0.5 * (min(nis, 25.0) + math.log(innovation_var))
            if nis > GATE_CHI2:
                continue
            _update_1d(h.ekf, jac, estimate.range_m, predicted, float(r_var[0, 0]))
            accepted = True
        return accepted

    def _speed_bias_var(self, speed: float, sigma: float) -> float:
        return speed_bias_var(speed, sigma, self.params.speed_scale_sigma)

    def _speed_update(self, track: Track, speed: float, sigma: float) -> None:
        white_var = speed_white_var(speed, sigma, self.params.speed_scale_sigma)
        for h in track.hypotheses:
            x = h.ekf.x
            _update_1d(h.ekf, _SPEED_REPORT, speed, float(x[1, 0] + x[2, 0]), white_var)

    def _new_track(self, estimate: RangeEstimate, antenna: Antenna, road: Road) -> Track:
        speed, speed_sigma = self._speed_hint.get(
            estimate.epc, (self.params.initial_speed_mps, self.params.initial_speed_sigma_mps)
        )
        hypotheses = []
        for lane in road.lanes:
            if estimate.along_road_m is not None and estimate.along_sigma_m is not None:
                s0 = antenna.s_m + estimate.along_road_m  # where the estimator has it
                var_s = max(estimate.along_sigma_m, MIN_RANGE_SIGMA_M) ** 2 * 4 + 1.0
            else:
                d_perp = self._lane_offset(antenna, lane)
                along = math.sqrt(max(estimate.range_m**2 - d_perp**2, 0.0))
                # The tag is in the antenna's beam: upstream of it when it faces oncoming traffic.
                facing = math.cos(math.radians(antenna.yaw_deg))
                s0 = antenna.s_m + (along if facing > 0 else -along) * lane.direction
                var_s = max(estimate.sigma_m, MIN_RANGE_SIGMA_M) ** 2 * 4 + 1.0
            ekf = _ekf(s0, speed * lane.direction, var_s, speed_sigma**2, self._speed_bias_var(speed, speed_sigma))
            hypotheses.append(_Hypothesis(lane, ekf))
        track = Track(estimate.epc, road, estimate.time_s, hypotheses)
        sigma = estimate.along_sigma_m if estimate.along_sigma_m is not None else estimate.sigma_m
        track.last_estimate[(estimate.rsu_id, estimate.antenna_id)] = (
            estimate.time_s,
            max(sigma, MIN_RANGE_SIGMA_M) ** 2,
        )
        return track

    # -- handlers -----------------------------------------------------------------------------
    def _on_range(self, estimate: RangeEstimate) -> list[Output]:
        if RangeQuality.WARMING_UP in estimate.quality or RangeQuality.AMBIGUOUS in estimate.quality:
            return []  # a range that may be another lobe's would start or drag a track wrongly
        try:  # (checked here, before the range can be held)
            self.site.road(self.site.rsu(estimate.rsu_id).road_id)
            self.site.antenna(estimate.rsu_id, estimate.antenna_id)
        except KeyError:
            return self.reject("unknown_antenna", f"{estimate.rsu_id}/{estimate.antenna_id}")
        for _ in self._ranges.evictions_due():
            self._forget_idle_tracks()
        # held when future-dated, as ranging holds reads (see StreamClock.admit)
        key = (estimate.rsu_id, estimate.antenna_id, estimate.epc)
        admission = self._ranges.admit(key, estimate.time_s, hold=estimate)
        for outlier in self._ranges.dropped():
            self.reject(Admission.FUTURE_DATED.value, f"range {outlier.epc} t={outlier.time_s}")
        outputs: list[Output] = []
        for held in self._ranges.released():
            outputs += self._fuse(held)
        if admission is Admission.FUTURE_DATED:
            return outputs  # held (rejected, and counted, only if the present resumes instead)
        if not admission.admitted:
            return outputs + self.reject(admission.value, f"range {estimate.epc} t={estimate.time_s}")
        self._velocities.follow(self._ranges.now_s)  # (a vehicle back in range: its speed resumes too)
        return outputs + self._take_held_velocities() + self._fuse(estimate)

    def _fuse(self, estimate: RangeEstimate) -> list[Output]:
        """One admitted range into its vehicle's track."""
        antenna = self.site.antenna(estimate.rsu_id, estimate.antenna_id)
        road = self.site.road(self.site.rsu(estimate.rsu_id).road_id)
        track = self.tracks.get(estimate.epc)
        if track is not None and estimate.time_s < track.time_s - 0.5:
            return self.reject("out_of_order", f"range {estimate.epc} t={estimate.time_s}")
        if track is None and len(self.tracks) >= self.max_tracks:
            self._forget_idle_tracks()
            if len(self.tracks) >= self.max_tracks:
                return self.reject("table_full", f"{len(self.tracks)} tracks; {estimate.epc} not started")
        handed = self._handover(estimate, road, track)
        if handed is not None:
            # the neighbour's state, predicted to this range: the range must agree with it (else
            # one of them is wrong, and the range alone starts the track, as with no neighbour)
            self.tracks[estimate.epc] = handed
            if self._range_update(handed, antenna, estimate):
                self.handovers += 1
                track = handed
            else:
                self.handovers_refused += 1
                self.reject("handover_disagrees", f"{estimate.epc} from {handed.handed_over_from}")
                track = None
        if handed is not None and track is handed:
            track.consecutive_gated = 0
        elif track is None or track.road.road_id != road.road_id or track.consecutive_gated >= REINIT_AFTER_GATED:
            if track is not None:
                self.reinitialized += 1
            track = self.tracks[estimate.epc] = self._new_track(estimate, antenna, road)
            track.vehicle_id = self._vehicle_ids.get(estimate.epc)
            self._apply_lane_hint(track, estimate)
            self._apply_vehicle_lane(track)
        else:
            self._predict(track, estimate.time_s)
            if not self._range_update(track, antenna, estimate):
                self.gated += 1
                track.consecutive_gated += 1
                self.reject("gated_range", f"{estimate.epc} r={estimate.range_m:.2f}")
                return self._maybe_publish(track, coasting=True)
            track.consecutive_gated = 0
        track.updates += 1
        track.last_range_time_s = estimate.time_s
        track.rsu_id = estimate.rsu_id
        return self._publish(track, coasting=False)

    def wanted(self, topic: str) -> set[str]:
        """The vehicles whose V2X speed this RSU's fusion wants: those it ranged in the last
        ``WANTED_FOR_S``, and those a neighbour's track has coming towards its antennas (within
        the handover age, at their speed)."""
        now = self._ranges.now_s
        if topic != "velocity" or now is None:
            return set()
        vehicles = set()
        for track in self.tracks.values():
            vehicle = track.vehicle_id or self.fleet_vehicles.get(track.epc)
            if vehicle is not None and track.last_range_time_s >= now - WANTED_FOR_S:
                vehicles.add(vehicle)
        if self.publisher_rsu is not None:
            antennas = [a.s_m for a in self.site.rsu(self.publisher_rsu).antennas]
            reach = self.params.handover_max_age_s
            for neighbour in self._neighbour_tracks.values():
                fused = neighbour.track
                vehicle = fused.vehicle_id or self.fleet_vehicles.get(fused.epc)
                if vehicle is None or fused.time_s < now - reach:
                    continue
                for d in (s - fused.s_m for s in antennas):
                    coming = d * fused.speed_mps > 0 and abs(d) < abs(fused.speed_mps) * reach
                    if coming or abs(d) < NEAR_ANTENNA_M:
                        vehicles.add(vehicle)
        return vehicles

    def _on_neighbour_track(self, rsu: str, fused: FusedTrack) -> list[Output]:
        """A neighbouring RSU's track, kept (the latest per tag) to hand the vehicle over when it
        reaches this RSU. A fusion that serves the whole site hands over within itself and
        ignores tracks, as this one ignores its own."""
        if self.publisher_rsu is None or rsu == self.publisher_rsu:
            return []
        try:
            road = self.site.road(fused.road_id)
        except KeyError:
            return self.reject("unknown_road", f"track {fused.epc} from {rsu}: road {fused.road_id}")
        if fused.lane not in {lane.index for lane in road.lanes}:
            return self.reject("unknown_lane", f"track {fused.epc} from {rsu}: lane {fused.lane}")
        cov = np.array(fused.covariance, dtype=float)
        if (
            cov.shape != (2, 2)
            or not np.all(np.isfinite(cov))
            or cov[0, 0] <= 0
            or cov[1, 1] <= 0
            or cov[0, 0] * cov[1, 1] - cov[0, 1] * cov[1, 0] < -1e-9 * cov[0, 0] * cov[1, 1]
        ):
            return self.reject("invalid_covariance", f"track {fused.epc} from {rsu}")
        previous = self._neighbour_tracks.pop(fused.epc, None)
        if previous is not None and fused.time_s < previous.track.time_s:
            self._neighbour_tracks[fused.epc] = previous  # (two neighbours: the newer state stays)
            return []
        last_ranged = fused.time_s if not fused.coasting else previous.last_ranged_s if previous else -math.inf
        self._neighbour_tracks[fused.epc] = _NeighbourTrack(rsu, fused, last_ranged)
        while len(self._neighbour_tracks) > self.max_tracks:
            del self._neighbour_tracks[next(iter(self._neighbour_tracks))]
        return []

    def _handover(self, estimate: RangeEstimate, road: Road, track: Track | None) -> Track | None:
        """A track started from the neighbouring RSU's latest track of this tag, predicted to the
        range's time: when this RSU has no track of it, or one whose last range is older than the
        neighbour's (the vehicle went there and came back; the neighbour coasting on the
        vehicle's speed reports after it left does not count). The lanes keep the neighbour's lane
        probability; each lane filter starts from its mean and covariance (the covariance spans
        the lanes' spread while the lane is undecided)."""
        entry = self._neighbour_tracks.get(estimate.epc)
        if entry is None:
            return None
        rsu, fused = entry.rsu, entry.track
        age = estimate.time_s - fused.time_s
        if fused.road_id != road.road_id or not -0.5 <= age <= self.params.handover_max_age_s:
            return None
        if track is not None and track.road.road_id == road.road_id and track.last_range_time_s >= entry.last_ranged_s:
            return None
        others = max(len(road.lanes) - 1, 1)
        p = min(max(fused.lane_probability, LANE_PROBABILITY_RANGE[0]), LANE_PROBABILITY_RANGE[1])
        # (the neighbour's bias is not handed over: this RSU learns it afresh from its prior)
        hint = self._speed_hint.get(estimate.epc, (fused.speed_mps, self.params.initial_speed_sigma_mps))
        bias_var = self._speed_bias_var(*hint)
        hypotheses = []
        for lane in road.lanes:
            ekf = _ekf(fused.s_m, fused.speed_mps, 1.0, 1.0, bias_var)
            ekf.P[:2, :2] = np.array(fused.covariance, dtype=float)
            weight = math.log(p if lane.index == fused.lane else (1.0 - p) / others)
            hypotheses.append(_Hypothesis(lane, ekf, log_weight=weight))
        handed = Track(estimate.epc, road, min(fused.time_s, estimate.time_s), hypotheses)
        handed.vehicle_id = fused.vehicle_id or self._vehicle_ids.get(estimate.epc)
        handed.handed_over_from = rsu
        self._predict(handed, estimate.time_s)
        self._apply_vehicle_lane(handed)
        return handed

    def _forget_idle_tracks(self) -> None:
        """Tracks, and what is kept per tag, with no range for ``track_idle_s``."""
        now = self._ranges.now_s
        if now is None:
            return
        for epc in [e for e, n in self._neighbour_tracks.items() if n.track.time_s < now - self.track_idle_s]:
            del self._neighbour_tracks[epc]
        for epc in [e for e, t in self.tracks.items() if t.last_range_time_s < now - self.track_idle_s]:
            del self.tracks[epc]
            for per_tag in (self._speed_hint, self._vehicle_ids, self._last_velocity_sequence):
                per_tag.pop(epc, None)

    def _stale_window(self, lag_s: float) -> float:
        """How old a velocity report may be against its track and still count: the link's own
        latency (95th percentile of the recent lags, plus 0.1 s), never below 0.3 s or above 2 s.
        A fixed 0.3 s threw away 38 % of V2X reports over a 200 ms link."""
        self._velocity_lags.append(lag_s)
        if len(self._velocity_lags) % 20 == 0:
            lags = sorted(self._velocity_lags)
            p95 = lags[min(int(0.95 * len(lags)), len(lags) - 1)]
            self._stale_window_s = min(max(p95 + 0.1, MIN_STALE_WINDOW_S), MAX_STALE_WINDOW_S)
        return self._stale_window_s

    def _on_velocity(self, report: VelocityReport) -> list[Output]:
        refusal = check_report(report, self.velocity_keys)
        if refusal is not None:
            return self.reject(
                f"velocity_{refusal.value}", f"{report.vehicle_id}/{report.epc} over {report.source.value}"
            )
        if self._last_velocity_sequence.get(report.epc) == report.sequence:
            return []  # the same measurement delivered by the other path (tag memory and V2X)
        for epc in self._velocities.evictions_due():
            self._last_velocity_sequence.pop(epc, None)
        # held when future-dated, as ranges are: after a gap longer than the tolerance (a vehicle
        # between two RSUs, whose tag memory no reader hears) the next reports look like a
        # clock step until enough of them confirm it
        self._velocities.follow(self._ranges.now_s)
        admission = self._velocities.admit(report.epc, report.time_s, hold=report)
        outputs = self._take_held_velocities()
        if admission is Admission.FUTURE_DATED:
            return outputs
        if admission is Admission.TABLE_FULL:
            return outputs + self.reject(f"velocity_{admission.value}", f"{report.epc} t={report.time_s}")
        return outputs + self._apply_velocity(report)

    def _take_held_velocities(self) -> list[Output]:
        for outlier in self._velocities.dropped():
            self.reject(f"velocity_{Admission.FUTURE_DATED.value}", f"{outlier.epc} t={outlier.time_s}")
        outputs: list[Output] = []
        for held in self._velocities.released():
            outputs += self._apply_velocity(held)
        return outputs

    def _apply_velocity(self, report: VelocityReport) -> list[Output]:
        """One admitted velocity report into its vehicle's track."""
        self._last_velocity_sequence[report.epc] = report.sequence
        self._speed_hint[report.epc] = (report.speed_mps, report.speed_sigma_mps)
        if report.vehicle_id != report.epc:
            self._vehicle_ids[report.epc] = report.vehicle_id
        track = self.tracks.get(report.epc)
        if track is None:
            return []
        if track.vehicle_id is None and report.epc in self._vehicle_ids:
            track.vehicle_id = self._vehicle_ids[report.epc]
            self._apply_vehicle_lane(track)
        measured_at = report.time_s + self.params.velocity_latency_s
        if measured_at < track.time_s - self._stale_window(track.time_s - measured_at):
            return self.reject("stale_velocity", f"{report.epc} {track.time_s - measured_at:.2f}s old")
        if report.time_s - track.last_range_time_s > DROP_AFTER_S:
            del self.tracks[report.epc]
            return []
        self._predict(track, max(measured_at, track.time_s))
        self._speed_update(track, report.speed_mps * track.best_hypothesis().lane.direction, report.speed_sigma_mps)
        return self._maybe_publish(track, coasting=report.time_s - track.last_range_time_s > COASTING_AFTER_S)

    def _on_lane_position(self, position: LanePosition) -> list[Output]:
        try:
            road = self.site.road(position.road_id)
        except KeyError:
            return self.reject("unknown_road", f"{position.vehicle_id} road {position.road_id}")
        if position.lane not in {lane.index for lane in road.lanes}:
            return self.reject("unknown_lane", f"{position.vehicle_id} lane {position.lane} of road {road.road_id}")
        latest = self._vehicle_lanes.get(position.vehicle_id)
        if latest is not None and position.time_s < latest.time_s:
            return self.reject("out_of_order", f"lane_position {position.vehicle_id} t={position.time_s}")
        self._vehicle_lanes[position.vehicle_id] = position
        for track in self.tracks.values():
            if track.vehicle_id == position.vehicle_id:
                self._apply_vehicle_lane(track)
        return []  # the track's next range or velocity update publishes it

    def _apply_vehicle_lane(self, track: Track) -> None:
        """The vehicle's latest RFID-ANS lane, as evidence that holds until it is too old: it
        replaces the previous report (each is the vehicle's whole belief, not a new measurement)."""
        position = self._vehicle_lanes.get(track.vehicle_id) if track.vehicle_id else None
        if position is None or position.road_id != track.road.road_id:
            return
        track.vehicle_lane_log_weights = _lane_log_weights(
            track.hypotheses, position.lane, self.params.vehicle_lane_reliability
        )
        track.vehicle_lane_until_s = position.time_s + self.params.vehicle_lane_max_age_s

    def _maybe_publish(self, track: Track, coasting: bool) -> list[Output]:
        interval = self.params.coast_publish_interval_s if coasting else TRACK_PUBLISH_INTERVAL_S
        if track.time_s - track.last_publish_time_s < interval:
            return []
        return self._publish(track, coasting)

    def _publish(self, track: Track, coasting: bool) -> list[Output]:
        probs = track.probabilities()
        best, probability = track.best(probs)
        mean, cov = track.mixture(probs)
        s, v = float(mean[0]), float(mean[1])
        position = track.road.to_geodetic(s, best.lane.center_offset_m, self.site.vehicle_tag_height_m)
        track.last_publish_time_s = track.time_s
        fused = FusedTrack(
            track_id=f"trk-{track.epc[-8:]}",
            epc=track.epc,
            vehicle_id=track.vehicle_id,
            time_s=track.time_s,
            road_id=track.road.road_id,
            lane=best.lane.index,
            lane_probability=probability,
            s_m=s,
            speed_mps=v,
            covariance=[[float(cov[0, 0]), float(cov[0, 1])], [float(cov[1, 0]), float(cov[1, 1])]],
            position=position,
            coasting=coasting,
            updates=track.updates,
            handed_over_from=track.handed_over_from,
        )
        fields = {"rsu": self.publisher_rsu or track.rsu_id, "epc": track.epc}
        wall = self.wall_time_s(fused.time_s)
        outputs = [
            Output("track", fields, fused),
            Output("location_fix", fields, location_fix(fused, track.road, best.lane, wall)),
        ]
        rsu = {"rsu": fields["rsu"]}
        if track.time_s >= self._next_site_scene_s:
            # the static scene and the road frames now and then, so that a recording opened at
            # any point shows them within SITE_SCENE_PERIOD_S
            self._next_site_scene_s = track.time_s + SITE_SCENE_PERIOD_S
            outputs.append(Output("scene", rsu, self._site_scene(wall)))
            outputs += [Output("frame_transform", rsu, tf) for tf in frame_transforms(self.site, wall)]
        # the vehicles go out together, one scene per RSU at most every VEHICLE_SCENE_INTERVAL_S
        # of message time, each with its latest state (one message a track would double the
        # publications of a busy fusion)
        pending = self._pending_vehicles.setdefault(fields["rsu"], {})
        pending[track.epc] = (fused, track.road, wall)
        due = self._next_vehicle_scene_s.get(fields["rsu"], -math.inf)
        if track.time_s >= due:
            interval = min(
                max(VEHICLE_SCENE_INTERVAL_S, len(pending) / VEHICLE_ENTITIES_PER_S), MAX_VEHICLE_SCENE_INTERVAL_S
            )
            self._next_vehicle_scene_s[fields["rsu"]] = track.time_s + interval
            entities = [vehicle_entity(*made_from) for made_from in pending.values()]
            outputs.append(Output("scene", rsu, SceneUpdate(entities=entities)))
            pending.clear()
        return outputs

    def diagnostics(self) -> dict[str, float | int | str]:
        return {
            "tracks": len(self.tracks),
            "gated": self.gated,
            "reinitialized": self.reinitialized,
            "handovers": self.handovers,
            "handovers_refused": self.handovers_refused,
            "clock_steps": self._ranges.clock_steps + self._velocities.clock_steps,
            "stale_window_s": round(self._stale_window_s, 3),
        }


def _lane_log_weights(hypotheses: list[_Hypothesis], lane: int, probability: float) -> tuple[float, ...]:
    """Log weights that give ``lane`` this probability and share the rest among the others."""
    others = max(len(hypotheses) - 1, 1)
    return tuple(
        math.log(probability) if h.lane.index == lane else math.log((1 - probability) / others) for h in hypotheses
    )


def location_fix(track: FusedTrack, road: Road, lane: Lane, wall_time_s: float | None = None) -> LocationFix:
    """Foxglove LocationFix with the along-road variance rotated into east/north, stamped with
    ``wall_time_s`` (Foxglove aligns it with the recording's log time); the track's own time goes
    in the metadata."""
    psi = math.radians(road.heading_at(track.s_m))  # the road's azimuth where the vehicle is
    east, north = math.sin(psi), math.cos(psi)  # along the road; its left is (-north, east)
    var_s, var_lat = track.covariance[0][0], lane.width_m**2 / 12
    en_ee = var_s * (east * east) + var_lat * (north * north)
    en_en = var_s * (east * north) + var_lat * (-north * east)
    en_nn = var_s * (north * north) + var_lat * (east * east)
    cov = [en_ee, en_en, 0.0, en_en, en_nn, 0.0, 0.0, 0.0, 1.0]
    # the lane's direction of travel (+1: towards increasing s) turns the road's heading into the
    # vehicle's; the track's speed is ds/dt, signed, so along * speed is its east-north velocity
    forward = 1.0 if lane.direction > 0 else -1.0
    heading = math.atan2(east * forward, north * forward) % (2 * math.pi)
    # validated in one call from plain fields (as ``scene.vehicle_entity``): the same JSON as its
    # seven models built one by one, 8.8 against 12.5 us, once for every range fused
    return LocationFix.model_validate(
        {
            "timestamp": FoxgloveTime.of(track.time_s if wall_time_s is None else wall_time_s),
            "frame_id": f"road_{road.road_id}",
            "latitude": track.position.latitude_deg,
            "longitude": track.position.longitude_deg,
            "altitude": track.position.altitude_m,
            "position_covariance": cov,
            "position_covariance_type": 3,
            "heading": heading,
            "velocity": {"x": east * track.speed_mps, "y": north * track.speed_mps, "z": 0.0},
            "metadata": [
                {"key": "epc", "value": track.epc},
                {"key": "track_id", "value": track.track_id},
                {"key": "lane", "value": str(track.lane)},
                {"key": "time_s", "value": f"{track.time_s:.6f}"},
            ],
        }
    )
