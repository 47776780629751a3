"""Scenario builders for the ranging benchmark and tests, on top of the real World.

Static (thesis layout): antenna and tag at the same height on one line, the tag stopped at a
known distance, optionally with the antenna turned off-axis. Moving: a pass through the read
zone at a given speed with a random acceleration profile. Both run the real simulator, reader
gateway and velocity-injection cores, so the reads and the velocity reports are exactly what the
services would see.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rfidnav.schemas.messages import SimReaderReport, TagMemoryWrite, TagRead, VehicleTruth, VelocityReport
from rfidnav.schemas.rf_bands import FCC_HOP_TABLE_HZ
from rfidnav.schemas.scenario import OdometryParams, RfParams, Scenario, SimVehicle
from rfidnav.schemas.site import Site, bumper_reader_id
from rfidnav.services.common.core import Output
from rfidnav.services.common.fleet_keys import simulator_keys
from rfidnav.services.pipeline import Pipeline
from rfidnav.services.reader_gateway.core import ReaderBinding, ReaderGatewayCore
from rfidnav.services.velocity_injection.core import RsuVelocityCore, VehicleVelocityCore, VelocityInjectionCore
from rfidnav.sim.world import World

EPC = "300833b2ddd90140000000aa"
REALISTIC_RF = RfParams(channel_jitter_rad=0.05, offset_slope_rad_per_hz=2e-9, two_ray_reflection=-0.3)


@dataclass
class Recording:
    reads: list[TagRead]
    velocities: list[VelocityReport]
    truth: list[VehicleTruth]
    site: Site
    read_rsus: list[str] = field(default_factory=list)  # the RSU of each read (a site may have several)

    def true_range(self, times: np.ndarray, key: str = "rsu1/1") -> np.ndarray:
        t = np.array([x.time_s for x in self.truth])
        r = np.array([x.ranges_m[key] for x in self.truth])
        return np.interp(times, t, r)


# How the RSU antenna looks at the road: along it at oncoming traffic (the thesis's and the demo's
# layout: only the approach is read), along it at departing traffic, across it at the lane
# (boresight perpendicular: approach and departure both in the beam), or down from a gantry over
# the lane at oncoming traffic (the tag passes beneath it; the sign-gantry layout of PDOA tolling).
MOUNTINGS = ("facing_oncoming", "facing_departing", "across", "gantry")
GANTRY_HEIGHT_M = 6.0
GANTRY_DOWN_TILT_DEG = 45.0


def bench_site(
    base: Site, yaw_offset_deg: float = 0.0, in_lane: bool = True, mounting: str = "facing_oncoming"
) -> Site:
    """The demo road with one RSU antenna; ``in_lane`` puts it on the lane line (thesis layout)."""
    road = base.roads[0]
    lane = road.lane(0)
    original = base.rsus[0].antennas[0]
    gantry = mounting == "gantry"
    lateral = lane.center_offset_m if in_lane or gantry else original.lateral_m
    yaw = {
        "facing_oncoming": 180.0 if lane.direction > 0 else 0.0,
        "facing_departing": 0.0 if lane.direction > 0 else 180.0,
        "across": 90.0 if lane.center_offset_m > lateral else -90.0,
        "gantry": 180.0 if lane.direction > 0 else 0.0,
    }[mounting]
    height = GANTRY_HEIGHT_M if gantry else base.vehicle_tag_height_m if in_lane else original.height_m
    antenna = original.model_copy(
        update={
            "lateral_m": lateral,
            "height_m": height,
            "yaw_deg": yaw + yaw_offset_deg,
            "down_tilt_deg": GANTRY_DOWN_TILT_DEG if gantry else None,
            "max_range_m": 55.0,
        }
    )
    rsu = base.rsus[0].model_copy(update={"antennas": [antenna]})
    return base.model_copy(update={"rsus": [rsu], "road_tags": []})


def _record(
    site: Site, vehicle: SimVehicle, duration_s: float, seed: int, rf: RfParams, inject_velocity: bool
) -> Recording:
    scenario = Scenario(
        name="bench",
        site="-",
        seed=seed,
        duration_s=duration_s,
        rf=rf,
        odometry=OdometryParams(),
        vehicles=[vehicle],
        road_tag_deployment_error=False,
    )
    world = World(site, scenario)
    gateway = ReaderGatewayCore(
        readers={
            rsu.reader_id: ReaderBinding(
                rsu.reader_id, "rsu", rsu.rsu_id, FCC_HOP_TABLE_HZ, frozenset(a.antenna_id for a in rsu.antennas)
            )
            for rsu in site.rsus
        }
    )
    keys = simulator_keys([vehicle.vehicle_id])
    velocity = VelocityInjectionCore(
        vehicle=VehicleVelocityCore(vehicle_epcs={vehicle.vehicle_id: vehicle.epc}, keys=keys),
        rsu=RsuVelocityCore(fleet={vehicle.epc: vehicle.vehicle_id}, keys=keys),
    )
    pipeline = Pipeline({"reader_gateway": gateway, "velocity_injection": velocity})
    reads, velocities, truth, read_rsus = [], [], [], []
    while not world.finished:
        for output in world.step():
            message = output.message
            if isinstance(message, SimReaderReport) and message.reader_id == bumper_reader_id(vehicle.vehicle_id):
                continue
            for item in pipeline.feed(output):
                if isinstance(item.message, TagMemoryWrite):
                    world.apply(item.message)
                elif item.topic == "rsu_tag_read" and isinstance(item.message, TagRead):
                    reads.append(item.message)
                    read_rsus.append(str(item.fields["rsu"]))
                elif isinstance(item.message, VelocityReport) and item.topic == "rsu_velocity":
                    if inject_velocity:
                        velocities.append(item.message)
                elif isinstance(item.message, VehicleTruth):
                    truth.append(item.message)
    return Recording(reads, velocities, truth, site, read_rsus)


def static_recording(
    base: Site,
    distance_m: float,
    seed: int,
    duration_s: float = 20.0,
    yaw_offset_deg: float = 0.0,
    rf: RfParams = REALISTIC_RF,
    site: Site | None = None,
    tag_height_m: float | None = None,
    tag_seen_from_behind: bool = False,
) -> Recording:
    """A tag stopped ``distance_m`` along the road before the antenna: in the thesis layout, or on
    a given one-antenna ``site`` (then the range is slant, whatever the antenna's offset)."""
    site = site or bench_site(base, yaw_offset_deg)
    antenna = site.rsus[0].antennas[0]
    vehicle = SimVehicle(
        vehicle_id="bench",
        epc=EPC,
        road_id=site.roads[0].road_id,
        lane=0,
        start_s_m=antenna.s_m - distance_m,
        speed_profile=[(0.0, 0.0)],
        tag_height_m=tag_height_m or site.vehicle_tag_height_m,
        tag_seen_from_behind=tag_seen_from_behind,
    )
    return _record(site, vehicle, duration_s, seed, rf, inject_velocity=True)


def moving_recording(
    base: Site,
    speed_mps: float,
    seed: int,
    max_accel_mps2: float = 2.0,
    inject_velocity: bool = True,
    rf: RfParams = REALISTIC_RF,
    zone_m: float = 45.0,
    mounting: str = "facing_oncoming",
    past_m: float = 10.0,
    site: Site | None = None,
    tag_height_m: float | None = None,
    max_duration_s: float = 40.0,
) -> Recording:
    """A pass from ``zone_m`` before the antenna to ``past_m`` beyond it (or ``max_duration_s``). With any mounting but
    facing oncoming traffic the tag is one that is also read from behind (the whole pass)."""
    site = site or bench_site(base, in_lane=False, mounting=mounting)
    antenna = site.rsus[0].antennas[0]
    rng = np.random.default_rng(seed + 1000)
    # Acceleration varies smoothly within +-max_accel (periods 2-6 s, so jerk stays below ~6 m/s^3,
    # as in real driving); the speed profile is sampled every 50 ms and kept positive.
    duration = (zone_m + past_m) / max(speed_mps, 0.5) + 1.0
    period = float(rng.uniform(2.0, 6.0))
    phase = float(rng.uniform(0, 2 * np.pi))
    times = np.arange(0.0, duration + 0.05, 0.05)
    accel = max_accel_mps2 * np.sin(2 * np.pi * times / period + phase)
    speeds = np.maximum(speed_mps + np.concatenate([[0.0], np.cumsum(accel[:-1] * 0.05)]), 0.3)
    knots = list(zip(times.tolist(), speeds.tolist()))
    vehicle = SimVehicle(
        vehicle_id="bench",
        epc=EPC,
        road_id=site.roads[0].road_id,
        lane=0,
        start_s_m=antenna.s_m - zone_m - 2.0,
        speed_profile=knots,
        tag_seen_from_behind=mounting != "facing_oncoming",
        tag_height_m=tag_height_m or site.vehicle_tag_height_m,
    )
    return _record(site, vehicle, min(duration, max_duration_s), seed, rf, inject_velocity)


def as_outputs(recording: Recording) -> list[Output]:
    """The recording as bus messages in time order, ready for a ranging core."""
    rsus = recording.read_rsus or ["rsu1"] * len(recording.reads)
    items = [
        (r.time_s, Output("rsu_tag_read", {"rsu": rsu, "antenna": str(r.antenna_id)}, r))
        for r, rsu in zip(recording.reads, rsus)
    ]
    items += [
        (v.time_s, Output("velocity", {"vehicle": v.vehicle_id, "source": v.source.value}, v))
        for v in recording.velocities
    ]
    items.sort(key=lambda x: x[0])
    return [o for _, o in items]


def write_csvs(recording: Recording, reads_path, velocity_path=None) -> None:
    """The recording in the offline tools' CSV formats."""
    import csv

    with open(reads_path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["time_s", "antenna", "epc", "frequency_hz", "phase_rad", "rssi_dbm", "doppler_hz"])
        for r in recording.reads:
            writer.writerow(
                [
                    f"{r.time_s:.6f}",
                    r.antenna_id,
                    r.epc,
                    f"{r.frequency_hz:.0f}",
                    f"{r.phase_rad:.6f}",
                    f"{r.peak_rssi_dbm:.2f}",
                    "" if r.doppler_hz is None else f"{r.doppler_hz:.4f}",
                ]
            )
    if velocity_path is not None:
        with open(velocity_path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["time_s", "epc", "speed_mps"])
            for v in recording.velocities:
                writer.writerow([f"{v.time_s:.6f}", v.epc, f"{v.speed_mps:.3f}"])
