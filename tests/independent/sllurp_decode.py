"""Run under sllurp's own interpreter (sllurp is GPL-3.0: installed only for tests and benchmarks,
in its own virtual environment, and never imported by rfidnav).

Decodes the LLRP frames of a file (each: its 10-byte header says its length) with sllurp's own
message decoder, ``LLRPMessage(msgbytes=...)``, as its client does for every frame it receives;
repeats for at least SECONDS and prints one JSON line: frames and tag reports decoded per
second, and the tag reports of the first frame (so the caller can check both decoders agree).

usage: python sllurp_decode.py FRAMES_FILE SECONDS
"""

import json
import logging
import struct
import sys
import time

from sllurp.llrp import LLRPMessage

logging.disable(logging.CRITICAL)  # sllurp logs every decode at debug level; none of it is wanted here
path, seconds = sys.argv[1], float(sys.argv[2])
data = open(path, "rb").read()
frames = []
pos = 0
while pos < len(data):
    length = struct.unpack_from("!I", data, pos + 2)[0]
    frames.append(data[pos : pos + length])
    pos += length


def tags(message):
    body = message.msgdict["RO_ACCESS_REPORT"]
    return body.get("TagReportData", [])


first = tags(LLRPMessage(msgbytes=frames[0]))
decoded = reports = 0
started = time.perf_counter()
while time.perf_counter() - started < seconds:
    for frame in frames:
        reports += len(tags(LLRPMessage(msgbytes=frame)))
        decoded += 1
elapsed = time.perf_counter() - started


def plain(value):
    return value.decode() if isinstance(value, bytes) else value


report = first[0]
sample = {
    "epc": plain(report["EPC-96"]),
    "phase": report["ImpinjRFPhaseAngle"],
    "channel": report["ChannelIndex"],
    "user_memory_words": len(report.get("C1G2ReadOpSpecResult", {}).get("ReadData", b"")) // 2,
}
rates = {"frames_per_s": decoded / elapsed, "reports_per_s": reports / elapsed}
print(json.dumps({**rates, "reports_in_first": len(first), "first": sample}))
