"""The flat registry of rfidnav services: name, what it consumes, which hosts run it, its core."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from services.common.config import LoadedProfile
from services.common.core import CoreBase


@dataclass(frozen=True)
class ServiceEntry:
    name: str
    inputs: tuple[str, ...]  # topic-table names the core consumes
    roles: tuple[str, ...]
    description: str
    build_core: Callable[[LoadedProfile, str | None], CoreBase] | None  # None: a custom shell


def _gateway(profile: LoadedProfile, vehicle: str | None) -> CoreBase:
    from schemas.rf_bands import FCC_HOP_TABLE_HZ
    from schemas.site import bumper_reader_id
    from services.reader_gateway.core import ReaderBinding, ReaderGatewayCore

    readers: dict[str, ReaderBinding] = {}
    site = profile.site
    rsu_ids = [profile.profile.rsu_id] if profile.profile.rsu_id else [r.rsu_id for r in site.rsus]
    if "rsu" in _host_roles(profile):
        for rsu in site.rsus:
            if rsu.rsu_id in rsu_ids:
                readers[rsu.reader_id] = ReaderBinding(rsu.reader_id, "rsu", rsu.rsu_id, FCC_HOP_TABLE_HZ,
                                                       frozenset(a.antenna_id for a in rsu.antennas))
    if "vehicle" in _host_roles(profile):
        for vehicle_id in _vehicles(profile, vehicle):
            reader = bumper_reader_id(vehicle_id)
            readers[reader] = ReaderBinding(reader, "vehicle", vehicle_id, FCC_HOP_TABLE_HZ, frozenset({1}))
    return ReaderGatewayCore(readers=readers)


def _host_roles(profile: LoadedProfile) -> set[str]:
    name = profile.profile.profile
    return {"rsu", "vehicle"} if name == "sim" or profile.scenario_path else {name}


def _vehicles(profile: LoadedProfile, vehicle: str | None) -> list[str]:
    if vehicle:
        return [vehicle]
    if profile.profile.vehicle_id:
        return [profile.profile.vehicle_id]
    return sorted(profile.fleet())


def _velocity(profile: LoadedProfile, vehicle: str | None) -> CoreBase:
    from services.velocity_injection.core import RsuVelocityCore, VehicleVelocityCore, VelocityInjectionCore

    options = profile.options("velocity_injection")
    fleet = profile.fleet()
    roles = _host_roles(profile)
    vehicle_core = rsu_core = None
    if "vehicle" in roles:
        mine = {v: fleet[v] for v in _vehicles(profile, vehicle) if v in fleet}
        vehicle_core = VehicleVelocityCore(vehicle_epcs=mine, tag_memory=options.get("tag_memory", True),
                                           v2x=options.get("v2x", True))
    if "rsu" in roles:
        rsu_core = RsuVelocityCore(fleet={epc: v for v, epc in fleet.items()})
    return VelocityInjectionCore(vehicle=vehicle_core, rsu=rsu_core)


def _ranging(profile: LoadedProfile, vehicle: str | None) -> CoreBase:
    from services.ranging.calibration import load_calibration
    from services.ranging.core import RangingCore
    from services.ranging.tracker_kernels import warm_up

    options = profile.options("ranging")
    calibration = options.get("calibration")
    warm_up()  # load (or on a fresh install compile) the tracker kernels now, not at the first read
    return RangingCore(site=profile.site, method=options.get("method", "multifreq"),
                       calibration=load_calibration(profile.resolve(calibration) if calibration else None))


def _fusion(profile: LoadedProfile, vehicle: str | None) -> CoreBase:
    from services.fusion.core import FusionCore

    return FusionCore(site=profile.site)


def _lane(profile: LoadedProfile, vehicle: str | None) -> CoreBase:
    from services.lane_positioning.core import LanePositioningCore

    options = profile.options("lane_positioning")
    return LanePositioningCore(site=profile.site, vehicles=set(_vehicles(profile, vehicle)),
                               combine_rsu_tracks=bool(options.get("combine_rsu_tracks", False)))


SERVICES: dict[str, ServiceEntry] = {e.name: e for e in (
    ServiceEntry("sim", ("tag_memory_write", "read_command"), ("sim",),
                 "simulated world: vehicles, tags, readers' air interface, ground truth", None),
    ServiceEntry("reader_gateway", ("sim_reader_raw",), ("rsu", "vehicle"),
                 "reader link (sim air interface) -> tag reads in physical units", _gateway),
    ServiceEntry("velocity_injection", ("odometry", "rsu_tag_read"), ("rsu", "vehicle"),
                 "vehicle speed -> EM4325 user memory / V2X; decoded again at the RSU", _velocity),
    ServiceEntry("ranging", ("rsu_tag_read", "velocity"), ("rsu",),
                 "RF phase -> antenna-to-tag range (thesis phase-difference algorithm)", _ranging),
    ServiceEntry("fusion", ("range", "velocity", "lane_position"), ("rsu",),
                 "Kalman-filter tracks per vehicle in road coordinates", _fusion),
    ServiceEntry("lane_positioning", ("bumper_tag_read", "odometry", "track"), ("vehicle",),
                 "RFID-ANS lane-level position on the vehicle", _lane),
    ServiceEntry("recorder", (), ("rsu", "vehicle", "sim"),
                 "writes every logged topic to MCAP", None),
)}

# Start order: the recorder first so it misses nothing, the simulator last so everything listens.
START_ORDER = ("recorder", "reader_gateway", "velocity_injection", "ranging", "fusion", "lane_positioning", "sim")


def reader_link(profile: LoadedProfile) -> str:
    """How the gateway reaches its readers: "llrp" (TCP, real or emulated) or "zenoh" (the
    simulator's air interface published on the bus; no LLRP)."""
    return str(profile.options("reader_gateway").get("link", "llrp"))


def reader_settings(profile: LoadedProfile, vehicle: str | None = None
                    ) -> dict[str, tuple[tuple[int, ...], int, float | None]]:
    """reader id -> (antenna ids to inventory, reports per RO_ACCESS_REPORT, transmit power dBm)."""
    from schemas.site import bumper_reader_id

    settings: dict[str, tuple[tuple[int, ...], int, float | None]] = {}
    for rsu in profile.site.rsus:
        settings[rsu.reader_id] = (tuple(a.antenna_id for a in rsu.antennas), rsu.reader.report_every_n,
                                   rsu.reader.tx_power_dbm)
    bumper = profile.options("reader_gateway").get("bumper_reader", {})
    for vehicle_id in _vehicles(profile, vehicle):
        # one bumper antenna, and each read matters at once
        settings[bumper_reader_id(vehicle_id)] = ((1,), 1, bumper.get("tx_power_dbm"))
    return settings


def reader_endpoints(profile: LoadedProfile, port_base: int | None = None,
                     vehicle: str | None = None) -> dict[str, tuple[str, int, int]]:
    """reader id -> (host, port, user-memory words) for every reader this host's gateway serves.

    With ``port_base`` (the sim profile) every reader, in reader-id order, listens on
    127.0.0.1:port_base+i, so the simulator's emulators and the gateway agree without config.
    """
    from schemas.site import bumper_reader_id

    readers: dict[str, tuple[str, int, int]] = {}
    roles = _host_roles(profile)
    if "rsu" in roles:
        for rsu in profile.site.rsus:
            if not profile.profile.rsu_id or rsu.rsu_id == profile.profile.rsu_id:
                readers[rsu.reader_id] = (rsu.reader.host, rsu.reader.port, rsu.reader.user_memory_words)
    if "vehicle" in roles:
        bumper = profile.options("reader_gateway").get("bumper_reader", {})
        for vehicle_id in _vehicles(profile, vehicle):
            readers[bumper_reader_id(vehicle_id)] = (bumper.get("host", "127.0.0.1"), int(bumper.get("port", 5084)), 0)
    if port_base is not None:
        readers = {rid: ("127.0.0.1", port_base + i, words) for i, (rid, (_, _, words)) in enumerate(sorted(readers.items()))}
    return readers
