"""NASA-TLX scoring: the six subscales, the 15 pairwise comparisons, raw and weighted scores.

Pure functions with no I/O, shared by the session engine (which stores the raw inputs and the
scores beside them) and by `analysis/` (which recomputes the scores from the stored inputs).

Definition (Hart & Staveland 1988; Hart 2006):

- Six subscales rated on a 0-100 line in steps of 5 (21 ticks). Performance is anchored
  "Good" at 0 and "Poor" at 100, so a high number always means more workload.
- Raw TLX (RTLX) is the mean of the six ratings.
- Weighted TLX: in each of the 15 pairs of subscales the participant picks the one that
  contributed more to the workload. A subscale's weight is the number of times it was picked
  (0..5, the six weights sum to 15) and the score is sum(rating_i * weight_i) / 15.

Validation rejects what other tools silently accept: a rating off the 5-point grid, a missing
or unknown subscale, a missing, repeated or unknown pair, a pick that is not one of the pair,
and weights that no set of 15 pairwise picks can produce (Landau's condition on tournament
score sequences: (5, 5, 5, 0, 0, 0) sums to 15 but two subscales cannot both win all five of
their comparisons, since they meet each other).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

# Bump when the scoring formula or its rounding changes; stored beside every score.
SCORING_VERSION = 1

SUBSCALES: tuple[str, ...] = ("mental", "physical", "temporal", "performance", "effort", "frustration")

LABELS: dict[str, str] = {
    "mental": "Mental Demand",
    "physical": "Physical Demand",
    "temporal": "Temporal Demand",
    "performance": "Performance",
    "effort": "Effort",
    "frustration": "Frustration",
}

# (left anchor at 0, right anchor at 100). Performance runs Good -> Poor on purpose.
ANCHORS: dict[str, tuple[str, str]] = {
    "mental": ("Very Low", "Very High"),
    "physical": ("Very Low", "Very High"),
    "temporal": ("Very Low", "Very High"),
    "performance": ("Good", "Poor"),
    "effort": ("Very Low", "Very High"),
    "frustration": ("Very Low", "Very High"),
}

RATING_MIN = 0
RATING_MAX = 100
RATING_STEP = 5

# The 15 unordered pairs in a fixed canonical order (the order of SUBSCALES).
PAIRS: tuple[tuple[str, str], ...] = tuple(itertools.combinations(SUBSCALES, 2))
N_PAIRS = len(PAIRS)  # 15
WEIGHT_SUM = N_PAIRS


class TlxError(ValueError):
    """A TLX input that cannot be scored; the message names the subscale or pair at fault."""


@dataclass(frozen=True)
class TlxScore:
    """Scores of one TLX administration, with the version of the formula that made them."""

    raw: float
    weighted: float | None
    weights: Mapping[str, int] | None
    version: int = SCORING_VERSION


def _as_int(value: object, what: str) -> int:
    """Accept ints and integral floats (a CSV round trip gives 35.0); reject bools and others."""
    if isinstance(value, bool):
        raise TlxError(f"{what}: expected a number, got {value!r}")
    if isinstance(value, int):
        return value
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        return int(value)
    raise TlxError(f"{what}: expected an integer, got {value!r}")


def validate_ratings(ratings: Mapping[str, object]) -> dict[str, int]:
    """Return the six ratings as ints in SUBSCALES order, or raise naming the bad subscale."""
    unknown = sorted(set(ratings) - set(SUBSCALES))
    if unknown:
        raise TlxError(f"unknown subscale(s) {unknown}; expected {list(SUBSCALES)}")
    missing = [s for s in SUBSCALES if s not in ratings]
    if missing:
        raise TlxError(f"missing rating(s) for {missing}")
    out: dict[str, int] = {}
    for s in SUBSCALES:
        r = _as_int(ratings[s], f"rating {s!r}")
        if not RATING_MIN <= r <= RATING_MAX:
            raise TlxError(f"rating {s!r} = {r} is outside {RATING_MIN}..{RATING_MAX}")
        if r % RATING_STEP:
            raise TlxError(f"rating {s!r} = {r} is not a multiple of {RATING_STEP}")
        out[s] = r
    return out


def _pair_key(a: str, b: str) -> tuple[str, str]:
    """The canonical (SUBSCALES-ordered) form of an unordered pair."""
    for s in (a, b):
        if s not in SUBSCALES:
            raise TlxError(f"pair ({a!r}, {b!r}): unknown subscale {s!r}")
    if a == b:
        raise TlxError(f"pair ({a!r}, {b!r}) compares a subscale with itself")
    return (a, b) if SUBSCALES.index(a) < SUBSCALES.index(b) else (b, a)


def weights_from_choices(choices: Iterable[tuple[str, str, str]]) -> dict[str, int]:
    """Tally the 15 pairwise picks, given as (subscale shown first, subscale shown second, pick).

    Each pair must appear exactly once (in either left/right order) and the pick must be one of
    the two; the result always satisfies `validate_weights`.
    """
    seen: dict[tuple[str, str], str] = {}
    for i, item in enumerate(choices):
        try:
            a, b, pick = item
        except (TypeError, ValueError):
            raise TlxError(f"choice #{i + 1}: expected (first, second, pick), got {item!r}") from None
        key = _pair_key(a, b)
        if pick not in key:
            raise TlxError(f"choice #{i + 1} ({a!r} vs {b!r}): pick {pick!r} is not one of the pair")
        if key in seen:
            raise TlxError(f"choice #{i + 1}: pair {key} answered twice")
        seen[key] = pick
    missing = [p for p in PAIRS if p not in seen]
    if missing:
        raise TlxError(f"{len(missing)} of {N_PAIRS} pairs unanswered, e.g. {missing[0]}")
    weights = {s: 0 for s in SUBSCALES}
    for pick in seen.values():
        weights[pick] += 1
    return weights


def validate_weights(weights: Mapping[str, object]) -> dict[str, int]:
    """Return the six weights as ints, or raise if no set of 15 pairwise picks gives them."""
    unknown = sorted(set(weights) - set(SUBSCALES))
    if unknown:
        raise TlxError(f"unknown subscale(s) in weights {unknown}")
    missing = [s for s in SUBSCALES if s not in weights]
    if missing:
        raise TlxError(f"missing weight(s) for {missing}")
    out = {s: _as_int(weights[s], f"weight {s!r}") for s in SUBSCALES}
    for s, w in out.items():
        if not 0 <= w <= len(SUBSCALES) - 1:
            raise TlxError(f"weight {s!r} = {w} is outside 0..{len(SUBSCALES) - 1}")
    total = sum(out.values())
    if total != WEIGHT_SUM:
        raise TlxError(f"weights sum to {total}, expected {WEIGHT_SUM}")
    # Landau: the k smallest scores must together cover the C(k, 2) games those k play among themselves.
    running = 0
    for k, w in enumerate(sorted(out.values()), start=1):
        running += w
        if running < k * (k - 1) // 2:
            raise TlxError(
                f"weights {out} cannot come from 15 pairwise picks: the {k} lowest sum to "
                f"{running} but meet each other in {k * (k - 1) // 2} pairs"
            )
    return out


def raw_tlx(ratings: Mapping[str, object]) -> float:
    """RTLX: the unweighted mean of the six ratings (0-100)."""
    r = validate_ratings(ratings)
    return sum(r.values()) / len(SUBSCALES)


def weighted_tlx(ratings: Mapping[str, object], weights: Mapping[str, object]) -> float:
    """Weighted TLX: sum(rating * weight) / 15 (0-100)."""
    r = validate_ratings(ratings)
    w = validate_weights(weights)
    return sum(r[s] * w[s] for s in SUBSCALES) / WEIGHT_SUM


def score(ratings: Mapping[str, object], weights: Mapping[str, object] | None = None) -> TlxScore:
    """Raw score always; weighted score and weights when the pairwise weights are given."""
    raw = raw_tlx(ratings)
    if weights is None:
        return TlxScore(raw=raw, weighted=None, weights=None)
    w = validate_weights(weights)
    return TlxScore(raw=raw, weighted=weighted_tlx(ratings, w), weights=w)
