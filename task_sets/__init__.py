"""The paper's task vocabulary, the valid task sets, and per-participant plans.

Pure functions over frozen dataclasses, no I/O beyond reading a spec file:
count, list, rank and unrank the valid orderings of a vocabulary exactly, draw
one uniformly from a seed, and plan a participant's sets and condition order.
See docs/task-sets.md.
"""

from __future__ import annotations

from task_sets.counterbalance import (
    ORDER_METHODS as ORDER_METHODS,
    OrderMethod as OrderMethod,
    balanced_latin_square as balanced_latin_square,
    condition_order as condition_order,
    participants_for_full_balance as participants_for_full_balance,
)
from task_sets.plan import (
    ParticipantPlan as ParticipantPlan,
    PlanError as PlanError,
    PlannedSet as PlannedSet,
    participant_seed as participant_seed,
    plan_for_participant as plan_for_participant,
)
from task_sets.sampling import (
    sample_rank as sample_rank,
    sample_valid_set as sample_valid_set,
    uniform_below as uniform_below,
)
from task_sets.spec import (
    PAPER_TASKS as PAPER_TASKS,
    SpecError as SpecError,
    Task as Task,
    TaskSpec as TaskSpec,
    Workspace as Workspace,
    default_spec as default_spec,
    load_spec as load_spec,
    load_spec_from_mapping as load_spec_from_mapping,
    spec_digest as spec_digest,
)
from task_sets.valid_sets import (
    TaskSet as TaskSet,
    Waypoint as Waypoint,
    count_valid_sets as count_valid_sets,
    enumerate_valid_sets as enumerate_valid_sets,
    is_valid_set as is_valid_set,
    rank as rank,
    unrank as unrank,
    waypoints as waypoints,
)

__all__ = [
    "ORDER_METHODS", "OrderMethod", "PAPER_TASKS", "ParticipantPlan", "PlanError", "PlannedSet",
    "SpecError", "Task", "TaskSet", "TaskSpec", "Waypoint", "Workspace", "balanced_latin_square",
    "condition_order", "count_valid_sets", "default_spec", "enumerate_valid_sets", "is_valid_set",
    "load_spec", "load_spec_from_mapping", "participant_seed", "participants_for_full_balance",
    "plan_for_participant", "rank", "sample_rank", "sample_valid_set", "spec_digest", "unrank",
    "uniform_below", "waypoints",
]
