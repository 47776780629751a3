"""Zenoh shell of the simulator: steps the world, paced against the wall clock.

``--speed`` is simulated seconds per wall second (0: as fast as it can). What the services send
to hardware (tag-memory writes; read commands when the readers are not LLRP) is applied between
steps. With the LLRP link every reader, the bumper readers included, is an emulated LLRP reader:
the vehicles' gateways turn read commands into the readers' own timed ROSpecs, and each attempt
asks the world, under a lock, what it reads.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from dataclasses import replace

from rfidnav.schemas.messages import SimReaderReport, SimStatus
from rfidnav.schemas.scenario import load_scenario
from rfidnav.services.common.core import CoreBase, Output
from rfidnav.services.registry import SERVICES, SimOptions, reader_endpoints, reader_link, service_options
from rfidnav.services.shell.cli import add_service_arguments, context_from_args
from rfidnav.services.shell.service import ServiceShell, log
from rfidnav.sim.world import World


class _SimCounters(CoreBase):
    def __init__(self, world: World):
        super().__init__()
        self.world = world

    def diagnostics(self) -> dict[str, float | int | str]:
        passed: dict[str, float | int | str] = {
            f"{vehicle}.bumper_tags_passed": len(epcs) for vehicle, epcs in self.world.bumper_passed_epcs.items()
        }
        return passed | {
            "sim_time_s": round(self.world.time_s, 3),
            "duration_s": self.world.scenario.duration_s,
            "reads_generated": self.world.reads_generated,
            # the bumper readers' air interface, as only the simulator can count it
            "bumper_attempts": self.world.bumper_attempts,
            "bumper_reads": self.world.bumper_reads,
            "bumper_tags_passed": self.world.bumper_tags_passed,
            "bumper_planned_attempts": self.world.bumper_planned_attempts,
            "bumper_planned_reads": self.world.bumper_planned_reads,
        }


def _stamped(output: Output, speed: float) -> Output:
    """A status gets the host clock and the pace, so that other services can map simulated
    time to wall-clock time (the world itself has no clock)."""
    if not isinstance(output.message, SimStatus):
        return output
    return replace(output, message=output.message.model_copy(update={"wall_time_s": time.time(), "speed": speed}))


class Emulators:
    """One emulated LLRP reader per simulated reader, served from a background asyncio thread.
    Reader time is the simulation clock, so reports carry sim time like the rest of the bus."""

    def __init__(self, endpoints: dict[str, tuple[str, int, int]], world: World, world_lock: threading.Lock):
        import asyncio

        from rfidnav.schemas.site import bumper_reader_id
        from rfidnav.sim.reader_emulator import EmulatedReader, EmulatorServer, QueueTagSource, serve

        bumpers = {bumper_reader_id(vehicle_id): vehicle_id for vehicle_id in world.vehicles}

        def air_of(vehicle_id: str):
            def attempt(start_us: int, stop_us: int) -> list:
                with world_lock:
                    return world.bumper_attempt(vehicle_id, start_us / 1e6, (stop_us - start_us) / 1e6)

            return attempt

        self.sources = {reader_id: QueueTagSource() for reader_id in endpoints}
        self.states: dict[str, list[EmulatedReader]] = {reader_id: [] for reader_id in endpoints}
        self.loop = asyncio.new_event_loop()
        self.ready = threading.Event()
        self.servers: list[EmulatorServer] = []

        async def start() -> None:
            for reader_id, (host, port, _) in endpoints.items():
                vehicle = bumpers.get(reader_id)
                air = None if vehicle is None else air_of(vehicle)

                def factory(states=self.states[reader_id], air=air) -> EmulatedReader:
                    states.append(EmulatedReader(air=air))
                    return states[-1]

                self.servers.append(
                    await serve(
                        host,
                        port,
                        self.sources[reader_id],
                        clock_us=lambda: int(world.time_s * 1e6),
                        reader_factory=factory,
                    )
                )
            self.ready.set()

        def run() -> None:
            asyncio.set_event_loop(self.loop)
            self.loop.run_until_complete(start())
            self.loop.run_forever()

        self.thread = threading.Thread(target=run, name="llrp-emulators", daemon=True)
        self.thread.start()
        if not self.ready.wait(10):
            raise RuntimeError("LLRP emulators did not start")
        log.info("sim: LLRP readers on %s", ", ".join(f"{r}@{h}:{p}" for r, (h, p, _) in endpoints.items()))

    def wait_until_inventorying(self, timeout_s: float) -> bool:
        """True once every reader has a client that is listening for its reports (an RSU
        reader's ROSpec runs; a bumper reader waits for its first read command)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(any(s.running is not None or s.reports_enabled for s in states) for states in self.states.values()):
                return True
            time.sleep(0.05)
        return False

    def stop(self) -> None:
        import asyncio

        for reader_id, states in self.states.items():
            offered = sum(s.reads_offered for s in states)
            reported = sum(s.reads_reported for s in states)
            attempts = sum(s.timed_runs for s in states)
            cut = sum(s.timed_runs_cut for s in states)
            log.info("sim: reader %s: %d connection(s), %d reads while connected, %d reported, %d dropped unsent%s",
                     reader_id, len(states), offered, reported, self.sources[reader_id].dropped,
                     f", {attempts} timed attempts ({cut} with a read cut short)" if attempts else "")  # fmt: skip

        async def shutdown() -> None:
            for server in self.servers:
                server.kill()  # connections see their transport go and end by themselves ...
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            _, stuck = await asyncio.wait(tasks, timeout=1.0) if tasks else (set(), set())
            for task in stuck:  # ... and what did not is cancelled
                task.cancel()
            await asyncio.gather(*stuck, return_exceptions=True)
            self.loop.stop()

        asyncio.run_coroutine_threadsafe(shutdown(), self.loop)
        self.thread.join(timeout=2)


def start_emulators(profile, port_base: int, world: World, world_lock: threading.Lock) -> Emulators:
    return Emulators(reader_endpoints(profile, port_base), world, world_lock)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rfidnav run sim", description=SERVICES["sim"].description)
    add_service_arguments(parser)
    parser.add_argument("--speed", type=float, help="simulated seconds per wall second (0 = unpaced)")
    parser.add_argument("--duration", type=float, help="override the scenario's duration (s)")
    parser.add_argument("--seed", type=int, help="override the scenario's seed")
    parser.add_argument("--start-delay", type=float, default=0.0, help="wait before the first step (s)")
    parser.add_argument("--link", choices=["llrp", "zenoh"], help="override the profile's reader link")
    parser.add_argument("--llrp-port-base", type=int, default=5084, help="emulated readers on 127.0.0.1:<base + i>")
    parser.add_argument(
        "--wait-for-readers",
        type=float,
        default=15.0,
        help="wait this long for gateways to start inventory before the first step (s)",
    )
    args = parser.parse_args(argv)
    ctx, profile = context_from_args("sim", args)
    if profile.scenario_path is None:
        parser.error("the profile names no scenario; pass --scenario")
    scenario, _ = load_scenario(profile.scenario_path)
    if args.duration:
        scenario = scenario.model_copy(update={"duration_s": args.duration})
    speed = args.speed if args.speed is not None else service_options(profile, "sim", SimOptions).speed
    over_llrp = (args.link or reader_link(profile)) == "llrp"
    world = World(profile.site, scenario, args.seed, bumper_over_llrp=over_llrp)
    world_lock = threading.Lock()  # the emulators' threads ask the world what an attempt reads
    counters = _SimCounters(world)
    emulators = start_emulators(profile, args.llrp_port_base, world, world_lock) if over_llrp else None
    # over LLRP the read commands are the vehicles' gateways' to carry out, not the world's
    inputs = tuple(t for t in SERVICES["sim"].inputs if not (over_llrp and t == "read_command"))

    try:
        with ServiceShell(ctx, counters, inputs) as shell:
            time.sleep(args.start_delay)
            if emulators is not None and not emulators.wait_until_inventorying(args.wait_for_readers):
                log.warning(
                    "sim: not every reader has an LLRP client after %.0f s; starting anyway", args.wait_for_readers
                )
            log.info("sim: scenario %s, %.0f s at %sx", scenario.name, scenario.duration_s, speed or "max")
            wall_start = time.monotonic()
            while not world.finished and shell.running():
                # what the services sent to hardware (tag-memory writes, read commands) since the last step
                item = shell.next_input()
                while item is not None:
                    accepted = shell.accept(item)
                    if accepted is not None:
                        with world_lock:
                            shell.guarded(item.key, world.apply, accepted[1])
                    item = shell.next_input()
                with world_lock:
                    outputs = world.step()
                if emulators is not None:  # the readers' air interface goes out as LLRP over TCP
                    for output in outputs:
                        if isinstance(output.message, SimReaderReport):
                            emulators.sources[output.message.reader_id].push(output.message.reports)
                    outputs = [o for o in outputs if o.topic != "sim_reader_raw"]
                shell.publish([_stamped(o, speed) for o in outputs])
                shell.last_input = world.time_s
                if speed > 0:
                    ahead = world.time_s / speed - (time.monotonic() - wall_start)
                    if ahead > 0:
                        time.sleep(ahead)
                shell.tick()
    finally:
        if emulators is not None:
            emulators.stop()
    log.info("sim finished at t=%.2f s, %d reads", world.time_s, world.reads_generated)
    return 0


if __name__ == "__main__":
    sys.exit(main())
