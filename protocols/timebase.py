"""One clock for every process of a run: the machine's monotonic clock, optionally sped up.

``Timebase(speed)`` reads ``speed × time.monotonic_ns()``. Every process of a ``--speed N`` run
(gateway, experiment server, headset simulator) builds the same ``Timebase(N)``, so their clocks
advance together and agree on one machine (Linux's monotonic clock is system-wide); the
NTP-style offset estimates still run, and come out near zero. Everything that waits, times out
or paces goes through it: a rate of 200 Hz is 200 ticks per *simulated* second, the 200 ms
deadman is 200 simulated ms, and a socket poll of ``t`` simulated seconds waits ``t / speed``
wall seconds. Nothing is loosened by a speed-up: every bound keeps its value in simulated time,
which makes each of them N times tighter in wall time.

``speed == 1`` is real time, the only speed for real hardware.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

__all__ = ["MAX_SPEED", "Timebase", "parse_speed", "wall_seconds"]

MAX_SPEED = 100.0
"""Above this a 200 Hz loop would need ticks shorter than 50 µs of wall time: no process keeps up."""


class Timebase:
    """Simulated time = speed × monotonic time; `sleep` and `wall_s` turn simulated seconds into wall seconds."""

    __slots__ = ("speed", "offset_ns", "_speed_int")

    def __init__(self, speed: float = 1.0, *, offset_ns: int = 0) -> None:
        self.speed = parse_speed(speed)
        self.offset_ns = int(offset_ns)  # a test hook: a peer whose clock runs this far ahead
        self._speed_int = int(self.speed) if float(self.speed).is_integer() else None

    @property
    def real_time(self) -> bool:
        return self.speed == 1.0

    def now_ns(self) -> int:
        if self._speed_int is not None:  # exact integer arithmetic for the usual speeds
            return time.monotonic_ns() * self._speed_int + self.offset_ns
        return int(time.monotonic_ns() * self.speed) + self.offset_ns

    __call__ = now_ns

    def wall_s(self, seconds: float) -> float:
        """How long `seconds` of simulated time last on the wall clock."""
        return seconds / self.speed

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds / self.speed)

    def __repr__(self) -> str:
        return f"Timebase(speed={self.speed:g})"


def parse_speed(value: float | str) -> float:
    """A `--speed` value: a finite number in [1, MAX_SPEED] (slower than real time has no use)."""
    try:
        speed = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"--speed: expected a number, got {value!r}") from None
    if not math.isfinite(speed) or not 1.0 <= speed <= MAX_SPEED:
        raise ValueError(f"--speed: expected 1..{MAX_SPEED:g} (times real time), got {value!r}")
    return speed


def wall_seconds(clock: object) -> Callable[[float], float]:
    """The simulated-to-wall conversion of a clock: a Timebase's ``wall_s``, identity for any other
    clock (``time.monotonic_ns`` or a test's), so a component takes either as its ``clock_ns``."""
    wall_s = getattr(clock, "wall_s", None)
    return wall_s if callable(wall_s) else _identity


def _identity(seconds: float) -> float:
    return seconds
