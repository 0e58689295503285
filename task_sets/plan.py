"""A participant's plan: which valid sets they perform, in which order, under which condition.

Seeding rule (stable across machines, Python and NumPy versions):

    h     = int.from_bytes(sha256(participant_id as UTF-8).digest(), "big")
    words = SeedSequence([study_seed, h]).generate_state(2, uint64)
    seed  = words[0] << 64 | words[1]                      # recorded in the plan

The sets come from PCG64(SeedSequence(seed, spawn_key=(0,))) and a random
condition order from spawn_key (1,), so the two never share draws. Set k is a
uniform draw, by ``uniform_below``, among the valid ranks not yet used by this
plan and not in ``exclude``: the plan is a uniform ordered sample without
replacement. Pass the ranks of earlier participants as ``exclude`` to use no
set twice in a study; the plan then also depends on that list, so it records it.
"""

from __future__ import annotations

import bisect
import hashlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from task_sets.counterbalance import ORDER_METHODS, OrderMethod, condition_order
from task_sets.sampling import uniform_below
from task_sets.spec import TaskSpec, spec_digest
from task_sets.valid_sets import TaskSet, count_valid_sets, unrank

__all__ = ["ParticipantPlan", "PlanError", "PlannedSet", "participant_seed", "plan_for_participant"]

_SETS_STREAM = 0
_CONDITIONS_STREAM = 1


class PlanError(ValueError):
    """A plan that cannot be made as asked (bad seed or id, too few unused sets, ...)."""


@dataclass(frozen=True)
class PlannedSet:
    """Set number `index` (1-based) of a plan: its rank, its task order and its condition."""

    index: int
    rank: int
    tasks: TaskSet
    condition: str | None = None


@dataclass(frozen=True)
class ParticipantPlan:
    """Everything needed to run and to reproduce one participant's sets."""

    participant_id: str
    study_seed: int
    seed: int
    spec_digest: str
    n_valid: int
    sets: tuple[PlannedSet, ...]
    excluded: tuple[int, ...] = ()
    condition_order: OrderMethod | None = None
    participant_index: int | None = None

    @property
    def ranks(self) -> tuple[int, ...]:
        return tuple(s.rank for s in self.sets)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready form (the seed as a decimal string: it exceeds JSON's safe integers)."""
        return {
            "participant_id": self.participant_id,
            "study_seed": self.study_seed,
            "seed": str(self.seed),
            "spec_digest": self.spec_digest,
            "n_valid": self.n_valid,
            "excluded": list(self.excluded),
            "condition_order": self.condition_order,
            "participant_index": self.participant_index,
            "sets": [
                {"index": s.index, "rank": s.rank, "tasks": list(s.tasks), "condition": s.condition}
                for s in self.sets
            ],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ParticipantPlan:
        """The inverse of ``to_dict``, so a stored plan is reloaded, never regenerated."""
        try:
            return cls(
                participant_id=str(data["participant_id"]),
                study_seed=int(data["study_seed"]),
                seed=int(data["seed"]),
                spec_digest=str(data["spec_digest"]),
                n_valid=int(data["n_valid"]),
                sets=tuple(
                    PlannedSet(int(s["index"]), int(s["rank"]), tuple(s["tasks"]), s.get("condition"))
                    for s in data["sets"]
                ),
                excluded=tuple(int(r) for r in data.get("excluded", ())),
                condition_order=data.get("condition_order"),
                participant_index=data.get("participant_index"),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise PlanError(f"not a stored plan: {exc!r}") from None


def _check_id(participant_id: Any) -> str:
    if not isinstance(participant_id, str) or not participant_id or participant_id != participant_id.strip():
        # Surrounding spaces would silently give another seed; refuse instead.
        raise PlanError(
            f"a participant id must be a non-empty pseudonym without surrounding spaces, got {participant_id!r}")
    return participant_id


def _check_seed(study_seed: Any) -> int:
    if isinstance(study_seed, bool) or not isinstance(study_seed, int) or study_seed < 0:
        raise PlanError(f"a study seed must be a non-negative integer, got {study_seed!r}")
    return study_seed


def participant_seed(study_seed: int, participant_id: str) -> int:
    """The participant's 128-bit child seed (see the module docstring for the rule)."""
    h = int.from_bytes(hashlib.sha256(_check_id(participant_id).encode("utf-8")).digest(), "big")
    words = np.random.SeedSequence([_check_seed(study_seed), h]).generate_state(2, np.uint64)
    return int(words[0]) << 64 | int(words[1])


def _nth_unused(u: int, used_sorted: Sequence[int]) -> int:
    """The u-th (0-based) non-negative integer not in `used_sorted`."""
    r = u
    for used in used_sorted:
        if used > r:
            break
        r += 1
    return r


def plan_for_participant(
    spec: TaskSpec,
    study_seed: int,
    participant_id: str,
    n_sets: int = 16,
    exclude: Iterable[int] = (),
    *,
    conditions: Sequence[str] | None = None,
    order: OrderMethod = "latin",
    participant_index: int | None = None,
) -> ParticipantPlan:
    """`n_sets` distinct valid sets for one participant, reproducible from the arguments alone.

    With `conditions` (one label per set; labels may repeat) set k also gets a
    condition, ordered by `order`: a balanced Latin square row chosen by
    `participant_index`, a seeded shuffle, or the list as given.
    """
    seed = participant_seed(study_seed, participant_id)
    if isinstance(n_sets, bool) or not isinstance(n_sets, int) or n_sets < 1:
        raise PlanError(f"the number of sets must be a positive integer, got {n_sets!r}")
    n_valid = count_valid_sets(spec)
    excluded = sorted(set(exclude))
    bad = [r for r in excluded if isinstance(r, bool) or not isinstance(r, int) or not 0 <= r < n_valid]
    if bad:
        raise PlanError(f"excluded rank {bad[0]!r} is not a rank of this spec (0..{n_valid - 1})")
    if n_valid - len(excluded) < n_sets:
        raise PlanError(
            f"only {n_valid - len(excluded)} unused valid sets are left "
            f"({n_valid} valid, {len(excluded)} excluded); {n_sets} are needed")
    labels: tuple[str, ...] | None = None
    if conditions is not None:
        if len(conditions) != n_sets:
            raise PlanError(f"{len(conditions)} conditions given for {n_sets} sets; give one per set")
        if order not in ORDER_METHODS:
            raise PlanError(f"unknown condition order {order!r} (one of: {', '.join(ORDER_METHODS)})")
        try:
            labels = condition_order(
                conditions, order, participant_index=participant_index,
                seed=np.random.SeedSequence(seed, spawn_key=(_CONDITIONS_STREAM,)))
        except ValueError as exc:
            raise PlanError(str(exc)) from None

    source = np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(_SETS_STREAM,)))
    used = list(excluded)
    ranks: list[int] = []
    for _ in range(n_sets):
        r = _nth_unused(uniform_below(n_valid - len(used), source), used)
        bisect.insort(used, r)
        ranks.append(r)
    sets = tuple(
        PlannedSet(k + 1, r, unrank(spec, r), None if labels is None else labels[k])
        for k, r in enumerate(ranks)
    )
    return ParticipantPlan(
        participant_id=participant_id,
        study_seed=study_seed,
        seed=seed,
        spec_digest=spec_digest(spec),
        n_valid=n_valid,
        sets=sets,
        excluded=tuple(excluded),
        condition_order=None if labels is None else order,
        participant_index=participant_index if labels is not None and order == "latin" else None,
    )
