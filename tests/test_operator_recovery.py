"""What the operator sees and can do when something goes wrong (issue 13), on real processes.

The gateway is the real `comanip gateway --sim` (experiment_server/testing/stack.py); the server
runs in this process (the console tests) or as `comanip serve` (Ctrl-C, an ended session). No
assertion is on a duration: waits have a deadline only so that a hang fails instead of hanging.
"""

from __future__ import annotations

import io
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from experiment_server.console import InteractiveConsole, ScriptedOperator, parse_script
from experiment_server.testing.stack import GatewayProcess, free_port

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "paper.yaml"
DEADLINE_S = 240


def comanip(*args: object, stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "comanip", *map(str, args)], capture_output=True, text=True,
                          timeout=DEADLINE_S, cwd=ROOT, input=stdin,
                          env={**os.environ, "TELEMETRY_ENABLED": "false"})


def new_session(data: Path) -> tuple[str, str]:
    pid = comanip("participant", "new", "--study", PAPER, "--data", data).stdout.split()[0]
    sid = comanip("session", "new", "--study", PAPER, "--data", data, "--participant", pid).stdout.strip()
    assert sid.startswith("S-"), sid
    return pid, sid


def rows(data: Path, sql: str, *params: object) -> list[tuple[Any, ...]]:
    con = sqlite3.connect(f"file:{data / 'study.db'}?mode=ro", uri=True, timeout=10)
    try:
        return con.execute(sql, params).fetchall()
    finally:
        con.close()


def until(cond: Callable[[], Any], what: str, step: Callable[[], None] = lambda: time.sleep(0.01)) -> Any:
    end = time.monotonic() + DEADLINE_S
    while time.monotonic() < end:
        try:
            got = cond()
        except sqlite3.OperationalError:
            got = None
        if got:
            return got
        step()
    raise AssertionError(f"timed out waiting for {what}")


# ------------------------------------------------------------------ the console, in process


class Bench:
    """The real runner and links in this process against the real simulated gateway."""

    def __init__(self, tmp_path: Path) -> None:
        from experiment_server.gateway_link import GatewayLink
        from experiment_server.participants import new_participant_id
        from experiment_server.runner import Runner
        from experiment_server.sessions import create_session, open_db, utc_now
        from experiment_server.study import load_study
        from unity_bridge.config import HeadsetLinkConfig
        from unity_bridge.server import HeadsetLink

        self.study = load_study(PAPER)
        self.db = open_db(tmp_path / "data")
        self.db.bind_study(self.study.name)
        pid = new_participant_id()
        self.db.add_participant(pid, self.study.name, utc_now())
        self.opened = create_session(self.db, tmp_path / "data", self.study, pid)
        self.headset = HeadsetLink(HeadsetLinkConfig(stream_port=0, request_port=0))
        self.gateway = GatewayProcess(self.headset.stream_port, tmp_path / "gateway.log")
        self.link = GatewayLink("127.0.0.1", self.gateway.command_port, self.gateway.state_port)
        self.runner = Runner(self.opened, self.db, self.headset, self.link)

    def close(self) -> None:
        self.runner.close()
        self.gateway.stop()
        self.db.close()


@pytest.fixture()
def bench(tmp_path):  # type: ignore[no-untyped-def]
    b = Bench(tmp_path)
    yield b
    b.close()


def test_a_refused_gateway_command_is_shown_verbatim_never_ok(bench):  # type: ignore[no-untyped-def]
    out: list[str] = []
    typed = io.StringIO("gateway arm\n")
    console = InteractiveConsole(typed, out=out.append)
    bench.runner.begin()
    until(lambda: bench.runner.view().gateway.ready or bench.runner.view().gateway.supervisor,
          "the gateway's state", lambda: _turn(bench.runner, console))
    refused = "gateway arm: refused: cannot arm: no condition set (send set_condition first)"
    until(lambda: any(line.startswith(refused) for line in out), "the gateway's refusal",
          lambda: _turn(bench.runner, console))
    assert "gateway arm: sent; the gateway's answer follows" in out
    assert not any(line.startswith("gateway arm: ok") or line == "gateway: ok" for line in out)
    assert any(c.name == "arm" and not c.ok for c in bench.gateway.commands)  # the gateway judged it


def _turn(runner: Any, operator: Any) -> None:
    runner.step(5)
    for action, args in operator.poll(runner.view()):
        if action != "quit":
            operator.result(action, runner.operator(action, args), args)


def test_reapply_applies_the_condition_again_and_arms(bench):  # type: ignore[no-untyped-def]
    answers = {i.id: 3 for i in bench.study.pre.items}
    said: list[str] = []
    script = ScriptedOperator(parse_script([
        {"when": {"state": "consent"}, "do": "consent"},
        {"when": {"state": "pre_survey"}, "do": "survey", "args": {"answers": answers}},
        {"when": {"gateway": "DISARMED", "state": "familiarization"}, "do": "gateway", "args": {"command": "arm"}},
        {"when": {"state": "familiarization", "robot_ready": True}, "do": "reapply_condition", "once": True},
    ]), out=said.append)
    bench.runner.begin()
    until(lambda: any("script: reapply_condition: ok" in s for s in said), "the reapply",
          lambda: _turn(bench.runner, script))
    view = bench.runner.view()
    assert view.paused and "re-applying" in view.applying
    until(lambda: not bench.runner.view().applying, "the condition applied again", lambda: _turn(bench.runner, script))
    until(lambda: bench.runner.view().gateway.ready, "the robot armed again", lambda: _turn(bench.runner, script))
    assert bench.runner.operator("resume").accepted
    judged = [c.name for c in bench.gateway.commands if c.ok]
    after = judged[len(judged) - 1 - judged[::-1].index("set_condition"):]
    # On a busy machine a deadman stop may latch meanwhile: the server clears it before the next step
    # (a clear_estop between the steps), which changes nothing of their order.
    steps = [c for c in after if c != "clear_estop"]
    assert steps[:4] == ["set_condition", "mrac_settle", "mrac_freeze", "zero"] and "arm" in steps
    events = [r[0] for r in bench.db.query("SELECT event FROM events WHERE session_id = ?",
                                             (bench.opened.session_id,))]
    assert "condition_reapplied" in events


def test_what_the_console_says_of_gateway_answers():
    from experiment_server.console import describe_answer, describe_result
    from experiment_server.session import Step

    sent = describe_result("gateway", {"command": "arm"}, Step(True, "", "familiarization"))
    assert sent == "gateway arm: sent; the gateway's answer follows"
    assert describe_result("resume", {}, Step(False, "the session is not paused", "consent")) == \
        "resume: refused: the session is not paused"
    refusal = "refused: cannot arm: p_{b->e,0} not captured (send zero first)"
    assert describe_answer({"command": "arm", "ok": False, "reason": refusal, "supervisor": "DISARMED"}) == \
        f"gateway arm: {refusal} (supervisor DISARMED)"
    assert describe_answer({"command": "arm", "ok": True, "reason": "", "supervisor": "ARMED"}) == \
        "gateway arm: done (supervisor ARMED)"
    lost = describe_answer({"command": "zero", "ok": False, "reason": "no ack from the gateway", "supervisor": "UNKNOWN"})
    assert lost.startswith("gateway zero: no answer from the gateway") and "refused" not in lost


def test_a_script_rule_fires_again_when_its_situation_ends_and_comes_back():
    """After a resume the robot stopped again and came back: the same situation, a new episode."""
    from experiment_server.gateway_link import GatewayHealth
    from experiment_server.runner import RunnerView

    def view(supervisor: str) -> RunnerView:
        return RunnerView("S-1", "P-1", "task_pause", True, "the robot stopped", 0, 1, 2, 8, "t_x+", None, "B", None,
                          1.0, 2, ("headset-1",), GatewayHealth(True, True, supervisor, "B", (), (), 0.0), None, False,
                          None)

    clock = [0.0]
    script = ScriptedOperator(parse_script([{"when": {"paused": True, "robot_ready": True}, "do": "resume"}]),
                              clock=lambda: clock[0])
    fired = []
    for supervisor in ("RUNNING", "RUNNING", "ESTOP", "RUNNING"):
        clock[0] += 1.0
        fired += [a for a, _ in script.poll(view(supervisor))]
    assert fired == ["resume", "resume"]  # once per stretch of the situation, not once for ever


# ------------------------------------------------------------------ comanip serve, as a process


def start_serve(data: Path, sid: str, script: Path, gateway: GatewayProcess, stream: int, request: int,
                log: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "comanip", "serve", "--session", sid, "--data", str(data), "--script", str(script),
         "--headset-stream-port", str(stream), "--headset-request-port", str(request), "--no-record",
         *gateway.serve_args()],
        stdout=log.open("w"), stderr=subprocess.STDOUT, text=True, cwd=ROOT,
        env={**os.environ, "PYTHONUNBUFFERED": "1", "TELEMETRY_ENABLED": "false"})


def test_first_ctrl_c_pauses_journals_stops_the_robot_and_says_how_to_resume(tmp_path):
    data = tmp_path / "data"
    _, sid = new_session(data)
    stream, request = free_port(), free_port()
    gateway = GatewayProcess(stream, tmp_path / "gateway.log")
    script = tmp_path / "script.yaml"
    script.write_text("- {when: {state: consent}, do: consent}\n", encoding="utf-8")
    log = tmp_path / "serve.log"
    try:
        proc = start_serve(data, sid, script, gateway, stream, request, log)
        until(lambda: rows(data, "SELECT state FROM sessions")[0][0] == "pre_survey", "consent")
        until(lambda: "now commands the robot" in "\n".join(gateway.lines()), "the server commanding the gateway")
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=DEADLINE_S)
    finally:
        gateway.stop()
    text = log.read_text()
    assert code == 130, text
    summary = [line for line in text.splitlines() if line.startswith("stopped (Ctrl-C)")]
    assert len(summary) == 1 and f"resume with: comanip serve --session {sid}" in summary[0], text
    snap = json.loads(rows(data, "SELECT snapshot FROM sessions")[0][0])
    assert snap["paused"] and "Ctrl-C" in snap["pause_reason"]
    actions = rows(data, "SELECT action, ok, args FROM operator_actions ORDER BY action_id")
    assert [a[:2] for a in actions[-2:]] == [("pause", 1), ("note", 1)]
    assert "Ctrl-C" in actions[-1][2]
    # the robot was told at once: the server said goodbye (or its link closed first), the gateway let go of it
    assert any("said goodbye" in line or "closed; deadman open" in line for line in gateway.lines()), gateway.tail()


def test_a_second_ctrl_c_exits_at_once(tmp_path):
    data = tmp_path / "data"
    _, sid = new_session(data)
    stream, request = free_port(), free_port()
    gateway = GatewayProcess(stream, tmp_path / "gateway.log")
    script = tmp_path / "script.yaml"
    script.write_text("- {when: {state: consent}, do: consent}\n", encoding="utf-8")
    log = tmp_path / "serve.log"
    try:
        proc = start_serve(data, sid, script, gateway, stream, request, log)
        until(lambda: rows(data, "SELECT state FROM sessions")[0][0] == "pre_survey", "consent")
        proc.send_signal(signal.SIGINT)
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=DEADLINE_S)
    finally:
        gateway.stop()
    text = log.read_text()
    assert code == 130, text
    # whichever the server was doing when the second one came, it said so or had already finished
    assert "second Ctrl-C: exiting now" in text or "stopped (Ctrl-C)" in text, text


def test_serving_an_ended_session_says_so_and_touches_nothing(tmp_path):
    data = tmp_path / "data"
    _, sid = new_session(data)
    stream, request = free_port(), free_port()
    gateway = GatewayProcess(stream, tmp_path / "gateway.log")
    script = tmp_path / "script.yaml"
    script.write_text("- {when: {state: consent}, do: end_early}\n- {when: {state: ended}, do: quit}\n",
                      encoding="utf-8")
    try:
        proc = start_serve(data, sid, script, gateway, stream, request, tmp_path / "serve.log")
        assert proc.wait(timeout=DEADLINE_S) == 0
        folder = data / "sessions" / sid
        before = sorted((p.relative_to(folder), p.stat().st_mtime_ns) for p in folder.rglob("*"))
        steps = rows(data, "SELECT steps FROM sessions")[0][0]
        for _ in range(2):  # every try used to add another parts/session.partN.*
            run = comanip("serve", "--session", sid, "--data", data, "--script", script,
                          "--headset-stream-port", stream, "--headset-request-port", request, *gateway.serve_args())
            assert run.returncode == 2, run.stdout + run.stderr
            assert f"session {sid} has ended (ended_early" in run.stderr and "nothing to serve" in run.stderr
            assert "Traceback" not in run.stderr
    finally:
        gateway.stop()
    assert sorted((p.relative_to(folder), p.stat().st_mtime_ns) for p in folder.rglob("*")) == before
    assert rows(data, "SELECT steps FROM sessions")[0][0] == steps


# ------------------------------------------------------------------ withdrawal


def started(data: Path, sid: str) -> None:
    """The session's first step committed, as the runner commits it (its journal names it)."""
    from experiment_server.sessions import open_db, open_session, utc_now

    with open_db(data) as db:
        opened = open_session(db, data, sid)
        engine = opened.engine()
        step = engine.start(1)
        db.commit_step(sid, engine.snapshot(), step.records, now_ns=1, utc=utc_now())


def test_withdraw_lists_the_export_and_analysis_folders_that_still_hold_the_rows(tmp_path):
    from experiment_server.sessions import record_analysis

    data = tmp_path / "data"
    pid, sid = new_session(data)
    _, other_sid = new_session(data)
    started(data, sid)
    started(data, other_sid)
    both, only_other = tmp_path / "export-all", tmp_path / "export-other"
    assert comanip("export", both, "--data", data).returncode == 0
    assert comanip("export", only_other, "--data", data, "--session", other_sid).returncode == 0
    analysis = tmp_path / "report"
    (analysis / "tables").mkdir(parents=True)
    (analysis / "tables" / "tlx_admin.csv").write_text(f"participant_id,session_id\n{pid},{sid}\n", encoding="utf-8")
    record_analysis(analysis, [data / "sessions" / sid])  # as `comanip analyze` records what it read
    rewritten = tmp_path / "export-rewritten"
    assert comanip("export", rewritten, "--data", data).returncode == 0
    assert comanip("export", rewritten, "--data", data, "--session", other_sid).returncode == 0  # them no more

    # without a terminal the command asks for --yes, and says what it would leave behind
    asked = comanip("participant", "withdraw", pid, "--data", data, stdin="")
    assert asked.returncode == 2 and "--yes" in asked.stderr
    assert str(both.resolve()) in asked.stdout and str(analysis.resolve()) in asked.stdout
    assert rows(data, "SELECT COUNT(*) FROM participants WHERE participant_id = ?", pid) == [(1,)]

    done = comanip("participant", "withdraw", pid, "--data", data, "--yes")
    assert done.returncode == 0, done.stderr
    listed = done.stdout[done.stdout.index("still hold their rows"):]
    assert str(both.resolve()) in listed and str(analysis.resolve()) in listed
    assert str(only_other.resolve()) not in listed and str(rewritten.resolve()) not in listed
    assert both.exists() and analysis.exists()  # the operator's copies: listed, not deleted
    assert rows(data, "SELECT COUNT(*) FROM participants WHERE participant_id = ?", pid) == [(0,)]
    assert sid not in (data / "outputs.jsonl").read_text() and other_sid in (data / "outputs.jsonl").read_text()
    assert not (data / "sessions" / sid).exists() and (data / "sessions" / other_sid).exists()
