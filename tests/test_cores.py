"""Unit tests of each pure core: conversions, maths, and counted rejections of bad input."""

import ast
import math

import numpy as np
import pytest

from rfidnav.schemas import velocity_block
from rfidnav.schemas.messages import (
    LanePosition,
    RangeEstimate,
    RangeQuality,
    RawTagReport,
    SimReaderReport,
    VehicleOdometry,
    VelocityReport,
    VelocitySource,
)
from rfidnav.schemas.rf_bands import FCC_HOP_TABLE_HZ
from rfidnav.schemas.scenario import RfParams
from rfidnav.schemas.site import perpendicular_offset, road_tag_map, slant_range
from rfidnav.services.common.fleet_keys import FleetKeys
from rfidnav.services.fusion.core import FusionCore
from rfidnav.services.lane_positioning.core import LanePositioningCore, success_strip
from rfidnav.services.ranging.core import RangingCore
from rfidnav.services.ranging.thesis import ThesisRanger
from rfidnav.services.reader_gateway.core import ReaderBinding, ReaderGatewayCore
from rfidnav.services.velocity_injection.core import RsuVelocityCore, VehicleVelocityCore
from rfidnav.sim.rf import RoadsideLink
from tests.conftest import REPO
from tests.factories import EPC, tag_read


def _raw(**kw):
    base = dict(
        antenna_id=1,
        epc=EPC,
        first_seen_us=1_000_000,
        channel_index=3,
        phase_raw=1024,
        rssi_centi_dbm=-6050,
        doppler_raw=-32,
    )
    return RawTagReport(**{**base, **kw})


def test_cores_import_no_io():
    for path in REPO.glob("services/*/core.py"):
        tree = ast.parse(path.read_text())
        imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        imported |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        assert not imported & {"zenoh", "socket", "asyncio", "time", "threading"}, path


def test_gateway_scales_impinj_units_and_keys_by_owner():
    core = ReaderGatewayCore(
        readers={"rsu1-reader": ReaderBinding("rsu1-reader", "rsu", "rsu1", FCC_HOP_TABLE_HZ, frozenset({1}))}
    )
    [out] = core.handle("sim_reader_raw", {}, SimReaderReport(reader_id="rsu1-reader", time_s=1.0, reports=[_raw()]))
    read = out.message
    assert out.topic == "rsu_tag_read" and out.fields == {"rsu": "rsu1", "antenna": 1}
    assert read.phase_rad == pytest.approx(math.pi / 2)
    assert read.peak_rssi_dbm == pytest.approx(-60.5)
    assert read.doppler_hz == pytest.approx(-2.0)
    assert read.frequency_hz == FCC_HOP_TABLE_HZ[2]


def test_gateway_rejects_bad_reports_and_keeps_the_good_ones():
    core = ReaderGatewayCore(readers={"r": ReaderBinding("r", "rsu", "rsu1", FCC_HOP_TABLE_HZ, frozenset({1}))})
    reports = [
        _raw(channel_index=51),
        _raw(antenna_id=9),
        _raw(phase_raw=4096),
        _raw(epc="zz"),
        _raw(first_seen_us=2_000_000),
    ]
    outs = core.handle("sim_reader_raw", {}, SimReaderReport(reader_id="r", time_s=1.0, reports=reports))
    assert len(outs) == 1
    assert dict(core.rejected) == {"bad_channel_index": 1, "unknown_antenna": 1, "bad_phase": 1, "bad_epc": 1}
    assert core.handle("sim_reader_raw", {}, SimReaderReport(reader_id="nope", time_s=1.0, reports=[_raw()])) == []
    assert core.rejected["unknown_reader"] == 1


def test_gateway_keeps_reader_time_monotonic():
    core = ReaderGatewayCore(readers={"r": ReaderBinding("r", "rsu", "rsu1", FCC_HOP_TABLE_HZ)})
    a = core.handle(
        "sim_reader_raw", {}, SimReaderReport(reader_id="r", time_s=1, reports=[_raw(first_seen_us=5_000_000)])
    )
    b = core.handle(
        "sim_reader_raw", {}, SimReaderReport(reader_id="r", time_s=1, reports=[_raw(first_seen_us=4_000_000)])
    )
    assert b[0].message.time_s > a[0].message.time_s
    assert b[0].message.reader_time_us == 4_000_000 and core.clock_steps == 1


KEYS = FleetKeys({"veh1": {0: bytes(range(32))}})


def test_velocity_travels_through_tag_memory():
    vehicle = VehicleVelocityCore(vehicle_epcs={"veh1": EPC}, keys=KEYS)
    rsu = RsuVelocityCore(fleet={EPC: "veh1"}, keys=KEYS)
    outs = vehicle.handle(
        "odometry", {}, VehicleOdometry(vehicle_id="veh1", time_s=10.0, speed_mps=23.45, speed_sigma_mps=0.1)
    )
    write = next(o.message for o in outs if o.topic == "tag_memory_write")
    v2x = next(o.message for o in outs if o.topic == "velocity")
    assert v2x.source == VelocitySource.V2X and v2x.speed_mps == 23.45 and v2x.mac is not None
    assert len(write.words) == velocity_block.WORDS == 8
    read = tag_read(10.03, peak_rssi_dbm=-50, user_memory=write.words)
    [decoded] = rsu.handle("rsu_tag_read", {}, read)
    report = decoded.message
    assert report.source == VelocitySource.TAG_MEMORY and report.vehicle_id == "veh1"
    assert report.speed_mps == pytest.approx(23.45) and report.time_s == pytest.approx(10.0)
    assert rsu.handle("rsu_tag_read", {}, read.model_copy(update={"time_s": 10.05})) == []  # same record again
    # out-of-order odometry is refused, and writes are rate-limited to 10 Hz
    assert (
        vehicle.handle("odometry", {}, VehicleOdometry(vehicle_id="veh1", time_s=9.0, speed_mps=1, speed_sigma_mps=0.1))
        == []
    )
    assert vehicle.rejected["out_of_order"] == 1
    assert (
        vehicle.handle(
            "odometry", {}, VehicleOdometry(vehicle_id="veh1", time_s=10.05, speed_mps=1, speed_sigma_mps=0.1)
        )
        == []
    )
    # a vehicle without a key sends nothing unsigned
    keyless = VehicleVelocityCore(vehicle_epcs={"veh1": EPC})
    odometry = VehicleOdometry(vehicle_id="veh1", time_s=1.0, speed_mps=1, speed_sigma_mps=0.1)
    assert keyless.handle("odometry", {}, odometry) == [] and keyless.rejected["no_vehicle_key"] == 1


def _record(time_s: float, sequence: int, speed: float = 14.0, key: bytes = bytes(range(32)), epc: str = EPC):
    return velocity_block.encode(key, epc, sequence, speed, 0.1, time_s)


def test_forged_replayed_stale_torn_and_unknown_key_records_are_refused_each_with_its_reason():
    other = "300833b2ddd90140000000ff"
    keys = FleetKeys({**KEYS.keys, "veh9": {0: b"\x09" * 32}})
    rsu = RsuVelocityCore(fleet={EPC: "veh1", other: "veh9"}, keys=keys)

    def offer(words, t, epc=EPC):
        return rsu.handle("rsu_tag_read", {}, tag_read(t, epc=epc, peak_rssi_dbm=-50, user_memory=words))

    assert len(offer(_record(5.0, 50), 5.02)) == 1
    cases = {
        "velocity_forged": (_record(5.1, 51, speed=40.0, key=b"\x01" * 32), 5.12),  # a key that is not veh1's
        "velocity_replayed": (_record(4.9, 49), 5.15),  # an older record, its MAC valid
        "velocity_stale": (_record(1.0, 60), 5.2),  # 4 s old
        "velocity_torn": ([w ^ 1 if i == 2 else w for i, w in enumerate(_record(5.3, 53))], 5.3),
    }
    for reason, (words, t) in cases.items():
        assert offer(words, t) == [], reason
        assert rsu.rejected[reason] == 1, (reason, dict(rsu.rejected))
    # veh1's record copied onto veh9's tag fails its MAC (the EPC is signed); a tag nobody enrolled
    # has no key
    assert offer(_record(5.4, 54), 5.42, epc=other) == [] and rsu.rejected["velocity_forged"] == 2
    assert offer(_record(5.4, 54, epc="300833b2ddd90140000000ee"), 5.42, epc="300833b2ddd90140000000ee") == []
    assert rsu.rejected["velocity_unknown_key"] == 1
    assert offer(_record(5.5, 55), 5.52) != []  # and the real vehicle's next record still counts
    assert offer([0] * 8, 5.6) == []  # blank memory: nothing written yet, not an error
    assert sum(rsu.rejected.values()) == 6


def test_v2x_velocity_is_checked_by_its_consumers(site):
    vehicle = VehicleVelocityCore(vehicle_epcs={"veh1": EPC}, keys=KEYS)
    outs = vehicle.handle(
        "odometry", {}, VehicleOdometry(vehicle_id="veh1", time_s=1.0, speed_mps=8.0, speed_sigma_mps=0.1)
    )
    signed = next(o.message for o in outs if o.topic == "velocity")
    forged = signed.model_copy(update={"speed_mps": 30.0})
    unsigned = signed.model_copy(update={"mac": None, "key_id": None})
    for core in (RangingCore(site=site, velocity_keys=KEYS), FusionCore(site=site, velocity_keys=KEYS)):
        core.handle("velocity", {}, signed)
        core.handle("velocity", {}, forged)
        core.handle("velocity", {}, unsigned)
        assert core.rejected["velocity_forged"] == 1 and core.rejected["velocity_unknown_key"] == 1


def _static_reads(distance, seconds=12.0, seed=3, rf=None):
    rng = np.random.default_rng(seed)
    link = RoadsideLink(rf or RfParams(), rng)
    t = 0.0
    while t < seconds:
        t += rng.exponential(1 / 30)
        channel = link.channel_at(t)
        raw, _ = link.measure("e", channel, distance, 0.0, link.rssi_dbm(distance, 0.0, 0.55))
        yield t, FCC_HOP_TABLE_HZ[channel - 1], raw * 2 * math.pi / 4096


@pytest.mark.parametrize("distance", [2.0, 10.0, 20.0])
def test_thesis_ranging_localizes_a_static_tag(distance):
    ranger = ThesisRanger()
    errors = []
    for t, f, phase in _static_reads(distance):
        result = ranger.update(t, f, phase, 0.0)
        if result is not None and t > 4.0:
            errors.append(result.range_m - distance)
    rmse = float(np.sqrt(np.mean(np.square(errors))))
    assert len(errors) > 200 and rmse < 0.5, rmse  # thesis: filtered error < 1 m


def test_thesis_ranging_is_wrong_without_phase_information():
    """The estimator must use the phase: random phases give no distance."""
    rng = np.random.default_rng(0)
    ranger = ThesisRanger()
    errors = []
    for t, f, _ in _static_reads(10.0):
        result = ranger.update(t, f, float(rng.uniform(0, 2 * math.pi)), 0.0)
        if result is not None and t > 4:
            errors.append(result.range_m - 10.0)
    assert float(np.sqrt(np.mean(np.square(errors)))) > 2.0


def test_ranging_core_projects_road_speed_and_rejects_bad_input(site):
    core = RangingCore(site=site, method="thesis")
    outs = []
    for n, (t, f, phase) in enumerate(_static_reads(15.0, seconds=6)):
        core.handle(
            "velocity",
            {},
            VelocityReport(
                vehicle_id="v",
                epc=EPC,
                time_s=t,
                speed_mps=0.0,
                speed_sigma_mps=0.1,
                source=VelocitySource.V2X,
                sequence=n,
            ),
        )
        read = tag_read(t, reader_id="rsu1-reader", frequency_hz=f, phase_rad=phase)
        outs += core.handle("rsu_tag_read", {"rsu": "rsu1", "antenna": "1"}, read)
    last = outs[-1].message
    assert last.method == "thesis" and abs(last.range_m - 15.0) < 0.5 and RangeQuality.OK in last.quality
    assert outs[-1].fields == {"rsu": "rsu1", "antenna": 1, "epc": EPC}
    stale = tag_read(0.0, reader_id="rsu1-reader")
    assert core.handle("rsu_tag_read", {"rsu": "rsu1", "antenna": "1"}, stale) == []
    assert core.rejected["out_of_order"] == 1
    assert (
        core.handle("rsu_tag_read", {"rsu": "rsu1", "antenna": "7"}, stale.model_copy(update={"antenna_id": 7})) == []
    )
    assert core.rejected["unknown_antenna"] == 1


def test_fusion_tracks_a_pass_and_finds_the_lane(site):
    antenna = site.antenna("rsu1", 1)
    road = site.road(101)
    rng = np.random.default_rng(5)
    for true_lane in (0, 1):
        core = FusionCore(site=site)
        lateral = road.lane(true_lane).center_offset_m
        outs, s, t, speed = [], antenna.s_m - 48.0, 0.0, 20.0
        while s < antenna.s_m - 2.0:
            t += 1 / 30
            s += speed / 30
            r = slant_range(antenna, s, lateral, site.vehicle_tag_height_m) + rng.normal(0, 0.05)
            outs += core.handle(
                "range",
                {},
                RangeEstimate(
                    rsu_id="rsu1",
                    antenna_id=1,
                    epc=EPC,
                    time_s=t,
                    range_m=r,
                    sigma_m=0.05,
                    method="test",
                    reads_used=3,
                    quality=[RangeQuality.OK],
                ),
            )
            if int(t * 30) % 3 == 0:
                outs += core.handle(
                    "velocity",
                    {},
                    VelocityReport(
                        vehicle_id="veh1",
                        epc=EPC,
                        time_s=t,
                        speed_mps=speed + rng.normal(0, 0.1),
                        speed_sigma_mps=0.1,
                        source=VelocitySource.V2X,
                        sequence=int(t * 100),
                    ),
                )
        track = [o.message for o in outs if o.topic == "track"][-1]
        assert abs(track.s_m - s) < 0.5, (true_lane, track.s_m, s)
        assert abs(track.speed_mps - speed) < 0.5
        assert track.lane == true_lane and track.lane_probability > 0.9
        assert track.vehicle_id == "veh1"
        assert any(o.topic == "location_fix" for o in outs)


def test_fusion_takes_the_estimators_lane_posterior_without_counting_it_twice(site):
    antenna = site.antenna("rsu1", 1)
    road = site.road(101)
    s_true = antenna.s_m - 6.0  # close to the antenna, where the lanes' s for one range differ most
    r = slant_range(antenna, s_true, road.lane(1).center_offset_m, site.vehicle_tag_height_m)

    def estimate(t, probability):
        return RangeEstimate(
            rsu_id="rsu1",
            antenna_id=1,
            epc=EPC,
            time_s=t,
            range_m=r,
            sigma_m=0.05,
            method="test",
            reads_used=30,
            quality=[RangeQuality.OK],
            lane=1,
            lane_probability=probability,
        )

    core = FusionCore(site=site)
    first = next(o.message for o in core.handle("range", {}, estimate(0.0, 0.999)) if o.topic == "track")
    assert first.lane == 1 and first.lane_probability == pytest.approx(0.98)  # clipped: never certain
    assert abs(first.s_m - s_true) < 0.2  # not the midpoint of the two lanes' s
    # the estimator grows unsure: its latest posterior replaces the earlier one (added up, the two
    # would make lane 1 more certain, ~0.99); what is left above 0.6 is fusion's own range fit
    core.handle("range", {}, estimate(0.001, 0.6))
    assert 0.6 <= core.tracks[EPC].probabilities()[1] < 0.8


def _along_estimate(antenna, t, range_m, along_road_m, along_sigma_m):
    return RangeEstimate(
        rsu_id="rsu1",
        antenna_id=antenna.antenna_id,
        epc=EPC,
        time_s=t,
        range_m=range_m,
        sigma_m=0.05,
        method="test",
        reads_used=30,
        quality=[RangeQuality.OK],
        along_road_m=along_road_m,
        along_sigma_m=along_sigma_m,
    )


def test_fusion_puts_a_track_on_the_side_of_the_antenna_the_estimator_found(site):
    """One range is two places on the road; an antenna facing oncoming traffic would put the
    tag before it. An estimate that says it is 6 m past the foot starts the track there."""
    antenna = site.antenna("rsu1", 1)
    road = site.road(101)
    s_true = antenna.s_m + 6.0 * road.lane(1).direction * (1 if math.cos(math.radians(antenna.yaw_deg)) > 0 else -1)
    r = slant_range(antenna, s_true, road.lane(1).center_offset_m, site.vehicle_tag_height_m)
    core = FusionCore(site=site)
    track = next(
        o.message
        for o in core.handle("range", {}, _along_estimate(antenna, 0.0, r, s_true - antenna.s_m, 0.1))
        if o.topic == "track"
    )
    assert abs(track.s_m - s_true) < 0.3


def test_a_wrong_best_lane_far_out_leaves_the_fused_position_within_its_sigma(site):
    """Far out, one range and its rate hardly tell the lanes apart, and the estimator's along-road
    position is its best lane's: when that lane is the wrong one (here: lane 1 at 0.7, the tag in
    lane 0 30-40 m before the antenna), the other lane takes the range on its own geometry, so
    the published position sits between the lanes with their spread in its sigma, instead of
    every lane's filter sliding onto the wrong lane's position (about 1 m off, sigma 0.1-0.3 m)."""
    antenna = site.antenna("rsu1", 1)
    road = site.road(101)
    side = road.lane(0).direction * (1 if math.cos(math.radians(antenna.yaw_deg)) > 0 else -1)
    height = site.vehicle_tag_height_m
    offset_0 = perpendicular_offset(antenna, road.lane(0).center_offset_m, height)
    offset_1 = perpendicular_offset(antenna, road.lane(1).center_offset_m, height)
    core = FusionCore(site=site)
    misses = []
    for i in range(100):
        t = i * 0.02
        s_true = antenna.s_m + side * (40.0 - 5.0 * t)
        r = slant_range(antenna, s_true, road.lane(0).center_offset_m, height)
        along_lane_1 = side * math.sqrt(r**2 - offset_1**2)  # where lane 1 puts this range
        estimate = _along_estimate(antenna, t, r, along_lane_1, 0.1).model_copy(
            update={"lane": 1, "lane_probability": 0.7}
        )
        tracks = [o.message for o in core.handle("range", {}, estimate) if o.topic == "track"]
        fused = tracks[-1]
        misses.append(abs(fused.s_m - s_true) > 2 * math.sqrt(fused.covariance[0][0]))
    assert abs(offset_1 - offset_0) > 2.0  # (the lanes are apart: their s differ by ~1 m out there)
    assert sum(misses) <= 5, f"{sum(misses)} of 100 fused positions beyond 2 sigma"


def test_fusing_one_antennas_estimates_never_makes_a_track_surer_than_they_are(site):
    """Its estimates are one filter's output and share its error: 200 of them in 2 s must leave
    the track's position sigma at the estimates' own (0.2 m), not 0.2 / sqrt(200)."""
    antenna = site.antenna("rsu1", 1)
    core = FusionCore(site=site)
    along = 20.0
    for i in range(200):
        t = i * 0.01
        core.handle("range", {}, _along_estimate(antenna, t, 25.0, along, 0.2))
    best = core.tracks[EPC].best()[0]
    assert math.sqrt(best.ekf.P[0, 0]) >= 0.2 - 1e-9


def test_fusion_takes_the_vehicles_own_lane_while_it_is_fresh(site):
    """A vehicle stopped 28 m from the antenna gives ranges that fit both lanes equally; its own
    RFID-ANS lane, reported over V2X, decides it, until the report is too old to say so."""
    antenna = site.antenna("rsu1", 1)
    road = site.road(101)
    s_true = antenna.s_m - 28.0
    r = slant_range(antenna, s_true, road.lane(1).center_offset_m, site.vehicle_tag_height_m)
    core = FusionCore(site=site)

    def lane_report(t, lane, road_id=101):
        return LanePosition(
            vehicle_id="veh7",
            time_s=t,
            road_id=road_id,
            lane=lane,
            direction=1,
            s_m=s_true,
            error_bound_m=0.6,
            speed_mps=0.0,
        )

    # the lane arrives before the RSU has a track or knows which EPC is veh7: it waits
    assert core.handle("lane_position", {"vehicle": "veh7"}, lane_report(0.0, 1)) == []
    core.handle(
        "velocity",
        {},
        VelocityReport(
            vehicle_id="veh7",
            epc=EPC,
            time_s=0.0,
            speed_mps=0.0,
            speed_sigma_mps=0.1,
            source=VelocitySource.V2X,
            sequence=1,
        ),
    )
    track = None
    for i in range(30):
        outs = core.handle(
            "range",
            {},
            RangeEstimate(
                rsu_id="rsu1",
                antenna_id=1,
                epc=EPC,
                time_s=0.1 + i / 30,
                range_m=r,
                sigma_m=0.05,
                method="test",
                reads_used=30,
                quality=[RangeQuality.OK],
            ),
        )
        track = next((o.message for o in outs if o.topic == "track"), track)
    assert track.lane == 1 and track.lane_probability > 0.95
    assert abs(track.s_m - s_true) < 0.3  # not between the two lanes' s
    # the vehicle now says lane 0 (a newer report replaces the older one)
    core.handle("lane_position", {"vehicle": "veh7"}, lane_report(1.0, 0))
    assert core.tracks[EPC].best()[0].lane.index == 0
    # older than the newest report, an unknown road or lane: counted rejections, nothing changes
    core.handle("lane_position", {"vehicle": "veh7"}, lane_report(0.5, 1))
    core.handle("lane_position", {"vehicle": "veh7"}, lane_report(2.0, 1, road_id=999))
    core.handle("lane_position", {"vehicle": "veh7"}, lane_report(2.0, 7))
    assert (core.rejected["out_of_order"], core.rejected["unknown_road"], core.rejected["unknown_lane"]) == (1, 1, 1)
    assert core.tracks[EPC].best()[0].lane.index == 0
    # 2 s after its time the report no longer holds: the ranges alone cannot tell the lanes apart
    core.handle(
        "range",
        {},
        RangeEstimate(
            rsu_id="rsu1",
            antenna_id=1,
            epc=EPC,
            time_s=3.5,
            range_m=r,
            sigma_m=0.05,
            method="test",
            reads_used=30,
            quality=[RangeQuality.OK],
        ),
    )
    assert 0.3 < core.tracks[EPC].probabilities()[0] < 0.7


def test_fusion_coasts_through_a_gap_and_gates_outliers(site):
    core = FusionCore(site=site)
    antenna = site.antenna("rsu1", 1)
    lateral = site.road(101).lane(0).center_offset_m
    s, t = antenna.s_m - 45.0, 0.0
    for _ in range(40):
        t += 1 / 30
        s += 20 / 30
        core.handle(
            "range",
            {},
            RangeEstimate(
                rsu_id="rsu1",
                antenna_id=1,
                epc=EPC,
                time_s=t,
                range_m=slant_range(antenna, s, lateral, 1.2),
                sigma_m=0.05,
                method="t",
                reads_used=3,
                quality=[RangeQuality.OK],
            ),
        )
    sigma_before = math.sqrt(core.tracks[EPC].best()[0].ekf.P[0, 0])
    outs = core.handle(
        "velocity",
        {},
        VelocityReport(
            vehicle_id="v",
            epc=EPC,
            time_s=t + 3.0,
            speed_mps=20.0,
            speed_sigma_mps=0.1,
            source=VelocitySource.V2X,
            sequence=1,
        ),
    )
    coast = next(o.message for o in outs if o.topic == "track")
    assert coast.coasting and math.sqrt(coast.covariance[0][0]) > sigma_before
    assert abs(coast.s_m - (s + 60.0)) < 2.0
    outlier = RangeEstimate(
        rsu_id="rsu1",
        antenna_id=1,
        epc=EPC,
        time_s=t + 3.05,
        range_m=200.0,
        sigma_m=0.05,
        method="t",
        reads_used=3,
        quality=[RangeQuality.OK],
    )
    core.handle("range", {}, outlier)
    assert core.rejected["gated_range"] == 1


def test_lane_positioning_eq18_and_lane_change(site):
    core = LanePositioningCore(site=site, vehicles={"veh1"})
    tags = [t for t in road_tag_map(site) if t.lane == 0][20:23] + [t for t in road_tag_map(site) if t.lane == 1][24:25]
    speed = 30.0
    core.handle(
        "odometry",
        {"vehicle": "veh1"},
        VehicleOdometry(vehicle_id="veh1", time_s=0.0, speed_mps=speed, speed_sigma_mps=0.1),
    )
    l_success, centre = success_strip(site, speed)
    outs = []
    for tag in tags:
        t = 1.0 + tag.s_m / speed
        read = tag_read(t, reader_id="veh1-bumper", epc=tag.epc, phase_rad=0.0, peak_rssi_dbm=-48)
        outs = core.handle("bumper_tag_read", {"vehicle": "veh1"}, read)
        pos = outs[0].message
        assert pos.s_m == pytest.approx(tag.s_m - centre)
        assert pos.error_bound_m == pytest.approx(l_success / 2 + site.road_tags[0].deployment_error_max_m)
        assert pos.lane == tag.lane
    assert pos.lane_change and pos.lane == 1
    bogus = read.model_copy(update={"epc": EPC, "time_s": 99.0})
    assert core.handle("bumper_tag_read", {"vehicle": "veh1"}, bogus) == [] and core.rejected["not_road_tag"] == 1
    assert (
        core.handle(
            "odometry",
            {"vehicle": "vehX"},
            VehicleOdometry(vehicle_id="vehX", time_s=0.0, speed_mps=1, speed_sigma_mps=0.1),
        )
        == []
    )
    assert core.rejected["unknown_vehicle"] == 1


def test_lane_positioning_stops_reading_when_stopped(site):
    core = LanePositioningCore(site=site, vehicles={"veh1"})
    moving = core.handle(
        "odometry",
        {"vehicle": "veh1"},
        VehicleOdometry(vehicle_id="veh1", time_s=0.0, speed_mps=20, speed_sigma_mps=0.1),
    )
    command = next(o.message for o in moving if o.topic == "read_command")
    assert command.reading and command.attempt_spacing_m == pytest.approx(0.9 * success_strip(site, 20)[0])
    stopped = core.handle(
        "odometry",
        {"vehicle": "veh1"},
        VehicleOdometry(vehicle_id="veh1", time_s=1.0, speed_mps=0, speed_sigma_mps=0.1),
    )
    assert not next(o.message for o in stopped if o.topic == "read_command").reading


def test_perpendicular_offset_is_the_closest_approach(site):
    antenna = site.antenna("rsu1", 1)
    lateral = site.road(101).lane(1).center_offset_m
    d = perpendicular_offset(antenna, lateral, 1.2)
    assert slant_range(antenna, antenna.s_m, lateral, 1.2) == pytest.approx(d)


def test_fleet_keys_files_are_private_and_well_formed(tmp_path):
    from rfidnav.services.common.fleet_keys import FleetKeyError, load_fleet_keys, write_new_keys

    path = tmp_path / "keys.toml"
    write_new_keys(path, ["veh1", "veh2"])
    keys = load_fleet_keys(path)
    assert set(keys.keys) == {"veh1", "veh2"} and len(keys.keys["veh1"][0]) == 32
    assert keys.signing_key("veh1") == (0, keys.keys["veh1"][0]) and keys.signing_key("veh9") is None
    path.chmod(0o644)
    with pytest.raises(FleetKeyError, match="owner only"):
        load_fleet_keys(path)
    path.chmod(0o600)
    path.write_text('[keys]\nveh1 = { 0 = "00", 1 = "zz" }\n')
    with pytest.raises(FleetKeyError):
        load_fleet_keys(path)
    rotated = tmp_path / "rotated.toml"
    rotated.write_text(f'[keys]\nveh1 = {{ 0 = "{"aa" * 32}", 1 = "{"bb" * 32}" }}\n')
    rotated.chmod(0o600)
    assert load_fleet_keys(rotated).signing_key("veh1") == (1, b"\xbb" * 32)


def test_reader_clock_steps_keep_read_spacing_and_reads_without_phase_are_flagged(site):
    from rfidnav.services.reader_gateway.llrp import TagReport

    core = ReaderGatewayCore(readers={"r": ReaderBinding("r", "rsu", "rsu1", FCC_HOP_TABLE_HZ)})

    def convert(first_seen_us: int, phase_raw: int | None = 100):
        report = TagReport(1, EPC, first_seen_us, 3, phase_raw, -6050, None, None)
        [out] = core.convert("r", [report], 1.0)
        return out.message

    before = convert(20_000_000)
    stepped = [convert(10_000_000), convert(10_010_000)]  # the reader's clock went back 10 s
    assert stepped[0].time_s > before.time_s and core.clock_steps == 1
    assert stepped[1].time_s - stepped[0].time_s == pytest.approx(0.010)  # spacing kept, not collapsed
    blind = convert(10_020_000, phase_raw=None)
    assert blind.phase_missing and core.diagnostics()["reads_without_phase"] == 1
    ranging = RangingCore(site=site)
    assert ranging.handle("rsu_tag_read", {"rsu": "rsu1"}, blind) == [] and ranging.rejected["no_phase"] == 1


@pytest.mark.parametrize("tags, per_second", [(3, 10.0), (100, 2.0)])
def test_a_busy_rsu_sends_its_3d_vehicles_less_often_and_every_track_as_before(tags, per_second):
    """The 3D vehicles of an RSU go out together at 10 Hz, and at most VEHICLE_ENTITIES_PER_S
    vehicles a second (down to 2 Hz): at 100 tags they were 15 % of the fusion process. Every
    range still gives its track and its location fix."""
    from rfidnav.benchmarks.fusion_cost import range_stream
    from rfidnav.schemas.topics import TOPICS_BY_NAME
    from rfidnav.services.common.config import load_profile
    from rfidnav.services.fusion.core import VEHICLE_ENTITIES_PER_S
    from rfidnav.services.registry import build_core

    profile = load_profile("sim")
    seconds = 5.0
    core = build_core("fusion", profile, live=False)
    topic = TOPICS_BY_NAME["range"]
    counts: dict[str, int] = {}
    vehicle_scenes, entities = 0, 0
    for key, payload in range_stream(profile, tags, seconds):
        for output in core.handle("range", topic.parse_key(key) or {}, topic.model.model_validate_json(payload)):
            counts[output.topic] = counts.get(output.topic, 0) + 1
            ids = [e.id for e in getattr(output.message, "entities", [])]
            if ids and all(i.startswith("vehicle/") for i in ids):
                vehicle_scenes += 1
                entities += len(ids)
    ranges = int(seconds * 20) * tags
    assert counts["track"] == counts["location_fix"] == ranges
    assert 0.9 * per_second * seconds <= vehicle_scenes <= per_second * seconds + 1
    assert entities <= VEHICLE_ENTITIES_PER_S * seconds * 1.1 + tags
