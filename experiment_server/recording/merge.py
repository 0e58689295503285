"""Merge MCAP files of one session (the parts of a resumed session) into one, in log-time order."""

from __future__ import annotations

import heapq
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer


def _tagged(i: int, reader: Any) -> Iterator[tuple[tuple[int, int, int], Any, Any, Any]]:
    for k, (schema, channel, message) in enumerate(reader.iter_messages(log_time_order=True)):
        yield (message.log_time, i, k), schema, channel, message


def merge_mcaps(sources: list[Path], dst: Path) -> int:
    """Write every message of `sources` into `dst`, channels matched by topic; returns the count.

    The session metadata is the first part's (it holds the session start); attachments that
    every part carries (plan, study file) are kept once.
    """
    files = [open(p, "rb") for p in sources]
    try:
        readers = [make_reader(f) for f in files]
        with open(dst, "wb") as out:
            w = Writer(out, compression=CompressionType.ZSTD)
            w.start(profile="", library="comanip-merge")
            first_meta = next(iter(readers[0].iter_metadata()), None)
            if first_meta is not None:
                w.add_metadata(first_meta.name, first_meta.metadata)
            schema_ids: dict[tuple[str, bytes], int] = {}
            channel_ids: dict[str, int] = {}
            n = 0
            merged = heapq.merge(*(_tagged(i, r) for i, r in enumerate(readers)), key=lambda row: row[0])
            for _, schema, channel, msg in merged:
                cid = channel_ids.get(channel.topic)
                if cid is None:
                    sid = 0
                    if schema is not None:
                        key = (schema.name, schema.data)
                        if key not in schema_ids:
                            schema_ids[key] = w.register_schema(schema.name, schema.encoding, schema.data)
                        sid = schema_ids[key]
                    cid = channel_ids[channel.topic] = w.register_channel(
                        channel.topic, channel.message_encoding, sid, channel.metadata)
                w.add_message(channel_id=cid, log_time=msg.log_time, data=msg.data,
                              publish_time=msg.publish_time, sequence=msg.sequence)
                n += 1
            seen: set[tuple[str, bytes]] = set()
            for r in readers:
                for a in r.iter_attachments():
                    if (a.name, a.data) not in seen:
                        seen.add((a.name, a.data))
                        w.add_attachment(create_time=a.create_time, log_time=a.log_time, name=a.name,
                                         media_type=a.media_type, data=a.data)
            w.finish()
        return n
    finally:
        for f in files:
            f.close()
