"""Whole sessions of studies/paper.yaml through `comanip serve` on real sockets.

The server runs as a subprocess, non-interactive, driven by an operator script; the robot is the
real `comanip gateway --sim` (its own process: the paper's controllers, the safety supervisor, the
real drivers on simulated hardware, a simulated participant following the streamed goals) and
the headset `unity_bridge.headset_sim.HeadsetSim` (in this process, on a thread). All three run on
one simulated clock `SPEED` times faster than real time (`--speed`), so every wait, rate, deadman
and watchdog keeps its real value in simulated time. No assertion is on a duration.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import pytest

from experiment_server.plan import make_plan
from experiment_server.study import load_study
from experiment_server.testing.stack import GatewayProcess
from protocols.timebase import Timebase
from unity_bridge.headset_sim import HeadsetSim, ScriptedPolicy

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "paper.yaml"
AUTO = ROOT / "experiment_server" / "testing" / "auto_operator.yaml"
# The whole stack on one clock, SPEED times real time. The simulated robot costs about 1 ms of CPU
# per 5 ms tick on this class of machine; every safety bound (100 ms ODrive watchdogs, 200 ms
# deadman) is N times tighter in wall time. With the gateway and the server at SCHED_FIFO
# (--realtime, experiment_server/testing/stack.py) a busy 2-core PC holds them at 2 (the
# fault-injection suite and bench/server_load.py, docs/performance.md); COMANIP_TEST_SPEED sets it
# (1 where --realtime is refused and the machine is busy).
SPEED = float(os.environ.get("COMANIP_TEST_SPEED", "2"))
FULL_SESSION = os.environ.get("COMANIP_TEST_FULL_SESSION") == "1"  # all 16 x 8 (about 25 min at speed 1)
PAPER_SETS = 16 if FULL_SESSION else 2
PROCEDURE_SCALE = "0.2"  # the procedure's own waits (pauses, dwell), a study-design knob; no safety bound
DEADLINE_S = 600  # a hung server fails the test instead of hanging the suite


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Peers:
    """The real simulated gateway (a process) and a simulated headset (a thread), until `close()`."""

    def __init__(self, log_dir: Path, policy: ScriptedPolicy | None = None, speed: float = SPEED) -> None:
        self.stream_port, self.request_port = free_port(), free_port()
        self.speed = speed
        self.gateway = GatewayProcess(self.stream_port, log_dir / "gateway.log", speed=speed)
        self.headset = HeadsetSim("127.0.0.1", self.stream_port, self.request_port, client_id="headset-1",
                                  policy=policy or ScriptedPolicy(seed=5), clock_ns=Timebase(speed))
        self.headset.connect()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.headset.step(2)

    def serve_args(self) -> list[str]:
        return ["--headset-stream-port", str(self.stream_port), "--headset-request-port", str(self.request_port),
                *self.gateway.serve_args()]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.headset.close(goodbye=False)
        self.gateway.stop()


@pytest.fixture()
def peers(tmp_path):
    made: list[Peers] = []

    def make(policy: ScriptedPolicy | None = None, speed: float = SPEED) -> Peers:
        folder = tmp_path / f"peers-{len(made)}"
        folder.mkdir()
        made.append(Peers(folder, policy, speed))
        return made[-1]
    yield make
    for p in made:
        p.close()


def comanip(*args: object, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "comanip", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def new_session(data: Path, study: Path = PAPER) -> tuple[str, str]:
    p = comanip("participant", "new", "--study", study, "--data", data)
    assert p.returncode == 0, p.stderr
    pid = p.stdout.split()[0]
    p = comanip("session", "new", "--study", study, "--data", data, "--participant", pid,
                "--time-scale", PROCEDURE_SCALE)
    assert p.returncode == 0, p.stderr
    return pid, p.stdout.strip()


STARTED: list[subprocess.Popen] = []  # every server a test started, killed at its end whatever happened


@pytest.fixture(autouse=True)
def _no_server_outlives_its_test():
    yield
    while STARTED:
        proc = STARTED.pop()
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)


def start_server(data: Path, sid: str, script: Path, peers: Peers, log: Path, *extra: str) -> subprocess.Popen:
    out = open(log, "a", encoding="utf-8")  # noqa: SIM115 - closed with the process
    proc = subprocess.Popen(
        [sys.executable, "-m", "comanip", "serve", "--session", sid, "--data", str(data), "--script", str(script),
         *peers.serve_args(), *extra],
        stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    STARTED.append(proc)
    return proc


def db_rows(data: Path, sql: str, *params: object) -> list[tuple]:
    con = sqlite3.connect(f"file:{data / 'study.db'}?mode=ro", uri=True, timeout=10)
    try:
        return con.execute(sql, params).fetchall()
    finally:
        con.close()


def wait_for(data: Path, proc: subprocess.Popen, cond: Callable[[], bool], what: str) -> None:
    end = time.monotonic() + DEADLINE_S
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise AssertionError(f"server exited ({proc.returncode}) before {what}")
        try:
            if cond():
                return
        except sqlite3.OperationalError:
            pass  # busy or not made yet
        time.sleep(0.02)  # each look opens the database: not so often that the test loads the machine
    raise AssertionError(f"timed out waiting for {what}")


def session_state(data: Path, sid: str) -> tuple[str, int, int]:
    state, steps = db_rows(data, "SELECT state, steps FROM sessions WHERE session_id = ?", sid)[0]
    done = db_rows(data, "SELECT COUNT(*) FROM trials WHERE session_id = ? AND status = 'completed'", sid)[0][0]
    return state, steps, done


def finish(proc: subprocess.Popen, log: Path) -> None:
    try:
        code = proc.wait(timeout=DEADLINE_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError(f"server did not finish; log:\n{log.read_text()[-3000:]}") from None
    assert code == 0, log.read_text()[-3000:]


def check_complete_and_unique(data: Path, sid: str, pid: str, study_file: Path = PAPER) -> dict[str, object]:
    """Everything is there once: every planned task completed (16 x 8 for the paper), a TLX per set,
    both surveys, the plan as drawn."""
    status, state, plan_json = db_rows(data, "SELECT status, state, plan FROM sessions WHERE session_id = ?", sid)[0]
    assert (status, state) == ("completed", "ended")
    study = load_study(study_file)
    n_sets = study.sets_per_participant
    index = db_rows(data, "SELECT enrolment_index FROM participants WHERE participant_id = ?", pid)[0][0]
    plan = make_plan(study, pid, index)
    assert json.loads(plan_json) == plan.to_dict()  # the plan follows from (seed, participant), unchanged
    assert json.loads((data / "sessions" / sid / "plan.json").read_text()) == plan.to_dict()

    trials = db_rows(data, "SELECT set_index, task_index, task, attempt, status, abort_reason, condition, go_ns, "
                           "completed_ns FROM trials WHERE session_id = ? ORDER BY trial_id", sid)
    assert {t[4] for t in trials} <= {"completed", "aborted"}  # nothing left running
    completed = [t for t in trials if t[4] == "completed"]
    assert len(completed) == 8 * n_sets
    assert sorted((t[0], t[1]) for t in completed) == [(s, k) for s in range(n_sets) for k in range(8)]
    for t in completed:
        planned = plan.sets[t[0]]
        assert (t[2], t[6]) == (planned.tasks[t[1]].task, planned.condition)
        assert t[8] > t[7]
    by_task: dict[tuple[int, int], list[tuple]] = {}
    for t in trials:
        by_task.setdefault((t[0], t[1]), []).append(t)
    for attempts in by_task.values():
        assert [a[3] for a in attempts] == list(range(1, len(attempts) + 1))  # 1, 2, ... in order
        assert [a[4] for a in attempts][-1] == "completed" and [a[4] for a in attempts].count("completed") == 1
    tlx = db_rows(data, "SELECT set_index FROM tlx WHERE session_id = ? ORDER BY set_index", sid)
    assert [r[0] for r in tlx] == list(range(n_sets))
    survey = Counter(r[0] for r in db_rows(data, "SELECT questionnaire FROM survey_answers WHERE session_id = ?", sid))
    assert survey == {"pre": len(study.pre.items), "post": len(study.post.items)}
    assert db_rows(data, "SELECT COUNT(*) FROM consents WHERE session_id = ?", sid)[0][0] == 1
    tables = data / "sessions" / sid / "tables"
    with open(tables / "trials.csv", encoding="utf-8") as f:
        rows = f.read().splitlines()
    assert sum(1 for r in rows[1:] if ",completed," in r) == 8 * n_sets
    return {"aborted": Counter(t[5] for t in trials if t[4] == "aborted")}


class FirstAnswerWrong(ScriptedPolicy):
    """Answers the pre-study survey out of range first (refused by the server), then properly."""

    def __init__(self) -> None:
        super().__init__(seed=11)
        self.refusals: list[str] = []

    def answer(self, prompt, now_ns):  # type: ignore[no-untyped-def]
        out = super().answer(prompt, now_ns)
        if out is not None and prompt.type == "survey_prompt" and not self.refusals:
            out = {**out, "answers": {**out["answers"], "strength": 7}}  # a 7 on a 5-point item
        return out

    def refused(self, prompt, reason):  # type: ignore[no-untyped-def]
        self.refusals.append(reason)
        return True


@pytest.mark.timeout(DEADLINE_S + 120)
def test_a_whole_paper_session_runs_against_the_simulators(tmp_path, peers):
    """The paper's procedure end to end: its first PAPER_SETS sets (2: B, then soft-centre, so a
    condition change between sets; COMANIP_TEST_FULL_SESSION=1 runs all 16 x 8), the real gateway,
    every step of the procedure. The study's workspace centre is 0.25 m from where the simulated
    world starts the CMO, so the first go waits until the participant has brought it there."""
    from experiment_server.demo import demo_study

    data = tmp_path / "data"
    study = demo_study(PAPER, PAPER_SETS, tmp_path / "paper.yaml")
    shifted = study.read_text(encoding="utf-8").replace("workspace_origin:\n  x: 0.0\n", "workspace_origin:\n  x: 0.25\n")
    assert shifted != study.read_text(encoding="utf-8")
    study.write_text(shifted, encoding="utf-8")
    pid, sid = new_session(data, study)
    policy = FirstAnswerWrong()
    p = peers(policy)
    script = tmp_path / "script.yaml"
    script.write_text(AUTO.read_text() + (
        "- {when: {state: task_go, set_index: 1, task_index: 3, attempt: 1}, after_s: 0.005, do: abort_task,"
        " args: {reason: test abort}}\n"
        "- {when: {state: task_pause, set_index: 1, task_index: 5}, once: true, do: pause}\n"
        "- {when: {state: task_pause}, do: note, once: true, args: {text: first pause}}\n"), encoding="utf-8")
    log = tmp_path / "serve.log"
    proc = start_server(data, sid, script, p, log)
    finish(proc, log)
    result = check_complete_and_unique(data, sid, pid, study)
    assert result["aborted"]["operator_abort: test abort"] == 1
    # the out-of-range answer was refused with the reason and not stored; the second one was
    assert len(policy.refusals) == 1 and "strength" in policy.refusals[0] and "likert_5" in policy.refusals[0]
    strength = db_rows(data, "SELECT value FROM survey_answers WHERE session_id = ? AND questionnaire = 'pre' "
                             "AND item_id = 'strength'", sid)
    assert len(strength) == 1 and 1 <= strength[0][0] <= 5
    actions = db_rows(data, "SELECT action, ok FROM operator_actions WHERE session_id = ?", sid)
    assert ("pause", 1) in actions and ("resume", 1) in actions and ("note", 1) in actions
    # the gateway was commanded with a condition for the familiarization and each set (and again
    # after any stop a busy machine caused at this speed: the session recovers by itself; whether
    # it stops at all is bench/server_load.py's figure, not a test's)
    applied = [c for c in p.gateway.commands if c.name == "set_condition" and c.ok]
    assert len(applied) >= PAPER_SETS + 1, p.gateway.tail()
    # the simulated robot really carried the CMO about a metre (or 1.41 m) in every completed task
    moved = db_rows(data, "SELECT path_length_m FROM trials WHERE session_id = ? AND status = 'completed'", sid)
    assert len(moved) == 8 * PAPER_SETS and all(m[0] > 0.5 for m in moved)
    # the headset saw goals, the live CMO and the session states
    assert p.headset.stream_counts["task_goal"] >= 8 * PAPER_SETS and p.headset.stream_counts["cmo_pose"] > 128
    assert p.headset.latest["session_state"].message.payload["state"] == "ended"
    # the recording holds the CMO poses the server forwarded
    assert (data / "sessions" / sid / "session.mcap").stat().st_size > 0
    # the first set waited for the CMO at the centre, the participant brought it there, and every
    # set's first task began there (within the completion tolerance)
    waited = db_rows(data, "SELECT detail FROM events WHERE session_id = ? AND event = 'waiting_for_start'", sid)
    assert waited and json.loads(waited[0][0])["distance_m"] == pytest.approx(0.25, abs=0.03)
    assert db_rows(data, "SELECT COUNT(*) FROM events WHERE session_id = ? AND event = 'start_reached'", sid)[0][0] >= 1
    starts = db_rows(data, "SELECT go_cmo_x, go_cmo_y, start_x, start_y FROM trials WHERE session_id = ? "
                           "AND task_index = 0 AND status = 'completed'", sid)
    assert len(starts) == PAPER_SETS
    for x, y, sx, sy in starts:
        assert (sx, sy) == (0.25, 0.0) and math.hypot(x - sx, y - sy) <= load_study(study).completion.position_tolerance_m


@pytest.mark.timeout(DEADLINE_S + 120)
def test_sigkill_at_any_point_then_resume_loses_nothing_and_counts_nothing_twice(tmp_path, peers):
    """Seven SIGKILLs of the server over a 2-set session (the paper's procedure, its first 2 sets)."""
    from experiment_server.demo import demo_study

    data = tmp_path / "data"
    study = demo_study(PAPER, 2, tmp_path / "two-sets.yaml")
    pid, sid = new_session(data, study)
    p = peers(ScriptedPolicy(seed=2, answer_delay_s=0.15))
    script = AUTO  # its support_return rule waits a moment, so the kill there has a state to land in
    log = tmp_path / "serve.log"
    clock = Timebase(SPEED)  # the run's clock: the server's go_ns are on it

    def state() -> tuple[str, int, int]:
        return session_state(data, sid)

    def just_went(min_done: int) -> Callable[[], bool]:
        """A task whose `go` was given under 1 simulated second ago: surely still running at the kill
        (the fastest simulated participant needs several seconds for a 1 m task)."""
        def cond() -> bool:
            st, _, done = state()
            rows = db_rows(data, "SELECT go_ns FROM trials WHERE session_id = ? AND status = 'running' "
                                 "AND go_ns IS NOT NULL", sid)
            return st == "task_go" and done >= min_done and bool(rows) and clock.now_ns() - rows[0][0] < 1e9
        return cond

    kill_points: list[tuple[str, Callable[[], bool]]] = [
        ("during start-up", lambda: True),
        ("during a running task", just_went(3)),
        ("while waiting for the support to be returned", lambda: state()[0] == "support_return"),
        ("during the TLX", lambda: state()[0] == "tlx" and state()[2] >= 8),
        ("in the pause between tasks", lambda: state()[0] == "task_pause" and state()[2] >= 10),
        ("during a running task, later", just_went(12)),
        ("during the post-study survey", lambda: state()[0] == "post_survey"),
    ]

    seen_restarts = 0
    for what, cond in kill_points:
        proc = start_server(data, sid, script, p, log, "--no-record")
        wait_for(data, proc, cond, what)
        before = state()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        after = state()
        assert after[1] >= before[1] and after[2] >= before[2]  # what was committed stays
        seen_restarts += 1
    proc = start_server(data, sid, script, p, log, "--no-record")
    finish(proc, log)
    result = check_complete_and_unique(data, sid, pid, study)
    # the tasks running at the kills were aborted as "server_restart" and redone
    assert result["aborted"]["server_restart"] >= 2
    restarts = db_rows(data, "SELECT COUNT(*) FROM events WHERE session_id = ? AND event = 'restarted'", sid)[0][0]
    assert seen_restarts - 1 <= restarts <= seen_restarts  # the kill during start-up may precede the first step
    # every restart paused the session until the operator (script) resumed it
    resumes = db_rows(data, "SELECT COUNT(*) FROM operator_actions WHERE session_id = ? AND action = 'resume' "
                            "AND ok = 1", sid)[0][0]
    assert resumes >= restarts - 1
    # and the robot stopped each time (the killed server's link closed: server_lost latched ESTOP),
    # and the operator cleared it
    assert any("server_lost" in line for line in p.gateway.stops()), p.gateway.tail()
    assert any(c.name == "clear_estop" and c.ok for c in p.gateway.commands), p.gateway.tail()


def test_a_bad_operator_script_changes_nothing(tmp_path, peers):
    data = tmp_path / "data"
    _, sid = new_session(data)
    p = peers()
    script = tmp_path / "bad.yaml"
    script.write_text("- {when: {state: consent}, do: consent}\n- {when: {state: tlx}, do: fly_to_the_moon}\n",
                      encoding="utf-8")
    before = db_rows(data, "SELECT steps, state, snapshot FROM sessions WHERE session_id = ?", sid)
    run = comanip("serve", "--session", sid, "--data", data, "--script", script, *p.serve_args())
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert "rule [1].do: unknown operator action 'fly_to_the_moon'" in run.stderr
    assert db_rows(data, "SELECT steps, state, snapshot FROM sessions WHERE session_id = ?", sid) == before
    assert db_rows(data, "SELECT COUNT(*) FROM operator_actions")[0][0] == 0


def test_one_session_cannot_be_served_twice(tmp_path, peers):
    data = tmp_path / "data"
    _, sid = new_session(data)
    p = peers()
    script = tmp_path / "wait.yaml"
    script.write_text("- {when: {state: ended}, do: quit}\n", encoding="utf-8")
    log = tmp_path / "serve.log"
    first = start_server(data, sid, script, p, log, "--no-record")
    try:
        wait_for(data, first, lambda: session_state(data, sid)[1] >= 1, "the first server to start")
        second = comanip("serve", "--session", sid, "--data", data, "--script", script, *p.serve_args())
        assert second.returncode == 2 and "already being run" in second.stderr
    finally:
        first.send_signal(signal.SIGTERM)
        first.wait(timeout=30)
    assert first.returncode == 0  # SIGTERM is a clean stop: links closed, tables written
    assert (data / "sessions" / sid / "tables" / "trials.csv").exists()


class ExplodingRecorder:
    """A recorder whose every hook fails: the session must go on regardless."""

    calls = 0

    def __getattr__(self, name):  # type: ignore[no-untyped-def]
        def hook(*args, **kwargs):  # type: ignore[no-untyped-def]
            if name != "close":
                ExplodingRecorder.calls += 1
                raise RuntimeError(f"disk full in {name}")
        return hook


def in_process_runner(tmp_path, recorder=None):  # type: ignore[no-untyped-def]
    """The real runner and links in this process, with the simulated gateway and no headset."""
    from experiment_server.gateway_link import GatewayLink
    from experiment_server.participants import new_participant_id
    from experiment_server.runner import NullRecorder, Runner, gateway_tap, headset_tap
    from experiment_server.sessions import create_session, open_db, utc_now
    from unity_bridge.config import HeadsetLinkConfig
    from unity_bridge.server import HeadsetLink

    study = load_study(PAPER)
    db = open_db(tmp_path)
    db.bind_study(study.name)
    pid = new_participant_id()
    db.add_participant(pid, study.name, utc_now())
    opened = create_session(db, tmp_path, study, pid)
    recorder = recorder or NullRecorder()
    headset = HeadsetLink(HeadsetLinkConfig(stream_port=0, request_port=0), tap=headset_tap(recorder))
    gw = GatewayProcess(headset.stream_port, tmp_path / "gateway.log")  # real time: the runner's default clock
    link = GatewayLink("127.0.0.1", gw.command_port, gw.state_port, tap=gateway_tap(recorder))
    return study, db, opened, gw, Runner(opened, db, headset, link, recorder=recorder)


def test_a_failing_recorder_never_stops_the_session(tmp_path):
    from experiment_server.console import ScriptedOperator, parse_script, run_session

    study, db, opened, gw, runner = in_process_runner(tmp_path, ExplodingRecorder())
    rules = parse_script([{"when": {"state": "consent"}, "do": "consent"},
                          {"when": {"state": "pre_survey"}, "do": "survey",
                           "args": {"answers": {i.id: 2 for i in study.pre.items}}},
                          {"when": {"state": "familiarization"}, "do": "quit"}])
    try:
        assert run_session(runner, ScriptedOperator(rules)) == 0
    finally:
        runner.close()
        gw.stop()
    assert ExplodingRecorder.calls > 0
    assert db.session(opened.session_id).state == "familiarization"
    db.close()


def test_interactive_console_takes_commands_and_typed_answers(tmp_path):
    """In-process: the real runner and links, the console reading typed lines."""
    import io

    from experiment_server.console import InteractiveConsole, run_session

    from experiment_server.runner import NullRecorder

    class Sent(NullRecorder):
        """The gateway commands the runner put on its link."""

        commands: list[str] = []

        def on_message(self, link, direction, message, peer, **when):  # type: ignore[no-untyped-def]
            if link == "gateway" and message.type == "gateway_command":
                self.commands.append(message.payload["command"])

    sent = Sent()
    study, db, opened, gw, runner = in_process_runner(tmp_path, sent)
    typed = ["consent", "fly away", "survey", "9", *["3"] * len(study.pre.items), "note the participant is ready",
             "gateway arm", "status", "quit"]
    out: list[str] = []
    console = InteractiveConsole(io.StringIO("\n".join(typed) + "\n"), out=out.append)
    try:
        assert run_session(runner, console) == 0
    finally:
        runner.close()
        gw.stop()
    text = "\n".join(out)
    assert "unknown command 'fly'; type help" in text
    assert "'9' is not one of 1..7" in text
    rows = db.query("SELECT item_id, value, source FROM survey_answers WHERE session_id = ?", (opened.session_id,))
    assert len(rows) == len(study.pre.items) and {(r["value"], r["source"]) for r in rows} == {(3, "console")}
    actions = [tuple(r) for r in db.query("SELECT action, ok FROM operator_actions WHERE session_id = ?",
                                          (opened.session_id,))]
    assert actions == [("consent", 1), ("note", 1), ("gateway", 1)]
    assert "arm" in sent.commands  # the console's `gateway arm` went to the gateway
    assert db.session(opened.session_id).state in ("familiarization_setup", "familiarization")
    db.close()


def test_console_tlx_form_checks_each_value_before_sending():
    import io

    from experiment_server.console import InteractiveConsole
    from experiment_server.gateway_link import GatewayHealth
    from experiment_server.runner import RunnerView

    pairs = [["mental", "physical"], ["effort", "temporal"]]
    view = RunnerView("S-1", "P-1", "tlx", False, "", 3, 16, None, 8, None, None, "B", None, None, 32, ("h",),
                      GatewayHealth(True, True, "RUNNING", "B", (), (), 0.0),
                      {"kind": "tlx", "set_index": 3, "weighted": True, "pairs": pairs}, False, None)
    lines = ["tlx", "50", "52", "105", "55", "10", "20", "30", "40", "3", "2", "1"]
    out: list[str] = []
    console = InteractiveConsole(io.StringIO("\n".join(lines) + "\n"), out=out.append)
    actions = []
    end = time.monotonic() + 10
    while not actions and time.monotonic() < end:
        actions = [a for a in console.poll(view) if a[0] != "quit"]
    assert actions == [("tlx", {"set_index": 3, "pairwise_choices": ["physical", "effort"],
                                "ratings": {"mental": 50, "physical": 55, "temporal": 10, "performance": 20,
                                            "effort": 30, "frustration": 40}})]
    text = "\n".join(out)
    assert "'52' is not one of 0..100 in steps of 5" in text and "'105' is not one of" in text
    assert "'3' is not one of 1..2" in text
