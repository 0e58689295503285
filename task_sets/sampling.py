"""Uniform random valid sets, drawn as a uniform rank and unranked.

Why not ``Generator.integers``: NumPy promises stable streams for its bit
generators (PCG64 here) and for ``SeedSequence``, but not for ``Generator``
methods. Drawing the integer ourselves from raw 64-bit words (rejection
sampling on the lowest bit-length bits) keeps every seeded draw reproducible
across NumPy versions, and is exactly uniform for any size of range.
"""

from __future__ import annotations

from typing import Protocol, TypeAlias

import numpy as np

from task_sets.spec import TaskSpec
from task_sets.valid_sets import TaskSet, count_valid_sets, unrank

__all__ = ["RawSource", "Seed", "bit_source", "sample_rank", "sample_valid_set", "uniform_below"]


class RawSource(Protocol):
    """Anything that yields raw unsigned 64-bit words, as NumPy bit generators do."""

    def random_raw(self, size: int) -> np.ndarray: ...


# What the sampling functions accept as a source of randomness.
Seed: TypeAlias = int | np.random.SeedSequence | np.random.Generator | RawSource


def bit_source(rng_or_seed: Seed) -> RawSource:
    """A raw word source: an int or SeedSequence seeds PCG64; a Generator lends its bit generator."""
    if isinstance(rng_or_seed, bool):
        raise TypeError("a seed must be an integer, not a bool")
    if isinstance(rng_or_seed, int):
        if rng_or_seed < 0:
            raise ValueError(f"a seed must be a non-negative integer, got {rng_or_seed}")
        return np.random.PCG64(np.random.SeedSequence(rng_or_seed))
    if isinstance(rng_or_seed, np.random.SeedSequence):
        return np.random.PCG64(rng_or_seed)
    if isinstance(rng_or_seed, np.random.Generator):
        return rng_or_seed.bit_generator
    if hasattr(rng_or_seed, "random_raw"):
        return rng_or_seed
    raise TypeError(f"expected a seed, SeedSequence, Generator or bit generator, got {type(rng_or_seed).__name__}")


def uniform_below(n: int, source: RawSource) -> int:
    """A uniform integer in 0..n-1 from raw words (n = 1 consumes nothing)."""
    if n <= 0:
        raise ValueError(f"cannot draw from an empty range (n = {n})")
    bits = (n - 1).bit_length()
    if bits == 0:
        return 0
    words = -(-bits // 64)
    mask = (1 << bits) - 1
    while True:  # each try is accepted with probability n / 2^bits > 1/2
        value = 0
        for word in source.random_raw(words):
            value = value << 64 | int(word)
        value &= mask
        if value < n:
            return value


def sample_rank(spec: TaskSpec, rng_or_seed: Seed) -> int:
    """A uniform rank among the spec's valid sets."""
    total = count_valid_sets(spec)
    if total == 0:
        raise ValueError("this spec has no valid set to draw")
    return uniform_below(total, bit_source(rng_or_seed))


def sample_valid_set(spec: TaskSpec, rng_or_seed: Seed) -> TaskSet:
    """A valid set drawn uniformly at random (every valid set equally likely)."""
    return unrank(spec, sample_rank(spec, rng_or_seed))
