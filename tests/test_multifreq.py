"""The motion-aware multi-frequency estimator: static accuracy against the Cramer-Rao bound."""

import math

import numpy as np
import pytest

from rfidnav.schemas.rf_bands import FCC_HOP_TABLE_HZ, SPEED_OF_LIGHT_MPS
from rfidnav.schemas.scenario import RfParams
from rfidnav.services.ranging.bounds import crlb_range_variance
from rfidnav.services.ranging.model import GroundMember, K
from rfidnav.services.ranging.multipath import GroundPath, doubled_phase, doubled_phase_rows, fresnel_reflection
from rfidnav.services.ranging.static_solver import (
    StaticRanger,
    _member_models,
    grid_phasors,
    member_log_likelihoods,
    periodogram_peak,
)
from rfidnav.sim.rf import RoadsideLink


def static_run(distance, seed, seconds=12.0, rf: RfParams | None = None):
    rf = rf or RfParams()
    rng = np.random.default_rng(seed)
    link = RoadsideLink(rf, rng)
    ranger = StaticRanger()
    t, errors, bounds = 0.0, [], []
    while t < seconds:
        t += rng.exponential(1 / 30)
        channel = link.channel_at(t)
        rssi = link.rssi_dbm(distance, 0.0, 0.55)
        raw, _ = link.measure("e", channel, distance, 0.0, rssi)
        result = ranger.update(t, FCC_HOP_TABLE_HZ[channel - 1], raw * 2 * math.pi / 4096, rssi)
        if result is not None and t > 2.0 and not result.warming_up:
            errors.append(result.range_m - distance)
            bounds.append(result.crlb_sigma_m)
    return np.array(errors), np.array(bounds)


def test_crlb_matches_the_closed_form_for_equal_noise():
    f = np.array(FCC_HOP_TABLE_HZ)
    bound = math.sqrt(crlb_range_variance(f, np.full(f.size, 0.1)))
    expected = SPEED_OF_LIGHT_MPS / (4 * math.pi) * 0.1 / (np.std(f) * math.sqrt(f.size))
    assert bound == pytest.approx(expected, rel=1e-9)
    assert crlb_range_variance(f[:1], np.array([0.2])) == math.inf


def test_crlb_with_channel_jitter_stops_improving_with_more_reads():
    f = np.array(FCC_HOP_TABLE_HZ)
    few, many = np.repeat(f, 2), np.repeat(f, 200)
    no_jitter = crlb_range_variance(many, np.full(many.size, 0.1))
    jitter = crlb_range_variance(many, np.full(many.size, 0.1), channel_jitter_rad=0.05)
    floor = crlb_range_variance(f, np.full(f.size, 0.05))  # one read per channel with the jitter's sigma
    assert jitter > 10 * no_jitter and jitter == pytest.approx(floor, rel=0.03)
    assert crlb_range_variance(few, np.full(few.size, 0.1), channel_jitter_rad=0.05) > jitter


def test_two_ray_model_matches_the_simulator_and_folds_near_the_antenna():
    from rfidnav.schemas.scenario import RfParams
    from rfidnav.services.ranging.multipath import doubled_phase
    from rfidnav.sim.rf import RoadsideLink

    link = RoadsideLink(RfParams(two_ray_reflection=-0.3), np.random.default_rng(0))
    for distance in (2.0, 5.0, 20.0):
        for channel in (1, 25, 50):
            simulated, _ = link.multipath(channel, distance, 1.2, 1.2)  # horizontal = slant at equal heights
            assert 2 * simulated == pytest.approx(
                float(doubled_phase(FCC_HOP_TABLE_HZ[channel - 1], distance, 1.2, 1.2, -0.3)), abs=1e-9
            )
    # apparent range R + b(R) from the band-average phase slope: non-monotonic at 2 m, not at 8 m
    f = np.array(FCC_HOP_TABLE_HZ)

    def apparent(r):
        psi = -K * f * r + doubled_phase(f, r, 1.2, 1.2, -0.3)
        return -np.polyfit(f, psi, 1)[0] / K

    near = [apparent(r) for r in np.arange(1.8, 2.6, 0.05)]
    far = [apparent(r) for r in np.arange(7.8, 8.6, 0.05)]
    assert np.any(np.diff(near) < 0) and np.all(np.diff(far) > 0)


def test_periodogram_finds_the_range_of_clean_phases():
    f = np.array([FCC_HOP_TABLE_HZ[i] for i in (0, 3, 4, 11, 19, 20, 33, 41, 49)])
    psi = (-K * f * 23.456 + 1.0) % (2 * math.pi)
    r, ambiguous, _ = periodogram_peak(f, psi, np.full(f.size, 1 / 0.2**2), 0.0, 80.0)  # sigma_psi 0.2 rad
    assert r == pytest.approx(23.456, abs=2e-3) and not ambiguous


@pytest.mark.parametrize("distance", [2.0, 10.0, 25.0])
def test_static_range_is_centimetric_and_near_the_bound(distance):
    errors, bounds = static_run(distance, seed=4)
    rmse = float(np.sqrt(np.mean(errors**2)))
    assert rmse < 0.10, rmse  # the static target at every distance
    assert rmse < 2.5 * float(np.sqrt(np.mean(bounds**2))), (rmse, bounds.mean())


def test_scrambled_phases_do_not_give_the_range():
    rng = np.random.default_rng(0)
    ranger = StaticRanger()
    t, errors = 0.0, []
    while t < 8:
        t += rng.exponential(1 / 30)
        f = FCC_HOP_TABLE_HZ[int(t / 0.2) * 17 % 50]
        result = ranger.update(t, f, float(rng.uniform(0, 2 * math.pi)), -50.0)
        if result is not None and t > 2:
            errors.append(result.range_m - 10.0)
    assert float(np.sqrt(np.mean(np.square(errors)))) > 1.0


def _synthetic_pass(tracker, u0, d, speed, seconds, rng, inject_speed=True, doppler_sigma_hz=None):
    """Reads of a constant-speed approach at 30 reads/s, 0.2 s dwells on random channels, phase
    reported modulo pi with 0.05 rad noise; returns (time, range error) of the estimates."""
    from rfidnav.schemas.rf_bands import SPEED_OF_LIGHT_MPS as C

    hops = rng.permutation(len(FCC_HOP_TABLE_HZ))
    out = []
    for n in range(int(seconds * 30)):
        t = n / 30
        f = FCC_HOP_TABLE_HZ[hops[int(t / 0.2) % len(hops)]]
        u = u0 - speed * t
        r = math.hypot(u, d)
        phase = ((-K * f * r + 1.3) / 2 + rng.normal(0, 0.05)) % math.pi
        doppler = None
        if doppler_sigma_hz is not None:  # approaching: range rate -speed u / r, f_D = -2 rdot f / c
            doppler = 2 * speed * u / r * f / C + rng.normal(0, doppler_sigma_hz)
        result = tracker.update(
            t,
            f,
            phase,
            0.05,
            (speed, 0.05) if inject_speed else None,
            speed_time_s=t if inject_speed else None,
            doppler_hz=doppler,
        )
        if result is not None:
            out.append((t, result.range_m - r))
    return out


def test_moving_tracker_converges_between_its_spawn_grid_points():
    """A pass whose true range falls halfway between two spawn hypotheses (0.4 m apart): the
    hops must pull a hypothesis onto the truth, not leave the best one 0.2 m off."""
    from rfidnav.services.ranging.tracker import PhaseTracker, TrackerParams

    d, lo = 3.67, 3.0
    params = TrackerParams()
    grid = np.arange(max(lo, d + 0.05), 60.0, params.range_step_m)
    r0 = float(grid[np.argmin(np.abs(grid - 30.0))] + params.range_step_m / 2)
    tracker = PhaseTracker((d, 7.33), approaching=True, range_limits=(lo, 60.0), params=params)
    errors = [
        e
        for t, e in _synthetic_pass(tracker, math.sqrt(r0**2 - d**2), d, 5.0, 6.0, np.random.default_rng(3))
        if t > 4.0
    ]
    assert len(errors) > 20 and np.sqrt(np.mean(np.square(errors))) < 0.05, np.sqrt(np.mean(np.square(errors)))


def test_phase_only_acquisition_uses_the_readers_doppler_at_highway_speed():
    """No injected speed at 30 m/s: the first dwell's periodogram alone resolves radial speed to
    ~1 m/s with side lobes; the reader's Doppler of the same reads picks the right one."""
    from rfidnav.services.ranging.tracker import PhaseTracker

    rms = []
    for seed in range(4):
        tracker = PhaseTracker((3.67, 7.33), approaching=True, range_limits=(3.0, 60.0))
        out = _synthetic_pass(
            tracker, 40.0, 3.67, 30.0, 1.2, np.random.default_rng(seed), inject_speed=False, doppler_sigma_hz=2.0
        )
        rms.append(np.sqrt(np.mean(np.square([e for t, e in out if t > 0.8]))))
    assert max(rms) < 0.5, rms


def test_a_slow_pass_that_nearly_stops_keeps_its_lock():
    """1 m/s with +-2 m/s^2 swings: the vehicle slows to a crawl and the speed stops falling at
    once. A constant-acceleration prediction overshoots into reversing; clipped at rest, the
    tracker keeps the true range (this pass was 9 m off before)."""
    from rfidnav.services.common.config import load_profile
    from rfidnav.sim.ranging_scenarios import moving_recording

    recording = moving_recording(load_profile("sim").site, 1.0, seed=10)
    errors = [error for error, _ in _valid_pass_errors(recording)]
    assert len(errors) > 300 and np.sqrt(np.mean(np.square(errors))) < 0.5


def _valid_pass_errors(recording, max_range_m: float = 40.0):
    """(error, estimate) of every estimate the ranging core makes of a recording within
    ``max_range_m`` that is neither warming up nor ambiguous."""
    from rfidnav.services.ranging.core import RangingCore
    from rfidnav.sim.ranging_scenarios import as_outputs

    core = RangingCore(site=recording.site, method="multifreq")
    out = []
    for output in as_outputs(recording):
        for produced in core.handle(output.topic, {k: str(v) for k, v in output.fields.items()}, output.message):
            estimate = produced.message
            truth = float(recording.true_range(np.array([estimate.time_s]))[0])
            if "ambiguous" not in estimate.quality and "warming_up" not in estimate.quality and truth <= max_range_m:
                out.append((estimate.range_m - truth, estimate))
    return out


@pytest.mark.parametrize("mounting", ["across", "facing_departing"])
def test_the_whole_pass_is_tracked_on_both_sides_of_the_antenna(mounting):
    """An antenna that reads the tag before and after it passes: the departure is tracked as a
    departure, not as the approach's mirror image (which was 8 m off, flagged ok, before the
    hypotheses covered both sides)."""
    from rfidnav.services.common.config import load_profile
    from rfidnav.sim.ranging_scenarios import moving_recording

    recording = moving_recording(load_profile("sim").site, 15.0, seed=1, mounting=mounting, past_m=30.0)
    valid = _valid_pass_errors(recording)
    errors = [error for error, _ in valid]
    departing = sum(estimate.range_rate_mps > 0 for _, estimate in valid)
    assert len(errors) >= 10 and departing >= 5  # (an across antenna sees a 15 m/s tag ~1.5 s: ~20 reads)
    assert np.sqrt(np.mean(np.square(errors))) < 0.3 and np.max(np.abs(errors)) < 1.0


def test_sparse_far_reads_do_not_scramble_the_speed():
    """Reads 0.15 s apart at first (weak signal far out), then dense; the injected speed is 1 %
    off with a stated sigma of 0.4 m/s. Between the sparse reads a hypothesis cannot know which
    turn the phase made; updating u and v on that wrapped innovation would throw them off."""
    from rfidnav.schemas.rf_bands import SPEED_OF_LIGHT_MPS as C
    from rfidnav.services.ranging.tracker import PhaseTracker

    rms = []
    for seed in range(8):
        rng = np.random.default_rng(seed)
        tracker = PhaseTracker((3.67, 7.33), approaching=True, range_limits=(3.0, 60.0))
        speed, d, u0 = 30.0, 3.67, 42.0
        hops = rng.permutation(len(FCC_HOP_TABLE_HZ))
        times = list(np.arange(0.0, 0.6, 0.15)) + list(np.arange(0.6, 1.3, 1 / 30))
        errors = []
        for t in times:
            f = FCC_HOP_TABLE_HZ[hops[int(t / 0.2) % len(hops)]]
            u = u0 - speed * t
            r = math.hypot(u, d)
            phase = ((-K * f * r + 0.4) / 2 + rng.normal(0, 0.05)) % math.pi
            doppler = 2 * speed * u / r * f / C + rng.normal(0, 2.0)
            result = tracker.update(t, f, phase, 0.05, (speed * 1.01, 0.4), speed_time_s=t, doppler_hz=doppler)
            if result is not None and t > 1.0:
                errors.append(result.range_m - r)
        rms.append(float(np.sqrt(np.mean(np.square(errors)))))
    # a 1.3 s pass sees ~7 channels: some passes still lock on a side lobe, most must not
    assert float(np.median(rms)) < 0.15 and sum(r < 0.3 for r in rms) >= 6, rms


def test_tracker_learns_the_speedometers_lag_from_an_accelerating_pass():
    """Speed reports that trail their time stamps by 80 ms while the vehicle swings +-2 m/s^2:
    the phase's own speed shows the lag, and the tracker's lag state finds it (prior 0 +- 50 ms)."""
    from rfidnav.services.ranging.tracker import PhaseTracker

    rng = np.random.default_rng(4)
    tracker = PhaseTracker((3.67, 7.33), approaching=True, range_limits=(3.0, 60.0))
    hops = rng.permutation(len(FCC_HOP_TABLE_HZ))
    dt, lag, d = 1 / 30, 0.08, 3.67
    times = np.arange(0.0, 7.0, dt / 10)
    speed = 5.0 + 2.0 * 3.0 / (2 * math.pi) * (1 - np.cos(2 * math.pi * times / 3.0))  # a = 2 sin(2 pi t / 3)
    along = 40.0 - np.concatenate([[0.0], np.cumsum((speed[1:] + speed[:-1]) / 2 * dt / 10)])
    result = None
    for n in range(int(7.0 / dt) - 3):
        t = n * dt
        f = FCC_HOP_TABLE_HZ[hops[int(t / 0.2) % len(hops)]]
        r = math.hypot(float(np.interp(t, times, along)), d)
        phase = ((-K * f * r + 1.3) / 2 + rng.normal(0, 0.05)) % math.pi
        report = (float(np.interp(t - lag, times, speed)) + rng.normal(0, 0.02), 0.1)
        result = tracker.update(t, f, phase, 0.05, report, speed_time_s=t)
    best = int(np.argmax(tracker.ll))
    assert result is not None and result.lane_index == 0
    assert abs(tracker.x[best, 6] - lag) < 0.03, tracker.x[best, 6]


def test_static_window_sums_match_the_reads_still_in_the_window():
    """The stopped-tag ranger keeps per-channel running sums; after reads have left its window
    they must equal sums over the reads still in it, and its range the per-read periodogram's."""
    from rfidnav.services.ranging.model import MultiFreqParams
    from rfidnav.services.ranging.static_solver import periodogram_peak

    rng = np.random.default_rng(8)
    link = RoadsideLink(RfParams(), rng)
    ranger = StaticRanger(MultiFreqParams(max_window_s=3.0, min_interval_s=0.0))
    log, t, result = [], 0.0, None
    while t < 9.0:
        t += rng.exponential(1 / 30)
        channel = link.channel_at(t)
        rssi = link.rssi_dbm(17.0, 0.0, 0.55)
        raw, _ = link.measure("e", channel, 17.0, 0.0, rssi)
        phase = raw * 2 * math.pi / 4096
        log.append((t, FCC_HOP_TABLE_HZ[channel - 1], phase, rssi))
        result = ranger.update(t, FCC_HOP_TABLE_HZ[channel - 1], phase, rssi)
    window = [r for r in log if t - r[0] <= 3.0]
    assert result.reads_used == len(window) < len(log) / 2
    f = np.array([r[1] for r in window])
    w = np.array([1 / (2 * ranger.phase_sigma(r[3])) ** 2 for r in window])
    psi = np.array([(2 * r[2]) % (2 * math.pi) for r in window])
    for key, sums in ranger._channels.items():
        on = np.round(f / 1e5) == key
        assert sums[5] == on.sum() and sums[2] == pytest.approx(w[on].sum(), rel=1e-9)
        assert abs(sums[1] - np.sum(w[on] * np.exp(1j * psi[on]))) < 1e-9 * w[on].sum()
    assert len(ranger._channels) == np.unique(np.round(f / 1e5)).size
    # the lobe search weighs each channel's reads down to its offset jitter's saturation
    jitter = 4.0 * ranger.params.channel_offset_sigma_rad**2
    saturation = np.empty_like(w)
    for key in np.unique(np.round(f / 1e5)):
        on = np.round(f / 1e5) == key
        saturation[on] = 1.0 / (1.0 + jitter * w[on].sum())
    peak = periodogram_peak(f, psi, w * saturation, 0.0, 80.0, ranger._log_prior)
    assert result.range_m == pytest.approx(peak.range_m, abs=1e-9)


def _pass_reads(seed: int, n: int, duration_s: float = 8.0):
    """Read times, random FCC channels and phase sigmas of a pass, for the bound tests."""
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0.0, duration_s, n))
    return t, np.array(FCC_HOP_TABLE_HZ)[rng.integers(0, 50, n)], np.full(n, 0.1)


def test_moving_bound_reduces_to_the_static_one_and_grows_without_the_speed():
    """A 'pass' at zero speed with the speed known exactly is the static case; a real pass with
    the speed unknown carries less range information than with it known."""
    from rfidnav.services.ranging.bounds import crlb_moving_range_variance

    n = 400
    t, f, sigma = _pass_reads(2, n)
    d = 3.67
    still = np.full(n, 20.0)
    static = crlb_range_variance(f, sigma, channel_jitter_rad=0.05)
    moving_still = crlb_moving_range_variance(t, f, sigma, still, d, np.array([8.0]), 1e-9, 0.05)[0]
    # psi depends on r only through u: the range bound at u = 20 is the static one
    assert moving_still == pytest.approx(static, rel=1e-3)
    passing = 40.0 - 5.0 * t
    known = crlb_moving_range_variance(t, f, sigma, passing, d, np.array([7.9]), 1e-6, 0.05)[0]
    prior = crlb_moving_range_variance(t, f, sigma, passing, d, np.array([7.9]), 0.05, 0.05)[0]
    unknown = crlb_moving_range_variance(t, f, sigma, passing, d, np.array([7.9]), None, 0.05)[0]
    assert known <= prior <= unknown and unknown > 1.5 * known


def test_pass_bound_with_unknown_acceleration_and_speed_reports():
    """Letting the pass accelerate costs range information, most near the antenna after a long
    approach (a constant-speed history pins u there); an acceleration prior that allows none gives
    the constant-speed bound back; speed reports give some of the information back."""
    from rfidnav.services.ranging.bounds import SpeedReports, crlb_moving_range_variance

    t, f, sigma = _pass_reads(3, 300)
    d = 3.67
    passing = 42.0 - 5.0 * t
    at = np.array([2.0, 7.9])
    constant = crlb_moving_range_variance(t, f, sigma, passing, d, at, 0.07, 0.05)
    stiff = crlb_moving_range_variance(t, f, sigma, passing, d, at, 0.07, 0.05, acceleration_sigma_mps2=1e-6)
    assert stiff == pytest.approx(constant, rel=1e-3)
    free = crlb_moving_range_variance(t, f, sigma, passing, d, at, 0.07, 0.05, acceleration_sigma_mps2=1.5)
    assert np.all(free > constant)
    assert free[1] / constant[1] > 2 * free[0] / constant[0]  # the long history near the antenna is what it loses
    reports = SpeedReports(np.arange(0.0, 8.0, 0.05), 0.1, 0.01)
    reported = crlb_moving_range_variance(
        t, f, sigma, passing, d, at, None, 0.05, acceleration_sigma_mps2=1.5, speed_reports=reports
    )
    phase_only = crlb_moving_range_variance(t, f, sigma, passing, d, at, None, 0.05, acceleration_sigma_mps2=1.5)
    assert np.all(reported < phase_only)
    assert np.all(np.isfinite(reported))


def test_two_ray_fold_makes_2_m_unidentifiable_whatever_the_estimator(sim_profile):
    """The README's claim that 0.10 m at 2 m is out of reach: with the ground reflection the range
    posterior of 20 s of reads is several times wider there than the local bound, and as narrow
    as the bound at 10 m."""
    from rfidnav.benchmarks.static_posterior import range_posterior
    from rfidnav.services.ranging.multipath import GroundPath
    from rfidnav.sim.ranging_scenarios import REALISTIC_RF, static_recording

    widths = {}
    for distance in (2.0, 10.0):
        recording = static_recording(sim_profile.site, distance, seed=0)
        antenna = recording.site.rsus[0].antennas[0]
        ground = GroundPath(antenna.height_m, recording.site.vehicle_tag_height_m, REALISTIC_RF.two_ray_reflection)
        ranges = np.linspace(distance - 1.0, distance + 1.0, 801)
        posterior = range_posterior(recording, REALISTIC_RF.offset_slope_rad_per_hz, ground, ranges)
        mean = posterior @ ranges
        widths[distance] = float(np.sqrt(posterior @ (ranges - mean) ** 2))
    assert widths[2.0] > 0.10 and widths[10.0] < 0.05


def test_grid_phasors_equal_the_direct_exponentials():
    """The stopped-tag ensemble solve raises each row's phasor along the hop table's grid by
    multiplication: the same numbers as one exponential per element, on the grid (any subset of
    the FCC channels, in hop order, a channel repeated) and off it (the direct form is used)."""
    rng = np.random.default_rng(5)
    phase_per_hz = K * rng.uniform(0.5, 60.0, 400)
    table = np.array(FCC_HOP_TABLE_HZ)
    for f in (
        rng.permutation(table)[:7],
        np.concatenate([rng.permutation(table)[:20], table[:1]]),
        table + rng.normal(0.0, 3e3, table.size),  # a reader reporting frequencies off any grid
    ):
        direct = np.exp(1j * np.outer(phase_per_hz, f))
        assert np.max(np.abs(grid_phasors(phase_per_hz, f) - direct)) < 1e-9


def test_a_far_stopped_tag_too_weak_for_the_phase_test_is_found_stopped_by_its_doppler():
    """The same emulated reader's tag at 37 m, -78 to -80 dBm: its dwells do not cohere one at a
    time, so the phase test never finds it stopped and it stayed with the tracker, never ok
    (the pipeline benchmark's 30-40 m tags: 1,197 ok estimates of ~14,000). Its Doppler stays
    near 0 for seconds on end: the stopped-tag solver takes it, and ranges it ok."""
    from rfidnav.benchmarks.reader_tags import measure, tag_reads
    from rfidnav.schemas.messages import RangeQuality
    from rfidnav.services.common.config import load_profile

    profile = load_profile("sim")
    payloads, _ = tag_reads(profile, (37.0,), 20.0, 20.0)
    _, estimates = measure(profile, payloads, "multifreq")
    start = min(e.time_s for e in estimates)
    later = [e for e in estimates if e.time_s > start + 5.0]
    ok = [e for e in later if RangeQuality.OK in e.quality]
    assert len(ok) >= 0.8 * len(later)
    errors = np.array([e.range_m - 37.0 for e in ok])
    assert math.sqrt(float(np.mean(errors**2))) < 0.4
    assert np.mean(np.abs(errors) <= 2 * np.array([e.sigma_m for e in ok])) >= 0.9


def test_compiled_ensemble_profiles_equal_the_numpy_models():
    """The stopped-tag ensemble solve's compiled profiles (``member_log_likelihoods``) are the
    numpy form's |models @ y| for grounds of both kinds and any slope: on the grid (a subset of
    the FCC channels in hop order, a channel repeated, three channels far apart) and off it."""
    rng = np.random.default_rng(8)
    members = tuple(
        GroundMember(GroundPath(5.5, height, gamma, permittivity), slope, 1.0)
        for height, gamma, permittivity, slope in (
            (1.2, -0.3, None, 1.5e-7),
            (0.7, 0.0, 6.0, -2.4e-7),
            (1.6, 0.4, None, 0.0),
        )
    )
    ranges = np.arange(1.5, 12.0, 0.02)
    table = np.array(FCC_HOP_TABLE_HZ)
    for f in (
        rng.permutation(table)[:23],
        np.concatenate([rng.permutation(table)[:9], table[:1], table[:1]]),
        table[[0, 17, 49]],
        table + rng.normal(0.0, 3e3, table.size),
    ):
        y = rng.normal(size=f.size) + 1j * rng.normal(size=f.size)
        expected = np.abs(_member_models(members, ranges, f) @ y)
        assert np.max(np.abs(member_log_likelihoods(members, ranges, f, y) - expected)) < 1e-9 * expected.max()


def test_compiled_two_ray_phases_equal_the_numpy_form():
    """The tracker's per-hypothesis two-ray phase (``doubled_phase_rows``, compiled for one
    frequency over a bank) is the numpy form of ``doubled_phase`` with each element's ground."""
    rng = np.random.default_rng(9)
    n = 500
    ranges = rng.uniform(0.0, 45.0, n)
    heights = rng.uniform(0.3, 1.8, n)
    gammas = rng.uniform(-0.9, 0.9, n)
    permittivities = np.where(rng.random(n) < 0.5, rng.uniform(2.0, 20.0, n), 0.0)
    fresnel = fresnel_reflection(ranges, 4.5, heights, np.where(permittivities > 0, permittivities, 4.0))
    expected = doubled_phase(915.25e6, ranges, 4.5, heights, np.where(permittivities > 0, fresnel, gammas))
    compiled = doubled_phase_rows(915.25e6, ranges, 4.5, heights, gammas, permittivities)
    assert np.max(np.abs(compiled - expected)) < 1e-9


@pytest.mark.parametrize("distance_m", [36.0, 40.0])
def test_a_far_stopped_tag_with_no_speed_is_never_ranged_ok_as_if_crawling_past(distance_m):
    """The pipeline benchmark's emulated reader, one stopped tag far out at 20 reads/s with the
    reader's Doppler and no speed report: its phases are too weak for the stillness test one dwell
    at a time, so it stays with the tracker, which locked it at 7-8 m as a tag crawling past
    closest approach (Doppler ~0 there too) and flagged it ok. No ok estimate may be far off."""
    from rfidnav.benchmarks.reader_tags import measure, tag_reads
    from rfidnav.schemas.messages import RangeQuality
    from rfidnav.services.common.config import load_profile

    profile = load_profile("sim")
    payloads, _ = tag_reads(profile, (distance_m,), 30.0, 20.0)
    _, estimates = measure(profile, payloads, "multifreq")
    assert len(estimates) > 300
    far_off = [
        e.range_m
        for e in estimates
        if RangeQuality.OK in e.quality and abs(e.range_m - distance_m) > max(0.5, 3 * e.sigma_m)
    ]
    assert not far_off, f"{len(far_off)} ok estimates far off, e.g. {far_off[:3]}"


def test_the_trackers_shortcut_kernels_equal_the_general_forms():
    """The phase read's sparse innovation variance, the bank's in-place compaction and the
    compiled bank summary give what the general kernel and numpy give (they replaced them on the
    per-read path for speed, not to change a number)."""
    from rfidnav.services.ranging import tracker_kernels as kernels

    rng = np.random.default_rng(3)
    n = 40
    A = rng.normal(size=(n, kernels.N_STATE, kernels.N_STATE))
    P = np.ascontiguousarray(A @ A.transpose(0, 2, 1))
    PH_general, PH_short = np.zeros(kernels.N_STATE), np.zeros(kernels.N_STATE)
    for i in range(n):
        h0 = float(rng.normal())
        H = np.zeros(kernels.N_STATE)
        H[0], H[3], H[4] = h0, 1.0, 1.0
        general = kernels._innovation_variance(P, i, H, 0.04, PH_general)
        assert kernels._phase_variance(P, i, h0, 0.04, PH_short) == general
        assert np.array_equal(PH_short, PH_general)
        H[:] = 0.0
        H[0], H[1] = h0, 0.7
        general = kernels._innovation_variance(P, i, H, 0.25, PH_general)
        assert kernels._innovation_variance_2(P, i, 0, h0, 1, 0.7, 0.25, PH_short) == general
        assert np.array_equal(PH_short, PH_general)

    x = rng.normal(size=(n, kernels.N_STATE)) * 10.0
    ll = rng.normal(size=n)
    lane = rng.integers(0, 3, size=n).astype(np.int64)
    offsets = np.array([2.0, 5.5, 9.0])
    geometry_lane = np.array([0, 0, 1], dtype=np.int64)
    best = int(np.argmax(ll))
    mean, variance, lane_probability, spread, along, along_variance = kernels.bank_summary(
        x, P, ll, lane, offsets, geometry_lane, best, 3.0
    )
    w = np.exp(ll - ll[best])
    r = np.hypot(x[:, 0], offsets[lane])
    assert mean == pytest.approx(np.average(r, weights=w), rel=1e-12)
    assert along == pytest.approx(np.average(x[:, 0], weights=w), rel=1e-12)
    assert along_variance == pytest.approx(np.average(P[:, 0, 0] + (x[:, 0] - along) ** 2, weights=w), rel=1e-12)
    same = geometry_lane[lane] == geometry_lane[lane[best]]
    assert lane_probability == pytest.approx(w[same].sum() / w.sum(), rel=1e-12)

    rows = np.sort(rng.choice(n, size=17, replace=False)).astype(np.int64)
    expected = (x[rows].copy(), P[rows].copy(), lane[rows].copy(), ll[rows].copy())
    count = kernels.keep_rows(x, P, lane, ll, rows)
    assert count == rows.size
    for kept, want in zip((x[:count], P[:count], lane[:count], ll[:count]), expected):
        assert np.array_equal(kept, want)


def _doppler_judgements(radial_mps, seconds: float, seed: int) -> list[tuple[float, bool]]:
    """(time, still by Doppler) at every read of a tag read 20 times a second on the FCC hops,
    its reader's Doppler that of ``radial_mps(t)`` with 2 Hz of noise, no speed reported: as
    ``MultiFreqEstimator.estimate`` judges it (its phases left out: too weak to cohere)."""
    from rfidnav.services.ranging.multifreq import MultiFreqEstimator
    from rfidnav.services.ranging.ranger import PhaseRead

    rng = np.random.default_rng(seed)
    estimator = MultiFreqEstimator()
    out, t = [], 0.0
    while t < seconds:
        t += rng.exponential(1 / 20)
        f = FCC_HOP_TABLE_HZ[int(t / 0.2) * 7 % len(FCC_HOP_TABLE_HZ)]
        doppler = -2 * radial_mps(t) * f / SPEED_OF_LIGHT_MPS + rng.normal(0.0, 2.0)
        estimator._keep(PhaseRead(t, f, 0.0, -79.0, doppler))
        estimator._doppler_still = estimator._doppler_says_still(t)
        out.append((t, estimator._doppler_still))
    return out


def test_a_stopped_tag_held_by_its_doppler_stays_stopped_and_is_let_go_when_it_pulls_away():
    """Judged every 0.25 s on the means of three 1 s parts, each of 20 reads scattering 0.07 m/s,
    a stopped tag held only by its Doppler failed a 0.15 m/s test about one judgement in eight:
    each failure handed it to the tracker (its reads unranged while a bank is acquired, the
    stopped-tag solver's window lost), 14-28 times in 90 s for the pipeline benchmark's far tags.
    Once stopped it now stays so while the parts are within 0.3 m/s (4 sigma); a vehicle pulling
    away at 1 m/s^2 is let go within a second."""
    start = 30.0  # the vehicle pulls away
    for seed in range(3):
        judged = _doppler_judgements(lambda t: 0.0, 60.0, seed)
        first = next(t for t, still in judged if still)
        assert first < 4.0
        assert all(still for t, still in judged if t > first), seed
        judged = _doppler_judgements(lambda t: max(t - start, 0.0), 33.0, seed)
        assert all(still for t, still in judged if 5.0 < t < start)
        assert not any(still for t, still in judged if t > start + 1.0), seed


def test_after_one_calibration_distance_passes_are_tracked_with_the_free_space_slope():
    """One distance cannot tell the ground from the slope, so the tracker runs without a ground;
    the slope it then needs is the one fitted without one (exact at the calibration's distance),
    not the one fitted together with a ground it no longer has."""
    from rfidnav.services.ranging.model import MotionPrior, MultiFreqParams
    from rfidnav.services.ranging.multifreq import tracker_geometries, tracking_slope

    ground = GroundPath(1.4, 1.2, -0.6)
    one = MultiFreqParams(
        offset_slope_rad_per_hz=2e-7,
        ground=ground,
        ground_separable=False,
        calibration_distances_m=(10.0,),
        free_space_slope_rad_per_hz=1.4e-7,
    )
    assert tracking_slope(one) == 1.4e-7
    motion = MotionPrior(
        speed_mps=20.0,
        speed_sigma_mps=0.2,
        radial_sign=-1.0,
        lane_offsets_m=(6.8, 10.4),
        lane_laterals_m=(6.8, 10.4),
        antenna_height_m=1.4,
        tag_height_m=1.2,
    )
    geometries = tracker_geometries(one, motion)
    assert geometries and all(g.ground is None and g.slope_rad_per_hz == 1.4e-7 for g in geometries)
    # recordings at several distances separate them: the slope goes with its ground
    several = MultiFreqParams(
        offset_slope_rad_per_hz=2e-7, ground=ground, calibration_distances_m=(3.0, 5.0, 7.0, 12.0)
    )
    assert tracking_slope(several) == 2e-7
    assert all(g.slope_rad_per_hz == 2e-7 for g in tracker_geometries(several, motion))
