"""`SessionRecorder`: one `record` verb, two sinks (the MCAP file and the rerun recording).

Times: log time is the server's monotonic clock when the message was sent or
received; publish time is the sender's stamp moved onto the server clock with the
latest offset estimate for that peer. A fault in the rerun view is logged and the
session goes on (strict mode, for tests, raises instead): a logging fault must
never stop a trial.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any, Callable

from experiment_server.recording.mcap_sink import McapSink
from experiment_server.recording.topics import (FOXGLOVE_BASE, FOXGLOVE_CMO, FOXGLOVE_GOAL, FOXGLOVE_TF,
                                                Direction, Link, topic_for)
from protocols.codec import Message

log = logging.getLogger("comanip.recorder")

MCAP_NAME = "session.mcap"
RRD_NAME = "session.rrd"


def _tf(parent: str, child: str, pose: dict[str, Any]) -> dict[str, Any]:
    return {"timestamp": pose["timestamp"], "parent_frame_id": parent, "child_frame_id": child,
            "translation": pose["pose"]["position"], "rotation": pose["pose"]["orientation"]}


class SessionRecorder:
    """Records every message of a session into `folder/session.mcap` and `folder/session.rrd`."""

    def __init__(self, folder: Path, *, session_id: str, clock_ns: Callable[[], int] = time.monotonic_ns,
                 live: bool = False, rrd: bool = True, rerun_rate_hz: float = 50.0, strict: bool = False,
                 flush_interval_s: float = 1.0) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.session_id = session_id
        self._clock_ns = clock_ns
        self.strict = strict
        self.session_start_ns = clock_ns()
        self.wall_minus_mono_ns = time.time_ns() - self.session_start_ns
        self._offsets: dict[str, int] = {}
        self.view_errors = 0
        self.mcap = McapSink(self.folder / MCAP_NAME, flush_interval_s=flush_interval_s, metadata={
            "session_id": session_id,
            "session_start_ns": str(self.session_start_ns),
            "wall_minus_mono_ns": str(self.wall_minus_mono_ns),
            "clock": "experiment server time.monotonic_ns",
        })
        self.view = None
        if rrd or live:
            from experiment_server.recording.rerun_view import RerunView, open_recording

            rec = open_recording(session_id, str(self.folder / RRD_NAME) if rrd else None, live=live)
            self.view = RerunView(rec, session_start_ns=self.session_start_ns,
                                  wall_minus_mono_ns=self.wall_minus_mono_ns, rate_hz=rerun_rate_hz)

    def set_peer_offset(self, peer: str, offset_ns: int) -> None:
        """Latest estimate of peer clock - server clock, used to correct publish times."""
        self._offsets[peer] = offset_ns

    def record(self, link: Link, message: Message, *, direction: Direction = "out", peer: str | None = None,
               log_time_ns: int | None = None) -> None:
        log_time = self._clock_ns() if log_time_ns is None else log_time_ns
        offset = self._offsets.get(peer or "", 0) if direction == "in" else 0
        envelope = message.to_dict()
        topic = topic_for(link, message.type, direction, peer)
        self.mcap.write(topic, f"comanip.{message.type}", json.dumps(envelope, separators=(",", ":")).encode(),
                        log_time_ns=log_time, publish_time_ns=message.stamp_ns - offset)
        self._foxglove(link, message, log_time)
        if self.view is not None:
            try:
                self.view.on_message(topic, envelope, log_time)
            except Exception as exc:  # noqa: BLE001 - a viewer fault must not stop the session
                if self.strict:
                    raise
                self.view_errors += 1
                log.warning("rerun view failed on %s: %s", topic, exc)

    def _foxglove(self, link: Link, message: Message, log_time: int) -> None:
        p = message.payload
        pub = message.stamp_ns
        if message.type == "cmo_pose" and link == "stream":
            self.mcap.write_json(FOXGLOVE_CMO, "foxglove.PoseInFrame", p, log_time_ns=log_time, publish_time_ns=pub)
        elif message.type == "task_goal" and p.get("goal") is not None:
            self.mcap.write_json(FOXGLOVE_GOAL, "foxglove.PoseInFrame", p["goal"], log_time_ns=log_time,
                                 publish_time_ns=pub)
        elif message.type == "gateway_state" and link == "gateway":
            self.mcap.write_json(FOXGLOVE_BASE, "foxglove.PoseInFrame", p["base_pose"], log_time_ns=log_time,
                                 publish_time_ns=pub)
            transforms = [_tf("world", "base", p["base_pose"]), _tf("world", "cmo", p["cmo_pose"]),
                          _tf("world", "end_effector", p["ee_pose"])]
            self.mcap.write_json(FOXGLOVE_TF, "foxglove.FrameTransforms", {"transforms": transforms},
                                 log_time_ns=log_time, publish_time_ns=pub)

    def attach(self, name: str, media_type: str, data: bytes) -> None:
        """Store a file (the plan, the study file) inside the MCAP too."""
        self.mcap.add_attachment(name, media_type, data, time_ns=self._clock_ns())

    def close(self) -> None:
        self.mcap.close()
        if self.view is not None:
            self.view.rec.flush(timeout_sec=10.0)
            self.view.rec.disconnect()
