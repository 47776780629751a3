"""Zenoh shell of the simulator: steps the world, paced against the wall clock.

``--speed`` is simulated seconds per wall second (0: as fast as it can). What the services send
to hardware (tag-memory writes, read commands) is applied between steps.
"""
from __future__ import annotations

import argparse
import queue
import sys
import time

from pydantic import ValidationError

from schemas.topics import liveliness_key, topic
from services.common.bus import Bus, Inbox, open_session
from services.common.cli import add_service_arguments, context_from_args
from services.common.core import CoreBase
from services.common.runner import log, publish_outputs
from services.registry import SERVICES
from sim.scenario import load_scenario
from sim.world import World


class _SimCounters(CoreBase):
    def __init__(self, world: World):
        super().__init__()
        self.world = world

    def diagnostics(self) -> dict[str, float | int | str]:
        return {"sim_time_s": round(self.world.time_s, 3), "duration_s": self.world.scenario.duration_s,
                "reads_generated": self.world.reads_generated}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rfidnav run sim", description=SERVICES["sim"].description)
    add_service_arguments(parser)
    parser.add_argument("--speed", type=float, help="simulated seconds per wall second (0 = unpaced)")
    parser.add_argument("--duration", type=float, help="override the scenario's duration (s)")
    parser.add_argument("--seed", type=int, help="override the scenario's seed")
    parser.add_argument("--start-delay", type=float, default=0.0, help="wait before the first step (s)")
    args = parser.parse_args(argv)
    ctx, profile = context_from_args("sim", args)
    if profile.scenario_path is None:
        parser.error("the profile names no scenario; pass --scenario")
    scenario, _ = load_scenario(profile.scenario_path)
    if args.duration:
        scenario = scenario.model_copy(update={"duration_s": args.duration})
    speed = args.speed if args.speed is not None else float(profile.options("sim").get("speed", 1.0))
    world = World(profile.site, scenario, args.seed)
    counters = _SimCounters(world)

    with open_session(ctx.zenoh) as session:
        bus = Bus(session, ctx.site_id)
        inbox = Inbox(session)
        for name in SERVICES["sim"].inputs:
            inbox.subscribe(topic(name), topic(name).selector(site=ctx.site_id))
        token = session.liveliness().declare_token(liveliness_key(ctx.site_id, "sim", ctx.instance))
        time.sleep(args.start_delay)
        log.info("sim: scenario %s, %.0f s at %sx", scenario.name, scenario.duration_s, speed or "max")
        wall_start = time.monotonic()
        next_health = wall_start
        try:
            while not world.finished and not ctx.stop.is_set() and not ctx.parent_gone():
                while True:
                    try:
                        item = inbox.queue.get_nowait()
                    except queue.Empty:
                        break
                    ctx.received[item.topic.name] += 1
                    try:
                        world.apply(item.topic.model.model_validate_json(item.payload))
                    except ValidationError:
                        counters.reject("invalid_payload", item.key)
                publish_outputs(bus, world.step())
                now = time.monotonic()
                if speed > 0:
                    ahead = world.time_s / speed - (now - wall_start)
                    if ahead > 0:
                        time.sleep(ahead)
                if now >= next_health:
                    next_health += 1.0
                    ctx.log_rejections(counters)
                    bus.put("health", ctx.health(counters, bus, inbox, "running", world.time_s),
                            service="sim", instance=ctx.instance)
            state = "stopping"
            bus.put("health", ctx.health(counters, bus, inbox, state, world.time_s), service="sim", instance=ctx.instance)
        finally:
            inbox.close()
            token.undeclare()
            bus.close()
    log.info("sim finished at t=%.2f s, %d reads", world.time_s, world.reads_generated)
    return 0


if __name__ == "__main__":
    sys.exit(main())
