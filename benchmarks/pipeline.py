"""The roadside pipeline across processes, against bare Zenoh in the same run.

    rfidnav bench [--tags 1,10,100,500] [--rate 20] [--seconds 10] [--json]
    python -m rfidnav.benchmarks.pipeline ...   (the same)

Two parts, each printed as a table:

- **Bare zenoh-python** across processes: a client process puts TagRead-sized JSON payloads,
  with the pipeline's encoding, as fast as it can for ``--seconds``; this process (the router)
  counts what arrives. Then ping-pong between this process and another: the round trip's
  p50/p99. This is the baseline the pipeline's figures are divided by. And what one message
  costs: its publisher back to back (batched) against one every 5 ms, as a roadside service
  sends them, its subscriber for those paced ones, and a bare wake-up from a sleep, no message.
- **The pipeline**: an emulated LLRP reader (``rfidnav sim reader``, N static tags at ``--rate``
  reads/s each) -> reader gateway -> ranging -> fusion, each its own process, talking through
  this process's zenoh router. This process is the outside client: it keeps every tag_read,
  range and track with its arrival time and afterwards matches them by EPC and read time. Per
  tag count: reads/s received, ranges and tracks per read, the reads that never became a range
  (drops), read -> range and read -> track latency p50/p99/max as an outside client sees them
  (from the tag_read's arrival to the output's), and each service's CPU per read.

Figures, not assertions: nothing here passes or fails.
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from rfidnav.benchmarks.llrp_throughput import free_port
from rfidnav.supervisor import process_cpu_seconds

SERVICES_UNDER_TEST = ("reader_gateway", "ranging", "fusion")
SITE = Path(__file__).resolve().parents[1] / "deploy" / "sites" / "demo.toml"
SETTLE_S = 3.0  # after the first track, before the measured window
START_TIMEOUT_S = 60.0


def _router(endpoint: str):
    from rfidnav.services.shell.bus import ZenohSettings, open_session

    return open_session(ZenohSettings(mode="router", listen=[endpoint]))


def _client_config(endpoint: str):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def tag_read_payload() -> tuple[bytes, str]:
    from rfidnav.schemas.messages import TagRead
    from rfidnav.schemas.topics import topic
    from rfidnav.services.shell.bus import encode

    now = time.time()
    read = TagRead(
        time_s=now,
        host_time_s=now,
        reader_time_us=int(now * 1e6),
        reader_id="rsu1-reader",
        antenna_id=1,
        epc="300833b2ddd90140000e0001",
        frequency_hz=915.25e6,
        channel_index=26,
        phase_rad=2.345678,
        peak_rssi_dbm=-61.5,
        doppler_hz=-12.3,
        user_memory=[0x1234] * 8,  # the gateway reads 8 user-memory words per singulation
    )
    return encode(read), topic("rsu_tag_read").encoding


# -- bare zenoh ------------------------------------------------------------------------------


def _publisher_role(endpoint: str, seconds: float) -> None:
    import zenoh

    payload, encoding = tag_read_payload()
    with zenoh.open(_client_config(endpoint)) as session:
        publisher = session.declare_publisher(
            "bench/bare/tag_read", encoding=zenoh.Encoding(encoding), congestion_control=zenoh.CongestionControl.BLOCK
        )
        time.sleep(0.5)  # the router's subscriber is known before the first put
        sent, deadline, cpu = 0, time.monotonic() + seconds, time.process_time()
        while time.monotonic() < deadline:
            for _ in range(100):
                publisher.put(payload)
            sent += 100
        print(json.dumps({"sent": sent, "cpu_s": time.process_time() - cpu}), flush=True)


PACED_INTERVAL_S = 0.005  # 200 messages a second, one at a time


def _paced_role(endpoint: str, seconds: float) -> None:
    """What one message costs when messages come apart, as a roadside service's do (tens to
    hundreds a second, each on its own): the process's CPU, all of its threads, for a loop that
    sleeps ``PACED_INTERVAL_S`` between puts, against the same loop without the puts."""
    import zenoh

    payload, encoding = tag_read_payload()
    with zenoh.open(_client_config(endpoint)) as session:
        publisher = session.declare_publisher(
            "bench/bare/paced", encoding=zenoh.Encoding(encoding), congestion_control=zenoh.CongestionControl.BLOCK
        )
        time.sleep(0.5)
        loops = max(int(seconds / PACED_INTERVAL_S), 50)

        def cpu_per_loop(put: bool) -> float:
            cpu = time.process_time()
            for _ in range(loops):
                if put:
                    publisher.put(payload)
                time.sleep(PACED_INTERVAL_S)
            return (time.process_time() - cpu) / loops

        idle = cpu_per_loop(put=False)
        paced = cpu_per_loop(put=True)
        print(json.dumps({"wakeup_s": idle, "put_s": paced - idle, "puts": loops}), flush=True)


def _paced_sink_role(endpoint: str, seconds: float) -> None:
    """The receiving side of ``_paced_role``: this process's CPU (all threads) from the first
    paced message to the last, per message."""
    import zenoh

    first_cpu, last_cpu, received = math.nan, math.nan, 0

    def on_sample(_sample: zenoh.Sample) -> None:
        nonlocal first_cpu, last_cpu, received
        last_cpu = time.process_time()
        if received == 0:
            first_cpu = last_cpu
        received += 1

    with zenoh.open(_client_config(endpoint)) as session:
        session.declare_subscriber("bench/bare/paced", on_sample)
        print("ready", flush=True)
        time.sleep(seconds)
    print(json.dumps({"received": received, "cpu_s": last_cpu - first_cpu}), flush=True)


def _pong_role(endpoint: str, seconds: float) -> None:
    import zenoh

    with zenoh.open(_client_config(endpoint)) as session:
        reply = session.declare_publisher("bench/bare/pong", congestion_control=zenoh.CongestionControl.BLOCK)
        session.declare_subscriber("bench/bare/ping", lambda sample: reply.put(sample.payload))
        print("ready", flush=True)
        time.sleep(seconds)


@dataclass
class BareFigures:
    throughput_msgs_per_s: float
    round_trip_p50_ms: float
    round_trip_p99_ms: float
    payload_bytes: int
    # the publisher's CPU (all its threads) per message: back to back (zenoh batches them), one
    # every PACED_INTERVAL_S (each its own wake-up of zenoh's transmit thread, its own write),
    # and what one wake-up from a sleep costs the process here, with no message at all
    cpu_us_per_put_back_to_back: float = math.nan
    cpu_us_per_put_paced: float = math.nan
    cpu_us_per_wakeup: float = math.nan
    cpu_us_per_receive_paced: float = math.nan  # a subscriber's, the same paced messages


def bare_zenoh(seconds: float, pings: int = 2000) -> BareFigures:
    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    payload, _ = tag_read_payload()
    count = [0]
    with _router(endpoint) as session:
        session.declare_subscriber("bench/bare/tag_read", lambda _s: count.__setitem__(0, count[0] + 1))
        publisher = _role_process("publish", endpoint, seconds)
        try:
            deadline = time.monotonic() + 20
            while count[0] == 0 and time.monotonic() < deadline:
                time.sleep(0.01)
            first, started = count[0], time.monotonic()
            out, _ = publisher.communicate(timeout=seconds + 30)
            elapsed = time.monotonic() - started
            throughput = (count[0] - first) / max(elapsed, 1e-9)
            back_to_back = json.loads(out.strip().splitlines()[-1])
        finally:
            stop_processes([publisher])
        paced_seconds = min(seconds / 2, 1.0)  # 200 puts at 5 ms: the figure settles well before
        sink = _role_process("sink", endpoint, 2 * paced_seconds + 3.0)  # the idle loop, the paced one, set-up
        paced_process = None
        try:
            assert sink.stdout is not None and sink.stdout.readline().strip() == "ready"
            paced_process = _role_process("paced", endpoint, paced_seconds)
            out, _ = paced_process.communicate(timeout=60)
            paced = json.loads(out.strip().splitlines()[-1])
            out, _ = sink.communicate(timeout=60)
            received = json.loads(out.strip().splitlines()[-1])
        finally:
            stop_processes([sink] + ([paced_process] if paced_process else []))
        pong = _role_process("pong", endpoint, 60.0)
        try:
            assert pong.stdout is not None and pong.stdout.readline().strip() == "ready"
            arrived = threading.Event()
            session.declare_subscriber("bench/bare/pong", lambda _s: arrived.set())
            ping = session.declare_publisher("bench/bare/ping", congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.5)
            rtts = []
            for _ in range(pings):
                arrived.clear()
                sent = time.perf_counter()
                ping.put(payload)
                if arrived.wait(1.0):
                    rtts.append(time.perf_counter() - sent)
        finally:
            stop_processes([pong])
    ms = np.array(rtts) * 1e3 if rtts else np.array([np.nan])
    return BareFigures(
        throughput,
        float(np.percentile(ms, 50)),
        float(np.percentile(ms, 99)),
        len(payload),
        cpu_us_per_put_back_to_back=1e6 * back_to_back["cpu_s"] / max(back_to_back["sent"], 1),
        cpu_us_per_put_paced=1e6 * paced["put_s"],
        cpu_us_per_wakeup=1e6 * paced["wakeup_s"],
        cpu_us_per_receive_paced=1e6 * received["cpu_s"] / max(received["received"] - 1, 1),
    )


def _role_process(role: str, endpoint: str, seconds: float) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "rfidnav.benchmarks.pipeline", "--role", role, endpoint, str(seconds)],
        stdout=subprocess.PIPE,
        text=True,
    )


def stop_processes(processes: list[subprocess.Popen]) -> None:
    for p in processes:
        if p.poll() is None:
            p.terminate()
    for p in processes:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


# -- the pipeline ----------------------------------------------------------------------------


@dataclass
class PipelineFigures:
    tags: int
    offered_reads_per_s: float
    reads_per_s: float
    ranges_per_read: float
    tracks_per_read: float
    reads_without_range: float  # share of the window's reads no range came back for (within 1 s after it)
    read_to_range_ms: tuple[float, float, float]  # p50, p99, max
    read_to_track_ms: tuple[float, float, float]
    cpu_ms_per_read: dict[str, float]  # per service
    cpu_share: dict[str, float]  # of one core, per service
    # per service: resident memory (MB) sampled every SOAK_SAMPLE_S through the window (a soak)
    rss_mb: dict[str, list[float]] | None = None


def _cpu_seconds(pid: int) -> float:
    return process_cpu_seconds(pid) or 0.0


def _wait_for_port(port: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise RuntimeError(f"the reader emulator did not listen on port {port}")


def _bench_profile(directory: Path, endpoint: str) -> Path:
    """The RSU profile for rsu1 of the demo site, every tag ranged (the emulator's tags are not
    an enrolled fleet), nothing recorded."""
    path = directory / "bench.toml"
    path.write_text(
        "\n".join(
            [
                'profile = "rsu"',  # the name is the host's role
                'description = "pipeline benchmark: rsu1 of the demo site"',
                f"site = {json.dumps(str(SITE))}",
                'rsu_id = "rsu1"',
                'services = ["reader_gateway", "ranging", "fusion"]',
                f"runs_dir = {json.dumps(str(directory))}",
                "[zenoh]",
                'mode = "client"',
                f"connect = [{json.dumps(endpoint)}]",
                "[options.ranging]",
                'tags = "any"',
                "",
            ]
        )
    )
    return path


def _percentiles(values: list[float]) -> tuple[float, float, float]:
    if not values:
        return (float("nan"),) * 3
    ms = np.array(values) * 1e3
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99)), float(ms.max())


SOAK_SAMPLE_S = 10.0


def resident_mb(pid: int) -> float:
    """A process's resident memory in MB (NaN once it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def pipeline(tags: int, rate_hz: float, seconds: float, soak: bool = False) -> PipelineFigures:
    from rfidnav.schemas.topics import topic

    endpoint, llrp_port = f"tcp/127.0.0.1:{free_port()}", free_port()
    arrivals: dict[str, list[tuple[float, bytes]]] = {"read": [], "range": [], "track": []}

    def keep(kind: str):
        box = arrivals[kind]
        return lambda sample: box.append((time.monotonic(), sample.payload.to_bytes()))

    with tempfile.TemporaryDirectory() as tmp, _router(endpoint) as session:
        session.declare_subscriber(topic("rsu_tag_read").selector(site="demo"), keep("read"))
        session.declare_subscriber(topic("range").selector(site="demo"), keep("range"))
        session.declare_subscriber(topic("track").selector(site="demo"), keep("track"))
        profile = _bench_profile(Path(tmp), endpoint)
        rfidnav = [sys.executable, "-m", "rfidnav"]
        reader = subprocess.Popen(
            [*rfidnav, "sim", "reader", "--port", str(llrp_port), "--tags", str(tags), "--rate", str(rate_hz)],
            stdout=subprocess.DEVNULL,
        )
        _wait_for_port(llrp_port)  # the gateway exits (for its supervisor to restart) if no reader answers
        services = {
            name: subprocess.Popen(
                [*rfidnav, "run", name, "--profile", str(profile), "--log-level", "WARNING"]
                + (["--llrp-port-base", str(llrp_port)] if name == "reader_gateway" else [])
            )
            for name in SERVICES_UNDER_TEST
        }
        try:
            deadline = time.monotonic() + START_TIMEOUT_S
            while not arrivals["track"] and time.monotonic() < deadline:
                time.sleep(0.1)
            if not arrivals["track"]:
                raise RuntimeError(f"no track within {START_TIMEOUT_S:.0f} s ({tags} tags)")
            time.sleep(SETTLE_S)
            cpu_start = {name: _cpu_seconds(p.pid) for name, p in services.items()}
            window_start = time.monotonic()
            rss: dict[str, list[float]] = {name: [] for name in services}
            while soak and time.monotonic() - window_start < seconds:
                for name, p in services.items():
                    rss[name].append(resident_mb(p.pid))
                time.sleep(min(SOAK_SAMPLE_S, max(seconds - (time.monotonic() - window_start), 0.0)))
            if soak:
                for name, p in services.items():
                    rss[name].append(resident_mb(p.pid))
            else:
                time.sleep(seconds)
            window_end = time.monotonic()
            cpu = {name: _cpu_seconds(p.pid) - cpu_start[name] for name, p in services.items()}
            time.sleep(1.0)  # outputs of the window's last reads
        finally:
            stop_processes([*services.values(), reader])
    figures = _figures(tags, rate_hz, arrivals, window_start, window_end, cpu)
    return replace(figures, rss_mb=rss) if soak else figures


def _figures(tags, rate_hz, arrivals, window_start, window_end, cpu) -> PipelineFigures:
    def parsed(kind: str) -> list[tuple[float, tuple[str, float]]]:
        out = []
        for arrived, payload in arrivals[kind]:
            message = json.loads(payload)
            out.append((arrived, (message["epc"], message["time_s"])))
        return out

    every_read = parsed("read")
    read_at = {key: t for t, key in every_read}  # every read of the run: a backlog shows as latency
    reads = [(t, key) for t, key in every_read if window_start <= t < window_end]
    ranges = [(t, key) for t, key in parsed("range") if window_start <= t < window_end]
    tracks = [(t, key) for t, key in parsed("track") if window_start <= t < window_end]
    range_latency = [t - read_at[key] for t, key in ranges if key in read_at]
    track_latency = [t - read_at[key] for t, key in tracks if key in read_at]
    ranged = {key for _, key in parsed("range")}
    seconds = window_end - window_start
    n = max(len(reads), 1)
    return PipelineFigures(
        tags=tags,
        offered_reads_per_s=tags * rate_hz,
        reads_per_s=len(reads) / seconds,
        ranges_per_read=len(ranges) / n,
        tracks_per_read=len(tracks) / n,
        reads_without_range=sum(1 for _, key in reads if key not in ranged) / n,
        read_to_range_ms=_percentiles(range_latency),
        read_to_track_ms=_percentiles(track_latency),
        cpu_ms_per_read={name: 1e3 * c / n for name, c in cpu.items()},
        cpu_share={name: c / seconds for name, c in cpu.items()},
    )


# -- report ----------------------------------------------------------------------------------


def print_tables(bare: BareFigures, runs: list[PipelineFigures]) -> None:
    print("| bare zenoh-python across processes | value |")
    print("| --- | --- |")
    size, rate = bare.payload_bytes, bare.throughput_msgs_per_s
    print(f"| throughput, {size}-byte TagRead JSON, one publisher | {rate:,.0f} msgs/s |")
    print(f"| round trip p50 / p99 | {bare.round_trip_p50_ms:.3f} / {bare.round_trip_p99_ms:.3f} ms |")
    back_to_back, paced = bare.cpu_us_per_put_back_to_back, bare.cpu_us_per_put_paced
    print(f"| publisher CPU per put, back to back | {back_to_back:.1f} us |")
    print(
        f"| publisher CPU per put, one every {1e3 * PACED_INTERVAL_S:g} ms | {paced:.1f} us "
        f"({paced / max(back_to_back, 1e-9):.0f}x back to back) |"
    )
    print(f"| subscriber CPU per message, the same paced messages | {bare.cpu_us_per_receive_paced:.1f} us |")
    wakeup = bare.cpu_us_per_wakeup
    print(f"| CPU of one wake-up from a {1e3 * PACED_INTERVAL_S:g} ms sleep, no message | {wakeup:.1f} us |")
    print()
    print(
        "| tags | offered reads/s | reads/s received | ratio to bare zenoh | reads without a range | ranges / read "
        "| tracks / read | read -> range p50 / p99 / max ms | read -> track p50 / p99 / max ms "
        "| CPU ms per read: gateway / ranging / fusion | CPU of a core: gateway / ranging / fusion |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in runs:
        cpu = " / ".join(f"{r.cpu_ms_per_read[s]:.3f}" for s in SERVICES_UNDER_TEST)
        share = " / ".join(f"{100 * r.cpu_share[s]:.0f} %" for s in SERVICES_UNDER_TEST)
        print(
            f"| {r.tags} | {r.offered_reads_per_s:,.0f} | {r.reads_per_s:,.0f} | "
            f"{100 * r.reads_per_s / bare.throughput_msgs_per_s:.2f} % | {100 * r.reads_without_range:.1f} % | "
            f"{r.ranges_per_read:.2f} | {r.tracks_per_read:.2f} | "
            f"{' / '.join(f'{x:.1f}' for x in r.read_to_range_ms)} | "
            f"{' / '.join(f'{x:.1f}' for x in r.read_to_track_ms)} | {cpu} | {share} |"
        )


def print_soak(run: PipelineFigures, seconds: float) -> None:
    assert run.rss_mb is not None
    print(
        f"soak: {run.tags} tags at {run.offered_reads_per_s / run.tags:g} reads/s each for {seconds:.0f} s: "
        f"{run.reads_per_s:,.0f} reads/s received, {100 * run.reads_without_range:.2f} % of reads without a range, "
        f"read -> track p50 / p99 / max {' / '.join(f'{x:.1f}' for x in run.read_to_track_ms)} ms"
    )
    print()
    print("| service | resident MB at start | at end | peak | growth | CPU of a core |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, samples in run.rss_mb.items():
        start, end = samples[0], samples[-1]
        print(
            f"| {name} | {start:.1f} | {end:.1f} | {max(samples):.1f} | {100 * (end - start) / start:+.1f} % "
            f"| {100 * run.cpu_share[name]:.0f} % |"
        )


ROLES = {"publish": _publisher_role, "pong": _pong_role, "paced": _paced_role, "sink": _paced_sink_role}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="rfidnav bench", description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tags", default="1,10,100,500", help="tag counts of the scaling curve")
    parser.add_argument("--rate", type=float, default=20.0, help="reads/s per tag")
    parser.add_argument("--seconds", type=float, default=10.0, help="measured window per point")
    parser.add_argument(
        "--soak",
        type=float,
        help="instead: one point (the first of --tags) for this many seconds, resident memory sampled",
    )
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--role", nargs=3, help=argparse.SUPPRESS)
    parser.epilog = "rfidnav bench --corridor: the corridor study instead (rfidnav bench --corridor --help)"
    args = parser.parse_args(argv)
    if args.role:
        role, endpoint, seconds = args.role
        ROLES[role](endpoint, float(seconds))
        return 0
    if args.soak:
        run = pipeline(int(args.tags.split(",")[0]), args.rate, args.soak, soak=True)
        if args.json:
            print(json.dumps(asdict(run), indent=2))
        else:
            print_soak(run, args.soak)
        return 0
    bare = bare_zenoh(args.seconds)
    runs = [pipeline(int(n), args.rate, args.seconds) for n in args.tags.split(",")]
    if args.json:
        print(json.dumps({"bare_zenoh": asdict(bare), "pipeline": [asdict(r) for r in runs]}, indent=2))
    else:
        print_tables(bare, runs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
