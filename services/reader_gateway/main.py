"""Zenoh shell of the reader gateway: `rfidnav run reader_gateway --profile ...`.

With the LLRP link (the default) one asyncio LLRP client per reader runs in a background thread;
its reports are handed to the pure core on the main thread, which publishes them. A vehicle's
bumper reader also takes lane positioning's read commands: the core turns each into a plan on
the reader's clock, its client runs it as timed ROSpecs, and every attempt the reader ran is
published (``read_attempt``). With the "zenoh" link the simulator's air-interface messages are
consumed from the bus instead (and the simulator carries out the read commands itself).
"""

from __future__ import annotations

import argparse
import asyncio
import queue
import sys
import threading
import time

from rfidnav.schemas.messages import ReadCommand, ServiceHealth
from rfidnav.services.reader_gateway.core import ReaderGatewayCore
from rfidnav.services.reader_gateway.llrp_client import ClientConfig, LLRPClient
from rfidnav.services.registry import (
    SERVICES,
    build_core,
    input_selectors,
    reader_endpoints,
    reader_link,
    reader_settings,
)
from rfidnav.services.shell.cli import add_service_arguments, context_from_args
from rfidnav.services.shell.service import ServiceShell, log, run_message_service


def main(argv: list[str] | None = None) -> int:
    entry = SERVICES["reader_gateway"]
    parser = argparse.ArgumentParser(prog="rfidnav run reader_gateway", description=entry.description)
    add_service_arguments(parser)
    parser.add_argument("--link", choices=["llrp", "zenoh"], help="override the profile's reader link")
    parser.add_argument("--llrp-port-base", type=int, help="sim: readers on 127.0.0.1:<base + i>")
    args = parser.parse_args(argv)
    ctx, profile = context_from_args("reader_gateway", args)
    core = build_core("reader_gateway", profile, args.vehicle)
    assert isinstance(core, ReaderGatewayCore)
    if (args.link or reader_link(profile)) == "zenoh":
        run_message_service(ctx, core, entry.inputs, selectors=input_selectors("reader_gateway", profile))
        return 0
    run_llrp(
        ctx, core, reader_endpoints(profile, args.llrp_port_base, args.vehicle), reader_settings(profile, args.vehicle)
    )
    return 0


def run_llrp(
    ctx,
    core: ReaderGatewayCore,
    endpoints: dict[str, tuple[str, int, int]],
    settings: dict[str, tuple[tuple[int, ...], int, float | None]],
) -> None:
    inbox: queue.Queue = queue.Queue(maxsize=1_000_000)
    dropped = [0]
    clients: dict[str, LLRPClient] = {}
    hop_tables: queue.Queue = queue.Queue()
    attempts: queue.Queue = queue.Queue(maxsize=100_000)

    def make_client(reader_id: str, host: str, port: int, words: int) -> LLRPClient:
        def on_reports(reports: list, host_time: float) -> None:
            try:
                inbox.put_nowait((reader_id, reports, host_time))
            except queue.Full:
                dropped[0] += len(reports)

        def on_attempt(start_us: int, stop_us: int, epcs: list[str], plan) -> None:
            try:
                attempts.put_nowait((reader_id, start_us, stop_us, epcs, plan))
            except queue.Full:
                dropped[0] += 1

        antennas, every_n, power = settings.get(reader_id, ((0,), 64, None))
        return LLRPClient(
            ClientConfig(
                host=host,
                port=port,
                antennas=antennas,
                user_memory_words=words,
                report_every_n=every_n,
                tx_power_dbm=power,
                timed_attempts=core.readers[reader_id].kind == "vehicle",
            ),
            on_reports,
            lambda table: hop_tables.put((reader_id, table)),
            on_attempt,
        )

    for reader_id, (host, port, words) in endpoints.items():
        if reader_id in core.readers:
            clients[reader_id] = make_client(reader_id, host, port, words)
    loop = asyncio.new_event_loop()
    stop_async = asyncio.Event()

    def network() -> None:
        asyncio.set_event_loop(loop)
        loop.run_until_complete(asyncio.gather(*(c.run(stop_async) for c in clients.values())))

    thread = threading.Thread(target=network, name="llrp", daemon=True)
    thread.start()

    def link_health(health: ServiceHealth) -> ServiceHealth:
        """Per reader: whether its session is up, how long since it last sent anything, and what
        went wrong; the state from those, not from a flag."""
        detail = dict(health.detail)
        now = time.monotonic()
        stale = False
        for reader_id, client in clients.items():
            stats = client.stats
            age = None if stats.last_input_at is None else now - stats.last_input_at
            stale = stale or age is None or age > client.config.silence_timeout_s
            detail[f"{reader_id}.input_age_s"] = -1.0 if age is None else round(age, 2)
            detail[f"{reader_id}.reader_errors"] = stats.reader_errors
            detail[f"{reader_id}.session_errors"] = stats.session_errors
            detail[f"{reader_id}.refusals"] = stats.refusals
            if stats.last_error:
                detail[f"{reader_id}.last_error"] = stats.last_error[:120]
            detail[f"{reader_id}.connected"] = int(stats.connected)
            detail[f"{reader_id}.reconnects"] = stats.reconnects
            detail[f"{reader_id}.decode_errors"] = stats.decode_errors
            detail[f"{reader_id}.refused_steps"] = stats.refused_steps
            detail[f"{reader_id}.last_gap_s"] = round(stats.last_gap_s, 3)
            if stats.power_index is not None:
                detail[f"{reader_id}.power_index"] = stats.power_index
            if client.config.timed_attempts:  # a bumper reader: the plans it was given and ran
                detail[f"{reader_id}.plans_applied"] = stats.plans_applied
                detail[f"{reader_id}.attempts"] = stats.attempts
                detail[f"{reader_id}.attempts_read"] = stats.attempts_read
                detail[f"{reader_id}.attempts_cut_by_new_plan"] = stats.attempts_cut_by_new_plan
                detail[f"{reader_id}.attempts_cut_by_plan_done"] = stats.attempts_cut_by_plan_done
                detail[f"{reader_id}.moot_plans"] = stats.moot_plans
                detail[f"{reader_id}.replace_guard_ms"] = round(client.replace_guard_us() / 1000, 1)
        state = health.state
        if state == "running" and (stale or not all(c.stats.connected for c in clients.values())):
            state = "degraded"
        return health.model_copy(update={"detail": detail, "state": state, "dropped": dropped[0]})

    def carry_out(fields: dict[str, str], command: ReadCommand) -> None:
        planned = core.plan_for(command, fields.get("vehicle"))
        if planned is not None and planned[0] in clients:
            loop.call_soon_threadsafe(clients[planned[0]].set_plan, planned[1])

    bumpers = any(b.kind == "vehicle" for b in core.readers.values())
    # The LLRP reports are not bus messages a recording holds, so there is nothing to journal.
    try:
        with ServiceShell(
            ctx, core, ("read_command",) if bumpers else (), journal=False, health_hook=link_health
        ) as shell:
            log.info("reader_gateway: LLRP to %s", ", ".join(f"{r}@{h}:{p}" for r, (h, p, _) in endpoints.items()))
            while shell.running():
                if not thread.is_alive():  # the LLRP loop itself ended: exit, and be restarted
                    log.error("reader_gateway: the LLRP thread ended; exiting so the launcher restarts it")
                    raise SystemExit(1)
                while not hop_tables.empty():
                    reader_id, table = hop_tables.get_nowait()
                    shell.guarded(f"{reader_id} hop table", core.set_hop_table, reader_id, table)
                item = shell.next_input() if bumpers else None
                while item is not None:  # read commands first: their attempts are due soonest
                    accepted = shell.accept(item)
                    if accepted is not None and isinstance(accepted[1], ReadCommand):
                        shell.guarded(f"{item.key} read command", carry_out, *accepted)
                    item = shell.next_input()
                while not attempts.empty():
                    reader_id, start_us, stop_us, epcs, plan = attempts.get_nowait()
                    outputs = shell.guarded(
                        f"{reader_id} attempt", core.attempt, reader_id, start_us, stop_us, epcs, plan
                    )
                    if outputs:
                        shell.publish(outputs)
                batch = []
                try:
                    batch.append(inbox.get(timeout=0.01 if bumpers else 0.05))
                    while len(batch) < 200:
                        batch.append(inbox.get_nowait())
                except queue.Empty:
                    pass
                for reader_id, reports, host_time in batch:
                    ctx.received["llrp_tag_report"] += len(reports)
                    outputs = shell.guarded(f"{reader_id} reports", core.convert, reader_id, reports, host_time)
                    if outputs is not None:
                        shell.publish(outputs)
                        shell.last_input = host_time
                shell.tick()
    finally:
        loop.call_soon_threadsafe(stop_async.set)
        thread.join(timeout=2.0)


if __name__ == "__main__":
    sys.exit(main())
