"""Recorder core: bus samples -> MCAP, one channel per concrete key, one schema per message type.

No zenoh and no clock here: the shell hands in the key, payload and receive time, and the
stream to write. Topic = key expression, message encoding json, schema encoding jsonschema,
log_time = receive time, publish_time = the message's own time (sim or reader time base).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import IO, Any

from mcap.writer import CompressionType, Writer
from pydantic import ValidationError

from rfidnav.schemas.topics import MAX_PAYLOAD_BYTES, Topic, match_key
from rfidnav.services.common.core import CoreBase

PROFILE = "rfidnav"


def schema_json(entry: Topic) -> bytes:
    """The JSON Schema of what is written (serialization mode: a field that is always present is
    required in it, as Foxglove's own schemas require theirs)."""
    return json.dumps(entry.model.model_json_schema(mode="serialization")).encode()


@dataclass
class McapRecorder(CoreBase):
    stream: IO[bytes] = None  # type: ignore[assignment]
    chunk_size: int = 256 * 1024
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    messages: dict[str, int] = field(default_factory=dict)
    _writer: Writer = field(init=False)
    _schemas: dict[str, int] = field(default_factory=dict, init=False)
    _channels: dict[str, int] = field(default_factory=dict, init=False)
    _sequence: dict[int, int] = field(default_factory=dict, init=False)
    _finished: bool = field(default=False, init=False)

    def __post_init__(self) -> None:
        self._writer = Writer(self.stream, compression=CompressionType.ZSTD, chunk_size=self.chunk_size)
        self._writer.start(profile=PROFILE, library="rfidnav-recorder")
        for name, values in self.metadata.items():
            self._writer.add_metadata(name, values)

    def _channel(self, entry: Topic, key: str) -> int:
        channel = self._channels.get(key)
        if channel is None:
            schema_name = entry.model.schema_id()  # type: ignore[attr-defined]
            schema = self._schemas.get(schema_name)
            if schema is None:
                schema = self._writer.register_schema(name=schema_name, encoding="jsonschema", data=schema_json(entry))
                self._schemas[schema_name] = schema
            channel = self._writer.register_channel(
                topic=key,
                message_encoding="json",
                schema_id=schema,
                metadata={"rfidnav_topic": entry.name, "zenoh_encoding": entry.encoding},
            )
            self._channels[key] = channel
        return channel

    def record(self, key: str, payload: bytes, receive_time_ns: int) -> bool:
        matched = match_key(key)
        if matched is None:
            self.reject("unknown_key", key)
            return False
        entry, _ = matched
        if not entry.logged:
            return False
        if len(payload) > MAX_PAYLOAD_BYTES:
            self.reject("too_large", f"{key}: {len(payload)} bytes")
            return False
        # What is recorded is what the services accept: the topic's schema (finite numbers, times
        # within MAX_TIME_S), so the recording and every reader of it stay sound. JSON-valid
        # garbage used to be recorded and crash the summary later.
        try:
            message: Any = entry.model.model_validate_json(payload)
        except ValidationError as exc:
            first = exc.errors()[0]
            self.reject("invalid_payload", f"{key}: {first.get('loc')} {first.get('msg')}")
            return False
        publish_ns = receive_time_ns
        time_s = getattr(message, "time_s", None)
        if isinstance(time_s, (int, float)):
            publish_ns = max(int(time_s * 1e9), 0)
        channel = self._channel(entry, key)
        sequence = self._sequence.get(channel, 0)
        self._sequence[channel] = sequence + 1
        self._writer.add_message(
            channel_id=channel, log_time=receive_time_ns, publish_time=publish_ns, sequence=sequence, data=payload
        )
        self.messages[entry.name] = self.messages.get(entry.name, 0) + 1
        return True

    def flush(self) -> None:
        """Close the open chunk so a crash loses at most what arrived since."""
        if not self._finished:
            self._writer.flush()  # type: ignore[no-untyped-call]  # mcap's Writer has no annotations

    def finish(self) -> None:
        if not self._finished:
            self._finished = True
            self._writer.finish()  # type: ignore[no-untyped-call]

    def diagnostics(self) -> dict[str, float | int | str]:
        return {"channels": len(self._channels), "messages": sum(self.messages.values())}
