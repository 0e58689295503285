"""Condition order across participants: balanced Latin square, seeded random, or fixed.

Balanced Latin square (Williams design). Row 0 is 0, 1, n-1, 2, n-2, 3, ...;
row i adds i to every entry (mod n). In every row each condition appears once,
in every column (position) each condition appears once, and for an even n each
ordered pair (a, b) of conditions appears as neighbours "a then b" exactly once
across the n rows, so first-order carry-over is balanced.

For an odd n no such square exists; the rule here is the standard one: use the
Williams square followed by its mirror (each row reversed), 2n rows. Over those
2n rows every condition appears twice in every position and every ordered pair
is adjacent exactly twice.

Participant k (0-based enrolment index) gets row k mod R, where R is
``participants_for_full_balance(n)`` (n for even n, 2n for odd n): recruit a
multiple of R participants for a fully balanced design.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np

from task_sets.sampling import uniform_below

__all__ = [
    "ORDER_METHODS",
    "OrderMethod",
    "balanced_latin_square",
    "condition_order",
    "participants_for_full_balance",
]

OrderMethod = Literal["latin", "random", "fixed"]
ORDER_METHODS: tuple[OrderMethod, ...] = ("latin", "random", "fixed")


def balanced_latin_square(n: int) -> tuple[tuple[int, ...], ...]:
    """The rows of the balanced design for n conditions (n rows if n is even, else 2n)."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"the number of conditions must be a positive integer, got {n!r}")
    first = [0]
    low, high = 1, n - 1
    for k in range(1, n):
        if k % 2:
            first.append(low)
            low += 1
        else:
            first.append(high)
            high -= 1
    rows = [tuple((c + i) % n for c in first) for i in range(n)]
    if n % 2 and n > 1:
        rows += [row[::-1] for row in rows]
    return tuple(rows)


def participants_for_full_balance(n: int) -> int:
    """How many participants one complete balanced design needs (n if even, 2n if odd)."""
    return len(balanced_latin_square(n))


def condition_order(
    conditions: Sequence[str],
    method: OrderMethod,
    *,
    participant_index: int | None = None,
    seed: np.random.SeedSequence | None = None,
) -> tuple[str, ...]:
    """The order in which one participant meets `conditions`.

    ``latin`` needs the participant's 0-based enrolment index; ``random`` needs
    a seed (a Fisher-Yates shuffle on ``uniform_below``); ``fixed`` returns the
    conditions as given. Labels may repeat (a condition run in several sets):
    the square permutes positions in the list, not labels.
    """
    conditions = tuple(conditions)
    if not conditions:
        raise ValueError("no conditions to order")
    if method == "fixed":
        return conditions
    if method == "latin":
        if isinstance(participant_index, bool) or not isinstance(participant_index, int) or participant_index < 0:
            raise ValueError(f"a balanced Latin square needs a participant index >= 0, got {participant_index!r}")
        rows = balanced_latin_square(len(conditions))
        return tuple(conditions[i] for i in rows[participant_index % len(rows)])
    if method == "random":
        if seed is None:
            raise ValueError("a random condition order needs a seed")
        source = np.random.PCG64(seed)
        order = list(conditions)
        for i in range(len(order) - 1, 0, -1):
            j = uniform_below(i + 1, source)
            order[i], order[j] = order[j], order[i]
        return tuple(order)
    raise ValueError(f"unknown condition order {method!r} (one of: {', '.join(ORDER_METHODS)})")
