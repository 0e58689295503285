"""A scripted stand-in for the experiment server, for unpaced simulation runs only.

An unpaced run has no real server: its heartbeats and commands would run on wall time
while the gateway runs on a simulated clock. This operator lives in the simulated world
instead and does, on the simulated clock, what the server does in a session: set the
condition, capture p_{b->e,0} (zero), settle the arm's MRAC at rest and freeze it, arm,
then show the goals of one set one after another, time each task (goal shown -> CMO
within tolerance for a dwell, as the study's completion rule), pause between tasks, and
keep the deadman fed. It commands the loop in-process (``GatewayLoop.command``), so the
gateway's supervisor judges every command exactly as it judges the port's.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gateway.kinematics.frames import Pose
from gateway.loop import GatewayLoop
from gateway.sim.backend import SimWorld
from gateway.supervisor import State

__all__ = ["OperatorPlan", "SimOperator", "TaskTime", "parse_tasks", "DEFAULT_TASKS"]

NS = 1_000_000_000

# One ordering of the paper's eight tasks that stays inside the 2 m x 2 m region and ends
# at the centre (any valid set from task_sets works; the gateway does not import task_sets).
DEFAULT_TASKS = ("t_x+", "t_xy--", "t_xy-+", "t_xy++", "t_xy+-", "t_x-", "t_y+", "t_y-")
_TASK = re.compile(r"^t_(x|y|xy)([+-])([+-])?$")


def parse_tasks(names: Sequence[str], step_m: float = 1.0) -> tuple[tuple[str, float, float], ...]:
    """Task names of the paper's vocabulary (t_x+, t_y-, t_xy+-, ...) -> (name, dx, dy)."""
    out = []
    for name in names:
        m = _TASK.match(name.strip())
        if not m or (m.group(1) == "xy") != (m.group(3) is not None):
            raise ValueError(f"task {name!r}: expected t_x+, t_x-, t_y+, t_y- or t_xy followed by two signs")
        axes, s1, s2 = m.groups()
        sign = {"+": 1.0, "-": -1.0}
        if axes == "x":
            dx, dy = sign[s1], 0.0
        elif axes == "y":
            dx, dy = 0.0, sign[s1]
        else:
            dx, dy = sign[s1], sign[s2]
        out.append((name.strip(), dx * step_m, dy * step_m))
    return tuple(out)


@dataclass(frozen=True)
class OperatorPlan:
    condition: Mapping[str, Any]  # a protocol Condition, as the server would send it
    tasks: tuple[tuple[str, float, float], ...] = field(default_factory=lambda: parse_tasks(DEFAULT_TASKS))
    start_delay_s: float = 0.5  # let every sensor report before the first command
    settle_s: float = 1.0  # MRAC adapts at rest this long, then is frozen
    pause_s: float = 5.0  # between tasks, as in the paper
    timeout_s: float = 60.0
    completion_tol_m: float = 0.05
    dwell_s: float = 0.5


@dataclass(frozen=True)
class TaskTime:
    name: str
    offset: tuple[float, float]
    completion_s: float | None  # None = timed out
    path_m: float  # travelled by the CMO centre until completion


class SimOperator:
    """Register with ``world.on_step`` and as the world's goal source."""

    def __init__(self, loop: GatewayLoop, world: SimWorld | None, plan: OperatorPlan, *,
                 cmo: Callable[[], Pose] | None = None) -> None:
        self.loop, self.world, self.plan = loop, world, plan
        if cmo is None:
            if world is None:
                raise ValueError("a scripted operator needs the world or another view of the CMO")
            cmo = lambda: world.state.cmo_pose  # noqa: E731
        self._cmo = cmo  # where the CMO is: the world's plant, or what the gateway estimates (world in its own process)
        self.results: list[TaskTime] = []
        self.log: list[tuple[int, str, bool, str]] = []  # (t, command, ok, reason)
        self._phase = "start"
        self._failure = ""
        self._t0: int | None = None
        self._phase_ns = 0
        self._task = -1
        self._goal: Pose | None = None
        self._start: Pose | None = None
        self._inside_ns: int | None = None
        self._path = 0.0
        self._path_at_entry = 0.0
        self._prev_xy: tuple[float, float] | None = None

    @property
    def done(self) -> bool:
        return self._phase in ("done", "failed")

    @property
    def failed(self) -> str | None:
        return self._failure if self._phase == "failed" else None

    def goal(self, _now_ns: int) -> Pose | None:
        return self._goal

    def _send(self, now: int, command: str, **kw: Any) -> bool:
        verdict = self.loop.command(command, now, **kw)
        self.log.append((now, command, verdict.ok, verdict.reason))
        if not verdict.ok:
            self._phase, self._failure = "failed", f"{command}: {verdict.reason}"
        return verdict.ok

    def __call__(self, now: int) -> None:
        if self.loop.port is None:  # with a command port, a real client's heartbeats feed the deadman
            self.loop.feed_local_heartbeat(now)
        if self._t0 is None:
            self._t0 = now
        p = self.plan
        since = (now - self._phase_ns) / 1e9
        if self._phase == "start" and (now - self._t0) / 1e9 >= p.start_delay_s:
            if self._send(now, "set_condition", condition=dict(p.condition)) and self._send(now, "mrac_settle"):
                self._enter("settling", now)
        elif self._phase == "settling" and since >= p.settle_s:
            if self._send(now, "mrac_freeze") and self._send(now, "zero") and self._send(now, "arm"):
                self._enter("arming", now)
        elif self._phase == "arming":
            if self.loop.supervisor.state is State.RUNNING:
                self._start = self._cmo()
                self._next_task(now)
            elif since > 5.0:
                self._phase, self._failure = "failed", f"never RUNNING: {self.loop.supervisor.state.value}"
        elif self._phase == "task":
            self._watch_task(now)
        elif self._phase == "pause" and since >= p.pause_s:
            self._next_task(now)

    def _enter(self, phase: str, now: int) -> None:
        self._phase, self._phase_ns = phase, now

    def _next_task(self, now: int) -> None:
        self._task += 1
        if self._task >= len(self.plan.tasks):
            self._enter("done", now)
            return
        assert self._start is not None
        base = self._goal if self._goal is not None else self._start
        _, dx, dy = self.plan.tasks[self._task]
        self._goal = Pose(base.position + np.array([dx, dy, 0.0]), self._start.quaternion)
        self._inside_ns = None
        self._path = 0.0
        x, y, _ = self._cmo().xyz
        self._prev_xy = (x, y)
        self._enter("task", now)

    def _watch_task(self, now: int) -> None:
        p = self.plan
        assert self._goal is not None and self._prev_xy is not None
        x, y, _ = self._cmo().xyz  # on floats: this runs on every simulated tick
        px, py = self._prev_xy
        self._path += math.hypot(x - px, y - py)
        self._prev_xy = (x, y)
        gx, gy, _ = self._goal.xyz
        inside = math.hypot(x - gx, y - gy) <= p.completion_tol_m
        if inside and self._inside_ns is None:
            self._inside_ns, self._path_at_entry = now, self._path
        elif not inside:
            self._inside_ns = None
        name, dx, dy = p.tasks[self._task]
        if self._inside_ns is not None and (now - self._inside_ns) / 1e9 >= p.dwell_s:
            self.results.append(TaskTime(name, (dx, dy), (self._inside_ns - self._phase_ns) / 1e9, self._path_at_entry))
            self._enter("pause", now)
        elif (now - self._phase_ns) / 1e9 > p.timeout_s:
            self.results.append(TaskTime(name, (dx, dy), None, self._path))
            self._enter("pause", now)
