"""The Foxglove side: the MCAP's /foxglove/scene, and `serve --foxglove`'s WebSocket server checked by
a plain WebSocket client speaking the Foxglove WebSocket protocol (JSON ops, binary message data).

Real sockets on loopback; the schemas the live server advertises are compared with the ones a real
MCAP written by the recorder holds for the same topics.
"""

from __future__ import annotations

import json
import math
import re
import socket
import struct
from pathlib import Path

import fastjsonschema
import pytest
from mcap.reader import make_reader
from websockets.sync.client import connect

from experiment_server.recording import SessionRecorder
from experiment_server.recording.foxglove_live import LAYOUT_FILE, TOPICS, FoxgloveLive, layout_json
from experiment_server.recording.live import LiveSinks
from experiment_server.recording.scene import CMO_SIZE, SCENE_EVERY_NS, Workspace, scene_update
from experiment_server.recording.topics import FOXGLOVE_SCENE
from experiment_server.runner import NullRecorder
from protocols.codec import Encoder
from protocols.poses import pose_in_frame
from protocols.schema import message_types

SUBPROTOCOLS = ["foxglove.sdk.v1"]
"""The subprotocol of Foxglove's WebSocket protocol as foxglove-sdk 0.30 serves it (the app offers it; the
older name foxglove.websocket.v1 is refused with HTTP 400)."""


def _example(name: str) -> dict:
    return json.loads(json.dumps(message_types()[name].examples[0]))


def _feed(record, n_states: int, t0: int, enc: Encoder) -> None:
    """A short session's worth of messages: a goal, then gateway states and the CMO pose the server streams."""
    goal = _example("task_goal")
    record("stream", enc.message("task_goal", goal), t0)
    for i in range(n_states):
        t = t0 + (i + 1) * 5_000_000
        state = _example("gateway_state")
        state["cmo_pose"] = pose_in_frame(0.01 * i, 0.0, 0.9, t_ns=t)
        record("gateway", enc.message("gateway_state", state), t, "in")
        record("stream", enc.message("cmo_pose", state["cmo_pose"]), t)
    record("stream", enc.message("session_state", _example("session_state")), t0 + n_states * 5_000_000)
    record("session", enc.message("session_event", _example("session_event")), t0 + n_states * 5_000_000)


def _mcap_channels(tmp_path: Path, n_states: int = 400) -> tuple[dict, list]:
    rec = SessionRecorder(tmp_path / "s", session_id="S-test-1", strict=True, rrd=False, workspace=Workspace())
    _feed(lambda link, msg, t, d="out": rec.record(link, msg, direction=d, log_time_ns=t), n_states,
          rec.session_start_ns, Encoder())
    rec.close()
    with open(tmp_path / "s" / "session.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
        scenes = [(m.log_time, json.loads(m.data)) for _, _, m in reader.iter_messages(topics=[FOXGLOVE_SCENE])]
    return channels, scenes


def test_the_mcap_draws_the_region_its_nodes_the_cmo_the_goal_and_the_base(tmp_path: Path) -> None:
    channels, scenes = _mcap_channels(tmp_path)
    assert channels[FOXGLOVE_SCENE].name == "foxglove.SceneUpdate"
    validate = fastjsonschema.compile(json.loads(channels[FOXGLOVE_SCENE].data))
    for _, scene in scenes:
        validate(scene)
    # One with the goal, then at least one per second of session time (400 states = 2 s).
    times = [t for t, _ in scenes]
    assert len(scenes) >= 3 and all(b - a <= SCENE_EVERY_NS for a, b in zip(times, times[1:]))
    entities = {e["id"]: e for e in scenes[0][1]["entities"]}
    assert set(entities) == {"region", "nodes", "cmo", "base", "goal"}
    [loop] = entities["region"]["lines"]
    xs, ys = {p["x"] for p in loop["points"]}, {p["y"] for p in loop["points"]}
    assert loop["type"] == 1 and xs == {-1.0, 1.0} and ys == {-1.0, 1.0}  # the 2 m x 2 m region
    nodes = {(s["pose"]["position"]["x"], s["pose"]["position"]["y"]) for s in entities["nodes"]["spheres"]}
    assert nodes == {(x, y) for x in (-1.0, 0.0, 1.0) for y in (-1.0, 0.0, 1.0)}
    [cmo] = entities["cmo"]["cubes"]
    assert entities["cmo"]["frame_id"] == "cmo" and entities["cmo"]["frame_locked"]
    assert (cmo["size"]["x"], cmo["size"]["y"]) == CMO_SIZE[:2] == (1.37, 0.55)
    assert entities["base"]["frame_id"] == "base" and entities["base"]["frame_locked"]
    goal = _example("task_goal")["goal"]
    assert entities["goal"]["cubes"][0]["pose"] == goal["pose"]


def test_a_rotated_workspace_moves_its_nodes() -> None:
    ws = Workspace(x=2.0, y=1.0, yaw_rad=math.pi / 2, half_x=1.0, half_y=0.5)
    assert ws.world(1.0, 0.0) == pytest.approx((2.0, 2.0))
    assert len(ws.nodes()) == 9 and ws.nodes()[4] == (2.0, 1.0)


def _recv_json_until(ws, want: set[str]) -> dict[str, dict]:
    """Text ops until every topic in `want` has been advertised: {topic: channel}."""
    channels: dict[str, dict] = {}
    info = None
    while not want <= set(channels):
        frame = ws.recv(timeout=10)
        assert isinstance(frame, str)
        op = json.loads(frame)
        if op["op"] == "serverInfo":
            info = op
        elif op["op"] == "advertise":
            channels.update({c["topic"]: c for c in op["channels"]})
    assert info is not None and info["name"].startswith("comanip S-test-1")
    return channels


def test_the_live_server_advertises_the_mcaps_channels_and_sends_poses(tmp_path: Path) -> None:
    mcap_channels, _ = _mcap_channels(tmp_path, n_states=10)
    sink = FoxgloveLive(Workspace(), session_id="S-test-1", port=0)
    tee = LiveSinks(NullRecorder(), [sink])
    sink.open()
    try:
        assert sink.port and sink.host == "127.0.0.1"
        with connect(f"ws://127.0.0.1:{sink.port}", subprotocols=SUBPROTOCOLS) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            channels = _recv_json_until(ws, set(TOPICS))
            assert set(channels) == set(TOPICS)
            for topic, ch in channels.items():
                mcap_schema = mcap_channels[topic]  # the recorder wrote this topic too
                assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == \
                    ("json", mcap_schema.name, "jsonschema"), topic
                assert ch["schema"].encode() == mcap_schema.data, topic
            subs = {i + 1: ch for i, ch in enumerate(channels.values())}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": sid, "channelId": ch["id"]} for sid, ch in subs.items()]}))
            got: dict[str, list[tuple[int, dict]]] = {t: [] for t in TOPICS}
            enc = Encoder()

            def record(link, msg, t, d="out"):
                tee.on_message(link, d, msg, "gateway" if link == "gateway" else None, t_ns=t)

            t0 = 10_000_000_000
            while not all(got[t] for t in ("/foxglove/cmo_pose", "/foxglove/tf", FOXGLOVE_SCENE, "/session_state")):
                _feed(record, 20, t0, enc)
                t0 += 200_000_000
                while True:
                    try:
                        frame = ws.recv(timeout=1)
                    except TimeoutError:
                        break
                    if isinstance(frame, bytes):
                        assert frame[0] == 0x01  # MessageData: opcode, subscription id, log time, payload
                        sid, log_time = struct.unpack_from("<IQ", frame, 1)
                        got[subs[sid]["topic"]].append((log_time, json.loads(frame[13:])))
            _, pose = got["/foxglove/cmo_pose"][-1]
            assert pose["frame_id"] == "world" and pose["pose"]["position"]["z"] == 0.9
            assert {tf["child_frame_id"] for tf in got["/foxglove/tf"][0][1]["transforms"]} == \
                {"base", "cmo", "end_effector"}
            assert got["/session_state"][0][1]["type"] == "session_state"  # the comanip envelope, as in the MCAP
            validate = fastjsonschema.compile(json.loads(mcap_channels[FOXGLOVE_SCENE].data))
            for _, scene in got[FOXGLOVE_SCENE]:
                validate(scene)
            assert all(t >= 10_000_000_000 for t, _ in got["/foxglove/cmo_pose"])  # the session clock as log time
    finally:
        tee.close()
    assert sink.failed is None


def test_the_shipped_layout_is_the_generated_one_and_names_recorded_topics(tmp_path: Path) -> None:
    shipped = (Path(__file__).resolve().parents[1] / LAYOUT_FILE).read_text(encoding="utf-8")
    assert shipped == layout_json(), f"regenerate {LAYOUT_FILE} from experiment_server.recording.foxglove_live.layout_json()"
    channels, _ = _mcap_channels(tmp_path, n_states=10)
    text = json.dumps(json.loads(shipped))
    named = set(re.findall(r'"(/[a-z_/]+?)(?:\.[a-z_.]+)?"', text))
    assert named and named <= set(channels) | {"/session/session_event"}, named - set(channels)
    assert {"/foxglove/scene", "/foxglove/cmo_pose", "/session_state"} <= named


def _sdk(cls_name: str, obj):
    """Build foxglove-sdk's own message object from our JSON form: an unknown field or a wrong type raises."""
    import foxglove.messages as fm

    fields = {  # (class, field) -> class of its value (lists: of each item)
        ("SceneUpdate", "deletions"): "SceneEntityDeletion", ("SceneUpdate", "entities"): "SceneEntity",
        ("SceneEntityDeletion", "timestamp"): "Timestamp", ("SceneEntity", "timestamp"): "Timestamp",
        ("SceneEntity", "lifetime"): "Duration", ("SceneEntity", "metadata"): "KeyValuePair",
        ("SceneEntity", "cubes"): "CubePrimitive", ("SceneEntity", "spheres"): "SpherePrimitive",
        ("SceneEntity", "lines"): "LinePrimitive", ("SceneEntity", "texts"): "TextPrimitive",
        ("Pose", "position"): "Vector3", ("Pose", "orientation"): "Quaternion",
        ("LinePrimitive", "points"): "Point3", ("LinePrimitive", "colors"): "Color",
    }
    enums = {("LinePrimitive", "type"): {0: fm.LinePrimitiveLineType.LineStrip, 1: fm.LinePrimitiveLineType.LineLoop,
                                         2: fm.LinePrimitiveLineType.LineList},
             ("SceneEntityDeletion", "type"): {0: fm.SceneEntityDeletionType.MatchingId,
                                               1: fm.SceneEntityDeletionType.All}}
    kwargs = {}
    for key, value in obj.items():
        sub = fields.get((cls_name, key)) or {"pose": "Pose", "size": "Vector3", "color": "Color"}.get(key)
        if (cls_name, key) in enums:
            value = enums[(cls_name, key)][value]
        elif sub is not None and isinstance(value, list):
            value = [_sdk(sub, v) for v in value]
        elif sub is not None:
            value = _sdk(sub, value)
        elif isinstance(value, list):
            assert value == [], f"{cls_name}.{key}: a primitive kind this check does not know"
            continue
        kwargs[key] = value
    return getattr(fm, cls_name)(**kwargs)


def test_the_scene_is_foxglove_sdks_scene_update(tmp_path: Path) -> None:
    _, scenes = _mcap_channels(tmp_path, n_states=10)
    no_goal = scene_update(1, Workspace(), None)  # the goal deleted
    assert no_goal["deletions"] and not any(e["id"] == "goal" for e in no_goal["entities"])
    for scene in [s for _, s in scenes] + [no_goal]:
        encoded = _sdk("SceneUpdate", scene).encode()  # Foxglove's own definition takes every field
        assert len(encoded) > 500


def test_a_port_in_use_is_said_at_the_open() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        sink = FoxgloveLive(Workspace(), session_id="S-test-1", port=taken.getsockname()[1])
        with pytest.raises(RuntimeError, match="Address already in use"):
            sink.open()
