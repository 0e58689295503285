"""The session engine: an explicit state machine with no I/O.

Rules of this module (the h11 shape):

- Every transition is a row of `TABLE`: (state, event) -> next state, with an optional guard
  and the actions to run. Nothing else changes the state; `docs/session-states.md` is drawn
  from the table by `state_diagram()`, so the documentation cannot drift from the code.
- The engine is fed events with the time passed in (`handle(event, now_ns)`, `tick(now_ns)`)
  and returns a `Step`: the *records* to commit to the study database and the *actions* to
  perform afterwards (publish to the headset, send a gateway command). The runner commits the
  records and the new snapshot in one transaction before it performs a single action, so a
  crash can never leave an action done whose cause is not on disk.
- An event with no row for the current state, a failed guard or a bad answer is refused with a
  reason and changes nothing (the engine works on a copy of its context). Refused operator
  actions are still journaled (`OperatorRecord(ok=False)`), because the journal says what the
  operator tried.
- The context is plain JSON (`snapshot()`), so a session is restored exactly after a crash;
  the `restarted` event then makes the interrupted task a new attempt and pauses the session
  until the operator resumes.

Pause: while paused the phase timers (pause countdown, familiarization limit) are frozen and
only `resume`, `note`, `end_early`, `reapply_condition`, gateway commands, answers and peer
events are taken. Pausing (or losing the headset or the robot, or a restart) during a task ends
that attempt as `aborted` with the reason and the task is run again as a new attempt after the
countdown.

Applying a condition (the `change`): the study's `condition_change` steps, one gateway command
at a time, each waiting for its ack (asked again every `retry_s` after a refusal or a lost ack),
and `wait_s` waits. It runs whether or not the session is paused: a pause freezes the
procedure, not the robot's set-up. Every application starts by clearing a stop the gateway
latched only because of the server itself (`SERVER_STOPS`: its heartbeat missing, its link
closed, its loop stalled); any other stop (an operator's e-stop, a fault) waits for the
operator's `gateway clear_estop`.

Recovery: after a server restart (`restarted`), a gateway restart (`gateway_reset`: its state
stream's tick went back) or the operator's `reapply_condition`, in a state where a condition is
in force (`CONDITION_STATES`), the session pauses and re-applies the condition in the order the
gateway accepts — clear a stop the server's absence latched (`deadman`, `server_lost`,
`server_stalled`), the study's steps (set_condition, MRAC settle/freeze,
zero), arm — and only then does `resume` succeed. After a server restart mid-set, a gateway that
still reports the condition kept it and its rest pose: it is only cleared and armed (the whole
condition follows if it refuses to arm), so the rest pose is not taken again mid-set.
An aborted attempt, and a pause, take the goal away (`task_goal` with no goal) until the next go.

Start: the paper's participants "start and end each set in the center of the experimental
workspace", and each task starts where the last one ended. When the countdown before a set's
first task, or before a new attempt at any task (the last one was aborted, wherever the CMO then
was), is over and the CMO is not within the completion tolerance of the task's start, there is
no go yet: the headset is shown the start (`task_goal` with that pose and no task) and the go
follows once the CMO is there (`cmo_at_start`, fed by `tick`), or when the operator says
`go_anyway` (journaled).
"""

from __future__ import annotations

import copy
import math
import random
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from experiment_server import tlx as tlx_scoring
from experiment_server.completion import GoalPose, within_tolerance
from experiment_server.plan import SessionPlan
from experiment_server.study import Study
from protocols.poses import pose_in_frame

__all__ = [
    "ACTIONS_WHILE_PAUSED",
    "CONDITION_STATES",
    "GATEWAY_OPERATOR_COMMANDS",
    "GatewaySeen",
    "OPERATOR_ACTIONS",
    "STATES",
    "TABLE",
    "Engine",
    "Event",
    "Row",
    "Step",
    "state_diagram",
]

STATES: tuple[str, ...] = (
    "consent", "pre_survey", "familiarization_setup", "familiarization", "applying_condition",
    "support_removal", "task_pause", "task_go", "support_return", "tlx", "post_survey", "ended",
)

# What the operator can do at the console (each is an Event named after the action).
OPERATOR_ACTIONS: tuple[str, ...] = (
    "consent", "end_familiarization", "confirm_support_removed", "confirm_support_returned",
    "pause", "resume", "abort_task", "note", "end_early", "gateway", "reapply_condition", "go_anyway",
)
GATEWAY_OPERATOR_COMMANDS: tuple[str, ...] = ("arm", "disarm", "estop", "clear_estop", "zero", "mrac_settle", "mrac_freeze")
# Everything else an operator does is refused while the session is paused.
ACTIONS_WHILE_PAUSED: frozenset[str] = frozenset({"resume", "note", "end_early", "gateway", "reapply_condition"})
# States in which a condition is in force on the gateway and the robot is in use: a restart
# (of the server or the gateway) re-applies it there. Elsewhere the next set applies its own.
CONDITION_STATES: tuple[str, ...] = ("familiarization_setup", "familiarization", "applying_condition",
                                     "support_removal", "task_pause", "task_go")
DEADMAN_STOP = "deadman"  # first word of the gateway's stop reason for a missing server heartbeat
SERVER_STOPS = frozenset({DEADMAN_STOP, "server_lost", "server_stalled"})
"""Stop reasons the gateway latches because of the server itself (silent, link closed, loop stalled):
the only stops a (restarted) server clears by itself; any other waits for the operator."""

TLX_QUESTIONS: dict[str, str] = {
    "mental": "How mentally demanding was the task?",
    "physical": "How physically demanding was the task?",
    "temporal": "How hurried or rushed was the pace of the task?",
    "performance": "How successful were you in accomplishing what you were asked to do?",
    "effort": "How hard did you have to work to accomplish your level of performance?",
    "frustration": "How insecure, discouraged, irritated, stressed, and annoyed were you?",
}


# ----------------------------------------------------------------------------------- events


@dataclass(frozen=True)
class Event:
    """One input to the engine. `name` selects the table rows; `args` carries the data.

    Operator actions use the action's name (`pause`, `confirm_support_removed`, ...). The others:
    `survey_answered` {questionnaire, answers, source, prompt_id?}, `tlx_answered` {set_index,
    ratings, pairwise_choices, source, prompt_id?}, `gateway_ack` {purpose, ok, reason},
    `task_completed` {set_index, task_index, attempt, entered_ns, confirmed_ns, path_length_m},
    `timer` {timer}, `change_timer` {timer: retry | settle | check}, `headset_connected`,
    `headset_dropped`, `gateway_ready`, `gateway_stopped` {reason}, `gateway_reset` {tick, before},
    `restarted`, `cmo_at_start` {distance_m} (the CMO reached the start the session waits for).
    """

    name: str
    args: Mapping[str, Any] = field(default_factory=dict)

    @property
    def is_operator(self) -> bool:
        return self.name in OPERATOR_ACTIONS


@dataclass(frozen=True)
class GatewaySeen:
    """The gateway's latest fresh state, as the runner passes it to `Engine.tick`: whether a
    stop needs clearing, and (by `tick` going back) whether the gateway process restarted."""

    tick: int
    supervisor: str
    stop_reasons: tuple[str, ...] = ()
    condition: str | None = None


# ---------------------------------------------------------------------------------- outputs


@dataclass(frozen=True)
class EventRecord:
    """A session event (journal row and `session_event` message)."""

    event: str
    state: str
    detail: dict[str, Any]


@dataclass(frozen=True)
class OperatorRecord:
    """An operator action, accepted or not (journal row and `operator_action` message)."""

    action: str
    args: dict[str, Any]
    ok: bool
    reason: str


@dataclass(frozen=True)
class ConsentRecord:
    form_version: str
    t_ns: int


@dataclass(frozen=True)
class TrialStart:
    set_index: int
    task_index: int
    task: str
    attempt: int
    condition: str
    go_ns: int
    goal: tuple[float, float, float]
    planned_start: tuple[float, float]  # the previous goal; the workspace origin for the first task
    cmo_at_go: tuple[float, float, float] | None  # the latest CMO pose at go, if any


@dataclass(frozen=True)
class TrialEnd:
    """The end of an attempt: `completed`, or `aborted` with the reason."""

    set_index: int
    task_index: int
    attempt: int
    status: str
    ended_ns: int
    completed_ns: int | None = None
    confirmed_ns: int | None = None
    path_length_m: float | None = None
    reason: str = ""


@dataclass(frozen=True)
class TlxRecord:
    set_index: int
    ratings: dict[str, int]
    pairs_shown: list[list[str]]
    choices: list[str]
    weights: dict[str, int] | None
    raw_score: float
    weighted_score: float | None
    scoring_version: int
    source: str
    t_ns: int


@dataclass(frozen=True)
class SurveyRecord:
    questionnaire: str
    answers: tuple[tuple[str, str, int, str, str], ...]  # (item_id, scale, value, anchor_low, anchor_high)
    source: str
    t_ns: int


@dataclass(frozen=True)
class SetBegin:
    set_index: int
    condition: str


@dataclass(frozen=True)
class SetEnd:
    set_index: int


@dataclass(frozen=True)
class SessionEnd:
    status: str  # completed | ended_early


Record = (EventRecord | OperatorRecord | ConsentRecord | TrialStart | TrialEnd | TlxRecord | SurveyRecord
          | SetBegin | SetEnd | SessionEnd)


@dataclass(frozen=True)
class Publish:
    """Publish a message on the headset stream."""

    type: str
    payload: dict[str, Any]


@dataclass(frozen=True)
class GatewayCommand:
    """Send a `gateway_command`; its ack comes back as a `gateway_ack` event with `purpose`."""

    command: str
    condition: dict[str, Any] | None
    reason: str
    purpose: str


Action = Publish | GatewayCommand


@dataclass(frozen=True)
class Step:
    """What one event did: accepted or refused (with why), records to commit, actions to do."""

    accepted: bool
    reason: str
    state: str
    records: tuple[Any, ...] = ()
    actions: tuple[Any, ...] = ()


class Refused(Exception):
    """Raised inside an action to refuse the event; the context copy is thrown away."""


# ------------------------------------------------------------------------------------ table


@dataclass(frozen=True)
class Row:
    """(state, event) -> target. `target` "=" stays; `state` "*" stands for every state but ended
    that has no row of its own for the event."""

    state: str
    event: str
    target: str
    guard: str | None = None
    actions: tuple[str, ...] = ()


TABLE: tuple[Row, ...] = (
    Row("consent", "consent", "pre_survey", actions=("record_consent",)),
    Row("pre_survey", "survey_answered", "familiarization_setup", actions=("record_survey",)),
    Row("familiarization_setup", "gateway_ack", "familiarization", guard="change_done", actions=("change_finished",)),
    Row("familiarization_setup", "gateway_ack", "=", guard="change_step_done", actions=("next_change_step",)),
    Row("familiarization_setup", "gateway_ack", "=", guard="change_refused", actions=("retry_later",)),
    Row("familiarization_setup", "gateway_ack", "=", actions=("record_ack",)),
    Row("familiarization", "end_familiarization", "applying_condition", actions=("first_set",)),
    Row("familiarization", "timer", "applying_condition", guard="familiarization_over", actions=("first_set",)),
    Row("applying_condition", "gateway_ack", "support_removal", guard="change_done", actions=("change_finished",)),
    Row("applying_condition", "gateway_ack", "=", guard="change_step_done", actions=("next_change_step",)),
    Row("applying_condition", "gateway_ack", "=", guard="change_refused", actions=("retry_later",)),
    Row("applying_condition", "gateway_ack", "=", actions=("record_ack",)),
    Row("support_removal", "confirm_support_removed", "task_pause", guard="participant_ready", actions=("first_task",)),
    Row("task_pause", "timer", "task_go", guard="pause_over_at_start"),
    Row("task_pause", "timer", "=", guard="pause_over", actions=("bring_to_start",)),
    Row("task_pause", "cmo_at_start", "task_go", guard="bringing_to_start", actions=("start_reached",)),
    Row("task_pause", "go_anyway", "task_go", guard="bringing_to_start", actions=("start_reached",)),
    Row("task_go", "task_completed", "task_pause", guard="more_tasks", actions=("complete_trial", "next_task")),
    Row("task_go", "task_completed", "support_return", guard="last_task", actions=("complete_trial",)),
    Row("task_go", "abort_task", "task_pause", actions=("abort_trial",)),
    Row("task_go", "pause", "task_pause", actions=("abort_trial", "pause")),
    Row("task_go", "headset_dropped", "task_pause", actions=("abort_trial", "pause")),
    Row("task_go", "gateway_stopped", "task_pause", actions=("abort_trial", "pause")),
    Row("task_go", "restarted", "task_pause", actions=("abort_trial", "pause", "reapply")),
    Row("task_go", "gateway_reset", "task_pause", actions=("abort_trial", "pause", "reapply")),
    Row("task_go", "reapply_condition", "task_pause", actions=("abort_trial", "pause", "reapply")),
    Row("task_go", "end_early", "ended", actions=("abort_trial", "end_early")),
    Row("task_pause", "headset_dropped", "=", actions=("pause",)),
    Row("task_pause", "gateway_stopped", "=", actions=("pause",)),
    Row("task_pause", "restarted", "=", actions=("restart_countdown", "pause", "reapply")),
    Row("task_pause", "resume", "=", guard="participant_ready", actions=("resume",)),
    Row("support_return", "confirm_support_returned", "tlx"),
    Row("tlx", "tlx_answered", "applying_condition", guard="more_sets", actions=("record_tlx", "next_set")),
    Row("tlx", "tlx_answered", "post_survey", guard="last_set", actions=("record_tlx",)),
    Row("post_survey", "survey_answered", "ended", actions=("record_survey", "end_completed")),
    Row("*", "restarted", "=", guard="condition_in_force", actions=("announce", "pause", "reapply")),
    Row("*", "restarted", "=", actions=("announce", "pause")),
    Row("*", "gateway_reset", "=", guard="condition_in_force", actions=("pause", "reapply")),
    Row("*", "gateway_reset", "="),
    Row("*", "reapply_condition", "=", guard="condition_in_force", actions=("pause", "reapply")),
    Row("*", "gateway_ack", "=", guard="change_done", actions=("change_finished",)),
    Row("*", "gateway_ack", "=", guard="change_step_done", actions=("next_change_step",)),
    Row("*", "gateway_ack", "=", guard="change_refused", actions=("retry_later",)),
    Row("*", "gateway_ack", "=", actions=("record_ack",)),
    Row("*", "change_timer", "=", guard="retry_due", actions=("send_change_step",)),
    Row("*", "change_timer", "=", guard="settled", actions=("next_change_step",)),
    Row("*", "change_timer", "=", guard="check_due", actions=("send_change_step",)),
    Row("*", "pause", "=", actions=("pause",)),
    Row("*", "resume", "=", actions=("resume",)),
    Row("*", "note", "=", actions=("note",)),
    Row("*", "gateway", "=", actions=("operator_gateway_command",)),
    Row("*", "end_early", "ended", actions=("end_early",)),
    Row("*", "headset_connected", "="),
    Row("*", "headset_dropped", "="),
    Row("*", "gateway_ready", "="),
    Row("*", "gateway_stopped", "="),
    Row("ended", "note", "=", actions=("note",)),
    Row("ended", "gateway", "=", actions=("operator_gateway_command",)),
    Row("ended", "gateway_ack", "=", actions=("record_ack",)),
    Row("ended", "headset_connected", "="),
    Row("ended", "headset_dropped", "="),
    Row("ended", "gateway_ready", "="),
    Row("ended", "gateway_stopped", "="),
    Row("ended", "gateway_reset", "="),
    Row("ended", "restarted", "="),
)

_GUARD_LABELS = {
    "change_done": "last step acked", "change_step_done": "step acked", "change_refused": "refused",
    "retry_due": "retry", "settled": "wait over", "check_due": "gateway state seen",
    "condition_in_force": "a condition in force",
    "familiarization_over": "limit reached", "participant_ready": "headset + robot ready",
    "pause_over": "countdown over", "pause_over_at_start": "countdown over, CMO at the start",
    "bringing_to_start": "waiting for the CMO at the start", "more_tasks": "more tasks", "last_task": "last task",
    "more_sets": "more sets", "last_set": "last set",
}


def _rows_for(state: str, event: str) -> list[Row]:
    """Rows for (state, event): the state's own rows if it has any (tried in order), else the wildcard ones."""
    own = [r for r in TABLE if r.state == state and r.event == event]
    if own or state == "ended":
        return own
    return [r for r in TABLE if r.state == "*" and r.event == event]


def state_diagram() -> str:
    """docs/session-states.md, drawn from TABLE (a Mermaid state diagram and the table itself)."""
    lines = [
        "# Session states",
        "",
        "Generated from `experiment_server/session.py` `TABLE` by `state_diagram()`; a test checks",
        "that this file matches the table. Regenerate with",
        "`.venv/bin/python -m experiment_server.session > docs/session-states.md`.",
        "",
        "Rows with state `*` apply in every state but `ended` that has no row of its own for the",
        "event; a state's own rows are tried in order (the first whose guard holds wins); a target",
        "`=` stays in the state.",
        "While the session is paused only `resume`, `note`, `end_early`, `reapply_condition`, `gateway`,",
        "answers and peer events are taken, and the phase timers are frozen; applying a condition",
        "(`change_timer`, the gateway's acks) goes on while paused.",
        "",
    ]
    lines += [f"From every state but `ended`, `{r.event}` leads to `{r.target}` (not drawn)." for r in TABLE
              if r.state == "*" and r.target != "="]
    lines += [
        "",
        "```mermaid",
        "stateDiagram-v2",
        "    [*] --> consent",
    ]
    for r in TABLE:
        if r.state == "*" or r.target == "=":
            continue
        label = r.event + (f" [{_GUARD_LABELS[r.guard]}]" if r.guard else "")
        lines.append(f"    {r.state} --> {r.target} : {label}")
    lines += ["    ended --> [*]", "```", "", "| state | event | guard | next | actions |", "|---|---|---|---|---|"]
    for r in TABLE:
        lines.append(f"| {r.state} | {r.event} | {r.guard or ''} | {r.target} | {', '.join(r.actions)} |")
    lines.append("")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------- engine


def _new_context() -> dict[str, Any]:
    return {
        "state": "consent",
        "paused": False,
        "pause_reason": "",
        "set_index": None,
        "task_index": None,
        "attempts": {},           # "set:task" -> attempts started
        "trial": None,            # the running attempt
        "timer": None,            # {"name", "deadline_ns" (None while paused), "remaining_ns"}
        "change": None,           # the condition being applied on the gateway (Engine._begin_change)
        "changes": 0,             # applications begun, so an ack of an earlier one is never taken for this one
        "operator_answers": 0,    # the gateway's answers to operator commands so far
        "operator_answer": None,  # the latest: {"command", "ok", "reason", "supervisor"}
        "tlx_weights": None,      # weights from the first set's pairwise comparisons (first_set)
        "consent_given": False,
        "completed_trials": 0,
        "prompt_seq": 0,          # numbers every prompt shown, so a prompt shown again is a new one
        "to_start": False,        # the countdown is over; the go waits for the CMO at the task's start
        "ended_status": None,
        "headset_connected": False,
        "gateway_ready": False,
    }


class _Out:
    def __init__(self) -> None:
        self.records: list[Any] = []
        self.actions: list[Any] = []


class Engine:
    """One session's state machine. Construct fresh, or from a `snapshot()` to resume."""

    def __init__(self, study: Study, plan: SessionPlan, *, session_id: str, participant_id: str,
                 snapshot: Mapping[str, Any] | None = None) -> None:
        if plan.n_sets != study.sets_per_participant:
            raise ValueError(f"the plan has {plan.n_sets} sets but the study asks for {study.sets_per_participant}")
        self.study = study
        self.plan = plan
        self.session_id = session_id
        self.participant_id = participant_id
        self._ctx: dict[str, Any] = _new_context() if snapshot is None else _upgraded(snapshot)
        if snapshot is not None:
            # Peers are unknown until the runner hears from them again.
            self._ctx["headset_connected"] = False
            self._ctx["gateway_ready"] = False
        self._last_cmo: tuple[float, float, float] | None = None
        self._gateway: GatewaySeen | None = None  # the latest fresh gateway state (live, not in the snapshot)
        self._gateway_tick: int | None = None
        self._held_target: str | None = None  # the target whose condition the gateway was last seen holding

    # -- read side ------------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        return copy.deepcopy(self._ctx)

    @property
    def state(self) -> str:
        return self._ctx["state"]

    @property
    def paused(self) -> bool:
        return self._ctx["paused"]

    @property
    def ended(self) -> bool:
        return self._ctx["state"] == "ended"

    @property
    def trial(self) -> dict[str, Any] | None:
        """The running attempt (set_index, task_index, task, attempt, go_ns, goal), if any."""
        t = self._ctx["trial"]
        return None if t is None or self._ctx["state"] != "task_go" or self._ctx["paused"] else dict(t)

    @property
    def task_start(self) -> tuple[float, float, float] | None:
        """The planned start (x, y, yaw) of the task the session is at (None outside the tasks)."""
        c = self._ctx
        if c["state"] not in ("task_pause", "task_go") or c["task_index"] is None:
            return None
        return self._task_start(c)

    @property
    def start_distance_m(self) -> float | None:
        """While the go waits for the CMO at the task's start: how far the CMO is from it (None
        when not waiting, or no pose has arrived)."""
        return self._distance_from_start(self._ctx) if self._ctx["to_start"] else None

    def timer_remaining_ns(self, now_ns: int) -> int | None:
        t = self._ctx["timer"]
        if t is None:
            return None
        if t["deadline_ns"] is None:
            return t["remaining_ns"]
        return max(0, t["deadline_ns"] - now_ns)

    @property
    def change(self) -> dict[str, Any] | None:
        """The condition being applied (a copy): steps, the step, the awaited ack's purpose, the refusal."""
        c = self._ctx["change"]
        return None if c is None else copy.deepcopy(c)

    @property
    def awaited_purpose(self) -> str | None:
        """The purpose of the gateway ack the application waits for, if any."""
        c = self._ctx["change"]
        return None if c is None else c["pending"]

    @property
    def change_refusal(self) -> str:
        """Why the application cannot go on now (the gateway's refusal, verbatim, or what it waits for)."""
        c = self._ctx["change"]
        return "" if c is None else c["refusal"]

    def describe_change(self) -> str:
        """One line for the operator: what is being applied, why, and the step."""
        return _describe_change(self._ctx["change"])

    @property
    def operator_answer(self) -> tuple[int, dict[str, Any] | None]:
        """(how many answers so far, the latest) of the gateway to the operator's commands."""
        a = self._ctx["operator_answer"]
        return self._ctx["operator_answers"], None if a is None else dict(a)

    def session_state_payload(self) -> dict[str, Any]:
        c = self._ctx
        return {"session_id": self.session_id, "participant_id": self.participant_id, "state": c["state"],
                "set_index": c["set_index"], "n_sets": self.plan.n_sets, "task_index": c["task_index"],
                "n_tasks": len(self.plan.sets[0].tasks), "paused": c["paused"]}

    def current_prompt(self) -> dict[str, Any] | None:
        """The questionnaire the session waits for: {"kind": "survey"|"tlx", ...} or None."""
        return self._prompt_for(self._ctx)

    def _prompt_for(self, c: Mapping[str, Any]) -> dict[str, Any] | None:
        if c["state"] in ("pre_survey", "post_survey"):
            q = self.study.questionnaire("pre" if c["state"] == "pre_survey" else "post")
            return {"kind": "survey", "questionnaire": q.id, "items": [i.to_payload() for i in q.items]}
        if c["state"] == "tlx":
            weighted = self._tlx_weighted(c)
            return {"kind": "tlx", "set_index": c["set_index"], "weighted": weighted,
                    "pairs": self._tlx_pairs(c["set_index"]) if weighted else []}
        return None

    # -- write side -----------------------------------------------------------------------

    def start(self, now_ns: int) -> Step:
        """The first step of a new session: announce the consent state."""
        out = _Out()
        self._announce(self._ctx, now_ns, out)
        out.actions.append(Publish("session_state", self.session_state_payload()))
        out.records.append(EventRecord("session_started", self.state, {"n_sets": self.plan.n_sets}))
        return Step(True, "", self.state, tuple(out.records), tuple(out.actions))

    def tick(self, now_ns: int, cmo: tuple[float, float, float] | None = None,
             gateway: GatewaySeen | None = None) -> list[Step]:
        """Time passes: fire due timers. `cmo` is the latest CMO (x, y, yaw), kept for trial starts;
        `gateway` the gateway's latest fresh state (None while it is stale or unknown)."""
        if cmo is not None:
            self._last_cmo = cmo
        steps = []
        if gateway is not None:
            before, self._gateway_tick = self._gateway_tick, gateway.tick
            self._gateway = gateway
            lost = self._condition_lost(gateway)
            if (before is not None and gateway.tick < before) or lost:
                # Its tick counter went back, or it no longer reports the condition it held: a new
                # gateway process, which knows no condition (one that lived too briefly for its
                # ticks to be seen still shows as the condition lost).
                args: dict[str, Any] = {"tick": gateway.tick, "before": before}
                if lost:
                    args["condition_lost"] = lost
                steps.append(self.handle(Event("gateway_reset", args), now_ns))
        else:
            self._gateway = None
        due = self._change_due(now_ns)
        if due is not None:
            step = self.handle(Event("change_timer", {"timer": due}), now_ns)
            if not step.accepted:  # a deadline no row wants any more: drop it rather than fire forever
                c = self._ctx["change"]
                if c is not None:
                    c["retry_ns"] = c["wait_ns"] = None
            steps.append(step)
        t = self._ctx["timer"]
        if t is not None and t["deadline_ns"] is not None and now_ns >= t["deadline_ns"]:
            step = self.handle(Event("timer", {"timer": t["name"]}), now_ns)
            if not step.accepted:
                self._ctx["timer"] = None
            steps.append(step)
        if self._ctx["to_start"] and not self._ctx["paused"] and self._at_start(self._ctx):
            away = self._distance_from_start(self._ctx) or 0.0
            steps.append(self.handle(Event("cmo_at_start", {"distance_m": round(away, 4)}), now_ns))
        return steps

    def _change_due(self, now_ns: int) -> str | None:
        """Which timer of the application is due now: retry (a refusal or a lost ack), settle (a
        wait step is over), check (the gateway's state says how a clearing step goes on)."""
        c = self._ctx["change"]
        if c is None:
            return None
        if c["retry_ns"] is not None and now_ns >= c["retry_ns"]:
            return "retry"
        if c["wait_ns"] is not None and now_ns >= c["wait_ns"]:
            return "settle"
        if c["pending"] is None and c["wait_ns"] is None and c["steps"][c["step"]].get("only_after"):
            outcome, why = self._clear_outcome(c)
            if outcome != "wait" or why != c["refusal"]:
                return "check"
        return None

    def handle(self, event: Event, now_ns: int) -> Step:
        """Apply one event; on refusal nothing changes (but a refused operator action is journaled)."""
        before = self._ctx
        ctx = copy.deepcopy(before)
        out = _Out()
        try:
            self._apply(ctx, event, now_ns, out)
        except Refused as exc:
            reason = str(exc)
            records: tuple[Any, ...] = ()
            if event.is_operator:
                records = (OperatorRecord(event.name, _jsonable(event.args), False, reason),)
            return Step(False, reason, before["state"], records, ())
        if event.is_operator:
            out.records.insert(0, OperatorRecord(event.name, _jsonable(event.args), True, ""))
        if _visible(before) != _visible(ctx) or event.name == "restarted":  # a restarted server's cache is empty
            self._ctx = ctx
            out.actions.append(Publish("session_state", self.session_state_payload()))
        self._ctx = ctx
        return Step(True, "", ctx["state"], tuple(out.records), tuple(out.actions))

    # -- the machine ----------------------------------------------------------------------

    def _apply(self, ctx: dict[str, Any], event: Event, now_ns: int, out: _Out) -> None:
        state = ctx["state"]
        rows = _rows_for(state, event.name)
        if not rows:
            if state == "ended":
                raise Refused(f"the session has ended; {event.name!r} is not possible")
            raise Refused(f"{event.name!r} is not possible in state {state!r}")
        if ctx["paused"] and event.is_operator and event.name not in ACTIONS_WHILE_PAUSED:
            raise Refused(f"the session is paused ({ctx['pause_reason']}); resume first")
        why_not = ""
        for row in rows:
            if row.guard is not None:
                ok, why = getattr(self, f"_g_{row.guard}")(ctx, event)
                if not ok:
                    why_not = why_not or why
                    continue
            self._observe(ctx, event, now_ns, out)
            for name in row.actions:
                getattr(self, f"_a_{name}")(ctx, event, now_ns, out)
            if row.target != "=":
                self._enter(ctx, row.target, now_ns, out)
            return
        raise Refused(why_not or f"{event.name!r} is not possible now")

    def _observe(self, ctx: dict[str, Any], event: Event, now_ns: int, out: _Out) -> None:
        """Peer health is tracked whatever the state; every peer event (and a restart) is journaled."""
        name = event.name
        if name == "headset_connected":
            ctx["headset_connected"] = True
        elif name == "headset_dropped":
            ctx["headset_connected"] = False
        elif name == "gateway_ready":
            ctx["gateway_ready"] = True
        elif name == "gateway_stopped":
            ctx["gateway_ready"] = False
        elif name not in ("restarted", "gateway_reset"):
            return
        out.records.append(EventRecord(name, ctx["state"], _jsonable(event.args)))

    def _enter(self, ctx: dict[str, Any], target: str, now_ns: int, out: _Out) -> None:
        source = ctx["state"]
        ctx["state"] = target
        out.records.append(EventRecord("state_changed", target, {"from": source, "to": target}))
        if target == "familiarization_setup":
            self._begin_change(ctx, now_ns, out)
        elif target == "familiarization":
            self._start_timer(ctx, "familiarization", self.study.familiarization_s, now_ns)
        elif target == "applying_condition":
            s = self.plan.sets[ctx["set_index"]]
            ctx["task_index"] = None
            out.records.append(SetBegin(s.set_index, s.condition))
            self._begin_change(ctx, now_ns, out)
        elif target == "task_pause":
            self._start_timer(ctx, "pause", self.study.pause_s, now_ns)
        elif target == "task_go":
            self._start_trial(ctx, now_ns, out)
        elif target == "support_return":
            out.records.append(SetEnd(ctx["set_index"]))
        elif target == "ended":
            ctx["timer"] = None
            ctx["change"] = None
            ctx["paused"] = False
            ctx["pause_reason"] = ""
        if source == "familiarization" and target != "familiarization":
            ctx["timer"] = None
        self._announce(ctx, now_ns, out)

    def _announce(self, ctx: dict[str, Any], now_ns: int, out: _Out) -> None:
        """What the headset shows in the current state (published on entry and after a restart)."""
        state = ctx["state"]
        say = lambda text: out.actions.append(Publish("ui_prompt", _prompt("instruction", text)))  # noqa: E731
        if state == "consent":
            say("Welcome. Please wait while the researcher goes over the consent form.")
        elif state in ("pre_survey", "post_survey"):
            qid = "pre" if state == "pre_survey" else "post"
            q = self.study.questionnaire(qid)
            ctx["prompt_seq"] += 1
            out.actions.append(Publish("survey_prompt", {"prompt_id": f"{qid}-{ctx['prompt_seq']}", "questionnaire": qid,
                                                         "items": [i.to_payload() for i in q.items]}))
            say(f"Please answer the {q.title.lower()}.")
        elif state == "familiarization_setup":
            say("Please wait: the robot is being set up.")
        elif state == "familiarization":
            minutes = self.study.familiarization_limit_s / 60.0
            say(f"Familiarization: move the object around with the robot (up to {minutes:g} minutes).")
        elif state == "applying_condition":
            out.actions.append(Publish("task_goal", _goal_payload(None, None, ctx)))
            say("Please wait: the robot is being set up for the next set.")
        elif state == "support_removal":
            say("Please grasp the handles. The support will be removed.")
        elif state == "task_pause" and ctx["paused"]:
            say("Paused. Please wait.")
        elif state == "task_pause" and ctx["to_start"]:
            self._show_start(ctx, now_ns, out)
        elif state == "task_pause":
            out.actions.append(Publish("ui_prompt", _prompt("pause", "Next task in",
                                                            countdown_s=self.timer_seconds(ctx, now_ns))))
        elif state == "task_go":
            t = ctx["trial"]
            out.actions.append(Publish("task_goal", _goal_payload(
                pose_in_frame(t["goal"][0], t["goal"][1], self.study.goal_z_m, yaw=t["goal"][2], t_ns=now_ns),
                t, ctx)))
            out.actions.append(Publish("ui_prompt", _prompt("go", "Go", timer_s=0.0)))
        elif state == "support_return":
            out.actions.append(Publish("task_goal", _goal_payload(None, None, ctx)))
            say("Set complete. Please hold still while the support is put back.")
        elif state == "tlx":
            ctx["prompt_seq"] += 1
            p = self._prompt_for(ctx)
            assert p is not None
            out.actions.append(Publish("tlx_prompt", {
                "prompt_id": f"tlx-{ctx['set_index']}-{ctx['prompt_seq']}", "set_index": ctx["set_index"],
                "subscales": [{"id": s, "label": tlx_scoring.LABELS[s], "question": TLX_QUESTIONS[s],
                               "anchor_low": tlx_scoring.ANCHORS[s][0], "anchor_high": tlx_scoring.ANCHORS[s][1]}
                              for s in tlx_scoring.SUBSCALES],
                "weighted": p["weighted"], "pairs": p["pairs"]}))
            say("Please take off the headset and rate the workload of the set you just finished.")
        elif state == "ended":
            out.actions.append(Publish("task_goal", _goal_payload(None, None, ctx)))
            say("The session has ended. Thank you for taking part!")

    def timer_seconds(self, ctx: dict[str, Any], now_ns: int) -> float | None:
        t = ctx["timer"]
        if t is None:
            return None
        left = t["remaining_ns"] if t["deadline_ns"] is None else max(0, t["deadline_ns"] - now_ns)
        return left / 1e9

    def _start_timer(self, ctx: dict[str, Any], name: str, seconds: float, now_ns: int) -> None:
        ns = int(round(seconds * 1e9))
        if ctx["paused"]:
            ctx["timer"] = {"name": name, "deadline_ns": None, "remaining_ns": ns}
        else:
            ctx["timer"] = {"name": name, "deadline_ns": now_ns + ns, "remaining_ns": ns}

    def _start_trial(self, ctx: dict[str, Any], now_ns: int, out: _Out) -> None:
        s = self.plan.sets[ctx["set_index"]]
        task = s.tasks[ctx["task_index"]]
        key = f"{s.set_index}:{task.task_index}"
        attempt = ctx["attempts"].get(key, 0) + 1
        ctx["attempts"][key] = attempt
        ctx["timer"] = None
        ctx["to_start"] = False
        goal = (task.goal.x, task.goal.y, task.goal.yaw)
        ctx["trial"] = {"set_index": s.set_index, "task_index": task.task_index, "task": task.task,
                        "attempt": attempt, "go_ns": now_ns, "goal": list(goal)}
        if task.task_index == 0:
            planned = (self.study.origin_x, self.study.origin_y)
        else:
            prev = s.tasks[task.task_index - 1].goal
            planned = (prev.x, prev.y)
        out.records.append(TrialStart(s.set_index, task.task_index, task.task, attempt, s.condition, now_ns, goal,
                                      planned, self._last_cmo))

    def _tlx_weighted(self, ctx: dict[str, Any]) -> bool:
        w = self.study.tlx_weighting
        return w == "every_set" or (w == "first_set" and ctx["tlx_weights"] is None)

    def _tlx_pairs(self, set_index: int) -> list[list[str]]:
        """The 15 pairs in a shuffled order with shuffled sides, reproducible from the plan seed."""
        rng = random.Random(f"tlx:{self.plan.participant_plan.seed}:{set_index}")
        pairs = [list(p) for p in tlx_scoring.PAIRS]
        rng.shuffle(pairs)
        for p in pairs:
            if rng.random() < 0.5:
                p.reverse()
        return pairs

    # -- guards: (ok, why not) ------------------------------------------------------------

    def _change_ack(self, ctx: dict[str, Any], e: Event) -> str | None:
        """How a gateway_ack bears on the application: "done", "refused", or None (not its ack).
        A refused clear_estop counts as done when the gateway is out of ESTOP anyway."""
        c = ctx["change"]
        if c is None or c["pending"] is None or e.args.get("purpose") != c["pending"]:
            return None
        if e.args.get("ok"):
            return "done"
        step = c["steps"][c["step"]]
        if step.get("only_after") and e.args.get("supervisor") not in (None, "ESTOP", "UNKNOWN"):
            return "done"
        return "refused"

    def _last_change_step(self, ctx: dict[str, Any]) -> bool:
        c = ctx["change"]
        return c["step"] + 1 >= len(c["steps"])

    def _g_change_done(self, ctx: dict[str, Any], e: Event) -> tuple[bool, str]:
        return (self._change_ack(ctx, e) == "done" and self._last_change_step(ctx), "not the awaited ack")

    def _g_change_step_done(self, ctx: dict[str, Any], e: Event) -> tuple[bool, str]:
        return (self._change_ack(ctx, e) == "done" and not self._last_change_step(ctx), "not the awaited ack")

    def _g_change_refused(self, ctx: dict[str, Any], e: Event) -> tuple[bool, str]:
        return (self._change_ack(ctx, e) == "refused", "not the awaited ack")

    def _g_retry_due(self, ctx: dict[str, Any], e: Event) -> tuple[bool, str]:
        c = ctx["change"]
        return (e.args.get("timer") == "retry" and c is not None and c["retry_ns"] is not None, "no retry due")

    def _g_settled(self, ctx: dict[str, Any], e: Event) -> tuple[bool, str]:
        c = ctx["change"]
        return (e.args.get("timer") == "settle" and c is not None and c["wait_ns"] is not None,
                "not the settling wait")

    def _g_check_due(self, ctx: dict[str, Any], e: Event) -> tuple[bool, str]:
        c = ctx["change"]
        return (e.args.get("timer") == "check" and c is not None and c["pending"] is None
                and bool(c["steps"][c["step"]].get("only_after")), "no clearing step waits")

    def _g_condition_in_force(self, ctx: dict[str, Any], e: Event) -> tuple[bool, str]:
        if ctx["state"] in CONDITION_STATES:
            return True, ""
        return False, (f"no condition is in force in {ctx['state']!r} (the next set's condition is applied "
                       "after the TLX; the familiarization's after the pre-study survey)")

    def _g_familiarization_over(self, ctx: dict[str, Any], e: Event) -> tuple[bool, str]:
        return (e.args.get("timer") == "familiarization", "not the familiarization timer")

    def _g_pause_over(self, ctx: dict[str, Any], e: Event) -> tuple[bool, str]:
        return (e.args.get("timer") == "pause", "not the pause timer")

    def _g_pause_over_at_start(self, ctx: dict[str, Any], e: Event) -> tuple[bool, str]:
        if e.args.get("timer") != "pause":
            return False, "not the pause timer"
        return (not self._starts_at_start(ctx) or self._at_start(ctx), "the CMO is not at the task's start")

    def _starts_at_start(self, ctx: Mapping[str, Any]) -> bool:
        """A set's first task and every new attempt wait for the CMO at the start; the others begin
        where the last task was completed, which is there (inside the tolerance)."""
        key = f"{self.plan.sets[ctx['set_index']].set_index}:{ctx['task_index']}"
        return ctx["task_index"] == 0 or ctx["attempts"].get(key, 0) > 0

    def _g_bringing_to_start(self, ctx: dict[str, Any], e: Event) -> tuple[bool, str]:
        if ctx["to_start"]:
            return True, ""
        return False, "the session is not waiting for the CMO at the start (the go comes after the countdown)"

    def _task_start(self, ctx: Mapping[str, Any]) -> tuple[float, float, float]:
        """The planned start (x, y, yaw) of the current task: the workspace centre, then the previous goal."""
        s = self.plan.sets[ctx["set_index"]]
        if ctx["task_index"] == 0:
            return self.study.origin_x, self.study.origin_y, math.radians(self.study.origin_yaw_deg)
        prev = s.tasks[ctx["task_index"] - 1].goal
        return prev.x, prev.y, prev.yaw

    def _distance_from_start(self, ctx: Mapping[str, Any]) -> float | None:
        if self._last_cmo is None:
            return None
        sx, sy, _ = self._task_start(ctx)
        return math.hypot(self._last_cmo[0] - sx, self._last_cmo[1] - sy)

    def _at_start(self, ctx: Mapping[str, Any]) -> bool:
        """The latest CMO within the completion tolerance (position and yaw) of the task's start."""
        if self._last_cmo is None:
            return False
        sx, sy, syaw = self._task_start(ctx)
        x, y, yaw = self._last_cmo
        rule = self.study.completion
        return within_tolerance(GoalPose(sx, sy, syaw), x, y, yaw, rule.position_tolerance_m,
                                math.radians(rule.yaw_tolerance_deg))

    def _g_participant_ready(self, ctx: dict[str, Any], e: Event) -> tuple[bool, str]:
        c = ctx["change"]
        if c is not None and c["recovery"]:
            return False, f"wait: {_describe_change(c)}" + (f" ({c['refusal']})" if c["refusal"] else "")
        if not ctx["gateway_ready"]:
            return False, "the robot is not ready (gateway not armed or not answering); arm it first"
        if not ctx["headset_connected"]:
            return False, "the headset is not connected"
        return True, ""

    def _g_more_tasks(self, ctx: dict[str, Any], e: Event) -> tuple[bool, str]:
        self._check_completion(ctx, e)
        return (ctx["task_index"] + 1 < len(self.plan.sets[ctx["set_index"]].tasks), "")

    def _g_last_task(self, ctx: dict[str, Any], e: Event) -> tuple[bool, str]:
        self._check_completion(ctx, e)
        return (ctx["task_index"] + 1 == len(self.plan.sets[ctx["set_index"]].tasks), "")

    def _g_more_sets(self, ctx: dict[str, Any], e: Event) -> tuple[bool, str]:
        return (ctx["set_index"] + 1 < self.plan.n_sets, "")

    def _g_last_set(self, ctx: dict[str, Any], e: Event) -> tuple[bool, str]:
        return (ctx["set_index"] + 1 == self.plan.n_sets, "")

    def _check_completion(self, ctx: dict[str, Any], e: Event) -> None:
        t = ctx["trial"]
        if t is None or ctx["paused"]:
            raise Refused("no task is running")
        got = (e.args.get("set_index"), e.args.get("task_index"), e.args.get("attempt"))
        if got != (t["set_index"], t["task_index"], t["attempt"]):
            raise Refused(f"completion of attempt {got} does not match the running attempt "
                          f"{(t['set_index'], t['task_index'], t['attempt'])}")
        entered = e.args.get("entered_ns")
        if not isinstance(entered, int) or entered <= t["go_ns"]:
            raise Refused("a completion must be after go")

    # -- actions --------------------------------------------------------------------------

    def _a_record_consent(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        ctx["consent_given"] = True
        out.records.append(ConsentRecord(self.study.consent_form_version, now_ns))

    def _a_record_survey(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        qid = "pre" if ctx["state"] == "pre_survey" else "post"
        if e.args.get("questionnaire", qid) != qid:
            raise Refused(f"the session waits for the {qid!r} questionnaire, not {e.args.get('questionnaire')!r}")
        q = self.study.questionnaire(qid)
        answers = e.args.get("answers")
        if not isinstance(answers, Mapping):
            raise Refused("answers must map item ids to scale points")
        unknown = sorted(set(answers) - {i.id for i in q.items})
        if unknown:
            raise Refused(f"unknown item(s) {unknown} in the {qid!r} questionnaire")
        missing = [i.id for i in q.items if i.id not in answers]
        if missing:
            raise Refused(f"missing answer(s) for {missing}")
        rows = []
        for item in q.items:
            v = answers[item.id]
            lo, hi = item.range
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise Refused(f"item {item.id!r}: {v!r} is not a point of {item.scale} ({lo}..{hi})")
            rows.append((item.id, item.scale, v, item.anchor_low, item.anchor_high))
        out.records.append(SurveyRecord(qid, tuple(rows), str(e.args.get("source", "headset")), now_ns))

    def _a_record_tlx(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        set_index = ctx["set_index"]
        if e.args.get("set_index", set_index) != set_index:
            raise Refused(f"the session waits for the TLX of set {set_index}, not set {e.args.get('set_index')}")
        try:
            ratings = tlx_scoring.validate_ratings(dict(e.args.get("ratings") or {}))
        except tlx_scoring.TlxError as exc:
            raise Refused(str(exc)) from None
        weighted = self._tlx_weighted(ctx)
        choices = list(e.args.get("pairwise_choices") or [])
        pairs = self._tlx_pairs(set_index) if weighted else []
        weights = ctx["tlx_weights"]
        if weighted:
            if len(choices) != len(pairs):
                raise Refused(f"{len(choices)} pairwise choice(s) given; this TLX asks all {len(pairs)} pairs")
            try:
                weights = tlx_scoring.weights_from_choices((a, b, pick) for (a, b), pick in zip(pairs, choices))
            except tlx_scoring.TlxError as exc:
                raise Refused(str(exc)) from None
            if self.study.tlx_weighting == "first_set":
                ctx["tlx_weights"] = weights
        elif choices:
            raise Refused("this TLX asks no pairwise comparisons")
        score = tlx_scoring.score(ratings, weights)
        out.records.append(TlxRecord(set_index, ratings, pairs, choices, None if weights is None else dict(weights),
                                     score.raw, score.weighted, score.version,
                                     str(e.args.get("source", "headset")), now_ns))

    def _a_retry_later(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        c = ctx["change"]
        c["refusal"] = str(e.args.get("reason", ""))
        c["retry_ns"] = now_ns + int(self.study.retry_s * 1e9)
        out.records.append(EventRecord("condition_refused", ctx["state"],
                                       {"purpose": c["pending"], "reason": c["refusal"]}))
        if c.get("arming_kept"):
            # The gateway would not arm with what it kept (no condition, no p_{b->e,0}): apply it all.
            c["arming_kept"] = False
            c["step"] = next(i for i, st in enumerate(c["steps"]) if st.get("study"))
            self._a_send_change_step(ctx, e, now_ns, out)

    def _condition_lost(self, g: GatewaySeen) -> str:
        """Why the gateway, once seen holding the condition in force, no longer holds it ("" if it
        does, or was never seen with it for this target): only a new gateway process forgets it."""
        if self._ctx["state"] not in CONDITION_STATES:
            self._held_target = None
            return ""
        target, name, _ = self._change_target(self._ctx)
        if g.condition == name:
            self._held_target = target
            return ""
        if self._held_target != target:
            return ""
        self._held_target = None
        return f"the gateway reports condition {g.condition!r}, not {name!r}"

    def _change_target(self, ctx: dict[str, Any]) -> tuple[str, str, str]:
        """(target, condition name, why) of the condition in force or being applied in this state."""
        if ctx["state"] in ("familiarization_setup", "familiarization"):
            return "familiarization", self.study.familiarization_condition, "familiarization"
        s = self.plan.sets[ctx["set_index"]]
        return f"set:{s.set_index}", s.condition, f"set {s.set_index + 1}"

    def _begin_change(self, ctx: dict[str, Any], now_ns: int, out: _Out, *, cause: str = "") -> None:
        """Start applying the state's condition: clear a deadman stop, the study's steps, and for a
        recovery (`cause` given) arm at the end. An application already running is replaced.

        After a server restart in a state past the application (the familiarization, a set's
        tasks), a gateway that still reports the condition kept it, and p_{b->e,0} with it: the
        server then clears the stop and arms, and applies the whole condition only if the gateway
        refuses to arm. Zeroing again mid-set would take the rest pose wherever the participant
        holds the CMO (the paper zeroes with the support under it, before the set)."""
        target, name, why = self._change_target(ctx)
        steps: list[dict[str, Any]] = [{"command": "clear_estop", "only_after": DEADMAN_STOP}]
        for st in self.study.condition_change:
            steps.append({"command": st.command, "study": True} if st.command is not None
                         else {"wait_s": self.study.change_wait_s(st), "study": True})
        if cause:
            steps.append({"command": "arm", "final": True})
        ctx["changes"] += 1
        ctx["change"] = {"serial": ctx["changes"], "target": target, "condition": name, "why": why,
                         "recovery": bool(cause), "cause": cause, "steps": steps, "step": 0, "pending": None,
                         "retry_ns": None, "wait_ns": None, "refusal": "",
                         "arm_if_kept": cause == "a server restart"
                         and ctx["state"] not in ("familiarization_setup", "applying_condition"),
                         "arming_kept": False}
        self._a_send_change_step(ctx, None, now_ns, out)

    def _clear_outcome(self, c: Mapping[str, Any]) -> tuple[str, str]:
        """A clearing step, judged on the gateway's latest state: ("skip", ""), ("send", "") or
        ("wait", why). Only a stop latched by the deadman alone is cleared by the server."""
        g = self._gateway
        if g is None:
            if c["recovery"]:
                return "wait", "waiting for the gateway's state"
            return "skip", ""  # a refusal of the next step will say if the robot is stopped
        if g.supervisor != "ESTOP":
            return "skip", ""
        reasons = [r for r in g.stop_reasons if r]
        if reasons and all(r.split(":", 1)[0].strip() in SERVER_STOPS for r in reasons):
            return "send", ""
        return "wait", (f"the robot is stopped ({'; '.join(reasons) or 'ESTOP'}): make it safe, then type "
                        "`gateway clear_estop`")

    def _a_send_change_step(self, ctx: dict[str, Any], e: Event | None, now_ns: int, out: _Out) -> None:
        """Do the current step of the application: send its command, start its wait, or (a clearing
        step) skip it or wait for the operator, as the gateway's state says."""
        c = ctx["change"]
        while True:
            step = c["steps"][c["step"]]
            c["pending"] = None
            c["retry_ns"] = c["wait_ns"] = None
            if step.get("study") and c.get("arm_if_kept"):
                c["arm_if_kept"] = False
                if self._gateway is not None and self._gateway.condition == c["condition"]:
                    c["arming_kept"] = True  # the gateway kept the condition: arm it as it is
                    c["step"] = len(c["steps"]) - 1
                    continue
            if "wait_s" in step:
                c["wait_ns"] = now_ns + int(round(step["wait_s"] * 1e9))
                return
            if step.get("only_after"):
                outcome, why = self._clear_outcome(c)
                if outcome == "skip" and c["step"] + 1 < len(c["steps"]):
                    c["step"] += 1
                    c["refusal"] = ""
                    continue
                if outcome == "wait":
                    c["refusal"] = why
                    return
            elif self._clear_outcome(c)[0] == "send" and self._gateway is not None \
                    and self._gateway.tick > c.get("cleared_at_tick", -1):
                # The deadman latched while the condition was being applied (the server was slow),
                # as a state newer than our last clear shows: clear it again first (the gateway
                # refuses most steps in ESTOP).
                c["steps"].insert(c["step"], {"command": "clear_estop", "only_after": DEADMAN_STOP})
                continue
            c["pending"] = f"{step['command']}:{c['target']}:{c['serial']}.{c['step']}"
            c["retry_ns"] = now_ns + int(self.study.retry_s * 1e9)  # also the ack timeout
            payload = self.study.condition(c["condition"]).to_payload() if step["command"] == "set_condition" else None
            reason = c["why"] + (f" (after {c['cause']})" if c["recovery"] else "")
            out.actions.append(GatewayCommand(step["command"], payload, reason, c["pending"]))
            return

    def _a_next_change_step(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        c = ctx["change"]
        if c["steps"][c["step"]].get("only_after") and self._gateway is not None:
            c["cleared_at_tick"] = self._gateway.tick  # states up to this one may still show the stop
        c["step"] += 1
        c["refusal"] = ""
        self._a_send_change_step(ctx, e, now_ns, out)

    def _a_change_finished(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        c = ctx["change"]
        ctx["change"] = None
        if c["recovery"]:
            out.records.append(EventRecord("condition_reapplied", ctx["state"], {
                "condition": c["condition"], "target": c["target"], "cause": c["cause"]}))

    def _a_reapply(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        causes = {"restarted": "a server restart", "gateway_reset": "a gateway restart",
                  "reapply_condition": "the operator's reapply"}
        self._begin_change(ctx, now_ns, out, cause=causes[e.name])

    def _a_first_set(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        ctx["set_index"] = 0

    def _a_next_set(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        ctx["set_index"] += 1

    def _a_first_task(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        ctx["task_index"] = 0

    def _a_next_task(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        ctx["task_index"] += 1

    def _a_complete_trial(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        t = ctx["trial"]
        confirmed = e.args.get("confirmed_ns")
        path = e.args.get("path_length_m")
        out.records.append(TrialEnd(t["set_index"], t["task_index"], t["attempt"], "completed", now_ns,
                                    completed_ns=int(e.args["entered_ns"]),
                                    confirmed_ns=int(confirmed) if isinstance(confirmed, int) else None,
                                    path_length_m=float(path) if isinstance(path, (int, float)) else None))
        ctx["trial"] = None
        ctx["completed_trials"] += 1

    def _a_abort_trial(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        t = ctx["trial"]
        reasons = {"abort_task": "operator_abort", "pause": "paused", "headset_dropped": "headset_dropped",
                   "gateway_stopped": "robot_stopped", "restarted": "server_restart", "end_early": "session_ended_early",
                   "gateway_reset": "gateway_restart", "reapply_condition": "condition_reapplied"}
        reason = reasons[e.name]
        if e.name == "abort_task" and e.args.get("reason"):
            reason = f"operator_abort: {e.args['reason']}"
        out.records.append(TrialEnd(t["set_index"], t["task_index"], t["attempt"], "aborted", now_ns, reason=reason))
        ctx["trial"] = None
        if e.name == "abort_task":  # (a pause or the end takes the goal away themselves)
            # The attempt is over: no goal is shown (nor followed) until the next attempt's "go".
            out.actions.append(Publish("task_goal", _goal_payload(None, None, ctx)))

    def _a_restart_countdown(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        ctx["to_start"] = False
        self._start_timer(ctx, "pause", self.study.pause_s, now_ns)

    def _a_bring_to_start(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        ctx["timer"] = None
        ctx["to_start"] = True
        away = self._distance_from_start(ctx)
        sx, sy, syaw = self._task_start(ctx)
        out.records.append(EventRecord("waiting_for_start", ctx["state"], {
            "start": [sx, sy, syaw], "cmo": None if self._last_cmo is None else list(self._last_cmo),
            "distance_m": None if away is None else round(away, 4)}))
        self._show_start(ctx, now_ns, out)

    def _a_start_reached(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        away = self._distance_from_start(ctx)
        out.records.append(EventRecord("start_reached" if e.name == "cmo_at_start" else "start_overridden", ctx["state"],
                                       {"distance_m": None if away is None else round(away, 4)}))

    def _show_start(self, ctx: dict[str, Any], now_ns: int, out: _Out) -> None:
        """The headset shows where to bring the CMO: the start, as a goal with no task."""
        sx, sy, syaw = self._task_start(ctx)
        payload = _goal_payload(pose_in_frame(sx, sy, self.study.goal_z_m, yaw=syaw, t_ns=now_ns), None, ctx)
        out.actions.append(Publish("task_goal", payload))
        out.actions.append(Publish("ui_prompt", _prompt("instruction", "Please bring the object to the start.")))

    def _a_pause(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        if ctx["paused"]:
            if e.name == "pause":
                raise Refused("the session is already paused")
            if e.name not in ("restarted", "gateway_reset"):
                return
        reasons = {"pause": "paused by the operator", "headset_dropped": "the headset dropped",
                   "gateway_stopped": "the robot stopped", "restarted": "the server restarted; check the "
                   "headset and the robot, then resume", "gateway_reset": "the gateway restarted; check the "
                   "robot, then resume", "reapply_condition": "the condition is being applied again"}
        ctx["paused"] = True
        ctx["pause_reason"] = reasons[e.name] + (f": {e.args['reason']}" if e.args.get("reason") else "")
        t = ctx["timer"]
        if t is not None and t["deadline_ns"] is not None:
            t["remaining_ns"] = max(0, t["deadline_ns"] - now_ns)
            t["deadline_ns"] = None
        out.records.append(EventRecord("paused", ctx["state"], {"reason": ctx["pause_reason"]}))
        # No goal while paused: the participant waits (and holds still while a condition is re-applied).
        out.actions.append(Publish("task_goal", _goal_payload(None, None, ctx)))
        out.actions.append(Publish("ui_prompt", _prompt("instruction", "Paused. Please wait.")))

    def _a_resume(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        if not ctx["paused"]:
            raise Refused("the session is not paused")
        c = ctx["change"]
        if c is not None and c["recovery"] and ctx["state"] not in ("familiarization_setup", "applying_condition"):
            raise Refused(f"wait: {_describe_change(c)}" + (f" ({c['refusal']})" if c["refusal"] else ""))
        ctx["paused"] = False
        ctx["pause_reason"] = ""
        t = ctx["timer"]
        if t is not None and t["deadline_ns"] is None:
            t["deadline_ns"] = now_ns + t["remaining_ns"]
        out.records.append(EventRecord("resumed", ctx["state"], {}))
        self._announce(ctx, now_ns, out)

    def _a_note(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        text = e.args.get("text")
        if not isinstance(text, str) or not text.strip():
            raise Refused("a note needs some text")
        if len(text) > 1000:
            raise Refused("a note is at most 1000 characters")

    def _a_operator_gateway_command(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        cmd = e.args.get("command")
        if cmd not in GATEWAY_OPERATOR_COMMANDS:
            raise Refused(f"unknown gateway command {cmd!r} (one of: {', '.join(GATEWAY_OPERATOR_COMMANDS)})")
        out.actions.append(GatewayCommand(cmd, None, "operator", f"operator:{cmd}"))

    def _a_record_ack(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        if str(e.args.get("purpose", "")).startswith("operator:"):
            ctx["operator_answers"] += 1
            ctx["operator_answer"] = {"command": str(e.args.get("command", "")), "ok": bool(e.args.get("ok")),
                                      "reason": str(e.args.get("reason", "")),
                                      "supervisor": str(e.args.get("supervisor", ""))}
        out.records.append(EventRecord("gateway_ack", ctx["state"], _jsonable(e.args)))

    def _a_announce(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        self._announce(ctx, now_ns, out)

    def _a_end_early(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        ctx["ended_status"] = "ended_early"
        out.records.append(SessionEnd("ended_early"))

    def _a_end_completed(self, ctx: dict[str, Any], e: Event, now_ns: int, out: _Out) -> None:
        ctx["ended_status"] = "completed"
        out.records.append(SessionEnd("completed"))


def _describe_change(c: Mapping[str, Any] | None) -> str:
    """One line for the operator: what is being applied, why, and the step."""
    if c is None:
        return ""
    step = c["steps"][c["step"]]
    what = step.get("command") or f"wait {step['wait_s']:g} s"
    if step.get("only_after") == DEADMAN_STOP:
        what = "clear the stop the server's absence latched"
    head = f"applying {c['condition']} ({c['why']})"
    if c["recovery"]:
        head = f"re-applying {c['condition']} ({c['why']}) after {c['cause']}"
    return f"{head}: step {c['step'] + 1}/{len(c['steps'])} {what}"


def _upgraded(snapshot: Mapping[str, Any]) -> dict[str, Any]:
    """A snapshot written by an earlier version, with today's keys: a condition being applied
    then is applied again from its first step (the `restarted` event does that)."""
    ctx = copy.deepcopy(dict(snapshot))
    for key in ("retry_deadline_ns", "change_step", "pending", "refusal"):
        ctx.pop(key, None)
    for key, value in _new_context().items():
        ctx.setdefault(key, value)
    return ctx


def _visible(ctx: Mapping[str, Any]) -> tuple[Any, ...]:
    return (ctx["state"], ctx["paused"], ctx["set_index"], ctx["task_index"])


def _prompt(kind: str, text: str, *, timer_s: float | None = None, countdown_s: float | None = None) -> dict[str, Any]:
    return {"kind": kind, "text": text, "timer_s": timer_s, "countdown_s": countdown_s}


def _goal_payload(goal: dict[str, Any] | None, trial: Mapping[str, Any] | None, ctx: Mapping[str, Any]) -> dict[str, Any]:
    return {"goal": goal, "task": None if trial is None else trial["task"],
            "set_index": ctx["set_index"] if trial is None else trial["set_index"],
            "task_index": None if trial is None else trial["task_index"],
            "attempt": 0 if trial is None else trial["attempt"]}


def _jsonable(value: Any) -> Any:
    """Event args as plain JSON (tuples to lists, mappings to dicts, non-finite floats to None)."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    return str(value)


if __name__ == "__main__":
    print(state_diagram(), end="")
