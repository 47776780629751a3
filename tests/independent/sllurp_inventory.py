"""Run by tests under sllurp's own interpreter (sllurp is GPL-3.0: it is installed only for tests,
in its own virtual environment, and never imported by rfidnav).

Connects to an LLRP reader with sllurp's own client, as its documentation shows, runs its default
inventory with a report every tag, Impinj phase/RSSI/Doppler and an AccessSpec reading user
memory, and prints one JSON line per tag report, then a summary line.

usage: python sllurp_inventory.py HOST PORT SECONDS USER_WORDS
"""

import json
import logging
import sys
import time

from sllurp.llrp import C1G2Read, LLRPReaderClient, LLRPReaderConfig, LLRPReaderState

host, port, seconds, words = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
logging.basicConfig(level=logging.WARNING, stream=sys.stderr)

config = LLRPReaderConfig(
    {
        "report_every_n_tags": 1,
        "antennas": [1],
        "impinj_tag_content_selector": {
            "EnableRFPhaseAngle": True,
            "EnablePeakRSSI": True,
            "EnableRFDopplerFrequency": True,
        },
        "tag_content_selector": {
            "EnableAntennaID": True,
            "EnableChannelIndex": True,
            "EnablePeakRSSI": True,
            "EnableFirstSeenTimestamp": True,
            "EnableAccessSpecID": True,
        },
    }
)
reader = LLRPReaderClient(host, port, config)
reports = []
states = []


def on_tags(_reader, tags):
    for tag in tags:
        reports.append(tag)
        print(json.dumps(tag, default=lambda v: v.hex() if isinstance(v, bytes) else str(v)), flush=True)


def on_state(_reader, state):
    states.append(LLRPReaderState.getStateName(state))
    if state == LLRPReaderState.STATE_INVENTORYING and words and len([s for s in states if s == states[-1]]) == 1:
        _reader.llrp.startAccess(C1G2Read(OpSpecID=3, MB=3, WordPtr=0, WordCount=words))


reader.add_tag_report_callback(on_tags)
reader.add_state_callback(LLRPReaderState.STATE_INVENTORYING, on_state)
reader.connect()
time.sleep(seconds)
reader.disconnect()
reader.join(5)
print(json.dumps({"summary": True, "reports": len(reports), "states": states}), flush=True)
