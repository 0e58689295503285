"""Simulated participant: the leader who alone sees the goal and walks the CMO there.

Human-like in the few ways that matter to the robot's controller:

* reaction time - nothing happens for ~0.35 s after a new goal appears;
* a minimum-jerk plan from where the CMO is to the goal, with a duration that grows
  with the path's length and varies from task to task (bell-shaped velocity, no
  overshoot); the planned path bows sideways by a random amount (``wobble``, a
  half-sine bulge), and a diagonal move is made x first, then y, with probability
  ``split_diagonal`` (two minimum-jerk legs, as some of the paper's participants did);
* the participant's arms are an impedance toward the planned point,
  F = K_h (p_plan - c) + C_h (v_plan - c'), plus slowly varying noise, and the
  force is limited to ``force_max``: when the robot does not give way (a wide
  deadband, a low gain), the participant cannot simply push harder, so the CMO lags
  the plan and the task takes longer;
* when the plan is over and the CMO is still short of the goal (held by the
  deadband), the participant leans in: the planned point moves on toward the goal at
  ``lean_rate`` times the remaining error, so the push grows until the base gives way
  or the force limit is reached;
* the participant also holds the CMO's heading, within a torque limit;
* once the CMO is within ``tolerance_m`` of the goal and nearly still, the
  participant stops walking and holds it at the goal, stiffer than while walking
  (the arm still pulls on it from inside the deadband); if it drifts out past
  ``rejoin_m`` they walk it back. Before the first goal and while reacting they hold
  it where it is in the same way.

Pure: the time (ns) and step are passed in; randomness comes from the Generator given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from gateway.config import LeaderParams
from gateway.kinematics.frames import Pose, wrap_angle

__all__ = ["LeaderAction", "LeaderPhase", "SimulatedLeader", "minimum_jerk"]


class LeaderPhase(str, Enum):
    WAITING = "waiting"  # no goal yet
    REACTING = "reacting"  # saw the goal, not moving yet
    MOVING = "moving"
    HOLDING = "holding"  # at the goal, stopped


@dataclass(frozen=True)
class LeaderAction:
    """The participant's wrench on the handles (world frame) and whether they have stopped at the goal."""

    force: tuple[float, float]
    torque: float
    phase: LeaderPhase

    @property
    def done(self) -> bool:
        return self.phase is LeaderPhase.HOLDING


def minimum_jerk(tau: float) -> tuple[float, float]:
    """Position and velocity shape of a minimum-jerk move at normalised time tau in [0, 1].

    s = 10 tau^3 - 15 tau^4 + 6 tau^5, ds/dtau = 30 tau^2 (1 - tau)^2 (peak 1.875 at tau = 0.5).
    """
    t = min(1.0, max(0.0, tau))
    return t**3 * (10.0 - 15.0 * t + 6.0 * t * t), 30.0 * t * t * (1.0 - t) ** 2


class SimulatedLeader:
    """One participant; ``step`` once per tick with the goal the headset shows."""

    def __init__(self, params: LeaderParams, rng: np.random.Generator) -> None:
        self._p = params
        self._rng = rng
        self._phase = LeaderPhase.WAITING
        self._goal: tuple[float, float, float] | None = None
        self._react_until = 0.0
        self._start = (0.0, 0.0)
        self._t0 = 0.0
        self._duration = 1.0
        self._hold: tuple[float, float, float] | None = None
        self._noise = (0.0, 0.0)
        self._lean = (0.0, 0.0)  # how far past the plan the participant leans after it ends
        self._via: tuple[float, float] | None = None  # the corner of a diagonal made x first, then y
        self._bulge = 0.0  # sideways bulge of this plan's path (m, signed)
        self._noise_decay: tuple[float, float, float] | None = None  # (dt, a, sqrt(1 - a^2)) of the last step

    @property
    def phase(self) -> LeaderPhase:
        return self._phase

    def step(self, goal: Pose | None, cmo: Pose, cmo_velocity: tuple[float, float, float], now_ns: int, dt: float) -> LeaderAction:
        """The wrench for this tick, given the goal CMO pose (None before the first task)."""
        x, y, _z = cmo.xyz
        return self.act(goal, x, y, cmo.yaw, cmo_velocity, now_ns, dt)

    def act(self, goal: Pose | None, cx: float, cy: float, cyaw: float, cmo_velocity: tuple[float, float, float],
            now_ns: int, dt: float) -> LeaderAction:
        """``step`` with the CMO's pose as plain numbers (x, y, yaw), as the simulated world has it."""
        p = self._p
        t = now_ns * 1e-9
        vx, vy, wz = cmo_velocity
        if self._hold is None:
            self._hold = (cx, cy, cyaw)
        self._advance_noise(dt)

        if goal is not None:
            g = (goal.xyz[0], goal.xyz[1], goal.yaw)
            if self._goal is None or math.hypot(g[0] - self._goal[0], g[1] - self._goal[1]) > 1e-3 or abs(wrap_angle(g[2] - self._goal[2])) > 1e-3:
                self._goal = g
                self._phase = LeaderPhase.REACTING
                self._react_until = t + max(0.1, self._rng.normal(*p.reaction_s))
                self._hold = (cx, cy, cyaw)

        if self._phase is LeaderPhase.REACTING and t >= self._react_until:
            self._plan(cx, cy, t)
        if self._phase is LeaderPhase.MOVING and self._goal is not None:
            gx, gy, _ = self._goal
            if math.hypot(cx - gx, cy - gy) <= p.tolerance_m and math.hypot(vx, vy) <= p.stop_speed:
                self._phase = LeaderPhase.HOLDING
                self._hold = self._goal
        elif self._phase is LeaderPhase.HOLDING and self._goal is not None:
            gx, gy, _ = self._goal
            if math.hypot(cx - gx, cy - gy) > p.rejoin_m:
                self._plan(cx, cy, t)

        if self._phase is LeaderPhase.MOVING and self._goal is not None:
            gx, gy, gyaw = self._goal
            tau = (t - self._t0) / self._duration
            px, py, pvx, pvy = self._planned(tau)
            px, py = px + self._lean[0], py + self._lean[1]
            target_yaw = gyaw
        else:
            assert self._hold is not None
            px, py, target_yaw = self._hold
            pvx = pvy = 0.0
            tau = 0.0
        k, c = (p.k_hold, p.c_hold) if self._phase is not LeaderPhase.MOVING else (p.k_hand, p.c_hand)
        fx = k * (px - cx) + c * (pvx - vx) + self._noise[0]
        fy = k * (py - cy) + c * (pvy - vy) + self._noise[1]
        f = math.hypot(fx, fy)
        if f > p.force_max:
            fx, fy = fx * p.force_max / f, fy * p.force_max / f
        elif tau >= 1.0 and self._goal is not None:
            # The plan is over but the CMO is short of the goal: lean in, harder the longer it
            # takes (up to the force limit), as a person does when the object will not move.
            gain = p.lean_rate * dt
            self._lean = (self._lean[0] + gain * (self._goal[0] - cx), self._lean[1] + gain * (self._goal[1] - cy))
        tz = p.k_hand_yaw * wrap_angle(target_yaw - cyaw) - p.c_hand_yaw * wz
        tz = max(-p.torque_max, min(p.torque_max, tz))
        return LeaderAction((fx, fy), tz, self._phase)

    def _planned(self, tau: float) -> tuple[float, float, float, float]:
        """The planned point and its velocity at normalised time tau (straight with a bulge, or two legs)."""
        assert self._goal is not None
        gx, gy, _ = self._goal
        sx, sy = self._start
        d = self._duration
        if self._via is not None:
            vx_, vy_ = self._via
            first = math.hypot(vx_ - sx, vy_ - sy)
            split = first / (first + math.hypot(gx - vx_, gy - vy_))
            if tau < split:
                shape, rate = minimum_jerk(tau / split)
                k = rate / (d * split)
                return sx + (vx_ - sx) * shape, sy + (vy_ - sy) * shape, (vx_ - sx) * k, (vy_ - sy) * k
            shape, rate = minimum_jerk((tau - split) / (1.0 - split))
            k = rate / (d * (1.0 - split))
            return vx_ + (gx - vx_) * shape, vy_ + (gy - vy_) * shape, (gx - vx_) * k, (gy - vy_) * k
        shape, rate = minimum_jerk(tau)
        ex, ey = gx - sx, gy - sy
        px, py = sx + ex * shape, sy + ey * shape
        pvx, pvy = ex * rate / d, ey * rate / d
        if self._bulge != 0.0:
            length = math.hypot(ex, ey)
            nx, ny = -ey / length, ex / length
            side, side_rate = self._bulge * math.sin(math.pi * shape), self._bulge * math.pi * math.cos(math.pi * shape) * rate / d
            px, py, pvx, pvy = px + nx * side, py + ny * side, pvx + nx * side_rate, pvy + ny * side_rate
        return px, py, pvx, pvy

    def _plan(self, cx: float, cy: float, t: float) -> None:
        assert self._goal is not None
        p = self._p
        gx, gy, _ = self._goal
        distance = math.hypot(gx - cx, gy - cy)
        self._via, self._bulge = None, 0.0
        length = distance
        diagonal = distance > 0.3 and min(abs(gx - cx), abs(gy - cy)) > 0.35 * distance
        if p.split_diagonal > 0.0 and diagonal and self._rng.random() < p.split_diagonal:
            self._via = (gx, cy)  # x first, then y
            length = abs(gx - cx) + abs(gy - cy)
        elif p.wobble > 0.0 and distance > 0.1:
            self._bulge = float(self._rng.normal(0.0, p.wobble * distance))
        nominal = p.duration_base_s + p.duration_per_m_s * length
        self._duration = max(0.5 * nominal, nominal * (1.0 + p.duration_sd * self._rng.normal()))
        self._start = (cx, cy)
        self._lean = (0.0, 0.0)
        self._t0 = t
        self._phase = LeaderPhase.MOVING

    def _advance_noise(self, dt: float) -> None:
        """Ornstein-Uhlenbeck force noise: SD noise_n, correlation time noise_tau_s."""
        p = self._p
        if p.noise_n == 0.0:
            return
        decay = self._noise_decay
        if decay is None or decay[0] != dt:
            a = math.exp(-dt / p.noise_tau_s)
            decay = self._noise_decay = (dt, a, p.noise_n * math.sqrt(1.0 - a * a))
        _, a, scale = decay
        n0, n1 = self._rng.normal(size=2).tolist()
        self._noise = (a * self._noise[0] + scale * n0, a * self._noise[1] + scale * n1)
