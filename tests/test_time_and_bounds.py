"""Time checks and bounded state in the cores: no time stamp can wedge a tag, no flood of EPCs can
grow a service without bound, duplicates are dropped and counted."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from rfidnav.schemas.messages import RangeEstimate, TagRead, VelocityReport, VelocitySource
from rfidnav.services.common.streams import Admission, StreamClock
from rfidnav.services.fusion.core import FusionCore
from rfidnav.services.ranging.core import RangingCore
from tests.factories import EPC, tag_read, tag_read_fields


def test_one_future_time_stamp_is_rejected_and_wedges_nothing():
    clock: StreamClock[str] = StreamClock(future_tolerance_s=5.0, confirmations=5)
    for t in range(10):
        assert clock.admit("a", float(t)) is Admission.ACCEPTED
    assert clock.admit("a", 1009.0) is Admission.FUTURE_DATED
    assert clock.admit("a", 10.0) is Admission.ACCEPTED  # the real stream goes on


def test_a_clock_step_forward_is_confirmed_by_agreeing_messages_and_rebased():
    clock: StreamClock[str] = StreamClock(future_tolerance_s=5.0, confirmations=3)
    clock.admit("a", 0.0)
    verdicts = [clock.admit("a", 100.0 + i * 0.1) for i in range(3)]
    assert verdicts[:2] == [Admission.FUTURE_DATED] * 2 and verdicts[2].admitted
    assert clock.clock_steps == 1 and clock.now_s == pytest.approx(100.2)


def test_held_future_messages_come_back_once_the_step_is_confirmed_or_are_dropped_as_outliers():
    clock: StreamClock[str] = StreamClock(future_tolerance_s=5.0, confirmations=3)
    clock.admit("a", 0.0, hold="m0")
    # a quiet road: the next vehicle's reads come 30 s later
    assert clock.admit("b", 30.0, hold="m1") is Admission.FUTURE_DATED
    assert clock.admit("b", 30.1, hold="m2") is Admission.FUTURE_DATED
    assert clock.released() == [] and clock.dropped() == []
    assert clock.admit("b", 30.2, hold="m3").admitted  # the third confirms: nothing was lost
    assert clock.released() == ["m1", "m2"] and clock.dropped() == [] and clock.released() == []
    # one forged time stamp far ahead, then the present goes on: the forged one is dropped
    assert clock.admit("c", 1000.0, hold="forged") is Admission.FUTURE_DATED
    assert clock.admit("b", 30.3, hold="m4").admitted
    assert clock.dropped() == ["forged"] and clock.released() == []


def test_a_forged_first_time_stamp_does_not_become_the_cores_present():
    """The fuzz test's race: its read dated 1e6 s sometimes reached ranging before any real one,
    became the core's present, and every real stream was then idle by it and evicted at each
    sweep. Five admitted messages far behind a present only one message vouched for re-base it,
    and the forged stream is handed back for the core to forget."""
    clock: StreamClock[str] = StreamClock(future_tolerance_s=5.0, confirmations=5)
    assert clock.admit("forged", 1e6, hold="the forged read") is Admission.ACCEPTED  # nothing to judge it by
    for i in range(5):
        assert clock.admit(f"real{i % 2}", 3.0 + i * 0.1).admitted
    assert clock.now_s == pytest.approx(3.4) and clock.clock_steps == 1
    assert clock.dropped() == ["the forged read"]  # future-dated after all: the core counts it
    assert clock.evictions_due() == ["forged"] and "forged" not in clock._last
    assert clock.sweep() == []  # the real streams are not idle
    # a second clock of the core (its velocity reports') that followed the forged present is
    # re-based by its own messages the same way
    speeds: StreamClock[str] = StreamClock(future_tolerance_s=5.0, confirmations=5)
    speeds.admit("veh1", 2.0)
    speeds.follow(1e6)
    for i in range(5):
        assert speeds.admit("veh1", 3.0 + i * 0.1).admitted
    assert speeds.now_s == pytest.approx(3.4) and speeds.sweep() == []
    # a present that many messages vouch for is not moved by a stream far behind it (a second
    # reader whose clock runs 10 s late)
    steady: StreamClock[str] = StreamClock(future_tolerance_s=5.0, confirmations=5)
    for i in range(10):
        steady.admit("a", 100.0 + i * 0.1)
    for i in range(10):
        assert steady.admit("late", 90.0 + i * 0.1).admitted
    assert steady.now_s == pytest.approx(100.9) and steady.clock_steps == 0


def test_ranging_forgets_a_tag_a_forged_first_read_dated_far_ahead(site):
    core = RangingCore(site=site)
    other = "300833b2ddd9014000000002"
    core.handle("rsu_tag_read", {"rsu": "rsu1"}, tag_read(1e6, epc=other, reader_id="rsu1-reader"))
    _reads(core, 1.0, 1100, step=0.001)  # (a sweep runs every 1000 messages)
    assert core.diagnostics()["tags_evicted"] == 0, "the real tag was evicted as idle"
    assert _reads(core, 3.0, 20, epc=other) > 0  # that tag's real reads are its own again
    assert core.rejected.get("out_of_order", 0) == 0
    assert core.rejected["future_dated"] == 1  # the forged read, once judged


def test_a_stream_wedged_in_its_future_or_stepped_back_starts_again():
    clock: StreamClock[str] = StreamClock(step_back_s=2.0, confirmations=3)
    clock.admit("a", 50.0)  # e.g. one read dated ahead of the rest, within the global tolerance
    assert clock.admit("a", 49.5) is Admission.OUT_OF_ORDER  # a little late: just late
    verdicts = [clock.admit("a", 40.0 + i) for i in range(3)]
    assert verdicts == [Admission.OUT_OF_ORDER, Admission.OUT_OF_ORDER, Admission.REBASED]
    assert clock.admit("a", 43.0) is Admission.ACCEPTED


def test_duplicates_are_named_and_idle_streams_evicted_and_the_table_capped():
    clock: StreamClock[int] = StreamClock(max_streams=3, idle_s=10.0, reclaim_idle_s=5.0)
    assert clock.admit(1, 0.0) is Admission.ACCEPTED
    assert clock.admit(1, 0.0) is Admission.DUPLICATE
    clock.admit(2, 1.0)
    clock.admit(3, 2.0)
    assert clock.admit(4, 3.0) is Admission.TABLE_FULL
    for t in (6.0, 10.0, 12.0):  # (each within the future tolerance of the last)
        clock.admit(3, t)  # 1 and 2 are now idle for more than 10 s
    assert sorted(clock.sweep()) == [1, 2] and clock.evicted == 2
    assert clock.admit(4, 12.5) is Admission.ACCEPTED


def _reads(core: RangingCore, start: float, count: int, epc: str = EPC, step: float = 0.01) -> int:
    """Feed ``count`` reads of one tag; the number of range estimates they produced."""
    produced = 0
    for i in range(count):
        t = start + i * step
        read = tag_read(t, epc=epc, reader_id="rsu1-reader", phase_rad=(i * 0.37) % 6.28, channel_index=1 + i % 50)
        produced += len(core.handle("rsu_tag_read", {"rsu": "rsu1"}, read))
    return produced


def test_ranging_survives_a_future_read_and_a_flood_of_new_epcs(site):
    core = RangingCore(site=site, max_tags=100, tag_idle_s=5.0)
    assert _reads(core, 1.0, 50) > 0
    # one read dated +1000 s used to make every later real read "out of order" until restart
    core.handle("rsu_tag_read", {"rsu": "rsu1"}, tag_read(1001.0, reader_id="rsu1-reader"))
    assert core.rejected["future_dated"] == 0  # held, until the next read says it was an outlier
    assert _reads(core, 1.5, 50) > 0
    assert core.rejected["future_dated"] == 1
    # a flood of fake EPCs: capped, counted; the real tag keeps being ranged
    for n in range(300):
        core.handle("rsu_tag_read", {"rsu": "rsu1"}, tag_read(2.0 + n * 1e-4, epc=f"dead{n:08x}"))
    assert core.diagnostics()["tags_tracked"] <= 100 and core.rejected["table_full"] >= 199
    assert _reads(core, 2.1, 50) > 0
    # once they fall silent they are evicted, and new tags are welcome again
    _reads(core, 10.0, 1100, step=0.001)  # (eviction runs every 1000 messages)
    assert core.diagnostics()["tags_tracked"] < 10 and core.diagnostics()["tags_evicted"] >= 99


def test_after_a_quiet_road_the_next_vehicles_first_reads_are_ranged_not_rejected(site):
    """A road quiet for longer than the future tolerance (5 s) used to cost the next vehicle its
    first four reads at ranging, and four ranges at fusion, as `future_dated` (every demo run)."""
    core = RangingCore(site=site)
    _reads(core, 1.0, 50)
    later = _reads(core, 40.0, 60, epc=EPC[:-1] + "9")
    assert core.rejected["future_dated"] == 0 and core.diagnostics()["clock_steps"] == 1
    fresh = RangingCore(site=site)
    assert later == _reads(fresh, 40.0, 60, epc=EPC[:-1] + "9")  # as if the road had never been quiet


def test_ranging_drops_duplicated_reads_and_velocity_from_the_future(site):
    core = RangingCore(site=site)
    read = tag_read(1.0, reader_id="rsu1-reader")
    core.handle("rsu_tag_read", {"rsu": "rsu1"}, read)
    core.handle("rsu_tag_read", {"rsu": "rsu1"}, read)
    assert core.rejected["duplicate"] == 1

    def velocity(t: float, sequence: int) -> VelocityReport:
        return VelocityReport(
            vehicle_id="v", epc=EPC, time_s=t, speed_mps=10.0, speed_sigma_mps=0.1, source="v2x", sequence=sequence
        )

    core.handle("velocity", {}, velocity(1.0, 1))
    core.handle("velocity", {}, velocity(61.0, 2))  # 60 s ahead: forged or a broken clock
    assert core.rejected["velocity_future_dated"] == 0  # held, until the next report says it was an outlier
    core.handle("velocity", {}, velocity(1.1, 3))
    assert core.rejected["velocity_future_dated"] == 1
    assert core.rejected["superseded_velocity"] == 0  # the real reports still count


def test_a_clock_that_another_clock_of_the_core_moved_on_releases_what_it_held():
    velocities: StreamClock[str] = StreamClock(future_tolerance_s=5.0, confirmations=5)
    velocities.admit("car", 14.0)
    # the car was out of range for 9 s: its first report after the gap is held ...
    assert velocities.admit("car", 22.95, hold="v1") is Admission.FUTURE_DATED
    # ... until its reads, admitted by the core's read clock, say the present is 23.02
    velocities.follow(23.02)
    assert velocities.released() == ["v1"] and velocities.now_s == pytest.approx(23.02)
    assert velocities.admit("car", 23.05).admitted
    velocities.admit("car", 1000.0, hold="forged")
    velocities.follow(23.1)  # a forged report far ahead stays held (and is dropped later)
    assert velocities.released() == []


def test_a_speed_that_resumes_after_a_gap_reaches_the_first_reads_of_the_next_rsu(site):
    """Between two RSUs nobody hears the tag's memory: its speed reports stop, and resume with
    the next RSU's reads. They used to be held as a clock step until five agreed, so the pass's
    first reads were ranged without a speed (and a 5 m/s pass in a drawn corridor never
    recovered: every later estimate ambiguous)."""
    core = RangingCore(site=site)

    def velocity(t: float, sequence: int) -> VelocityReport:
        return VelocityReport(
            vehicle_id="v", epc=EPC, time_s=t, speed_mps=10.0, speed_sigma_mps=0.1, source="v2x", sequence=sequence
        )

    for i in range(10):
        core.handle("velocity", {}, velocity(5.0 + 0.1 * i, i))
    core.handle("velocity", {}, velocity(14.9, 20))  # 9 s later: ahead of this core's clock
    produced = []
    for i in range(30):
        read = tag_read(15.0 + i * 0.01, reader_id="rsu1-reader", phase_rad=(i * 0.37) % 6.28, channel_index=1 + i % 50)
        produced += [o.message for o in core.handle("rsu_tag_read", {"rsu": "rsu1"}, read)]
    assert produced and all("no_velocity" not in e.quality for e in produced)
    assert core.rejected["velocity_future_dated"] == 0


def _range(t: float, antenna: int = 1, epc: str = EPC) -> RangeEstimate:
    return RangeEstimate(
        rsu_id="rsu1",
        antenna_id=antenna,
        epc=epc,
        time_s=t,
        range_m=20.0 - 10.0 * t,
        sigma_m=0.1,
        method="multifreq",
        reads_used=10,
        quality=["ok"],
        range_rate_mps=-10.0,
    )


def test_fusion_drops_duplicated_ranges_and_caps_its_tracks(site):
    core = FusionCore(site=site, max_tracks=10, track_idle_s=5.0)
    for i in range(5):
        estimate = _range(0.1 * i)
        core.handle("range", {}, estimate)
        core.handle("range", {}, estimate)  # delivered twice: once counted, never applied twice
    assert core.rejected["duplicate"] == 5
    for n in range(30):
        core.handle("range", {}, _range(0.5 + n * 1e-3, epc=f"beef{n:08x}"))
    assert len(core.tracks) <= 10 and core.rejected["table_full"] >= 20


def test_fusion_staleness_window_follows_the_link_latency(site):
    core = FusionCore(site=site)
    core.handle("range", {}, _range(0.0))
    stale = 0
    for i in range(1, 200):
        t = i * 0.01
        core.handle("range", {}, _range(t))
        # velocity over a link 0.45 s slower than the ranges: stale for a fixed 0.3 s window
        core.handle(
            "velocity",
            {},
            VelocityReport(
                vehicle_id="v",
                epc=EPC,
                time_s=max(t - 0.45, 0.0),
                speed_mps=10.0,
                speed_sigma_mps=0.1,
                source=VelocitySource.V2X,
                sequence=i,
            ),
        )
        stale = core.rejected["stale_velocity"]
    assert core.diagnostics()["stale_window_s"] >= 0.5
    assert stale < 40  # only until the window has learnt the link (it used to be every report)


@pytest.mark.parametrize(
    "bad", [{"host_time_s": 1e11}, {"host_time_s": -1e11}, {"frequency_hz": 1e15}, {"peak_rssi_dbm": 1e9}]
)
def test_schemas_bound_times_and_magnitudes(bad):
    with pytest.raises(ValidationError):
        TagRead(**tag_read_fields(1.0, **bad))
    with pytest.raises(ValidationError):
        TagRead(**tag_read_fields(1e11))


def test_a_full_table_of_idle_streams_makes_room_for_a_new_one():
    clock: StreamClock[str] = StreamClock(max_streams=3, reclaim_idle_s=1.0)
    for n, t in enumerate((0.0, 0.1, 0.2)):  # e.g. a burst of fake EPCs, then silence
        clock.admit(f"fake{n}", t)
    assert clock.admit("busy", 0.3) is Admission.TABLE_FULL  # all heard within the last second
    clock.admit("fake2", 2.0)  # one of them goes on: the others are now idle for over a second
    assert clock.admit("real", 2.1) is Admission.ACCEPTED and clock.last_reclaimed == "fake0"
    assert clock.admit("real2", 2.2) is Admission.ACCEPTED and clock.last_reclaimed == "fake1"
    assert clock.admit("real3", 2.3) is Admission.TABLE_FULL  # fake2, real, real2: all recent
    assert clock.reclaimed == 2


def test_fusion_holds_the_ranges_of_the_first_vehicle_after_a_quiet_road(site):
    def fed(core: FusionCore, times: list[float], epc: str) -> int:
        """Tracks published from one vehicle's approach, 20 m out at 10 m/s from its first range."""
        ranges = [_range(t - times[0], epc=epc).model_copy(update={"time_s": t}) for t in times]
        return sum(len([o for o in core.handle("range", {}, r) if o.topic == "track"]) for r in ranges)

    core = FusionCore(site=site)
    fed(core, [0.1 * i for i in range(10)], EPC)
    later = [40.0 + 0.05 * i for i in range(12)]
    other = EPC[:-1] + "7"
    tracks = fed(core, later, other)
    assert core.rejected["future_dated"] == 0 and tracks == fed(FusionCore(site=site), later, other) > 0
