"""The motion-aware multi-frequency estimator: static accuracy against the Cramer-Rao bound."""
import math

import numpy as np
import pytest

from schemas.rf_bands import FCC_HOP_TABLE_HZ, SPEED_OF_LIGHT_MPS
from services.ranging.multifreq import StaticRanger, crlb_range_variance, periodogram_peak, K
from sim.rf import RfParams, RoadsideLink


def static_run(distance, seed, seconds=12.0, rf=RfParams()):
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


def test_periodogram_finds_the_range_of_clean_phases():
    f = np.array([FCC_HOP_TABLE_HZ[i] for i in (0, 3, 4, 11, 19, 20, 33, 41, 49)])
    psi = (-K * f * 23.456 + 1.0) % (2 * math.pi)
    r, ambiguous, _ = periodogram_peak(f, psi, np.full(f.size, 1 / 0.2 ** 2), 0.0, 80.0)  # sigma_psi 0.2 rad
    assert r == pytest.approx(23.456, abs=2e-3) and not ambiguous


@pytest.mark.parametrize("distance", [2.0, 10.0, 25.0])
def test_static_range_is_centimetric_and_near_the_bound(distance):
    errors, bounds = static_run(distance, seed=4)
    rmse = float(np.sqrt(np.mean(errors ** 2)))
    assert rmse < 0.10, rmse  # the static target at every distance
    assert rmse < 2.5 * float(np.sqrt(np.mean(bounds ** 2))), (rmse, bounds.mean())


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
