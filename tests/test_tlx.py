"""NASA-TLX scoring against hand-worked examples and the exhaustive set of pairwise outcomes."""

from __future__ import annotations

import itertools

import pytest

from experiment_server import tlx
from experiment_server.tlx import PAIRS, SUBSCALES, TlxError


def picks_from_order(order: list[str]) -> list[tuple[str, str, str]]:
    """The 15 picks of a participant who always prefers the subscale earlier in `order`."""
    return [(a, b, a if order.index(a) < order.index(b) else b) for a, b in PAIRS]


# Worked example 1 (computed by hand):
# ratings  MD 70, PD 20, TD 55, P 35, E 60, F 25
# a participant ranking E > MD > TD > P > F > PD picks E 5 times, MD 4, TD 3, P 2, F 1, PD 0.
# raw      = (70 + 20 + 55 + 35 + 60 + 25) / 6 = 265 / 6 = 44.1666...
# weighted = (70*4 + 20*0 + 55*3 + 35*2 + 60*5 + 25*1) / 15 = (280 + 0 + 165 + 70 + 300 + 25) / 15
#          = 840 / 15 = 56.0
EX1_RATINGS = {"mental": 70, "physical": 20, "temporal": 55, "performance": 35, "effort": 60, "frustration": 25}
EX1_ORDER = ["effort", "mental", "temporal", "performance", "frustration", "physical"]

# Worked example 2, a physically heavy task in the style of Hart & Staveland's examples
# (computed by hand): ratings MD 30, PD 85, TD 50, P 20, E 80, F 40; the participant's picks:
#   MD-PD: PD   MD-TD: TD   MD-P: MD    MD-E: E    MD-F: F
#   PD-TD: PD   PD-P: PD    PD-E: PD    PD-F: PD
#   TD-P: TD    TD-E: E     TD-F: TD
#   P-E: E      P-F: F
#   E-F: E
# weights  MD 1, PD 5, TD 3, P 0, E 4, F 2 (sum 15)
# raw      = (30 + 85 + 50 + 20 + 80 + 40) / 6 = 305 / 6 = 50.8333...
# weighted = (30*1 + 85*5 + 50*3 + 20*0 + 80*4 + 40*2) / 15 = (30 + 425 + 150 + 0 + 320 + 80) / 15
#          = 1005 / 15 = 67.0
EX2_RATINGS = {"mental": 30, "physical": 85, "temporal": 50, "performance": 20, "effort": 80, "frustration": 40}
EX2_PICKS = [
    ("mental", "physical", "physical"),
    ("mental", "temporal", "temporal"),
    ("mental", "performance", "mental"),
    ("mental", "effort", "effort"),
    ("mental", "frustration", "frustration"),
    ("physical", "temporal", "physical"),
    ("physical", "performance", "physical"),
    ("physical", "effort", "physical"),
    ("physical", "frustration", "physical"),
    ("temporal", "performance", "temporal"),
    ("temporal", "effort", "effort"),
    ("temporal", "frustration", "temporal"),
    ("performance", "effort", "effort"),
    ("performance", "frustration", "frustration"),
    ("effort", "frustration", "effort"),
]


def test_vocabulary_matches_the_definition():
    assert len(SUBSCALES) == 6 and len(PAIRS) == 15 == tlx.WEIGHT_SUM
    assert len({frozenset(p) for p in PAIRS}) == 15
    assert tlx.ANCHORS["performance"] == ("Good", "Poor")
    assert tlx.LABELS["mental"] == "Mental Demand"


def test_worked_example_1():
    weights = tlx.weights_from_choices(picks_from_order(EX1_ORDER))
    assert weights == {"mental": 4, "physical": 0, "temporal": 3, "performance": 2, "effort": 5, "frustration": 1}
    assert tlx.raw_tlx(EX1_RATINGS) == pytest.approx(265 / 6)
    assert tlx.weighted_tlx(EX1_RATINGS, weights) == pytest.approx(56.0)
    s = tlx.score(EX1_RATINGS, weights)
    assert (s.raw, s.weighted, s.version) == (pytest.approx(44.1666667), pytest.approx(56.0), tlx.SCORING_VERSION)


def test_worked_example_2_with_left_right_order_swapped():
    # The same picks presented with the pair shown the other way round must tally the same.
    swapped = [(b, a, pick) for a, b, pick in EX2_PICKS]
    for picks in (EX2_PICKS, swapped):
        weights = tlx.weights_from_choices(picks)
        assert weights == {"mental": 1, "physical": 5, "temporal": 3, "performance": 0, "effort": 4, "frustration": 2}
        assert tlx.weighted_tlx(EX2_RATINGS, weights) == pytest.approx(67.0)
    assert tlx.raw_tlx(EX2_RATINGS) == pytest.approx(305 / 6)


def test_raw_only_and_extremes():
    s = tlx.score({k: 0 for k in SUBSCALES})
    assert s.raw == 0 and s.weighted is None and s.weights is None
    top = {k: 100 for k in SUBSCALES}
    w = tlx.weights_from_choices(picks_from_order(list(SUBSCALES)))
    assert tlx.score(top, w).weighted == pytest.approx(100.0)
    # Integral floats (as read back from a CSV) are accepted.
    assert tlx.raw_tlx({k: 35.0 for k in SUBSCALES}) == pytest.approx(35.0)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"mental": 105}, "outside 0..100"),
        ({"mental": -5}, "outside 0..100"),
        ({"temporal": 33}, "not a multiple of 5"),
        ({"effort": 12.5}, "expected an integer"),
        ({"effort": True}, "expected a number"),
        ({"frustration": "40"}, "expected an integer"),
        ({"workload": 10}, "unknown subscale"),
    ],
)
def test_bad_ratings_are_rejected_with_the_subscale_named(change, message):
    ratings = dict(EX1_RATINGS) | change
    with pytest.raises(TlxError, match=message):
        tlx.raw_tlx(ratings)


def test_missing_rating_is_named():
    ratings = dict(EX1_RATINGS)
    del ratings["performance"]
    with pytest.raises(TlxError, match=r"missing rating\(s\) for \['performance'\]"):
        tlx.raw_tlx(ratings)


def test_bad_pairwise_choices():
    good = picks_from_order(EX1_ORDER)
    with pytest.raises(TlxError, match="unanswered"):
        tlx.weights_from_choices(good[:-1])
    with pytest.raises(TlxError, match="answered twice"):
        tlx.weights_from_choices(good + [("physical", "mental", "mental")])
    bad_pick = good[:3] + [(good[3][0], good[3][1], "frustration")] + good[4:]
    with pytest.raises(TlxError, match="not one of the pair"):
        tlx.weights_from_choices(bad_pick)
    with pytest.raises(TlxError, match="itself"):
        tlx.weights_from_choices([("mental", "mental", "mental")])
    with pytest.raises(TlxError, match="unknown subscale 'stress'"):
        tlx.weights_from_choices([("mental", "stress", "mental")])
    with pytest.raises(TlxError, match="expected"):
        tlx.weights_from_choices([("mental", "physical")])


@pytest.mark.parametrize(
    "weights, message",
    [
        ({"mental": 6, "physical": 4, "temporal": 2, "performance": 2, "effort": 1, "frustration": 0}, "outside 0..5"),
        ({"mental": 5, "physical": 4, "temporal": 3, "performance": 2, "effort": 1, "frustration": 1}, "sum to 16"),
        # Sums to 15 but three subscales cannot each win all five comparisons.
        ({"mental": 5, "physical": 5, "temporal": 5, "performance": 0, "effort": 0, "frustration": 0}, "cannot come"),
        ({"mental": 5, "physical": 4, "temporal": 3, "performance": 3}, "missing weight"),
    ],
)
def test_inconsistent_weights_are_rejected(weights, message):
    with pytest.raises(TlxError, match=message):
        tlx.weighted_tlx(EX1_RATINGS, weights)


def test_weight_validation_accepts_exactly_the_tallies_of_some_15_picks():
    """Every one of the 2**15 ways to answer the pairs gives a valid tally, and every vector the
    validator accepts is the tally of at least one of them."""
    reachable = set()
    for bits in range(2**15):
        picks = [(a, b, a if bits >> i & 1 else b) for i, (a, b) in enumerate(PAIRS)]
        w = tlx.weights_from_choices(picks)
        reachable.add(tuple(w[s] for s in SUBSCALES))
    accepted = set()
    for vec in itertools.product(range(6), repeat=6):
        if sum(vec) != 15:
            continue
        try:
            tlx.validate_weights(dict(zip(SUBSCALES, vec, strict=True)))
        except TlxError:
            continue
        accepted.add(vec)
    assert accepted == reachable
    assert len(accepted) < sum(1 for v in itertools.product(range(6), repeat=6) if sum(v) == 15)


def test_the_tlx_prompt_schema_example_shows_the_subscales_the_server_asks() -> None:
    # The example feeds docs/protocol.md and the shared vectors the Unity tests read: it must
    # carry the project's anchors (Performance Good -> Poor), not another tool's.
    from experiment_server.session import TLX_QUESTIONS
    from protocols.schema import message_types

    (example,) = message_types()["tlx_prompt"].examples
    assert example["subscales"] == [
        {"id": s, "label": tlx.LABELS[s], "question": TLX_QUESTIONS[s],
         "anchor_low": tlx.ANCHORS[s][0], "anchor_high": tlx.ANCHORS[s][1]} for s in SUBSCALES]
