"""Recorder: real MCAP and .rrd files checked by their readers and by the rerun CLI."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import textwrap
from collections import Counter
from pathlib import Path

import fastjsonschema
import pytest
from mcap.reader import make_reader
import rerun.chunk as rc

from experiment_server.recording import SessionRecorder
from experiment_server.recording.recover import recover
from experiment_server.recording.replay import mcap_to_rrd, read_envelopes
from experiment_server.recording.rerun_cli import run as rerun_cli
from protocols.codec import Encoder
from protocols.poses import pose_in_frame
from protocols.schema import message_types


def _example(name: str) -> dict:
    return json.loads(json.dumps(message_types()[name].examples[0]))


def record_session(folder: Path, n_states: int = 400) -> SessionRecorder:
    rec = SessionRecorder(folder, session_id="S-test-1", strict=True)
    enc = Encoder()
    t0 = rec.session_start_ns
    for i in range(n_states):
        t = t0 + i * 5_000_000
        if i % 100 == 0:
            goal = _example("task_goal")
            goal["task_index"] = i // 100
            rec.record("stream", enc.message("task_goal", goal), log_time_ns=t)
            rec.record("session", enc.message("session_event", _example("session_event")), log_time_ns=t)
            rec.record("session", enc.message("operator_action", _example("operator_action")), log_time_ns=t)
        state = _example("gateway_state")
        state["tick"] = i
        state["cmo_pose"] = pose_in_frame(i * 0.002, 0.0, 0.9, t_ns=t)
        rec.record("gateway", enc.message("gateway_state", state), direction="in", log_time_ns=t)
        rec.record("stream", enc.message("cmo_pose", state["cmo_pose"]), log_time_ns=t)
    rec.record("headset", enc.message("tlx_answer", _example("tlx_answer")), direction="in", peer="headset-1",
               log_time_ns=t0 + n_states * 5_000_000)
    rec.close()
    return rec


def entity_paths(rrd: Path) -> set[str]:
    return set(rc.RrdReader(str(rrd)).store().schema().entity_paths())


def temporal_rows(rrd: Path) -> Counter:
    """Rows logged on the timelines per entity (static rows not counted), from the store's summary."""
    rows: Counter = Counter()
    for line in rc.RrdReader(str(rrd)).store().summary().splitlines():
        m = re.match(r"^(\S+) rows=(\d+) static=(True|False)", line)
        if m and m[3] == "False":
            rows[m[1]] += int(m[2])
    return rows


def test_session_files_pass_reader_and_rerun_checks(tmp_path: Path) -> None:
    rec = record_session(tmp_path / "s")
    mcap_path, rrd_path = tmp_path / "s" / "session.mcap", tmp_path / "s" / "session.rrd"
    assert rerun_cli("mcap", "check", str(mcap_path)).returncode == 0
    assert rerun_cli("rrd", "verify", str(rrd_path)).returncode == 0
    with open(mcap_path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary.statistics.message_count == rec.mcap.messages
        counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
        assert counts["/gateway/in/gateway_state"] == 400
        assert counts["/cmo_pose"] == 400
        assert counts["/foxglove/cmo_pose"] == 400
        assert counts["/foxglove/tf"] == 400
        assert counts["/headset/headset-1/in/tlx_answer"] == 1
        schemas = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
        assert schemas["/foxglove/cmo_pose"].name == "foxglove.PoseInFrame"
        assert schemas["/foxglove/tf"].name == "foxglove.FrameTransforms"
        assert schemas["/cmo_pose"].name == "comanip.cmo_pose"
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        assert summary.chunk_indexes and {c.compression for c in summary.chunk_indexes} == {"zstd"}
        validators = {sid: fastjsonschema.compile(json.loads(s.data)) for sid, s in summary.schemas.items()}
        for schema, channel, message in reader.iter_messages():
            validators[schema.id](json.loads(message.data))  # every message matches its channel schema


def test_replayed_rrd_has_the_live_entities(tmp_path: Path) -> None:
    record_session(tmp_path / "s", n_states=420)  # 105 decimated states: not a whole number of batches
    live = tmp_path / "s" / "session.rrd"
    replayed = tmp_path / "replayed.rrd"
    n = mcap_to_rrd(tmp_path / "s" / "session.mcap", replayed)
    assert n > 800
    assert rerun_cli("rrd", "verify", str(replayed)).returncode == 0
    live_entities = entity_paths(live)
    assert "/world/cmo" in live_entities and "/plots/base_velocity" in live_entities
    assert entity_paths(replayed) == live_entities
    # every decimated gateway state (420 at 200 Hz -> 105 at 50 Hz) reached rerun, live and replayed
    rows = temporal_rows(live)
    assert rows["/plots/forces"] == rows["/world/cmo"] == rows["/world/ee"] == 105
    assert temporal_rows(replayed) == rows


WRITER = textwrap.dedent("""
    import sys, time, json
    from experiment_server.recording.mcap_sink import McapSink
    sink = McapSink(sys.argv[1], flush_interval_s=3600)  # flush only when told to, below
    i = 0
    while True:
        sink.write_json("/cmo_pose", "foxglove.PoseInFrame",
                        {"timestamp": {"sec": 0, "nsec": i}, "frame_id": "world",
                         "pose": {"position": {"x": i, "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}},
                        log_time_ns=i, publish_time_ns=i)
        i += 1
        if i % 250 == 0:
            sink.flush()
            print(i, flush=True)
        if i >= 1000 + 125:
            time.sleep(60)  # killed here, with 125 unflushed messages in the open chunk
""")


def test_recover_after_kill_keeps_everything_up_to_last_flush(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True)
    flushed = 0
    for line in proc.stdout:
        flushed = int(line)
        if flushed >= 1000:
            break
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert rerun_cli("mcap", "check", str(path)).returncode != 0  # the killed file has no footer
    fixed = tmp_path / "fixed.mcap"
    report = recover(path, fixed)
    assert report.messages >= flushed
    assert rerun_cli("mcap", "check", str(fixed)).returncode == 0
    with open(fixed, "rb") as f:
        assert make_reader(f, validate_crcs=True).get_summary().statistics.message_count == report.messages


def test_recover_refuses_to_overwrite_its_input(tmp_path: Path) -> None:
    record_session(tmp_path / "s", n_states=10)
    with pytest.raises(ValueError):
        recover(tmp_path / "s" / "session.mcap", tmp_path / "s" / "session.mcap")


def test_replay_reads_a_killed_file_by_linear_scan(tmp_path: Path) -> None:
    record_session(tmp_path / "s", n_states=50)
    src = (tmp_path / "s" / "session.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src[: len(src) - 200])  # footer and summary gone
    meta, rows = read_envelopes(cut)
    assert meta["session_id"] == "S-test-1"
    assert sum(1 for _ in rows) > 0


def test_a_live_viewer_that_is_gone_at_the_end_does_not_stop_the_file_closing(tmp_path: Path) -> None:
    """The operator closed the live viewer's window (or it never came up): the session's end still
    closes session.rrd whole, and says why it could not reach the viewer."""
    import socket

    import rerun as rr

    from experiment_server.recording.rerun_view import blueprint

    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        dead = s.getsockname()[1]
    rec = SessionRecorder(tmp_path / "s", session_id="S-test-1")
    assert rec.view is not None
    rec.view.rec.set_sinks(rr.FileSink(str(tmp_path / "s" / "session.rrd")),
                           rr.GrpcSink(f"rerun+http://127.0.0.1:{dead}/proxy"), default_blueprint=blueprint())
    enc = Encoder()
    t0 = rec.session_start_ns
    for i in range(50):
        state = _example("gateway_state")
        state["tick"] = i
        state["cmo_pose"] = pose_in_frame(i * 0.002, 0.0, 0.9, t_ns=t0 + i * 5_000_000)
        rec.record("gateway", enc.message("gateway_state", state), direction="in", log_time_ns=t0 + i * 5_000_000)
    rec.close()  # no exception
    assert rerun_cli("rrd", "verify", str(tmp_path / "s" / "session.rrd")).returncode == 0
    assert "/world/cmo" in entity_paths(tmp_path / "s" / "session.rrd")
