"""The bumper reader over LLRP: lane positioning's read commands become plans on the reader's
clock (gateway core), timed ROSpecs that the reader starts by itself (codec and emulator), and
attempts reported back from the reader's own ROSpec events (client over real TCP)."""

from __future__ import annotations

import asyncio
import time

import pytest

from rfidnav.schemas.messages import ReadCommand, VehicleOdometry
from rfidnav.schemas.site import road_tag_map
from rfidnav.services.lane_positioning.core import LanePositioningCore
from rfidnav.services.reader_gateway import llrp
from rfidnav.services.reader_gateway.core import AttemptPlan, ReaderBinding, ReaderGatewayCore
from rfidnav.services.reader_gateway.llrp import Msg, P, TagReport
from rfidnav.services.reader_gateway.llrp_client import ClientConfig, LLRPClient
from rfidnav.sim.reader_emulator import EmulatedReader, QueueTagSource, serve
from tests.factories import tag_read

TAG = "3a0e0537d60c59906500003d"
OTHER = "3a0e0537d60c57d06500003e"


def bumper_read(epc: str, start_us: int) -> TagReport:
    return TagReport(1, epc, start_us, 3, 1000, -4800, None, None)


def frames_of(chunks: list[bytes]) -> tuple[list[tuple[int, int, int]], list[TagReport]]:
    """(ROSpec events as (kind, spec id, UTC us), tag reports) in the frames a reader sent."""
    events, reads = [], []
    for frame in chunks:
        kind = ((frame[0] << 8) | frame[1]) & 0x3FF
        if kind == Msg.RO_ACCESS_REPORT:
            reads += llrp.parse_tag_reports(frame)
            continue
        message = llrp.decode_message(frame)
        for data in llrp.iter_params(message.params, P.READER_EVENT_NOTIFICATION_DATA):
            utc = next(llrp.iter_params(data.children, P.UTC_TIMESTAMP)).fields[0]
            for event in llrp.iter_params(data.children, P.ROSPEC_EVENT):
                events.append((event.fields[0], event.fields[1], utc))
    return events, reads


def configured_reader(air) -> EmulatedReader:
    reader = EmulatedReader(air=air)
    reader.handle(llrp.impinj_enable_extensions(1), 0)
    reader.handle(llrp.set_reader_config(2, events=(llrp.ROSPEC_EVENTS,)), 0)
    reader.handle(llrp.simple(Msg.ENABLE_EVENTS_AND_REPORTS, 3), 0)
    return reader


def test_the_reader_starts_each_attempt_on_its_own_clock_however_late_its_loop_runs():
    asked = []

    def air(start_us: int, stop_us: int) -> list:
        asked.append((start_us, stop_us))
        return [bumper_read(TAG, start_us)] if len(asked) == 2 else []  # the second attempt reads the tag

    reader = configured_reader(air)
    spec = llrp.attempt_rospec(20, (1,), duration_ms=25, period_ms=40, first_start_utc_us=1_000_000)
    out = reader.handle(llrp.add_rospec(4, spec), 500_000)
    out += reader.handle(llrp.simple(Msg.ENABLE_ROSPEC, 5, 20), 500_000)
    assert reader.next_timer_us() == 1_000_000
    assert reader.advance(990_000, []) == []  # not due yet
    events, reads = frames_of(reader.advance(1_090_000, []))  # the loop wakes 90 ms late
    # three attempts ran, each from its own start for exactly its duration, in order
    assert asked == [(1_000_000, 1_025_000), (1_040_000, 1_065_000), (1_080_000, 1_105_000)]
    assert events == [
        (0, 20, 1_000_000),
        (1, 20, 1_025_000),
        (0, 20, 1_040_000),
        (1, 20, 1_065_000),
        (0, 20, 1_080_000),
    ]
    assert [(r.epc, r.first_seen_us) for r in reads] == [(TAG, 1_040_000)]
    assert reader.timed_runs == 3 and reader.timed_runs_cut == 0
    # a DELETE during an attempt that would read ends it, and what it would have read is lost
    asked.clear()
    reader.air = lambda start, stop: [bumper_read(OTHER, start)]
    events, reads = frames_of(
        reader.advance(1_120_000, []) + reader.handle(llrp.simple(Msg.DELETE_ROSPEC, 6, 20), 1_130_000)
    )
    assert reads == [] and reader.timed_runs_cut == 1 and 20 not in reader.rospecs
    assert (1, 20, 1_105_000) in events and (0, 20, 1_120_000) in events and (1, 20, 1_130_000) in events


def test_a_one_shot_plan_in_the_past_runs_at_once_and_a_periodic_one_at_its_next_slot():
    reader = configured_reader(lambda start, stop: [])
    reader.handle(llrp.add_rospec(4, llrp.attempt_rospec(20, (1,), 25, 0, 1_000_000)), 0)
    reader.handle(llrp.simple(Msg.ENABLE_ROSPEC, 5, 20), 1_200_000)
    assert reader.rospecs[20].next_start_us == 1_200_000
    reader.handle(llrp.simple(Msg.DELETE_ROSPEC, 6, 20), 1_200_000)
    reader.handle(llrp.add_rospec(7, llrp.attempt_rospec(20, (1,), 25, 100, 1_000_000)), 0)
    reader.handle(llrp.simple(Msg.ENABLE_ROSPEC, 8, 20), 1_250_000)
    assert reader.rospecs[20].next_start_us == 1_300_000


def bumper_core() -> ReaderGatewayCore:
    binding = ReaderBinding("veh1-bumper", "vehicle", "veh1", tuple(902.75e6 + 0.5e6 * i for i in range(50)))
    return ReaderGatewayCore(readers={"veh1-bumper": binding}, attempt_duration_s=0.025)


def command(**kw) -> ReadCommand:
    base = dict(vehicle_id="veh1", time_s=10.0, reading=True, attempt_spacing_m=1.2)
    base.update(kw)
    return ReadCommand(**base)


def test_read_commands_become_plans_on_the_readers_clock():
    core = bumper_core()
    assert core.plan_for(command(reading=False)) == ("veh1-bumper", AttemptPlan(False))
    search = core.plan_for(command(attempt_period_s=0.064))
    assert search == ("veh1-bumper", AttemptPlan(True, 25, 64))
    planned = core.plan_for(command(attempt_times_s=[10.5, 10.564, 10.628], target_epc=TAG))
    assert planned == ("veh1-bumper", AttemptPlan(True, 25, 64, 10_500_000, 3, TAG))
    # spacing shorter than an attempt: back to back, never overlapping
    tight = core.plan_for(command(attempt_times_s=[10.5, 10.51], target_epc=TAG))
    assert tight is not None and tight[1].period_ms == 25
    # not ours, the key of another vehicle, a plan for the tag just read, a plan of times past
    assert core.plan_for(command(vehicle_id="veh9")) is None
    assert core.plan_for(command(), key_vehicle="veh2") is None
    core.attempt("veh1-bumper", 10_300_000, 10_325_000, [TAG], None)
    assert core.plan_for(command(attempt_times_s=[10.5], target_epc=TAG)) is None
    assert core.plan_for(command(attempt_times_s=[9.0], target_epc=OTHER)) is None
    assert core.rejected == {"unknown_vehicle": 1, "vehicle_mismatch": 1, "stale_or_far_plan": 1}


def test_a_search_resent_with_a_new_period_keeps_its_phase():
    # a vehicle pulling away re-sends its search as its speed grows: the next attempt comes one
    # new period after the last one, not at once (each re-sent search used to start with one)
    core = bumper_core()
    core.attempt("veh1-bumper", 30_290_000, 30_315_000, [], None)
    _, search = core.plan_for(command(attempt_period_s=2.0))
    assert search == AttemptPlan(True, 25, 2000, 32_290_000)
    running = AttemptPlan(True, 25, 2040, 32_330_000)
    assert search.continues(running)  # a 2 % change of period: the running search stays
    assert not AttemptPlan(True, 25, 1500, 31_790_000).continues(running)


def test_a_replan_that_only_drops_attempts_already_due_keeps_the_running_plan():
    running = AttemptPlan(True, 25, 64, 10_500_000, 3, TAG)
    assert AttemptPlan(True, 25, 64, 10_502_000, 3, TAG).continues(running)  # 2 ms of drift
    assert AttemptPlan(True, 25, 64, 10_564_000, 2, TAG).continues(running)  # the first is due
    assert AttemptPlan(True, 25, 0, 10_629_000, 1, TAG).continues(running)  # the last one left
    assert not AttemptPlan(True, 25, 64, 10_520_000, 3, TAG).continues(running)  # moved 20 ms
    assert not AttemptPlan(True, 25, 64, 10_500_000, 4, TAG).continues(running)  # one more attempt
    assert not AttemptPlan(True, 25, 64, 10_500_000, 3, OTHER).continues(running)
    assert not AttemptPlan(False).continues(running)


def test_attempts_are_published_for_the_vehicle_on_the_common_time_base():
    core = bumper_core()
    plan = AttemptPlan(True, 25, 64, 10_500_000, 3, TAG)
    (output,) = core.attempt("veh1-bumper", 10_500_000, 10_525_000, [TAG.upper()], plan)
    assert output.topic == "read_attempt" and output.fields == {"vehicle": "veh1"}
    attempt = output.message
    assert (attempt.time_s, attempt.duration_s, attempt.epcs, attempt.planned) == (10.5, 0.025, [TAG], True)
    (failed,) = core.attempt("veh1-bumper", 10_564_000, 10_589_000, [], plan)
    assert failed.message.epcs == []
    assert core.diagnostics()["bumper_attempts"] == 2 and core.diagnostics()["bumper_attempts_read"] == 1


def _bumper_session(port: int, air, steps) -> tuple[list, list, LLRPClient]:
    """A gateway client on an emulated bumper reader over TCP: once connected, ``steps(client)``
    (a coroutine) gives it plans; returns the attempts it reported, its reads and the client."""

    async def scenario():
        server = await serve("127.0.0.1", port, QueueTagSource(), reader_factory=lambda: EmulatedReader(air=air))
        attempts: list[tuple[int, int, list[str], AttemptPlan | None]] = []
        reads: list = []
        client = LLRPClient(
            ClientConfig("127.0.0.1", port, antennas=(1,), report_every_n=1, timed_attempts=True),
            lambda batch, host_time: reads.extend(batch),
            on_attempt=lambda *attempt: attempts.append(attempt),
        )
        stop = asyncio.Event()
        task = asyncio.create_task(client.run(stop))
        try:
            deadline = time.monotonic() + 5
            while not client.stats.connected and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            await steps(client)
        finally:
            stop.set()
            await asyncio.wait_for(task, 5)
            server.kill()
        return attempts, reads, client

    return asyncio.run(scenario())


def test_the_client_carries_the_readers_time_forward_at_the_readers_own_clock_rate(monkeypatch):
    """An emulated reader keeps simulated time (2x in the sim profile). The guard against replacing
    a ROSpec just before its attempt needs the reader's time now, from its last events: carried
    forward at 1x, a second after the last event it was half a second behind, and a plan was
    replaced as its attempt came due. A real reader's clock keeps 1x, and the estimate is as before."""
    from rfidnav.services.reader_gateway import llrp_client

    host = [100.0]
    monkeypatch.setattr(llrp_client.time, "time", lambda: host[0])
    for rate in (2.0, 1.0):
        client = LLRPClient(ClientConfig("127.0.0.1", 1, timed_attempts=True), lambda batch, t: None)
        reader_us = 5_000_000
        for _ in range(6):  # an attempt's start and end events, 0.2 s of host time apart
            client._on_rospec_event(reader_us, 0, client.config.rospec_id)
            host[0] += 0.2
            reader_us += int(0.2e6 * rate)
        host[0] += 1.0  # a second with no event
        expected = reader_us - int(0.2e6 * rate) + int(1.2e6 * rate)
        assert abs(client._reader_now_us() - expected) < 2_000, rate
        host[0] = 100.0


def first_start_in(params) -> int | None:
    """The UTC first start anywhere in a ROSpec's parameter tree (None: none)."""
    for param in params:
        if getattr(param, "type", None) == P.UTC_TIMESTAMP:
            return param.fields[0]
        found = first_start_in(getattr(param, "children", ()))
        if found is not None:
            return found
    return None


def test_a_plan_replaced_while_its_rospec_is_being_deleted_is_never_added_again():
    """Each request the planner awaits lets a new plan or a read in. The target of plan A is
    read, the planner deletes A's ROSpec, and plan B comes while the DELETE is under way: B goes
    to the reader, not A (A re-added, with its first start in the past and its count no longer
    watched, ran its periodic ROSpec on: the demo's runaway attempts)."""
    first = 1_000_000_000
    a = AttemptPlan(True, 25, 59, first, 2, TAG)
    b = AttemptPlan(True, 25, 60, first + 400_000, 2, OTHER)
    client = LLRPClient(ClientConfig("127.0.0.1", 1, timed_attempts=True), lambda batch, t: None)
    sent: list[tuple[int, int | None]] = []  # (message type, first start of an added ROSpec)

    async def fake_request(message, optional=False):
        added = None
        if message.type == Msg.ADD_ROSPEC:
            added = first_start_in(message.params)
        sent.append((message.type, added))
        await asyncio.sleep(0)
        if message.type == Msg.DELETE_ROSPEC and len(sent) == 3:
            client.set_plan(b)  # the scheduler's next plan, while A's ROSpec is being deleted
        return llrp.simple(Msg.DELETE_ROSPEC_RESPONSE, message.id)

    async def scenario():
        client._request = fake_request
        client._plan_wake = asyncio.Event()
        planner = asyncio.create_task(client._carry_out_plans())
        client.set_plan(a)
        await asyncio.sleep(0.01)
        client._open_attempt = (first, [], a)
        client._deliver([bumper_read(TAG, first)], 0.0)  # A's target read: A is done
        client._open_attempt = None
        await asyncio.sleep(0.01)
        planner.cancel()

    asyncio.run(scenario())
    assert sent == [
        (Msg.ADD_ROSPEC, first),
        (Msg.ENABLE_ROSPEC, None),
        (Msg.DELETE_ROSPEC, None),
        (Msg.ADD_ROSPEC, first + 400_000),
        (Msg.ENABLE_ROSPEC, None),
    ]
    assert client._applied is b


def test_a_plan_for_the_tag_just_read_is_moot_and_a_plan_for_another_tag_is_not():
    """A scheduler re-plans on every speed report, so a plan for the target can be sent after
    the reader read it and before the scheduler heard: dropped (counted), the reader stays free."""
    client = LLRPClient(ClientConfig("127.0.0.1", 1, timed_attempts=True), lambda batch, t: None)
    client.set_plan(AttemptPlan(True, 25, 59, 1_000_000, 2, TAG))
    client._open_attempt = (1_000_000, [], client._plan)
    client._deliver([bumper_read(TAG, 1_000_000)], 0.0)
    resent = AttemptPlan(True, 25, 0, 1_027_000, 1, TAG)  # off the first plan's grid
    client.set_plan(resent)
    assert client._plan_done and client._plan is not resent and client.stats.moot_plans == 1
    following = AttemptPlan(True, 25, 60, 1_400_000, 2, OTHER)
    client.set_plan(following)
    assert client._plan is following and not client._plan_done and client.stats.moot_plans == 1


def test_the_replace_guard_covers_the_slowest_recent_replacement_in_reader_time(monkeypatch):
    """No plan replaces the reader's ROSpec within the guard before its next attempt: at least
    15 ms, and the slowest of the recent replacements (DELETE to ENABLE, wall time) times the
    reader's clock rate and a margin. (Fixed at 15 ms, a replacement 31 ms of the emulated
    reader's 2x time before an attempt landed after it, and the attempt was lost.)"""
    from rfidnav.services.reader_gateway import llrp_client

    host = [100.0]
    monkeypatch.setattr(llrp_client.time, "time", lambda: host[0])
    client = LLRPClient(ClientConfig("127.0.0.1", 1, timed_attempts=True), lambda batch, t: None)
    assert client.replace_guard_us() == llrp_client.REPLACE_GUARD_US
    reader_us = 5_000_000
    for _ in range(6):  # events at a 2x reader clock
        client._on_rospec_event(reader_us, 0, client.config.rospec_id)
        host[0] += 0.2
        reader_us += 400_000
    client._replace_s.extend([0.004, 0.020, 0.008])
    assert client.replace_guard_us() == pytest.approx(llrp_client.REPLACE_GUARD_MARGIN * 0.020e6 * 2.0)


def test_a_gateway_client_runs_a_plan_on_an_emulated_bumper_reader_over_tcp(unused_port):
    """The plan's attempts start at the planned reader times to the microsecond; the attempt that
    reads the target ends the plan, so the rest never run."""
    starts: list[int] = []
    given: list[AttemptPlan] = []

    def air(start_us: int, stop_us: int) -> list:
        starts.append(start_us)
        return [bumper_read(TAG, start_us)] if len(starts) == 2 else []

    async def steps(client: LLRPClient) -> None:
        given.append(AttemptPlan(True, 25, 150, int(time.time() * 1e6) + 300_000, 4, TAG))
        client.set_plan(given[0])
        await asyncio.sleep(1.2)

    attempts, reads, client = _bumper_session(unused_port, air, steps)
    plan = given[0]
    first = plan.first_start_us
    assert first is not None and starts == [first, first + 150_000]
    assert [(a[0], a[1], a[2]) for a in attempts] == [
        (first, first + 25_000, []),
        (first + 150_000, first + 175_000, [TAG]),
    ]
    assert all(a[3] == plan for a in attempts)
    assert [r.epc for r in reads] == [TAG]
    assert client.stats.attempts == 2 and client.stats.attempts_read == 1 and client.stats.plans_applied == 1
    assert client.stats.attempts_cut_by_new_plan == client.stats.attempts_cut_by_plan_done == 0


def test_an_attempt_cut_short_by_a_new_plan_is_counted(unused_port):
    """The replace guard waits at most 0.2 s for an attempt under way: a new plan then deletes
    the ROSpec and the attempt ends early, which health counts by what the DELETE was for."""
    firsts: list[int] = []

    async def steps(client: LLRPClient) -> None:
        firsts.append(int(time.time() * 1e6) + 200_000)
        client.set_plan(AttemptPlan(True, 800, 2000, firsts[0], 1, TAG))  # one 0.8 s attempt
        await asyncio.sleep(0.35)  # under way
        client.set_plan(AttemptPlan(True, 25, 150, int(time.time() * 1e6) + 2_000_000, 1, TAG))
        await asyncio.sleep(0.8)

    attempts, _, client = _bumper_session(unused_port, lambda start_us, stop_us: [], steps)
    assert len(attempts) == 1 and attempts[0][0] == firsts[0] and attempts[0][1] - firsts[0] < 700_000
    assert client.stats.attempts_cut_by_new_plan == 1 and client.stats.attempts_cut_by_plan_done == 0


@pytest.mark.parametrize("speed_mps", [10.0, 30.0])
def test_lane_positioning_keeps_its_target_until_the_last_attempt_has_ended(site, speed_mps):
    """A plan for the next tag replaces the reader's ROSpec, which would cut the attempt under way."""
    core = LanePositioningCore(site=site, vehicles={"veh1"})
    first_tag = [t for t in road_tag_map(site) if t.lane == 0][20]
    targets = []
    for step in range(300):
        t = step * 0.01
        odometry = VehicleOdometry(vehicle_id="veh1", time_s=t, speed_mps=speed_mps, speed_sigma_mps=0.05)
        outputs = core.handle("odometry", {"vehicle": "veh1"}, odometry)
        if step == 5:  # the vehicle learns where it is from a road tag
            read = tag_read(t, reader_id="veh1-bumper", epc=first_tag.epc, peak_rssi_dbm=-48)
            outputs += core.handle("bumper_tag_read", {"vehicle": "veh1"}, read)
        targets += [
            (t, o.message.target_epc, list(o.message.attempt_times_s))
            for o in outputs
            if o.topic == "read_command" and o.message.target_epc is not None
        ]
    assert len({epc for _, epc, _ in targets}) >= 3
    duration = site.bumper_reader.attempt_time_s
    for (_, epc, times), (t_next, next_epc, _) in zip(targets, targets[1:]):
        assert times  # a command never names a target without attempts
        if next_epc != epc:
            assert t_next >= times[-1] + duration - 1e-9


def test_a_failed_attempt_is_retried_within_the_papers_spacing(site):
    """After a failed attempt at a tag the next one at it comes D' of road on at the latest,
    where the paper's spacing makes the two success strips overlap: the posterior alone may wait
    for a 99 % attempt that one failure cannot give (live, a tag 4 cm short of the front edge
    passed the whole strip before a retry 2.3 m on)."""
    from rfidnav.schemas.messages import ReadAttempt
    from rfidnav.services.lane_positioning.core import success_strip

    speed = 10.0
    core = LanePositioningCore(site=site, vehicles={"veh1"})
    tags = [t for t in road_tag_map(site) if t.lane == 0]
    for step in range(10):
        odometry = VehicleOdometry(vehicle_id="veh1", time_s=step * 0.01, speed_mps=speed, speed_sigma_mps=0.05)
        core.handle("odometry", {"vehicle": "veh1"}, odometry)
    placed = ReadAttempt(
        vehicle_id="veh1", reader_id="veh1-bumper", time_s=0.06, duration_s=site.bumper_reader.attempt_time_s,
        epcs=[tags[20].epc], planned=False,
    )  # fmt: skip
    core.handle("read_attempt", {"vehicle": "veh1"}, placed)
    state = core._state["veh1"]
    assert state.posterior is not None and state.s_m is not None
    target = tags[21]
    _, front, _ = site.bumper_reader.read_area
    l_success, _ = success_strip(site, speed)

    def first_attempt() -> float:
        offsets = core._bayes_offsets(state, target.epc, target.s_m, 1, l_success, speed)
        assert offsets is not None
        return float(offsets[0])

    # a posterior that puts the vehicle well behind its estimate: its first sure attempt is late
    state.posterior.shift(-1.0)
    unsure = first_attempt()
    # an attempt at the target failed just now, at offset ...
    failed = (state.s_m - target.s_m) + front
    state.last_failure = (target.epc, state.odometer_m)
    assert unsure > failed + 0.9 * l_success  # (the posterior alone would wait past D')
    assert first_attempt() <= failed + 0.9 * l_success + 1e-9
