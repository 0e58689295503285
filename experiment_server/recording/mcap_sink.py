"""MCAP file of one session: zstd chunks, the protocol's JSON Schemas as channel schemas.

A writer killed mid-session loses only the open chunk, so the chunk is closed
(`Writer.flush`) at least every `flush_interval_s`: from a timer thread, or, with
`flush_interval_s=None`, by the owner calling `flush()` (the recorder process does, from its
own loop); `recover.py` salvages everything up to the last flush. All writes go through one
lock because the timer and the recording thread share the writer.
"""

from __future__ import annotations

import json
import threading
from importlib import resources
from pathlib import Path
from typing import Any, BinaryIO

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from protocols.schema import envelope_schema

FOXGLOVE_SCHEMAS = ("PoseInFrame", "FrameTransforms", "SceneUpdate")


def foxglove_schema(name: str) -> bytes:
    return resources.files("protocols").joinpath("foxglove", f"{name}.json").read_bytes()


class McapSink:
    """Append-only MCAP writer with one channel per topic, created on first use."""

    def __init__(self, path: Path, *, flush_interval_s: float | None = 1.0, chunk_size: int = 1 << 20,
                 metadata: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self._file: BinaryIO = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="comanip")
        if metadata:
            self._writer.add_metadata("session", metadata)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._lock = threading.Lock()
        self._closed = False
        self.messages = 0
        self._stop = threading.Event()
        if flush_interval_s is not None:
            threading.Thread(target=self._flush_loop, args=(flush_interval_s,), name="mcap-flush",
                             daemon=True).start()

    def _schema_id(self, schema_name: str) -> int:
        sid = self._schemas.get(schema_name)
        if sid is None:
            if schema_name.startswith("foxglove."):
                data = foxglove_schema(schema_name.removeprefix("foxglove."))
            else:
                data = json.dumps(envelope_schema(schema_name.removeprefix("comanip."))).encode()
            sid = self._writer.register_schema(name=schema_name, encoding=SchemaEncoding.JSONSchema, data=data)
            self._schemas[schema_name] = sid
        return sid

    def write(self, topic: str, schema_name: str, data: bytes, *, log_time_ns: int, publish_time_ns: int) -> None:
        """Write one JSON document. `schema_name` is `comanip.<type>` or `foxglove.<Name>`."""
        with self._lock:
            if self._closed:
                return
            cid = self._channels.get(topic)
            if cid is None:
                cid = self._writer.register_channel(topic=topic, message_encoding=MessageEncoding.JSON,
                                                    schema_id=self._schema_id(schema_name))
                self._channels[topic] = cid
            seq = self._sequence.get(topic, 0)
            self._sequence[topic] = seq + 1
            self._writer.add_message(channel_id=cid, log_time=max(0, log_time_ns), data=data,
                                     publish_time=max(0, publish_time_ns), sequence=seq)
            self.messages += 1

    def write_json(self, topic: str, schema_name: str, obj: dict[str, Any], *, log_time_ns: int,
                   publish_time_ns: int) -> None:
        self.write(topic, schema_name, json.dumps(obj, separators=(",", ":")).encode(),
                   log_time_ns=log_time_ns, publish_time_ns=publish_time_ns)

    def add_attachment(self, name: str, media_type: str, data: bytes, *, time_ns: int) -> None:
        with self._lock:
            if not self._closed:
                self._writer.add_attachment(create_time=time_ns, log_time=time_ns, name=name,
                                            media_type=media_type, data=data)

    def flush(self) -> None:
        """Close the open chunk and push it to the OS (and to disk), so a crash keeps it."""
        with self._lock:
            if self._closed:
                return
            self._writer.flush()
            self._file.flush()

    def _flush_loop(self, interval_s: float) -> None:
        while not self._stop.wait(interval_s):
            try:
                self.flush()
            except OSError as exc:  # a full disk must not kill the session; the next flush retries
                import logging

                logging.getLogger("comanip.recorder").error("MCAP flush failed (%s): %s", self.path, exc)

    def close(self) -> None:
        """Write the summary and footer. Safe to call twice."""
        self._stop.set()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            self._file.close()
