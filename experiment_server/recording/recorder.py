"""`SessionRecorder`: one `record` verb, two sinks (the MCAP file and the rerun recording).

Times: log time is the server's monotonic clock when the message was sent or
received; publish time is the sender's stamp moved onto the server clock with the
latest offset estimate for that peer; `wall_minus_mono_ns` (in the MCAP's session
metadata) is the wall clock minus the server's clock. A fault in the rerun view is
logged and the session goes on (strict mode, for tests, raises instead): a logging
fault must never stop a trial.
"""

from __future__ import annotations

import json
import logging
import re
import time
from pathlib import Path
from typing import Any, Callable

from experiment_server.recording.mcap_sink import McapSink
from experiment_server.recording.scene import SceneTracker, Workspace
from experiment_server.recording.topics import (FOXGLOVE_BASE, FOXGLOVE_CMO, FOXGLOVE_GOAL, FOXGLOVE_SCENE,
                                                FOXGLOVE_TF, Direction, Link, topic_for)
from protocols.codec import Message, encode_message

log = logging.getLogger("comanip.recorder")

MCAP_NAME = "session.mcap"
RRD_NAME = "session.rrd"


def _tf(parent: str, child: str, pose: dict[str, Any]) -> dict[str, Any]:
    return {"timestamp": pose["timestamp"], "parent_frame_id": parent, "child_frame_id": child,
            "translation": pose["pose"]["position"], "rotation": pose["pose"]["orientation"]}


_OWN_ENVELOPE = re.compile(rb'\{"type":"[a-z_]+","version":\d+,"seq":\d+,"stamp_ns":-?\d+,"payload":')
"""The start of an envelope as `protocols.codec.encode_message` writes it: its payload is the rest."""


def payload_bytes(data: bytes) -> bytes | None:
    """The payload's JSON inside an envelope encoded by `encode_message`, without decoding it (else None)."""
    m = _OWN_ENVELOPE.match(data)
    if m is None or not data.endswith(b"}"):
        return None
    return data[m.end():-1]


class SessionRecorder:
    """Records every message of a session into `folder/session.mcap` and `folder/session.rrd`.

    `record(link, message)` takes a decoded message; `record_encoded(...)` takes the envelope's
    bytes as they crossed the wire (what the recorder process receives): it decodes a message
    only when a Foxglove copy or the rerun view needs its payload.
    """

    def __init__(self, folder: Path, *, session_id: str, clock_ns: Callable[[], int] = time.monotonic_ns,
                 live: bool = False, rrd: bool = True, rerun_rate_hz: float = 50.0, strict: bool = False,
                 flush_interval_s: float | None = 1.0, session_start_ns: int | None = None,
                 wall_minus_mono_ns: int | None = None, workspace: Workspace | None = None) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.session_id = session_id
        self._clock_ns = clock_ns
        self.strict = strict
        self.session_start_ns = clock_ns() if session_start_ns is None else session_start_ns
        self.wall_minus_mono_ns = time.time_ns() - clock_ns() if wall_minus_mono_ns is None else wall_minus_mono_ns
        self._offsets: dict[str, int] = {}
        self.view_errors = 0
        self.records = 0  # messages recorded (the Foxglove copies not counted)
        self.mcap = McapSink(self.folder / MCAP_NAME, flush_interval_s=flush_interval_s, metadata={
            "session_id": session_id,
            "session_start_ns": str(self.session_start_ns),
            "wall_minus_mono_ns": str(self.wall_minus_mono_ns),
            "clock": "experiment server time.monotonic_ns",
        })
        # The Foxglove 3D scene (/foxglove/scene) needs the study's region: given, or from the
        # session folder's study.yaml (what `comanip serve` records); without either, no scene.
        workspace = workspace or Workspace.of_folder(self.folder)
        self.scene = SceneTracker(workspace) if workspace is not None else None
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
        self.record_encoded(link, message.type, topic_for(link, message.type, direction, peer),
                            encode_message(message), log_time_ns=log_time,
                            publish_time_ns=message.stamp_ns - offset, envelope=message.to_dict())

    def record_encoded(self, link: str, type_name: str, topic: str, data: bytes, *, log_time_ns: int,
                       publish_time_ns: int, envelope: dict[str, Any] | None = None) -> None:
        """Write one message given as its envelope's bytes; `envelope` if the caller has it decoded."""
        self.mcap.write(topic, f"comanip.{type_name}", data, log_time_ns=log_time_ns, publish_time_ns=publish_time_ns)
        self.records += 1
        if type_name == "cmo_pose" and link == "stream":
            pose = payload_bytes(data)
            if pose is not None:  # the payload is a PoseInFrame already: copy its bytes
                self.mcap.write(FOXGLOVE_CMO, "foxglove.PoseInFrame", pose, log_time_ns=log_time_ns,
                                publish_time_ns=publish_time_ns)
            else:
                envelope = envelope or json.loads(data)
                self.mcap.write_json(FOXGLOVE_CMO, "foxglove.PoseInFrame", envelope["payload"],
                                     log_time_ns=log_time_ns, publish_time_ns=publish_time_ns)
        elif (type_name == "gateway_state" and link == "gateway") or type_name == "task_goal":
            envelope = envelope or json.loads(data)
            self._foxglove(type_name, envelope, log_time_ns, publish_time_ns)
        if self.view is not None and self.view.wants(type_name, log_time_ns):
            try:
                self.view.on_message(topic, envelope or json.loads(data), log_time_ns)
            except Exception as exc:  # noqa: BLE001 - a viewer fault must not stop the session
                if self.strict:
                    raise
                self.view_errors += 1
                log.warning("rerun view failed on %s: %s", topic, exc)

    def _foxglove(self, type_name: str, envelope: dict[str, Any], log_time: int, pub: int) -> None:
        p = envelope["payload"]
        if type_name == "task_goal":
            if p.get("goal") is not None:
                self.mcap.write_json(FOXGLOVE_GOAL, "foxglove.PoseInFrame", p["goal"], log_time_ns=log_time,
                                     publish_time_ns=pub)
            if self.scene is not None:
                self.mcap.write_json(FOXGLOVE_SCENE, "foxglove.SceneUpdate", self.scene.on_goal(log_time, p.get("goal")),
                                     log_time_ns=log_time, publish_time_ns=log_time)
            return
        scene = self.scene.due(log_time) if self.scene is not None else None
        if scene is not None:
            self.mcap.write_json(FOXGLOVE_SCENE, "foxglove.SceneUpdate", scene, log_time_ns=log_time,
                                 publish_time_ns=log_time)
        self.mcap.write_json(FOXGLOVE_BASE, "foxglove.PoseInFrame", p["base_pose"], log_time_ns=log_time,
                             publish_time_ns=pub)
        transforms = [_tf("world", "base", p["base_pose"]), _tf("world", "cmo", p["cmo_pose"]),
                      _tf("world", "end_effector", p["ee_pose"])]
        self.mcap.write_json(FOXGLOVE_TF, "foxglove.FrameTransforms", {"transforms": transforms},
                             log_time_ns=log_time, publish_time_ns=pub)

    def attach(self, name: str, media_type: str, data: bytes) -> None:
        """Store a file (the plan, the study file) inside the MCAP too."""
        self.mcap.add_attachment(name, media_type, data, time_ns=self._clock_ns())

    def flush(self) -> None:
        """Close the MCAP's open chunk (a crash keeps it) and send the rerun view's collected columns."""
        self.mcap.flush()
        if self.view is not None:
            self._view_flush()

    def _view_flush(self) -> None:
        try:
            self.view.flush()  # type: ignore[union-attr]
        except Exception as exc:  # noqa: BLE001 - a viewer fault must not stop the session
            if self.strict:
                raise
            self.view_errors += 1
            log.warning("rerun view failed to send its columns: %s", exc)

    def close(self) -> None:
        if self.view is not None:
            self._view_flush()
        self.mcap.close()
        if self.view is not None:
            try:
                self.view.rec.flush(timeout_sec=10.0)
            except RuntimeError as exc:  # the live viewer was closed or never reachable: the file still closes
                self.view_errors += 1
                log.warning("rerun: a viewer did not take the end of the recording (%s); closing the file", exc)
            self.view.rec.disconnect()
