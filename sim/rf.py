"""RF model of the roadside link: what a monostatic UHF reader measures from one tag.

phase = (-4*pi*f*D/c + phi_tag + m*f + b + jitter[channel]) mod 2*pi, then reported modulo pi
(a random pi flip), with Gaussian noise that grows at weak signal and 12-bit quantization
(thesis eq. 2.2 and ../shared/notes/rf-ranging.md). RSSI follows two-way free-space loss
(40 dB/decade) with an antenna pattern; the read rate falls off near the reader's sensitivity.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass, field

import numpy as np

from rfidnav.schemas.rf_bands import FCC_CHANNEL_COUNT, FCC_HOP_TABLE_HZ, PHASE_RAW_FULL_SCALE, SPEED_OF_LIGHT_MPS
from rfidnav.schemas.scenario import RfParams


def hop_sequence(rng: np.random.Generator) -> np.ndarray:
    """A pseudo-random order of the 50 FCC channels (1-based channel indices)."""
    return rng.permutation(FCC_CHANNEL_COUNT) + 1


@dataclass
class RoadsideLink:
    """One reader antenna's view of tags: per-reader hop sequence and hardware offsets."""

    params: RfParams
    rng: np.random.Generator
    hop_order: np.ndarray = field(init=False)
    session_offset_rad: float = field(init=False)
    channel_jitter: np.ndarray = field(init=False)
    tag_offsets: dict[str, float] = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        self.hop_order = hop_sequence(self.rng)
        self.session_offset_rad = float(self.rng.uniform(0, 2 * math.pi))
        self.channel_jitter = self.rng.normal(0, self.params.channel_jitter_rad, FCC_CHANNEL_COUNT)

    def channel_at(self, time_s: float) -> int:
        return int(self.hop_order[int(time_s // self.params.dwell_s) % FCC_CHANNEL_COUNT])

    def rssi_dbm(self, range_m: float, off_boresight_rad: float, beamwidth_rad: float) -> float:
        gain_db = -12.0 * (off_boresight_rad / beamwidth_rad) ** 2
        return (
            self.params.rssi_at_1m_dbm
            - 40.0 * math.log10(max(range_m, 0.1))
            + max(gain_db, -25.0)
            + float(self.rng.normal(0, self.params.shadowing_db))
        )

    def read_probability(self, rssi_dbm: float, dt: float) -> float:
        margin = rssi_dbm - self.params.sensitivity_dbm
        if margin <= 0:
            return 0.0
        return min(1.0, self.params.read_rate_hz * dt * min(1.0, margin / self.params.rate_falloff_db))

    def multipath(
        self, channel_index: int, horizontal_m: float, antenna_height_m: float, tag_height_m: float
    ) -> tuple[float, float]:
        """(phase error rad, gain dB) of the two-ray ground reflection, squared for the round trip."""
        f = FCC_HOP_TABLE_HZ[channel_index - 1]
        direct = math.hypot(horizontal_m, antenna_height_m - tag_height_m)
        reflected = math.hypot(horizontal_m, antenna_height_m + tag_height_m)
        if self.params.ground_permittivity is not None:
            grazing = math.atan2(antenna_height_m + tag_height_m, max(horizontal_m, 1e-3))
            gamma: complex = self.fresnel(grazing, f)
        else:
            gamma = self.params.two_ray_reflection
        if gamma == 0.0:
            return 0.0, 0.0
        path = 1 + gamma * direct / reflected * complex(
            math.cos(-2 * math.pi * f * (reflected - direct) / SPEED_OF_LIGHT_MPS),
            math.sin(-2 * math.pi * f * (reflected - direct) / SPEED_OF_LIGHT_MPS),
        )
        round_trip = path * path
        return math.atan2(round_trip.imag, round_trip.real), 20 * math.log10(max(abs(round_trip), 1e-6))

    def fresnel(self, grazing_rad: float, frequency_hz: float) -> complex:
        """The ground's reflection coefficient at this grazing angle: Fresnel for a lossy dielectric
        (complex permittivity eps_r - j 60 lambda sigma), the chosen polarization (circular: the mean
        of the two linear ones), times the Rayleigh roughness factor exp(-2 (k h_rms sin psi)^2)."""
        p = self.params
        assert p.ground_permittivity is not None
        wavelength = SPEED_OF_LIGHT_MPS / frequency_hz
        eps = complex(p.ground_permittivity, -60.0 * wavelength * p.ground_conductivity_s_per_m)
        sin, cos2 = math.sin(grazing_rad), math.cos(grazing_rad) ** 2
        root = cmath.sqrt(eps - cos2)
        horizontal = (sin - root) / (sin + root)
        vertical = (eps * sin - root) / (eps * sin + root)
        gamma = {"horizontal": horizontal, "vertical": vertical, "circular": (horizontal + vertical) / 2}[
            p.ground_polarization
        ]
        k = 2 * math.pi / wavelength
        return gamma * math.exp(-2.0 * (k * p.ground_roughness_m * sin) ** 2)

    def measure(
        self,
        epc: str,
        channel_index: int,
        range_m: float,
        radial_velocity_mps: float,
        rssi_dbm: float,
        phase_error_rad: float = 0.0,
    ) -> tuple[int, int]:
        """(phase_raw 0..4095, doppler_raw in 1/16 Hz) as an Impinj reader reports them."""
        p = self.params
        f = FCC_HOP_TABLE_HZ[channel_index - 1]
        tag_offset = self.tag_offsets.setdefault(epc, float(self.rng.uniform(0.3, 5.8)))
        phase = (
            -4 * math.pi * f * range_m / SPEED_OF_LIGHT_MPS
            + tag_offset
            + p.offset_slope_rad_per_hz * f
            + self.session_offset_rad
            + self.channel_jitter[channel_index - 1]
            + phase_error_rad
        )
        if self.rng.random() < p.pi_flip_probability:
            phase += math.pi
        noise = min(p.max_phase_noise_rad, p.phase_noise_rad * 10 ** ((p.good_signal_dbm - rssi_dbm) / 20))
        noise = max(noise, p.phase_noise_rad)
        phase = (phase + float(self.rng.normal(0, noise))) % (2 * math.pi)
        raw = (
            int(phase / (2 * math.pi) * PHASE_RAW_FULL_SCALE) % PHASE_RAW_FULL_SCALE
            if p.quantize
            else int(round(phase / (2 * math.pi) * PHASE_RAW_FULL_SCALE)) % PHASE_RAW_FULL_SCALE
        )
        doppler = -2 * radial_velocity_mps * f / SPEED_OF_LIGHT_MPS + float(self.rng.normal(0, p.doppler_noise_hz))
        return raw, int(round(doppler * 16))
