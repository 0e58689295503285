"""Base kinematics for four steerable modules (hub motor drives, castor motor steers).

Inverse kinematics (reference file §5.3): for the base twist (v_x, v_y, ω) in the
base frame and module i's steering axis at r_i = (x_i, y_i),

    v_i = (v_x - ω y_i, v_y + ω x_i),  θ_i* = atan2(v_iy, v_ix),  s_i = ‖v_i‖.

Then, per tick:

* desaturation: every s_i is divided by max(1, max_i s_i / s_max), so the twist
  keeps its direction and the ratio of rotation to translation;
* hold: below ``hold_speed`` a module keeps its heading (atan2 of noise is noise);
* the 90° flip: a heading more than 90° away is reached by reversing the wheel,
  so the steering never turns more than 90° to follow a new direction
  (WPILib ``SwerveModuleState::Optimize``);
* wire-wrap limits on the *unwrapped* (multi-turn) steering angle, with one of two
  strategies (``WrapStrategy``):

  REORIENT - the paper's: when the nearest target lies past a limit, every wheel
  stops, the module turns back one full turn through its allowed range to the same
  heading, then driving resumes. This is the start-stop the participants disliked.

  BETTER - the module chooses among all equivalent angles
  {θ* + 2πk with +s, θ* + π + 2πk with -s} inside the limits the one nearest its
  current angle, so a limit costs at most a half turn and never a full one; the
  other modules keep driving and this module's wheel fades out and back in by the
  cosine of its heading error instead of the whole base stopping. While a module is
  slow (below ``unwind_speed``) and far from mid-range (beyond ``unwind_angle``) it
  unwinds by half a turn to the equivalent nearest mid-range, which keeps its line of
  motion and moves it away from the limit before speed builds up.

* steering rate limit: the commanded angle moves at most ``steer_rate_max`` per
  second; wheel speed is multiplied by max(0, cos(target - commanded)) ("cosine
  compensation") so a module that still points wrong does not push the wrong way.

Output is in SI units per module; ``to_odrive`` converts to ODrive turns and turns/s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from gateway.config import ModuleGeometry, SwerveGeometry, WrapStrategy
from gateway.kinematics.frames import Twist2D, wrap_angle
from protocols.records import fast_init

__all__ = [
    "ModuleCommand",
    "OdriveSetpoint",
    "SwerveCommand",
    "SwerveDrive",
    "accel_from_vel_ramp",
    "desaturate",
    "equivalent_headings",
    "forward_kinematics",
    "inverse_kinematics",
    "optimize_heading",
    "steer_angle_from_turns",
    "to_odrive",
    "wheel_speed_from_turns",
]

_ANGLE_EPS = 1e-9


@fast_init
@dataclass(frozen=True, slots=True)
class ModuleCommand:
    """One module's command: steering angle (unwrapped rad), its rate (rad/s), wheel speed (m/s)."""

    steer_angle: float
    steer_rate: float
    wheel_speed: float
    target_angle: float  # where the steering is heading (unwrapped rad)


@fast_init
@dataclass(frozen=True, slots=True)
class SwerveCommand:
    """All modules for one tick; ``holding`` is True while REORIENT keeps the base stopped."""

    modules: tuple[ModuleCommand, ...]
    holding: bool
    scale: float  # desaturation factor applied, <= 1


@fast_init
@dataclass(frozen=True, slots=True)
class OdriveSetpoint:
    """What one module's two ODrive axes are sent."""

    steer_pos_turns: float
    steer_vel_ff_turns_s: float
    wheel_vel_turns_s: float


def inverse_kinematics(twist: Twist2D, geometry: SwerveGeometry) -> list[tuple[float, float]]:
    """(θ_i*, s_i) per module, s_i >= 0, before flip, desaturation or limits."""
    out = []
    for m in geometry.modules:
        vx = twist.v_x - twist.omega * m.y
        vy = twist.v_y + twist.omega * m.x
        out.append((math.atan2(vy, vx), math.hypot(vx, vy)))
    return out


def desaturate(speeds: Sequence[float], s_max: float) -> tuple[list[float], float]:
    """Scale all speeds by one factor so none exceeds s_max; returns (speeds, factor)."""
    peak = max(map(abs, speeds), default=0.0)
    scale = 1.0 if peak <= s_max else s_max / peak
    return [s * scale for s in speeds], scale


def optimize_heading(theta_star: float, speed: float, theta: float) -> tuple[float, float]:
    """The 90° flip on an unwrapped angle: target within ±90° of θ, reversing the wheel if needed."""
    d = wrap_angle(theta_star - theta)
    if d > math.pi / 2:
        return theta + d - math.pi, -speed
    if d < -math.pi / 2:
        return theta + d + math.pi, -speed
    return theta + d, speed


def equivalent_headings(theta_star: float, speed: float, lo: float, hi: float) -> list[tuple[float, float]]:
    """Every (θ* + kπ, (-1)^k s) with the angle inside [lo, hi], in increasing angle."""
    k_min = math.ceil((lo - theta_star) / math.pi - _ANGLE_EPS)
    k_max = math.floor((hi - theta_star) / math.pi + _ANGLE_EPS)
    return [(theta_star + k * math.pi, speed if k % 2 == 0 else -speed) for k in range(k_min, k_max + 1)]


_FK_MATRICES: dict[int, tuple[SwerveGeometry, np.ndarray]] = {}


def _fk_matrix(geometry: SwerveGeometry) -> np.ndarray:
    """The least-squares matrix of a geometry, computed once per geometry object (hashing the
    frozen geometry on every call, as a cache keyed on its value would, costs more than the product)."""
    hit = _FK_MATRICES.get(id(geometry))
    if hit is not None and hit[0] is geometry:
        return hit[1]
    rows = []
    for m in geometry.modules:
        rows.append([1.0, 0.0, -m.y])
        rows.append([0.0, 1.0, m.x])
    matrix = np.linalg.pinv(np.array(rows))
    if len(_FK_MATRICES) >= 16:
        _FK_MATRICES.clear()
    _FK_MATRICES[id(geometry)] = (geometry, matrix)
    return matrix


def forward_kinematics(steer_angles: Sequence[float], wheel_speeds: Sequence[float], geometry: SwerveGeometry) -> Twist2D:
    """Least-squares base twist from the modules' actual angles and wheel speeds.

    Used to turn measured (or simulated) module states back into base motion; when the
    modules disagree (one still turning), this is the twist that fits them best.
    """
    vec: list[float] = []
    for a, s in zip(steer_angles, wheel_speeds, strict=True):
        vec.append(s * math.cos(a))
        vec.append(s * math.sin(a))
    if len(vec) != 2 * len(geometry.modules):
        raise ValueError(f"forward_kinematics needs {len(geometry.modules)} modules' angles and speeds, got {len(vec) // 2}")
    v_x, v_y, omega = (_fk_matrix(geometry) @ np.array(vec)).tolist()
    return Twist2D(v_x, v_y, omega)


def _nearest(candidates: list[tuple[float, float]], reference: float) -> tuple[float, float]:
    """The (angle, speed) nearest ``reference``; on a tie the one that keeps the wheel's direction,
    then the first: ``min(candidates, key=lambda c: (abs(c[0] - reference), c[1] < 0))`` without
    a key tuple per candidate (same order, NaN included)."""
    if not candidates:
        raise ValueError("no heading of the module lies inside its steering limits")
    best = candidates[0]
    best_d, best_reversed = abs(best[0] - reference), best[1] < 0
    for c in candidates[1:]:
        d, reversed_ = abs(c[0] - reference), c[1] < 0
        if d < best_d or (d == best_d and reversed_ < best_reversed):
            best, best_d, best_reversed = c, d, reversed_
    return best


def to_odrive(command: SwerveCommand, geometry: SwerveGeometry) -> tuple[OdriveSetpoint, ...]:
    """SI module commands to ODrive units (turns, turns/s) through gear ratios and wheel radius."""
    out = []
    steer_k = geometry.steer_gear_ratio / (2.0 * math.pi)
    wheel_k = geometry.wheel_gear_ratio / (2.0 * math.pi * geometry.wheel_radius)
    for m, c in zip(geometry.modules, command.modules, strict=True):
        out.append(
            OdriveSetpoint(
                steer_pos_turns=m.steer_offset_turns + m.steer_direction * c.steer_angle * steer_k,
                steer_vel_ff_turns_s=m.steer_direction * c.steer_rate * steer_k,
                wheel_vel_turns_s=m.wheel_direction * c.wheel_speed * wheel_k,
            )
        )
    return tuple(out)


def steer_angle_from_turns(turns: float, module: ModuleGeometry, geometry: SwerveGeometry) -> float:
    """Steering motor encoder position (turns) to the unwrapped steering angle (rad)."""
    return (turns - module.steer_offset_turns) * 2.0 * math.pi / (geometry.steer_gear_ratio * module.steer_direction)


def wheel_speed_from_turns(turns_s: float, module: ModuleGeometry, geometry: SwerveGeometry) -> float:
    """Hub motor velocity estimate (turns/s) to wheel ground speed (m/s)."""
    return turns_s * 2.0 * math.pi * geometry.wheel_radius / (geometry.wheel_gear_ratio * module.wheel_direction)


def accel_from_vel_ramp(vel_ramp_rate_turns_s2: float, geometry: SwerveGeometry) -> float:
    """Ground acceleration (m/s^2) that an ODrive ``vel_ramp_rate`` (turns/s^2) allows."""
    return vel_ramp_rate_turns_s2 * 2.0 * math.pi * geometry.wheel_radius / geometry.wheel_gear_ratio


class SwerveDrive:
    """Steering state of all modules, stepped once per control tick with the time step passed in.

    The commanded steering angle is the state (the ODrive position loop follows it);
    ``reset`` sets it from the encoders at start-up, so unwrapped angles are real.
    """

    def __init__(self, geometry: SwerveGeometry, steer_angles: Sequence[float] | None = None) -> None:
        self._g = geometry
        self._theta = [0.0] * len(geometry.modules)
        self._latched: dict[int, float] = {}  # REORIENT: module -> unwind target, base held
        self._unwinding: dict[int, float] = {}  # BETTER: module -> half-turn target while stationary
        self.reset(steer_angles if steer_angles is not None else self._theta)

    @property
    def geometry(self) -> SwerveGeometry:
        return self._g

    @property
    def steer_angles(self) -> tuple[float, ...]:
        return tuple(self._theta)

    @property
    def holding(self) -> bool:
        """True while REORIENT is unwinding a module with the base held still."""
        return bool(self._latched)

    def reset(self, steer_angles: Sequence[float]) -> None:
        """Start from measured (unwrapped) steering angles; out-of-range angles are refused."""
        if len(steer_angles) != len(self._g.modules):
            raise ValueError(f"SwerveDrive.reset needs {len(self._g.modules)} angles, got {len(steer_angles)}")
        for m, a in zip(self._g.modules, steer_angles, strict=True):
            if not (self._g.steer_min - 1e-6 <= a <= self._g.steer_max + 1e-6):
                raise ValueError(f"module {m.name}: steering angle {a:.3f} rad is outside [{self._g.steer_min:.3f}, {self._g.steer_max:.3f}]; unwind it by hand first")
        self._theta = [float(a) for a in steer_angles]
        self._latched = {}
        self._unwinding = {}

    def step(self, twist: Twist2D, dt: float) -> SwerveCommand:
        """One tick: module commands for the base twist (base frame)."""
        if dt <= 0.0:
            raise ValueError(f"SwerveDrive.step needs dt > 0, got {dt}")
        g = self._g
        raw = inverse_kinematics(twist, g)
        speeds, scale = desaturate([s for _, s in raw], g.wheel_speed_max)
        if g.strategy is WrapStrategy.REORIENT:
            targets = self._targets_reorient([a for a, _ in raw], speeds)
        else:
            targets = self._targets_better([a for a, _ in raw], speeds)
        holding = bool(self._latched)
        max_step = g.steer_rate_max * dt
        modules = []
        for i, (target, speed) in enumerate(targets):
            old = self._theta[i]
            new = target if abs(target - old) <= max_step else old + math.copysign(max_step, target - old)
            self._theta[i] = new
            wheel = 0.0 if holding else speed * max(0.0, math.cos(target - new))
            modules.append(ModuleCommand(new, (new - old) / dt, wheel, target))
        if self._latched:
            self._latched = {i: t for i, t in self._latched.items() if self._theta[i] != t}
        if self._unwinding:
            self._unwinding = {i: t for i, t in self._unwinding.items() if self._theta[i] != t}
        return SwerveCommand(tuple(modules), holding, scale)

    def _in_range(self, a: float) -> bool:
        return self._g.steer_min - _ANGLE_EPS <= a <= self._g.steer_max + _ANGLE_EPS

    def _targets_reorient(self, headings: list[float], speeds: list[float]) -> list[tuple[float, float]]:
        g = self._g
        out = []
        for i, (heading, speed) in enumerate(zip(headings, speeds, strict=True)):
            theta = self._theta[i]
            if i in self._latched:
                out.append((self._latched[i], 0.0))
                continue
            if speed < g.hold_speed:
                out.append((theta, 0.0))
                continue
            target, signed = optimize_heading(heading, speed, theta)
            if not self._in_range(target):
                self._latched[i] = self._unwound(target, signed)
                out.append((self._latched[i], 0.0))
                continue
            out.append((target, signed))
        return out

    def _unwound(self, target: float, speed: float) -> float:
        """REORIENT's destination: the same heading a whole number of turns back, nearest mid-range."""
        g = self._g
        same = [a for a, s in equivalent_headings(target, speed, g.steer_min, g.steer_max) if (s > 0) == (speed > 0)]
        pool = same or [a for a, _ in equivalent_headings(target, speed, g.steer_min, g.steer_max)]
        return min(pool, key=lambda a: abs(a - g.steer_mid))

    def _targets_better(self, headings: list[float], speeds: list[float]) -> list[tuple[float, float]]:
        g = self._g
        out = []
        for i, (heading, speed) in enumerate(zip(headings, speeds, strict=True)):
            theta = self._theta[i]
            if speed < g.hold_speed:
                if i not in self._unwinding and abs(theta - g.steer_mid) > g.unwind_angle:
                    self._unwinding[i] = theta - math.copysign(math.pi, theta - g.steer_mid)
                out.append((self._unwinding.get(i, theta), 0.0))
                continue
            self._unwinding.pop(i, None)
            candidates = equivalent_headings(heading, speed, g.steer_min, g.steer_max)
            # Nearest first; on a tie keep the wheel's direction rather than reverse it.
            best = _nearest(candidates, theta)
            if speed < g.unwind_speed and abs(best[0] - g.steer_mid) > g.unwind_angle:
                best = _nearest(candidates, g.steer_mid)
            out.append(best)
        return out
