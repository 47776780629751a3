"""Zenoh shell of vehicle_io, the vehicle host's hardware: ``rfidnav run vehicle_io --profile vehicle``.

Two optional halves, each on its own thread so a slow bus or chip never stalls the other:
- a speed source publishing ``odometry``: the vehicle's CAN bus (python-can; any interface it
  supports, ``virtual`` for tests) decoded with the DBC, or GNSS NMEA from gpsd (its raw NMEA
  stream on TCP) or from a recorded NMEA file replayed at its own pace;
- a tag writer making ``tag_memory_write``s in the vehicle's EM4325 over SPI (``em4325``), or in
  a byte-level model of the chip (``model``: no hardware, same driver and framing).
"""

from __future__ import annotations

import argparse
import queue
import socket
import sys
import threading
import time
from pathlib import Path

from rfidnav.services.common.core import Output
from rfidnav.services.registry import SERVICES, VehicleIoOptions, service_options
from rfidnav.services.shell.cli import add_service_arguments, context_from_args
from rfidnav.services.shell.service import ServiceShell, log
from rfidnav.services.vehicle_io.core import TagWriterCore
from rfidnav.services.vehicle_io.em4325 import Em4325, Em4325Model, MemoryMap, SpidevTransport, new_access_password
from rfidnav.services.vehicle_io.odometry import CanSpeedDecoder, NmeaSpeedDecoder, SpeedSource


class VehicleIoCore(TagWriterCore):
    """The tag writer's core plus the speed source's counters, for one health message."""

    speed: SpeedSource | None = None

    def diagnostics(self) -> dict[str, float | int | str]:
        out = super().diagnostics()
        if self.speed is not None:
            out.update(self.speed.diagnostics())
        return out


def open_tag(options: VehicleIoOptions) -> Em4325 | None:
    memory = MemoryMap(user_word0=options.user_word0, user_words=options.user_words)
    if options.tag_writer == "none":
        return None
    transport = (
        Em4325Model(memory_map=memory)
        if options.tag_writer == "model"
        else SpidevTransport(options.spi_bus, options.spi_device, options.spi_hz)
    )
    tag = Em4325(transport, memory)
    status = tag.request_status()  # fails loudly at start on a miswired or absent chip
    log.info("vehicle_io: EM4325 (%s) answers, status 0x%02x", options.tag_writer, status)
    if options.secure_tag:
        # No reader ever needs to write this tag: a password nobody keeps locks every RF writer out
        # (the vehicle's own SPI writes are not subject to it).
        tag.secure(new_access_password())
        log.info("vehicle_io: user memory locked against RF writes")
    return tag


def can_source(options: VehicleIoOptions, profile, vehicle_id: str, out: queue.Queue, stop: threading.Event):
    import can
    import cantools

    c = options.can
    decoder = CanSpeedDecoder(
        database=cantools.database.load_file(str(profile.resolve(c.dbc))),
        message=c.message,
        signal=c.signal,
        scale=c.scale,
        sigma_mps=c.sigma_mps,
        vehicle_id=vehicle_id,
    )

    def run() -> None:
        with can.Bus(interface=c.interface, channel=c.channel, receive_own_messages=False) as bus:
            bus.set_filters(
                [{"can_id": decoder.frame_id, "can_mask": 0x1FFFFFFF, "extended": decoder.frame_id > 0x7FF}]
            )
            while not stop.is_set():
                frame = bus.recv(timeout=0.2)
                if frame is None:
                    continue
                # socketcan stamps frames with the host's epoch time; other interfaces may not
                stamp = frame.timestamp if frame.timestamp > 1e9 else time.time()
                out.put(decoder.decode(frame.arbitration_id, bytes(frame.data), stamp))

    return decoder, run


def gnss_source(options: VehicleIoOptions, profile, vehicle_id: str, out: queue.Queue, stop: threading.Event):
    g = options.gnss
    decoder = NmeaSpeedDecoder(vehicle_id=vehicle_id, sigma_mps=g.sigma_mps)

    def lines():
        if g.nmea_file:  # a recorded stream, one sentence per line, paced like the receiver
            for line in Path(profile.resolve(g.nmea_file)).read_text().splitlines():
                if stop.wait(g.replay_period_s if line.startswith(("$GPRMC", "$GNRMC")) else 0):
                    return
                yield line
            return
        with socket.create_connection((g.gpsd_host, g.gpsd_port), timeout=5) as sock:
            sock.sendall(b'?WATCH={"enable":true,"nmea":true}\n')  # gpsd: pass the receiver's NMEA through
            sock.settimeout(0.5)
            pending = b""
            while not stop.is_set():
                try:
                    chunk = sock.recv(4096)
                except TimeoutError:
                    continue
                if not chunk:
                    return
                pending += chunk
                *complete, pending = pending.split(b"\n")
                pending = pending[-4096:]  # a peer that never sends a newline cannot grow this
                for raw in complete:
                    yield raw.decode("ascii", errors="replace")

    def run() -> None:
        while not stop.is_set():
            try:
                for line in lines():
                    if line.startswith("$"):
                        out.put(decoder.decode(line, time.time()))
                if g.nmea_file:
                    return
            except OSError as exc:
                log.warning("vehicle_io: gpsd %s:%d: %s; retrying in 1 s", g.gpsd_host, g.gpsd_port, exc)
                stop.wait(1.0)

    return decoder, run


def main(argv: list[str] | None = None) -> int:
    entry = SERVICES["vehicle_io"]
    parser = argparse.ArgumentParser(prog="rfidnav run vehicle_io", description=entry.description)
    add_service_arguments(parser)
    args = parser.parse_args(argv)
    ctx, profile = context_from_args("vehicle_io", args)
    options = service_options(profile, "vehicle_io", VehicleIoOptions)
    vehicle_id = args.vehicle or profile.profile.vehicle_id
    fleet = profile.fleet()
    if not vehicle_id or vehicle_id not in fleet:
        parser.error("vehicle_io needs the host's vehicle_id (profile or --vehicle), listed in the fleet")
    core = VehicleIoCore(vehicle_epcs={vehicle_id: fleet[vehicle_id]}, user_words=options.user_words)
    lock = threading.Lock()
    odometry: queue.Queue = queue.Queue(maxsize=1000)
    work = threading.Event()
    threads = []
    if options.odometry != "none":
        make = can_source if options.odometry == "can" else gnss_source
        core.speed, run = make(options, profile, vehicle_id, odometry, ctx.stop)
        threads.append(threading.Thread(target=run, name="speed-source", daemon=True))
    tag = open_tag(options)

    def writer() -> None:
        while not ctx.stop.is_set():
            work.wait(0.2)
            work.clear()
            while True:
                with lock:
                    write = core.take()
                if write is None or tag is None:
                    break
                started = time.monotonic()
                try:
                    tag.write_user(write.word_offset, list(write.words))
                    error = None
                except Exception as exc:  # noqa: BLE001 - a failed write is counted, the writer goes on
                    error = f"{type(exc).__name__}: {exc}"
                with lock:
                    core.completed(write, time.monotonic() - started, error)

    if tag is not None:
        threads.append(threading.Thread(target=writer, name="tag-writer", daemon=True))
    with ServiceShell(ctx, core, entry.inputs if tag is not None else ()) as shell:
        for thread in threads:
            thread.start()
        while shell.running():
            item = shell.next_input(0.02)
            while item is not None:
                with lock:
                    shell.dispatch(item)
                work.set()
                item = shell.next_input()
            published = []
            while not odometry.empty():
                reading = odometry.get_nowait()
                if reading is not None:
                    published.append(Output("odometry", {"vehicle": vehicle_id}, reading))
                    shell.last_input = reading.time_s
            shell.publish(published)
            with lock:
                if core.speed is not None:
                    for rejection in core.speed.drain_rejections():
                        core.reject(f"speed_{rejection.reason}", rejection.detail)
                shell.tick()
        ctx.stop.set()
        for thread in threads:
            thread.join(timeout=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
