"""Counting, ranking, listing and sampling of valid task sets, checked against brute force."""

from __future__ import annotations

import itertools
import math
from collections import Counter
from fractions import Fraction
from importlib import resources

import numpy as np
import pytest
from scipy.stats import chisquare

from task_sets import (
    SpecError,
    TaskSpec,
    count_valid_sets,
    default_spec,
    enumerate_valid_sets,
    is_valid_set,
    load_spec,
    load_spec_from_mapping,
    rank,
    sample_rank,
    sample_valid_set,
    uniform_below,
    unrank,
    waypoints,
)
from task_sets.generate import render_csv


def brute_force(spec: TaskSpec) -> list[tuple[str, ...]]:
    """All valid orderings by itertools.permutations and exact Fraction arithmetic, in rank order."""
    ws = spec.workspace
    valid = []
    for order in itertools.permutations(range(len(spec.tasks))):
        x = y = yaw = Fraction(0)
        ok = True
        for i in order:
            t = spec.tasks[i]
            x, y, yaw = x + t.dx, y + t.dy, yaw + t.dyaw
            if abs(x) > ws.half_extent_x or abs(y) > ws.half_extent_y or (
                    ws.half_extent_yaw is not None and abs(yaw) > ws.half_extent_yaw):
                ok = False
                break
        if ok and spec.end_at_start and (x, y, yaw) != (0, 0, 0):
            ok = False
        if ok:
            valid.append(tuple(spec.tasks[i].name for i in order))  # permutations() is lexicographic
    return valid


def spec(tasks, hx, hy, hyaw=None, end_at_start=False) -> TaskSpec:
    workspace = {"half_extent_x": hx, "half_extent_y": hy}
    if hyaw is not None:
        workspace["half_extent_yaw"] = hyaw
    return load_spec_from_mapping({"tasks": tasks, "workspace": workspace, "end_at_start": end_at_start})


def move(name, dx, dy, dyaw=0):
    return {"name": name, "dx": dx, "dy": dy, "dyaw": dyaw}


SMALL_SPECS = {
    "four-mixed-end": spec(["t_x+", "t_x-", "t_xy++", "t_xy--"], 1, 1, end_at_start=True),
    "five-tight": spec([move("a", 1, 0), move("b", -1, 0), move("c", 0, 0.5), move("d", 0, -0.5),
                        move("e", 0.5, 0.5)], 1, 0.5),
    "three-open": spec(["t_x+", "t_xy++", "t_xy--"], 1, 1),
    "six-paper-tall": spec(["t_x+", "t_x-", "t_y+", "t_y-", "t_xy++", "t_xy--"], 1, 2),
    "six-paper-wide": spec(["t_xy++", "t_x-", "t_y-", "t_xy+-", "t_x+", "t_xy-+"], 2, 1),
    "five-decimal": spec([move("a", 0.1, 0), move("b", 0.2, 0.1), move("c", -0.3, 0.2),
                          move("d", 0.25, -0.3), move("e", -0.05, 0.1)], 0.3, 0.2),
    "six-yaw": spec(["t_x+", "t_x-", "t_y+", move("r+", 0, 0, 90), move("r-", 0, 0, -90),
                     move("xr", 1, 0, 45)], 1, 1, hyaw=90),
    "six-yaw-end": spec(["t_x+", "t_x-", move("r+90", 0, 0, 90), move("r-90", 0, 0, -90),
                         move("r+180", 0, 0, 180), move("r-180", 0, 0, -180)], 1, 1, hyaw=180,
                        end_at_start=True),
    "yaw-unbounded-end": spec(["t_y+", "t_y-", move("r+", 0, 0, 30), move("r-", 0, 0, -30),
                               move("yr+", 0, 1, 15), move("yr-", 0, -1, -15)], 1, 1, end_at_start=True),
    "none-valid": spec([move("a", 1, 0), move("b", 0.9, 0)], 1, 1),
}


@pytest.fixture(scope="module")
def paper() -> TaskSpec:
    return default_spec()


@pytest.fixture(scope="module")
def paper_brute(paper) -> list[tuple[str, ...]]:
    return brute_force(paper)


def test_paper_figure_40320_orderings_5664_valid(paper, paper_brute):
    assert math.factorial(len(paper.tasks)) == 40_320
    assert len(paper_brute) == 5_664
    assert count_valid_sets(paper) == 5_664


def test_paper_enumeration_is_the_brute_force_list_in_rank_order(paper, paper_brute):
    assert list(enumerate_valid_sets(paper)) == paper_brute


def test_paper_rank_unrank_bijection_over_all_5664(paper, paper_brute):
    for r, task_set in enumerate(paper_brute):
        assert unrank(paper, r) == task_set
        assert rank(paper, task_set) == r
        assert rank(paper, unrank(paper, r)) == r


def test_paper_end_at_start_does_not_change_the_count(paper):
    # The eight tasks sum to zero, so the end rule is implied for the paper.
    open_end = TaskSpec(paper.tasks, paper.workspace, end_at_start=False)
    assert count_valid_sets(open_end) == count_valid_sets(paper) == 5_664


def test_every_valid_paper_set_stays_on_the_3x3_grid(paper, paper_brute):
    grid = {(Fraction(x), Fraction(y)) for x in (-1, 0, 1) for y in (-1, 0, 1)}
    for task_set in paper_brute[::97]:
        poses = waypoints(paper, task_set)
        assert poses[0].x == poses[0].y == 0 and poses[-1].x == poses[-1].y == 0
        assert {(p.x, p.y) for p in poses} <= grid


@pytest.mark.parametrize("name", sorted(SMALL_SPECS))
def test_small_vocabularies_match_brute_force(name):
    s = SMALL_SPECS[name]
    expected = brute_force(s)
    assert count_valid_sets(s) == len(expected)
    assert list(enumerate_valid_sets(s)) == expected
    for r, task_set in enumerate(expected):
        assert unrank(s, r) == task_set
        assert rank(s, task_set) == r
        assert is_valid_set(s, task_set)
    invalid = [p for p in itertools.permutations(s.task_names) if p not in set(expected)]
    for task_set in invalid:
        assert not is_valid_set(s, task_set)
        with pytest.raises(ValueError, match="not a valid set"):
            rank(s, task_set)


@pytest.mark.parametrize("threshold", [0, 3, 50])
def test_lazy_walk_and_shared_suffixes_agree(monkeypatch, paper, paper_brute, threshold):
    # Listing switches from a lazy walk to shared suffix lists at a subtree size; every
    # switch point must give the same list.
    from task_sets import valid_sets

    monkeypatch.setattr(valid_sets, "_MATERIALISE", threshold)
    assert list(enumerate_valid_sets(paper)) == paper_brute
    for s in SMALL_SPECS.values():
        assert list(enumerate_valid_sets(s)) == brute_force(s)


def test_twelve_task_listing_starts_in_rank_order():
    twelve = load_spec(resources.files("task_sets") / "paper_plus_rotations.yaml")
    first = list(itertools.islice(enumerate_valid_sets(twelve), 3_000))
    assert first == [unrank(twelve, r) for r in range(3_000)]


def test_small_specs_cover_interesting_cases():
    counts = {name: count_valid_sets(s) for name, s in SMALL_SPECS.items()}
    assert counts["none-valid"] == 0
    assert all(0 < counts[n] < math.factorial(len(SMALL_SPECS[n].tasks)) for n in counts if n != "none-valid")


def test_exact_arithmetic_keeps_decimal_boundaries():
    # In floats 0.1 + 0.2 > 0.3, which would wrongly reject every set that ends at x = 0.3.
    s = spec([move("a", 0.1, 0), move("b", 0.2, 0)], 0.3, 0.3)
    assert 0.1 + 0.2 > 0.3
    assert count_valid_sets(s) == 2
    assert waypoints(s, ("a", "b"))[-1].x == Fraction(3, 10)


def test_twelve_task_count_factorises_into_independent_axes():
    # Translations and in-place rotations constrain disjoint axes, so the count is
    # (valid translation orders) x (valid rotation orders) x (ways to interleave them).
    twelve = load_spec(resources.files("task_sets") / "paper_plus_rotations.yaml")
    assert len(twelve.tasks) == 12 and math.factorial(12) == 479_001_600
    rotations = [t for t in twelve.tasks if t.dyaw != 0]
    rotation_orders = sum(
        1 for order in itertools.permutations(rotations)
        if all(abs(sum(t.dyaw for t in order[:k])) <= twelve.workspace.half_extent_yaw for k in range(1, 5))
        and sum(t.dyaw for t in order) == 0)
    assert count_valid_sets(twelve) == 5_664 * rotation_orders * math.comb(12, 4)
    assert count_valid_sets(twelve) == 44_858_880


def test_twelve_task_rank_unrank_round_trip_at_spread_ranks():
    twelve = load_spec(resources.files("task_sets") / "paper_plus_rotations.yaml")
    total = count_valid_sets(twelve)
    ranks = [0, 1, total // 3, total // 2, total - 2, total - 1]
    as_indices = []
    for r in ranks:
        task_set = unrank(twelve, r)
        assert is_valid_set(twelve, task_set)
        assert rank(twelve, task_set) == r
        as_indices.append([twelve.task_names.index(name) for name in task_set])
    assert as_indices == sorted(as_indices)  # rank order is lexicographic in vocabulary order


def test_rank_and_unrank_reject_bad_input(paper):
    with pytest.raises(ValueError, match="0..5663"):
        unrank(paper, 5_664)
    with pytest.raises(ValueError, match="0..5663"):
        unrank(paper, -1)
    with pytest.raises(ValueError):
        unrank(paper, True)
    with pytest.raises(ValueError, match="unknown task 't_z\\+'"):
        rank(paper, ("t_z+",) + paper.task_names[1:])
    with pytest.raises(ValueError, match="more than once"):
        rank(paper, ("t_x+", "t_x+") + paper.task_names[2:])
    with pytest.raises(ValueError, match="missing"):
        rank(paper, paper.task_names[:-1])
    with pytest.raises(ValueError, match="not one string"):
        rank(paper, "t_x+")
    # t_x+ then t_xy++ reaches (2, 1): the message names the task and the pose.
    with pytest.raises(ValueError, match=r"after task 2 \(t_xy\+\+\) the CMO is at \(2, 1\)"):
        rank(paper, ("t_x+", "t_xy++", "t_x-", "t_y+", "t_y-", "t_xy--", "t_xy+-", "t_xy-+"))


@pytest.mark.parametrize("name", ["four-mixed-end", "six-yaw-end", "yaw-unbounded-end"])
def test_end_rule_is_implied_once_the_tasks_sum_to_zero(name):
    # The last pose is the sum of all tasks in any order: the spec check decides the end rule.
    s = SMALL_SPECS[name]
    assert s.end_at_start
    assert count_valid_sets(TaskSpec(s.tasks, s.workspace, end_at_start=False)) == count_valid_sets(s)
    with pytest.raises(SpecError, match="end_at_start"):
        spec(["t_x+", "t_y+"], 1, 1, end_at_start=True)


def test_empty_result_spec_behaves():
    s = SMALL_SPECS["none-valid"]
    assert list(enumerate_valid_sets(s)) == []
    with pytest.raises(ValueError):
        unrank(s, 0)
    with pytest.raises(ValueError, match="no valid set"):
        sample_valid_set(s, 1)


def test_shipped_csv_is_regenerated_byte_for_byte(paper):
    shipped = (resources.files("task_sets") / "paper_valid_sets.csv").read_bytes()
    assert render_csv(paper).encode("utf-8") == shipped
    lines = shipped.decode().splitlines()
    assert lines[0] == "rank,task_1,task_2,task_3,task_4,task_5,task_6,task_7,task_8"
    assert len(lines) == 1 + 5_664
    assert lines[1] == "0,t_x+,t_x-,t_y+,t_y-,t_xy++,t_xy--,t_xy+-,t_xy-+"


# --- sampling -----------------------------------------------------------------------------


class CountingSource:
    """Raw words 0, 1, 2, ... : feeds uniform_below every bit pattern exactly once."""

    def __init__(self) -> None:
        self.next = 0

    def random_raw(self, size: int) -> np.ndarray:
        words = np.arange(self.next, self.next + size, dtype=np.uint64)
        self.next += size
        return words


@pytest.mark.parametrize("n", list(range(1, 40)) + [64, 100, 255, 256, 257, 1000])
def test_uniform_below_maps_all_bit_patterns_onto_each_value_once(n):
    # Fed the patterns 0, 1, 2, ... in turn, the first n calls accept 0..n-1 in order and the
    # next call rejects every remaining pattern below 2^bits: each value has exactly one pattern.
    source = CountingSource()
    bits = (n - 1).bit_length()
    assert [uniform_below(n, source) for _ in range(n)] == list(range(n))
    assert source.next == (n if bits else 0)
    if bits:
        assert uniform_below(n, source) == 0
        assert source.next == (1 << bits) + 1


def test_uniform_below_joins_words_for_ranges_beyond_64_bits():
    class Scripted:
        def __init__(self, words):
            self.words = list(words)

        def random_raw(self, size):
            out, self.words = self.words[:size], self.words[size:]
            return np.array(out, dtype=np.uint64)

    n = (1 << 70) + 5
    # first try: hi word has bit 70 set -> value >= n is rejected; second try accepted
    value = uniform_below(n, Scripted([(1 << 6) | 1, 0, 3, 7]))
    assert value == (3 << 64) | 7
    assert uniform_below(n, Scripted([1 << 6, 4])) == (1 << 70) | 4


def test_uniform_below_rejects_empty_range():
    with pytest.raises(ValueError):
        uniform_below(0, CountingSource())


def test_sampling_is_uniform_over_valid_sets():
    s = SMALL_SPECS["five-tight"]
    valid = brute_force(s)
    n = len(valid)
    source = np.random.PCG64(np.random.SeedSequence(20_240_601))
    draws = Counter(sample_valid_set(s, np.random.Generator(source)) for _ in range(300 * n))
    assert set(draws) == set(valid)
    assert chisquare([draws[v] for v in valid]).pvalue > 1e-3


def test_paper_sampling_frequencies_are_flat():
    paper = default_spec()
    rng = np.random.default_rng(7)
    draws = Counter(sample_rank(paper, rng) for _ in range(28_320))
    assert min(draws) >= 0 and max(draws) < 5_664
    # 5 draws expected per rank; compare in 59 bins of 96 ranks (480 expected each).
    bins = Counter(r // 96 for r in draws.elements())
    assert chisquare([bins[b] for b in range(59)]).pvalue > 1e-3


def test_sampling_is_reproducible_from_a_seed(paper):
    assert sample_valid_set(paper, 12) == sample_valid_set(paper, 12)
    assert len({sample_rank(paper, seed) for seed in range(50)}) > 40
    assert is_valid_set(paper, sample_valid_set(paper, np.random.SeedSequence(3)))
    with pytest.raises(ValueError):
        sample_rank(paper, -1)
    with pytest.raises(TypeError):
        sample_rank(paper, True)
