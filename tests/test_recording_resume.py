"""A recorded session killed with SIGKILL and resumed is still one valid MCAP and one valid .rrd.

Uses the experiment-server integration harness (simulated gateway and headset on loopback,
`comanip serve` as a subprocess). Nothing recorded before the kill's last flush is lost.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

from mcap.reader import make_reader

from experiment_server.recording.rerun_cli import run as rerun_cli
from test_session_integration import (AUTO, ScriptedPolicy, db_rows, finish, new_session,  # noqa: F401
                                      peers, session_state, start_server, wait_for)


def last_log_time(mcap: Path) -> int:
    with open(mcap, "rb") as f:
        return make_reader(f).get_summary().statistics.message_end_time


def task_goals(mcap: Path) -> list[tuple[int, int, int]]:
    with open(mcap, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        return [(p["set_index"], p["task_index"], p["attempt"])
                for _, ch, msg in reader.iter_messages(topics=["/task_goal"])
                if (p := json.loads(msg.data)["payload"])["goal"] is not None]


def test_killed_then_resumed_session_keeps_one_recording(tmp_path, peers):  # noqa: F811
    data = tmp_path / "data"
    pid, sid = new_session(data)
    p = peers(ScriptedPolicy(seed=3, answer_delay_s=0.05))
    script = tmp_path / "script.yaml"
    script.write_text(AUTO.read_text(), encoding="utf-8")
    log = tmp_path / "serve.log"
    folder = data / "sessions" / sid

    proc = start_server(data, sid, script, p, log)
    wait_for(data, proc, lambda: session_state(data, sid)[2] >= 20, "20 completed tasks")
    time.sleep(2.5)  # the recorder's once-a-second flush closes a chunk holding those 20 goals
    assert proc.poll() is None, "the session ended before the kill"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert rerun_cli("mcap", "check", str(folder / "session.mcap")).returncode != 0  # killed: no footer

    proc = start_server(data, sid, script, p, log)
    finish(proc, log)

    mcap = folder / "session.mcap"
    assert rerun_cli("mcap", "check", str(mcap)).returncode == 0
    assert rerun_cli("rrd", "verify", str(folder / "session.rrd")).returncode == 0
    assert list((folder / "parts").glob("session.part1.mcap")), "the killed run's recording was salvaged"
    goals = task_goals(mcap)
    first_run_goals = task_goals(folder / "parts" / "session.part1.mcap")
    assert len(first_run_goals) >= 20
    assert set(first_run_goals) <= set(goals)          # nothing salvaged was dropped by the merge
    # Every task of the plan has its goal in the one file, except a goal published after the killed
    # run's last flush (the at-most-a-second a crash may cost).
    flushed_until = last_log_time(folder / "parts" / "session.part1.mcap")
    go = {(s, t): g for s, t, g in db_rows(data, "SELECT set_index, task_index, MIN(go_ns) FROM trials "
                                                 "WHERE session_id = ? GROUP BY set_index, task_index", sid)}
    assert len(go) == 16 * 8
    missing = set(go) - {(s, t) for s, t, _ in goals}
    assert all(go[k] >= flushed_until - 50_000_000 for k in missing), (missing, flushed_until)
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["session_id"] == sid and manifest["resumed"] is True
