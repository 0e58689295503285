"""A session's plan: every set with its condition, task order and goal poses, made once.

The sets and the condition order come from `task_sets.plan.plan_for_participant`, which makes
them reproducible from (study seed, participant id, enrolment index) alone. This module adds what
the session needs on top: the world-frame goal of every task (the workspace origin plus the
set's waypoints) and whether each set counts for the analysis. The plan is saved in the study
database before the first trial and reloaded from there on resume: it is never made again for
a session that exists.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from experiment_server.completion import GoalPose
from experiment_server.study import Study
from task_sets.plan import ParticipantPlan, plan_for_participant
from task_sets.valid_sets import waypoints

__all__ = ["PlannedTask", "SessionPlan", "SessionSet", "make_plan"]

_ORDER_METHOD = {"counterbalanced": "latin", "seeded_random": "random", "fixed": "fixed"}


@dataclass(frozen=True)
class PlannedTask:
    """Task `task_index` of a set: its name and its goal in the world frame."""

    task_index: int
    task: str
    goal: GoalPose


@dataclass(frozen=True)
class SessionSet:
    """Set `set_index` (0-based) of a session."""

    set_index: int
    condition: str
    counts_for_analysis: bool
    rank: int
    tasks: tuple[PlannedTask, ...]


@dataclass(frozen=True)
class SessionPlan:
    """The whole plan of one session, with the task_sets plan it came from (seed included)."""

    participant_plan: ParticipantPlan
    sets: tuple[SessionSet, ...]

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": "comanip-plan/1",
            "participant_plan": self.participant_plan.to_dict(),
            "sets": [
                {"set_index": s.set_index, "condition": s.condition, "counts_for_analysis": s.counts_for_analysis,
                 "rank": s.rank,
                 "tasks": [{"task_index": t.task_index, "task": t.task,
                            "goal": {"x": t.goal.x, "y": t.goal.y, "yaw": t.goal.yaw}} for t in s.tasks]}
                for s in self.sets
            ],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SessionPlan:
        """Reload a saved plan exactly (never regenerated)."""
        sets = tuple(
            SessionSet(
                set_index=int(s["set_index"]), condition=str(s["condition"]),
                counts_for_analysis=bool(s["counts_for_analysis"]), rank=int(s["rank"]),
                tasks=tuple(PlannedTask(int(t["task_index"]), str(t["task"]),
                                        GoalPose(float(t["goal"]["x"]), float(t["goal"]["y"]), float(t["goal"]["yaw"])))
                            for t in s["tasks"]))
            for s in data["sets"])
        return cls(ParticipantPlan.from_dict(data["participant_plan"]), sets)

    @property
    def n_sets(self) -> int:
        return len(self.sets)


def _goal(study: Study, x: float, y: float, yaw_deg: float) -> GoalPose:
    """Waypoint (start frame) -> world: rotate by the origin's yaw, then translate."""
    a = math.radians(study.origin_yaw_deg)
    c, s = math.cos(a), math.sin(a)
    return GoalPose(study.origin_x + c * x - s * y, study.origin_y + s * x + c * y,
                    math.radians(study.origin_yaw_deg + yaw_deg))


def make_plan(study: Study, participant_id: str, participant_index: int,
              exclude_ranks: Iterable[int] = ()) -> SessionPlan:
    """The plan of a participant (`exclude_ranks`: sets already used in the study, if the study
    asks for no reuse across participants)."""
    pplan = plan_for_participant(
        study.task_spec, study.seed, participant_id, study.sets_per_participant,
        exclude=tuple(exclude_ranks) if study.unique_sets_across_participants else (),
        conditions=study.set_conditions, order=_ORDER_METHOD[study.order_scheme],  # type: ignore[arg-type]
        participant_index=participant_index)
    sets = []
    for k, ps in enumerate(pplan.sets):
        poses = waypoints(study.task_spec, ps.tasks)[1:]
        tasks = tuple(PlannedTask(j, name, _goal(study, float(p.x), float(p.y), float(p.yaw)))
                      for j, (name, p) in enumerate(zip(ps.tasks, poses)))
        cond = str(ps.condition)
        sets.append(SessionSet(k, cond, study.counts_for_analysis(cond), ps.rank, tasks))
    return SessionPlan(pplan, tuple(sets))
