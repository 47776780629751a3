"""``rfidnav status``: who is alive (liveliness tokens) and at what rates (health messages)."""

from __future__ import annotations

import json
import sys
import threading
import time

from rich.console import Console
from rich.table import Table

from rfidnav.schemas.topics import LIVELINESS_TEMPLATE, topic
from rfidnav.services.shell.bus import ZenohSettings, open_session


def status(settings: ZenohSettings, site_id: str = "*", seconds: float = 2.5) -> int:
    samples: dict[str, list[dict]] = {}
    lock = threading.Lock()

    def on_health(sample) -> None:
        try:
            h = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with lock:
            samples.setdefault(f"{h['service']}/{h['instance']}", []).append(h)

    with open_session(settings) as session:
        alive = set()
        for reply in session.liveliness().get(
            LIVELINESS_TEMPLATE.format(site=site_id, service="*", instance="*"), timeout=2.0
        ):
            if reply.ok is not None:
                parts = str(reply.ok.key_expr).split("/")
                alive.add(f"{parts[-2]}/{parts[-1]}")
        sub = session.declare_subscriber(topic("health").selector(site=site_id), on_health)
        time.sleep(seconds)
        sub.undeclare()
    table = Table(title="rfidnav services")
    for col in ("service/instance", "alive", "state", "uptime s", "in/s", "out/s", "rejected", "dropped"):
        table.add_column(col)
    for who in sorted(alive | set(samples)):
        hs = samples.get(who, [])
        last = hs[-1] if hs else {}
        rin = rout = 0.0
        if len(hs) >= 2 and hs[-1]["uptime_s"] > hs[0]["uptime_s"]:
            dt = hs[-1]["uptime_s"] - hs[0]["uptime_s"]
            rin = (sum(hs[-1]["received"].values()) - sum(hs[0]["received"].values())) / dt
            rout = (sum(hs[-1]["published"].values()) - sum(hs[0]["published"].values())) / dt
        table.add_row(
            who,
            "yes" if who in alive else "no",
            last.get("state", "-"),
            f"{last.get('uptime_s', 0):.0f}",
            f"{rin:.0f}",
            f"{rout:.0f}",
            str(sum(last.get("rejected", {}).values())),
            str(last.get("dropped", 0)),
        )
    Console(width=None if sys.stdout.isatty() else 140).print(table)
    return 0 if alive else 1
