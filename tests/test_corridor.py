"""One service set per RSU: each process takes its own RSU's inputs, its neighbours' tracks and the
V2X speed of the vehicles near it only; a vehicle's track is handed from one RSU's fusion to the
next; the launcher runs a set per RSU and the simulator's readers line up with their gateways."""

from __future__ import annotations

import math

import pytest

from rfidnav.launcher import host_children
from rfidnav.schemas.messages import (
    FusedTrack,
    GeodeticPosition,
    RangeEstimate,
    RangeQuality,
    VelocityReport,
    VelocitySource,
)
from rfidnav.services.fusion.core import FusionCore, FusionParams
from rfidnav.services.ranging.core import WANTED_FOR_S, RangingCore
from rfidnav.services.registry import input_selectors, load_profile, neighbour_rsus, on_demand, reader_endpoints
from tests.factories import EPC, tag_read

OTHER = "300833b2ddd90140000000aa"
POSITION = GeodeticPosition(latitude_deg=30.6, longitude_deg=-96.3, altitude_m=100.0)


def _neighbour_track(s_m: float, t: float, coasting: bool = False, **update) -> FusedTrack:
    fields = dict(
        track_id="trk-1",
        epc=EPC,
        vehicle_id="veh9",
        time_s=t,
        road_id=101,
        lane=1,
        lane_probability=0.9,
        s_m=s_m,
        speed_mps=25.0,
        covariance=[[0.04, 0.0], [0.0, 0.01]],
        position=POSITION,
        coasting=coasting,
        updates=40,
    )
    fields.update(update)
    return FusedTrack(**fields)


def _estimate_at(site, rsu: str, t: float, s_m: float, sigma: float = 0.2) -> RangeEstimate:
    antenna = site.rsu(rsu).antennas[0]
    return RangeEstimate(
        rsu_id=rsu,
        antenna_id=antenna.antenna_id,
        epc=EPC,
        time_s=t,
        range_m=abs(s_m - antenna.s_m) + 5.0,
        sigma_m=sigma,
        method="test",
        reads_used=30,
        quality=[RangeQuality.OK],
        along_road_m=s_m - antenna.s_m,
        along_sigma_m=sigma,
    )


def _first_track(core: FusionCore, estimate: RangeEstimate) -> FusedTrack:
    return next(o.message for o in core.handle("range", {}, estimate) if o.topic == "track")


def test_the_next_rsu_starts_from_the_neighbours_track_not_from_scratch(site):
    """rsu1's track (lane 1 at 90 %, 0.2 m, veh9) reaches rsu2's fusion; rsu2's first range then
    continues it: the vehicle, its lane and a position sigma from the motion model over the gap,
    where a fresh start knows only its one range (over a metre)."""
    handed = FusionCore(site=site, publisher_rsu="rsu2")
    s_antenna = site.rsu("rsu2").antennas[0].s_m
    # 0.4 s before the range, the vehicle 10 m further back at 25 m/s
    assert handed.handle("track", {"rsu": "rsu1", "epc": EPC}, _neighbour_track(s_antenna - 40.0, 10.0)) == []
    track = _first_track(handed, _estimate_at(site, "rsu2", 10.4, s_antenna - 30.0, sigma=0.5))
    assert track.handed_over_from == "rsu1" and track.vehicle_id == "veh9" and track.lane == 1
    assert abs(track.s_m - (s_antenna - 30.0)) < 0.3
    fresh = _first_track(
        FusionCore(site=site, publisher_rsu="rsu2"), _estimate_at(site, "rsu2", 10.4, s_antenna - 30.0, 0.5)
    )
    assert fresh.handed_over_from is None and fresh.vehicle_id is None
    assert math.sqrt(track.covariance[0][0]) < 0.5 < 1.0 < math.sqrt(fresh.covariance[0][0])
    assert handed.handovers == 1 and handed.diagnostics()["handovers"] == 1


def test_a_neighbours_track_that_disagrees_is_refused_and_the_range_starts_the_track(site):
    core = FusionCore(site=site, publisher_rsu="rsu2")
    s_antenna = site.rsu("rsu2").antennas[0].s_m
    core.handle("track", {"rsu": "rsu1", "epc": EPC}, _neighbour_track(s_antenna - 80.0, 10.0))  # 40 m off
    track = _first_track(core, _estimate_at(site, "rsu2", 10.4, s_antenna - 30.0))
    assert track.handed_over_from is None and abs(track.s_m - (s_antenna - 30.0)) < 1.0
    assert core.handovers_refused == 1 and core.rejected["handover_disagrees"] == 1


def test_own_tracks_and_a_site_wide_fusion_ignore_tracks_and_bad_ones_are_rejected(site):
    site_wide = FusionCore(site=site)
    site_wide.handle("track", {"rsu": "rsu1", "epc": EPC}, _neighbour_track(1000.0, 10.0))
    own = FusionCore(site=site, publisher_rsu="rsu2")
    own.handle("track", {"rsu": "rsu2", "epc": EPC}, _neighbour_track(1000.0, 10.0))
    for core in (site_wide, own):
        assert _first_track(core, _estimate_at(site, "rsu2", 10.4, 1070.0)).handed_over_from is None
    core = FusionCore(site=site, publisher_rsu="rsu2")
    for bad, reason in (
        (_neighbour_track(1000.0, 10.0, covariance=[[-1.0, 0.0], [0.0, 1.0]]), "invalid_covariance"),
        (_neighbour_track(1000.0, 10.0, covariance=[[1.0, 5.0], [5.0, 1.0]]), "invalid_covariance"),
        (_neighbour_track(1000.0, 10.0, road_id=999), "unknown_road"),
        (_neighbour_track(1000.0, 10.0, lane=7), "unknown_lane"),
    ):
        assert core.handle("track", {"rsu": "rsu1", "epc": EPC}, bad) == []
        assert core.rejected[reason] >= 1
    assert core._neighbour_tracks == {}


def test_this_rsus_own_recent_track_is_not_replaced_by_a_neighbour_coasting_on_speed_reports(site):
    """After the vehicle left rsu1, rsu1 coasts its track on the V2X speed (newer message times,
    no ranges): rsu2's own ranged track must stay its own."""
    core = FusionCore(site=site, publisher_rsu="rsu2")
    s_antenna = site.rsu("rsu2").antennas[0].s_m
    core.handle("track", {"rsu": "rsu1", "epc": EPC}, _neighbour_track(s_antenna - 40.0, 10.0))
    assert _first_track(core, _estimate_at(site, "rsu2", 10.4, s_antenna - 30.0)).handed_over_from == "rsu1"
    coasting = _neighbour_track(s_antenna - 27.5, 10.5, coasting=True)
    core.handle("track", {"rsu": "rsu1", "epc": EPC}, coasting)
    core.handle("range", {}, _estimate_at(site, "rsu2", 10.6, s_antenna - 25.0))
    assert core.handovers == 1 and core.tracks[EPC].updates == 2


def _velocity(t: float, vehicle: str = "veh9") -> VelocityReport:
    return VelocityReport(
        vehicle_id=vehicle,
        epc=EPC,
        time_s=t,
        speed_mps=25.0,
        speed_sigma_mps=0.1,
        sequence=int(t * 10),
        source=VelocitySource.TAG_MEMORY,
    )


def test_each_rsu_wants_the_speed_of_the_vehicles_near_it_only(site):
    ranging = RangingCore(site=site)
    assert ranging.wanted("velocity") == set()
    ranging.handle("rsu_velocity", {"rsu": "rsu1", "vehicle": "veh9"}, _velocity(1.0))  # names the EPC's vehicle
    ranging.handle("rsu_tag_read", {"rsu": "rsu1", "antenna": "1"}, tag_read(1.0))
    assert ranging.wanted("velocity") == {"veh9"}
    for step in range(1, 2 * int(WANTED_FOR_S) + 3):  # another tag read on, every 0.5 s
        ranging.handle("rsu_tag_read", {"rsu": "rsu1", "antenna": "1"}, tag_read(1.0 + 0.5 * step, epc=OTHER))
    assert ranging.wanted("velocity") == set()  # veh9's tag not read for longer than WANTED_FOR_S
    enrolled = RangingCore(site=site, fleet_vehicles={EPC: "veh9"})
    enrolled.handle("rsu_tag_read", {"rsu": "rsu1", "antenna": "1"}, tag_read(1.0))
    assert enrolled.wanted("velocity") == {"veh9"}

    fusion = FusionCore(site=site, publisher_rsu="rsu2")
    s_antenna = site.rsu("rsu2").antennas[0].s_m
    fusion.handle("range", {}, _estimate_at(site, "rsu2", 10.0, s_antenna - 30.0))  # (its clock)
    fusion.handle(
        "track",
        {"rsu": "rsu1", "epc": "300833b2ddd90140000000bb"},
        _neighbour_track(s_antenna - 300.0, 10.0, epc="300833b2ddd90140000000bb", vehicle_id="coming"),
    )
    fusion.handle(
        "track",
        {"rsu": "rsu1", "epc": "300833b2ddd90140000000cc"},
        _neighbour_track(s_antenna - 300.0, 10.0, epc="300833b2ddd90140000000cc", vehicle_id="going", speed_mps=-25.0),
    )
    assert fusion.wanted("velocity") == {"coming"}  # (and not the one driving away)


def test_a_process_of_one_rsu_subscribes_to_its_own_rsu_its_neighbours_tracks_and_speeds_on_demand():
    corridor = load_profile("corridor")
    assert neighbour_rsus(corridor.serving("rsu1"), 3000.0) == ["rsu2"]
    assert sorted(neighbour_rsus(corridor.serving("rsu4"), 3000.0)) == ["rsu3", "rsu5"]
    assert neighbour_rsus(corridor.serving("rsu4"), 100.0) == []
    fusion = input_selectors("fusion", corridor.serving("rsu4"))
    assert fusion["range"] == ("rfidnav/v1/corridor/rsu/rsu4/antenna/*/range/*",)
    assert sorted(fusion["track"]) == ["rfidnav/v1/corridor/rsu/rsu3/track/*", "rfidnav/v1/corridor/rsu/rsu5/track/*"]
    assert fusion["velocity"] == () and on_demand("fusion", corridor.serving("rsu4")) == ("velocity",)
    assert input_selectors("ranging", corridor.serving("rsu4"))["rsu_tag_read"] == (
        "rfidnav/v1/corridor/rsu/rsu4/antenna/*/tag_read",
    )
    site_wide = input_selectors("fusion", corridor)  # one fusion for the site: everything, no tracks
    assert site_wide["range"] == ("rfidnav/v1/corridor/rsu/*/antenna/*/range/*",) and site_wide["track"] == ()
    assert on_demand("fusion", corridor) == ()
    with pytest.raises(ValueError, match="no RSU 'rsu9'"):
        corridor.serving("rsu9")


def test_each_rsus_gateway_finds_its_own_emulated_reader_and_the_launcher_runs_a_set_per_rsu():
    corridor = load_profile("corridor")
    everyone = reader_endpoints(corridor, port_base=40000)  # what the simulator emulates
    assert sorted(everyone) == [f"rsu{i}-reader" for i in range(1, 9)]  # no bumper readers: no lane positioning
    for i in range(1, 9):
        assert reader_endpoints(corridor.serving(f"rsu{i}"), port_base=40000) == {
            f"rsu{i}-reader": everyone[f"rsu{i}-reader"]
        }
    children = host_children(corridor, corridor.profile.services, "host")
    names = [c.name for c in children]
    assert names[:2] == ["recorder", "reader_gateway@rsu1"] and names[-1] == "sim"
    assert sum(1 for c in children if c.service == "ranging") == 8
    assert all(c.instance == c.args[1] for c in children if c.args)
    sim = load_profile("sim")
    assert [c.name for c in host_children(sim, sim.profile.services, "host")] == sim.profile.services  # unchanged
    demo = sim.with_options("reader_gateway")
    assert len(reader_endpoints(demo, port_base=40000)) == len(demo.site.rsus) + len(demo.fleet())


def test_a_track_coasting_on_speed_reports_grows_as_unsure_as_the_speedometers_scale(site):
    """Between RSUs a track coasts on V2X speed. A report's error is mostly the speedometer's
    scale, common to all of them (the filter's bias state), so 200 reports must not make the
    coasting position surer than that scale error over the distance driven: at 1 % of 25 m/s,
    2.5 m after 10 s. Counted as independent reports, the position sigma was 0.42 m."""
    core = FusionCore(site=site)
    s_antenna = site.rsu("rsu1").antennas[0].s_m
    for i in range(20):  # ranged on the approach, 25 m/s
        core.handle("range", {}, _estimate_at(site, "rsu1", 10.0 + 0.05 * i, s_antenna - 40.0 + 1.25 * i))
    track = core.tracks[EPC]
    for i in range(1, 201):  # then 10 s on speed reports alone, 20 a second
        report = _velocity(11.0 + 0.05 * i).model_copy(update={"speed_sigma_mps": 0.35, "sequence": 1000 + i})
        core.handle("velocity", {"vehicle": "veh9", "source": "tag_memory"}, report)
    ekf = track.best()[0].ekf
    driven_error = core.params.speed_scale_sigma * 25.0 * 10.0
    assert math.sqrt(ekf.P[0, 0]) >= 0.8 * driven_error
    assert math.sqrt(ekf.P[0, 0]) <= 2.0 * driven_error, "and no looser than that"


def test_a_track_is_published_at_10_hz_near_its_ranges_and_at_2_hz_once_it_coasts(site):
    """Speed reports keep a track current; while its ranges are recent (0.5 s) it goes out at
    10 Hz, and once it coasts on speed alone at ``coast_publish_interval_s`` (2 Hz): a prediction
    every 0.1 s was ~70 % of a corridor's track traffic."""
    core = FusionCore(site=site)
    s_antenna = site.rsu("rsu1").antennas[0].s_m
    for i in range(20):
        core.handle("range", {}, _estimate_at(site, "rsu1", 10.0 + 0.05 * i, s_antenna - 40.0 + 1.25 * i))
    published: list[FusedTrack] = []
    for i in range(1, 101):  # 5 s of speed reports alone, 20 a second, from 0.05 s after the last range
        report = _velocity(10.95 + 0.05 * i).model_copy(update={"sequence": 1000 + i})
        outputs = core.handle("velocity", {"vehicle": "veh9", "source": "tag_memory"}, report)
        published += [o.message for o in outputs if o.topic == "track"]
    near = [t for t in published if not t.coasting]
    coasting = [t for t in published if t.coasting]
    assert 3 <= len(near) <= 5 and all(t.time_s <= 11.45 + 1e-9 for t in near)  # about 0.1 s apart
    assert all(b.time_s - a.time_s >= 0.5 - 1e-9 for a, b in zip(coasting, coasting[1:]))
    assert 8 <= len(coasting) <= 10  # 4.5 s of coasting at 2 Hz
    every_tenth = FusionCore(site=site, params=FusionParams(coast_publish_interval_s=0.1))
    for i in range(20):
        every_tenth.handle("range", {}, _estimate_at(site, "rsu1", 10.0 + 0.05 * i, s_antenna - 40.0 + 1.25 * i))
    outputs = [
        o
        for i in range(1, 101)
        for o in every_tenth.handle(
            "velocity",
            {"vehicle": "veh9", "source": "tag_memory"},
            _velocity(10.95 + 0.05 * i).model_copy(update={"sequence": 1000 + i}),
        )
    ]
    assert sum(1 for o in outputs if o.topic == "track" and o.message.coasting) >= 30  # the option holds


def test_port_blocks_for_local_services_lie_below_the_kernels_ephemeral_ports():
    """A block chosen free is bound by its service a moment later; an outgoing connection can
    take an ephemeral port in between (an LLRP emulator lost its port that way in CI)."""
    import socket

    from rfidnav.launcher import ephemeral_port_range, free_port_block

    low, _ = ephemeral_port_range()
    for count in (1, 4) * 10:  # (before, two thirds of the draws fell in Linux's range)
        base = free_port_block(count)
        assert 20000 <= base and (low <= 20000 + count or base + count <= low)
        for port in range(base, base + count):
            with socket.socket() as s:
                s.bind(("127.0.0.1", port))
