"""A recorded session killed with SIGKILL and resumed is still one valid MCAP and one valid .rrd.

Uses the experiment-server integration harness (simulated gateway and headset on loopback,
`comanip serve` as a subprocess, its recorder process). A killed server loses nothing it handed
to the recorder (the recorder closes the file); a killed recorder loses only its open chunk.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from experiment_server.recording.rerun_cli import run as rerun_cli
from test_session_integration import (AUTO, PAPER, ScriptedPolicy, db_rows, finish,  # noqa: F401
                                      new_session, peers, session_state, start_server, wait_for)


SETS = 1  # the paper's first set: a kill mid-set and a resume through the set's end are the case
KILL_AFTER = 4  # completed tasks before the SIGKILL


def last_log_time(mcap: Path) -> int:
    with open(mcap, "rb") as f:
        return make_reader(f).get_summary().statistics.message_end_time


def task_goals(mcap: Path) -> list[tuple[int, int, int]]:
    with open(mcap, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        return [(p["set_index"], p["task_index"], p["attempt"])
                for _, ch, msg in reader.iter_messages(topics=["/task_goal"])
                if (p := json.loads(msg.data)["payload"])["goal"] is not None]


def recorder_pid(server: subprocess.Popen) -> int:
    """The server's recorder process (its only child running experiment_server.recording.worker)."""
    children = Path(f"/proc/{server.pid}/task/{server.pid}/children").read_text().split()
    for pid in map(int, children):
        if b"experiment_server.recording.worker" in Path(f"/proc/{pid}/cmdline").read_bytes():
            return pid
    raise AssertionError(f"no recorder process among {children}")


def wait_gone(pid: int) -> None:
    """Wait for a process that is not our child to end (a zombie counts as ended)."""
    end = time.monotonic() + 60
    while time.monotonic() < end:
        try:
            if Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1].startswith("Z"):
                return
        except (FileNotFoundError, ProcessLookupError):
            return
        time.sleep(0.01)
    raise AssertionError(f"process {pid} did not end")


def run_then_kill(tmp_path: Path, peers, *, kill_recorder: bool):  # type: ignore[no-untyped-def]
    """Serve a recorded session (the paper's first SETS sets), SIGKILL the server (and its recorder)
    after KILL_AFTER tasks, resume to the end."""
    from experiment_server.demo import demo_study

    data = tmp_path / "data"
    pid, sid = new_session(data, demo_study(PAPER, SETS, tmp_path / "paper-first-sets.yaml"))
    p = peers(ScriptedPolicy(seed=3, answer_delay_s=0.05))
    script = tmp_path / "script.yaml"
    script.write_text(AUTO.read_text(), encoding="utf-8")
    log = tmp_path / "serve.log"
    folder = data / "sessions" / sid

    proc = start_server(data, sid, script, p, log)
    try:
        wait_for(data, proc, lambda: session_state(data, sid)[2] >= KILL_AFTER, f"{KILL_AFTER} completed tasks")
        if kill_recorder:
            time.sleep(2.5)  # at least one of the recorder's once-a-second flushes closes a chunk with those goals
        assert proc.poll() is None, "the session ended before the kill"
        recorder = recorder_pid(proc)
        if kill_recorder:
            os.kill(recorder, signal.SIGKILL)  # both die at once, as on a power cut
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        wait_gone(recorder)
        killed_check = rerun_cli("mcap", "check", str(folder / "session.mcap")).returncode

        proc = start_server(data, sid, script, p, log)
        finish(proc, log)
    finally:
        if proc.poll() is None:  # a failed wait: stop the server (its recorder follows) before the next test
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
    return data, sid, folder, killed_check, log


def check_one_recording(data: Path, sid: str, folder: Path) -> None:
    """One valid MCAP and .rrd; nothing of the first run is missing but what came after its last record."""
    mcap = folder / "session.mcap"
    assert rerun_cli("mcap", "check", str(mcap)).returncode == 0
    assert rerun_cli("rrd", "verify", str(folder / "session.rrd")).returncode == 0
    assert list((folder / "parts").glob("session.part1.mcap")), "the first run's recording is kept as a part"
    goals = task_goals(mcap)
    first_run_goals = task_goals(folder / "parts" / "session.part1.mcap")
    assert len(first_run_goals) >= KILL_AFTER
    assert set(first_run_goals) <= set(goals)          # nothing of the first run was dropped by the merge
    # Every task of the plan has its goal in the one file, except a goal published after the first
    # run's last recorded message (what a crash may cost: the open chunk, or nothing).
    recorded_until = last_log_time(folder / "parts" / "session.part1.mcap")
    go = {(s, t): g for s, t, g in db_rows(data, "SELECT set_index, task_index, MIN(go_ns) FROM trials "
                                                 "WHERE session_id = ? GROUP BY set_index, task_index", sid)}
    assert len(go) == SETS * 8
    missing = set(go) - {(s, t) for s, t, _ in goals}
    assert all(go[k] >= recorded_until - 50_000_000 for k in missing), (missing, recorded_until)
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["session_id"] == sid and manifest["resumed"] is True
    assert manifest["recording"]["lost"] == 0
    assert manifest["recording"]["messages_recorded"] == manifest["recording"]["messages_handed_off"]
    assert set(manifest["server_loop"]) >= {"turn_ms_p50", "turn_ms_p99", "turn_ms_max", "turns_over_50ms"}


@pytest.mark.timeout(720)
def test_a_killed_server_leaves_a_closed_recording_and_resumes_into_one(tmp_path, peers):  # noqa: F811
    data, sid, folder, killed_check, log = run_then_kill(tmp_path, peers, kill_recorder=False)
    assert killed_check == 0  # the recorder saw the server die, took what was handed over, closed the file
    check_one_recording(data, sid, folder)
    assert "resumed session: kept" in log.read_text()
    assert not list((folder / "parts").glob("*.killed.mcap"))  # nothing needed salvaging


@pytest.mark.timeout(720)
def test_a_killed_server_and_recorder_are_salvaged_and_resume_into_one(tmp_path, peers):  # noqa: F811
    data, sid, folder, killed_check, log = run_then_kill(tmp_path, peers, kill_recorder=True)
    assert killed_check != 0  # the writer itself was killed: no footer
    check_one_recording(data, sid, folder)
    assert (folder / "parts" / "session.part1.killed.mcap").exists()  # the original is kept beside its salvage
