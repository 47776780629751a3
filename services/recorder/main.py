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

import zenoh

from rfidnav.schemas.topics import ROOT, VERSION
from rfidnav.services.recorder.core import McapRecorder
from rfidnav.services.shell.cli import add_service_arguments, context_from_args
from rfidnav.services.shell.service import ServiceShell, log

FLUSH_PERIOD_S = 1.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rfidnav run recorder", description="record the bus to MCAP")
    add_service_arguments(parser)
    parser.add_argument("--out", help="output file (default: <runs_dir>/<UTC time>.mcap)")
    args = parser.parse_args(argv)
    ctx, profile = context_from_args("recorder", args)
    out = Path(args.out) if args.out else (profile.runs_path() / time.strftime("%Y%m%dT%H%M%SZ.mcap", time.gmtime()))
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".part")
    metadata = {
        "rfidnav": {"profile": profile.profile.profile, "site_id": profile.site.site_id},
        "site": {"path": str(profile.site_path), "toml": profile.site_path.read_text()},
    }
    if profile.scenario_path:
        metadata["scenario"] = {"path": str(profile.scenario_path), "toml": profile.scenario_path.read_text()}
    samples: queue.Queue = queue.Queue()

    with open(partial, "wb") as stream:
        recorder = McapRecorder(stream=stream, metadata=metadata)
        # What the recorder writes is the recording itself: no input journal of it.
        with ServiceShell(ctx, recorder, journal=False) as shell:

            def on_sample(sample: zenoh.Sample) -> None:
                samples.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

            subscriber = shell.session.declare_subscriber(f"{ROOT}/{VERSION}/{ctx.site_id}/**", on_sample)
            log.info("recorder writing %s", out)
            next_flush = time.monotonic()
            try:
                while shell.running():
                    try:
                        key, payload, received_ns = samples.get(timeout=0.05)
                        ctx.received["all"] += 1
                        shell.guarded(key, recorder.record, key, payload, received_ns)
                    except queue.Empty:
                        pass
                    if time.monotonic() >= next_flush:
                        next_flush = time.monotonic() + FLUSH_PERIOD_S
                        shell.guarded("flush", recorder.flush)
                    shell.tick()
            finally:
                subscriber.undeclare()
                while True:  # what already arrived still belongs in the file
                    try:
                        key, payload, received_ns = samples.get_nowait()
                    except queue.Empty:
                        break
                    shell.guarded(key, recorder.record, key, payload, received_ns)
        recorder.finish()
    os.replace(partial, out)
    log.info("recorder finished %s (%d messages)", out, sum(recorder.messages.values()))
    print(out, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
