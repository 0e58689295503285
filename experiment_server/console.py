"""The operator console: an interactive terminal, or a script of operator actions.

Both are *operators*: `poll(view)` returns the actions to take now, given the runner's view.
`run_session` is the loop both share: step the runner, take the operator's actions, and stop
on `quit` (or, for a script, when the session has ended).

Interactive (`InteractiveConsole`): a line-based terminal. It prints the session state whenever
it changes (state, set, task, pause, headset and robot health, the condition being applied and
the gateway's refusal of it, verbatim) and every few seconds while a timer runs (the task timer,
the countdown, the familiarization limit), and takes commands; `help` lists them. A `gateway`
command is answered twice: `sent` when it is on its way, then the gateway's own answer, verbatim
(`gateway arm: refused: cannot arm: ...`), never `ok` for a command the gateway refused. TLX and
survey answers given on paper or a tablet are typed with `tlx` and `survey`, which ask one value
per line and check each against its scale before anything is sent.

Scripted (`ScriptedOperator`, `load_script`): a YAML/JSON list of rules, used by tests and the
demo. A rule fires its action when its condition holds, `after_s` seconds after that situation
began, at most once per situation (if the action is refused it may fire again `retry_s` later).
A `gateway` rule fires again every `retry_s` while its condition holds, because whether the
gateway did it is known only from its state later (e.g. `clear_estop` refused while the base
still rolls); as an operator would, no gateway command is sent while the last one is unanswered
(the link answers every command: the gateway's ack, or "no ack" once it gave up).
Because rules look at the session and not at a position in a list, the same script drives a
session that was killed and resumed::

    - {when: {gateway: ESTOP}, do: gateway, args: {command: clear_estop}}
    - {when: {gateway: DISARMED}, do: gateway, args: {command: arm}}
    - {when: {state: consent}, do: consent}
    - {when: {state: familiarization}, after_s: 0.2, do: end_familiarization}
    - {when: {state: support_removal}, do: confirm_support_removed}
    - {when: {state: support_return}, do: confirm_support_returned}
    - {when: {paused: true}, do: resume}
    - {when: {state: task_go, set_index: 0, task_index: 2, attempt: 1}, after_s: 0.05, do: abort_task}
    - {when: {state: ended}, do: quit}

Condition keys: state (a name or a list), paused, set_index, task_index, attempt, task,
gateway (supervisor state), robot_ready, headset (connected: true/false), prompt (survey/tlx),
applying (a condition is being applied or re-applied: true/false).
"""

from __future__ import annotations

import atexit
import queue
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import yaml

from experiment_server.runner import TYPED_ACTIONS, Runner, RunnerView, UnknownAction
from experiment_server.session import GATEWAY_OPERATOR_COMMANDS, OPERATOR_ACTIONS, Step
from experiment_server.tlx import SUBSCALES

__all__ = ["InteractiveConsole", "ScriptError", "ScriptedOperator", "load_script", "run_session"]

SCRIPT_ACTIONS = (*OPERATOR_ACTIONS, *TYPED_ACTIONS, "quit")
_WHEN_KEYS = {"state", "paused", "set_index", "task_index", "attempt", "task", "gateway", "robot_ready",
              "headset", "prompt", "applying"}


class ScriptError(ValueError):
    """A bad operator script; the message names the file, the rule and the field."""


# ----------------------------------------------------------------------------------- script


@dataclass
class Rule:
    when: Mapping[str, Any]
    do: str
    args: Mapping[str, Any]
    after_s: float = 0.0
    retry_s: float = 1.0
    once: bool = False
    fired: int = 0
    _situation: tuple[Any, ...] | None = field(default=None, repr=False)
    _since: float = 0.0
    _done_for: tuple[Any, ...] | None = field(default=None, repr=False)
    _next_try: float = 0.0

    def matches(self, view: RunnerView) -> bool:
        values = {
            "state": view.state, "paused": view.paused, "set_index": view.set_index,
            "task_index": view.task_index, "attempt": view.attempt, "task": view.task,
            "gateway": view.gateway.supervisor, "robot_ready": view.gateway.ready,
            "headset": bool(view.headsets), "prompt": None if view.prompt is None else view.prompt["kind"],
            "applying": bool(view.applying),
        }
        for key, want in self.when.items():
            got = values[key]
            if isinstance(want, list):
                if got not in want:
                    return False
            elif got != want:
                return False
        return True


def _situation(view: RunnerView) -> tuple[Any, ...]:
    return (view.state, view.paused, view.set_index, view.task_index, view.attempt, view.gateway.supervisor,
            bool(view.headsets), bool(view.applying))


def describe_result(action: str, args: Mapping[str, Any], step: Step) -> str:
    """What the console says of an action: a gateway command is only `sent` (its answer comes later)."""
    if action == "gateway" and step.accepted:
        return f"gateway {args.get('command')}: sent; the gateway's answer follows"
    name = f"gateway {args.get('command')}" if action == "gateway" else action
    return f"{name}: ok" if step.accepted else f"{name}: refused: {step.reason}"


def describe_answer(answer: Mapping[str, Any]) -> str:
    """The gateway's answer to an operator command, verbatim."""
    if answer["ok"]:
        return f"gateway {answer['command']}: done (supervisor {answer['supervisor']})"
    if answer["supervisor"] == "UNKNOWN":  # the link gave up: nothing came back, however often it was sent
        return f"gateway {answer['command']}: no answer from the gateway ({answer['reason']}); is it running?"
    reason = answer["reason"] if answer["reason"].startswith("refused") else f"refused: {answer['reason']}"
    return f"gateway {answer['command']}: {reason} (supervisor {answer['supervisor']})"


class _Answers:
    """Says each new gateway answer to an operator command once (not those of an earlier run)."""

    def __init__(self) -> None:
        self._seen: int | None = None

    @property
    def seen(self) -> int:
        return self._seen or 0

    def new(self, view: RunnerView) -> str | None:
        n, answer = view.gateway_answer
        before, self._seen = self._seen, n
        if before is None or n == before or answer is None:
            return None
        return describe_answer(answer)


def load_script(path: str | Path) -> list[Rule]:
    """Read and check an operator script; every problem is a ScriptError naming the rule."""
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ScriptError(f"{p}: cannot read the script: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise ScriptError(f"{p}: not valid YAML/JSON: {exc}") from None
    return parse_script(data, str(p))


def parse_script(data: Any, source: str = "<script>") -> list[Rule]:
    if not isinstance(data, list) or not data:
        raise ScriptError(f"{source}: expected a non-empty list of rules")
    rules = []
    for i, raw in enumerate(data):
        where = f"{source}: rule [{i}]"
        if not isinstance(raw, Mapping):
            raise ScriptError(f"{where}: must be a mapping with when and do")
        unknown = sorted(set(raw) - {"when", "do", "args", "after_s", "retry_s", "once"})
        if unknown:
            raise ScriptError(f"{where}: unknown field(s) {unknown}")
        when = raw.get("when", {})
        if not isinstance(when, Mapping):
            raise ScriptError(f"{where}.when: must be a mapping")
        bad = sorted(set(when) - _WHEN_KEYS)
        if bad:
            raise ScriptError(f"{where}.when: unknown condition(s) {bad} (known: {', '.join(sorted(_WHEN_KEYS))})")
        do = raw.get("do")
        if do not in SCRIPT_ACTIONS:
            raise ScriptError(f"{where}.do: unknown operator action {do!r} (known: {', '.join(SCRIPT_ACTIONS)})")
        args = raw.get("args", {})
        if not isinstance(args, Mapping):
            raise ScriptError(f"{where}.args: must be a mapping")
        if do == "gateway" and args.get("command") not in GATEWAY_OPERATOR_COMMANDS:
            raise ScriptError(f"{where}.args.command: one of {', '.join(GATEWAY_OPERATOR_COMMANDS)}")
        nums = {}
        for key, default in (("after_s", 0.0), ("retry_s", 1.0)):
            v = raw.get(key, default)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
                raise ScriptError(f"{where}.{key}: must be a number >= 0, got {v!r}")
            nums[key] = float(v)
        once = raw.get("once", False)
        if not isinstance(once, bool):
            raise ScriptError(f"{where}.once: must be true or false")
        rules.append(Rule(dict(when), do, dict(args), nums["after_s"], nums["retry_s"], once))
    return rules


class ScriptedOperator:
    """Fires the rules of a script against the runner's view (see the module docstring)."""

    exits_when_ended = True

    def __init__(self, rules: Sequence[Rule], *, clock: Callable[[], float] = time.monotonic,
                 out: Callable[[str], None] | None = None) -> None:
        self.rules = list(rules)
        self._clock = clock
        self._out = off_loop(out)
        self._last: Rule | None = None
        self._answers = _Answers()
        self._awaiting: int | None = None  # answers seen when our last gateway command was sent

    def poll(self, view: RunnerView) -> list[tuple[str, dict[str, Any]]]:
        now = self._clock()
        said = self._answers.new(view)
        if said is not None and self._out is not None:
            self._out(f"script: {said}")
        if self._awaiting is not None and view.gateway_answer[0] > self._awaiting:
            self._awaiting = None
        sit = _situation(view)
        for rule in self.rules:
            if rule.once and rule.fired:
                continue
            if rule.do == "gateway" and self._awaiting is not None:
                continue  # as an operator does: wait for the gateway's answer before the next command
            if not rule.matches(view):
                rule._situation = None
                rule._done_for = None  # a situation that ends and comes back is a new one
                continue
            if rule._situation != sit:
                rule._situation, rule._since = sit, now
                rule._done_for = None
            if rule._done_for == sit or now - rule._since < rule.after_s or now < rule._next_try:
                continue
            # A gateway command's outcome comes later, from the gateway: instead of once per situation,
            # such a rule fires again every retry_s for as long as its condition holds.
            rule._done_for = None if rule.do == "gateway" else sit
            rule._next_try = now + rule.retry_s if rule.do == "gateway" else 0.0
            rule.fired += 1
            self._last = rule
            return [(rule.do, dict(rule.args))]  # one action per turn: the next rule sees its effect
        return []

    def result(self, action: str, step: Step, args: Mapping[str, Any] | None = None) -> None:
        if self._out is not None:
            self._out(f"script: {describe_result(action, args or {}, step)}")
        if action == "gateway" and step.accepted:
            self._awaiting = self._answers.seen  # the link always answers: the gateway's ack, or none came
        if not step.accepted and self._last is not None:
            self._last._done_for = None  # may fire again after retry_s
            self._last._next_try = self._clock() + self._last.retry_s

    def report(self, text: str) -> None:
        if self._out is not None:
            self._out(f"script: {text}")


# ------------------------------------------------------------------------------ interactive

HELP = """\
commands (arguments in CAPITALS):
  status                  show the session now
  consent                 record consent (the form version of the study file, the time)
  end-familiarization     end the familiarization (also ends by itself at the limit)
  removed                 the support under the CMO is removed (starts the set's tasks)
  returned                the support is back under the CMO (then the TLX)
  pause | resume          pause the session (a running task is aborted and redone) / go on
  abort [REASON]          abort the running task; it is run again as a new attempt
  note TEXT               add a note to the journal
  end yes                 end the session early
  gateway COMMAND         arm | disarm | estop | clear_estop | zero | mrac_settle | mrac_freeze
                          (says `sent`, then the gateway's answer: done, or refused and why)
  reapply                 apply the condition in force again (clear a deadman stop, the study's
                          steps, arm); the session pauses until it is done, then `resume`
  go-anyway               give the go although the CMO is not at the task's start yet (a set's
                          first task, a new attempt: the headset shows the start; journaled, and
                          the analysis flags the trial)
  tlx                     type the participant's NASA-TLX for this set (asks each value)
  survey                  type the participant's survey answers (asks each item)
  help | quit"""

_ALIASES = {"removed": "confirm_support_removed", "support-removed": "confirm_support_removed",
            "returned": "confirm_support_returned", "support-returned": "confirm_support_returned",
            "end-familiarization": "end_familiarization", "abort": "abort_task", "reapply": "reapply_condition"}


@dataclass
class _Form:
    """Questions asked one per line: (key, text, lo, hi, step); `finish` builds the action."""

    questions: list[tuple[str, str, int, int, int]]
    finish: Callable[[dict[str, int]], tuple[str, dict[str, Any]]]
    got: dict[str, int] = field(default_factory=dict)


class InteractiveConsole:
    """Reads commands from a terminal on a thread (the loop never waits for typing)."""

    exits_when_ended = False

    def __init__(self, stream: TextIO = sys.stdin, out: Callable[[str], None] = print, *,
                 status_every_s: float = 5.0, clock: Callable[[], float] = time.monotonic) -> None:
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._out = off_loop(out)
        self._form: _Form | None = None
        self._shown: tuple[Any, ...] | None = None
        self._status_every_s = status_every_s
        self._clock = clock
        self._last_status = 0.0
        self._answers = _Answers()
        threading.Thread(target=self._read, args=(stream,), daemon=True, name="console-input").start()

    def _read(self, stream: TextIO) -> None:
        for line in stream:
            self._lines.put(line.rstrip("\n"))
        self._lines.put(None)

    def poll(self, view: RunnerView) -> list[tuple[str, dict[str, Any]]]:
        shown = (view.state, view.paused, view.set_index, view.task_index, view.attempt, view.headsets,
                 view.gateway.supervisor, view.gateway.ready, view.refusal, view.alignment, view.applying,
                 view.start_distance_m is not None)
        now = self._clock()
        running = view.trial_elapsed_s is not None or view.timer_s is not None
        if shown != self._shown or (running and self._form is None and now - self._last_status >= self._status_every_s):
            # on every change, and every few seconds while a timer runs (the task timer, the countdown)
            self._shown = shown
            self._last_status = now
            self._out(format_view(view))
        said = self._answers.new(view)
        if said is not None:
            self._out(said)
        try:
            line = self._lines.get_nowait()
        except queue.Empty:
            return []
        if line is None:
            return [("quit", {})]  # end of input
        return self._command(line.strip(), view)

    def _command(self, line: str, view: RunnerView) -> list[tuple[str, dict[str, Any]]]:
        if self._form is not None:
            return self._answer(line)
        if not line:
            return []
        word, _, rest = line.partition(" ")
        word = word.lower()
        rest = rest.strip()
        if word == "help":
            self._out(HELP)
        elif word == "status":
            self._out(format_view(view))
        elif word == "quit":
            return [("quit", {})]
        elif word == "note":
            return [("note", {"text": rest})]
        elif word in ("abort", "abort_task"):
            return [("abort_task", {"reason": rest} if rest else {})]
        elif word in ("end", "end_early"):
            if rest != "yes":
                self._out("to end the session early type: end yes")
                return []
            return [("end_early", {})]
        elif word == "gateway":
            cmd = rest.replace("-", "_")
            if cmd not in GATEWAY_OPERATOR_COMMANDS:
                self._out(f"gateway needs one of: {', '.join(GATEWAY_OPERATOR_COMMANDS)}")
                return []
            return [("gateway", {"command": cmd})]
        elif word == "tlx":
            self._start_tlx(view)
        elif word == "survey":
            self._start_survey(view)
        else:
            action = _ALIASES.get(word, word.replace("-", "_"))
            if action not in OPERATOR_ACTIONS or action in ("gateway", "note"):
                self._out(f"unknown command {word!r}; type help")
                return []
            return [(action, {})]
        return []

    def _start_tlx(self, view: RunnerView) -> None:
        p = view.prompt
        if p is None or p["kind"] != "tlx":
            self._out("the session is not waiting for a TLX now")
            return
        qs = [(s, f"{s} (0 .. 100, steps of 5)", 0, 100, 5) for s in SUBSCALES]
        pairs = [tuple(pair) for pair in p["pairs"]]
        qs += [(f"pair{i}", f"which contributed more: 1 = {a}, 2 = {b}", 1, 2, 1) for i, (a, b) in enumerate(pairs)]

        def finish(got: dict[str, int]) -> tuple[str, dict[str, Any]]:
            return ("tlx", {"set_index": p["set_index"], "ratings": {s: got[s] for s in SUBSCALES},
                            "pairwise_choices": [pair[got[f"pair{i}"] - 1] for i, pair in enumerate(pairs)]})
        self._begin(_Form(qs, finish), f"NASA-TLX of set {p['set_index']}")

    def _start_survey(self, view: RunnerView) -> None:
        p = view.prompt
        if p is None or p["kind"] != "survey":
            self._out("the session is not waiting for a survey now")
            return
        qs = []
        for item in p["items"]:
            lo, hi = (1, 7) if item["scale"] == "semantic_differential_7" else (1, 5)
            qs.append((item["id"], f"{item['text']} [{lo} = {item['anchor_low']} .. {hi} = {item['anchor_high']}]",
                       lo, hi, 1))

        def finish(got: dict[str, int]) -> tuple[str, dict[str, Any]]:
            return ("survey", {"questionnaire": p["questionnaire"], "answers": dict(got)})
        self._begin(_Form(qs, finish), f"{p['questionnaire']} survey")

    def _begin(self, form: _Form, title: str) -> None:
        self._form = form
        self._out(f"--- {title}: one value per line ('cancel' to stop)")
        self._out(form.questions[0][1])

    def _answer(self, line: str) -> list[tuple[str, dict[str, Any]]]:
        form = self._form
        assert form is not None
        if line.lower() == "cancel":
            self._form = None
            self._out("cancelled; nothing was sent")
            return []
        key, text, lo, hi, step = form.questions[len(form.got)]
        try:
            value = int(line)
            if not lo <= value <= hi or (value - lo) % step:
                raise ValueError
        except ValueError:
            self._out(f"  {line!r} is not one of {lo}..{hi} in steps of {step}; again:")
            self._out(text)
            return []
        form.got[key] = value
        if len(form.got) < len(form.questions):
            self._out(form.questions[len(form.got)][1])
            return []
        self._form = None
        return [form.finish(form.got)]

    def result(self, action: str, step: Step, args: Mapping[str, Any] | None = None) -> None:
        self._out(describe_result(action, args or {}, step))

    def report(self, text: str) -> None:
        self._out(text)


def format_view(v: RunnerView) -> str:
    where = v.state + (" (PAUSED: " + v.pause_reason + ")" if v.paused else "")
    parts = [f"[{v.session_id} {v.participant_id}] {where}"]
    if v.set_index is not None:
        parts.append(f"set {v.set_index + 1}/{v.n_sets} ({v.condition})")
    if v.task_index is not None:
        parts.append(f"task {v.task_index + 1}/{v.n_tasks} {v.task or ''}"
                     + (f" attempt {v.attempt}" if v.attempt else ""))
    if v.start_distance_m is not None:
        parts.append(f"waiting for the CMO at the start ({v.start_distance_m:.2f} m away; go-anyway to override)")
    elif v.trial_elapsed_s is not None:
        parts.append(f"t = {v.trial_elapsed_s:.1f} s")
    elif v.timer_s is not None:
        parts.append(f"timer {v.timer_s:.1f} s")
    parts.append(f"headset: {', '.join(v.headsets) or 'none'}")
    parts.append(f"frames: {v.alignment or 'not aligned'}")
    if v.applying:
        parts.append(v.applying + (f" ({v.refusal})" if v.refusal else ""))
    g = v.gateway
    parts.append(f"robot: {'ready' if g.ready else 'NOT READY (' + g.why_not_ready() + ')'}")
    parts.append(f"done {v.completed_trials} tasks")
    return " | ".join(parts)


# ----------------------------------------------------------------------------------- output


class OffLoopOutput:
    """Prints from its own thread: a slow terminal or a full pipe never holds up the session loop."""

    def __init__(self, write: Callable[[str], None] = print) -> None:
        self._write = write
        self._lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._run, daemon=True, name="console-output").start()
        _OUTPUTS.append(self)

    def __call__(self, text: str) -> None:
        self._lines.put(text)

    def _run(self) -> None:
        while True:
            text = self._lines.get()
            try:
                self._write(text)
            except (OSError, ValueError):  # a closed terminal: the session goes on
                pass
            finally:
                self._lines.task_done()

    def flush(self, timeout_s: float = 5.0) -> None:
        """Wait (at most `timeout_s`: a stuck terminal must not hang the exit) until every line is written."""
        q = self._lines
        with q.all_tasks_done:
            q.all_tasks_done.wait_for(lambda: not q.unfinished_tasks, timeout=timeout_s)


_OUTPUTS: list[OffLoopOutput] = []


def off_loop(out: Callable[[str], None] | None) -> Callable[[str], None] | None:
    """The terminal (`print`) is written from a thread; any other callable (a test's list) is kept as it is."""
    return OffLoopOutput(out) if out is print else out


def flush_output() -> None:
    for output in _OUTPUTS:
        output.flush()


atexit.register(flush_output)


# ------------------------------------------------------------------------------------- loop


def run_session(runner: Runner, operator: Any, *, linger_s: float = 0.3,
                should_stop: Callable[[], bool] = lambda: False) -> int:
    """Drive `runner` with `operator` until quit (or, for a script, until the session ended)."""
    try:
        return _drive(runner, operator, linger_s, should_stop)
    finally:
        flush_output()  # what the console printed comes before whatever the caller prints next


def _drive(runner: Runner, operator: Any, linger_s: float, should_stop: Callable[[], bool]) -> int:
    runner.begin()
    operator.report(runner.privacy_notice)  # once per session: where the notes typed here are stored
    ended_at: float | None = None
    warned = ""
    while not should_stop():
        runner.step()
        view = runner.view()
        if view.loop_warning != warned:  # changes at most once every 10 s (Runner)
            warned = view.loop_warning
            operator.report(f"warning: {warned}")
        for action, args in operator.poll(view):
            if action == "quit":
                return 0
            try:
                step = runner.operator(action, args)
            except UnknownAction as exc:
                operator.report(str(exc))
                continue
            operator.result(action, step, args)
        if runner.finished and operator.exits_when_ended:
            ended_at = ended_at or time.monotonic()
            if time.monotonic() - ended_at >= linger_s:  # let the last messages reach the headset
                return 0
    return 0
