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
    STATES,
    TABLE,
    Engine,
    Event,
    GatewayCommand,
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
        return [self._check(s) for s in self.engine.tick(self.now, (0.0, 0.0, 0.0))]

    def ack_condition(self, ok: bool = True, reason: str = "") -> Step:
        """Ack the gateway command the engine waits for."""
        return self.do("gateway_ack", purpose=self.engine.snapshot()["pending"], ok=ok, reason=reason)

    def apply_condition(self) -> list[GatewayCommand]:
        """Ack every step of the study's condition_change (and let its waits pass); the commands sent."""
        state = self.engine.state
        assert state in ("familiarization_setup", "applying_condition")
        sent = []
        while self.engine.state == state:
            if self.engine.snapshot()["pending"] is not None:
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
    assert "base is moving" in d.engine.snapshot()["refusal"]  # the console shows why it waits
    assert d.wait(study.retry_s / 2) == []
    steps = d.wait(study.retry_s)
    again = [a for s in steps for a in s.actions if isinstance(a, GatewayCommand)]
    assert [a.command for a in again] == ["set_condition"]
    # a stale ack for something else does not move the session
    assert d.do("gateway_ack", purpose="operator:arm", ok=True).accepted
    assert d.engine.state == "applying_condition"
    d.apply_condition()
    assert d.engine.state == "support_removal" and d.engine.snapshot()["refusal"] == ""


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
    # a stale ack of an earlier step, and the settling wait frozen by a pause
    d.do("end_familiarization")
    set_ack = d.engine.snapshot()["pending"]
    d.ack_condition()
    assert d.do("gateway_ack", purpose=set_ack, ok=True).accepted  # repeated: recorded, ignored
    assert d.engine.snapshot()["change_step"] == 1
    d.ack_condition()
    assert d.engine.snapshot()["pending"] is None  # waiting for the arm to settle
    d.do("pause")
    d.wait(10 * study.pause_s)
    assert d.engine.snapshot()["change_step"] == 2
    d.do("resume")
    d.wait(study.pause_s)
    assert d.engine.snapshot()["change_step"] == 3
    d.apply_condition()
    assert d.engine.state == "support_removal"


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


def test_restart_mid_task_makes_a_new_attempt_after_resume(study):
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
    assert not d.do("resume").accepted  # peers unknown after a restart
    d.ready()
    assert d.do("resume").accepted
    again = d.go()
    assert (again["task_index"], again["attempt"]) == (running["task_index"], running["attempt"] + 1)


def test_restart_while_applying_a_condition_sends_it_again(study):
    d = Driver(study)
    d.do("consent")
    d.do("survey_answered", questionnaire="pre", answers=d.answers("pre"))
    d.apply_condition()
    d.do("end_familiarization")
    e2 = Engine(study, d.plan, session_id="S-1", participant_id="P-TEST01", snapshot=d.engine.snapshot())
    d.engine = e2
    step = d.do("restarted")
    assert [a.command for a in step.actions if isinstance(a, GatewayCommand)] == ["set_condition"]
    d.ack_condition()
    d.ack_condition()  # mrac_settle: then the settling wait, frozen while paused
    assert d.wait(10 * study.pause_s) == [] and e2.state == "applying_condition"
    assert d.do("resume").accepted
    d.apply_condition()
    assert e2.state == "support_removal"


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
