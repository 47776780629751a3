"""LLRP decode speed against sllurp's decoder, on the same bytes.

    python -m rfidnav.benchmarks.llrp_decode [--seconds 3] [--runs 5] [--reports-per-frame 64]

The frames are RO_ACCESS_REPORTs as an Impinj-class reader sends them: per tag report the EPC,
antenna, first-seen time, channel, peak RSSI, Impinj phase, RSSI and Doppler, and 8 words of
user memory from an AccessSpec. Three decoders, each over the same file of frames for
``--seconds``, ``--runs`` times (the median is printed, with the best):

- rfidnav's tag-report path (``llrp.parse_tag_reports``: the gateway's hot path, straight to
  TagReport tuples);
- rfidnav's full message decoder (``llrp.decode_message``: every parameter as a tree, what any
  other message goes through);
- sllurp 3.0.5's ``LLRPMessage(msgbytes=...)`` under its own interpreter (``.venv-sllurp``,
  made by ``make test``; sllurp is GPL-3.0 and runs only as a separate process), which decodes
  to its dictionaries as its client does for every frame.

Both decoders are first checked to agree on the first report (EPC, phase, channel, user-memory
words).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rfidnav.benchmarks.llrp_throughput import report_frames

REPO = Path(__file__).resolve().parents[1]
SLLURP_PYTHON = REPO / ".venv-sllurp" / "bin" / "python"
SLLURP_SCRIPT = REPO / "tests" / "independent" / "sllurp_decode.py"


def time_decoder(decode, data: list[bytes], seconds: float) -> float:
    """Tag reports per second."""
    reports = 0
    started = time.perf_counter()
    while time.perf_counter() - started < seconds:
        for frame in data:
            reports += decode(frame)
    return reports / (time.perf_counter() - started)


def sllurp_rate(path: Path, seconds: float) -> dict:
    done = subprocess.run(
        [str(SLLURP_PYTHON), str(SLLURP_SCRIPT), str(path), str(seconds)],
        capture_output=True,
        text=True,
        timeout=seconds * 3 + 60,
        check=True,
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    from rfidnav.services.reader_gateway import llrp

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--reports-per-frame", type=int, default=64)
    args = parser.parse_args(argv)
    if not SLLURP_PYTHON.exists():
        print(f"no sllurp environment at {SLLURP_PYTHON.parent.parent}: `make .venv-sllurp/bin/.installed`")
        return 2
    data = report_frames(args.reports_per_frame, 10)
    with tempfile.NamedTemporaryFile(suffix=".llrp", delete=False) as f:
        f.write(b"".join(data))
        path = Path(f.name)
    try:
        ours = llrp.parse_tag_reports(data[0])[0]
        theirs = sllurp_rate(path, 0.1)["first"]
        agree = (ours.epc, ours.phase_raw, ours.channel_index, len(ours.user_memory or ())) == (
            theirs["epc"],
            theirs["phase"],
            theirs["channel"],
            theirs["user_memory_words"],
        )
        if not agree:
            print(f"the decoders disagree on the first report: rfidnav {ours}, sllurp {theirs}")
            return 1
        rates: dict[str, list[float]] = {"hot": [], "full": [], "sllurp": []}
        for _ in range(args.runs):  # interleaved, so that a slow minute of the machine hits all three
            rates["hot"].append(time_decoder(lambda fr: len(llrp.parse_tag_reports(fr)), data, args.seconds))
            rates["full"].append(time_decoder(lambda fr: len(llrp.decode_message(fr).params), data, args.seconds))
            rates["sllurp"].append(sllurp_rate(path, args.seconds)["reports_per_s"])
    finally:
        path.unlink()
    base = statistics.median(rates["sllurp"])
    print(f"{args.reports_per_frame} tag reports per frame, {args.runs} runs of {args.seconds:g} s each\n")
    print("| decoder | tag reports/s (median) | best | ratio to sllurp (median) |")
    print("| --- | --- | --- | --- |")
    for name, label in (
        ("hot", "rfidnav llrp.parse_tag_reports (the gateway's path)"),
        ("full", "rfidnav llrp.decode_message (every parameter)"),
        ("sllurp", "sllurp 3.0.5 LLRPMessage(msgbytes=...)"),
    ):
        median = statistics.median(rates[name])
        print(f"| {label} | {median:,.0f} | {max(rates[name]):,.0f} | {median / base:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
