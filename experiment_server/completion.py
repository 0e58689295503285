"""When is a task done: the CMO within a position and yaw tolerance of the goal for a dwell time.

Pure: fed CMO samples (server receive time in ns, x, y, yaw) and nothing else, so the rule is
tested alone and the runner only moves samples in. The completion time is taken at the moment
the CMO *entered* the tolerance for the dwell that completed the task: the dwell confirms that
the participant stopped there; it is not part of the task. Passing through the goal without
stopping restarts the dwell.

The path length of the attempt (sum of the distances between successive samples since go) is
accumulated here too, because the same samples pass by; the analysis recomputes it from the
recording.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["Completion", "CompletionDetector", "GoalPose", "wrap_angle", "within_tolerance"]


@dataclass(frozen=True, slots=True)
class GoalPose:
    """A planar goal in the world frame: metres and radians."""

    x: float
    y: float
    yaw: float


@dataclass(frozen=True, slots=True)
class Completion:
    """entered_ns: when the CMO entered the tolerance; confirmed_ns: when the dwell was met."""

    entered_ns: int
    confirmed_ns: int
    path_length_m: float


def wrap_angle(a: float) -> float:
    """An angle in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def within_tolerance(goal: GoalPose, x: float, y: float, yaw: float,
                     position_tolerance_m: float, yaw_tolerance_rad: float) -> bool:
    """Inside the closed disc of the position tolerance and the yaw band around the goal."""
    return (math.hypot(x - goal.x, y - goal.y) <= position_tolerance_m
            and abs(wrap_angle(yaw - goal.yaw)) <= yaw_tolerance_rad)


class CompletionDetector:
    """One attempt's completion rule and path length; feed it every CMO sample after go."""

    def __init__(self, goal: GoalPose, *, position_tolerance_m: float, yaw_tolerance_rad: float,
                 dwell_ns: int) -> None:
        if position_tolerance_m <= 0 or yaw_tolerance_rad <= 0 or dwell_ns < 0:
            raise ValueError("tolerances must be > 0 and the dwell >= 0")
        self.goal = goal
        self.position_tolerance_m = position_tolerance_m
        self.yaw_tolerance_rad = yaw_tolerance_rad
        self.dwell_ns = int(dwell_ns)
        self._entered_ns: int | None = None
        self._last: tuple[int, float, float] | None = None
        self.path_length_m = 0.0
        self.done: Completion | None = None

    def update(self, t_ns: int, x: float, y: float, yaw: float) -> Completion | None:
        """The completion, the first time the rule is met; None before (and after: it fires once)."""
        if self.done is not None:
            return None
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(yaw)):
            return None
        if self._last is not None:
            t0, x0, y0 = self._last
            if t_ns <= t0:  # out of order or repeated: ignore
                return None
            self.path_length_m += math.hypot(x - x0, y - y0)
        self._last = (t_ns, x, y)
        if within_tolerance(self.goal, x, y, yaw, self.position_tolerance_m, self.yaw_tolerance_rad):
            if self._entered_ns is None:
                self._entered_ns = t_ns
            if t_ns - self._entered_ns >= self.dwell_ns:
                self.done = Completion(self._entered_ns, t_ns, self.path_length_m)
                return self.done
        else:
            self._entered_ns = None
        return None
