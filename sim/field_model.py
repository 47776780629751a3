"""A second physical model of the roadside link, written apart from ``sim.rf`` so that ranging
can be checked against a world the project's simulator did not make. It writes what a field
recording gives (READS.csv without the optional Doppler column, VEL.csv), nothing else.

Where it differs from ``sim.rf`` (on purpose: each is a physical effect the other leaves out):
- the two rays are traced: each leaves the antenna at its own angle, so the reflected ray
  (towards the tag's image under the road) has its own antenna gain, and the tag's own pattern
  weights both rays by where they arrive from;
- the ground's coefficient is seen through a linear tag dipole tilted ``tag_tilt_deg`` from
  horizontal, read by a circularly polarized antenna: the reflected/direct ratio is
  (cos t Gamma_h + j sin t Gamma_v) / (cos t + j sin t), with Fresnel Gamma_h and Gamma_v of a
  lossy ground, times the Miller-Brown-Vegh roughness factor exp(-2 g^2) I0(2 g^2);
- the tag's backscatter phase has the frequency response of a resonator (its Q and resonant
  frequency per tag), not a constant;
- RSSI is the round trip's power |h(f)|^4 (the fading of the two rays included), reported in
  0.5 dB steps; the read rate falls as a logistic of the margin over the sensitivity; a hop's
  first 10 ms carry no reads.
The phase convention is the reader's (thesis eq. 2.1): -4 pi f D / c plus offsets, reported
modulo pi (a random pi per read), 12-bit."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

C = 299_792_458.0
CHANNELS_HZ = 902.75e6 + 0.5e6 * np.arange(50)  # the FCC hop table
HOP_SETTLE_S = 0.010


@dataclass(frozen=True)
class FieldLink:
    """The hidden truths of one installation: ground, hardware and link."""

    ground_permittivity: float = 6.0
    ground_conductivity_s_per_m: float = 0.005
    ground_roughness_m: float = 0.01
    tag_tilt_deg: float = 20.0
    rssi_at_1m_dbm: float = -8.0  # the round trip's power at 1 m on boresight, no ground
    sensitivity_dbm: float = -82.0
    phase_noise_at_minus60_rad: float = 0.07
    offset_slope_rad_per_hz: float = 2e-7
    channel_offset_sigma_rad: float = 0.04
    tag_q: float = 4.0
    tag_resonance_hz: float = 915e6
    tag_resonance_spread_hz: float = 4e6  # per tag
    read_rate_hz: float = 80.0
    dwell_s: float = 0.2
    beamwidth_deg: float = 63.0
    front_to_back_db: float = 18.0
    tag_front_to_back_db: float = 10.0


@dataclass(frozen=True)
class FieldGeometry:
    """Road coordinates: x along the road, y across it (left positive), z up."""

    antenna_xyz: tuple[float, float, float]
    boresight_yaw_deg: float  # 0: towards +x; 180: towards -x (facing traffic that moves +x)
    tag_height_m: float


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


@dataclass
class FieldReader:
    """One reader antenna and the tags it reads, with its hop order and per-channel offsets."""

    link: FieldLink
    geometry: FieldGeometry
    rng: np.random.Generator
    hop_order: np.ndarray = field(init=False)
    channel_offsets: np.ndarray = field(init=False)
    _tags: dict = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        self.hop_order = self.rng.permutation(CHANNELS_HZ.size)
        self.channel_offsets = self.rng.normal(0.0, self.link.channel_offset_sigma_rad, CHANNELS_HZ.size)

    def _tag(self, epc: str) -> tuple[float, float]:
        if epc not in self._tags:
            resonance = self.link.tag_resonance_hz + self.rng.normal(0.0, self.link.tag_resonance_spread_hz)
            self._tags[epc] = (float(self.rng.uniform(0, 2 * math.pi)), float(resonance))
        return self._tags[epc]

    def _antenna_gain(self, direction: np.ndarray) -> np.ndarray:
        """Power gain towards unit vectors ``direction``: cos^n off boresight (n from the half-power
        beamwidth), the back hemisphere at the front-to-back ratio."""
        yaw = math.radians(self.geometry.boresight_yaw_deg)
        boresight = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        cos_off = direction @ boresight
        n = math.log(0.5) / math.log(math.cos(math.radians(self.link.beamwidth_deg) / 2))
        back = 10 ** (-self.link.front_to_back_db / 10)
        return np.maximum(np.clip(cos_off, 0.0, 1.0) ** n, back)

    def _tag_gain(self, arriving_from: np.ndarray, facing: np.ndarray) -> np.ndarray:
        """A dipole's cardioid-like pattern towards the reader: full in front, weaker behind."""
        cos_off = np.sum(arriving_from * facing, axis=-1)
        back = 10 ** (-self.link.tag_front_to_back_db / 10)
        return back + (1.0 - back) * (0.5 * (1.0 + cos_off))

    def _ground(self, grazing: np.ndarray, f: np.ndarray) -> np.ndarray:
        link = self.link
        wavelength = C / f
        eps = link.ground_permittivity - 1j * 60.0 * wavelength * link.ground_conductivity_s_per_m
        sin, cos2 = np.sin(grazing), np.cos(grazing) ** 2
        root = np.sqrt(eps - cos2)
        horizontal = (sin - root) / (sin + root)
        vertical = (eps * sin - root) / (eps * sin + root)
        tilt = math.radians(link.tag_tilt_deg)
        seen = (math.cos(tilt) * horizontal + 1j * math.sin(tilt) * vertical) / (math.cos(tilt) + 1j * math.sin(tilt))
        g2 = 2.0 * (2 * math.pi / wavelength * link.ground_roughness_m * sin) ** 2
        return seen * np.exp(-g2) * np.i0(g2)

    def channel(self, time_s: np.ndarray) -> np.ndarray:
        hop = np.floor(time_s / self.link.dwell_s).astype(int) % CHANNELS_HZ.size
        return self.hop_order[hop]

    def read(
        self, epc: str, time_s: np.ndarray, tag_xyz: np.ndarray, tag_facing: np.ndarray
    ) -> list[tuple[float, int, str, float, float, float]]:
        """The reads a tag gives at candidate times ``time_s`` (at the reader's attempt rate) with
        its positions ``tag_xyz`` (n x 3) and the unit vectors it faces: rows of READS.csv."""
        link, rng = self.link, self.rng
        antenna = np.asarray(self.geometry.antenna_xyz, dtype=float)
        k = self.channel(time_s)
        f = CHANNELS_HZ[k]
        image = tag_xyz * np.array([1.0, 1.0, -1.0])
        direct_vec, reflected_vec = tag_xyz - antenna, image - antenna
        d1 = np.linalg.norm(direct_vec, axis=1)
        d2 = np.linalg.norm(reflected_vec, axis=1)
        u1, u2 = _unit(direct_vec), _unit(reflected_vec)
        # the reflected ray arrives at the tag from the ground point, i.e. from below: mirror its z
        arrive2 = -u2 * np.array([1.0, 1.0, -1.0])
        horizontal = np.hypot(reflected_vec[:, 0], reflected_vec[:, 1])
        grazing = np.arctan2(antenna[2] + tag_xyz[:, 2], np.maximum(horizontal, 1e-3))
        amp1 = np.sqrt(self._antenna_gain(u1) * self._tag_gain(-u1, tag_facing)) / d1
        amp2 = np.sqrt(self._antenna_gain(u2) * self._tag_gain(arrive2, tag_facing)) / d2
        wavenumber = 2 * math.pi * f / C
        one_way = amp1 * np.exp(-1j * wavenumber * d1) + self._ground(grazing, f) * amp2 * np.exp(-1j * wavenumber * d2)
        round_trip = one_way**2
        offset, resonance = self._tag(epc)
        tag_phase = -np.arctan(link.tag_q * (f / resonance - resonance / f))
        rssi = link.rssi_at_1m_dbm + 10 * np.log10(np.maximum(np.abs(round_trip) ** 2, 1e-30))
        margin = rssi - link.sensitivity_dbm
        heard = rng.random(time_s.size) < 1.0 / (1.0 + np.exp(-(margin - 3.0) / 1.5))
        settled = (time_s % link.dwell_s) >= HOP_SETTLE_S
        keep = heard & settled
        noise = np.clip(link.phase_noise_at_minus60_rad * 10 ** ((-60.0 - rssi) / 20), 0.05, 1.5)
        phase = (
            np.angle(round_trip)
            + 2 * tag_phase
            + offset
            + link.offset_slope_rad_per_hz * f
            + self.channel_offsets[k]
            + math.pi * rng.integers(0, 2, time_s.size)
            + rng.normal(0.0, 1.0, time_s.size) * noise
        ) % (2 * math.pi)
        phase = np.floor(phase / (2 * math.pi) * 4096) * (2 * math.pi / 4096)
        rssi_reported = np.round(rssi * 2) / 2
        return [
            (float(t), 1, epc, float(fr), float(p), float(r))
            for t, fr, p, r, ok in zip(time_s, f, phase, rssi_reported, keep)
            if ok
        ]

    def attempts(self, start_s: float, duration_s: float) -> np.ndarray:
        """Times the reader singulates the tag: Poisson at the attempt rate."""
        count = self.rng.poisson(self.link.read_rate_hz * duration_s)
        return np.sort(start_s + self.rng.uniform(0.0, duration_s, count))


def boresight_point(geometry: FieldGeometry, distance_m: float) -> np.ndarray:
    """Where a static tag at the site's tag height sits on the boresight's vertical plane at
    slant ``distance_m`` from the antenna (a calibration or static placement)."""
    ax, ay, az = geometry.antenna_xyz
    dz = geometry.tag_height_m - az
    horizontal = math.sqrt(max(distance_m**2 - dz**2, 0.0))
    yaw = math.radians(geometry.boresight_yaw_deg)
    return np.array([ax + horizontal * math.cos(yaw), ay + horizontal * math.sin(yaw), geometry.tag_height_m])


def static_reads(reader: FieldReader, epc: str, distance_m: float, start_s: float, duration_s: float) -> list:
    times = reader.attempts(start_s, duration_s)
    where = boresight_point(reader.geometry, distance_m)
    antenna = np.asarray(reader.geometry.antenna_xyz)
    facing = _unit(antenna - where)  # placed facing the antenna, as one calibrates
    return reader.read(epc, times, np.tile(where, (times.size, 1)), np.tile(facing, (times.size, 1)))


@dataclass(frozen=True)
class Pass:
    """A vehicle's pass along the lane at ``lateral_m``: x(t) from ``start_x_m`` at a speed that
    wanders ``speed_wander`` (a fraction) around ``speed_mps`` with a period of ``wander_period_s``."""

    speed_mps: float
    lateral_m: float
    start_x_m: float
    speed_wander: float = 0.05
    wander_period_s: float = 4.0

    def speed(self, t: np.ndarray) -> np.ndarray:
        return self.speed_mps * (1.0 + self.speed_wander * np.sin(2 * math.pi * t / self.wander_period_s))

    def x(self, t: np.ndarray) -> np.ndarray:
        w = 2 * math.pi / self.wander_period_s
        return self.start_x_m + self.speed_mps * (t + self.speed_wander * (1.0 - np.cos(w * t)) / w)


def pass_reads(reader: FieldReader, epc: str, drive: Pass, start_s: float, end_x_m: float) -> tuple[list, float]:
    """Reads of a windscreen tag (facing +x, the way the vehicle drives) over the pass until it
    reaches ``end_x_m``; returns them and the pass's duration."""
    duration = 0.0
    while drive.x(np.array([duration]))[0] < end_x_m:
        duration += 0.05
    times = reader.attempts(start_s, duration)
    local = times - start_s
    xyz = np.column_stack(
        [drive.x(local), np.full(times.size, drive.lateral_m), np.full(times.size, reader.geometry.tag_height_m)]
    )
    facing = np.tile(np.array([1.0, 0.0, 0.0]), (times.size, 1))
    return reader.read(epc, times, xyz, facing), duration


def velocity_rows(
    epc: str, drive: Pass, start_s: float, duration_s: float, rng: np.random.Generator, rate_hz: float = 20.0
) -> list[tuple[float, str, float]]:
    """The vehicle's own speed reports (speedometer: a 1 % scale error per pass, 0.1 m/s noise)."""
    scale = 1.0 + rng.normal(0.0, 0.01)
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    speed = drive.speed(t) * scale + rng.normal(0.0, 0.1, t.size)
    return [(float(start_s + ti), epc, float(max(v, 0.0))) for ti, v in zip(t, speed)]


def write_reads(path: str | Path, rows: list, still_doppler: tuple[np.random.Generator, float] | None = None) -> None:
    """READS.csv of these reads; with ``still_doppler`` (rng, noise in Hz) also the optional
    doppler_hz column a reader reports, as it reads a tag that does not move: noise alone."""
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        header = ["time_s", "antenna", "epc", "frequency_hz", "phase_rad", "rssi_dbm"]
        writer.writerow(header + (["doppler_hz"] if still_doppler else []))
        for t, antenna, epc, frequency, phase, rssi in sorted(rows):
            row = [f"{t:.6f}", antenna, epc, f"{frequency:.0f}", f"{phase:.5f}", f"{rssi:.1f}"]
            if still_doppler:
                rng, noise_hz = still_doppler
                row.append(f"{rng.normal(0.0, noise_hz):.3f}")
            writer.writerow(row)


def write_velocity(path: str | Path, rows: list) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["time_s", "epc", "speed_mps"])
        for t, epc, speed in rows:
            writer.writerow([f"{t:.6f}", epc, f"{speed:.4f}"])
