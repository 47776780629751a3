"""The stopped-tag range bound with the offset slope and the ground known only from calibration
recordings: it behaves as an information bound must."""

from __future__ import annotations

import math

import numpy as np

from rfidnav.services.ranging.bounds import ChannelSet, crlb_calibrated_static_variance, crlb_range_variance
from rfidnav.services.ranging.multipath import GroundPath

CHANNELS_HZ = np.arange(902.75e6, 927.5e6, 0.5e6)
ANTENNA_M, TAG_M = 3.0, 1.2


def _set(range_m: float, information: float = 400.0) -> ChannelSet:
    return ChannelSet(CHANNELS_HZ, np.full(CHANNELS_HZ.size, information), range_m)


def _bound(calibration: tuple[ChannelSet, ...], reflection: float = -0.4, permittivity: float | None = None) -> float:
    return crlb_calibrated_static_variance(
        _set(15.0), calibration, ANTENNA_M, TAG_M, reflection, permittivity, channel_jitter_rad=0.02
    )


def test_more_calibration_recordings_never_loosen_the_bound():
    one = _bound((_set(10.0),))
    two = _bound((_set(10.0), _set(4.0)))
    four = _bound((_set(10.0), _set(4.0), _set(7.0), _set(25.0)))
    assert math.isfinite(one) and one >= two >= four > 0.0
    fresnel_one = _bound((_set(10.0),), 0.0, 6.0)
    fresnel_four = _bound((_set(10.0), _set(4.0), _set(7.0), _set(25.0)), 0.0, 6.0)
    assert fresnel_one >= fresnel_four > 0.0


def test_a_calibration_that_pins_slope_and_ground_leaves_the_known_ground_bound():
    # calibration recordings so precise that the slope, tag height and Gamma are as good as known:
    # what is left is the bound of a tag ranged with them known (offset still unknown)
    exact = tuple(_set(d, information=1e9) for d in (3.0, 5.0, 8.0, 12.0, 20.0, 30.0))
    known = crlb_range_variance(
        CHANNELS_HZ,
        np.full(CHANNELS_HZ.size, 1.0 / math.sqrt(400.0)),
        GroundPath(ANTENNA_M, TAG_M, -0.4),
        15.0,
        channel_jitter_rad=0.02,
    )
    assert _bound(exact) >= known * 0.999
    assert _bound(exact) <= known * 1.05


def test_without_the_calibration_the_slope_is_unknown_and_so_is_the_range():
    # the slope and the range tilt the phases alike: only the known-range recordings tell them apart
    assert _bound(()) > 100.0 * _bound((_set(10.0),))
