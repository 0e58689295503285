"""Benchmark the task-set math: listing, exact counting, and drawing one set.

    .venv/bin/python bench/tasksets.py [--repeats 15] [--draws 2000]

(a) list the paper's valid sets (DP table built from scratch, then the pruned walk) against a
    brute-force `itertools.permutations` filter of all 40,320 orderings, measured in the same run;
(b) count the 12-task vocabulary of task_sets/paper_plus_rotations.yaml (479,001,600 orderings)
    from scratch, against the brute-force filter of (a) as the only brute force that finishes;
(c) draw one uniform random valid set of the paper's spec (seeded PCG64, exact uniform rank,
    unrank; DP table already built), against picking from a pre-listed Python list with NumPy.

Prints median and spread (min-max, and the interquartile range) per measurement and the ratios.
Measurements alternate between the contenders, with the cyclic garbage collector off (as timeit).
"""

from __future__ import annotations

import argparse
import gc
import itertools
import statistics
import sys
import time
from collections.abc import Callable
from importlib import resources
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from task_sets import count_valid_sets, default_spec, enumerate_valid_sets, load_spec, sample_valid_set  # noqa: E402
from task_sets.valid_sets import _table  # noqa: E402  (cleared so every repeat builds the table anew)


def brute_force_paper() -> int:
    """The straightforward filter: every ordering, walk it, keep it if it stays in [-1, 1]^2."""
    moves = [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, -1), (1, -1), (-1, 1)]
    kept = 0
    for order in itertools.permutations(moves):
        x = y = 0
        for dx, dy in order:
            x += dx
            y += dy
            if not (-1 <= x <= 1 and -1 <= y <= 1):
                break
        else:
            kept += 1
    return kept


def timed(fns: list[Callable[[], object]], repeats: int) -> list[list[float]]:
    """Seconds per call of each function, interleaved so a change of machine load hits all alike.

    The cyclic garbage collector is off while timing (as in `timeit`): otherwise a collection
    triggered by one function's garbage lands in whichever call comes next.
    """
    out: list[list[float]] = [[] for _ in fns]
    gc.collect()
    gc.disable()
    try:
        for _ in range(repeats):
            for fn, times in zip(fns, out):
                t0 = time.perf_counter_ns()
                fn()
                times.append((time.perf_counter_ns() - t0) / 1e9)
    finally:
        gc.enable()
    return out


def summary(label: str, seconds: list[float], unit: str = "ms") -> float:
    scale = {"ms": 1e3, "us": 1e6}[unit]
    q1, med, q3 = statistics.quantiles(seconds, n=4) if len(seconds) > 1 else (seconds[0],) * 3
    print(f"  {label:<48} median {med * scale:9.3f} {unit}   IQR {q1 * scale:.3f}-{q3 * scale:.3f}"
          f"   min-max {min(seconds) * scale:.3f}-{max(seconds) * scale:.3f}   (n={len(seconds)})")
    return statistics.median(seconds)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=21)
    parser.add_argument("--draws", type=int, default=2000, help="single draws timed in (c)")
    args = parser.parse_args()
    paper = default_spec()
    twelve = load_spec(resources.files("task_sets") / "paper_plus_rotations.yaml")

    def list_paper() -> None:
        _table.cache_clear()
        assert sum(1 for _ in enumerate_valid_sets(paper)) == 5_664

    def count_twelve() -> None:
        _table.cache_clear()
        assert count_valid_sets(twelve) == 44_858_880

    assert brute_force_paper() == 5_664
    print(f"task sets benchmark (python {sys.version.split()[0]}, numpy {np.__version__})")
    print("(a) list the paper's 5,664 valid sets of 40,320 orderings")
    brute_t, list_t, count_t = timed([brute_force_paper, list_paper, count_twelve], args.repeats)
    brute = summary("brute force: itertools.permutations + filter", brute_t)
    ours = summary("task_sets: DP table + shared-suffix listing", list_t)
    print(f"  ratio brute force / task_sets = {brute / ours:.1f}x")

    print("(b) count the 12-task vocabulary (479,001,600 orderings; 44,858,880 valid)")
    twelve_s = summary("task_sets: count_valid_sets from scratch", count_t)
    print(f"  ratio brute force of the 8-task paper vocabulary (a) / 12-task DP count = {brute / twelve_s:.1f}x"
          f"   (brute force of 12 tasks would be ~{brute * 11880 / 60:.0f} min at (a)'s rate)")

    print("(c) draw one uniform random valid set (paper spec, table built)")
    count_valid_sets(paper)
    listed = list(enumerate_valid_sets(paper))
    seeds = iter(range(10**9))
    rng_seeds = iter(range(10**9))
    ours_t, base_t = timed([lambda: sample_valid_set(paper, next(seeds)),
                            lambda: listed[np.random.default_rng(next(rng_seeds)).integers(len(listed))]],
                           args.draws)
    ours_draw = summary("task_sets: sample_valid_set(spec, seed)", ours_t, unit="us")
    base_draw = summary("baseline: default_rng(seed), pick from a list", base_t, unit="us")
    print(f"  ratio task_sets / pre-listed pick = {ours_draw / base_draw:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
