"""Rebuild a session's rerun recording from its MCAP file (the MCAP is the source of truth)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from experiment_server.recording.recorder import MCAP_NAME


def resolve_mcap(path: Path) -> Path:
    """A session folder or an .mcap file -> the .mcap file, with a clear error otherwise."""
    p = Path(path)
    if p.is_dir():
        p = p / MCAP_NAME
    if not p.is_file():
        raise FileNotFoundError(f"no MCAP file at {p}")
    return p


def read_envelopes(mcap_path: Path) -> tuple[dict[str, str], Iterator[tuple[str, dict, int]]]:
    """Session metadata and (topic, envelope, log_time_ns) of the comanip channels, in log-time order.

    A file without a summary (writer killed) is read by a linear scan of its records.
    """
    with open(mcap_path, "rb") as f:
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
        except McapError:
            summary = None
        if summary is not None:
            meta = {}
            for m in reader.iter_metadata():
                if m.name == "session":
                    meta = dict(m.metadata)
            rows = [(ch.topic, msg.data, msg.log_time) for _, ch, msg in reader.iter_messages(log_time_order=True)
                    if not ch.topic.startswith("/foxglove/")]
            return meta, ((t, json.loads(d), lt) for t, d, lt in rows)
    return _scan(mcap_path)


def _scan(mcap_path: Path) -> tuple[dict[str, str], Iterator[tuple[str, dict, int]]]:
    meta: dict[str, str] = {}
    channels: dict[int, str] = {}
    rows: list[tuple[int, str, bytes]] = []
    with open(mcap_path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = channels.get(record.channel_id, "")
                    if topic and not topic.startswith("/foxglove/"):
                        rows.append((record.log_time, topic, record.data))
                elif isinstance(record, Metadata) and record.name == "session":
                    meta = dict(record.metadata)
        except (McapError, EOFError):
            pass
    rows.sort(key=lambda r: r[0])
    return meta, ((t, json.loads(d), lt) for lt, t, d in rows)


def mcap_to_rrd(mcap_path: Path, rrd_path: Path | None, *, live: bool = False, rate_hz: float = 50.0) -> int:
    """Write (or stream to a viewer) the rerun recording of one MCAP; returns messages replayed."""
    from experiment_server.recording.rerun_view import RerunView, open_recording

    meta, rows = read_envelopes(mcap_path)
    recording_id = meta.get("session_id", Path(mcap_path).stem)
    first = None
    rec = open_recording(recording_id, str(rrd_path) if rrd_path is not None else None, live=live)
    view = None
    n = 0
    for topic, envelope, log_time in rows:
        if view is None:
            first = log_time
            view = RerunView(rec, session_start_ns=int(meta.get("session_start_ns", first)),
                             wall_minus_mono_ns=int(meta.get("wall_minus_mono_ns", 0)), rate_hz=rate_hz)
        view.on_message(topic, envelope, log_time)
        n += 1
    if view is None:  # an empty session still gets a valid recording with its blueprint
        RerunView(rec, session_start_ns=0, wall_minus_mono_ns=0, rate_hz=rate_hz)
    else:
        view.flush()  # the gateway states still collected for send_columns
    rec.flush(timeout_sec=30.0)
    rec.disconnect()
    return n
