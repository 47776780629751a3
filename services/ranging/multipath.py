"""Two-ray ground multipath: the phase the ground reflection adds to a roadside read.

The one-way channel from an antenna at height h_a to a tag at height h_t is the direct path
plus one reflected off the road, H = e^{-j k d1} (1 + g e^{-j k (d2 - d1)}), k = 2 pi f / c,
with g = Gamma d1 / d2 (Gamma: the ground's reflection coefficient). A backscatter read sees
H^2, so the doubled phase the ranging works on carries 4 arg(1 + g e^{-j k (d2 - d1)}) on top
of -K f d1. For a range R = d1, the reflected path is d2 = sqrt(R^2 + 4 h_a h_t) whatever the
lateral offset (the image antenna is 2 h_a below the direct one).

Why it matters: near the antenna the path difference d2 - d1 is ~0.5-1 m, so across the 24.5 MHz
band the term is a slowly turning phase that the periodogram reads as range: at Gamma = -0.3
and 1.2 m heights it biases ranges at 2-10 m by 0.1-0.3 m, ten times the noise floor. Gamma
is a property of the site (the road surface, the antenna height), so calibration estimates it
once, with the offset slope, and ranging subtracts the term.

A real ground's Gamma is not one number: it depends on the grazing angle psi, tan psi =
(h_a + h_t) / horizontal distance (Fresnel). For a horizontally polarized tag and a ground of
relative permittivity eps, Gamma(psi) = (sin psi - sqrt(eps - cos^2 psi)) / (sin psi + sqrt(eps -
cos^2 psi)): about -0.4 at 2 m and -0.93 at 40 m for eps = 4 and 1.2 m heights. A constant
fitted at 10 m is then wrong at 2 m and at 40 m, so ``GroundPath`` also takes a permittivity
(``calibration`` fits whichever model explains the recordings better).

Nor do the two rays leave the antenna alike: the reflected one heads for the tag's image under
the road, more steeply, and the antenna's vertical pattern weighs it differently
(``site.two_ray_gain_ratio``): ~0.8 of the direct ray's amplitude at 6 m from a 2 m antenna with
a horizontal 63-degree beam, ~0.99 at 40 m. Left out, a calibration fits a ground too weak far
out or too strong near the antenna, and its bias changes with range the way Fresnel's does.
``calibration`` weighs the rays by the site's pattern when asked (``rfidnav calibrate
--ray-pattern``), and the grounds it fits carry the pattern they were fitted through
(``RayPattern``; measured in docs/measurements.md, "Both rays through the antenna's pattern").
``g`` below is the reflection's amplitude relative to the direct ray: Gamma times d1 / d2 times
that ratio.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rfidnav.schemas.rf_bands import SPEED_OF_LIGHT_MPS as C
from rfidnav.schemas.site import two_ray_gain_ratio
from rfidnav.services.ranging.ground_kernels import doubled_phase_each


@dataclass(frozen=True)
class RayPattern:
    """The antenna's vertical pattern, as the site gives it: half-power beamwidth and down-tilt."""

    beamwidth_deg: float
    down_tilt_deg: float | None = None

    def ratio(self, range_m, antenna_height_m: float, tag_height_m):
        """The reflected ray's amplitude gain over the direct ray's (``site.two_ray_gain_ratio``)."""
        return two_ray_gain_ratio(range_m, antenna_height_m, tag_height_m, self.beamwidth_deg, self.down_tilt_deg)

    @classmethod
    def of(cls, antenna) -> RayPattern:
        """A site antenna's pattern (``schemas.site.Antenna``: its beamwidth and down-tilt)."""
        return cls(float(antenna.beamwidth_deg), antenna.down_tilt_deg)

    @property
    def kernel_args(self) -> tuple[float, float]:
        """(beamwidth, tilt) for the compiled kernels."""
        return self.beamwidth_deg, self.down_tilt_deg or 0.0


def pattern_ratio(pattern: RayPattern | None, range_m, antenna_height_m: float, tag_height_m):
    """``pattern.ratio``, or 1 without a pattern."""
    return 1.0 if pattern is None else pattern.ratio(range_m, antenna_height_m, tag_height_m)


@dataclass(frozen=True)
class GroundPath:
    """What the two-ray model needs to know about one antenna's view of the tags."""

    antenna_height_m: float
    tag_height_m: float
    reflection: float  # Gamma, real, in [-1, 1]; 0 switches the model off (unless a permittivity is given)
    permittivity: float | None = None  # a Fresnel ground instead of the constant Gamma
    pattern: RayPattern | None = None  # the antenna's vertical pattern on both rays (None: alike)

    @property
    def active(self) -> bool:
        return self.reflection != 0.0 or self.permittivity is not None

    def coefficient(self, range_m):
        """Gamma at this range (the constant, or Fresnel at the range's grazing angle), times the
        antenna's gain on the reflected ray over the direct one."""
        if self.permittivity is None:
            gamma = self.reflection
        else:
            gamma = fresnel_reflection(range_m, self.antenna_height_m, self.tag_height_m, self.permittivity)
        if self.pattern is None:
            return gamma
        return gamma * self.pattern.ratio(range_m, self.antenna_height_m, self.tag_height_m)

    def doubled_phase(self, frequency_hz, range_m):
        """The reflection's contribution to the doubled phase (radians), broadcasting numpy arrays."""
        return doubled_phase(frequency_hz, range_m, self.antenna_height_m, self.tag_height_m, self.coefficient(range_m))

    def _path(self, range_m: float) -> tuple[float, float]:
        """(d2 - d1, g) at this range: the reflected path's excess length and its relative amplitude."""
        r = max(float(range_m), 1e-3)
        reflected = math.sqrt(r * r + 4.0 * self.antenna_height_m * self.tag_height_m)
        return reflected - r, float(self.coefficient(r)) * r / reflected

    def _one_way(self, frequency_hz, range_m: float):
        """(g, |1 + g e^{-j turn}|): the reflection's relative amplitude at this range and the
        one-way channel's magnitude against the direct path alone, per frequency."""
        excess, g = self._path(range_m)
        turn = 2.0 * math.pi * np.asarray(frequency_hz, dtype=float) * excess / C
        return g, np.abs(1.0 + g * np.exp(-1j * turn))

    def phase_sensitivity(self, frequency_hz, range_m):
        """d doubled_phase / d g per unit relative error of g (radians): 4 |g| / |1 + g e^{-j turn}|.
        Near a two-ray null the reflection's phase swings with the smallest error in Gamma, so a
        model fitted on a few recordings is least trustworthy exactly there."""
        g, magnitude = self._one_way(frequency_hz, range_m)
        return 4.0 * abs(g) / np.maximum(magnitude, 1e-3)

    def power_gain_db(self, frequency_hz, range_m: float):
        """What the reflection does to a read's power (dB, round trip: |H|^2 twice), against the
        direct path alone: up to 20 log10((1 + |g|)^2) where the two arrive in phase, far below 0
        in a null."""
        _, magnitude = self._one_way(frequency_hz, range_m)
        return 40.0 * np.log10(np.maximum(magnitude, 1e-6))

    def range_bias_bound(self, range_m: float) -> float:
        """How far the reflection can move the apparent range at this range: the doubled phase's
        slope across frequency, as range, is (d arg / d turn) (d2 - d1), and d arg / d turn
        reaches |g| / (1 - |g|) near a null. A ground known only roughly leaves an error that is a
        share of this bound (a few centimetres far out or for a low antenna, a metre under a
        high antenna over a wet road)."""
        excess, g = self._path(range_m)
        g = min(abs(g), 0.9)
        return excess * g / (1.0 - g)

    def doubled_phase_slope(self, frequency_hz, range_m, step_m: float = 1e-4):
        """d doubled_phase / d range (radians per metre), by a central difference."""
        return (
            self.doubled_phase(frequency_hz, np.asarray(range_m) + step_m)
            - self.doubled_phase(frequency_hz, np.asarray(range_m) - step_m)
        ) / (2 * step_m)


def doubled_phase_rows(
    frequency_hz: float,
    range_m,
    antenna_height_m: float,
    tag_height_m,
    reflection,
    permittivity,
    pattern: RayPattern | None = None,
):
    """``doubled_phase`` with a tag height, a constant Gamma and a permittivity per element (arrays
    of one shape; permittivity 0 where that element's ground is the constant Gamma): one call
    for a bank of hypotheses that each hold their own tag height and ground, seen through one
    antenna's ``pattern``. One frequency and 1-D arrays (the tracker's bank on a read) go through
    the compiled ``doubled_phase_each``."""
    if np.ndim(frequency_hz) == 0 and np.ndim(tag_height_m) == 1:
        heights = np.asarray(tag_height_m, dtype=float)
        beamwidth, tilt = pattern.kernel_args if pattern is not None else (0.0, 0.0)
        return doubled_phase_each(
            float(frequency_hz),
            _each(range_m, heights.size),
            float(antenna_height_m),
            heights,
            _each(reflection, heights.size),
            _each(permittivity, heights.size),
            2.0 * math.pi / C,
            beamwidth,
            tilt,
        )
    fresnel = fresnel_reflection(range_m, antenna_height_m, tag_height_m, np.where(permittivity > 0, permittivity, 4.0))
    gamma = np.where(permittivity > 0, fresnel, reflection) * pattern_ratio(
        pattern, range_m, antenna_height_m, tag_height_m
    )
    return doubled_phase(frequency_hz, range_m, antenna_height_m, tag_height_m, gamma)


def _each(values, size: int) -> np.ndarray:
    """``values`` as a contiguous float array of ``size`` elements (a scalar repeated)."""
    array = np.asarray(values, dtype=float)
    if array.shape == (size,) and array.flags.c_contiguous:
        return array
    return np.full(size, float(array)) if array.ndim == 0 else np.ascontiguousarray(array.reshape(size))


def fresnel_reflection(range_m, antenna_height_m: float, tag_height_m, permittivity):
    """Fresnel reflection coefficient (horizontal polarization, lossless ground) at the grazing
    angle of a tag at slant range ``range_m``."""
    r = np.maximum(np.asarray(range_m, dtype=float), 1e-3)
    horizontal = np.sqrt(np.maximum(r * r - (antenna_height_m - tag_height_m) ** 2, 1e-6))
    grazing = np.arctan2(antenna_height_m + tag_height_m, horizontal)
    sin, cos2 = np.sin(grazing), np.cos(grazing) ** 2
    root = np.sqrt(permittivity - cos2)
    return (sin - root) / (sin + root)


def doubled_phase(frequency_hz, range_m, antenna_height_m: float, tag_height_m, reflection):
    r = np.maximum(np.asarray(range_m, dtype=float), 1e-3)
    reflected = np.sqrt(r * r + 4.0 * antenna_height_m * tag_height_m)
    g = reflection * r / reflected
    turn = 2.0 * math.pi * np.asarray(frequency_hz, dtype=float) * (reflected - r) / C
    return 4.0 * np.arctan2(-g * np.sin(turn), 1.0 + g * np.cos(turn))
