"""Write a session folder in the layout the analysis reads, from trajectories made elsewhere.

A recorded session gets its folder from the server (tables exported from study.db, the MCAP
from the recorder). Generated sessions — `analysis.synthetic`'s numpy trajectories, `comanip
simulate`'s co-simulated participants — are written through this module, so both give files the
same loaders read: JSON envelopes on /cmo_pose and /session/session_event in a zstd-chunked MCAP,
and the CSV tables with the columns of `analysis.data`.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from analysis import data
from protocols.schema import envelope_schema

__all__ = ["PoseMcapWriter", "write_csv"]

NS = 1_000_000_000


class PoseMcapWriter:
    """session.mcap of a generated session: CMO poses and session events, in time order per call."""

    def __init__(self, path: Path, library: str, *, z_m: float = 0.9) -> None:
        self.writer = Writer(str(path), compression=CompressionType.ZSTD)
        self.writer.start(profile="", library=library)
        pose_schema = self.writer.register_schema(
            "comanip.cmo_pose", SchemaEncoding.JSONSchema, json.dumps(envelope_schema("cmo_pose")).encode()
        )
        event_schema = self.writer.register_schema(
            "comanip.session_event", SchemaEncoding.JSONSchema, json.dumps(envelope_schema("session_event")).encode()
        )
        self.pose_channel = self.writer.register_channel(data.CMO_POSE_TOPIC, MessageEncoding.JSON, pose_schema)
        self.event_channel = self.writer.register_channel("/session/session_event", MessageEncoding.JSON, event_schema)
        self.z_m = z_m
        self.seq = 0
        self.poses_written = 0

    def _stamp(self) -> int:
        self.seq += 1
        return self.seq

    def event(self, t_ns: int, name: str, detail: Mapping[str, Any], state: str = "trial") -> None:
        env = {"type": "session_event", "version": 1, "seq": self._stamp(), "stamp_ns": t_ns,
               "payload": {"event": name, "state": state, "detail": dict(detail)}}  # fmt: skip
        self.writer.add_message(self.event_channel, log_time=t_ns, data=json.dumps(env).encode(), publish_time=t_ns)

    def poses(self, t_ns: Sequence[int], x: Sequence[float], y: Sequence[float], yaw: Sequence[float]) -> None:
        """One /cmo_pose message per sample (world frame), logged and stamped at its time."""
        add, ch, z = self.writer.add_message, self.pose_channel, self.z_m
        for t, px, py, a in zip(t_ns, x, y, yaw, strict=True):
            seq = self._stamp()
            msg = (
                f'{{"type":"cmo_pose","version":1,"seq":{seq},"stamp_ns":{t},"payload":{{"timestamp":'
                f'{{"sec":{t // NS},"nsec":{t % NS}}},"frame_id":"world","pose":{{"position":{{"x":{px:.6f},'
                f'"y":{py:.6f},"z":{z}}},"orientation":{{"x":0.0,"y":0.0,"z":{math.sin(a / 2):.8f},'
                f'"w":{math.cos(a / 2):.8f}}}}}}}}}'
            )
            add(ch, log_time=t, data=msg.encode(), publish_time=t)
        self.poses_written += len(t_ns)

    def close(self) -> None:
        self.writer.finish()


def write_csv(path: Path, columns: tuple[str, ...], rows: list[dict[str, Any]]) -> None:
    """A table with a header row (written even with no rows, so "none" is distinguishable from "missing")."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=columns, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
