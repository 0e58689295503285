"""protocols.records.fast_init: a frozen dataclass that is built faster and behaves the same."""

from __future__ import annotations

import dataclasses
import pickle
from dataclasses import InitVar, dataclass, field

import pytest

from protocols.records import fast_init


@fast_init
@dataclass(frozen=True, slots=True)
class Sample:
    """A module-level record (pickle finds classes by name)."""

    t_ns: int
    faults: tuple[str, ...] = ()


def _record_classes() -> tuple[type, type]:
    """The same record twice: with dataclasses' own __init__, and with fast_init's."""

    def body() -> type:
        @dataclass(frozen=True, slots=True)
        class Reading:
            t_ns: int
            values: tuple[float, ...] = (0.0, 0.0)
            faults: list[str] = field(default_factory=list)
            source: str = field(default="", kw_only=True)

            def __post_init__(self) -> None:
                if self.t_ns < 0:
                    raise ValueError("t_ns must be >= 0")

        return Reading

    return body(), fast_init(body())


def test_same_construction_defaults_factories_and_validation() -> None:
    plain, fast = _record_classes()
    for args, kwargs in [((1,), {}), ((2, (1.5, -2.0)), {}), ((3, (), ["stale"]), {"source": "axis 1"}),
                         ((), {"t_ns": 4, "faults": ["x"]})]:
        a, b = plain(*args, **kwargs), fast(*args, **kwargs)
        assert repr(a).replace(plain.__qualname__, "R") == repr(b).replace(fast.__qualname__, "R")
        assert dataclasses.astuple(a) == dataclasses.astuple(b)
    assert fast(1).faults is not fast(1).faults  # a fresh list per record, as default_factory gives
    for bad in [lambda c: c(-1), lambda c: c(), lambda c: c(1, (), [], "positional source")]:
        with pytest.raises((ValueError, TypeError)):
            bad(plain)
        with pytest.raises((ValueError, TypeError)):
            bad(fast)


def test_still_frozen_comparable_replaceable_and_picklable() -> None:
    _, fast = _record_classes()
    r = fast(5, (1.0,), source="s")
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.t_ns = 6  # type: ignore[misc]
    assert r == fast(5, (1.0,), source="s") and r != fast(6, (1.0,), source="s")
    assert dataclasses.replace(r, t_ns=7) == fast(7, (1.0,), source="s")
    sample = Sample(3, ("stale",))
    assert pickle.loads(pickle.dumps(sample)) == sample


def test_refuses_what_it_cannot_build() -> None:
    @dataclass(frozen=True)
    class NoSlots:
        a: int

    @dataclass(slots=True)
    class Mutable:
        a: int

    @dataclass(frozen=True, slots=True)
    class WithInitVar:
        a: int
        scale: InitVar[float] = 1.0

    @dataclass(frozen=True, slots=True)
    class NotInInit:
        a: int
        b: int = field(default=0, init=False)

    for cls in (NoSlots, Mutable, WithInitVar, NotInInit):
        with pytest.raises(TypeError, match="fast_init"):
            fast_init(cls)
