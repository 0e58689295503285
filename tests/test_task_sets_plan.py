"""Participant plans (seeding, distinctness, no reuse) and counterbalanced condition orders."""

from __future__ import annotations

import hashlib
import json
from collections import Counter

import numpy as np
import pytest
from scipy.stats import chisquare

from task_sets import (
    ParticipantPlan,
    PlanError,
    balanced_latin_square,
    condition_order,
    count_valid_sets,
    default_spec,
    is_valid_set,
    load_spec_from_mapping,
    participant_seed,
    participants_for_full_balance,
    plan_for_participant,
    spec_digest,
    unrank,
)


@pytest.fixture(scope="module")
def paper():
    return default_spec()


@pytest.fixture(scope="module")
def small():
    # Four tasks in a tight region: 16 valid sets, so exhaustion and uniformity are testable.
    s = load_spec_from_mapping({"tasks": ["t_x+", "t_x-", "t_xy++", "t_xy--"],
                                "workspace": {"half_extent_x": 1, "half_extent_y": 1}})
    assert count_valid_sets(s) == 16
    return s


def test_plan_is_sixteen_distinct_valid_sets(paper):
    plan = plan_for_participant(paper, 2024, "P01")
    assert len(plan.sets) == 16
    assert len(set(plan.ranks)) == 16
    assert [s.index for s in plan.sets] == list(range(1, 17))
    for s in plan.sets:
        assert s.tasks == unrank(paper, s.rank)
        assert is_valid_set(paper, s.tasks)
        assert s.condition is None
    assert plan.n_valid == 5_664 and plan.spec_digest == spec_digest(paper)


def test_plan_is_reproducible_from_study_seed_and_id_alone(paper):
    a = plan_for_participant(paper, 2024, "P01")
    assert plan_for_participant(default_spec(), 2024, "P01") == a
    assert plan_for_participant(paper, 2024, "P02").ranks != a.ranks
    assert plan_for_participant(paper, 2025, "P01").ranks != a.ranks
    assert plan_for_participant(paper, 2024, "P01", n_sets=5).ranks == a.ranks[:5]


def test_seed_rule_is_the_documented_one(paper):
    h = int.from_bytes(hashlib.sha256(b"P01").digest(), "big")
    words = np.random.SeedSequence([2024, h]).generate_state(2, np.uint64)
    expected = int(words[0]) << 64 | int(words[1])
    plan = plan_for_participant(paper, 2024, "P01")
    assert participant_seed(2024, "P01") == expected == plan.seed
    # The recorded seed alone regenerates the draws: PCG64 on spawn_key (0,), rejection sampling.
    source = np.random.PCG64(np.random.SeedSequence(plan.seed, spawn_key=(0,)))
    used: list[int] = []
    for planned in plan.sets:
        m = 5_664 - len(used)
        bits = (m - 1).bit_length()
        while True:
            u = int(source.random_raw(1)[0]) & ((1 << bits) - 1)
            if u < m:
                break
        r = u
        for x in sorted(used):
            r += x <= r
        used.append(r)
        assert planned.rank == r


def test_golden_plan_pins_the_streams_across_versions(paper):
    # A change detector: if NumPy's SeedSequence or PCG64 output ever changed, stored study
    # seeds would silently give other sets. These values come from this implementation.
    plan = plan_for_participant(paper, 2024, "P01", n_sets=4)
    assert plan.seed == 301481193400007580786625927097627636761
    assert plan.ranks == (3974, 1771, 1302, 4224)


def test_no_set_reused_across_the_participants_of_a_study(paper):
    used: set[int] = set()
    for k in range(19):
        plan = plan_for_participant(paper, 7, f"P{k:02d}", exclude=used)
        assert not used & set(plan.ranks)
        assert plan.excluded == tuple(sorted(used))
        used |= set(plan.ranks)
    assert len(used) == 19 * 16


def test_exclusion_exhausts_exactly(small):
    first = plan_for_participant(small, 1, "A", n_sets=10)
    rest = plan_for_participant(small, 1, "B", n_sets=6, exclude=first.ranks)
    assert sorted(first.ranks + rest.ranks) == list(range(16))
    with pytest.raises(PlanError, match="only 0 unused valid sets are left"):
        plan_for_participant(small, 1, "C", n_sets=1, exclude=range(16))
    with pytest.raises(PlanError, match="17 are needed"):
        plan_for_participant(small, 1, "C", n_sets=17)
    with pytest.raises(PlanError, match="not a rank"):
        plan_for_participant(small, 1, "C", n_sets=1, exclude=[16])


def test_plan_draws_are_uniform(small):
    # Over many participants, every valid set is equally likely in every position.
    counts = Counter()
    for k in range(2_000):
        counts.update(plan_for_participant(small, 3, f"p{k}", n_sets=4).ranks)
    assert set(counts) == set(range(16))
    assert chisquare([counts[r] for r in range(16)]).pvalue > 1e-3


@pytest.mark.parametrize("bad_id", ["", " P01", "P01 ", 7, None])
def test_participant_id_must_be_a_clean_pseudonym(paper, bad_id):
    with pytest.raises(PlanError, match="participant id"):
        plan_for_participant(paper, 1, bad_id)


@pytest.mark.parametrize("bad_seed", [-1, 1.5, "3", True])
def test_study_seed_must_be_a_non_negative_integer(paper, bad_seed):
    with pytest.raises(PlanError, match="study seed"):
        plan_for_participant(paper, bad_seed, "P01")


@pytest.mark.parametrize("bad_n", [0, -3, 2.0])
def test_number_of_sets_must_be_positive(paper, bad_n):
    with pytest.raises(PlanError, match="number of sets"):
        plan_for_participant(paper, 1, "P01", n_sets=bad_n)


def test_plan_round_trips_through_json(paper):
    plan = plan_for_participant(paper, 11, "P03", conditions=[f"k{i}" for i in range(16)],
                                order="latin", participant_index=5)
    again = ParticipantPlan.from_dict(json.loads(json.dumps(plan.to_dict())))
    assert again == plan
    with pytest.raises(PlanError, match="not a stored plan"):
        ParticipantPlan.from_dict({"participant_id": "P03"})


# --- condition order ----------------------------------------------------------------------


@pytest.mark.parametrize("n", range(1, 17))
def test_balanced_latin_square_properties(n):
    rows = balanced_latin_square(n)
    reps = 1 if n % 2 == 0 or n == 1 else 2
    assert len(rows) == participants_for_full_balance(n) == (n if reps == 1 else 2 * n)
    for row in rows:
        assert sorted(row) == list(range(n))  # each participant meets every condition once
    for position in range(n):  # each condition equally often in each position
        assert Counter(row[position] for row in rows) == {c: reps for c in range(n)}
    adjacent = Counter((row[i], row[i + 1]) for row in rows for i in range(n - 1))
    # Every ordered pair a -> b (a != b) immediately follows equally often: once (even n) or
    # twice over the square and its mirror (odd n).
    assert adjacent == {(a, b): reps for a in range(n) for b in range(n) if a != b}


def test_williams_first_row_and_mirror_rule():
    assert balanced_latin_square(4) == ((0, 1, 3, 2), (1, 2, 0, 3), (2, 3, 1, 0), (3, 0, 2, 1))
    three = balanced_latin_square(3)
    assert three[:3] == ((0, 1, 2), (1, 2, 0), (2, 0, 1))
    assert three[3:] == tuple(row[::-1] for row in three[:3])
    with pytest.raises(ValueError):
        balanced_latin_square(0)


def test_latin_order_cycles_through_participants():
    conditions = ["A", "B", "C", "D", "E"]
    orders = [condition_order(conditions, "latin", participant_index=k) for k in range(20)]
    assert orders[:10] == [tuple(conditions[i] for i in row) for row in balanced_latin_square(5)]
    assert orders[10:] == orders[:10]
    with pytest.raises(ValueError, match="participant index"):
        condition_order(conditions, "latin")


def test_repeated_labels_are_permuted_by_position():
    order = condition_order(["base", "base", "stiff", "soft"], "latin", participant_index=1)
    assert Counter(order) == {"base": 2, "stiff": 1, "soft": 1}


def test_random_and_fixed_orders():
    conditions = [f"c{i}" for i in range(8)]
    seed = np.random.SeedSequence(5)
    a = condition_order(conditions, "random", seed=seed)
    assert a == condition_order(conditions, "random", seed=np.random.SeedSequence(5))
    assert sorted(a) == sorted(conditions)
    distinct = {condition_order(conditions, "random", seed=np.random.SeedSequence(s)) for s in range(30)}
    assert len(distinct) > 25
    assert condition_order(conditions, "fixed") == tuple(conditions)
    with pytest.raises(ValueError, match="needs a seed"):
        condition_order(conditions, "random")
    with pytest.raises(ValueError, match="unknown condition order"):
        condition_order(conditions, "shuffled")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="no conditions"):
        condition_order([], "fixed")


def test_random_order_positions_are_uniform():
    # Fisher-Yates on exact uniform draws: each of 4 conditions lands first equally often.
    firsts = Counter(condition_order("ABCD", "random", seed=np.random.SeedSequence(s))[0] for s in range(4_000))
    assert chisquare([firsts[c] for c in "ABCD"]).pvalue > 1e-3


def test_plan_carries_conditions(paper):
    labels = [f"cond{i}" for i in range(16)]
    latin = plan_for_participant(paper, 9, "P04", conditions=labels, order="latin", participant_index=3)
    row = balanced_latin_square(16)[3]
    assert [s.condition for s in latin.sets] == [labels[i] for i in row]
    assert latin.condition_order == "latin" and latin.participant_index == 3
    # The condition order draws from its own stream: the sets are the same with or without it.
    assert latin.ranks == plan_for_participant(paper, 9, "P04").ranks
    rnd = plan_for_participant(paper, 9, "P04", conditions=labels, order="random")
    assert sorted(s.condition for s in rnd.sets) == sorted(labels)
    assert rnd == plan_for_participant(paper, 9, "P04", conditions=labels, order="random")
    assert rnd.participant_index is None
    fixed = plan_for_participant(paper, 9, "P04", conditions=labels, order="fixed")
    assert [s.condition for s in fixed.sets] == labels
    with pytest.raises(PlanError, match="one per set"):
        plan_for_participant(paper, 9, "P04", conditions=labels[:3])
    with pytest.raises(PlanError, match="participant index"):
        plan_for_participant(paper, 9, "P04", conditions=labels, order="latin")
