"""Moving tags: a bank of extended Kalman filters in road coordinates on the wrapped phase itself.

State per hypothesis x = [u, v, a, phi0, e, b, tau]: u the tag's along-road distance from the
antenna's foot (signed: du/dt = -v facing oncoming traffic, +v otherwise, so a pass runs
through u = 0 from one side to the other), v its speed, a its acceleration, phi0 the common phase offset
and e the current channel's own small offset (both doubled domain; e is drawn afresh at each
hop), b the injected speed's persistent error (a speedometer's scale error repeats in every
report of a pass: counted as independent, 20 reports a second would make the filter sure of a
speed that is 1 % off, and sure of the lane that speed implies far from the antenna), and tau
the speedometer's lag behind the time its reports carry (wheel-speed and CAN filtering: a
report stamped t says v(t - tau); unmodelled, 50 ms of it reads as +-0.1 m/s of error at
2 m/s^2, 2 % at 5 m/s, which b then chases and the lane inference with it). The site
geometry gives r = sqrt(u^2 + d^2) with d the lane's closest-approach offset, so the measurement
is psi = wrap(-K f r + phi0 + e + 2 m f [+ two-ray term]), with H = [-K f u / r, 0, 0, 1, 1, 0, 0]
(K the doubled wavenumber per hertz, not a gain). No
per-hop phase reset is needed: phi0 is common to all channels, so each hop tests the absolute
range (a range error dr shows as K * delta_f * dr of phase) and the filter converges on it.

The unknowns that are not locally observable (which lane, the absolute range before a few hops,
and without an injected speed the speed itself) are covered by many hypotheses at once, held as
one batch of arrays, updated by the compiled per-read steps of ``tracker_kernels`` and scored by
their wrapped-normal innovation likelihood with an outlier floor. Hypotheses far behind the best
are pruned, but one per range bin is kept. The injected speed enters as a measurement of v at its
own time (its white part as noise, its persistent part as b), never as truth.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from rfidnav.schemas.rf_bands import SPEED_OF_LIGHT_MPS as C
from rfidnav.services.common.speed_report import speed_bias_var, speed_white_var
from rfidnav.services.ranging import tracker_kernels as kernels
from rfidnav.services.ranging.model import CHANNEL_OFFSET_SIGMA_RAD, TWO_PI, K
from rfidnav.services.ranging.multipath import GroundPath, doubled_phase_rows

N_STATE = kernels.N_STATE  # u, v, a, phi0, e, b, tau
AMBIGUOUS_MIXTURE_SIGMA_M = 1.0


def doppler_to_radial_mps(doppler_hz, frequency_hz: float | np.ndarray):
    """Radial speed (positive: receding) from the reader's Doppler, f_D = -2 v_r f / c."""
    return -np.asarray(doppler_hz, dtype=float) * C / (2 * frequency_hz)


@dataclass(frozen=True)
class TrackerParams:
    range_step_m: float = 0.4  # initial hypotheses along the road
    max_speed_mps: float = 45.0
    # phase only: the acquisition periodogram's radial-speed error (a third of its ~1 m/s peak
    # width over 0.1 s). At 0 the spawn's road speeds were held to 0.15 m/s, and a hypothesis at
    # the true place with the speed 1-2 m/s off lost to a wrong lane's before it could correct.
    # On 220 drawn training worlds (phase only) 0.3 and 0.6 gave the same figures.
    acquisition_radial_sigma_mps: float = 0.3
    jerk_mps3: float = 8.0
    outlier_probability: float = 0.02
    prune_log_likelihood: float = 25.0
    # The bank only shrinks after its spawn (every lane and tag height x both sides x ranges
    # 0.4 m apart, x4 speed candidates without an injected speed: 12,000 for two lanes and five
    # heights), so the spawn's size bounds it; this cap is a safety bound above that. Capping
    # lower keeps the top of a spawn whose scores, a few reads in, differ only by noise: at
    # 4,000, two departing-traffic phase-only passes lost every hypothesis near the truth that
    # way and locked 3-4 m off in the other lane, flagged ok.
    max_hypotheses: int = 20000
    merge_u_m: float = 0.03
    diversity_bin_m: float = 1.0
    keeper_offset_m: float = 0.25  # closest-approach offsets this close share range-bin keepers (0: none do)
    settle_s: float = 0.0  # an estimate is ok only after the bank has been unambiguous this long
    settle_reads: int = 2  # ... and for this many reads
    # ... and, without an injected speed, across this many channel hops: within one dwell a range
    # error trades against the unknown speed and phase offset almost freely, and only the next
    # channel tests the absolute range (a 61 reads/s gantry pass settled 11.7 m long mid-dwell,
    # flagged ok, and the next hop threw it out)
    settle_hops_phase_only: int = 1
    # ... and, with one, across a hop after a rival this far away in range last stood near the
    # best: lobes metres apart are told apart by the next channel, hardly within a dwell (a
    # 30 m/s pass with three channels seen had the true lobe 1 log-likelihood unit behind one
    # 10 m long; one read moved it 5 units back, mid-dwell, and the long lobe was flagged ok
    # with sigma 0.4 m for eight estimates until the next hop)
    lobe_rival_m: float = 2.0
    # a posterior mean that jumps by more than its sigmas allow, between one read and the next,
    # was overconfident before the jump or is now: no estimate is ok until it has held this long
    jump_sigmas: float = 3.0
    jump_min_m: float = 0.5
    jump_settle_s: float = 0.25
    jump_settle_reads: int = 15
    # a best lane that changes away from one the bank held at least this surely is a jump too:
    # the bank's lane posterior was overconfident then, or is now (its likelihoods share a model
    # error the reads do not average away)
    lane_flip_probability: float = 0.99
    # the best explanation's recent fit: of its last ``fit_window`` phase reads (its innovation
    # against its own predicted spread), at most ``fit_outliers`` may fall beyond 3 sigma for an
    # estimate to be ok. A lock that lives on the outlier floor is not one: a 30 m/s pass with a
    # 0.3-0.4 s dwell (four channels in the beam) kept a lobe 10-14 m long through closest
    # approach, a third of its reads 3-10 sigma off, and was flagged ok with sigma 0.23 m.
    fit_window: int = 20
    fit_outliers: int = 3
    # The same with neither an injected speed nor the reader's Doppler: speed is then free, and
    # a lock whose speed is a few per cent off lags or leads the tag by a few per cent of its
    # range, its phases straying from the prediction one by one (field world 113: 31.3 m/s for
    # 30, ranged 0.5-0.8 m long at 8 m with sigma 0.2 m while 3 of 20 reads were misfits).
    # 1 kept every such estimate honest on 48 training worlds of both physical models.
    fit_outliers_blind: int = 1
    # ... and only while it moves: blind, the range comes from how the phases bend along the
    # pass, and a tag that hardly moves shows no bend. A stopped tag whose stillness the
    # detector missed was locked at 0.2-0.4 m/s and 52.9 m for 25 m, flagged ok with sigma
    # 0.35 m (field world 143, calibrated at four distances)
    blind_min_speed_mps: float = 3.0
    side_log_likelihood: float = 30.0  # a side of the antenna this far behind keeps no range-bin keepers
    systematic_phase_rad: float = 0.1  # per-channel phase error the model does not carry
    max_predicted_phase_sigma_rad: float = 1.0  # doubled phase; beyond it a read cannot be unwrapped
    channel_offset_sigma_rad: float = CHANNEL_OFFSET_SIGMA_RAD  # see update()
    speed_scale_sigma: float = 0.01  # persistent share of the injected speed's error (odometry scale)
    # the speedometer's lag tau behind its reports' time stamps: a prior of 0 +- 50 ms, learnt
    # from how the reports trail the phase's own speed while the vehicle accelerates
    speed_lag_s: float = 0.0
    speed_lag_sigma_s: float = 0.05
    doppler_sigma_hz: float = 3.0  # reader Doppler noise (Impinj reports it in 1/16 Hz; it is noisy)
    rssi_at_1m_dbm: float | None = None  # calibrated coarse RSSI ranging (None: not used)
    rssi_sigma_db: float = 12.0
    merge_v_mps: float = 0.03
    max_gap_s: float = 1.5
    offset_slope_rad_per_hz: float = 0.0
    ground: GroundPath | None = None  # calibrated two-ray ground reflection (None: free space)
    ground_range_error: float = 0.3  # see MultiFreqParams.ground_range_error


# Phase only, the speeds each place of the spawn tries: this many per place, at least this far apart
# in radial speed (the dwell's coherence has side lobes of nearly equal height), found on a grid
# of this step in radial speed (a quarter of the ~1 m/s peak width of a 0.1 s dwell)
ACQUISITION_PEAKS = 4
ACQUISITION_SEPARATION_MPS = 0.6
ACQUISITION_RADIAL_STEP_MPS = 0.4
# ... and where the radial speed's turn through the dwell could bend its phase by more than this,
# a search along the place's own track rather than the shared constant-radial-speed periodogram
ACQUISITION_CHIRP_LIMIT_RAD = 1.0


@dataclass(frozen=True)
class AcquisitionDwell:
    """The first dwell's reads, from which a phase-only bank takes its speeds: times after the
    first read, doubled phases, their weights (1 / variance), the reader's Doppler as radial
    speed (positive receding) with its variance (0: not reported), the weighted middle time, and
    the radial speeds (|m/s|, best first) its shared constant-radial-speed periodogram peaks at."""

    times_s: np.ndarray
    psis: np.ndarray
    weights: np.ndarray
    radial_doppler_mps: np.ndarray
    doppler_var: float
    middle_s: float
    shared_radial_mps: np.ndarray


@dataclass(frozen=True)
class Geometry:
    """One explanation of where the tag passes: its lane, its height (hence its closest-approach
    offset from the antenna and the ground path it sees), the offset slope and ground the
    calibration fits with that height, and how well that fit went (log prior). A site file gives
    one tag height, but the vehicles differ and a wrong height is a wrong offset: 0.6 m of it
    under a 4.6 m antenna made a departing pass look 16 m further out, flagged ok. So the bank
    holds hypotheses for several heights and lets the phases choose."""

    lane_index: int
    offset_m: float
    tag_height_m: float
    slope_rad_per_hz: float
    ground: GroundPath | None
    log_prior: float = 0.0


@dataclass(frozen=True)
class Resolution:
    """Where a first pass over a recording found a bank sure of itself (an ok estimate that a later
    one confirmed, ``MultiFreqEstimator._note_lock``): its time, sigma and lane probability."""

    time_s: float
    sigma_m: float
    lane_probability: float


# How far before a bank's resolution hindsight revises its flagged estimates: the acquisition,
# while rival lobes still stood. Not further: a 5 m/s pass's winner had been followed for 3 s
# before that, at 30 m 2 m short of the truth with a filtered sigma of 0.6 m (its speed 0.4 m/s
# off: the hops pulled it on later), and smoothing it back gave the same.
HINDSIGHT_LOOKBACK_S = 1.0


@dataclass
class Hindsight:
    """Offline ranging over a whole recording (``rfidnav range``), in three passes over the same
    reads, each of which spawns the same banks in the same order (hypothesis ids are handed out
    in that order, and a hypothesis is never split, so an id names one filter from its spawn on):

    1. causal, as the live service: for every bank, the hypothesis it became sure of (its best
       at an ok estimate that a later one, after a channel hop, confirmed), when, and that
       estimate's sigma;
    2. that hypothesis' filtered state at each read of the ``HINDSIGHT_LOOKBACK_S`` before then
       (``trails``), smoothed afterwards (Rauch-Tung-Striebel, through the filters' own motion
       model): there the bank still held rival lobes, and the winner's filtered states were only
       as good as the reads before them;
    3. at those reads, wherever the causal estimate was flagged, the smoothed state instead,
       its sigma at least the confirmed estimate's, every check of the estimate (the link, the
       reader's Doppler, the injected speed) applied to it.

    Every other read is reported as it was. The live service keeps none of this: its estimates
    are causal, and ``found`` grows by one entry a bank.
    """

    plan: dict[int, Resolution] = field(default_factory=dict)  # winner id -> its resolution (passes 2, 3)
    found: dict[int, tuple[int, Resolution]] = field(default_factory=dict)  # bank -> (best id, resolution)
    # pass 2: per winner, per read (the bank's read count) its filtered x, P and the step to it (dt, hop)
    trails: dict[int, list[tuple[int, np.ndarray, np.ndarray, float, bool]]] = field(default_factory=dict)
    # ... and the filter's motion model: (du/dt sign, jerk, channel offset variance)
    models: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    smoothed: dict[int, dict[int, tuple[np.ndarray, np.ndarray]]] | None = None  # pass 3: winner -> read -> x, P
    next_id: int = 0

    def take(self, n: int) -> np.ndarray:
        """Ids for a new bank's ``n`` hypotheses: unique over the ranging core's life."""
        ids = np.arange(self.next_id, self.next_id + n, dtype=np.int64)
        self.next_id += n
        return ids

    def second_pass(self) -> Hindsight:
        """What the second pass starts from: every bank's winner, ids handed out afresh."""
        return Hindsight(plan={best: resolution for best, resolution in self.found.values()})

    def third_pass(self) -> Hindsight:
        """What the third pass starts from: the second's trails, smoothed."""
        smoothed = {winner: smooth_trail(trail, *self.models[winner]) for winner, trail in self.trails.items()}
        return Hindsight(plan=dict(self.plan), smoothed=smoothed)

    @staticmethod
    def prepared(run: Callable[[Hindsight, int], object]) -> Hindsight:
        """Passes 1 and 2 (``run(hindsight, pass_number)`` ranges every read with that hindsight):
        the hindsight the third pass ranges with."""
        first = Hindsight()
        run(first, 1)
        second = first.second_pass()
        run(second, 2)
        return second.third_pass()


def transition(
    dt: float, hop: bool, sign: float, jerk: float, channel_offset_var: float
) -> tuple[np.ndarray, np.ndarray]:
    """F and Q of ``kernels.predict_and_report``'s step (constant acceleration, jerk noise, a hop's
    fresh channel offset e), for the smoother."""
    F = np.eye(N_STATE)
    Q = np.zeros((N_STATE, N_STATE))
    if dt > 0.0:
        F[0, 1], F[0, 2], F[1, 2] = sign * dt, sign * dt * dt / 2.0, dt
        g = np.array([sign * dt**3 / 6.0, dt * dt / 2.0, dt])
        Q[:3, :3] = np.outer(g, g) * jerk * jerk
    if hop:
        F[4, 4] = 0.0
        Q[4, 4] = channel_offset_var
    return F, Q


def smooth_trail(
    trail: list[tuple[int, np.ndarray, np.ndarray, float, bool]], sign: float, jerk: float, channel_offset_var: float
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Rauch-Tung-Striebel over one hypothesis' filtered states: read -> smoothed (x, P). (The
    filter's stop at rest is left out: a pass does not stop in the zone and go on.)"""
    reads = [entry[0] for entry in trail]
    xs = [entry[1] for entry in trail]
    Ps = [entry[2] for entry in trail]
    out = {reads[-1]: (xs[-1], Ps[-1])}
    x_next, P_next = xs[-1], Ps[-1]
    for k in range(len(trail) - 2, -1, -1):
        F, Q = transition(trail[k + 1][3], trail[k + 1][4], sign, jerk, channel_offset_var)
        predicted_x = F @ xs[k]
        predicted_P = F @ Ps[k] @ F.T + Q
        gain = np.linalg.lstsq(predicted_P, F @ Ps[k], rcond=1e-12)[0].T  # P F^T predicted_P^-1
        x_next = xs[k] + gain @ (x_next - predicted_x)
        P_next = Ps[k] + gain @ (P_next - predicted_P) @ gain.T
        out[reads[k]] = (x_next, P_next)
    return out


@dataclass
class TrackerResult:
    range_m: float
    sigma_m: float
    range_rate_mps: float
    along_m: float
    speed_mps: float
    lane_index: int
    lane_probability: float  # posterior weight of the best hypothesis' lane over all hypotheses
    hypotheses: int
    ambiguous: bool
    offset_m: float = 0.0  # the best hypothesis' closest-approach distance (its lane and tag height)
    # where the whole bank puts the tag along the road (its u, posterior mean) and how surely:
    # the mixture's spread with the range's systematic part, which moves u as much far out
    along_mean_m: float | None = None
    along_sigma_m: float | None = None
    rival_spread_m: float = 0.0  # how far in range the rivals near the best lie from it


@dataclass
class PhaseTracker:
    lane_offsets_m: tuple[float, ...]
    approaching: bool = True
    range_limits: tuple[float, float] = (0.0, 60.0)
    params: TrackerParams = field(default_factory=TrackerParams)
    # every (lane, tag height, ground) the bank tries; empty: one per lane offset, with the
    # params' slope and ground
    geometries: tuple[Geometry, ...] = ()
    hindsight: Hindsight | None = None  # offline ranging in three passes (``Hindsight``); None live
    x: np.ndarray | None = field(default=None, init=False)  # (H, N_STATE)
    P: np.ndarray | None = field(default=None, init=False)  # (H, N_STATE, N_STATE)
    # (H,) each hypothesis' geometry, an index into ``geometries`` (the kernels call it the lane)
    lane: np.ndarray | None = field(default=None, init=False)
    ll: np.ndarray | None = field(default=None, init=False)
    time_s: float = field(default=0.0, init=False)
    reads: int = field(default=0, init=False)
    channels: set = field(default_factory=set, init=False)
    _speed_time: float | None = field(default=None, init=False)
    _pending: list = field(default_factory=list, init=False)
    _settled_since: tuple[float, int, int] | None = field(
        default=None, init=False
    )  # (time, reads, hops) unambiguous since
    _hops: int = field(default=0, init=False)  # channel hops since the bank was spawned
    _lobe_rival_hop: int = field(default=-1, init=False)  # the hop count when a far rival last stood near
    _phase_only: bool = field(default=False, init=False)  # spawned without an injected speed
    _heard_doppler: bool = field(default=False, init=False)  # a read carried the reader's Doppler
    # the last unambiguous result: t, range, along, speed, offset, sigma, lane, lane probability
    _last_lock: tuple[float, ...] | None = field(default=None, init=False)
    _resettle_until: tuple[float, int] = field(default=(-math.inf, 0), init=False)  # (time, reads) after a jump
    _last_channel: int | None = field(default=None, init=False)
    _lane_offsets: np.ndarray = field(init=False)
    _floor: tuple[int, float] = field(default=(0, 0.0), init=False)  # (channels seen, range floor)
    _channel_offset_var: float = field(default=0.0, init=False)
    _misfits: deque = field(default_factory=deque, init=False)  # the best's recent reads: beyond 3 sigma?
    ids: np.ndarray | None = field(default=None, init=False)  # (H,) each hypothesis' id, with a hindsight
    _winner: tuple[int, Resolution] | None = field(default=None, init=False)  # this bank's, from the plan
    _bank_first_id: int = field(default=-1, init=False)

    def __post_init__(self) -> None:
        p = self.params
        if not self.geometries:
            height = p.ground.tag_height_m if p.ground is not None else 0.0
            self.geometries = tuple(
                Geometry(i, d, height, p.offset_slope_rad_per_hz, p.ground) for i, d in enumerate(self.lane_offsets_m)
            )
        g = self.geometries
        self._lane_offsets = np.array([x.offset_m for x in g], dtype=float)
        self._geometry_lane = np.array([x.lane_index for x in g], dtype=np.int64)
        # range-bin keepers (see _prune) are kept per lane and closest-approach offset class: the
        # tag heights of one lane that put it at about the same offset differ only near the
        # antenna, where the phases separate them anyway, but under a gantry the heights are the
        # offset (0.7 m apart), and a lane's one keeper per bin went to whichever height led far
        # out: training gantry world 2916 lost its true height that way and was flagged ok
        # 1.5 m off beneath the antenna.
        if p.keeper_offset_m > 0:
            offset_class = np.round(self._lane_offsets / p.keeper_offset_m).astype(np.int64)
            self._keeper_group = self._geometry_lane * 10_000 + offset_class - int(offset_class.min(initial=0))
        else:
            self._keeper_group = np.arange(len(g), dtype=np.int64)
        self._geometry_slope = np.array([x.slope_rad_per_hz for x in g], dtype=float)
        self._geometry_height = np.array([x.tag_height_m for x in g], dtype=float)
        grounds = [x.ground if x.ground is not None and x.ground.active else None for x in g]
        self._geometry_gamma = np.array([0.0 if gr is None else gr.reflection for gr in grounds], dtype=float)
        self._geometry_eps = np.array([(gr.permittivity or 0.0) if gr is not None else 0.0 for gr in grounds])
        self._antenna_height = next((gr.antenna_height_m for gr in grounds if gr is not None), None)
        self._ray_pattern = next((gr.pattern for gr in grounds if gr is not None), None)  # one antenna's
        self._channel_offset_var = float(max((2 * p.channel_offset_sigma_rad) ** 2, 1e-12))  # doubled

    def _model_offset(self, f: float, r: np.ndarray, geometry: np.ndarray) -> np.ndarray:
        """Doubled phase the model adds to -K f r for each hypothesis: its geometry's offset slope
        and ground reflection (whose range derivative is small next to K f and is left out of H)."""
        offset = 2.0 * self._geometry_slope[geometry] * f
        if self._antenna_height is None:
            return offset
        return offset + doubled_phase_rows(
            f,
            r,
            self._antenna_height,
            self._geometry_height[geometry],
            self._geometry_gamma[geometry],
            self._geometry_eps[geometry],
            self._ray_pattern,
        )

    # -- hypotheses ------------------------------------------------------------------------
    def _spawn(
        self,
        t: float,
        f: float,
        psi: float,
        speed: tuple[float, float] | None,
        dwell: AcquisitionDwell | None = None,
    ) -> None:
        p = self.params
        self._misfits.clear()  # a new bank: the old best's fit says nothing of it
        lo, hi = self.range_limits
        us, lanes = [], []
        for index, offset in enumerate(self._lane_offsets):
            r_lane = np.arange(max(lo, offset + 0.05), hi, p.range_step_m)
            along = np.sqrt(np.maximum(r_lane**2 - offset**2, 0.0))
            # both sides of the antenna: one range is two places on the road (approach and
            # departure), which only the range's rate of change over the next dwells tells apart
            us += [along, -along]
            lanes += [np.full(r_lane.size, index)] * 2
        u = np.concatenate(us)
        lane = np.concatenate(lanes).astype(np.int64)
        d = self._lane_offsets[lane]
        sign = -1.0 if self.approaching else 1.0
        if speed is not None:
            v = np.full(u.size, max(speed[0], 0.0))
            speed_var = speed[1] ** 2
            bias_var = np.full(u.size, self._speed_bias_var(speed))
        else:
            # phase only: the road speeds at which the first dwell's phases cohere along each
            # place's own track (``kernels.acquisition_speeds``), a few per place
            assert dwell is not None
            candidates = np.zeros((u.size, ACQUISITION_PEAKS))
            kernels.acquisition_speeds(
                np.ascontiguousarray(u),
                np.ascontiguousarray(d),
                sign,
                dwell.times_s,
                dwell.psis,
                dwell.weights,
                float(K * f),
                dwell.radial_doppler_mps,
                dwell.doppler_var,
                dwell.middle_s,
                float(p.max_speed_mps),
                ACQUISITION_RADIAL_STEP_MPS,
                ACQUISITION_SEPARATION_MPS,
                dwell.shared_radial_mps,
                ACQUISITION_CHIRP_LIMIT_RAD,
                candidates,
            )
            u, lane, d = (np.repeat(x, ACQUISITION_PEAKS) for x in (u, lane, d))
            v = candidates.reshape(-1)
            u_mid = u + sign * v * dwell.middle_s
            road_per_radial = np.hypot(u_mid, d) / np.maximum(np.abs(u_mid), 0.5)
            # the dwell's radial speed is known to ~its peak width, and the road speed that
            # it implies to that times r / |u| (near the antenna, where r >> |u|, far worse)
            speed_var = 0.15**2 + (p.acquisition_radial_sigma_mps * road_per_radial) ** 2
            bias_var = (p.speed_scale_sigma * v) ** 2  # for injected speed that may arrive later
        n = u.size
        r = np.hypot(u, d)
        phi0 = (psi + K * f * r - self._model_offset(f, r, lane)) % TWO_PI  # explains this first read
        self.x = np.stack([u, v, np.zeros(n), phi0, np.zeros(n), np.zeros(n), np.full(n, p.speed_lag_s)], axis=1)
        self.P = np.zeros((n, N_STATE, N_STATE))
        # phi0 is set from this read, phi0 = psi + K f r(u): it inherits u's uncertainty through
        # d phi0 / du = K f u / r (~77 rad per metre), fully correlated, so that only the
        # combination -K f r + phi0 that one read measures is known. An independent phi0 prior
        # would pin u to within millimetres of its spawn grid point (0.4 m apart) for good: the
        # hops, which measure the absolute range, could then never pull a hypothesis onto it.
        var_u = (p.range_step_m / 2) ** 2
        gain = K * f * u / np.maximum(r, 1e-3)
        self.P[:, 0, 0] = var_u
        self.P[:, 0, 3] = self.P[:, 3, 0] = gain * var_u
        self.P[:, 3, 3] = gain**2 * var_u + 0.3**2
        self.P[:, 1, 1] = speed_var
        self.P[:, 5, 5] = bias_var
        if speed is not None:  # v = report - b - noise: v and b start anti-correlated
            self.P[:, 1, 5] = self.P[:, 5, 1] = -bias_var
        self.P[:, 2, 2] = 1.5**2
        self.P[:, 4, 4] = self._channel_offset_var
        self.P[:, 6, 6] = p.speed_lag_sigma_s**2
        self.lane, self.ll = lane, np.array([self.geometries[i].log_prior for i in lane], dtype=float).reshape(n)
        if self.hindsight is not None:
            self.ids = self.hindsight.take(n)
            first, last = int(self.ids[0]), int(self.ids[-1])
            self._bank_first_id = first
            self._winner = next(((i, r) for i, r in self.hindsight.plan.items() if first <= i <= last), None)
        self.time_s = t
        self._settled_since = None
        self._phase_only = speed is None
        self.channels = {round(f / 1e5)}
        self._last_channel = round(f / 1e5)
        self.reads = 1

    def _speed_bias_var(self, speed: tuple[float, float]) -> float:
        return speed_bias_var(speed[0], speed[1], self.params.speed_scale_sigma)

    def _speed_white_var(self, speed: tuple[float, float]) -> float:
        return speed_white_var(speed[0], speed[1], self.params.speed_scale_sigma)

    def _prune(self) -> None:
        p = self.params
        rows = kernels.prune_rows(
            self.x,
            self.ll,
            self.lane,
            self._lane_offsets,
            self._keeper_group[self.lane],  # range-bin keepers per lane and offset class
            float(p.prune_log_likelihood),
            float(p.diversity_bin_m),
            float(self.range_limits[1]) + 10.0,
            float(p.max_speed_mps) + 5,
            int(p.max_hypotheses),
            float(p.merge_u_m),
            float(p.merge_v_mps),
            float(p.side_log_likelihood),
        )
        if rows.size == 0:
            self.x = None  # nothing physically possible is left: acquire again
            return
        if rows.size < self._bank()[0].shape[0]:
            self._select(rows)
        ll = self._bank()[3]
        ll -= ll.max()

    def _bank(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """x, P, lane, ll of an acquired bank."""
        assert self.x is not None and self.P is not None and self.lane is not None and self.ll is not None
        return self.x, self.P, self.lane, self.ll

    def _select(self, rows: np.ndarray) -> None:
        """Keep only ``rows`` (ascending) of the bank: compacted in place, the leading slices kept."""
        x, P, lane, ll = self._bank()
        count = kernels.keep_rows(x, P, lane, ll, rows)
        self.x, self.P, self.lane, self.ll = x[:count], P[:count], lane[:count], ll[:count]
        if self.ids is not None:
            self.ids = self.ids[rows]

    # -- public ----------------------------------------------------------------------------
    def update(
        self,
        t: float,
        f: float,
        phase_rad: float,
        sigma_phase_rad: float,
        speed: tuple[float, float] | None,
        speed_time_s: float | None = None,
        rssi_dbm: float | None = None,
        doppler_hz: float | None = None,
    ) -> TrackerResult | None:
        """One read. ``speed`` (m/s, sigma) is applied once per report (``speed_time_s``): applying
        the same report at every read would count its scale error many times over."""
        psi = (2.0 * phase_rad) % TWO_PI
        r_var = (2.0 * sigma_phase_rad) ** 2
        if self.x is not None and t - self.time_s > self.params.max_gap_s:
            self.x = None  # too long a silence: start over
        if self.x is None:
            if speed is not None:
                self._spawn(t, f, psi, speed)
                self._speed_time = speed_time_s
                return None
            return self._acquire(t, f, phase_rad, sigma_phase_rad, rssi_dbm, doppler_hz)
        dt = t - self.time_s
        self.time_s = t
        fresh = speed is not None and (
            speed_time_s is None or self._speed_time is None or speed_time_s > self._speed_time
        )
        age = 0.0
        if fresh:
            self._speed_time = speed_time_s
            self._phase_only = False
            # the report measured v at its own time: v(t - age) = v - a * age
            age = 0.0 if speed_time_s is None else max(t - speed_time_s, 0.0)
        channel = round(f / 1e5)
        # Each channel carries its own small random offset e, the same for all of its reads
        # (state 4). At a hop the new channel's e is a fresh draw, independent of all else:
        # without it a dwell's reads, all offset alike, would count as independent evidence of
        # range; letting phi0 random-walk at each hop instead would let it drift without bound
        # and absorb a range error of a few decimetres.
        hop = channel != self._last_channel
        self._last_channel = channel
        self._hops += hop
        p = self.params
        sign = -1.0 if self.approaching else 1.0
        # (every argument as the kernels were compiled for: float64 scalars, C-contiguous arrays)
        kernels.predict_and_report(
            self.x,
            self.P,
            self.ll,
            float(dt),
            sign,
            float(p.jerk_mps3),
            fresh,
            float(speed[0]) if fresh and speed is not None else 0.0,
            self._speed_white_var(speed) if fresh and speed is not None else 1.0,
            float(age),
            hop,
            self._channel_offset_var,
            float(p.outlier_probability),
        )
        geometry = self._bank()[2]
        d = self._lane_offsets[geometry]
        offset = np.ascontiguousarray(self._model_offset(f, np.hypot(self.x[:, 0], d), geometry), dtype=np.float64)
        use_doppler = doppler_hz is not None and p.doppler_sigma_hz > 0
        self._heard_doppler = self._heard_doppler or use_doppler
        self._record_fit(d, offset, K * f, psi, r_var)
        kernels.phase_read(
            self.x,
            self.P,
            self.ll,
            d,
            offset,
            K * f,
            psi,
            r_var,
            float(p.max_predicted_phase_sigma_rad) ** 2,
            float(p.outlier_probability),
            # RSSI is weak and correlated evidence (fading and the antenna pattern change slowly):
            # one measurement per channel dwell, not one per read, and only when calibrated
            rssi_dbm is not None and p.rssi_at_1m_dbm is not None and hop,
            float(rssi_dbm or 0.0),
            float(p.rssi_at_1m_dbm or 0.0),
            float(p.rssi_sigma_db),
            use_doppler,
            sign,
            float(doppler_to_radial_mps(doppler_hz or 0.0, f)),
            float(doppler_to_radial_mps(p.doppler_sigma_hz, f)) ** 2,
        )
        self.reads += 1
        self.channels.add(channel)
        self._prune()
        if self.x is None:
            return None
        result = self.result()
        # A bank that disagrees with what it was told is not to be trusted, however sure it is of
        # itself: a best hypothesis far off the injected speed (an uncalibrated offset slope or a
        # wrong geometry pulls it there), or a range beyond where the antenna reads at all.
        # (The result is this read's own, so the flag is set in place: a dataclass copy per test
        # cost ~60 us a read.)
        doubted = (speed is not None and abs(result.speed_mps - speed[0]) > 5.0 * speed[1] + 1.0) or (
            result.range_m > self.range_limits[1]
        )
        blind = self._phase_only and not self._heard_doppler
        doubted |= sum(self._misfits) > (p.fit_outliers_blind if blind else p.fit_outliers)
        doubted |= blind and result.speed_mps < p.blind_min_speed_mps
        result.ambiguous = result.ambiguous or doubted  # the jump test below sees the flag
        if self._jumped(t, result):
            self._resettle_until = (t + p.jump_settle_s, self.reads + p.jump_settle_reads)
        unsettled = result.ambiguous or t < self._resettle_until[0] or self.reads < self._resettle_until[1]
        # (after the jump test, which must see the bank's own lock: a rival lobe's wait hides none)
        if result.rival_spread_m > p.lobe_rival_m:
            self._lobe_rival_hop = self._hops
        unsettled |= not self._phase_only and self._lobe_rival_hop == self._hops
        # Ambiguity with hysteresis: a bank whose rivals agree for one read after a long ambiguous
        # spell (weak far-out phases, a slow pass) has not settled; it must stay settled for
        # ``settle_s`` and ``settle_reads`` before an estimate may be ok.
        if unsettled:
            self._settled_since = None
        elif self._settled_since is None:
            self._settled_since = (t, self.reads, self._hops)
        settled = self._settled_since is not None and (
            t - self._settled_since[0] >= p.settle_s
            and self.reads - self._settled_since[1] >= p.settle_reads
            and (not self._phase_only or self._hops - self._settled_since[2] >= p.settle_hops_phase_only)
        )
        result.ambiguous = result.ambiguous or not settled
        if self._winner is not None:
            # (after every causal test above: their state must evolve as in the first pass)
            revised = self._winner_result(t, float(dt), hop, speed)
            # (pass 3 revises only what the causal tests flagged; pass 2 records either way)
            if revised is not None and result.ambiguous:
                return revised
        return result

    @property
    def bank_id(self) -> int | None:
        """The first id of the current bank (with a hindsight): it names the bank."""
        return None if self.ids is None or self.x is None else self._bank_first_id

    @property
    def hops(self) -> int:
        """Channel hops since the bank was spawned."""
        return self._hops

    def hypothesis_range(self, hypothesis_id: int) -> float | None:
        """The range of the hypothesis with this id (with a hindsight), None once it is pruned."""
        row = self._row_of(hypothesis_id)
        if row is None:
            return None
        x, _, lane, _ = self._bank()
        return math.hypot(float(x[row, 0]), float(self._lane_offsets[lane[row]]))

    def _row_of(self, hypothesis_id: int) -> int | None:
        """The bank row of the hypothesis with this id (with a hindsight), None once it is pruned."""
        if self.ids is None or self.x is None:
            return None
        rows = np.flatnonzero(self.ids == hypothesis_id)
        return int(rows[0]) if rows.size else None

    @property
    def best_id(self) -> int | None:
        return None if self.ids is None or self.ll is None else int(self.ids[int(np.argmax(self.ll))])

    def _winner_result(self, t: float, dt: float, hop: bool, speed: tuple[float, float] | None) -> TrackerResult | None:
        """Passes 2 and 3 of a ``Hindsight``: the hypothesis the first pass became sure of, over the
        ``HINDSIGHT_LOOKBACK_S`` up to its confirmed ok estimate. Pass 2 records its filtered state
        and reports it; pass 3 reports its smoothed state. Its own tests still apply: its speed
        against the injected one, its range within the antenna's reach."""
        assert self._winner is not None and self.hindsight is not None
        winner, resolution = self._winner
        if not resolution.time_s - HINDSIGHT_LOOKBACK_S <= t <= resolution.time_s:
            return None
        row = self._row_of(winner)
        if row is None:
            return None
        x_bank, P_bank, lane, _ = self._bank()
        sign = -1.0 if self.approaching else 1.0
        if self.hindsight.smoothed is None:
            self.hindsight.models[winner] = (sign, float(self.params.jerk_mps3), self._channel_offset_var)
            self.hindsight.trails.setdefault(winner, []).append(
                (self.reads, x_bank[row].copy(), P_bank[row].copy(), dt, hop)
            )
            x, P = x_bank[row], P_bank[row]
        else:
            smoothed = self.hindsight.smoothed.get(winner, {}).get(self.reads)
            if smoothed is None:
                return None
            x, P = smoothed
        u, v = float(x[0]), max(float(x[1]), 0.0)
        offset = float(self._lane_offsets[lane[row]])
        r = max(math.hypot(u, offset), 1e-3)
        u_var = max(float(P[0, 0]), 0.0)
        systematic_var = self._systematic_var(int(lane[row]), r)
        doubted = (speed is not None and abs(v - speed[0]) > 5.0 * speed[1] + 1.0) or r > self.range_limits[1]
        return TrackerResult(
            range_m=r,
            sigma_m=max(math.sqrt((u / r) ** 2 * u_var + systematic_var), resolution.sigma_m),
            range_rate_mps=sign * v * u / r,
            along_m=u,
            speed_mps=v,
            lane_index=int(self._geometry_lane[lane[row]]),
            lane_probability=resolution.lane_probability,
            hypotheses=int(x_bank.shape[0]),
            ambiguous=bool(doubted),
            offset_m=offset,
            along_mean_m=u,
            along_sigma_m=max(math.sqrt(u_var + systematic_var), resolution.sigma_m),
        )

    def _systematic_var(self, geometry: int, range_m: float) -> float:
        """What the filters' covariance does not hold, as a range variance: the channel spread's
        floor and a share of the geometry's calibrated ground reach at this range."""
        ground = self.geometries[geometry].ground
        # a calibrated ground is known only roughly: a share of its reach at this range, as the
        # stopped-tag solver counts it (the phases of a pass average it only partly)
        ground_sigma = 0.0 if ground is None else self.params.ground_range_error * ground.range_bias_bound(range_m)
        return self._systematic_floor() ** 2 + ground_sigma**2

    def best_ground(self) -> GroundPath | None:
        """The ground (with its tag height) of the best hypothesis' geometry; None in free space."""
        if self.ll is None or self.lane is None:
            return None
        ground = self.geometries[int(self.lane[int(np.argmax(self.ll))])].ground
        return ground if ground is not None and ground.active else None

    def _record_fit(self, d: np.ndarray, offset: np.ndarray, k_f: float, psi: float, r_var: float) -> None:
        """Whether this read falls beyond 3 sigma of the best hypothesis' predicted phase (before
        the read updates it). A read whose predicted phase is too loose to unwrap tests nothing."""
        assert self.x is not None and self.P is not None and self.ll is not None
        misfit = kernels.predicted_misfit(
            self.x,
            self.P,
            d,
            offset,
            int(np.argmax(self.ll)),
            float(k_f),
            float(psi),
            float(r_var),
            float(self.params.max_predicted_phase_sigma_rad) ** 2,
        )
        self._misfits.append(misfit)
        if len(self._misfits) > self.params.fit_window:
            self._misfits.popleft()

    def _jumped(self, t: float, result: TrackerResult) -> bool:
        """Whether the posterior mean left the last confident lock's prediction by more than both
        sigmas allow (a rival lobe took over: a departing pass at 30 m/s, phase only, slid 3.5 m
        off over three reads of widened sigma and was flagged ok on the fourth). The reference is
        the last result the bank itself found unambiguous, for at most a second, moved along its
        own track (the range rate swings through zero at closest approach), loosened by 0.5 m/s."""
        previous = self._last_lock
        if not result.ambiguous:
            self._last_lock = (
                t,
                result.range_m,
                result.along_m,
                result.speed_mps,
                result.offset_m,
                result.sigma_m,
                result.lane_index,
                result.lane_probability,
            )
        if previous is None or t - previous[0] > 1.0:
            return False
        t0, r0, u0, v0, d0, sigma0, lane0, lane_probability0 = previous
        if result.lane_index != lane0 and lane_probability0 >= self.params.lane_flip_probability:
            return True
        sign = -1.0 if self.approaching else 1.0
        dt = t - t0
        predicted = r0 + math.hypot(u0 + sign * v0 * dt, d0) - math.hypot(u0, d0)  # du/dt = sign v
        p = self.params
        allowed = p.jump_sigmas * math.hypot(sigma0, result.sigma_m) + 0.5 * dt
        return abs(result.range_m - predicted) > max(allowed, p.jump_min_m)

    def _acquire(
        self, t: float, f: float, phase_rad: float, sigma: float, rssi_dbm: float | None, doppler_hz: float | None
    ) -> TrackerResult | None:
        """Phase only: wait for a few reads on one channel, spawn a bank whose speeds are those
        the reads cohere at (plus the reader's Doppler of those reads when it reports one; see
        ``kernels.acquisition_speeds``), then replay the reads through it."""
        if self._pending and abs(self._pending[0][1] - f) > 1.0:
            self._pending = []
        self._pending.append((t, f, phase_rad, sigma, rssi_dbm, doppler_hz))
        if len(self._pending) < 5 or t - self._pending[0][0] < 0.08:
            return None
        times = np.array([x[0] for x in self._pending]) - self._pending[0][0]
        weights = 1.0 / np.square([2 * x[3] for x in self._pending])
        dopplers = [x[5] for x in self._pending]
        heard = self.params.doppler_sigma_hz > 0 and all(x is not None for x in dopplers)
        psis = (2.0 * np.array([x[2] for x in self._pending])) % TWO_PI
        radial_doppler = doppler_to_radial_mps(np.array([x or 0.0 for x in dopplers], dtype=float), f)
        doppler_var = float(doppler_to_radial_mps(self.params.doppler_sigma_hz, f)) ** 2 if heard else 0.0
        dwell = AcquisitionDwell(
            times_s=np.ascontiguousarray(times, dtype=np.float64),
            psis=np.ascontiguousarray(psis, dtype=np.float64),
            weights=np.ascontiguousarray(weights, dtype=np.float64),
            radial_doppler_mps=np.ascontiguousarray(radial_doppler, dtype=np.float64),
            doppler_var=doppler_var,
            middle_s=float(np.average(times, weights=weights)),
            shared_radial_mps=self._shared_radial_peaks(times, psis, weights, f, radial_doppler, doppler_var),
        )
        pending, self._pending = self._pending, []
        t0, f0, phase0, _, _, _ = pending[0]
        self._spawn(t0, f0, (2.0 * phase0) % TWO_PI, None, dwell)
        result = None
        for tn, fn, phn, sn, rssi, doppler in pending[1:]:
            result = self.update(tn, fn, phn, sn, None, rssi_dbm=rssi, doppler_hz=doppler)
        return result

    def _shared_radial_peaks(
        self,
        times: np.ndarray,
        psis: np.ndarray,
        weights: np.ndarray,
        f: float,
        radial_doppler: np.ndarray,
        doppler_var: float,
    ) -> np.ndarray:
        """The radial speeds (|m/s|, best first, ``ACQUISITION_SEPARATION_MPS`` apart) at which
        the dwell coheres if its radial speed is constant: |sum w e^{j theta}| is the phase
        log-likelihood profiled over the unknown offset, so the Doppler reads' Gaussian
        log-likelihood adds to it directly. Over 0.1 s it resolves radial speed only to ~1 m/s
        and has side lobes of nearly equal height, hence several peaks."""
        speeds = np.arange(0.0, self.params.max_speed_mps, 0.05)  # |radial speed|
        grid = speeds * (-1.0 if self.approaching else 1.0)  # signed: approaching closes in
        log_like = np.abs((weights * np.exp(1j * (psis[None, :] + K * f * grid[:, None] * times[None, :]))).sum(axis=1))
        if doppler_var > 0:
            log_like = log_like - 0.5 * np.sum(np.square(grid[:, None] - radial_doppler[None, :]), axis=1) / doppler_var
        peaks: list[float] = []
        for i in np.argsort(-log_like):
            if all(abs(speeds[i] - q) > ACQUISITION_SEPARATION_MPS for q in peaks):
                peaks.append(float(speeds[i]))
            if len(peaks) == ACQUISITION_PEAKS:
                break
        return np.array(peaks or [0.0], dtype=np.float64)  # (none only if max_speed_mps is 0)

    def _systematic_floor(self) -> float:
        """The filter's covariance knows only the phase noise; per-channel offsets, an uncalibrated
        slope and multipath bias the absolute range the way a static periodogram sees them: a
        floor from the spread of the channels seen (recomputed only when a new channel appears)."""
        if self._floor[0] != len(self.channels):
            freqs = np.array(sorted(self.channels), dtype=float) * 1e5
            floor = (
                C
                / (4 * math.pi)
                * self.params.systematic_phase_rad
                / max(float(np.std(freqs)) * math.sqrt(freqs.size), 1e5)
            )
            self._floor = (len(self.channels), floor)
        return self._floor[1]

    def result(self) -> TrackerResult:
        """The range is the posterior mean over all hypotheses, each weighted by its likelihood
        (the minimum-mean-square-error estimate): early and far out, rival hypotheses a few tenths
        of a metre apart score within a unit or two of each other, and picking the best alone
        throws that away (5 m/s passes: 0.108 -> 0.102 m RMSE). Its sigma is the mixture's spread
        (each hypothesis' own variance plus its distance from the mean) with the systematic floor.
        The lane, speed and along-road position are the best hypothesis': they label one
        consistent explanation, and the lane posterior says how sure it is."""
        x, P, lane, ll = self._bank()
        best = int(np.argmax(ll))
        u, v = float(x[best, 0]), float(x[best, 1])
        lane_index = int(self._geometry_lane[lane[best]])
        r_best = math.hypot(u, float(self._lane_offsets[lane[best]]))
        # rivals: hypotheses within 3 log-likelihood units of the best; u's posterior mean and spread
        r, mixture_var, lane_probability, spread, along_mean, along_var = kernels.bank_summary(
            x, P, ll, lane, self._lane_offsets, self._geometry_lane, best, 3.0
        )
        systematic_var = self._systematic_var(int(lane[best]), r_best)
        sigma = math.sqrt(mixture_var + systematic_var)
        sign = -1.0 if self.approaching else 1.0
        return TrackerResult(
            range_m=r,
            sigma_m=max(sigma, 1e-4),
            range_rate_mps=sign * v * u / max(r_best, 1e-3),
            along_m=u,
            speed_mps=v,
            lane_index=lane_index,
            lane_probability=lane_probability,
            hypotheses=int(x.shape[0]),
            offset_m=float(self._lane_offsets[lane[best]]),
            along_mean_m=along_mean,
            along_sigma_m=math.sqrt(along_var + systematic_var),
            # rivals near the best that disagree, or much of the posterior far from it (a lock
            # whose mixture spans more than a metre is a lobe winning by luck among many)
            ambiguous=spread > 0.5 or mixture_var > AMBIGUOUS_MIXTURE_SIGMA_M**2,
            rival_spread_m=spread,
        )
