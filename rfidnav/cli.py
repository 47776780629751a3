"""The ``rfidnav`` command line."""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from pathlib import Path

from pydantic import ValidationError

from rfidnav.services.registry import SERVICES, ProfileError, load_profile


def _cmd_up(args: argparse.Namespace) -> int:
    import math

    from rfidnav.launcher import up

    for flag, value in (("--speed", args.speed), ("--duration", args.duration)):
        if value is not None and not (math.isfinite(value) and value > 0):
            print(f"rfidnav: {flag} must be a positive number of seconds, not {value:g}", file=sys.stderr)
            return 2
    return up(
        args.profile,
        name=args.name,
        speed=args.speed,
        duration=args.duration,
        seed=args.seed,
        listen=args.listen,
        quiet=args.quiet,
        site=args.site,
        scenario=args.scenario,
        connect=args.connect,
        runs_dir=args.runs_dir,
        instance=args.instance,
        secure=args.secure,
        certs=args.certs,
        zenoh_config=args.zenoh_config,
        force=args.force,
    )


def _connect_settings(args: argparse.Namespace):
    from rfidnav.services.shell.bus import ZenohSettings

    return ZenohSettings(mode=args.mode, connect=args.connect or ["tcp/127.0.0.1:7447"])


def _cmd_echo(args: argparse.Namespace) -> int:
    import queue

    from rfidnav.services.shell.bus import open_session

    received: queue.Queue = queue.Queue()
    with open_session(_connect_settings(args)) as session:
        session.declare_subscriber(
            args.key_expr, lambda s: received.put((str(s.key_expr), s.payload.to_bytes(), str(s.encoding)))
        )
        count, deadline = 0, (time.monotonic() + args.duration) if args.duration else None
        try:
            while (args.count is None or count < args.count) and (deadline is None or time.monotonic() < deadline):
                try:
                    key, payload, encoding = received.get(timeout=0.2)
                except queue.Empty:
                    continue
                try:
                    body = json.loads(payload)
                except ValueError:
                    body = payload.decode(errors="replace")
                print(json.dumps({"key": key, "encoding": encoding, "payload": body}), flush=True)
                count += 1
        except KeyboardInterrupt:
            pass
    return 0


def _cmd_status(args: argparse.Namespace) -> int:
    from rfidnav.status import status

    return status(_connect_settings(args), args.site_id, args.seconds)


def _cmd_schema(args: argparse.Namespace) -> int:
    from rfidnav.schemas.export import export_json_schemas

    for path in export_json_schemas(Path(args.directory)):
        print(path)
    return 0


def _cmd_topics(args: argparse.Namespace) -> int:
    from rfidnav.schemas.topics import markdown_table

    print(markdown_table())
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    if args.out is not None:
        return _report_pictures(args)
    if args.json:
        from rfidnav.progress import one_file, reading
        from rfidnav.report import read_mcap, summarize

        with reading("reading the recording", args.mcap) as report_progress:
            summary = summarize(read_mcap(args.mcap, one_file(report_progress)))
        print(json.dumps(summary.as_dict(), indent=2))
    else:
        from rfidnav.summary import print_summary

        print_summary(args.mcap)
    return 0


def _report_pictures(args: argparse.Namespace) -> int:
    """``rfidnav report RUN.mcap --out DIR``: the summary, plus its figures and an HTML page."""
    from rfidnav.progress import one_file, reading
    from rfidnav.report import read_mcap_timed
    from rfidnav.report_figures import write_report

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a directory")
    if (out / "index.html").exists() and not args.force:
        raise UsageError(f"--out {out}: holds a report already; --force to replace it")
    if not Path(args.mcap).is_file():
        raise UsageError(f"{args.mcap}: no such recording")
    with reading("reading the recording", args.mcap) as report_progress:
        records = list(read_mcap_timed(args.mcap, one_file(report_progress)))
    page = write_report(records, out, source=str(args.mcap))
    if args.json:
        print(
            json.dumps({"index": str(page.index), "figures": [f.stem for f in page.figures], "left_out": page.left_out})
        )
    else:
        for title, why in page.left_out:
            print(f"not drawn: {title} ({why})")
        print(f"{len(page.figures)} figures; open {page.index}")
    return 0


def _cmd_recover(args: argparse.Namespace) -> int:
    from rfidnav.services.recorder.recover import recover

    out = args.out or str(args.damaged).removesuffix(".part").removesuffix(".mcap") + ".recovered.mcap"
    print(f"{recover(args.damaged, out)} messages recovered into {out}")
    return 0


def _cmd_design(args: argparse.Namespace) -> int:
    from rfidnav.services.lane_positioning.design import DesignInputs, parse_length, parse_speed, report

    defaults = DesignInputs()
    inputs = DesignInputs(
        lane_width_m=parse_length(args.lane_width) if args.lane_width else defaults.lane_width_m,
        min_vehicle_length_m=parse_length(args.vehicle_length)
        if args.vehicle_length
        else defaults.min_vehicle_length_m,
        min_vehicle_width_m=parse_length(args.vehicle_width) if args.vehicle_width else defaults.min_vehicle_width_m,
        tag_data_bits=args.data_bits,
        tag_rate_bps=args.tag_rate,
        loss_ratio=args.loss_ratio,
        speed_limit_mps=parse_speed(args.speed_limit) if args.speed_limit else defaults.speed_limit_mps,
        read_interval_m=parse_length(args.read_interval) if args.read_interval else defaults.read_interval_m,
    )
    height = parse_length(args.height) if args.height else None
    print(report(inputs, height, args.read_angle, args.pitch))
    return 0


def _cmd_ans_study(args: argparse.Namespace) -> int:
    from rich.progress import Progress

    from rfidnav.sim.ans_study import StudyConfig, run_study, write_outputs

    started = time.perf_counter()
    cfg = StudyConfig(runs=args.runs, lane_changes_per_mile=args.lane_changes_per_mile)
    with Progress(transient=True) as bar:
        task = bar.add_task("RFID-ANS study (12 points, every scheduler)", total=12)
        results = run_study(cfg, seed=args.seed, progress=lambda done, total: bar.update(task, completed=done))
    elapsed = time.perf_counter() - started
    for path in write_outputs(results, Path(args.out), elapsed, args.runs):
        print(path)
    print((Path(args.out) / "ans_study.md").read_text())
    return 0


def _cmd_sim_reader(args: argparse.Namespace) -> int:
    from rfidnav.sim.reader_emulator import run_standalone

    run_standalone(args.host, args.port, args.tags, args.rate, args.flood)
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from rfidnav.export import export_csv

    missing = [m for m in args.mcap if not Path(m).is_file()]
    if missing:
        print(f"rfidnav export: no such file: {missing[0]}", file=sys.stderr)
        return 2
    from rfidnav.recording import RecordingError

    try:
        result = export_csv(args.mcap, args.out, args.reader, args.antenna)
    except RecordingError as exc:
        print(f"rfidnav export: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - an unreadable recording is the user's error, in one line
        print(f"rfidnav export: cannot read {' '.join(args.mcap)}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    skipped = ", ".join(f"{k} {v}" for k, v in sorted(result.skipped.items())) or "none"
    print(f"{result.reads} reads, {result.velocities} velocity reports (left out: {skipped})")
    for path in result.paths:
        print(path)
    if not result.reads:
        print("rfidnav export: the recording holds no RSU tag reads with phase", file=sys.stderr)
        return 2
    return 0


CALIBRATION_SPAN_M = 5.0  # the range a calibration's recordings should span to pin the ground between them


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from rfidnav.offline import run_calibrate
    from rfidnav.schemas.site import load_site
    from rfidnav.services.ranging.model import from_one_distance

    if len(args.distance) != len(args.reads):
        print("give one --distance per reads CSV", file=sys.stderr)
        return 2
    if args.ray_pattern and not args.site:
        print("--ray-pattern needs --site (the antenna's beamwidth and down-tilt)", file=sys.stderr)
        return 2
    from rfidnav.services.ranging.multipath import RayPattern

    heights = patterns = None
    if args.site:
        site = load_site(args.site)
        rsu = site.rsu(args.rsu) if args.rsu else site.rsus[0]
        heights = {a.antenna_id: (a.height_m, site.vehicle_tag_height_m) for a in rsu.antennas}
        if args.ray_pattern:
            patterns = {a.antenna_id: RayPattern.of(a) for a in rsu.antennas}
    from rfidnav.progress import fits

    with fits("calibrating") as report:
        result = run_calibrate(list(zip(args.reads, args.distance)), args.out, args.per_tag, heights, report, patterns)
    for antenna, cal in result["antennas"].items():
        line = (
            f"antenna {antenna}: m = {cal['slope_rad_per_hz'] * 1e6:.5f} +- {cal['slope_sigma_rad_per_hz'] * 1e6:.5f} "
            f"rad/MHz (range bias {cal['range_bias_m'] * 100:.1f} cm)"
        )
        if heights and cal.get("ground_model") == "fresnel":
            line += (
                f", Fresnel ground of permittivity {cal['ground_permittivity']:.1f}"
                f" (Gamma {cal['ground_reflection']:+.2f}"
                f" at 10 m; residual {cal['residual_fresnel_rad']:.3f} rad against {cal['residual_constant_rad']:.3f}"
                " for a constant Gamma)"
            )
        elif heights:
            line += f", ground reflection {cal['ground_reflection']:+.2f} +- {cal['ground_reflection_sigma']:.2f}"
            if cal.get("residual_fresnel_rad") is not None:
                line += f" (residual {cal['residual_constant_rad']:.3f} rad; Fresnel {cal['residual_fresnel_rad']:.3f})"
        if heights and cal.get("ray_pattern"):
            beam = cal["ray_pattern"]
            line += (
                f", both rays weighed by the site's {beam['beamwidth_deg']:g}-degree beam"
                f" (tilted {beam['down_tilt_deg'] or 0:.0f} degrees)"
            )
        if cal.get("rssi_at_1m_dbm") is not None:
            line += f", RSSI at 1 m {cal['rssi_at_1m_dbm']:.1f} dBm (spread {cal['rssi_spread_db']:.1f} dB)"
        print(f"{line}, {cal['channels']} channels, {cal['reads']} reads, residual {cal['residual_rad']:.3f} rad")
        members = cal.get("ensemble") or []
        likely = [m for m in members if m["weight"] > 0.05]
        if likely:
            tag_heights = sorted({m["tag_height_m"] for m in likely})
            print(
                f"  antenna {antenna}: {len(likely)} (tag height, ground, slope) explanations fit about as well "
                f"(tag heights {tag_heights[0]:.1f}-{tag_heights[-1]:.1f} m); ranging carries all {len(members)} kept, "
                "so its sigmas grow where they disagree"
            )
        if not cal.get("separable", True):
            print(
                f"  antenna {antenna}: these recordings cannot tell the offset slope from the ground reflection "
                "(record at two or more distances, e.g. 3, 5, 7 and 12 m)"
            )
            if from_one_distance(cal.get("separable", True), cal.get("distances_m") or ()):
                print(
                    f"  antenna {antenna}: from one distance, ranges elsewhere keep that distance's ground bias "
                    "(their sigmas include it), and the RSSI at 1 m holds the ground's fade there, so ranging "
                    "only checks that a tag is not far too quiet for its range"
                )
        distinct = sorted({round(d, 1) for d in cal.get("distances_m") or ()})
        if len(distinct) >= 2 and (len(distinct) < 3 or distinct[-1] - distinct[0] < CALIBRATION_SPAN_M):
            # (an across-road antenna's recordings along the road can all stand within half a metre
            # of range: on a training world calibrated at 7.8 and 8.2 m, tag heights 2.5 cm either
            # side of the truth ranged a tag 8.7 m away at 8.19 and 8.83 m)
            print(
                f"  antenna {antenna}: the recordings stand at {len(distinct)} ranges over "
                f"{distinct[-1] - distinct[0]:.1f} m ({', '.join(f'{d:g}' for d in distinct)} m): the ground and "
                f"tag height are pinned only near them; record at 3 or more ranges over {CALIBRATION_SPAN_M:g} m "
                "or more (e.g. 3, 5, 7 and 12 m from the antenna)"
            )
    print(f"wrote {args.out}")
    return 0


def _cmd_range(args: argparse.Namespace) -> int:
    from rfidnav.offline import run_range
    from rfidnav.schemas.site import load_site
    from rfidnav.services.registry import load_profile

    site = load_site(args.site) if args.site else load_profile("sim").site
    count = run_range(
        args.reads,
        site,
        args.out,
        velocity_csv=args.velocity,
        calibration=args.calibration,
        method=args.method,
        rsu_id=args.rsu,
        static=args.static,
        causal=args.causal,
    )
    print(f"{count} range estimates written to {args.out}")
    return 0


def _replay_onto_bus(args: argparse.Namespace) -> int:
    import threading

    from rfidnav.progress import one_file, reading
    from rfidnav.replay import publish_recording, recorded_messages
    from rfidnav.schemas.topics import TOPICS_BY_NAME
    from rfidnav.services.shell.bus import ZenohSettings, open_session

    if args.speed < 0:
        raise UsageError(f"--speed {args.speed:g}: must be 0 (as fast as possible) or positive")
    topics = None
    if args.topics:
        topics = {t.strip() for t in args.topics.split(",") if t.strip()}
        unknown = sorted(topics - set(TOPICS_BY_NAME))
        if unknown:
            raise UsageError(f"--topics: no such table topic: {', '.join(unknown)} (`rfidnav topics` lists them)")
    if not Path(args.mcap).is_file():
        raise UsageError(f"{args.mcap}: no such file")
    with reading("reading the recording", args.mcap) as report_progress:
        messages = recorded_messages(args.mcap, topics, one_file(report_progress))
    if not messages:
        raise UsageError(f"{args.mcap}: no message on a table topic to publish")
    stop = threading.Event()
    settings = ZenohSettings(mode="client", connect=args.connect or ["tcp/127.0.0.1:7447"])
    span = (messages[-1].log_time_ns - messages[0].log_time_ns) / 1e9
    print(
        f"publishing {len(messages)} messages ({span:.1f} s recorded) from {args.mcap}"
        + (f" under {args.prefix}/" if args.prefix else "")
        + (f" at {args.speed:g}x" if args.speed else " as fast as possible")
        + (", looping (Ctrl-C stops)" if args.loop else ""),
        flush=True,
    )
    try:
        with open_session(settings) as session:
            sent = publish_recording(session, messages, args.speed, args.prefix, loops=0 if args.loop else 1, stop=stop)
            time.sleep(0.5)  # the last puts leave the transmit queue before the session closes
    except KeyboardInterrupt:
        stop.set()
        return 0
    print(f"{sent} messages published")
    return 0


def _replay_through_chain(args: argparse.Namespace) -> int:
    """``rfidnav replay RUN.mcap --through ranging,fusion --out NEW.mcap``: the recording again,
    with what those cores produce from its inputs (under ``--profile``) in place of what it holds."""
    from rfidnav.progress import one_file, reading
    from rfidnav.replay import check_replayable, recorded_messages, replay_chain
    from rfidnav.services.recorder.core import McapRecorder

    services = tuple(name.strip() for name in args.through.split(",") if name.strip())
    try:
        check_replayable(services)
    except ValueError as exc:
        raise UsageError(f"--through: {exc}") from exc
    if not args.out:
        raise UsageError("--through needs --out NEW.mcap (the recording with the chain's outputs)")
    out = Path(args.out)
    if out.resolve() == Path(args.mcap).resolve():
        raise UsageError("--out: give a new file, not the recording being read")
    profile = load_profile(args.profile)
    with reading(f"replaying through {', '.join(services)}", args.mcap) as report_progress:
        messages = recorded_messages(args.mcap, progress=one_file(report_progress))
    outputs = replay_chain([(m.key, m.topic, m.payload) for m in messages], profile, services)
    replaced = {topic for name in services for topic in SERVICES[name].outputs}
    by_input: dict[int, list] = {}
    for output in outputs:
        by_input.setdefault(output.input_index, []).append(output)
    counts: dict[str, int] = {}
    with open(out, "wb") as f:
        recorder = McapRecorder(stream=f, metadata={"replay": {"source": str(args.mcap), "through": args.through}})
        for index, message in enumerate(messages):
            if message.topic not in replaced:
                recorder.record(message.key, message.payload, message.log_time_ns)
            for output in by_input.get(index, ()):  # logged when the input that caused it was
                recorder.record(output.key, json.dumps(output.message).encode(), message.log_time_ns)
                counts[output.topic] = counts.get(output.topic, 0) + 1
        recorder.finish()
    made = ", ".join(f"{counts[t]} {t}" for t in sorted(counts)) or "no outputs"
    print(f"{len(messages)} recorded messages through {', '.join(services)}: {made}; written to {out}")
    print(f"  `rfidnav report {out}` scores it against the recording's truth, where it has one")
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from rfidnav.progress import one_file, reading
    from rfidnav.replay import mcap_records, replay
    from rfidnav.services.registry import load_profile

    if args.publish:
        return _replay_onto_bus(args)
    if args.through:
        return _replay_through_chain(args)
    if not args.service:
        raise UsageError(
            "give --service (through a service core), --through (a chain of cores) or --publish (back onto the bus)"
        )
    profile = load_profile(args.profile)
    try:
        with reading(f"replaying through {args.service}", args.mcap) as report_progress:
            records = mcap_records(args.mcap, one_file(report_progress))
            result = replay(records, profile, args.service, args.tolerance, args.instance)
    except ValueError as exc:  # an --instance the recording has no journal of
        print(f"rfidnav replay: {exc}", file=sys.stderr)
        return 2
    print(
        f"{args.service}: {result.inputs} inputs replayed in {result.order} order, {result.produced} outputs "
        f"produced, {result.matched} of {result.recorded} recorded outputs reproduced "
        f"({100 * result.match_ratio:.1f} %)"
    )
    if result.missing_inputs or result.invalid_inputs:
        print(
            f"  {result.missing_inputs} journalled inputs missing from the recording, "
            f"{result.invalid_inputs} invalid inputs skipped"
        )
    for line in result.mismatches:
        print("  " + line)
    return 0 if result.match_ratio >= args.min_ratio else 1


class UsageError(ValueError):
    """A flag that makes no sense, or a combination of them: one line, exit code 2."""


def _user_errors() -> tuple[type[BaseException], ...]:
    """What a user's files and flags can raise: each is reported in one line, exit code 2."""
    import tomllib

    from rfidnav.recording import RecordingError
    from rfidnav.schemas.site import SiteError
    from rfidnav.services.ranging.calibration import CsvFormatError

    return (
        ProfileError, SiteError, CsvFormatError, OSError, ValidationError, tomllib.TOMLDecodeError, UnicodeDecodeError,
        UsageError, RecordingError,
    )  # fmt: skip


USER_ERRORS = _user_errors()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rfidnav", description="UHF RFID vehicle localization over Zenoh")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("up", help="run a profile's services as separate processes (the sim profile: everything)")
    p.add_argument("--profile", default="sim")
    p.add_argument("--name", help="run name: the recording is <runs_dir>/<name>.mcap")
    p.add_argument("--force", action="store_true", help="overwrite the recording of a run of the same --name")
    p.add_argument("--speed", type=float, help="sim seconds per wall second (default from the profile)")
    p.add_argument("--duration", type=float, help="override the scenario duration (s)")
    p.add_argument("--seed", type=int)
    p.add_argument("--site")
    p.add_argument("--scenario")
    p.add_argument("--listen", help="router endpoint (default from the profile, tcp/127.0.0.1:7447)")
    p.add_argument("--connect", action="append", default=[], help="another host's router endpoint")
    p.add_argument("--runs-dir", help="where recordings and logs go (default from the profile)")
    p.add_argument("--quiet", action="store_true", help="no live display")
    p.add_argument(
        "--instance", help="this host's instance id (default: the profile's RSU or vehicle id, or the host name)"
    )
    p.add_argument(
        "--secure",
        action="store_true",
        help="TLS with mutual authentication to other hosts and access control (the sim profile makes a test CA)",
    )
    p.add_argument("--certs", help="directory with ca.pem and this host's <id>.pem and <id>.key (with --secure)")
    p.add_argument("--zenoh-config", help="zenoh JSON5 config to start the router from")
    p.set_defaults(func=_cmd_up)

    p = sub.add_parser(
        "bench", help="the pipeline across processes against bare zenoh (rfidnav bench --help)", add_help=False
    )
    p.set_defaults(func=None)

    p = sub.add_parser("run", help="run one service (rfidnav run <service> --help)", add_help=False)
    p.add_argument("service", choices=list(SERVICES))
    p.set_defaults(func=None)

    for name, helptext in (
        ("echo", "print every message on a key expression as JSON lines"),
        ("status", "list running services and their rates"),
    ):
        p = sub.add_parser(name, help=helptext)
        if name == "echo":
            p.add_argument("key_expr")
            p.add_argument("--count", type=int)
            p.add_argument("--duration", type=float)
            p.set_defaults(func=_cmd_echo)
        else:
            p.add_argument("--site-id", default="*")
            p.add_argument("--seconds", type=float, default=2.5)
            p.set_defaults(func=_cmd_status)
        p.add_argument("--connect", action="append", default=[], help="endpoint (default tcp/127.0.0.1:7447)")
        p.add_argument("--mode", default="client", choices=["client", "peer"])

    p = sub.add_parser("schema", help="JSON Schemas of the message types")
    schema_sub = p.add_subparsers(dest="schema_command", required=True)
    e = schema_sub.add_parser("export", help="write one JSON Schema per message type")
    e.add_argument("directory")
    e.set_defaults(func=_cmd_schema)

    p = sub.add_parser("topics", help="print the topic table (markdown)")
    p.set_defaults(func=_cmd_topics)

    p = sub.add_parser("report", help="summary and accuracy of a recorded run (--out: figures and an HTML page)")
    p.add_argument("mcap")
    p.add_argument("--json", action="store_true")
    p.add_argument("--out", help="directory for PNG/SVG figures and index.html")
    p.add_argument("--force", action="store_true", help="replace a report already in --out")
    p.set_defaults(func=_cmd_report)

    p = sub.add_parser("design", help="RFID-ANS reader design bounds, read area and h/alpha/theta search")
    p.add_argument("--lane-width", help="e.g. 12ft or 3.66m (default: the supplement's section-4 values)")
    p.add_argument("--vehicle-length", help="minimum vehicle length")
    p.add_argument("--vehicle-width", help="minimum vehicle width")
    p.add_argument("--data-bits", type=int, default=64)
    p.add_argument("--tag-rate", type=float, default=256_000.0, help="tag data rate, bit/s")
    p.add_argument("--speed-limit", help="e.g. 75mph, 120km/h or m/s")
    p.add_argument("--loss-ratio", type=float, default=0.6, help="delta of eq. (5)")
    p.add_argument("--read-interval", help="required read interval (upper bound on tag spacing)")
    p.add_argument("--height", default="1.23ft", help="antenna height h")
    p.add_argument("--read-angle", type=float, default=141.3, help="alpha, degrees")
    p.add_argument("--pitch", type=float, default=6.7, help="theta, degrees")
    p.set_defaults(func=_cmd_design)

    p = sub.add_parser(
        "ans-study",
        help="the RFID-ANS simulation study (supplement section 5): the paper's rule, its two-attempt reading, "
        "and two better schedulers",
    )
    p.add_argument("--out", default="runs/ans-study")
    p.add_argument("--runs", type=int, default=100, help="simulated vehicles (runs) per point, each over 1000 tags")
    p.add_argument("--seed", type=int, default=2024)
    p.add_argument(
        "--lane-changes-per-mile",
        type=float,
        default=0.0,
        help="beyond the supplement: vehicles change lanes at this rate (Poisson, 3 s each)",
    )
    p.set_defaults(func=_cmd_ans_study)

    p = sub.add_parser("sim", help="simulator tools")
    sim_sub = p.add_subparsers(dest="sim_command", required=True)
    r = sim_sub.add_parser("reader", help="a stand-alone LLRP reader emulator for any LLRP client")
    r.add_argument("--host", default="127.0.0.1")
    r.add_argument("--port", type=int, default=5084)
    r.add_argument("--tags", type=int, default=3)
    r.add_argument("--rate", type=float, default=30.0, help="reads per second per tag")
    r.add_argument("--flood", type=float, default=0.0, help="instead: this many reads/s in total (benchmarks)")
    r.set_defaults(func=_cmd_sim_reader)

    p = sub.add_parser(
        "calibrate", help="phase-offset slope (and ground reflection) from static recordings at known distances"
    )
    p.add_argument("reads", nargs="+", help="CSV: time_s,antenna,epc,frequency_hz,phase_rad,rssi_dbm")
    p.add_argument(
        "--distance", type=float, nargs="+", required=True, help="true antenna-to-tag distance of each CSV, metres"
    )
    p.add_argument(
        "--site",
        help="site file: with it the two-ray ground reflection is fitted too (antenna and "
        "tag heights from the site; use recordings at 2+ distances, e.g. 3, 5, 7, 12 m)",
    )
    p.add_argument("--rsu", help="which RSU of the site the antenna ids belong to (default: the first)")
    p.add_argument(
        "--ray-pattern",
        action="store_true",
        help="with --site: weigh the ground-reflected ray by the antenna's vertical pattern (the 3GPP "
        "parabola of the site's beamwidth_deg and down_tilt_deg) in the fit and in ranging; for an "
        "antenna whose vertical beam has that shape",
    )
    p.add_argument("--per-tag", action="store_true", help="also fit each tag separately")
    p.add_argument("--out", required=True, help="calibration JSON")
    p.set_defaults(func=_cmd_calibrate)

    p = sub.add_parser("range", help="offline ranging of logged reads with the service's cores")
    p.add_argument("reads", help="CSV: time_s,antenna,epc,frequency_hz,phase_rad,rssi_dbm[,doppler_hz]")
    p.add_argument("--velocity", help="CSV: time_s,epc,speed_mps[,speed_sigma_mps]")
    p.add_argument(
        "--static",
        action="store_true",
        help="every tag is stopped: the stopped-tag solver (without it and without velocity, a tag whose "
        "phases stand still is found stopped from its reads)",
    )
    p.add_argument("--site", help="site file (default: the demo site)")
    p.add_argument("--rsu", help="which RSU of the site the antenna ids belong to (default: the first)")
    p.add_argument("--calibration", help="calibration JSON from `rfidnav calibrate`")
    p.add_argument("--method", default="multifreq", choices=["multifreq", "thesis"])
    p.add_argument(
        "--causal",
        action="store_true",
        help="every estimate from the reads before it, as the live service gives it (default: a moving tag's "
        "acquisition is revised in hindsight, from the whole recording)",
    )
    p.add_argument("--out", required=True)
    p.set_defaults(func=_cmd_range)

    p = sub.add_parser(
        "export", help="a recording's reads and velocities as the CSV files `calibrate` and `range` take"
    )
    p.add_argument("mcap", nargs="+", help="the run's MCAP file(s): restarts and rotations of one run together")
    p.add_argument("--out", required=True, help="directory for reads.csv and velocity.csv")
    p.add_argument("--reader", help="only this reader's reads (e.g. rsu1-reader)")
    p.add_argument("--antenna", type=int, help="only this antenna's reads")
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser("replay", help="feed a recording's inputs through a service core and compare its outputs")
    p.add_argument("mcap")
    p.add_argument(
        "--service", choices=[n for n, e in SERVICES.items() if e.replayable], help="feed this service's core"
    )
    p.add_argument(
        "--through",
        help="instead: a chain of cores, comma-separated (ranging,fusion), each one's outputs fed to the next; "
        "writes the recording with their outputs in place of the recorded ones to --out",
    )
    p.add_argument("--out", help="with --through: the new recording")
    p.add_argument("--publish", action="store_true", help="instead: put the recording back on the bus with its timing")
    p.add_argument("--topics", help="with --publish: only these table topics (comma-separated names)")
    p.add_argument("--speed", type=float, default=1.0, help="with --publish: x real time (0: as fast as possible)")
    p.add_argument("--loop", action="store_true", help="with --publish: start over at the end, until Ctrl-C")
    p.add_argument("--prefix", default="", help="with --publish: put every key under this prefix")
    p.add_argument("--connect", action="append", default=[], help="with --publish: router endpoint")
    p.add_argument("--profile", default="sim")
    p.add_argument("--tolerance", type=float, default=1e-6)
    p.add_argument(
        "--instance",
        default=None,
        help="whose input journal to follow when several instances of the service ran (default: the first)",
    )
    p.add_argument("--min-ratio", type=float, default=1.0, help="exit 1 below this share reproduced")
    p.set_defaults(func=_cmd_replay)

    p = sub.add_parser("recover", help="rewrite a crashed recording (.mcap.part) as a complete file")
    p.add_argument("damaged")
    p.add_argument("--out")
    p.set_defaults(func=_cmd_recover)

    p = sub.add_parser("security", help="certificates and access-control rules for secure hosts")
    sec_sub = p.add_subparsers(dest="security_command", required=True)
    c = sec_sub.add_parser("test-ca", help="a throw-away CA and host certificates (tests and trials only)")
    c.add_argument("--out", required=True)
    c.add_argument("--hosts", help="comma-separated host ids (default: every host of the profile's site)")
    c.add_argument("--address", action="append", default=[], help="HOST=NAME_OR_IP other hosts connect to (repeat)")
    c.add_argument("--profile", default="rsu")
    c.set_defaults(func=_cmd_test_ca)
    a = sec_sub.add_parser("router-config", help="print the zenoh security sections a secure host's router uses")
    a.add_argument("--profile", default="rsu")
    a.add_argument("--certs", required=True)
    a.add_argument("--instance")
    a.set_defaults(func=_cmd_router_config)

    p = sub.add_parser("keys", help="per-vehicle velocity keys")
    keys_sub = p.add_subparsers(dest="keys_command", required=True)
    k = keys_sub.add_parser("new", help="write a keys file with a fresh random key per vehicle (mode 600)")
    k.add_argument("--vehicles", required=True, help="comma-separated vehicle ids")
    k.add_argument("--out", required=True, help="the keys file (keep it out of the repository)")
    k.add_argument("--force", action="store_true", help="overwrite an existing file")
    k.set_defaults(func=_cmd_keys_new)
    return parser


def _cmd_test_ca(args: argparse.Namespace) -> int:
    from pathlib import Path

    from rfidnav.launcher import host_instance
    from rfidnav.security import SecurityError, host_ids, make_test_ca

    profile = load_profile(args.profile)
    hosts = [h.strip() for h in args.hosts.split(",")] if args.hosts else host_ids(profile, host_instance(profile))
    addresses: dict[str, list[str]] = {}
    for item in args.address:
        host, _, address = item.partition("=")
        addresses.setdefault(host, []).append(address)
    try:
        written = make_test_ca(Path(args.out), hosts, addresses)
    except SecurityError as exc:
        print(f"rfidnav: {exc}", file=sys.stderr)
        return 2
    print(f"{args.out}: test CA and certificates for {', '.join(hosts)} ({len(written)} files; keys mode 600)")
    return 0


def _cmd_router_config(args: argparse.Namespace) -> int:
    from pathlib import Path

    from rfidnav.launcher import host_instance
    from rfidnav.security import SecurityError, dump, router_settings

    profile = load_profile(args.profile)
    try:
        print(dump(router_settings(profile, Path(args.certs), args.instance or host_instance(profile))))
    except SecurityError as exc:
        print(f"rfidnav: {exc}", file=sys.stderr)
        return 2
    return 0


def _cmd_keys_new(args: argparse.Namespace) -> int:
    from pathlib import Path

    from rfidnav.services.common.fleet_keys import write_new_keys

    out = Path(args.out)
    vehicles = [v.strip() for v in args.vehicles.split(",") if v.strip()]
    if not vehicles:
        print("rfidnav: --vehicles names no vehicle", file=sys.stderr)
        return 2
    if out.exists() and not args.force:
        print(f"rfidnav: {out} exists (keys in use?); --force to replace it", file=sys.stderr)
        return 2
    write_new_keys(out, vehicles)
    print(f"{out}: keys for {', '.join(vehicles)} (install it on the vehicle and its RSUs; RFIDNAV_FLEET_KEYS={out})")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["run"] and len(argv) >= 2 and argv[1] in SERVICES:
        module = importlib.import_module(SERVICES[argv[1]].module)
        return int(module.main(argv[2:]))
    if argv[:1] == ["bench"]:  # its own parser (it also runs its helper processes)
        if "--corridor" in argv:
            from rfidnav.benchmarks.corridor import main as corridor

            return corridor([a for a in argv[1:] if a != "--corridor"])
        from rfidnav.benchmarks.pipeline import main as bench

        return bench(argv[1:])
    debug = "--debug" in argv  # the traceback behind a one-line error, for a bug report
    if debug:
        argv.remove("--debug")
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except USER_ERRORS as exc:
        if debug:
            raise
        print(f"rfidnav {argv[0] if argv else ''}: {_one_line(exc)} (--debug shows where)", file=sys.stderr)
        return 2


def _one_line(exc: BaseException) -> str:
    """What went wrong with the user's input, in one line: the file and what is wrong with it."""
    if isinstance(exc, OSError) and exc.filename:
        return f"{exc.filename}: {exc.strerror or exc}"
    if isinstance(exc, ValidationError):
        from rfidnav.schemas.site import first_problem

        return f"{exc.title}: {first_problem(exc)}"
    return " ".join(str(exc).split())


if __name__ == "__main__":
    sys.exit(main())
