"""Salvage an MCAP file whose writer was killed: rewrite every complete record into a valid file.

A killed writer leaves no summary or footer, and the MCAP readers then refuse the
file; a linear scan (`StreamReader`) still yields every record of the closed chunks,
which is everything up to the recorder's last flush.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer


@dataclass(frozen=True, slots=True)
class RecoveryReport:
    messages: int
    channels: int
    stopped_at: str  # why the scan ended: "end of file" or the reader's complaint


def recover(src: Path, dst: Path) -> RecoveryReport:
    """Copy every readable record of `src` into a new, finished MCAP at `dst`."""
    if Path(src).resolve() == Path(dst).resolve():
        raise ValueError("recover writes a new file; choose an output path different from the input")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    messages = 0
    stopped = "end of file"
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        writer = Writer(fout, compression=CompressionType.ZSTD)
        writer.start(profile="", library="comanip-recover")
        try:
            for record in StreamReader(fin, skip_magic=False).records:
                if isinstance(record, Schema) and record.id not in schemas:
                    schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel) and record.id not in channels:
                    channels[record.id] = writer.register_channel(
                        record.topic, record.message_encoding, schemas.get(record.schema_id, 0), record.metadata)
                elif isinstance(record, Message) and record.channel_id in channels:
                    writer.add_message(channel_id=channels[record.channel_id], log_time=record.log_time,
                                       data=record.data, publish_time=record.publish_time,
                                       sequence=record.sequence)
                    messages += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, record.metadata)
                elif isinstance(record, Attachment):
                    writer.add_attachment(create_time=record.create_time, log_time=record.log_time,
                                          name=record.name, media_type=record.media_type, data=record.data)
        except McapError as exc:
            stopped = f"{type(exc).__name__}: {exc}"
        except EOFError as exc:
            stopped = f"truncated: {exc}"
        writer.finish()
    return RecoveryReport(messages=messages, channels=len(channels), stopped_at=stopped)
