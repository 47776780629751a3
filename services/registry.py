"""The one registry of rfidnav services: name, entry module, what each consumes and produces,
which hosts run it, its typed profile options and how to build its core.

The CLI (``rfidnav run``), the launcher's start order, replay and the topic checks all derive
from ``SERVICES``; a profile naming an unknown service or option is refused by ``load_profile``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from rfidnav.schemas.topics import TOPICS_BY_NAME
from rfidnav.services.common import config
from rfidnav.services.common.config import LoadedProfile
from rfidnav.services.common.core import CoreBase
from rfidnav.services.common.fleet_keys import FleetKeys, find_fleet_keys, simulator_keys


class _Options(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class BumperReaderOptions(_Options):
    host: str = "127.0.0.1"
    port: int = Field(5084, ge=1, le=65535)
    tx_power_dbm: float | None = None


class ReaderGatewayOptions(_Options):
    link: Literal["llrp", "zenoh"] = Field(
        "llrp",
        description='"llrp": TCP to real or emulated readers; "zenoh": the simulator\'s air interface on the bus',
    )
    bumper_reader: BumperReaderOptions = BumperReaderOptions()


class VelocityInjectionOptions(_Options):
    tag_memory: bool = Field(True, description="write the velocity block into the tag's EM4325 user memory")
    v2x: bool = Field(True, description="also publish the velocity over V2X")


class StateBounds(_Options):
    max_tags: int = Field(5000, ge=1, description="live tags (per antenna) at most; more are rejected, counted")
    tag_idle_s: float = Field(60.0, gt=0, description="a tag silent this long is forgotten")


class RangingOptions(StateBounds):
    method: Literal["multifreq", "thesis"] = "multifreq"
    tags: Literal["fleet", "any"] = Field(
        "fleet",
        description='"fleet": range only the enrolled vehicles\' tags (when a fleet is listed); "any": every tag',
    )
    calibration: str | None = Field(
        None, description="calibration JSON from `rfidnav calibrate`, relative to the profile"
    )


class FusionOptions(StateBounds):
    handover_radius_m: float = Field(
        3000.0, ge=0, description="RSUs on the same road this close hand tracks over (one service set per RSU)"
    )
    coast_publish_interval_s: float = Field(
        0.5, gt=0, le=10, description="a track coasting on speed alone (no range for 0.5 s) is published this often"
    )


class LanePositioningOptions(_Options):
    combine_rsu_tracks: bool = False
    # "bayes": the study's posterior scheduler; "paper": the supplement's rule (see the README)
    scheduler: Literal["bayes", "paper"] = "bayes"
    # how old a speed report's speed is when it arrives (the speed source's filtering and the bus);
    # the speed is carried forward by this, and half the reports' spacing, at its measured trend
    speed_latency_s: float = Field(0.05, ge=0.0, le=1.0)


class SimOptions(_Options):
    speed: float = Field(1.0, ge=0, description="simulated seconds per wall-clock second (0: unpaced)")


class RecorderOptions(_Options):
    max_file_mb: float = Field(1024.0, gt=0, description="start a new file beyond this size")
    max_file_age_s: float = Field(3600.0, gt=0, description="... or this age")
    min_free_mb: float = Field(512.0, ge=0, description="end the recording cleanly when the disk has less free")
    topics: list[str] | None = Field(
        None,
        description="record only these topics of the table (a back office: tracks and health, not every "
        "RSU's reads across the network); default: every logged topic",
    )

    @model_validator(mode="after")
    def _known_topics(self) -> RecorderOptions:
        unknown = [t for t in self.topics or () if t not in TOPICS_BY_NAME or not TOPICS_BY_NAME[t].logged]
        if unknown:
            raise ValueError(f"no logged topic {', '.join(unknown)}")
        return self


class CanOdometryOptions(_Options):
    interface: str = Field("socketcan", description="python-can interface (socketcan, pcan, kvaser, virtual, ...)")
    channel: str = "can0"
    dbc: str = Field("", description="the vehicle's DBC file, relative to the profile")
    message: str = Field("", description="the frame carrying the speed, by its DBC name")
    signal: str = Field("", description="the speed signal in that frame")
    scale: float | None = Field(None, gt=0, description="m/s per signal unit; default: from the DBC unit")
    sigma_mps: float = Field(0.05, gt=0)


class GnssOdometryOptions(_Options):
    gpsd_host: str = "127.0.0.1"
    gpsd_port: int = Field(2947, ge=1, le=65535)
    nmea_file: str | None = Field(None, description="replay a recorded NMEA file instead of gpsd")
    replay_period_s: float = Field(0.1, gt=0, description="pause before each RMC sentence of a replay")
    sigma_mps: float = Field(0.1, gt=0)


class VehicleIoOptions(_Options):
    odometry: Literal["none", "can", "gnss"] = Field("none", description="where the vehicle's speed comes from")
    can: CanOdometryOptions = CanOdometryOptions()
    gnss: GnssOdometryOptions = GnssOdometryOptions()
    tag_writer: Literal["none", "em4325", "model"] = Field(
        "none", description='"em4325": the tag over Linux spidev; "model": a byte-level model of the chip'
    )
    spi_bus: int = Field(0, ge=0)
    spi_device: int = Field(0, ge=0)
    spi_hz: int = Field(1_000_000, ge=10_000, le=10_000_000)
    user_word0: int = Field(0x2C, ge=0, le=255, description="physical address of user memory word 0")
    user_words: int = Field(64, ge=8, le=212)
    secure_tag: bool = Field(True, description="lock user memory against RF writes at start (random password)")

    @model_validator(mode="after")
    def _complete(self) -> VehicleIoOptions:
        if self.odometry == "can" and not (self.can.dbc and self.can.message and self.can.signal):
            raise ValueError("odometry = 'can' needs can.dbc, can.message and can.signal")
        return self


class NoOptions(_Options):
    pass


_O = TypeVar("_O", bound=_Options)


@dataclass(frozen=True)
class ServiceEntry:
    name: str
    module: str  # the entry module; its main(argv) runs the service
    inputs: tuple[str, ...]  # topic-table names the core consumes
    outputs: tuple[str, ...]  # topic-table names the core produces (what replay compares)
    roles: tuple[str, ...]
    description: str
    options: type[_Options]
    build_core: Callable[[LoadedProfile, str | None], CoreBase] | None  # None: a custom shell
    # inputs taken from the neighbouring RSUs (and only by a process that serves one RSU): a
    # neighbour's tracks, to hand a vehicle over; every other RSU-keyed input is its own RSU's
    neighbour_inputs: tuple[str, ...] = ()
    # inputs a process that serves one RSU takes on demand, per vehicle, for the vehicles its core
    # says it wants (``CoreBase.wanted``): a vehicle's V2X speed only while it is near this RSU,
    # not every vehicle's of the site at 10 Hz in every RSU's processes
    on_demand_inputs: tuple[str, ...] = ()

    @property
    def replayable(self) -> bool:
        """Replay needs a core and every input of it in the recording."""
        return self.build_core is not None and all(TOPICS_BY_NAME[t].logged for t in self.inputs)


def _gateway(profile: LoadedProfile, vehicle: str | None) -> CoreBase:
    from rfidnav.schemas.rf_bands import FCC_HOP_TABLE_HZ
    from rfidnav.schemas.site import bumper_reader_id
    from rfidnav.services.reader_gateway.core import ReaderBinding, ReaderGatewayCore

    readers: dict[str, ReaderBinding] = {}
    site = profile.site
    rsu_ids = [profile.profile.rsu_id] if profile.profile.rsu_id else [r.rsu_id for r in site.rsus]
    if "rsu" in host_roles(profile):
        for rsu in site.rsus:
            if rsu.rsu_id in rsu_ids:
                readers[rsu.reader_id] = ReaderBinding(
                    rsu.reader_id, "rsu", rsu.rsu_id, FCC_HOP_TABLE_HZ, frozenset(a.antenna_id for a in rsu.antennas)
                )
    if "vehicle" in host_roles(profile):
        for vehicle_id in _vehicles(profile, vehicle):
            reader = bumper_reader_id(vehicle_id)
            readers[reader] = ReaderBinding(reader, "vehicle", vehicle_id, FCC_HOP_TABLE_HZ, frozenset({1}))
    return ReaderGatewayCore(readers=readers, attempt_duration_s=site.bumper_reader.attempt_time_s)


def serves_bumper_readers(profile: LoadedProfile) -> bool:
    """Whether a gateway of this profile serves the vehicles' bumper readers: always, except with
    one service set per RSU and no lane positioning (the corridor study: no bumper gateway runs,
    so the simulator emulates no bumper readers either)."""
    return not profile.profile.rsu_service_sets or "lane_positioning" in profile.profile.services


def host_roles(profile: LoadedProfile) -> set[str]:
    if profile.role is not None:
        return {profile.role}
    name = profile.profile.profile
    return {"rsu", "vehicle"} if name == "sim" or profile.scenario_path else {name}


def _vehicles(profile: LoadedProfile, vehicle: str | None) -> list[str]:
    if vehicle:
        return [vehicle]
    if profile.profile.vehicle_id:
        return [profile.profile.vehicle_id]
    return sorted(profile.fleet())


_LIVE = {"live": True}


def fleet_keys(profile: LoadedProfile) -> FleetKeys | None:
    """The host's velocity keys: RFIDNAV_FLEET_KEYS, else the profile's ``fleet_keys``.

    Where none are provisioned: a simulation (a profile with a scenario) gets keys derived from
    its vehicle ids, simulator-only and deterministic, so its runs and their replays reproduce;
    a live host gets an empty set (every velocity refused, never accepted unchecked); a replay of
    a real host gets None (the recording does not hold the keys: MACs go unchecked, and what was
    accepted live is accepted again).
    """
    setting = profile.resolve(profile.profile.fleet_keys) if profile.profile.fleet_keys else None
    keys = find_fleet_keys(setting)
    if keys is not None:
        return keys
    if profile.scenario_path is not None:
        return simulator_keys(sorted(profile.fleet()))
    return FleetKeys() if _LIVE["live"] else None


def _velocity(profile: LoadedProfile, vehicle: str | None) -> CoreBase:
    from rfidnav.services.velocity_injection.core import RsuVelocityCore, VehicleVelocityCore, VelocityInjectionCore

    options = service_options(profile, "velocity_injection", VelocityInjectionOptions)
    fleet = profile.fleet()
    keys = fleet_keys(profile)
    roles = host_roles(profile)
    vehicle_core = rsu_core = None
    if "vehicle" in roles:
        mine = {v: fleet[v] for v in _vehicles(profile, vehicle) if v in fleet}
        vehicle_core = VehicleVelocityCore(
            vehicle_epcs=mine, tag_memory=options.tag_memory, v2x=options.v2x, keys=keys or FleetKeys()
        )
    if "rsu" in roles:
        rsu_core = RsuVelocityCore(fleet={epc: v for v, epc in fleet.items()}, keys=keys)
    return VelocityInjectionCore(vehicle=vehicle_core, rsu=rsu_core)


def _ranging(profile: LoadedProfile, vehicle: str | None) -> CoreBase:
    from rfidnav.services.ranging.calibration import load_calibration
    from rfidnav.services.ranging.core import RangingCore
    from rfidnav.services.ranging.tracker_kernels import warm_up

    options = service_options(profile, "ranging", RangingOptions)
    warm_up()  # load (or on a fresh install compile) the tracker kernels now, not at the first read
    return RangingCore(
        site=profile.site,
        method=options.method,
        calibration=load_calibration(profile.resolve(options.calibration) if options.calibration else None),
        max_tags=options.max_tags,
        tag_idle_s=options.tag_idle_s,
        velocity_keys=fleet_keys(profile),
        enrolled=frozenset(profile.fleet().values()) if options.tags == "fleet" and profile.fleet() else None,
        fleet_vehicles={epc: vehicle for vehicle, epc in profile.fleet().items()},
    )


def _fusion(profile: LoadedProfile, vehicle: str | None) -> CoreBase:
    from rfidnav.services.fusion.core import FusionCore, FusionParams

    options = service_options(profile, "fusion", FusionOptions)
    return FusionCore(
        site=profile.site,
        params=FusionParams(coast_publish_interval_s=options.coast_publish_interval_s),
        max_tracks=options.max_tags,
        track_idle_s=options.tag_idle_s,
        velocity_keys=fleet_keys(profile),
        publisher_rsu=profile.profile.rsu_id,
        fleet_vehicles={epc: vehicle for vehicle, epc in profile.fleet().items()},
    )


def _lane(profile: LoadedProfile, vehicle: str | None) -> CoreBase:
    from rfidnav.services.lane_positioning.core import LanePositioningCore

    options = service_options(profile, "lane_positioning", LanePositioningOptions)
    return LanePositioningCore(
        site=profile.site,
        vehicles=set(_vehicles(profile, vehicle)),
        combine_rsu_tracks=options.combine_rsu_tracks,
        scheduler=options.scheduler,
        speed_latency_s=options.speed_latency_s,
    )


# Declared in start order: the recorder first so it misses nothing, the simulator last so
# everything listens.
SERVICES: dict[str, ServiceEntry] = {
    e.name: e
    for e in (
        ServiceEntry(
            "recorder",
            "rfidnav.services.recorder.main",
            (),
            (),
            ("rsu", "vehicle", "sim"),
            "writes every logged topic to MCAP",
            RecorderOptions,
            None,
        ),
        ServiceEntry(
            "reader_gateway",
            "rfidnav.services.reader_gateway.main",
            ("sim_reader_raw", "read_command"),
            ("rsu_tag_read", "bumper_tag_read", "read_attempt"),
            ("rsu", "vehicle"),
            "reader link (LLRP, or the sim air interface) -> tag reads in physical units",
            ReaderGatewayOptions,
            _gateway,
        ),
        ServiceEntry(
            "vehicle_io",
            "rfidnav.services.vehicle_io.main",
            ("tag_memory_write",),
            ("odometry",),
            ("vehicle",),
            "vehicle hardware: speed from CAN or GNSS -> odometry; velocity records -> the EM4325 over SPI",
            VehicleIoOptions,
            None,
        ),
        ServiceEntry(
            "velocity_injection",
            "rfidnav.services.velocity_injection.main",
            ("odometry", "rsu_tag_read"),
            ("velocity", "rsu_velocity", "tag_memory_write"),
            ("rsu", "vehicle"),
            "vehicle speed -> EM4325 user memory / V2X; decoded again at the RSU",
            VelocityInjectionOptions,
            _velocity,
        ),
        ServiceEntry(
            "ranging",
            "rfidnav.services.ranging.main",
            ("rsu_tag_read", "velocity", "rsu_velocity"),
            ("range",),
            ("rsu",),
            "RF phase -> antenna-to-tag range (multi-frequency phase tracker; the thesis method selectable)",
            RangingOptions,
            _ranging,
            on_demand_inputs=("velocity",),
        ),
        ServiceEntry(
            "fusion",
            "rfidnav.services.fusion.main",
            ("range", "velocity", "rsu_velocity", "lane_position", "sim_status", "track"),
            ("track", "location_fix", "scene", "frame_transform"),
            ("rsu",),
            "Kalman-filter tracks per vehicle in road coordinates",
            FusionOptions,
            _fusion,
            neighbour_inputs=("track",),
            on_demand_inputs=("velocity",),
        ),
        ServiceEntry(
            "lane_positioning",
            "rfidnav.services.lane_positioning.main",
            ("bumper_tag_read", "odometry", "track", "read_attempt"),
            ("lane_position", "read_command"),
            ("vehicle",),
            "RFID-ANS lane-level position on the vehicle",
            LanePositioningOptions,
            _lane,
        ),
        ServiceEntry(
            "sim",
            "rfidnav.sim.main",
            ("tag_memory_write", "read_command"),
            ("odometry", "truth", "sim_status", "sim_reader_raw"),
            ("sim",),
            "simulated world: vehicles, tags, readers' air interface, ground truth",
            SimOptions,
            None,
        ),
    )
}

START_ORDER = tuple(SERVICES)


def build_core(name: str, profile: LoadedProfile, vehicle: str | None = None, *, live: bool = True) -> CoreBase:
    """The pure core of a message-driven service, configured from the profile (``live`` False:
    for a replay, see ``fleet_keys``)."""
    build = SERVICES[name].build_core
    if build is None:
        raise ValueError(f"{name} runs a shell of its own and has no core to build")
    _LIVE["live"] = live
    try:
        return build(profile, vehicle)
    finally:
        _LIVE["live"] = True


class ProfileError(ValueError):
    """A profile that names an unknown service or option, or an option of the wrong type."""


def check_profile(profile: LoadedProfile) -> LoadedProfile:
    """Every service the profile runs and every option section it sets must be known to the
    registry, and every option valid for its service; a typo is an error, not silently ignored."""
    where = str(profile.path)
    unknown = [name for name in profile.profile.services if name not in SERVICES]
    if unknown:
        raise ProfileError(f"{where}: unknown service(s) {', '.join(unknown)}; known: {', '.join(SERVICES)}")
    for name, section in profile.profile.options.items():
        if name not in SERVICES:
            raise ProfileError(f"{where}: [options.{name}] names no service; known: {', '.join(SERVICES)}")
        try:
            SERVICES[name].options.model_validate(section)
        except ValidationError as exc:
            first = exc.errors()[0]
            loc = ".".join(str(part) for part in first["loc"])
            raise ProfileError(f"{where}: [options.{name}] {loc}: {first['msg']}") from None
    return profile


def load_profile(
    name_or_path: str, site_override: str | None = None, scenario_override: str | None = None
) -> LoadedProfile:
    """A host profile, checked against the registry (see ``check_profile``)."""
    return check_profile(config.load_profile(name_or_path, site_override, scenario_override))


def neighbour_rsus(profile: LoadedProfile, radius_m: float) -> list[str]:
    """This host's RSU's neighbours: on its road, the nearest RSU on either side along it (and any
    at the same place), within ``radius_m``. A vehicle reaches an RSU from one of them; the RSUs
    further on would only add their tracks' traffic."""
    site, own = profile.site, profile.profile.rsu_id
    if own is None:
        return []
    mine = site.rsu(own)
    centre = sum(a.s_m for a in mine.antennas) / len(mine.antennas)
    offsets = {
        other.rsu_id: sum(a.s_m for a in other.antennas) / len(other.antennas) - centre
        for other in site.rsus
        if other.rsu_id != own and other.road_id == mine.road_id
    }
    near = {rsu: d for rsu, d in offsets.items() if abs(d) <= radius_m}
    behind = max((d for d in near.values() if d < 0), default=None)
    ahead = min((d for d in near.values() if d > 0), default=None)
    return [rsu for rsu, d in near.items() if d in (behind, ahead) or d == 0]


def input_selectors(name: str, profile: LoadedProfile) -> dict[str, tuple[str, ...]]:
    """The key expressions a service subscribes to, per input topic. A process that serves one RSU
    (an RSU host, or one RSU's service set) takes its own RSU's reads, ranges and decoded speeds
    only, and its neighbours' tracks; a whole host's takes every RSU's and no tracks."""
    entry, site = SERVICES[name], profile.site.site_id
    own = profile.profile.rsu_id if "rsu" in host_roles(profile) else None
    selectors: dict[str, tuple[str, ...]] = {}
    for input_name in entry.inputs:
        table = TOPICS_BY_NAME[input_name]
        if own is not None and input_name in entry.on_demand_inputs:
            selectors[input_name] = ()  # (subscribed per vehicle by the shell: ``on_demand``)
        elif input_name in entry.neighbour_inputs:
            if own is not None:
                options = entry.options.model_validate(profile.options(name))
                radius = float(getattr(options, "handover_radius_m", 3000.0))
                selectors[input_name] = tuple(
                    table.selector(site=site, rsu=rsu) for rsu in neighbour_rsus(profile, radius)
                )
            else:
                selectors[input_name] = ()
        elif "reader" in table.fields and (profile.role or profile.profile.rsu_id or profile.profile.vehicle_id):
            # (the simulator's air interface) only the readers this process serves
            selectors[input_name] = tuple(table.selector(site=site, reader=r) for r in reader_endpoints(profile))
        elif own is not None and "rsu" in table.fields:
            selectors[input_name] = (table.selector(site=site, rsu=own),)
        else:
            selectors[input_name] = (table.selector(site=site),)
    return selectors


def on_demand(name: str, profile: LoadedProfile) -> tuple[str, ...]:
    """The inputs this process takes per vehicle, on demand (only a process that serves one RSU)."""
    own = profile.profile.rsu_id if "rsu" in host_roles(profile) else None
    return SERVICES[name].on_demand_inputs if own is not None else ()


def service_options(profile: LoadedProfile, name: str, kind: type[_O]) -> _O:
    """The typed options of one service (its defaults where the profile sets none)."""
    options = SERVICES[name].options.model_validate(profile.options(name))
    assert isinstance(options, kind)
    return options


def reader_link(profile: LoadedProfile) -> str:
    """How the gateway reaches its readers: "llrp" (TCP, real or emulated) or "zenoh" (the
    simulator's air interface published on the bus; no LLRP)."""
    return service_options(profile, "reader_gateway", ReaderGatewayOptions).link


def reader_settings(
    profile: LoadedProfile, vehicle: str | None = None
) -> dict[str, tuple[tuple[int, ...], int, float | None]]:
    """reader id -> (antenna ids to inventory, reports per RO_ACCESS_REPORT, transmit power dBm)."""
    from rfidnav.schemas.site import bumper_reader_id

    settings: dict[str, tuple[tuple[int, ...], int, float | None]] = {}
    for rsu in profile.site.rsus:
        settings[rsu.reader_id] = (
            tuple(a.antenna_id for a in rsu.antennas),
            rsu.reader.report_every_n,
            rsu.reader.tx_power_dbm,
        )
    bumper = service_options(profile, "reader_gateway", ReaderGatewayOptions).bumper_reader
    for vehicle_id in _vehicles(profile, vehicle):
        # one bumper antenna, and each read matters at once
        settings[bumper_reader_id(vehicle_id)] = ((1,), 1, bumper.tx_power_dbm)
    return settings


def reader_endpoints(
    profile: LoadedProfile, port_base: int | None = None, vehicle: str | None = None
) -> dict[str, tuple[str, int, int]]:
    """reader id -> (host, port, user-memory words) for every reader this host's gateway serves.

    With ``port_base`` (the sim profile) every reader, in reader-id order, listens on
    127.0.0.1:port_base+i, so the simulator's emulators and the gateway agree without config.
    """
    from rfidnav.schemas.site import bumper_reader_id

    readers: dict[str, tuple[str, int, int]] = {}
    roles = host_roles(profile)
    if "rsu" in roles:
        for rsu in profile.site.rsus:
            if not profile.profile.rsu_id or rsu.rsu_id == profile.profile.rsu_id:
                readers[rsu.reader_id] = (rsu.reader.host, rsu.reader.port, rsu.reader.user_memory_words)
    if "vehicle" in roles and serves_bumper_readers(profile):
        bumper = service_options(profile, "reader_gateway", ReaderGatewayOptions).bumper_reader
        for vehicle_id in _vehicles(profile, vehicle):
            readers[bumper_reader_id(vehicle_id)] = (bumper.host, bumper.port, 0)
    if port_base is not None:
        # numbered over every reader of the simulation, whichever of them this process serves
        # (one gateway per RSU service set, say), so each finds its own emulator's port
        everyone = replace(profile, role=None, profile=profile.profile.model_copy(update={"rsu_id": None}))
        index = {rid: i for i, rid in enumerate(sorted(reader_endpoints(everyone)))}
        readers = {rid: ("127.0.0.1", port_base + index[rid], words) for rid, (_, _, words) in readers.items()}
    return readers
