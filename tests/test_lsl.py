"""LSL outlets: real pylsl inlets on loopback receive a demo session's markers and streams, and each
marker's LSL timestamp, mapped through the offset the MCAP records, is its MCAP message's log time.

liblsl is configured for this machine only (experiment_server/recording/lsl_outlets.py
LOOPBACK_CONFIG) in this process and in the server's: no discovery packet leaves loopback.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pylsl
import pytest
from mcap.reader import make_reader

from experiment_server.recording.lsl_outlets import (CMO_CHANNELS, CMO_STREAM, MARKER_STREAM, STATE_CHANNELS,
                                                     STATE_STREAM, LslOutlets, LslSettings, MarkerBuilder,
                                                     configure_lsl)
from experiment_server.recording.live import LIVE_NICE, LiveSink, LiveSinks
from experiment_server.runner import NullRecorder
from experiment_server.session import TrialEnd, TrialStart
from experiment_server.sessions import create_session, open_db, utc_now
from experiment_server.study import StudyError, load_study, load_study_text
from experiment_server.participants import new_participant_id
from protocols.codec import Encoder
from experiment_server.testing.stack import REALTIME, free_port
from test_session_integration import SPEED
from test_xdf import stream_xml, write_xdf

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "paper.yaml"

configure_lsl("machine")


def _session(tmp_path: Path):
    study = load_study(PAPER)
    db = open_db(tmp_path)
    db.bind_study(study.name)
    pid = new_participant_id()
    db.add_participant(pid, study.name, utc_now())
    return db, create_session(db, tmp_path, study, pid)


def test_the_lsl_section_of_the_study_file() -> None:
    text = PAPER.read_text(encoding="utf-8")
    off = load_study_text(text)
    assert not off.lsl_enabled and off.lsl_network == "machine"
    on = load_study_text(text + "\nlsl:\n  enabled: true\n  rate_hz: 100\n")
    assert on.lsl_enabled and on.lsl_rate_hz == 100 and on.lsl_network == "machine"
    with pytest.raises(StudyError, match="lsl.network"):
        load_study_text(text + "\nlsl:\n  network: internet\n")


def test_markers_keep_no_free_text_unless_the_study_does() -> None:
    enc = Encoder()
    note = enc.message("operator_action", {"action": "note", "args": {"text": "[redacted]"}, "ok": True, "reason": ""})
    abort = TrialEnd(0, 2, 1, "aborted", 10, reason="operator_abort: she sneezed")
    redacting, keeping = MarkerBuilder(keep_free_text=False), MarkerBuilder(keep_free_text=True)
    [(_, m)] = redacting.message(5, "session", note)
    assert m["event"] == "note" and "args" not in m and m["topic"] == "/session/operator_action"
    [(_, m)] = keeping.message(5, "session", note)
    assert m["args"] == {"text": "[redacted]"}
    redacting.record(10, "trial_end", abort)
    keeping.record(10, "trial_end", abort)
    assert redacting.take_pending(11)[0][1]["reason"] == "operator_abort"
    assert keeping.take_pending(11)[0][1]["reason"] == "operator_abort: she sneezed"


def test_a_record_marker_takes_its_steps_message_time() -> None:
    enc = Encoder()
    b = MarkerBuilder(keep_free_text=False)
    change = enc.message("session_event", {"event": "state_changed", "state": "task_go",
                                           "detail": {"from": "task_pause", "to": "task_go"}})
    b.message(1_000, "session", change)
    [(t, go)] = b.record(1_050, "trial_begin", TrialStart(0, 3, "t_x+", 1, "B", 990, (1.0, 0.0, 0.0), (0.0, 0.0), None))
    assert (t, go["event"], go["seq"], go["task_index"]) == (1_000, "go", change.seq, 3)
    assert b.record(2_000, "trial_end", TrialEnd(0, 3, 1, "completed", 2_000)) == []  # held for its step's message
    after = enc.message("session_event", {"event": "state_changed", "state": "task_pause",
                                          "detail": {"from": "task_go", "to": "task_pause"}})
    out = b.message(2_010, "session", after)
    assert [(t, m["event"], m["seq"]) for t, m in out][:2] == [(2_010, "task_completed", after.seq),
                                                              (2_010, "state", after.seq)]


def test_outlets_describe_themselves_and_keep_their_source_ids(tmp_path: Path) -> None:
    db, session = _session(tmp_path)
    try:
        first = LslOutlets(session, LslSettings(True, "machine", 50.0), clock_ns=time.monotonic_ns, version="t")
        first.open()
        try:
            streams = {s.name(): s for s in pylsl.resolve_byprop("source_id", first.source_id(MARKER_STREAM), 1, 10)
                       + pylsl.resolve_byprop("source_id", first.source_id(CMO_STREAM), 1, 10)
                       + pylsl.resolve_byprop("source_id", first.source_id(STATE_STREAM), 1, 10)}
            assert set(streams) == {MARKER_STREAM, CMO_STREAM, STATE_STREAM}
            inlet = pylsl.StreamInlet(streams[STATE_STREAM])
            info = inlet.info(timeout=10)
            assert info.nominal_srate() == 50.0 and info.channel_count() == len(STATE_CHANNELS)
            assert info.get_channel_labels() == [c[0] for c in STATE_CHANNELS]
            assert info.get_channel_units() == [c[1] for c in STATE_CHANNELS]
            meta = info.desc().child("comanip")
            assert meta.child_value("session_id") == session.session_id
            assert meta.child_value("participant_id") == session.participant_id
            assert meta.child_value("study_sha256") == session.row.study_sha256
            cmo = pylsl.StreamInlet(streams[CMO_STREAM]).info(timeout=10)
            assert cmo.get_channel_labels() == [c[0] for c in CMO_CHANNELS]
            assert streams[MARKER_STREAM].channel_format() == pylsl.cf_string
            assert streams[MARKER_STREAM].nominal_srate() == pylsl.IRREGULAR_RATE
            inlet.close_stream()
        finally:
            first.close()
        # The same session served again (a restart): the same source ids, so LabRecorder reconnects.
        again = LslOutlets(session, LslSettings(True, "machine", 50.0), clock_ns=time.monotonic_ns)
        assert [again.source_id(s) for s in (MARKER_STREAM, CMO_STREAM, STATE_STREAM)] == \
            [first.source_id(s) for s in (MARKER_STREAM, CMO_STREAM, STATE_STREAM)]
        assert first.source_id(MARKER_STREAM) == f"comanip/{session.session_id}/{session.participant_id}/{MARKER_STREAM}"
    finally:
        db.close()


class FoxgloveWatcher:
    """A Foxglove WebSocket client on a thread: connects (retrying while the server starts), subscribes to
    every channel and counts the messages per topic."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.received: dict[str, int] = {}
        self.last_state: dict | None = None
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from websockets.exceptions import ConnectionClosed
        from websockets.sync.client import connect

        try:
            while not self._stop.is_set():
                try:
                    ws = connect(f"ws://127.0.0.1:{self.port}", subprotocols=["foxglove.sdk.v1"], open_timeout=2)
                    break
                except OSError:
                    time.sleep(0.5)
            else:
                return
            with ws:
                subs: dict[int, str] = {}
                while not self._stop.is_set():
                    try:
                        frame = ws.recv(timeout=0.5)
                    except TimeoutError:
                        continue
                    if isinstance(frame, str):
                        op = json.loads(frame)
                        if op["op"] == "advertise":
                            new = {len(subs) + i + 1: c for i, c in enumerate(op["channels"])}
                            subs.update({sid: c["topic"] for sid, c in new.items()})
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                                {"id": sid, "channelId": c["id"]} for sid, c in new.items()]}))
                    elif frame[0] == 0x01:
                        topic = subs[struct.unpack_from("<I", frame, 1)[0]]
                        self.received[topic] = self.received.get(topic, 0) + 1
                        if topic == "/session_state":
                            self.last_state = json.loads(frame[13:])
        except ConnectionClosed:
            return  # the server stopped with the session
        except Exception as exc:  # noqa: BLE001 - reported by the test
            if not self._stop.is_set():
                self.error = exc

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)


def _mcap(path: Path) -> tuple[int, dict[tuple[str, int], int]]:
    """The LSL offset recorded in the MCAP and {(topic, envelope seq): log time} of the marker sources."""
    offsets, log_times = [], {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(
                topics=["/clock_offset", "/session/session_event", "/session/operator_action", "/task_goal"]):
            env = json.loads(message.data)
            if channel.topic == "/clock_offset":
                if env["payload"]["peer"] == "lsl":
                    offsets.append(env["payload"]["offset_ns"])
            else:
                log_times[(channel.topic, env["seq"])] = message.log_time
    assert len(offsets) == 1, offsets  # one run of the server, one offset
    return offsets[0], log_times


@pytest.mark.timeout(1800)  # a hang guard; the demo ends by itself (a loaded machine makes it slow, not wrong)
def test_markers_of_a_demo_session_map_onto_the_mcap_within_1_ms(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    study = tmp_path / "study.yaml"  # the paper's, with the server waiting for this test's inlet (as for LabRecorder)
    study.write_text(PAPER.read_text(encoding="utf-8") + "\nlsl:\n  enabled: false\n  wait_for_recorder_s: 1200\n",
                     encoding="utf-8")
    fox_port = free_port()
    fox = FoxgloveWatcher(fox_port)  # and `serve --foxglove`, through the demo, watched by a plain WebSocket client
    proc = subprocess.Popen([sys.executable, "-m", "comanip", "demo", "--sets", "1", "--out", str(out), "--lsl",
                             "--study", str(study), "--foxglove", str(fox_port),
                             "--speed", f"{SPEED:g}", *(["--realtime"] if REALTIME else [])],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                            start_new_session=True)
    markers: list[tuple[float, dict]] = []
    cmo: list[tuple[float, list[float]]] = []
    inlets: dict[str, pylsl.StreamInlet] = {}
    try:
        while len(inlets) < 2 and proc.poll() is None:  # the server waits for the marker inlet before its first step
            for name in (MARKER_STREAM, CMO_STREAM):
                if name not in inlets:
                    found = pylsl.resolve_byprop("name", name, 1, 0.5)
                    if found:
                        inlets[name] = pylsl.StreamInlet(found[0], max_buflen=600)
                        inlets[name].open_stream(timeout=10)
        assert len(inlets) == 2, "the demo ended before its LSL streams were found on loopback"

        def drain(timeout: float) -> None:
            while (got := inlets[MARKER_STREAM].pull_sample(timeout=timeout))[0] is not None:
                markers.append((got[1], json.loads(got[0][0])))
                timeout = 0.0
            chunk, stamps = inlets[CMO_STREAM].pull_chunk(timeout=0.0)
            cmo.extend(zip(stamps, chunk))

        marker_xml = inlets[MARKER_STREAM].info(timeout=10).as_xml()
        while proc.poll() is None:
            drain(0.2)
        drain(1.0)
        output = proc.stdout.read() if proc.stdout else ""
        assert proc.returncode == 0, output[-3000:]
    finally:
        if proc.poll() is None:  # a failure: the demo and the processes it started go together
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        for inlet in inlets.values():
            inlet.close_stream()
        fox.stop()

    [folder] = list((out / "data" / "sessions").iterdir())
    offset_ns, log_times = _mcap(folder / "session.mcap")
    with open(folder / "session.mcap", "rb") as f:  # the recorder drew the study's scene from the folder's study.yaml
        scenes = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/foxglove/scene"])]
    assert scenes and {e["id"] for e in scenes[-1]["entities"]} >= {"region", "nodes", "cmo", "base"}
    assert fox.error is None, fox.error
    assert {"/foxglove/cmo_pose", "/foxglove/tf", "/foxglove/scene", "/session_state"} <= set(fox.received), fox.received
    assert fox.last_state["payload"]["session_id"] == folder.name
    events = [m["event"] for _, m in markers]
    assert {"session_started", "set_begin", "set_end", "goal_shown", "tlx_start", "tlx_end", "survey_start", "survey_end"} <= set(events), \
        [(m["event"], m.get("to")) for _, m in markers]
    for ts, marker in markers:
        log_time = log_times[(marker["topic"], marker["seq"])]
        assert abs(round(ts * 1e9) - offset_ns - log_time) < 1_000_000, (marker, ts, log_time)
    # Every attempt of trials.csv has its go and its end, with set, task and attempt.
    with open(folder / "tables" / "trials.csv", newline="") as f:
        trials = {(int(r["set_index"]), int(r["task_index"]), int(r["attempt"])): r["status"] for r in csv.DictReader(f)}
    key = lambda m: (m["set_index"], m["task_index"], m["attempt"])  # noqa: E731
    assert {key(m) for _, m in markers if m["event"] == "go"} == set(trials)
    assert {key(m): m["event"].removeprefix("task_") for _, m in markers
            if m["event"] in ("task_completed", "task_aborted")} == trials
    assert sum(status == "completed" for status in trials.values()) == 8
    assert len(cmo) > 100 and all(len(sample) == len(CMO_CHANNELS) for _, sample in cmo)
    assert all(b[0] > a[0] for a, b in zip(cmo, cmo[1:]))  # stamped by the gateway's clock, in order
    # Decimated to rate_hz (50) on the session clock: the gateway's 200 Hz states, one in four.
    assert float(np.median(np.diff([t for t, _ in cmo]))) == pytest.approx(0.020, abs=0.001)

    # LabRecorder on another PC: its clock 1000 s ahead; an eye tracker at 60 Hz beside the session's streams.
    shift, first, last = 1000.0, cmo[0][0], cmo[-1][0]
    eye_t = [first + i / 60 for i in range(int((last - first) * 60))]
    write_xdf(tmp_path / "lab.xdf", [
        {"xml": marker_xml, "fmt": "string", "stamps": [t + shift for t, _ in markers],
         "samples": [[json.dumps(m)] for _, m in markers]},
        {"xml": stream_xml("EyeTracker", "Gaze", ["pupil_mm"], 60.0, "double64"), "fmt": "double64",
         "stamps": [t + shift for t in eye_t], "samples": [[t] for t in eye_t]}])
    analysed = subprocess.run([sys.executable, "-m", "comanip", "analyze", str(folder), "--out", str(tmp_path / "an"),
                               "--xdf", str(tmp_path / "lab.xdf")], capture_output=True, text=True, cwd=ROOT,
                              timeout=600)
    assert analysed.returncode == 0, analysed.stderr[-3000:]
    with open(tmp_path / "an" / "tables" / "xdf_streams.csv", newline="") as f:
        [summary] = list(csv.DictReader(f))
    assert summary["method"] == "markers" and int(summary["markers_used"]) == len(markers)
    assert float(summary["marker_spread_ms"]) < 1.0
    with open(tmp_path / "an" / "tables" / "xdf_EyeTracker.csv", newline="") as f:
        gaze = list(csv.DictReader(f))
    with open(folder / "tables" / "trials.csv", newline="") as f:
        windows = {(int(r["set_index"]), int(r["task_index"]), int(r["attempt"])):
                   (int(r["go_ns"]), int(r["completed_ns"] or r["ended_ns"])) for r in csv.DictReader(f)}
    eye = np.array(eye_t)
    for key, (go_ns, end_ns) in windows.items():
        rows = [r for r in gaze if (int(r["set_index"]), int(r["task_index"]), int(r["attempt"])) == key]
        # The eye samples whose own LSL time (their value) falls in the attempt, the window mapped by the MCAP's offset.
        lo, hi = (go_ns + offset_ns) / 1e9, (end_ns + offset_ns) / 1e9
        expected = int(((eye >= lo) & (eye <= hi)).sum())
        assert abs(len(rows) - expected) <= 1, (key, len(rows), expected)
        for r in rows:
            assert float(r["t_from_go_s"]) >= 0 and r["status"] == trials[key]
            assert float(r["pupil_mm"]) - float(r["t_from_go_s"]) == pytest.approx(lo, abs=1e-3)


class _Primary(NullRecorder):
    def __init__(self) -> None:
        self.times: list[int] = []

    def on_message(self, link, direction, message, peer, *, t_ns=None, data=None) -> None:
        self.times.append(t_ns)


class _StuckSink(LiveSink):
    """A sink whose thread is held (a starved machine, a slow consumer) until released; or fails."""

    name = "stuck sink"

    def __init__(self, fail: bool = False) -> None:
        super().__init__()
        self.release = threading.Event()
        self.fail = fail
        self.times: list[int] = []

    def handle(self, kind, t_ns, item) -> None:
        if self.fail:
            raise RuntimeError("broken on purpose")
        self.release.wait()
        self.times.append(t_ns)


def test_a_held_or_broken_live_sink_never_holds_up_the_loop_nor_the_recording() -> None:
    primary, held, broken = _Primary(), _StuckSink(), _StuckSink(fail=True)
    tee = LiveSinks(primary, [held, broken])
    held.open()
    broken.open()
    enc = Encoder()
    for _ in range(5_000):  # the loop's hooks return while the held sink has not taken one message
        tee.on_message("session", "out", enc.message("session_event", {"event": "note", "state": "consent",
                                                                       "detail": {}}), None)
    assert len(primary.times) == 5_000 and held.times == []
    held.release.set()
    tee.close()
    assert held.times == primary.times  # every message, with the primary's log time
    assert isinstance(broken.failed, RuntimeError) and broken.handled == 0


def test_a_live_sinks_thread_runs_ordinary_and_niced() -> None:
    """The sink's thread lowers itself to nice LIVE_NICE (and would leave SCHED_FIFO, which this test does not
    take on a shared machine: a FIFO thread of its own could be starved by others' realtime runs)."""
    seen: dict[str, int] = {}

    class Probe(LiveSink):
        name = "probe"

        def start(self) -> None:
            seen["policy"] = os.sched_getscheduler(0)
            seen["nice"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

        def handle(self, kind, t_ns, item) -> None:
            pass

    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    probe = Probe()
    probe.open()
    probe.close()
    assert seen["policy"] == os.SCHED_OTHER and seen["nice"] >= LIVE_NICE
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == mine  # the opener's own is untouched


def test_an_inlet_reconnects_to_the_same_session_served_again(tmp_path: Path) -> None:
    """What LabRecorder does: its inlet (recover on) finds the new outlets by their source id after a restart."""
    db, session = _session(tmp_path)
    enc = Encoder()
    note = {"action": "note", "args": {}, "ok": True, "reason": ""}
    try:
        first = LslOutlets(session, LslSettings(True, "machine", 50.0), clock_ns=time.monotonic_ns)
        first.open()
        [info] = pylsl.resolve_byprop("source_id", first.source_id(MARKER_STREAM), 1, 10)
        inlet = pylsl.StreamInlet(info, recover=True)
        inlet.open_stream(timeout=10)
        first.on_message("session", "out", enc.message("operator_action", note), None, t_ns=time.monotonic_ns())
        sample, _ = inlet.pull_sample(timeout=10)
        assert sample is not None and json.loads(sample[0])["event"] == "note"
        first.close()  # the server stops ...
        again = LslOutlets(session, LslSettings(True, "machine", 50.0), clock_ns=time.monotonic_ns)
        again.open()  # ... and serves the same session again
        try:
            got = None
            while got is None:  # liblsl's recovery finds the new outlets by their source id (pytest's timeout guards)
                again.on_message("session", "out", enc.message("operator_action", note), None, t_ns=time.monotonic_ns())
                got, _ = inlet.pull_sample(timeout=1.0)
            assert json.loads(got[0])["seq"] >= 1  # a message sent after the restart
        finally:
            inlet.close_stream()
            again.close()
    finally:
        db.close()
