"""Zenoh shell of the recorder: every logged topic of the site into MCAP files.

Writes ``NAME.mcap.part`` and renames it to ``NAME.mcap`` when finished, so a file with the final
name always has its summary and footer; a leftover ``.part`` from a crash stays readable by
mcap's non-seeking reader up to the last flushed chunk (flushed once a second).

A recording rotates by size and age (``NAME.mcap``, then ``NAME.001.mcap``, ...), and when the
disk's free space falls below the profile's ``min_free_mb`` the open file is finished and
recording stops, with one clear error, before the disk is full; the service keeps running (and
says ``degraded`` in its health) so that nothing else on the host is disturbed.
"""

from __future__ import annotations

import argparse
import os
import queue
import shutil
import sys
import time
from pathlib import Path
from typing import IO

import zenoh

from rfidnav.schemas.topics import ROOT, VERSION, topic
from rfidnav.services.recorder.core import McapRecorder
from rfidnav.services.registry import RecorderOptions, service_options
from rfidnav.services.shell.cli import add_service_arguments, context_from_args
from rfidnav.services.shell.service import ServiceShell, log

FLUSH_PERIOD_S = 1.0
QUEUE_CAPACITY = 200_000  # samples waiting for the writer; beyond it they are counted as dropped


class Segments:
    """The recording's files, one open at a time: ``NAME.mcap``, ``NAME.001.mcap``, ..."""

    def __init__(self, out: Path, metadata: dict[str, dict[str, str]], options: RecorderOptions):
        self.out, self.metadata, self.options = out, metadata, options
        self.index = 0
        self.finished: list[Path] = []
        self.stopped_for_disk = False
        self._stream: IO[bytes] | None = None
        self.recorder: McapRecorder | None = None
        self._opened = 0.0

    def path(self) -> Path:
        return self.out if self.index == 0 else self.out.with_name(f"{self.out.stem}.{self.index:03d}{self.out.suffix}")

    def open(self) -> McapRecorder:
        partial = self.path().with_name(self.path().name + ".part")
        self._stream = open(partial, "wb")
        self.recorder = McapRecorder(stream=self._stream, metadata=self.metadata)
        self._opened = time.monotonic()
        return self.recorder

    def close(self) -> None:
        if self.recorder is None or self._stream is None:
            return
        self.recorder.finish()
        self._stream.close()
        final = self.path()
        os.replace(final.with_name(final.name + ".part"), final)
        self.finished.append(final)
        log.info("recorder finished %s (%d messages)", final, sum(self.recorder.messages.values()))
        self.recorder, self._stream = None, None

    def housekeeping(self) -> None:
        """Once a second: flush, rotate by size or age, stop before the disk is full."""
        if self.recorder is None:
            return
        self.recorder.flush()
        free_mb = shutil.disk_usage(self.out.parent).free / 2**20
        if free_mb < self.options.min_free_mb:
            log.error(
                "recorder: only %.0f MB free on %s (min_free_mb %.0f): recording ends here, cleanly; "
                "free space and restart to record again",
                free_mb,
                self.out.parent,
                self.options.min_free_mb,
            )
            self.close()
            self.stopped_for_disk = True
            return
        size_mb = self.path().with_name(self.path().name + ".part").stat().st_size / 2**20
        if size_mb >= self.options.max_file_mb or time.monotonic() - self._opened >= self.options.max_file_age_s:
            self.close()
            self.index += 1
            self.open()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rfidnav run recorder", description="record the bus to MCAP")
    add_service_arguments(parser)
    parser.add_argument("--out", help="output file (default: <runs_dir>/<UTC time>.mcap)")
    args = parser.parse_args(argv)
    ctx, profile = context_from_args("recorder", args)
    options = service_options(profile, "recorder", RecorderOptions)
    out = Path(args.out) if args.out else (profile.runs_path() / time.strftime("%Y%m%dT%H%M%SZ.mcap", time.gmtime()))
    out.parent.mkdir(parents=True, exist_ok=True)
    metadata = {
        "rfidnav": {"profile": profile.profile.profile, "site_id": profile.site.site_id},
        "site": {"path": str(profile.site_path), "toml": profile.site_path.read_text()},
    }
    if profile.scenario_path:
        metadata["scenario"] = {"path": str(profile.scenario_path), "toml": profile.scenario_path.read_text()}
    samples: queue.Queue = queue.Queue(maxsize=QUEUE_CAPACITY)
    segments = Segments(out, metadata, options)
    recorder = segments.open()
    dropped = {"queue_full": 0}

    def with_recorder_state(health):
        state = "degraded" if segments.stopped_for_disk else health.state
        detail = {**health.detail, "files": len(segments.finished) + (segments.recorder is not None)}
        if segments.stopped_for_disk:
            detail["stopped"] = "low disk space"
        return health.model_copy(update={"state": state, "detail": detail, "dropped": dropped["queue_full"]})

    # What the recorder writes is the recording itself: no input journal of it.
    with ServiceShell(ctx, recorder, journal=False, health_hook=with_recorder_state) as shell:

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                samples.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
            except queue.Full:
                dropped["queue_full"] += 1

        def record(key: str, payload: bytes, received_ns: int) -> None:
            if segments.recorder is not None:
                shell.guarded(key, segments.recorder.record, key, payload, received_ns)

        selectors = (
            [topic(name).selector(site=ctx.site_id) for name in options.topics]
            if options.topics is not None
            else [f"{ROOT}/{VERSION}/{ctx.site_id}/**"]
        )
        subscribers = [shell.session.declare_subscriber(selector, on_sample) for selector in selectors]
        log.info("recorder writing %s", out)
        next_flush = time.monotonic()
        try:
            while shell.running():
                try:
                    key, payload, received_ns = samples.get(timeout=0.05)
                    ctx.received["all"] += 1
                    record(key, payload, received_ns)
                except queue.Empty:
                    pass
                if time.monotonic() >= next_flush:
                    next_flush = time.monotonic() + FLUSH_PERIOD_S
                    shell.guarded("housekeeping", segments.housekeeping)
                    if segments.recorder is not None:
                        shell.core = segments.recorder  # rejections and health follow the open file
                shell.tick()
        finally:
            for subscriber in subscribers:
                subscriber.undeclare()
            while True:  # what already arrived still belongs in the file
                try:
                    key, payload, received_ns = samples.get_nowait()
                except queue.Empty:
                    break
                record(key, payload, received_ns)
    segments.close()
    for path in segments.finished:
        print(path, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
