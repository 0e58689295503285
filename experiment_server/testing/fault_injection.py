"""Kill every process of a simulated study at random instants and recover as an operator would.

    python -m experiment_server.testing.fault_injection [--kills N] [--speed N] [--sets N] [--seed S]

The stack is the real one, three kinds of process on loopback, started as a lab starts them:
`comanip gateway --sim` (its simulated participant follows the server's goals), `comanip serve`
driven by the shipped operator script (experiment_server/testing/auto_operator.yaml) and
`comanip headset-sim --align` (answers the surveys and the TLX after a think time, aligns the
frames whenever it starts or the server asks), all on one simulated clock `--speed` N times real
time. A plan of faults is drawn from the seed and injected in the order of the procedure:

* the server is killed with SIGKILL `--kills` times (default 20), at random instants spread over
  every phase: consent, the pre-study survey, the familiarization, applying a condition, a
  running task, the pause between tasks, a session paused by an earlier fault (while the
  condition is being applied again), the support being put back, the TLX, the post-study survey;
  each time it is started again with the documented command (`comanip serve --session ID`);
* the gateway is killed with SIGKILL and started again `--gateway-restarts` times (default 5);
* the headset simulator is killed with SIGKILL and started again `--headset-restarts` times
  (default 5).

Nothing else is done: no command is typed, nothing in the data directory is touched. At the end
the session must be complete and whole: every planned trial completed exactly once (the
interrupted attempts kept and marked aborted, attempts numbered 1, 2, ...), one TLX per set, every
survey item answered once, the plan as drawn from the study seed and the participant, one
readable session.mcap spanning every trial. The tool prints each fault as it injects it, the
checks and a summary, and exits 0 only if every check holds (tests/test_fault_injection.py runs it
in `make test`; a larger `--kills` is a soak).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from experiment_server.testing.stack import GatewayProcess, free_port

__all__ = ["Fault", "Outcome", "PHASES", "plan_faults", "run"]

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "studies" / "paper.yaml"
OPERATOR_SCRIPT = Path(__file__).with_name("auto_operator.yaml")
THINK_S = 10.0  # simulated seconds a participant takes to answer a survey or a TLX
DEFAULT_SPEED = 2.0  # the deadman's 200 ms is 100 ms of wall time (at 4 the simulated robot overran half its
# ticks on a busy 2-core machine)
DEFAULT_SETS = 1  # one set of the paper's 8 tasks has every phase (its condition is applied after the familiarization)
DEFAULT_TIME_SCALE = 0.2  # the procedure's own waits (countdown, settling, dwell) shortened, as the other session tests do
POLL_S = 0.01  # how often the study database is looked at
STUCK_S = 120.0  # a session whose procedure has not moved for this long (wall seconds) is stuck, not slow
WAIT_S = 300.0  # hang guard (wall seconds) for a process to start or end

# The phases a fault can hit, in the order of the procedure. Per phase: the session states it is,
# whether it belongs to a set, and the longest random delay after the phase is seen that still
# surely falls inside it: in simulated seconds of the procedure's own waits ("procedure": times
# the session's --time-scale), of the think time ("sim"), or, for a phase that the server's
# start-up or the operator script's pauses make last, in wall seconds ("wall").
PHASES: dict[str, tuple[tuple[str, ...], bool, float, str]] = {
    "consent": (("consent",), False, 0.8, "wall"),  # the server's start-up, then the script's consent
    "pre_survey": (("pre_survey",), False, THINK_S / 2, "sim"),
    "familiarization": (("familiarization_setup", "familiarization"), False, 1.0, "procedure"),
    "applying_condition": (("applying_condition",), True, 1.0, "procedure"),  # the 2 s MRAC settling wait
    "task_go": (("task_go",), True, 2.5, "sim"),  # walking the CMO to the goal takes seconds
    "task_pause": (("task_pause",), True, 2.5, "procedure"),  # the 5 s countdown
    "paused": ((), True, 1.0, "procedure"),  # a session paused by the fault before (its condition re-applied)
    "support_return": (("support_return",), True, 0.12, "wall"),  # the script's 0.2 s
    "tlx": (("tlx",), True, THINK_S / 2, "sim"),
    "post_survey": (("post_survey",), False, THINK_S / 2, "sim"),
}
RECURRING = {"applying_condition", "task_go", "task_pause"}  # seen again if a delay overshoots
REAPPLIED = ("familiarization", "applying_condition", "task_go", "task_pause")  # a restart re-applies the condition
TASK_PHASES = ("task_go", "task_pause")  # met once per task: a fault there picks its task
GATEWAY_PHASES = ("familiarization", "applying_condition", "task_go", "task_pause", "tlx")
HEADSET_PHASES = ("pre_survey", "familiarization", "task_go", "task_pause", "tlx", "post_survey")


@dataclass(frozen=True)
class Fault:
    """One fault: which process, in which phase (of which set), after how long in it (wall s)."""

    kind: str  # server | gateway | headset
    phase: str
    set_index: int | None
    delay_s: float
    task_index: int | None = None  # for a phase met at every task: at this task or a later one

    def where(self) -> str:
        at = "" if self.set_index is None else f" of set {self.set_index + 1}"
        return self.phase + at + ("" if self.task_index is None else f" (task {self.task_index + 1} or later)")


def _order(f: Fault) -> tuple[int, int]:
    names = list(PHASES)
    if f.set_index is None:
        return (0 if names.index(f.phase) < names.index("applying_condition") else 2, names.index(f.phase), 0)
    in_tasks = f.phase in TASK_PHASES or f.phase == "paused"
    slot = names.index("task_go") if in_tasks else names.index(f.phase)  # task phases interleave task by task
    return (1, f.set_index * len(names) + slot, f.task_index or 0)


def plan_faults(seed: int, kills: int, gateway_restarts: int, headset_restarts: int, n_sets: int,
                speed: float, time_scale: float = DEFAULT_TIME_SCALE, n_tasks: int = 8) -> list[Fault]:
    """The faults of one run, in the order they are met: server kills spread over every phase
    (round robin, so each phase gets its share), gateway and headset restarts in phases where
    they matter, sets and delays drawn from `seed`. A `paused` kill follows a server kill."""
    rng = random.Random(seed)
    names = list(PHASES)

    def fault(kind: str, phase: str) -> Fault:
        states, in_set, longest, unit = PHASES[phase]
        wall = longest if unit == "wall" else longest * (time_scale if unit == "procedure" else 1.0) / speed
        task = rng.randrange(n_tasks) if phase in TASK_PHASES else None
        return Fault(kind, phase, rng.randrange(n_sets) if in_set else None, rng.uniform(0.0, wall), task)

    faults = []
    for i in range(kills):
        faults.append(fault("server", names[i % len(names)]))
    for i in range(gateway_restarts):
        faults.append(fault("gateway", GATEWAY_PHASES[i % len(GATEWAY_PHASES)]))
    for i in range(headset_restarts):
        faults.append(fault("headset", HEADSET_PHASES[i % len(HEADSET_PHASES)]))
    ordered = sorted((f for f in faults if f.phase != "paused"), key=_order)
    # A `paused` kill goes right after a server kill where the robot is in use, so it hits the
    # restarted server while it applies the condition again: the one nearest its drawn set.
    for p in (f for f in faults if f.phase == "paused"):
        hosts = [i for i, f in enumerate(ordered) if f.kind == "server" and f.phase in REAPPLIED
                 and not (i + 1 < len(ordered) and ordered[i + 1].phase == "paused")]  # one each while they last
        if not hosts:
            hosts = [i for i, f in enumerate(ordered) if f.kind == "server"] or [len(ordered) - 1]
        at = min(hosts, key=lambda i: (abs((ordered[i].set_index or 0) - (p.set_index or 0)), -i))
        ordered.insert(at + 1, Fault(p.kind, p.phase, ordered[at].set_index, p.delay_s, ordered[at].task_index))
    return ordered


# ------------------------------------------------------------------------------------ the stack


@dataclass
class Outcome:
    """What a run did and found."""

    injected: list[str] = field(default_factory=list)
    missed: list[str] = field(default_factory=list)
    phases_hit: Counter[str] = field(default_factory=Counter)
    failures: list[str] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.failures


class Stack:
    """The three processes of one session, on fixed loopback ports so each can be started again."""

    def __init__(self, work: Path, speed: float, seed: int, n_sets: int, out: Callable[[str], None],
                 time_scale: float = DEFAULT_TIME_SCALE) -> None:
        self.work, self.speed, self.seed, self.out, self.time_scale = work, speed, seed, out, time_scale
        self.data = work / "data"
        self.logs = work / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", "TELEMETRY_ENABLED": "false"}
        from experiment_server.demo import demo_study

        self.study_path = demo_study(PAPER, n_sets, work / "study.yaml")
        self.answers = work / "answers.yaml"
        self.answers.write_text(f"seed: {seed}\nanswer_delay_s: {THINK_S}\n", encoding="utf-8")
        self.stream_port, self.request_port, self.command_port, self.state_port = (free_port() for _ in range(4))
        self.gateway: GatewayProcess | None = None
        self.server: subprocess.Popen[bytes] | None = None
        self.headset: subprocess.Popen[bytes] | None = None
        self.pid = self.sid = ""
        self.server_starts = 0
        self.steps_at_start = 0

    def comanip(self, *args: str) -> str:
        run = subprocess.run([sys.executable, "-m", "comanip", *args], capture_output=True, text=True, cwd=ROOT,
                             env=self.env, timeout=WAIT_S)
        if run.returncode != 0:
            raise RuntimeError(f"comanip {' '.join(args[:2])} failed: {run.stderr.strip()}")
        return run.stdout

    def make_session(self) -> None:
        self.pid = self.comanip("participant", "new", "--study", str(self.study_path), "--data", str(self.data)).split()[0]
        self.sid = self.comanip("session", "new", "--study", str(self.study_path), "--data", str(self.data),
                                "--participant", self.pid, "--time-scale", f"{self.time_scale:g}").strip()

    def start_gateway(self) -> None:
        if self.gateway is None:
            self.gateway = GatewayProcess(self.stream_port, self.logs / "gateway.log", speed=self.speed, seed=self.seed,
                                          extra=("--command-port", str(self.command_port),
                                                 "--state-port", str(self.state_port)))
        else:
            self.gateway.start()

    def start_server(self, steps: int) -> None:
        """Start `comanip serve --session ID` as the operator does; `steps` = the steps committed so far."""
        self.server_starts += 1
        self.steps_at_start = steps
        log = (self.logs / "serve.log").open("ab")
        with log:
            log.write(f"=== start {self.server_starts}\n".encode())
            log.flush()
            self.server = subprocess.Popen(
                [sys.executable, "-m", "comanip", "serve", "--session", self.sid, "--data", str(self.data),
                 "--script", str(OPERATOR_SCRIPT), "--speed", f"{self.speed:g}",
                 *(["--realtime"] if self.gateway is not None and self.gateway.realtime else []),
                 "--headset-stream-port", str(self.stream_port), "--headset-request-port", str(self.request_port),
                 "--gateway-command-port", str(self.command_port), "--gateway-state-port", str(self.state_port)],
                stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=self.env)

    def start_headset(self) -> None:
        log = (self.logs / "headset.log").open("ab")
        with log:
            self.headset = subprocess.Popen(
                [sys.executable, "-m", "comanip", "headset-sim", "--connect", f"127.0.0.1:{self.stream_port}",
                 "--request-port", str(self.request_port), "--client-id", "headset-1", "--align",
                 "--speed", f"{self.speed:g}", "--script", str(self.answers), "--until-ended"],
                stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=self.env)

    @staticmethod
    def _kill(proc: subprocess.Popen[bytes] | None) -> None:
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=WAIT_S)

    def kill_server(self) -> None:
        self._kill(self.server)

    def kill_headset(self) -> None:
        self._kill(self.headset)

    def kill_gateway(self) -> None:
        assert self.gateway is not None
        self.gateway.kill()

    def close(self) -> None:
        for proc in (self.server, self.headset):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
        if self.gateway is not None:
            self.gateway.stop()

    def tail(self, name: str, n: int = 2500) -> str:
        path = self.logs / name
        return path.read_text(encoding="utf-8", errors="replace")[-n:] if path.exists() else ""


class Watch:
    """The session as the study database shows it (read-only, as any other reader would)."""

    def __init__(self, data: Path, sid: str) -> None:
        self.db = data / "study.db"
        self.sid = sid
        self._con = sqlite3.connect(f"file:{self.db}?mode=ro", uri=True, timeout=10)  # each query sees the last commit

    def rows(self, sql: str, *params: Any) -> list[tuple[Any, ...]]:
        return self._con.execute(sql, params).fetchall()

    def close(self) -> None:
        self._con.close()

    def now(self) -> dict[str, Any]:
        """state, paused, set_index, task_index, status, steps, running (a trial row is running)."""
        state, status, steps, snapshot = self.rows(
            "SELECT state, status, steps, snapshot FROM sessions WHERE session_id = ?", self.sid)[0]
        snap = json.loads(snapshot)
        running = self.rows("SELECT COUNT(*) FROM trials WHERE session_id = ? AND status = 'running'", self.sid)[0][0]
        return {"state": state, "status": status, "steps": steps, "paused": bool(snap.get("paused")),
                "set_index": snap.get("set_index"), "task_index": snap.get("task_index"), "running": running > 0,
                "applying": snap.get("change") is not None}


STATE_RANK = {name: i for i, name in enumerate((
    "consent", "pre_survey", "familiarization_setup", "familiarization", "applying_condition", "support_removal",
    "task_pause", "task_go", "support_return", "tlx", "post_survey", "ended"))}


def _in_phase(now: dict[str, Any], fault: Fault) -> bool:
    states, in_set, _, _ = PHASES[fault.phase]
    if in_set and now["set_index"] != fault.set_index:
        return False
    if fault.task_index is not None and (now["task_index"] is None or now["task_index"] < fault.task_index):
        return False
    if fault.phase == "paused":
        return now["paused"]
    if now["state"] not in states:
        return False
    if fault.phase == "task_go":
        return now["running"] and not now["paused"]
    if fault.phase == "task_pause":
        return not now["paused"]
    return True


def _past(now: dict[str, Any], fault: Fault, n_sets: int) -> bool:
    """The session is beyond the fault's phase for good: a fault planned there cannot happen any more."""
    if now["status"] != "running":
        return True
    states, in_set, _, _ = PHASES[fault.phase]
    at = (-1 if now["set_index"] is None else now["set_index"], STATE_RANK[now["state"]])
    if fault.phase == "paused":
        return at[0] > (fault.set_index if fault.set_index is not None else n_sets)
    fault_set = fault.set_index if in_set else (n_sets - 1 if fault.phase == "post_survey" else -1)
    if fault.phase in TASK_PHASES:  # the pause and the task alternate until the set's last task
        states = TASK_PHASES
    return at > (fault_set, max(STATE_RANK[st] for st in states))


class Aborted(Exception):
    """A wait that cannot succeed (the session ended, a process died, the hang guard fired)."""


def run(kills: int = 20, gateway_restarts: int = 5, headset_restarts: int = 5, *, speed: float = DEFAULT_SPEED,
        n_sets: int = DEFAULT_SETS, time_scale: float = DEFAULT_TIME_SCALE, seed: int = 1, work: Path | None = None, out: Callable[[str], None] = print) -> Outcome:
    """Run one session through the planned faults; see the module docstring."""
    outcome = Outcome()
    faults = plan_faults(seed, kills, gateway_restarts, headset_restarts, n_sets, speed, time_scale)
    tmp = None
    if work is None:
        tmp = tempfile.TemporaryDirectory(prefix="comanip-faults-")
        work = Path(tmp.name)
    t0 = time.monotonic()
    stack = Stack(Path(work), speed, seed, n_sets, out, time_scale)

    def say(line: str) -> None:
        out(f"[{time.monotonic() - t0:6.1f} s] {line}")

    watch: Watch | None = None
    try:
        stack.make_session()
        watch = Watch(stack.data, stack.sid)
        say(f"session {stack.sid} of {stack.pid}: {n_sets} set(s), speed {speed:g}, procedure waits x{time_scale:g}, "
            f"{len(faults)} faults "
            f"({kills} server, {gateway_restarts} gateway, {headset_restarts} headset), work in {work}")
        stack.start_gateway()
        stack.start_headset()
        stack.start_server(0)

        def alive() -> None:
            if stack.server is not None and stack.server.poll() is not None and stack.server.returncode != 0:
                raise Aborted(f"the server exited with {stack.server.returncode}:\n{stack.tail('serve.log')}")
            if stack.gateway is not None and not stack.gateway.alive:
                raise Aborted(f"the gateway exited:\n{stack.gateway.tail()}")

        def wait_until(cond: Callable[[dict[str, Any]], bool], what: str) -> dict[str, Any]:
            """Until `cond` holds. A session whose procedure has not moved for STUCK_S is stuck (a slow
            one is not). Moved: its state, pause, set, task or running trial changed; a step that only
            journals (a refused command retried for ever, a headset that comes and goes) is no progress."""
            progress, since = None, time.monotonic()
            while True:
                alive()
                try:
                    now = watch.now()
                except sqlite3.OperationalError:  # busy: ask again
                    time.sleep(POLL_S)
                    continue
                if cond(now):
                    return now
                moved = tuple(now[k] for k in ("status", "state", "paused", "set_index", "task_index", "running"))
                if moved != progress:
                    progress, since = moved, time.monotonic()
                elif time.monotonic() - since > STUCK_S:
                    raise Aborted(f"stuck: the procedure has not moved for {STUCK_S:g} s while waiting for {what}; "
                                  f"last {now}\n"
                                  f"{stack.tail('serve.log')}")
                time.sleep(POLL_S)

        for n, fault in enumerate(faults, 1):
            delay = fault.delay_s
            now: dict[str, Any] | None = None
            for _ in range(6):
                # Consent is also hit while the server starts; every other phase in a running server.
                now = wait_until(lambda s: (_in_phase(s, fault) and (fault.phase == "consent" or s["steps"] >
                                                                     stack.steps_at_start)) or _past(s, fault, n_sets),
                                 fault.where())
                if not _in_phase(now, fault):
                    break  # the session went past it (a phase shorter than the poll): missed
                end = time.monotonic() + delay
                while time.monotonic() < end and _in_phase(now, fault):
                    time.sleep(POLL_S)
                    try:
                        now = watch.now()
                    except sqlite3.OperationalError:
                        pass
                if _in_phase(now, fault) or fault.phase not in RECURRING:
                    break  # in it; or it just ended and does not come back: inject now, as the phase it is
                delay /= 2  # overshot a short phase: try its next occurrence with a shorter delay
            assert now is not None
            if now["status"] != "running" or _past(now, fault, n_sets) and not _in_phase(now, fault) \
                    and fault.phase in RECURRING:
                outcome.missed.append(f"fault {n} ({fault.kind} in {fault.where()}): the session went past it")
                say(f"fault {n}/{len(faults)}: missed ({fault.kind} in {fault.where()}: the session went past it)")
                continue
            hit = "paused" if fault.phase == "paused" and now["paused"] else _phase_of(now)
            outcome.phases_hit[f"{fault.kind}:{hit}"] += 1
            where = f"{now['state']}{' (paused)' if now['paused'] else ''}"
            if now["set_index"] is not None:
                where += f", set {now['set_index'] + 1}"
                if now["task_index"] is not None:
                    where += f" task {now['task_index'] + 1}"
            if fault.kind == "server":
                stack.kill_server()
                stack.start_server(watch.now()["steps"])
                line = f"fault {n}/{len(faults)}: SIGKILL the server in {where}; started it again"
            elif fault.kind == "gateway":
                stack.kill_gateway()
                stack.start_gateway()
                line = f"fault {n}/{len(faults)}: SIGKILL the gateway in {where}; started it again"
            else:
                stack.kill_headset()
                time.sleep(random.Random(seed * 1000 + n).uniform(0.0, 0.3))  # the app takes a moment to come back
                stack.start_headset()
                line = f"fault {n}/{len(faults)}: SIGKILL the headset simulator in {where}; started it again"
            outcome.injected.append(line)
            say(line)

        wait_until(lambda s: s["status"] != "running", "the end of the session")
        assert stack.server is not None
        code = stack.server.wait(timeout=WAIT_S)
        if code != 0:
            outcome.failures.append(f"the last server exited with {code}:\n{stack.tail('serve.log')}")
        if stack.headset is not None:
            try:
                stack.headset.wait(timeout=WAIT_S)
            except subprocess.TimeoutExpired:
                outcome.failures.append("the headset simulator did not leave after the session ended")
        say("session over; checking")
        outcome.failures += check_session(stack, watch)
    except Aborted as exc:
        outcome.failures.append(str(exc))
    finally:
        stack.close()
        if watch is not None:
            watch.close()
        outcome.wall_s = time.monotonic() - t0
        if tmp is not None and outcome.ok:
            tmp.cleanup()
        elif tmp is not None:
            out(f"kept {work} for a look")
    for line in outcome.failures:
        out(f"FAILED: {line}")
    out(("PASS" if outcome.ok else "FAIL") + f": {len(outcome.injected)} faults injected, {len(outcome.missed)} "
        f"missed, in {outcome.wall_s:.0f} s; "
        + ", ".join(f"{k} {v}" for k, v in sorted(outcome.phases_hit.items())))
    return outcome


def _phase_of(now: dict[str, Any]) -> str:
    for phase, (states, _, _, _) in PHASES.items():
        if now["state"] in states:
            return phase
    return now["state"]


# ------------------------------------------------------------------------------------- checks


def check_session(stack: Stack, watch: Watch) -> list[str]:
    """Every invariant of a whole session; returns what does not hold."""
    from experiment_server.plan import make_plan
    from experiment_server.study import load_study

    bad: list[str] = []
    sid = stack.sid
    status, state, plan_json = watch.rows("SELECT status, state, plan FROM sessions WHERE session_id = ?", sid)[0]
    if (status, state) != ("completed", "ended"):
        bad.append(f"the session is {status} in {state}, not completed")
    study = load_study(stack.study_path)
    index = watch.rows("SELECT enrolment_index FROM participants WHERE participant_id = ?", stack.pid)[0][0]
    plan = make_plan(study, stack.pid, index)
    if json.loads(plan_json) != plan.to_dict():
        bad.append("the plan in the database is not the one drawn from the study seed and the participant")
    if json.loads((stack.data / "sessions" / sid / "plan.json").read_text(encoding="utf-8")) != plan.to_dict():
        bad.append("plan.json changed")
    trials = watch.rows("SELECT set_index, task_index, task, attempt, status, abort_reason, condition, go_ns, "
                        "completed_ns FROM trials WHERE session_id = ? ORDER BY trial_id", sid)
    if any(t[4] not in ("completed", "aborted") for t in trials):
        bad.append("an attempt is left running")
    planned = [(s.set_index, t.task_index) for s in plan.sets for t in s.tasks]
    completed = [t for t in trials if t[4] == "completed"]
    if sorted((t[0], t[1]) for t in completed) != sorted(planned):
        bad.append(f"{len(completed)} completed trials for {len(planned)} planned, or some twice")
    for t in completed:
        ps = plan.sets[t[0]]
        if (t[2], t[6]) != (ps.tasks[t[1]].task, ps.condition) or not t[8] > t[7]:
            bad.append(f"trial {t[:4]} is not the planned task/condition or has no completion time")
    by_task: dict[tuple[int, int], list[tuple[Any, ...]]] = {}
    for t in trials:
        by_task.setdefault((t[0], t[1]), []).append(t)
    for key, attempts in by_task.items():
        if [a[3] for a in attempts] != list(range(1, len(attempts) + 1)):
            bad.append(f"task {key}: attempts are not numbered 1, 2, ...")
        if any(a[4] == "aborted" and not a[5] for a in attempts):
            bad.append(f"task {key}: an aborted attempt has no reason")
    tlx = [r[0] for r in watch.rows("SELECT set_index FROM tlx WHERE session_id = ? ORDER BY set_index", sid)]
    if tlx != list(range(plan.n_sets)):
        bad.append(f"TLX rows for sets {tlx}, expected one for each of {plan.n_sets}")
    survey = Counter((r[0], r[1]) for r in watch.rows(
        "SELECT questionnaire, item_id FROM survey_answers WHERE session_id = ?", sid))
    wanted = Counter([("pre", i.id) for i in study.pre.items] + [("post", i.id) for i in study.post.items])
    if survey != wanted:
        bad.append(f"survey answers {dict(survey)} are not every item once")
    consents = watch.rows("SELECT COUNT(*) FROM consents WHERE session_id = ?", sid)[0][0]
    if consents != 1:
        bad.append(f"{consents} consent rows")
    bad += check_recording(stack.data / "sessions" / sid / "session.mcap", completed)
    return bad


def check_recording(path: Path, completed: list[tuple[Any, ...]]) -> list[str]:
    """One readable MCAP that spans every completed trial (the runs' parts merged back into it)."""
    from mcap.reader import make_reader

    if not path.exists():
        return [f"no {path.name}"]
    try:
        with path.open("rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                return [f"{path.name} has no summary"]
            first, last = summary.statistics.message_start_time, summary.statistics.message_end_time
            n = sum(1 for _ in reader.iter_messages())
    except Exception as exc:  # noqa: BLE001 - any failure to read is the finding
        return [f"{path.name} is not readable: {exc!r}"]
    bad = []
    if n == 0 or n != summary.statistics.message_count:
        bad.append(f"{path.name}: {n} messages read, the summary says {summary.statistics.message_count}")
    outside = [t[:4] for t in completed if not first <= t[7] <= last]
    if outside:
        bad.append(f"{path.name} spans {first}..{last} ns but misses trials {outside[:5]}")
    return bad


# ---------------------------------------------------------------------------------------- CLI


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiment_server.testing.fault_injection",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=20, help="server kills (default 20; more for a soak)")
    parser.add_argument("--gateway-restarts", type=int, default=5, help="gateway kills and restarts (default 5)")
    parser.add_argument("--headset-restarts", type=int, default=5, help="headset simulator kills and restarts (default 5)")
    parser.add_argument("--speed", type=float, default=DEFAULT_SPEED,
                        help=f"the run's simulated clock, times real time (default {DEFAULT_SPEED:g})")
    parser.add_argument("--sets", type=int, default=DEFAULT_SETS,
                        help=f"sets of the paper's study to run (default {DEFAULT_SETS})")
    parser.add_argument("--time-scale", type=float, default=DEFAULT_TIME_SCALE,
                        help=f"the procedure's own waits, times (session new --time-scale; default {DEFAULT_TIME_SCALE:g})")
    parser.add_argument("--seed", type=int, default=1, help="seed of the fault plan and the simulated participant")
    parser.add_argument("--work", type=Path, help="keep everything (data, logs) in this folder")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # stop the processes it started on the way out
    if min(args.kills, args.gateway_restarts, args.headset_restarts) < 0 or args.sets < 1:
        parser.error("counts must be >= 0 and --sets >= 1")
    if args.work is not None:
        args.work.mkdir(parents=True, exist_ok=True)
    outcome = run(args.kills, args.gateway_restarts, args.headset_restarts, speed=args.speed, n_sets=args.sets,
                  time_scale=args.time_scale, seed=args.seed, work=args.work)
    return 0 if outcome.ok else 1


if __name__ == "__main__":
    sys.exit(main())
