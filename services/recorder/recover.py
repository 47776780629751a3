"""Recovery of a recording cut off by a crash: every intact message, rewritten as a complete file.

The seeking reader needs the summary at the end of the file; the non-seeking reader walks the
records in order and stops at the damage (only the chunk that was open is lost).
"""

from __future__ import annotations

import struct
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from rfidnav.services.recorder.core import PROFILE


def recover(damaged: str | Path, out: str | Path) -> int:
    """Copy every intact message of ``damaged`` into a finished MCAP file ``out``, with its
    metadata (the run's site and scenario) and attachments; returns the message count."""
    count = 0
    with open(damaged, "rb") as src, open(out, "wb") as dst:
        writer = Writer(dst, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library="rfidnav-recover")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        try:
            # the records in file order (the stream reader opens chunks as it meets them), so a
            # metadata record written at the start survives a crash that cut the file short
            for record in StreamReader(src, skip_magic=False).records:
                if isinstance(record, Schema) and record.id not in schemas:
                    schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel) and record.id not in channels:
                    channels[record.id] = writer.register_channel(
                        record.topic, record.message_encoding, schemas.get(record.schema_id, 0), record.metadata
                    )
                elif isinstance(record, Message) and record.channel_id in channels:
                    writer.add_message(
                        channels[record.channel_id], record.log_time, record.data, record.publish_time, record.sequence
                    )
                    count += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, record.metadata)
                elif isinstance(record, Attachment):
                    writer.add_attachment(
                        record.create_time, record.log_time, record.name, record.media_type, record.data
                    )
        except (McapError, EOFError, ValueError, struct.error):
            pass  # the damage (struct.error: cut inside a fixed-width field): everything before it is kept
        writer.finish()
    return count
