"""NTP-style clock-offset arithmetic (RFC 5905 section 8), pure.

t1: pinger sends, t2: answerer receives, t3: answerer sends, t4: pinger receives,
each on its own monotonic clock. offset = answerer clock - pinger clock.
The estimate of a burst is the sample with the smallest round-trip delay, because
queueing only ever adds delay and its asymmetry is what biases the offset.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class ClockSample:
    offset_ns: int
    delay_ns: int


def clock_sample(t1_ns: int, t2_ns: int, t3_ns: int, t4_ns: int) -> ClockSample:
    offset = ((t2_ns - t1_ns) + (t3_ns - t4_ns)) // 2
    delay = (t4_ns - t1_ns) - (t3_ns - t2_ns)
    return ClockSample(offset_ns=offset, delay_ns=max(0, delay))


@dataclass(frozen=True, slots=True)
class ClockEstimate:
    offset_ns: int
    delay_ns: int
    samples: int


def best_estimate(samples: list[ClockSample]) -> ClockEstimate:
    """Minimum-delay sample of a burst (raises ValueError on an empty burst)."""
    if not samples:
        raise ValueError("no clock samples")
    best = min(samples, key=lambda s: s.delay_ns)
    return ClockEstimate(best.offset_ns, best.delay_ns, len(samples))
