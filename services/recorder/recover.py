"""Recovery of a recording cut off by a crash: every intact message, rewritten as a complete file.

The seeking reader needs the summary at the end of the file; the non-seeking reader walks the
records in order and stops at the damage (only the chunk that was open is lost).
"""

from __future__ import annotations

from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer

from rfidnav.services.recorder.core import PROFILE


def recover(damaged: str | Path, out: str | Path) -> int:
    """Copy every intact message of ``damaged`` into a finished MCAP file ``out``; returns the count."""
    count = 0
    with open(damaged, "rb") as src, open(out, "wb") as dst:
        writer = Writer(dst, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library="rfidnav-recover")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        try:
            for schema, channel, message in NonSeekingReader(src).iter_messages(log_time_order=False):
                if schema is not None and schema.id not in schemas:
                    schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                if channel.id not in channels:
                    channels[channel.id] = writer.register_channel(
                        channel.topic, channel.message_encoding, schemas.get(channel.schema_id, 0), channel.metadata
                    )
                writer.add_message(
                    channels[channel.id], message.log_time, message.data, message.publish_time, message.sequence
                )
                count += 1
        except (McapError, EOFError, ValueError):
            pass  # the damage: everything before it is kept
        writer.finish()
    return count
