"""Count, list, rank and unrank the valid task sets of a spec, exactly.

A *task set* is an ordering of the whole vocabulary. It is *valid* when every
pose it passes through (after each task) lies inside the closed workspace. The
region is a box, hence convex, so a straight task between two poses inside it
stays inside. The last pose is the sum of all tasks in any order, so the
spec's end_at_start rule is decided once, when the spec is checked
(``TaskSpec`` refuses a vocabulary that cannot return to the start).

The counting is a dynamic programme over (position, set of tasks used). The
position after a prefix is the sum of the tasks in it whatever their order, so
the bitmask of used tasks alone fixes the position and the state is just the
mask: ``completions[mask]`` = number of valid ways to finish from there. That
is 2^n entries of n terms each (4,096 x 12 for a 12-task vocabulary) instead of
n! orderings.

Rank order: lexicographic in the tasks' positions in the spec's vocabulary
list. For the paper's spec rank 0 starts with t_x+, and the last rank starts
with the last task that can come first. ``unrank`` walks the same table.

Positions are compared in integer grid units (each axis scaled by the common
denominator of its exact values), so no rounding is involved anywhere.
"""

from __future__ import annotations

import functools
import math
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import TypeAlias

from task_sets.spec import TaskSpec, format_exact

__all__ = [
    "TaskSet",
    "Waypoint",
    "count_valid_sets",
    "enumerate_valid_sets",
    "is_valid_set",
    "rank",
    "unrank",
    "waypoints",
]

# An ordered tuple of task names, one per task in the vocabulary.
TaskSet: TypeAlias = tuple[str, ...]


@dataclass(frozen=True)
class Waypoint:
    """A CMO pose in the start frame: x, y in metres, yaw in degrees (exact)."""

    x: Fraction
    y: Fraction
    yaw: Fraction


@dataclass(frozen=True)
class _Table:
    names: tuple[str, ...]
    index: dict[str, int]
    completions: tuple[int, ...]  # indexed by bitmask of used tasks


def _grid(values: Sequence[Fraction]) -> tuple[int, ...]:
    """The values as integers in a unit that makes all of them whole."""
    scale = math.lcm(*(v.denominator for v in values))
    return tuple(int(v * scale) for v in values)


# A 20-task table holds 2^20 counts (tens of MB), so only a few recent specs are kept.
@functools.lru_cache(maxsize=4)
def _table(spec: TaskSpec) -> _Table:
    n = len(spec.tasks)
    ws = spec.workspace
    *dx, hx = _grid([t.dx for t in spec.tasks] + [ws.half_extent_x])
    *dy, hy = _grid([t.dy for t in spec.tasks] + [ws.half_extent_y])
    yaw_bound = ws.half_extent_yaw
    *dyaw, hyaw = _grid([t.dyaw for t in spec.tasks] + [yaw_bound if yaw_bound is not None else Fraction(0)])
    size = 1 << n
    full = size - 1
    px = [0] * size
    py = [0] * size
    pyaw = [0] * size
    ok = [True] * size
    for mask in range(1, size):
        low = mask & -mask
        j = low.bit_length() - 1
        prev = mask ^ low
        x = px[mask] = px[prev] + dx[j]
        y = py[mask] = py[prev] + dy[j]
        yaw = pyaw[mask] = pyaw[prev] + dyaw[j]
        ok[mask] = -hx <= x <= hx and -hy <= y <= hy and (yaw_bound is None or -hyaw <= yaw <= hyaw)
    completions = [0] * size
    completions[full] = 1 if ok[full] else 0
    for mask in range(full - 1, -1, -1):
        if not ok[mask]:
            continue
        total = 0
        rest = full ^ mask
        while rest:
            low = rest & -rest
            total += completions[mask | low]
            rest ^= low
        completions[mask] = total
    names = spec.task_names
    return _Table(names, {name: i for i, name in enumerate(names)}, tuple(completions))


def count_valid_sets(spec: TaskSpec) -> int:
    """The number of valid orderings, without listing them."""
    return _table(spec).completions[0]


def _indices(spec: TaskSpec, task_set: Sequence[str]) -> list[int]:
    """Task indices of `task_set`, which must name every task of the spec exactly once."""
    table = _table(spec)
    if isinstance(task_set, str):
        raise ValueError("a task set is a sequence of task names, not one string")
    unknown = [name for name in task_set if name not in table.index]
    if unknown:
        raise ValueError(f"not a set of this spec: unknown task {unknown[0]!r} (tasks: {', '.join(table.names)})")
    twice = [name for name, k in Counter(task_set).items() if k > 1]
    if twice:
        raise ValueError(f"not a set of this spec: {twice[0]!r} appears more than once")
    missing = [name for name in table.names if name not in task_set]
    if missing:
        raise ValueError(
            f"not a set of this spec: {missing[0]!r} is missing (a set holds all {len(table.names)} tasks)")
    return [table.index[name] for name in task_set]


def waypoints(spec: TaskSpec, task_set: Sequence[str]) -> tuple[Waypoint, ...]:
    """The start pose and the pose after each task (n + 1 poses), whether valid or not."""
    by_name = {t.name: t for t in spec.tasks}
    _indices(spec, task_set)
    x = y = yaw = Fraction(0)
    poses = [Waypoint(x, y, yaw)]
    for name in task_set:
        task = by_name[name]
        x, y, yaw = x + task.dx, y + task.dy, yaw + task.dyaw
        poses.append(Waypoint(x, y, yaw))
    return tuple(poses)


def _inside(spec: TaskSpec, pose: Waypoint) -> bool:
    ws = spec.workspace
    return (abs(pose.x) <= ws.half_extent_x and abs(pose.y) <= ws.half_extent_y
            and (ws.half_extent_yaw is None or abs(pose.yaw) <= ws.half_extent_yaw))


def is_valid_set(spec: TaskSpec, task_set: Sequence[str]) -> bool:
    """True when `task_set` orders the whole vocabulary and stays inside the workspace."""
    try:
        return all(_inside(spec, pose) for pose in waypoints(spec, task_set))
    except ValueError:
        return False


def rank(spec: TaskSpec, task_set: Sequence[str]) -> int:
    """The position of a valid set in the spec's rank order (0 .. count - 1)."""
    poses = waypoints(spec, task_set)
    for step, pose in enumerate(poses[1:]):
        if not _inside(spec, pose):
            where = f"{format_exact(pose.x)}, {format_exact(pose.y)}"
            if spec.has_yaw:
                where += f", yaw {format_exact(pose.yaw)}"
            raise ValueError(
                f"not a valid set: after task {step + 1} ({task_set[step]}) the CMO is at ({where}), "
                "outside the workspace")
    table = _table(spec)
    completions = table.completions
    r = 0
    mask = 0
    for j in _indices(spec, task_set):
        for k in range(j):
            if not mask >> k & 1:
                r += completions[mask | 1 << k]
        mask |= 1 << j
    return r


def unrank(spec: TaskSpec, r: int) -> TaskSet:
    """The valid set at rank `r`; the inverse of ``rank``."""
    table = _table(spec)
    completions = table.completions
    total = completions[0]
    if isinstance(r, bool) or not isinstance(r, int) or not 0 <= r < total:
        raise ValueError(f"rank must be an integer in 0..{total - 1} for this spec, got {r!r}")
    n = len(table.names)
    mask = 0
    chosen: list[str] = []
    for _ in range(n):
        for k in range(n):
            if mask >> k & 1:
                continue
            c = completions[mask | 1 << k]
            if r < c:
                mask |= 1 << k
                chosen.append(table.names[k])
                break
            r -= c
    return tuple(chosen)


# Subtrees with at most this many valid completions are listed in one go, sharing the
# suffix lists of masks reached by several prefixes; bigger ones are walked lazily. Memory per
# materialised subtree is at most about this many tuples times the vocabulary size.
_MATERIALISE = 1 << 14


def enumerate_valid_sets(spec: TaskSpec) -> Iterator[TaskSet]:
    """Every valid set, lazily, in rank order.

    Only branches that can finish are entered. What can follow a prefix depends only on its
    mask, so below a small enough subtree the completions of each mask are built once and
    reused by every prefix that reaches that mask.
    """
    table = _table(spec)
    completions = table.completions
    names = table.names
    n = len(names)
    full = (1 << n) - 1

    def children(mask: int) -> list[int]:
        return [k for k in range(n) if not mask >> k & 1 and completions[mask | 1 << k]]

    def suffixes(mask: int, memo: dict[int, list[TaskSet]]) -> list[TaskSet]:
        got = memo.get(mask)
        if got is None:
            if mask == full:
                got = [()]
            else:
                got = []
                for k in children(mask):
                    head = (names[k],)
                    got.extend([head + tail for tail in suffixes(mask | 1 << k, memo)])
            memo[mask] = got
        return got

    def walk(mask: int, prefix: TaskSet) -> Iterator[TaskSet]:
        if mask == full or completions[mask] <= _MATERIALISE:
            for tail in suffixes(mask, {}):
                yield prefix + tail
            return
        for k in children(mask):
            yield from walk(mask | 1 << k, prefix + (names[k],))

    if completions[0]:
        yield from walk(0, ())
