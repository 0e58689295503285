"""`serve --foxglove`: the session live in the Foxglove app, over foxglove-sdk's WebSocket server.

The server (foxglove-sdk, Rust, its own threads) listens on 127.0.0.1:8765 by default and
advertises the channels the MCAP's Foxglove topics have, with the same schemas (name, encoding
`jsonschema`, the same schema bytes) and messages built the same way:

- `/foxglove/cmo_pose`, `/foxglove/goal_pose`, `/foxglove/base_pose` (foxglove.PoseInFrame),
  `/foxglove/tf` (foxglove.FrameTransforms: world -> base, cmo, end_effector),
  `/foxglove/scene` (foxglove.SceneUpdate, experiment_server/recording/scene.py);
- `/session_state` and `/session/session_event` (the comanip envelopes, schema `comanip.<type>`,
  as in the MCAP) for the state and the session log.

It is fed like every live sink (live.py): the loop only enqueues; this sink's thread decodes and
logs to the channels, and the SDK sends to whoever is subscribed. Only the local WebSocket
server is used -- not Foxglove's remote-access gateway, the SDK's only part that talks to a
service -- so nothing leaves the PC unless `--foxglove-host` binds it elsewhere. Messages carry
the session clock as their log time.
"""

from __future__ import annotations

import json
import logging
from typing import Any

from experiment_server.recording.live import LiveSink
from experiment_server.recording.mcap_sink import FOXGLOVE_SCHEMAS, foxglove_schema
from experiment_server.recording.scene import SceneTracker, Workspace
from experiment_server.recording.topics import (FOXGLOVE_BASE, FOXGLOVE_CMO, FOXGLOVE_GOAL, FOXGLOVE_SCENE,
                                                FOXGLOVE_TF, topic_for)
from protocols.codec import Message, encode_message
from protocols.schema import envelope_schema

log = logging.getLogger("comanip.foxglove")

DEFAULT_PORT = 8765
POSE_TOPICS = {FOXGLOVE_CMO: "foxglove.PoseInFrame", FOXGLOVE_GOAL: "foxglove.PoseInFrame",
               FOXGLOVE_BASE: "foxglove.PoseInFrame", FOXGLOVE_TF: "foxglove.FrameTransforms",
               FOXGLOVE_SCENE: "foxglove.SceneUpdate"}
SESSION_TOPICS = {topic_for("stream", "session_state"): "comanip.session_state",
                  topic_for("session", "session_event"): "comanip.session_event"}
TOPICS = {**POSE_TOPICS, **SESSION_TOPICS}
"""Every channel the live server advertises, and its schema name."""


def schema_bytes(schema_name: str) -> bytes:
    """The schema data of a channel, exactly as the MCAP's channel has it (McapSink._schema_id)."""
    if schema_name.startswith("foxglove."):
        name = schema_name.removeprefix("foxglove.")
        assert name in FOXGLOVE_SCHEMAS
        return foxglove_schema(name)
    return json.dumps(envelope_schema(schema_name.removeprefix("comanip."))).encode()


def transforms(state: dict[str, Any]) -> dict[str, Any]:
    """foxglove.FrameTransforms of one gateway_state: world -> base, cmo, end_effector (as the recorder)."""
    def tf(child: str, pose: dict[str, Any]) -> dict[str, Any]:
        return {"timestamp": pose["timestamp"], "parent_frame_id": "world", "child_frame_id": child,
                "translation": pose["pose"]["position"], "rotation": pose["pose"]["orientation"]}

    return {"transforms": [tf("base", state["base_pose"]), tf("cmo", state["cmo_pose"]),
                           tf("end_effector", state["ee_pose"])]}


class FoxgloveLive(LiveSink):
    """foxglove-sdk's WebSocket server with the session's Foxglove channels and state."""

    name = "Foxglove server"
    links = frozenset({"stream", "gateway", "session"})

    def __init__(self, workspace: Workspace | None, *, session_id: str, host: str = "127.0.0.1",
                 port: int = DEFAULT_PORT) -> None:
        super().__init__()
        self.scene = SceneTracker(workspace) if workspace is not None else None
        self.session_id = session_id
        self.host = host
        self.requested_port = port
        self.port: int | None = None
        self._server: Any = None
        self._channels: dict[str, Any] = {}
        self.logged: dict[str, int] = {t: 0 for t in TOPICS}

    def start(self) -> None:
        import foxglove
        from foxglove import Channel, Context, Schema

        foxglove.set_log_level("WARN")
        self._context = Context()
        for topic, schema_name in TOPICS.items():
            if topic == FOXGLOVE_SCENE and self.scene is None:
                continue
            self._channels[topic] = Channel(topic, message_encoding="json", context=self._context, schema=Schema(
                name=schema_name, encoding="jsonschema", data=schema_bytes(schema_name)))
        self._server = foxglove.start_server(name=f"comanip {self.session_id}", host=self.host,
                                             port=self.requested_port, context=self._context)
        self.port = self._server.port

    def describe(self) -> str:
        return (f"Foxglove: ws://{self.host}:{self.port} (in the app: Open connection, Foxglove WebSocket; "
                "layout docs/foxglove-layout.json)")

    def _log(self, topic: str, data: bytes, t_ns: int) -> None:
        channel = self._channels.get(topic)
        if channel is not None:
            channel.log(data, log_time=max(0, t_ns))
            self.logged[topic] += 1

    def _log_json(self, topic: str, obj: dict[str, Any], t_ns: int) -> None:
        self._log(topic, json.dumps(obj, separators=(",", ":")).encode(), t_ns)

    def handle(self, kind: str, t_ns: int, item: Any) -> None:
        if kind != "message":
            return
        link, direction, message, _peer = item
        assert isinstance(message, Message)
        p = message.payload
        if link == "gateway" and message.type == "gateway_state" and direction == "in":
            self._log_json(FOXGLOVE_BASE, p["base_pose"], t_ns)
            self._log_json(FOXGLOVE_TF, transforms(p), t_ns)
            scene = self.scene.due(t_ns) if self.scene is not None else None
            if scene is not None:
                self._log_json(FOXGLOVE_SCENE, scene, t_ns)
        elif link == "stream" and message.type == "cmo_pose":
            self._log_json(FOXGLOVE_CMO, p, t_ns)
        elif link == "stream" and message.type == "task_goal":
            if p.get("goal") is not None:
                self._log_json(FOXGLOVE_GOAL, p["goal"], t_ns)
            if self.scene is not None:
                self._log_json(FOXGLOVE_SCENE, self.scene.on_goal(t_ns, p.get("goal")), t_ns)
        elif (link, message.type) in (("stream", "session_state"), ("session", "session_event")):
            self._log(topic_for(link, message.type), encode_message(message), t_ns)  # type: ignore[arg-type]

    def stop(self) -> None:
        if self._server is not None:
            self._server.stop()
            self._server = None
        for channel in self._channels.values():
            channel.close()
        self._channels.clear()


LAYOUT_FILE = "docs/foxglove-layout.json"
GATEWAY_STATE = topic_for("gateway", "gateway_state", "in")


def layout_json() -> str:
    """The Foxglove layout shipped as docs/foxglove-layout.json (foxglove-sdk's layout model, version 1):
    the 3D panel on the scene, tf and poses; plots of the CMO against the goal and, from a recording, the
    arm displacement and the participant's force; the session's states over time and its latest event."""
    import foxglove.layouts as fl

    def series(path: str, label: str) -> Any:
        return fl.PlotSeries(value=path, label=label, timestamp_method="receiveTime")

    three = fl.ThreeDeePanel(title="Workspace", config=fl.ThreeDeeConfig(
        follow_tf="world", topics={
            FOXGLOVE_SCENE: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
            FOXGLOVE_CMO: fl.BaseRendererPoseTopicSettings(visible=True, type="axis", axis_scale=0.3),
            FOXGLOVE_GOAL: fl.BaseRendererPoseTopicSettings(visible=True, type="axis", axis_scale=0.3),
            FOXGLOVE_BASE: fl.BaseRendererPoseTopicSettings(visible=True, type="axis", axis_scale=0.3)}))
    cmo = fl.PlotPanel(title="CMO and goal (m, world)", config=fl.PlotConfig(paths=[
        series(f"{FOXGLOVE_CMO}.pose.position.x", "CMO x"), series(f"{FOXGLOVE_CMO}.pose.position.y", "CMO y"),
        series(f"{FOXGLOVE_GOAL}.pose.position.x", "goal x"), series(f"{FOXGLOVE_GOAL}.pose.position.y", "goal y")],
        show_legend=True))
    arm = fl.PlotPanel(title="Arm displacement (m) and force (N): recordings", config=fl.PlotConfig(paths=[
        series(f"{GATEWAY_STATE}.payload.arm_displacement.x", "dp x"),
        series(f"{GATEWAY_STATE}.payload.arm_displacement.y", "dp y"),
        series(f"{GATEWAY_STATE}.payload.human_force.x", "human Fx"),
        series(f"{GATEWAY_STATE}.payload.human_force.y", "human Fy")], show_legend=True))
    states = fl.StateTransitionsPanel(title="Session state", config=fl.StateTransitionsConfig(paths=[
        fl.StateTransitionsSeries(value="/session_state.payload.state", label="state", timestamp_method="receiveTime"),
        fl.StateTransitionsSeries(value="/session_state.payload.task_index", label="task",
                                  timestamp_method="receiveTime")]))
    events = fl.RawMessagesPanel(title="Session log", config=fl.RawMessagesConfig(
        topic_path="/session/session_event.payload", expansion="all"))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=cmo), fl.SplitItem(content=arm), fl.SplitItem(content=states),
        fl.SplitItem(content=events)])
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three), fl.SplitItem(proportion=2, content=right)]))
    return json.dumps(json.loads(layout.to_json()), indent=2) + "\n"
