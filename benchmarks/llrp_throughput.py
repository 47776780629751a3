"""Reader-gateway throughput: LLRP bytes over TCP -> decode -> TagRead -> zenoh, end to end.

    python -m rfidnav.benchmarks.llrp_throughput [--offered 30000] [--seconds 10]

Three processes on this machine: an emulated reader flooding RO_ACCESS_REPORTs
(`rfidnav sim reader --flood`), the real reader-gateway service connected to it over LLRP, and
this process, a zenoh router that counts the TagRead messages it receives. The same-process
baseline decodes and converts the same reports without any I/O, for the ratio.
"""

from __future__ import annotations

import argparse
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rfidnav.services.shell.bus import ZenohSettings, open_session


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def batched_site(directory: Path, every_n: int = 64) -> Path:
    """The demo site with its RSU readers batching ``every_n`` reads per report: a flood of
    thousands of reads a second is what batching is for (the default, 1, is for latency)."""
    from rfidnav.schemas.site import load_site

    source = Path(__file__).resolve().parents[1] / "deploy" / "sites" / "demo.toml"
    text = source.read_text()
    batched = re.sub(r"reader = \{", f"reader = {{ report_every_n = {every_n},", text)
    load_site(_write(directory / "site.toml", batched))  # still a valid site
    return directory / "site.toml"


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def report_frames(reports_per_frame: int, count: int = 1) -> list[bytes]:
    """RO_ACCESS_REPORTs as the emulator floods them: per tag report phase, RSSI, Doppler, channel
    and 8 user-memory words from an AccessSpec."""
    from rfidnav.services.reader_gateway import llrp
    from rfidnav.sim.reader_emulator import FloodSource

    source = FloodSource(1e6)
    source.take(0)
    out = []
    for i in range(count):
        reads = source.take(reports_per_frame)
        out.append(llrp.ro_access_report(i + 1, [llrp.encode_tag_report(r, access_spec_id=15) for r in reads]))
    return out


def baseline(reports_per_frame: int = 64, frames: int = 300) -> float:
    from rfidnav.schemas.rf_bands import FCC_HOP_TABLE_HZ
    from rfidnav.services.reader_gateway import llrp
    from rfidnav.services.reader_gateway.core import ReaderBinding, ReaderGatewayCore
    from rfidnav.services.shell.bus import encode

    frame = report_frames(reports_per_frame)[0]
    core = ReaderGatewayCore(readers={"r": ReaderBinding("r", "rsu", "rsu1", FCC_HOP_TABLE_HZ)})
    started = time.perf_counter()
    for _ in range(frames):
        for output in core.convert("r", llrp.parse_tag_reports(frame), 0.0):
            encode(output.message)
    return frames * reports_per_frame / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--offered", type=float, default=30000.0, help="reads/s the emulator sends")
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args()
    llrp_base, zenoh_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    count = [0]
    with tempfile.TemporaryDirectory() as tmp, open_session(ZenohSettings(mode="router", listen=[endpoint])) as session:
        session.declare_subscriber(
            "rfidnav/v1/demo/rsu/*/antenna/*/tag_read", lambda s: count.__setitem__(0, count[0] + 1)
        )
        reader = subprocess.Popen(
            [sys.executable, "-m", "rfidnav", "sim", "reader", "--port", str(llrp_base), "--flood", str(args.offered)],
            stdout=subprocess.DEVNULL,
        )
        gateway = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rfidnav",
                "run",
                "reader_gateway",
                "--profile",
                "rsu",
                "--site",
                str(batched_site(Path(tmp))),
                "--llrp-port-base",
                str(llrp_base),
                "--connect",
                endpoint,
                "--log-level",
                "WARNING",
            ]
        )
        try:
            deadline = time.monotonic() + 30
            while count[0] == 0 and time.monotonic() < deadline:
                time.sleep(0.1)
            time.sleep(1.0)  # let it settle
            start_count, started = count[0], time.monotonic()
            time.sleep(args.seconds)
            rate = (count[0] - start_count) / (time.monotonic() - started)
        finally:
            for p in (gateway, reader):
                p.terminate()
            for p in (gateway, reader):
                p.wait(timeout=10)
    base = baseline()
    print("| measure | reads/s |")
    print("| --- | --- |")
    print(f"| offered by the emulator | {args.offered:.0f} |")
    print(f"| received over zenoh from the gateway (end to end) | {rate:.0f} |")
    print(f"| baseline: decode + convert + JSON in one process, no I/O | {base:.0f} |")
    print(f"| ratio end-to-end / baseline | {rate / base:.2f} |")


if __name__ == "__main__":
    main()
