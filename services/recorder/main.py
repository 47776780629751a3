"""Zenoh shell of the recorder: every logged topic of the site into one MCAP file.

Writes ``NAME.mcap.part`` and renames it to ``NAME.mcap`` when finished, so a file with the final
name always has its summary and footer; a leftover ``.part`` from a crash stays readable by
mcap's non-seeking reader up to the last flushed chunk (flushed once a second).
"""
from __future__ import annotations

import argparse
import os
import queue
import sys
import time
from pathlib import Path

from rfidnav.schemas.topics import ROOT, VERSION, liveliness_key
from rfidnav.services.shell.bus import Bus, open_session
from rfidnav.services.shell.cli import add_service_arguments, context_from_args
from rfidnav.services.recorder.core import McapRecorder
from rfidnav.services.shell.service import log

FLUSH_PERIOD_S = 1.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rfidnav run recorder", description="record the bus to MCAP")
    add_service_arguments(parser)
    parser.add_argument("--out", help="output file (default: <runs_dir>/<UTC time>.mcap)")
    args = parser.parse_args(argv)
    ctx, profile = context_from_args("recorder", args)
    out = Path(args.out) if args.out else (
        profile.runs_path() / time.strftime("%Y%m%dT%H%M%SZ.mcap", time.gmtime()))
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".part")
    metadata = {"rfidnav": {"profile": profile.profile.profile, "site_id": profile.site.site_id},
                "site": {"path": str(profile.site_path), "toml": profile.site_path.read_text()}}
    if profile.scenario_path:
        metadata["scenario"] = {"path": str(profile.scenario_path), "toml": profile.scenario_path.read_text()}
    samples: queue.Queue = queue.Queue()

    with open(partial, "wb") as stream, open_session(ctx.zenoh) as session:
        recorder = McapRecorder(stream=stream, metadata=metadata)
        bus = Bus(session, ctx.site_id)

        def on_sample(sample) -> None:
            samples.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

        subscriber = session.declare_subscriber(f"{ROOT}/{VERSION}/{ctx.site_id}/**", on_sample)
        token = session.liveliness().declare_token(liveliness_key(ctx.site_id, "recorder", ctx.instance))
        log.info("recorder writing %s", out)
        next_flush = next_health = time.monotonic()
        try:
            while not ctx.stop.is_set() and not ctx.parent_gone():
                try:
                    key, payload, received_ns = samples.get(timeout=0.05)
                    recorder.record(key, payload, received_ns)
                    ctx.received["all"] += 1
                except queue.Empty:
                    pass
                now = time.monotonic()
                if now >= next_flush:
                    next_flush = now + FLUSH_PERIOD_S
                    recorder.flush()
                if now >= next_health:
                    next_health = now + 1.0
                    ctx.log_rejections(recorder)
                    bus.put("health", ctx.health(recorder, bus, None, "running", None),
                            service="recorder", instance=ctx.instance)
        finally:
            subscriber.undeclare()
            token.undeclare()
            while True:  # what already arrived still belongs in the file
                try:
                    key, payload, received_ns = samples.get_nowait()
                except queue.Empty:
                    break
                recorder.record(key, payload, received_ns)
            recorder.finish()
            bus.close()
    os.replace(partial, out)
    log.info("recorder finished %s (%d messages)", out, sum(recorder.messages.values()))
    print(out, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
