"""The recorder process behind the runner's hooks: lossless, back-pressure counted, crash safe.

Real parts: `FolderRecorder` starts the real recorder process (experiment_server/recording/worker.py)
and hands messages over the real ipc socket; files are read back with the mcap reader and checked
with the rerun CLI. Processes are stopped (SIGSTOP) and killed (SIGKILL) for real. No assertion is
on a duration: tests wait for events (with a deadline) and compare counts.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader

from experiment_server.participants import new_participant_id
from experiment_server.recording.hooks import FolderRecorder
from experiment_server.recording.recover import recover
from experiment_server.recording.rerun_cli import run as rerun_cli
from experiment_server.sessions import create_session, open_db, open_session, utc_now
from experiment_server.study import load_study
from protocols.codec import Encoder, encode_message
from protocols.poses import pose_in_frame
from protocols.schema import message_types

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "paper.yaml"
DEADLINE_S = 120


def _example(name: str) -> dict:
    return json.loads(json.dumps(message_types()[name].examples[0]))


def new_session(data: Path):  # type: ignore[no-untyped-def]
    study = load_study(PAPER)
    db = open_db(data)
    db.bind_study(study.name)
    pid = new_participant_id()
    db.add_participant(pid, study.name, utc_now())
    return db, create_session(db, data, study, pid)


def feed(rec: FolderRecorder, n: int, start: int = 0) -> Counter:
    """Hand over n messages the way the runner's taps do (gateway states with their wire bytes and
    receive time, forwarded CMO poses, session journal), two a turn; returns the count per topic."""
    enc = Encoder()
    state = _example("gateway_state")
    counts: Counter = Counter()
    for i in range(start, start + n):
        kind = i % 4
        if kind in (0, 1):
            state["tick"] = i
            state["cmo_pose"] = pose_in_frame(i * 1e-4, 0.0, 0.9)
            msg = enc.message("gateway_state", state)
            rec.on_message("gateway", "in", msg, "gateway", t_ns=time.monotonic_ns(), data=encode_message(msg))
            counts["/gateway/in/gateway_state"] += 1
        elif kind == 2:
            rec.on_message("stream", "out", enc.message("cmo_pose", state["cmo_pose"]), None)
            counts["/cmo_pose"] += 1
        else:
            rec.on_message("session", "out", enc.message("session_event", _example("session_event")), None)
            counts["/session/session_event"] += 1
        if kind % 2:
            rec.on_turn_end()  # a loop turn: two messages
    return counts


def topic_counts(mcap: Path) -> Counter:
    with open(mcap, "rb") as f:
        summary = make_reader(f, validate_crcs=True).get_summary()
    return Counter({summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()
                    if not summary.channels[cid].topic.startswith("/foxglove/")})


def comanip_topics(counts: Counter) -> Counter:
    return Counter({t: n for t, n in counts.items() if not t.startswith("/foxglove/")})


def wait(cond, what: str) -> None:  # type: ignore[no-untyped-def]
    end = time.monotonic() + DEADLINE_S
    while not cond():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.01)


def alive(pid: int) -> bool:
    try:
        return not Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1].startswith("Z")
    except FileNotFoundError:
        return False


def test_every_message_handed_over_is_in_the_mcap_and_the_counts_in_the_manifest(tmp_path):
    db, session = new_session(tmp_path)
    rec = FolderRecorder(session, study_path=PAPER)
    assert (session.folder / "session.mcap").exists()  # open before the session does anything
    rec.on_session_open(session, resumed=False)
    sent = feed(rec, 3000)
    rec.on_loop_health({"turn_ms_p50": 1.0, "turn_ms_p99": 2.0, "turn_ms_max": 3.0, "turns_over_50ms": 0})
    rec.on_session_end("completed")
    rec.close()
    db.close()
    mcap = session.folder / "session.mcap"
    assert rerun_cli("mcap", "check", str(mcap)).returncode == 0
    assert rerun_cli("rrd", "verify", str(session.folder / "session.rrd")).returncode == 0
    assert topic_counts(mcap) == sent
    manifest = json.loads((session.folder / "manifest.json").read_text())
    assert manifest["status"] == "completed" and manifest["resumed"] is False
    r = manifest["recording"]
    assert r["messages_handed_off"] == r["messages_recorded"] == 3000
    assert (r["lost"], r["backpressure_waits"], r["closed_by"]) == (0, 0, "server")
    assert manifest["server_loop"]["turns_over_50ms"] == 0


def test_a_stalled_recorder_makes_the_loop_wait_counted_and_loses_nothing(tmp_path):
    db, session = new_session(tmp_path)
    rec = FolderRecorder(session, study_path=PAPER, capacity=2)  # frames of up to 256 messages
    os.kill(rec.pid, signal.SIGSTOP)  # the recorder gets no CPU, as on a starved machine
    sent: Counter = Counter()
    feeder = threading.Thread(target=lambda: sent.update(feed(rec, 8000)))
    try:
        feeder.start()
        wait(lambda: rec.backpressure_waits > 0, "the hand-off to fill up")
        assert feeder.is_alive()  # the hook waits for room; nothing was dropped to go on
    finally:
        os.kill(rec.pid, signal.SIGCONT)
    feeder.join(DEADLINE_S)
    rec.close()
    db.close()
    assert topic_counts(session.folder / "session.mcap") == sent and sum(sent.values()) == 8000
    r = json.loads((session.folder / "manifest.json").read_text())["recording"]
    assert r["backpressure_waits"] == rec.backpressure_waits >= 1 and r["backpressure_wait_s"] > 0
    assert r["lost"] == 0 and r["messages_recorded"] == 8000


SERVER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    sys.path.insert(0, sys.argv[2])
    from test_recording_process import new_session, feed, PAPER
    from experiment_server.recording.hooks import FolderRecorder
    db, session = new_session(Path(sys.argv[1]))
    rec = FolderRecorder(session, study_path=PAPER)
    print("recorder", rec.pid, session.folder, flush=True)
    sent = feed(rec, int(sys.argv[3]))
    print("synced", rec.sync(), sum(sent.values()), flush=True)
    time.sleep(600)  # killed here
""")


def test_a_sigkilled_server_loses_nothing_it_handed_over(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", SERVER, str(tmp_path), str(ROOT / "tests"), "2500"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        _, pid, folder = proc.stdout.readline().split()
        words = proc.stdout.readline().split()
        assert words[0] == "synced" and int(words[1]) == int(words[2]) == 2500
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        wait(lambda: not alive(int(pid)), "the recorder to notice and finish")
        stderr = proc.stderr.read()  # the recorder's too: it inherited the server's
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "Traceback" not in stderr, stderr  # nobody to tell is not an error (a broken pipe to the server)
    mcap = Path(folder) / "session.mcap"
    assert rerun_cli("mcap", "check", str(mcap)).returncode == 0  # closed properly by the recorder
    assert sum(topic_counts(mcap).values()) == 2500
    recording = json.loads((Path(folder) / "manifest.json").read_text())["recording"]
    assert recording["closed_by"] == "server gone" and recording["messages_recorded"] == 2500


def test_a_killed_recorder_keeps_every_flushed_message_and_the_loss_is_counted(tmp_path):
    db, session = new_session(tmp_path)
    rec = FolderRecorder(session, study_path=PAPER)
    fed = 0
    while rec.flushed < 1000:  # hand over until the recorder has flushed a good part to disk
        feed(rec, 200, start=fed)
        fed += 200
        time.sleep(0.05)
    flushed = rec.flushed
    os.kill(rec.pid, signal.SIGKILL)
    wait(lambda: not rec.recorder_alive, "the server to see the recorder gone")
    handed_off = rec.handed_off
    fed += sum(feed(rec, 400, start=fed).values())  # what the session hands over now is counted as lost,
    rec.on_turn_end()                                # never silently queued for nobody
    rec.close()
    assert rec.handed_off == handed_off and rec.lost >= 400
    assert rec.handed_off + rec.lost == fed  # every message is one or the other
    db.close()
    killed = session.folder / "session.mcap"
    assert rerun_cli("mcap", "check", str(killed)).returncode != 0  # the writer died: no footer
    report = recover(killed, tmp_path / "salvaged.mcap")
    assert report.messages >= flushed  # the open chunk (at most a second of data) is all it cost
    manifest = json.loads((session.folder / "manifest.json").read_text())
    assert manifest["recording"]["lost"] == rec.lost >= 1
    assert manifest["recording"]["recorder_exit_status"] == -signal.SIGKILL


@pytest.mark.parametrize("resumed", [False, True], ids=["new session", "resumed session"])
def test_an_earlier_recording_becomes_a_part_and_only_a_resume_warns(tmp_path, capfd, resumed):
    db, session = new_session(tmp_path)
    first = FolderRecorder(session, study_path=PAPER)
    feed(first, 40)
    first.close()
    if resumed:
        db.commit_step(session.session_id, session.engine().snapshot(), (), now_ns=1, utc=utc_now())
        session = open_session(db, tmp_path, session.session_id)
        assert session.row.steps > 0
    capfd.readouterr()
    again = FolderRecorder(session, study_path=PAPER)
    feed(again, 8, start=40)
    again.on_session_end("completed")  # an ended session's parts are merged when it closes
    again.close()
    db.close()
    err = capfd.readouterr().err
    assert ("resumed session: kept 40 messages" in err) is resumed
    assert "resumed session" not in err or resumed
    folder = session.folder
    assert sum(topic_counts(folder / "session.mcap").values()) == 48  # merged: the part and the new run
    assert (folder / "parts" / "session.part1.mcap").exists()
