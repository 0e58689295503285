"""The session engine alone: the transition table, guards, pauses, aborts, answers, restarts.

No sockets and no clock: events and the time go in, records and actions come out.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from experiment_server.completion import CompletionDetector, GoalPose, within_tolerance
from experiment_server.plan import make_plan
from experiment_server.session import (
    CONDITION_STATES,
    STATES,
    TABLE,
    Engine,
    Event,
    EventRecord,
    GatewayCommand,
    GatewaySeen,
    OperatorRecord,
    Publish,
    SessionEnd,
    Step,
    SurveyRecord,
    TlxRecord,
    TrialEnd,
    TrialStart,
    state_diagram,
)
from experiment_server.study import load_study
from experiment_server.tlx import PAIRS
from protocols.codec import check_payload

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "paper.yaml"
S = 1_000_000_000


@pytest.fixture(scope="module")
def study():
    return load_study(PAPER).scaled(0.01)


class Driver:
    """Feeds an engine and keeps every step; checks every published payload against its schema."""

    def __init__(self, study, participant="P-TEST01", index=0) -> None:
        self.study = study
        self.plan = make_plan(study, participant, index)
        self.engine = Engine(study, self.plan, session_id="S-1", participant_id=participant)
        self.now = 10 * S
        self.steps: list[Step] = [self.engine.start(self.now)]
        self.gateway: GatewaySeen | None = None  # what tick() is told of the gateway's state
        self.gateway_tick = 1000
        # what tick() is told of the CMO (x, y, yaw); None: at the current task's planned start
        self.cmo: tuple[float, float, float] | None = None

    def _check(self, step: Step) -> Step:
        for a in step.actions:
            if isinstance(a, Publish):
                check_payload(a.type, a.payload)
            elif isinstance(a, GatewayCommand) and a.condition is not None:
                check_payload("gateway_command", {"command_id": 1, "command": a.command, "condition": a.condition,
                                                  "reason": a.reason})
        self.steps.append(step)
        return step

    def do(self, name: str, **args: Any) -> Step:
        self.now += 1_000_000
        return self._check(self.engine.handle(Event(name, args), self.now))

    def wait(self, seconds: float) -> list[Step]:
        self.now += int(seconds * S)
        if self.gateway is not None:
            self.gateway_tick += 1
            self.gateway = GatewaySeen(self.gateway_tick, self.gateway.supervisor, self.gateway.stop_reasons,
                                       self.gateway.condition)
        cmo = self.cmo if self.cmo is not None else (self.engine.task_start or (0.0, 0.0, 0.0))
        return [self._check(s) for s in self.engine.tick(self.now, cmo, self.gateway)]

    def ack_condition(self, ok: bool = True, reason: str = "", supervisor: str = "RUNNING") -> Step:
        """Ack the gateway command the engine waits for."""
        return self.do("gateway_ack", purpose=self.engine.awaited_purpose, ok=ok, reason=reason,
                       supervisor=supervisor)

    def sent(self, step: Step) -> list[str]:
        return [a.command for a in step.actions if isinstance(a, GatewayCommand)]

    def apply_condition(self) -> list[GatewayCommand]:
        """Ack every step of the study's condition_change (and let its waits pass); the commands sent."""
        state = self.engine.state
        assert state in ("familiarization_setup", "applying_condition")
        sent = []
        while self.engine.state == state:
            if self.engine.awaited_purpose is not None:
                step = self.ack_condition()
            else:
                steps = self.wait(self.study.pause_s)  # longer than the scaled settling wait
                assert steps, "the settling wait did not end"
                step = steps[-1]
            assert step.accepted
            sent += [a for a in step.actions if isinstance(a, GatewayCommand)]
        return sent

    def answers(self, qid: str, value: int = 4) -> dict[str, int]:
        return {i.id: min(value, i.range[1]) for i in self.study.questionnaire(qid).items}

    def ready(self) -> None:
        self.do("headset_connected")
        self.do("gateway_ready")

    def to_support_removal(self) -> None:
        assert self.do("consent").accepted
        assert self.do("survey_answered", questionnaire="pre", answers=self.answers("pre")).accepted
        self.apply_condition()
        assert self.do("end_familiarization").accepted
        self.apply_condition()
        self.ready()
        assert self.engine.state == "support_removal"

    def go(self) -> dict[str, Any]:
        """Let the pause run out; the running attempt."""
        self.wait(self.study.pause_s + 0.001)
        assert self.engine.state == "task_go"
        trial = self.engine.trial
        assert trial is not None
        return trial

    def complete(self) -> Step:
        t = self.engine.trial
        assert t is not None
        return self.do("task_completed", set_index=t["set_index"], task_index=t["task_index"], attempt=t["attempt"],
                       entered_ns=self.now + 1, confirmed_ns=self.now + 2, path_length_m=1.0)

    def tlx(self, **over: Any) -> Step:
        p = self.engine.current_prompt()
        assert p is not None and p["kind"] == "tlx"
        ratings = {"mental": 10, "physical": 20, "temporal": 30, "performance": 40, "effort": 50, "frustration": 60}
        args = {"set_index": p["set_index"], "ratings": ratings, "pairwise_choices": [pair[0] for pair in p["pairs"]]}
        args.update(over)
        return self.do("tlx_answered", **args)

    def records(self, kind: type) -> list[Any]:
        return [r for s in self.steps for r in s.records if isinstance(r, kind)]


def run_set(d: Driver) -> None:
    assert d.do("confirm_support_removed").accepted
    for _ in range(8):
        d.go()
        assert d.complete().accepted
    assert d.engine.state == "support_return"
    assert d.do("confirm_support_returned").accepted
    assert d.tlx().accepted


def test_a_whole_session_follows_the_procedure(study):
    d = Driver(study)
    d.to_support_removal()
    for k in range(16):
        run_set(d)
        if k < 15:
            assert d.engine.state == "applying_condition"
            d.apply_condition()
    assert d.engine.state == "post_survey"
    assert d.do("survey_answered", questionnaire="post", answers=d.answers("post", 3)).accepted
    assert d.engine.state == "ended"
    ends = d.records(TrialEnd)
    assert len(ends) == 128 and all(e.status == "completed" for e in ends)
    assert len({(e.set_index, e.task_index) for e in ends}) == 128
    starts = d.records(TrialStart)
    # tasks run in the planned order, under the planned condition
    assert [(s.set_index, s.task) for s in starts] == [(ps.set_index, t.task) for ps in d.plan.sets for t in ps.tasks]
    assert [s.condition for s in starts[::8]] == [ps.condition for ps in d.plan.sets]
    assert len(d.records(TlxRecord)) == 16
    assert [r.questionnaire for r in d.records(SurveyRecord)] == ["pre", "post"]
    assert d.records(SessionEnd) == [SessionEnd("completed")]
    # the states visited are exactly the table's states
    assert {s.state for s in d.steps} == set(STATES)


def test_states_follow_the_paper_order(study):
    d = Driver(study)
    seen = [d.engine.state]
    d.to_support_removal()
    d.do("confirm_support_removed")
    d.go()
    d.complete()
    order = [r.detail["to"] for s in d.steps for r in s.records if getattr(r, "event", "") == "state_changed"]
    seen += order
    assert seen[:9] == ["consent", "pre_survey", "familiarization_setup", "familiarization", "applying_condition",
                        "support_removal", "task_pause", "task_go", "task_pause"]


def test_illegal_transitions_are_refused_with_a_reason_and_change_nothing(study):
    d = Driver(study)
    before = d.engine.snapshot()
    for name in ("confirm_support_removed", "abort_task", "end_familiarization", "confirm_support_returned"):
        step = d.do(name)
        assert not step.accepted and "not possible in state 'consent'" in step.reason
        assert step.actions == ()
        # the refused operator action is journaled, nothing else
        assert step.records == (OperatorRecord(name, {}, False, step.reason),)
    assert d.do("tlx_answered", set_index=0, ratings={}).accepted is False
    assert d.engine.snapshot() == before


def test_support_removal_needs_the_robot_and_the_headset(study):
    d = Driver(study)
    assert d.do("consent").accepted
    d.do("survey_answered", questionnaire="pre", answers=d.answers("pre"))
    d.apply_condition()
    d.do("end_familiarization")
    d.apply_condition()
    step = d.do("confirm_support_removed")
    assert not step.accepted and "robot is not ready" in step.reason
    d.do("gateway_ready")
    step = d.do("confirm_support_removed")
    assert not step.accepted and "headset is not connected" in step.reason
    d.do("headset_connected")
    assert d.do("confirm_support_removed").accepted


def test_a_refused_condition_is_sent_again_after_the_retry_time(study):
    d = Driver(study)
    d.do("consent")
    d.do("survey_answered", questionnaire="pre", answers=d.answers("pre"))
    d.apply_condition()
    step = d.do("end_familiarization")
    sent = [a for a in step.actions if isinstance(a, GatewayCommand)]
    assert [a.command for a in sent] == ["set_condition"]
    assert sent[0].condition == d.study.condition(d.plan.sets[0].condition).to_payload()
    assert d.ack_condition(ok=False, reason="refused: base is moving (0.3 m/s)").accepted
    assert d.engine.state == "applying_condition"
    assert "base is moving" in d.engine.change_refusal  # the console shows why it waits, verbatim
    assert d.wait(study.retry_s / 2) == []
    steps = d.wait(study.retry_s)
    again = [a for s in steps for a in s.actions if isinstance(a, GatewayCommand)]
    assert [a.command for a in again] == ["set_condition"]
    # a stale ack for something else does not move the session
    assert d.do("gateway_ack", purpose="operator:arm", ok=True).accepted
    assert d.engine.state == "applying_condition"
    d.apply_condition()
    assert d.engine.state == "support_removal" and d.engine.change is None and d.engine.change_refusal == ""


def test_a_condition_is_applied_step_by_step_as_the_study_says(study):
    assert [st.command for st in study.condition_change] == ["set_condition", "mrac_settle", None, "mrac_freeze",
                                                              "zero"]
    d = Driver(study)
    d.do("consent")
    first = d.do("survey_answered", questionnaire="pre", answers=d.answers("pre"))
    sent = [a for a in first.actions if isinstance(a, GatewayCommand)]
    sent += d.apply_condition()
    assert [a.command for a in sent] == ["set_condition", "mrac_settle", "mrac_freeze", "zero"]
    assert sent[0].condition == study.condition(study.familiarization_condition).to_payload()
    assert all(a.condition is None for a in sent[1:])
    assert d.engine.state == "familiarization"
    # a stale ack of an earlier step, and the settling wait going on while the session is paused
    d.do("end_familiarization")

    def current() -> str:
        c = d.engine.change
        return c["steps"][c["step"]].get("command") or "wait"

    assert current() == "set_condition"
    set_ack = d.engine.awaited_purpose
    d.ack_condition()
    assert d.do("gateway_ack", purpose=set_ack, ok=True).accepted  # repeated: recorded, ignored
    assert current() == "mrac_settle"
    d.ack_condition()
    assert current() == "wait" and d.engine.awaited_purpose is None  # waiting for the arm to settle
    d.do("pause")
    d.wait(10 * study.pause_s)
    assert current() == "mrac_freeze"  # a pause freezes the procedure, not the robot's set-up
    d.ack_condition()
    d.ack_condition()
    assert d.engine.state == "support_removal" and d.engine.paused
    assert d.do("resume").accepted


def test_abort_keeps_the_attempt_and_runs_the_task_again(study):
    d = Driver(study)
    d.to_support_removal()
    d.do("confirm_support_removed")
    first = d.go()
    assert d.do("abort_task", reason="participant let go").accepted
    assert d.engine.state == "task_pause"
    second = d.go()
    assert (second["set_index"], second["task_index"]) == (first["set_index"], first["task_index"])
    assert second["attempt"] == first["attempt"] + 1 == 2
    d.complete()
    ends = d.records(TrialEnd)
    assert [(e.attempt, e.status, e.reason) for e in ends] == [
        (1, "aborted", "operator_abort: participant let go"), (2, "completed", "")]


def test_pause_freezes_the_countdown_and_redoes_a_running_task(study):
    d = Driver(study)
    d.to_support_removal()
    d.do("confirm_support_removed")
    d.wait(study.pause_s / 2)
    assert d.do("pause").accepted
    assert d.engine.paused
    left = d.engine.timer_remaining_ns(d.now)
    d.wait(10 * study.pause_s)
    assert d.engine.state == "task_pause" and d.engine.timer_remaining_ns(d.now) == left
    # while paused, the procedure cannot be moved on; notes and resume can
    step = d.do("abort_task")
    assert not step.accepted
    assert not d.do("pause").accepted
    assert d.do("note", text="participant adjusted grip").accepted
    assert d.do("resume").accepted
    trial = d.go()
    assert d.do("pause").accepted  # pausing a running task aborts it
    assert d.engine.state == "task_pause" and d.engine.trial is None
    assert d.do("resume").accepted
    again = d.go()
    assert again["attempt"] == trial["attempt"] + 1
    assert [e.reason for e in d.records(TrialEnd)] == ["paused"]


def test_resume_in_a_pause_waits_for_the_headset(study):
    d = Driver(study)
    d.to_support_removal()
    d.do("confirm_support_removed")
    d.go()
    assert d.do("headset_dropped").accepted
    assert d.engine.paused and d.engine.state == "task_pause"
    step = d.do("resume")
    assert not step.accepted and "headset" in step.reason
    d.do("headset_connected")
    assert d.do("resume").accepted
    assert [e.reason for e in d.records(TrialEnd)] == ["headset_dropped"]


def test_robot_stop_mid_task_pauses_and_aborts(study):
    d = Driver(study)
    d.to_support_removal()
    d.do("confirm_support_removed")
    d.go()
    assert d.do("gateway_stopped", reason="supervisor ESTOP (deadman)").accepted
    assert d.engine.paused and "robot stopped" in d.engine.snapshot()["pause_reason"]
    assert [e.reason for e in d.records(TrialEnd)] == ["robot_stopped"]


def test_a_completion_must_match_the_running_attempt(study):
    d = Driver(study)
    d.to_support_removal()
    d.do("confirm_support_removed")
    t = d.go()
    step = d.do("task_completed", set_index=t["set_index"], task_index=t["task_index"], attempt=t["attempt"] + 1,
                entered_ns=d.now)
    assert not step.accepted and "does not match" in step.reason
    step = d.do("task_completed", set_index=t["set_index"], task_index=t["task_index"], attempt=t["attempt"],
                entered_ns=t["go_ns"])
    assert not step.accepted and "after go" in step.reason


@pytest.mark.parametrize("answers, why", [
    ({"trustworthy": 8}, "not a point"),
    ({"trustworthy": 0}, "not a point"),
    ({"strength": 6}, "not a point of likert_5"),
    ({"nonsense": 3}, "unknown item"),
    ({"trustworthy": True}, "not a point"),
])
def test_survey_answers_out_of_range_are_refused(study, answers, why):
    d = Driver(study)
    d.do("consent")
    good = d.answers("pre")
    before = d.engine.snapshot()
    step = d.do("survey_answered", questionnaire="pre", answers={**good, **answers})
    assert not step.accepted and why in step.reason
    assert step.records == () and d.engine.snapshot() == before
    missing = dict(good)
    missing.pop("expert")
    step = d.do("survey_answered", questionnaire="pre", answers=missing)
    assert not step.accepted and "missing" in step.reason
    step = d.do("survey_answered", questionnaire="post", answers=d.answers("post"))
    assert not step.accepted and "'pre'" in step.reason


def _to_tlx(d: Driver) -> None:
    d.to_support_removal()
    d.do("confirm_support_removed")
    for _ in range(8):
        d.go()
        d.complete()
    d.do("confirm_support_returned")
    assert d.engine.state == "tlx"


def test_tlx_answers_are_validated(study):
    d = Driver(study)
    _to_tlx(d)
    before = d.engine.snapshot()
    bad = {"mental": 12, "physical": 20, "temporal": 30, "performance": 40, "effort": 50, "frustration": 60}
    step = d.tlx(ratings=bad)
    assert not step.accepted and "multiple of 5" in step.reason
    step = d.tlx(ratings={**bad, "mental": 105})
    assert not step.accepted and "outside" in step.reason
    step = d.tlx(pairwise_choices=["mental"] * 3)
    assert not step.accepted and "15 pairs" in step.reason
    step = d.tlx(pairwise_choices=["effort"] * 15)
    assert not step.accepted and "not one of the pair" in step.reason
    step = d.tlx(set_index=3)
    assert not step.accepted and "set 0" in step.reason
    assert d.engine.snapshot() == before
    assert d.tlx().accepted


def test_first_set_weights_score_every_later_set(study):
    assert study.tlx_weighting == "first_set"
    d = Driver(study)
    _to_tlx(d)
    p0 = d.engine.current_prompt()
    assert p0["weighted"] and len(p0["pairs"]) == 15
    # every pair once, in a shuffled order with shuffled sides
    assert sorted(tuple(sorted(p)) for p in p0["pairs"]) == sorted(tuple(sorted(p)) for p in PAIRS)
    d.tlx()
    d.apply_condition()
    run_set(d)
    r0, r1 = d.records(TlxRecord)
    assert r0.pairs_shown and not r1.pairs_shown and r1.choices == []
    assert r1.weights == r0.weights and r1.weighted_score is not None
    ratings = r1.ratings
    assert r1.weighted_score == pytest.approx(sum(ratings[s] * r0.weights[s] for s in ratings) / 15)
    assert r1.raw_score == pytest.approx(35.0)


DEADMAN = ("deadman: no heartbeat from the experiment server for 200 ms",)


def reapply(d: Driver) -> list[str]:
    """Let a recovery run to its end against a gateway that accepts everything; the commands sent."""
    sent: list[str] = []
    while d.engine.change is not None and d.engine.change["recovery"]:
        if d.engine.awaited_purpose is not None:
            command = d.engine.awaited_purpose.split(":")[0]
            step = d.ack_condition(supervisor="DISARMED" if command == "clear_estop" else "ARMED")
            if command == "clear_estop" and d.gateway is not None:  # its next state shows it cleared
                d.gateway = GatewaySeen(d.gateway.tick, "DISARMED", (), d.gateway.condition)
        else:
            steps = d.wait(d.study.pause_s)
            assert steps, "the recovery does not go on"
            step = steps[-1]
        assert step.accepted
        sent += d.sent(step)
    return sent


def test_restart_mid_task_makes_a_new_attempt_after_the_condition_is_applied_again(study):
    d = Driver(study)
    d.to_support_removal()
    d.do("confirm_support_removed")
    d.go()
    d.complete()
    running = d.go()
    snap = d.engine.snapshot()
    # a new process: the engine comes back from the snapshot alone
    e2 = Engine(study, d.plan, session_id="S-1", participant_id="P-TEST01", snapshot=snap)
    d.engine = e2
    step = d.do("restarted")
    assert step.accepted and e2.paused and e2.state == "task_pause"
    ends = [r for r in step.records if isinstance(r, TrialEnd)]
    assert [(e.attempt, e.status, e.reason) for e in ends] == [(running["attempt"], "aborted", "server_restart")]
    assert d.sent(step) == []  # the deadman stop is cleared only once the gateway's state says it is one
    assert "waiting for the gateway's state" in e2.change_refusal
    d.ready()
    refused = d.do("resume")
    assert not refused.accepted and "re-applying" in refused.reason and "after a server restart" in refused.reason
    # the gateway latched its deadman while the server was away, and kept the condition (and with it
    # p_{b->e,0}: the rest pose is not taken again mid-set): the server clears the stop and arms
    d.gateway = GatewaySeen(1, "ESTOP", DEADMAN, "B")
    assert reapply(d) == ["clear_estop", "arm"]
    assert [r.event for r in d.records(EventRecord)].count("condition_reapplied") == 1
    assert e2.paused and d.do("resume").accepted
    again = d.go()
    assert (again["task_index"], again["attempt"]) == (running["task_index"], running["attempt"] + 1)


@pytest.mark.parametrize("reasons", [("server_lost: the experiment server's link closed",),
                                     ("server_stalled: loop_stalled", "deadman: no server heartbeat for 0.3 s")])
def test_every_stop_the_server_caused_itself_is_cleared_by_it(study, reasons):
    d = Driver(study)
    d.to_support_removal()
    d.engine = Engine(study, d.plan, session_id="S-1", participant_id="P-TEST01", snapshot=d.engine.snapshot())
    d.gateway = GatewaySeen(1, "ESTOP", reasons, "B")
    d.do("restarted")
    assert [c for st in d.wait(0.001) for c in d.sent(st)] == ["clear_estop"]


def test_restart_while_applying_a_condition_applies_it_again_and_arms(study):
    d = Driver(study)
    d.do("consent")
    d.do("survey_answered", questionnaire="pre", answers=d.answers("pre"))
    d.apply_condition()
    d.do("end_familiarization")
    d.ack_condition()  # set_condition acked; killed while mrac_settle is on its way
    e2 = Engine(study, d.plan, session_id="S-1", participant_id="P-TEST01", snapshot=d.engine.snapshot())
    d.engine = e2
    d.gateway = GatewaySeen(1, "ESTOP", DEADMAN, "B")
    step = d.do("restarted")
    assert step.accepted and e2.paused and e2.state == "applying_condition"
    d.wait(0.001)
    c = e2.change
    assert c["recovery"] and [st.get("command") for st in c["steps"]] == [
        "clear_estop", "set_condition", "mrac_settle", None, "mrac_freeze", "zero", "arm"]
    # the settling wait runs while paused: nothing waits for a resume the operator cannot give yet
    reapply(d)
    assert e2.state == "support_removal" and e2.paused
    d.ready()
    assert d.do("resume").accepted
    assert d.do("confirm_support_removed").accepted


def test_a_stop_the_server_did_not_cause_waits_for_the_operator(study):
    d = Driver(study)
    d.to_support_removal()
    d.engine = Engine(study, d.plan, session_id="S-1", participant_id="P-TEST01", snapshot=d.engine.snapshot())
    d.gateway = GatewaySeen(1, "ESTOP", ("operator_estop: operator", *DEADMAN), "B")
    d.do("restarted")
    assert [d.sent(st) for st in d.wait(0.001)] == [[]]
    assert "make it safe, then type `gateway clear_estop`" in d.engine.change_refusal
    assert "operator_estop" in d.engine.change_refusal
    assert d.wait(study.pause_s) == []  # said once; nothing is sent while the stop is latched
    # the operator clears it; the server sees the gateway out of ESTOP and goes on
    assert d.sent(d.do("gateway", command="clear_estop")) == ["clear_estop"]
    d.gateway = GatewaySeen(1, "DISARMED", (), "B")
    assert [c for st in d.wait(0.001) for c in d.sent(st)] == ["arm"]  # it kept the condition


def test_an_aborted_attempt_and_a_pause_take_the_goal_away_until_the_next_go(study):
    d = Driver(study)
    d.to_support_removal()
    d.do("confirm_support_removed")
    d.go()
    step = d.do("abort_task", reason="let go")
    goals = [a.payload for a in step.actions if isinstance(a, Publish) and a.type == "task_goal"]
    assert [g["goal"] for g in goals] == [None]
    d.wait(study.pause_s + 0.001)
    again = [a.payload for a in d.steps[-1].actions if isinstance(a, Publish) and a.type == "task_goal"]
    assert again and again[-1]["goal"] is not None and again[-1]["attempt"] == 2
    # a pause takes it away too (the participant waits); the next go shows a goal again
    paused = d.do("pause")
    assert [a.payload["goal"] for a in paused.actions if isinstance(a, Publish) and a.type == "task_goal"] == [None]


def _goals(steps: list[Step]) -> list[dict[str, Any]]:
    return [a.payload for st in steps for a in st.actions if isinstance(a, Publish) and a.type == "task_goal"]


def _events(steps: list[Step], name: str) -> list[EventRecord]:
    return [r for st in steps for r in st.records if isinstance(r, EventRecord) and r.event == name]


def test_the_first_task_waits_for_the_cmo_at_the_start_and_the_headset_shows_it(study):
    """The paper's sets start in the workspace centre: no go while the CMO is elsewhere."""
    d = Driver(study)
    d.to_support_removal()
    d.cmo = (1.577, 0.0, 0.0)  # where the simulated world once started it
    assert d.do("confirm_support_removed").accepted
    steps = d.wait(study.pause_s + 0.001)
    assert d.engine.state == "task_pause" and d.engine.trial is None
    shown = _goals(steps)[-1]
    assert shown["task"] is None and shown["task_index"] is None
    assert (shown["goal"]["pose"]["position"]["x"], shown["goal"]["pose"]["position"]["y"]) == (study.origin_x, study.origin_y)
    assert _events(steps, "waiting_for_start")[0].detail["distance_m"] == pytest.approx(1.577)
    assert d.engine.start_distance_m == pytest.approx(1.577)
    assert d.wait(30.0) == [] and d.engine.state == "task_pause"  # it waits as long as it takes
    d.cmo = (0.0, 0.0, math.radians(2 * study.completion.yaw_tolerance_deg))  # there, but turned too far
    assert d.wait(0.1) == [] and d.engine.state == "task_pause"
    d.cmo = (0.8 * study.completion.position_tolerance_m, 0.0, 0.0)
    steps = d.wait(0.1)
    assert d.engine.state == "task_go" and d.engine.start_distance_m is None
    assert _events(steps, "start_reached")[0].detail["distance_m"] == pytest.approx(0.8 * study.completion.position_tolerance_m)
    start = next(r for st in steps for r in st.records if isinstance(r, TrialStart))
    assert start.cmo_at_go == d.cmo and start.planned_start == (study.origin_x, study.origin_y)
    assert _goals(steps)[-1]["task"] == start.task


def test_the_operator_can_give_go_without_the_cmo_at_the_start_and_it_is_journaled(study):
    d = Driver(study)
    d.to_support_removal()
    d.cmo = (0.4, -0.3, 0.0)
    d.do("confirm_support_removed")
    refused = d.do("go_anyway")  # during the countdown: the go comes after it
    assert not refused.accepted and "not waiting for the CMO" in refused.reason
    assert refused.records == (OperatorRecord("go_anyway", {}, False, refused.reason),)
    d.wait(study.pause_s + 0.001)
    step = d.do("go_anyway")
    assert step.accepted and d.engine.state == "task_go"
    assert step.records[0] == OperatorRecord("go_anyway", {}, True, "")
    assert _events([step], "start_overridden")[0].detail["distance_m"] == pytest.approx(0.5)


def test_a_pause_while_waiting_for_the_start_hides_it_and_resume_shows_it_again(study):
    d = Driver(study)
    d.to_support_removal()
    d.cmo = (0.5, 0.0, 0.0)
    d.do("confirm_support_removed")
    d.wait(study.pause_s + 0.001)
    assert _goals([d.do("pause")])[-1]["goal"] is None
    d.cmo = (0.0, 0.0, 0.0)
    assert d.wait(1.0) == [] and d.engine.state == "task_pause"  # paused: no go, even at the start
    d.cmo = (0.5, 0.0, 0.0)
    step = d.do("resume")
    assert _goals([step])[-1]["goal"] is not None and _goals([step])[-1]["task"] is None
    d.cmo = (0.0, 0.0, 0.0)
    d.wait(0.1)
    assert d.engine.state == "task_go"


def test_a_later_task_is_not_held_but_a_new_attempt_at_it_is(study):
    """Later tasks start where the last one was completed (inside the tolerance): they are not held.
    A new attempt starts wherever the aborted one left the CMO: it waits for it at the task's start
    (found by the end-to-end test: the CMO carried nearly to the goal before a headset drop, the
    next attempt 'completed' in 2 ms)."""
    d = Driver(study)
    d.to_support_removal()
    d.do("confirm_support_removed")
    d.go()
    d.complete()
    start = d.engine.task_start
    d.cmo = (9.0, 9.0, 0.0)  # far from the next task's start: still its go comes after the countdown
    d.go()
    assert d.engine.trial["task_index"] == 1 and d.engine.trial["attempt"] == 1
    assert d.do("abort_task", reason="slipped").accepted
    d.wait(study.pause_s + 0.001)
    assert d.engine.state == "task_pause" and d.engine.start_distance_m == pytest.approx(math.hypot(9 - start[0], 9 - start[1]))
    d.cmo = start
    d.wait(0.01)
    assert d.engine.state == "task_go" and d.engine.trial["attempt"] == 2


def test_after_a_server_restart_a_gateway_that_will_not_arm_gets_the_whole_condition(study):
    d = Driver(study)
    d.to_support_removal()
    d.do("confirm_support_removed")
    d.go()
    d.engine = Engine(study, d.plan, session_id="S-1", participant_id="P-TEST01", snapshot=d.engine.snapshot())
    d.gateway = GatewaySeen(1, "DISARMED", (), "B")
    d.do("restarted")
    assert [c for st in d.wait(0.001) for c in d.sent(st)] == ["arm"]
    step = d.ack_condition(ok=False, reason="refused: cannot arm: p_{b->e,0} not captured (send zero first)",
                           supervisor="DISARMED")
    assert d.sent(step) == ["set_condition"]  # at once: the refusal says what is missing
    assert reapply(d) == ["mrac_settle", "mrac_freeze", "zero", "arm"]
    # a gateway that reports another condition (or none) gets the whole condition from the start
    d.engine = Engine(study, d.plan, session_id="S-1", participant_id="P-TEST01", snapshot=d.engine.snapshot())
    d.gateway = GatewaySeen(2, "DISARMED", (), "A")
    d.do("restarted")
    assert [c for st in d.wait(0.001) for c in d.sent(st)] == ["set_condition"]


def test_a_refused_clear_counts_as_done_when_the_gateway_is_out_of_estop(study):
    d = Driver(study)
    d.to_support_removal()
    d.gateway = GatewaySeen(1, "ESTOP", DEADMAN, "B")
    assert d.do("reapply_condition").accepted and d.engine.paused
    d.wait(0.001)
    assert d.engine.awaited_purpose.startswith("clear_estop:")
    # the operator's own clear_estop got there first: the server's is refused, the gateway is DISARMED
    step = d.ack_condition(ok=False, reason="refused: clear_estop is not allowed in DISARMED", supervisor="DISARMED")
    assert d.sent(step) == ["set_condition"]


def test_a_deadman_stop_while_applying_is_cleared_before_the_step_is_asked_again(study):
    d = Driver(study)
    d.do("consent")
    d.do("survey_answered", questionnaire="pre", answers=d.answers("pre"))
    d.gateway = GatewaySeen(1, "RUNNING", (), None)
    d.ack_condition()  # set_condition
    # the server stalled: the gateway latched its deadman and refuses the next step
    d.gateway = GatewaySeen(2, "ESTOP", DEADMAN, "B")
    d.ack_condition(ok=False, reason="refused: mrac_settle is not allowed in ESTOP", supervisor="ESTOP")
    assert "not allowed in ESTOP" in d.engine.change_refusal
    sent = [c for st in d.wait(study.retry_s) for c in d.sent(st)]
    assert sent == ["clear_estop"]
    d.gateway = GatewaySeen(3, "DISARMED", (), "B")
    assert d.sent(d.ack_condition(supervisor="DISARMED")) == ["mrac_settle"]
    d.ack_condition()
    assert [c for st in d.wait(study.pause_s) for c in d.sent(st)] == ["mrac_freeze"]  # after the settling wait
    # a stop with another reason is left to the operator: the refusal is shown, the step asked again
    d.gateway = GatewaySeen(4, "ESTOP", ("limit_speed: base 0.9 m/s",), "B")
    d.ack_condition(ok=False, reason="refused: mrac_freeze is not allowed in ESTOP", supervisor="ESTOP")
    assert [c for st in d.wait(study.retry_s) for c in d.sent(st)] == ["mrac_freeze"]
    assert "not allowed in ESTOP" in d.engine.change_refusal


def test_a_gateway_restart_mid_task_aborts_and_applies_the_condition_again(study):
    d = Driver(study)
    d.to_support_removal()
    d.gateway = GatewaySeen(5000, "RUNNING", (), "B")
    d.do("confirm_support_removed")
    running = d.go()
    d.gateway = GatewaySeen(3, "DISARMED", (), None)  # its tick went back: a new gateway process
    d.gateway_tick = 3
    steps = d.wait(0.001)
    assert d.engine.state == "task_pause" and d.engine.paused
    ends = [r for st in steps for r in st.records if isinstance(r, TrialEnd)]
    assert [(e.attempt, e.reason) for e in ends] == [(running["attempt"], "gateway_restart")]
    assert [c for st in steps for c in d.sent(st)] == ["set_condition"]  # not in ESTOP: nothing to clear
    assert "gateway restart" in d.engine.describe_change()
    assert reapply(d) == ["mrac_settle", "mrac_freeze", "zero", "arm"]
    assert d.do("resume").accepted
    assert d.go()["attempt"] == running["attempt"] + 1


def test_a_gateway_that_forgets_its_condition_is_a_restart_even_when_its_tick_did_not_go_back(study):
    # Found by the fault-injection suite: a gateway restarted twice within a second; the server
    # first saw the third process at a tick above the last it had seen of the second, and the
    # operator script armed for ever against "no condition set".
    d = Driver(study)
    d.to_support_removal()
    d.gateway = GatewaySeen(5000, "RUNNING", (), "B")
    d.do("confirm_support_removed")
    running = d.go()
    d.gateway = GatewaySeen(6000, "DISARMED", (), None)
    d.gateway_tick = 6000
    steps = d.wait(0.001)
    resets = [r for st in steps for r in st.records if isinstance(r, EventRecord) and r.event == "gateway_reset"]
    assert len(resets) == 1 and resets[0].detail["condition_lost"] == "the gateway reports condition None, not 'B'"
    assert d.engine.state == "task_pause" and d.engine.paused
    assert [e.reason for st in steps for e in st.records if isinstance(e, TrialEnd)] == ["gateway_restart"]
    assert [c for st in steps for c in d.sent(st)] == ["set_condition"]
    assert not [r for st in d.wait(0.001) for r in st.records if isinstance(r, EventRecord)
                and r.event == "gateway_reset"]  # once, not every state while it is applied again
    assert reapply(d) == ["mrac_settle", "mrac_freeze", "zero", "arm"]
    assert d.do("resume").accepted and d.go()["attempt"] == running["attempt"] + 1


def test_a_gateway_not_yet_seen_with_the_condition_has_not_lost_it(study):
    d = Driver(study)
    d.to_support_removal()
    d.gateway = GatewaySeen(5000, "RUNNING", (), "A")  # the last set's, say: never seen with B for this set
    steps = d.wait(0.001)
    assert not [r for st in steps for r in st.records if isinstance(r, EventRecord) and r.event == "gateway_reset"]


def test_a_gateway_restart_where_no_condition_is_in_force_is_only_journaled(study):
    d = Driver(study)
    _to_tlx(d)
    d.gateway = GatewaySeen(5000, "RUNNING", (), "B")
    d.wait(0.001)
    d.gateway, d.gateway_tick = GatewaySeen(3, "DISARMED", (), None), 3
    steps = d.wait(0.001)
    assert [r.event for st in steps for r in st.records if isinstance(r, EventRecord)] == ["gateway_reset"]
    assert d.engine.state == "tlx" and not d.engine.paused and d.engine.change is None
    assert d.tlx().accepted and d.engine.state == "applying_condition"  # the next set applies its own condition
    assert d.engine.awaited_purpose.startswith("set_condition:")


def test_reapply_is_refused_where_no_condition_is_in_force(study):
    d = Driver(study)
    step = d.do("reapply_condition")
    assert not step.accepted and "no condition is in force in 'consent'" in step.reason
    _to_tlx(d)
    step = d.do("reapply_condition")
    assert not step.accepted and "after the TLX" in step.reason
    assert set(CONDITION_STATES) < set(STATES)


def test_the_gateway_answer_to_an_operator_command_is_kept_verbatim(study):
    d = Driver(study)
    assert d.engine.operator_answer == (0, None)
    step = d.do("gateway", command="arm")
    assert step.accepted and d.sent(step) == ["arm"]
    reason = "refused: cannot arm: no condition set (send set_condition first)"
    d.do("gateway_ack", purpose="operator:arm", command="arm", ok=False, reason=reason, supervisor="DISARMED")
    n, answer = d.engine.operator_answer
    assert n == 1 and answer == {"command": "arm", "ok": False, "reason": reason, "supervisor": "DISARMED"}


def test_a_snapshot_of_an_earlier_version_resumes(study):
    d = Driver(study)
    d.do("consent")
    d.do("survey_answered", questionnaire="pre", answers=d.answers("pre"))
    old = d.engine.snapshot()
    for key in ("change", "changes", "operator_answers", "operator_answer"):
        old.pop(key)
    old.update({"retry_deadline_ns": 5, "change_step": 1, "pending": "mrac_settle:familiarization:1", "refusal": ""})
    e2 = Engine(study, d.plan, session_id="S-1", participant_id="P-TEST01", snapshot=old)
    d.engine = e2
    assert d.do("restarted").accepted and e2.change["recovery"]


def test_restart_in_the_tlx_asks_again_with_a_new_prompt(study):
    d = Driver(study)
    _to_tlx(d)
    first = [a.payload["prompt_id"] for s in d.steps for a in s.actions
             if isinstance(a, Publish) and a.type == "tlx_prompt"]
    d.engine = Engine(study, d.plan, session_id="S-1", participant_id="P-TEST01", snapshot=d.engine.snapshot())
    step = d.do("restarted")
    again = [a.payload["prompt_id"] for a in step.actions if isinstance(a, Publish) and a.type == "tlx_prompt"]
    assert len(first) == len(again) == 1 and first != again
    assert d.tlx().accepted  # answers are taken while paused


def test_end_early_from_a_running_task(study):
    d = Driver(study)
    d.to_support_removal()
    d.do("confirm_support_removed")
    d.go()
    assert d.do("end_early").accepted
    assert d.engine.state == "ended"
    assert d.records(SessionEnd) == [SessionEnd("ended_early")]
    assert [e.reason for e in d.records(TrialEnd)] == ["session_ended_early"]
    step = d.do("consent")
    assert not step.accepted and "ended" in step.reason
    assert d.do("note", text="participant felt dizzy").accepted
    assert d.do("gateway", command="estop").accepted


def test_unknown_gateway_command_is_refused(study):
    d = Driver(study)
    step = d.do("gateway", command="self_destruct")
    assert not step.accepted and "unknown gateway command" in step.reason
    step = d.do("gateway", command="arm")
    assert [(a.command, a.purpose) for a in step.actions if isinstance(a, GatewayCommand)] == [("arm", "operator:arm")]


def test_familiarization_ends_at_its_limit(study):
    d = Driver(study)
    d.do("consent")
    d.do("survey_answered", questionnaire="pre", answers=d.answers("pre"))
    d.apply_condition()
    assert d.engine.state == "familiarization"
    d.wait(study.familiarization_s / 2)
    assert d.engine.state == "familiarization"
    d.wait(study.familiarization_s)
    assert d.engine.state == "applying_condition"


def test_every_row_names_known_states_and_handlers():
    engine_methods = dir(Engine)
    for row in TABLE:
        assert row.state in STATES or row.state == "*"
        assert row.target in STATES or row.target == "="
        if row.guard:
            assert f"_g_{row.guard}" in engine_methods
        for a in row.actions:
            assert f"_a_{a}" in engine_methods


def test_docs_diagram_is_generated_from_the_table():
    doc = ROOT / "docs" / "session-states.md"
    assert doc.read_text(encoding="utf-8") == state_diagram(), \
        "regenerate: .venv/bin/python -m experiment_server.session > docs/session-states.md"


# ------------------------------------------------------------------------------ completion


def test_completion_needs_the_dwell_inside_both_tolerances():
    goal = GoalPose(1.0, 0.0, 0.0)
    det = CompletionDetector(goal, position_tolerance_m=0.05, yaw_tolerance_rad=math.radians(5), dwell_ns=500)
    assert det.update(0, 0.0, 0.0, 0.0) is None
    assert det.update(100, 0.97, 0.0, 0.0) is None          # entered at 100
    assert det.update(400, 1.0, 0.0, 0.0) is None
    assert det.update(500, 1.0, 0.0, math.radians(8)) is None  # yaw out: dwell restarts
    assert det.update(600, 1.0, 0.01, 0.0) is None          # entered again at 600
    assert det.update(1000, 1.0, 0.0, 0.0) is None
    done = det.update(1100, 1.0, 0.0, 0.0)
    assert done is not None and (done.entered_ns, done.confirmed_ns) == (600, 1100)
    assert done.path_length_m == pytest.approx(0.97 + 0.03 + 0.01 + 0.01)
    assert det.update(1200, 1.0, 0.0, 0.0) is None          # fires once


def test_completion_ignores_out_of_order_and_bad_samples():
    det = CompletionDetector(GoalPose(0.0, 0.0, 0.0), position_tolerance_m=0.05, yaw_tolerance_rad=0.1, dwell_ns=0)
    assert det.update(100, 1.0, 0.0, 0.0) is None
    assert det.update(50, 0.0, 0.0, 0.0) is None  # older than the last sample
    assert det.update(200, float("nan"), 0.0, 0.0) is None
    done = det.update(300, 0.0, 0.0, 0.0)
    assert done is not None and done.path_length_m == pytest.approx(1.0)


def test_yaw_tolerance_wraps_around():
    goal = GoalPose(0.0, 0.0, math.pi - 0.01)
    assert within_tolerance(goal, 0.0, 0.0, -math.pi + 0.01, 0.05, 0.05)
    assert not within_tolerance(goal, 0.0, 0.0, 0.0, 0.05, 0.05)
