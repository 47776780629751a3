"""The one table of key expressions: every topic on the bus, its message type, rate and logging.

The recorder, ``rfidnav echo``/``status``, the README's topic table and the health checks all
derive from ``TOPICS``. Keys are hierarchical, versioned (``v1``) and put the site, RSU, antenna
and vehicle ids in chunks, so ``rfidnav/v1/demo/rsu/rsu1/**`` selects one RSU and
``rfidnav/v1/*/rsu/*/track/*`` every fused track on every site (a track is published under the
RSU that wrote it, so that access control can let each RSU write only its own).
"""

from __future__ import annotations

import re
import string
from dataclasses import dataclass
from functools import cache, cached_property
from typing import Any

from pydantic import BaseModel

from rfidnav.schemas import messages as m

ROOT = "rfidnav"
VERSION = "v1"
JSON_ENCODING = "application/json"
MAX_PAYLOAD_BYTES = 1 << 20  # no bus message is near this; services and the recorder refuse bigger ones unparsed
MAX_REMEMBERED_KEYS = 50_000
_KEYS: dict[tuple[str, tuple[tuple[str, Any], ...]], str] = {}  # (topic, field items) -> key, see Topic.key


@dataclass(frozen=True)
class Topic:
    name: str
    key_template: str
    model: type[BaseModel]
    rate_hz: float
    logged: bool
    description: str
    # zenoh priority of its publications (health outranks telemetry, the journal yields to all)
    priority: str = "data"
    # what a router does when a link to another host cannot take more: "drop" (high-rate
    # telemetry: the next one comes soon, and waiting would stall this host's own pipeline) or
    # "block" (low-rate messages whose loss is worse than their delay). Within a host it blocks.
    across_hosts: str = "drop"

    @cached_property
    def fields(self) -> tuple[str, ...]:
        return tuple(f for _, f, _, _ in string.Formatter().parse(self.key_template) if f)

    def key(self, **fields: Any) -> str:
        """The key for these field values, each checked to be a plain chunk. Keys already made
        are remembered (a gateway publishes thousands of reads a second under a few keys; the
        checks and the formatting were an eighth of its time)."""
        memo = (self.name, tuple(fields.items()))
        known = _KEYS.get(memo)
        if known is not None:
            return known
        missing = set(self.fields) - set(fields)
        if missing:
            raise KeyError(f"{self.name}: missing key fields {sorted(missing)}")
        for name, value in fields.items():
            text = str(value)
            if not text or any(c in text for c in "/*$?#@ "):
                raise ValueError(f"{self.name}: key field {name}={text!r} is not a plain chunk")
        key = self.key_template.format(**{k: fields[k] for k in self.fields})
        if len(_KEYS) >= MAX_REMEMBERED_KEYS:
            _KEYS.clear()  # bounded: a flood of distinct keys costs the checks again, never memory
        _KEYS[memo] = key
        return key

    def selector(self, **fields: Any) -> str:
        """Key expression matching this topic, with '*' for every field not given."""
        values = {f: fields.get(f, "*") for f in self.fields}
        return self.key_template.format(**values)

    @property
    def encoding(self) -> str:
        return f"{JSON_ENCODING};{self.model.schema_id()}"  # type: ignore[attr-defined]

    def parse_key(self, key: str) -> dict[str, str] | None:
        match = _template_regex(self.key_template).fullmatch(key)
        return match.groupdict() if match else None


@cache  # one pattern per template (a few dozen): every received message parses its key
def _template_regex(template: str) -> re.Pattern[str]:
    pattern = ""
    for literal, field, _, _ in string.Formatter().parse(template):
        pattern += re.escape(literal)
        if field:
            pattern += f"(?P<{field}>[^/]+)"
    return re.compile(pattern)


_P = f"{ROOT}/{VERSION}/{{site}}"

TOPICS: tuple[Topic, ...] = (
    Topic(
        "rsu_tag_read",
        _P + "/rsu/{rsu}/antenna/{antenna}/tag_read",
        m.TagRead,
        100.0,
        True,
        "every read of a vehicle tag by a roadside antenna",
    ),
    Topic(
        "bumper_tag_read",
        _P + "/vehicle/{vehicle}/bumper/tag_read",
        m.TagRead,
        20.0,
        True,
        "every read of an RFID-ANS road tag by a vehicle's bumper reader",
    ),
    Topic(
        "odometry",
        _P + "/vehicle/{vehicle}/odometry",
        m.VehicleOdometry,
        20.0,
        True,
        "the vehicle's own wheel/CAN speed",
        priority="data_high",
        across_hosts="drop",
    ),
    Topic(
        "tag_memory_write",
        _P + "/vehicle/{vehicle}/tag_memory_write",
        m.TagMemoryWrite,
        10.0,
        True,
        "velocity block written into the vehicle tag's EM4325 user memory",
        priority="interactive_high",
        across_hosts="block",
    ),
    Topic(
        "velocity",
        _P + "/vehicle/{vehicle}/velocity/{source}",
        m.VelocityReport,
        10.0,
        True,
        "vehicle speed the vehicle itself sends over V2X (signed); tag-memory speeds are rsu_velocity",
        priority="data_high",
        across_hosts="block",
    ),
    Topic(
        "rsu_velocity",
        _P + "/rsu/{rsu}/velocity/{vehicle}",
        m.VelocityReport,
        10.0,
        True,
        "a vehicle's speed decoded at this RSU from the velocity record in its tag's user memory",
        priority="data_high",
        across_hosts="block",
    ),
    Topic(
        "read_command",
        _P + "/vehicle/{vehicle}/bumper/read_command",
        m.ReadCommand,
        1.0,
        True,
        "lane positioning's read schedule for the bumper reader",
        priority="interactive_high",
        across_hosts="block",
    ),
    Topic(
        "read_attempt",
        _P + "/vehicle/{vehicle}/bumper/read_attempt",
        m.ReadAttempt,
        40.0,
        True,
        "every read attempt the bumper reader made and what it read (from the reader's own ROSpec events)",
        priority="data_high",
        across_hosts="drop",
    ),
    Topic(
        "lane_position",
        _P + "/vehicle/{vehicle}/lane_position",
        m.LanePosition,
        10.0,
        True,
        "RFID-ANS lane-level position of the vehicle",
        priority="data_high",
        across_hosts="drop",
    ),
    Topic(
        "range",
        _P + "/rsu/{rsu}/antenna/{antenna}/range/{epc}",
        m.RangeEstimate,
        30.0,
        True,
        "antenna-to-tag distance from RF phase",
    ),
    Topic(
        "track",
        _P + "/rsu/{rsu}/track/{epc}",
        m.FusedTrack,
        30.0,
        True,
        "fused vehicle track in road coordinates with covariance and geodetic position",
        priority="data_high",
        across_hosts="drop",
    ),
    Topic(
        "location_fix",
        _P + "/rsu/{rsu}/track/{epc}/location_fix",
        m.LocationFix,
        30.0,
        True,
        "the same track as foxglove.LocationFix for map panels",
        priority="data",
        across_hosts="drop",
    ),
    Topic(
        "scene",
        _P + "/rsu/{rsu}/scene",
        m.SceneUpdate,
        30.0,
        True,
        "foxglove.SceneUpdate for 3D panels: road, lanes, road tags, antennas and beams; tracked vehicles",
        priority="data_low",
        across_hosts="drop",
    ),
    Topic(
        "frame_transform",
        _P + "/rsu/{rsu}/tf",
        m.FrameTransform,
        0.5,
        True,
        "foxglove.FrameTransform: each road frame in the site's east-north-up frame `map`",
        priority="data_low",
        across_hosts="drop",
    ),
    Topic(
        "health",
        _P + "/health/{service}/{instance}",
        m.ServiceHealth,
        1.0,
        True,
        "per-service counters, rates and rejections",
        priority="interactive_low",
        across_hosts="drop",
    ),
    Topic(
        "input_journal",
        _P + "/journal/{service}/{instance}",
        m.InputJournal,
        2.0,
        True,
        "the order a service instance consumed its inputs in (digests), for deterministic replay",
        priority="background",
        across_hosts="drop",
    ),
    Topic("truth", _P + "/sim/truth/{vehicle}", m.VehicleTruth, 10.0, True, "simulator ground truth"),
    Topic("sim_status", _P + "/sim/status", m.SimStatus, 1.0, True, "simulator clock and end of scenario"),
    Topic(
        "sim_reader_raw",
        _P + "/sim/reader/{reader}/raw",
        m.SimReaderReport,
        200.0,
        False,
        "sim-mode air interface: what a simulated reader measured, in reader units",
    ),
)

TOPICS_BY_NAME: dict[str, Topic] = {t.name: t for t in TOPICS}
LIVELINESS_TEMPLATE = _P + "/alive/{service}/{instance}"


def topic(name: str) -> Topic:
    return TOPICS_BY_NAME[name]


def liveliness_key(site: str, service: str, instance: str) -> str:
    return LIVELINESS_TEMPLATE.format(site=site, service=service, instance=instance)


def match_key(key: str) -> tuple[Topic, dict[str, str]] | None:
    """Which table entry a concrete key belongs to (most specific template first)."""
    for entry in sorted(TOPICS, key=lambda t: -len(t.key_template)):
        fields = entry.parse_key(key)
        if fields is not None:
            return entry, fields
    return None


def markdown_table() -> str:
    rows = [
        "| topic | key expression | message | rate (Hz) | logged | priority | congested remote link | what |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for t in TOPICS:
        rows.append(
            f"| {t.name} | `{t.key_template}` | `{t.model.schema_id()}` | "  # type: ignore[attr-defined]
            f"{t.rate_hz:g} | {'yes' if t.logged else 'no'} | {t.priority} | {t.across_hosts} | {t.description} |"
        )
    return "\n".join(rows)
