"""The host router's quality of service: a link to another host never stalls this host.

Services publish with blocking congestion control (within a host a message waits rather than
being lost). On the router, every link to another host (any interface but loopback) has that
overwritten for the topics the topic table marks ``across_hosts = "drop"``: high-rate
telemetry is dropped on a congested or dead remote link instead of holding up the router, and
with it every local subscriber. The few ``block`` topics (velocity, tag-memory writes, read
commands) keep blocking, but a link blocked for more than ``BLOCK_CLOSE_S`` is closed (zenoh
reconnects when it comes back), so even they cannot stall the host for long.
"""

from __future__ import annotations

import json
import socket
from typing import Any

import zenoh

from rfidnav.schemas.topics import TOPICS

BLOCK_CLOSE_S = 1.0


def remote_interfaces() -> list[str]:
    return sorted(name for _, name in socket.if_nameindex() if name != "lo")


def qos_sections(site_id: str, interfaces: list[str] | None = None) -> dict[str, Any]:
    interfaces = remote_interfaces() if interfaces is None else interfaces
    drop = sorted({t.selector(site=site_id) for t in TOPICS if t.across_hosts == "drop"})
    sections: dict[str, Any] = {
        "transport/link/tx/queue/congestion_control/block/wait_before_close": int(BLOCK_CLOSE_S * 1e6),
    }
    if interfaces and drop:
        sections["qos/network"] = [
            {
                "id": "telemetry-drops-on-remote-links",
                "interfaces": interfaces,
                "messages": ["put", "delete"],
                "flows": ["egress"],
                "key_exprs": drop,
                "overwrite": {"congestion_control": "drop"},
            }
        ]
    return sections


def apply(conf: zenoh.Config, site_id: str) -> zenoh.Config:
    for section, value in qos_sections(site_id).items():
        conf.insert_json5(section, json.dumps(value))
    return conf
