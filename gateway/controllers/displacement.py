"""Displacement-based base velocity controller (the paper's Algorithm 1, Eqs. 1-4).

    Δp = p_{b->e,t}^{mb} - p_{b->e,0}^{mb}                                  (Eq. 1)
    v_mb = 0                                  if |Δp| <= δ_db
         = k_p (|Δp| - δ_db) sgn(Δp)          otherwise                     (Eq. 3)
    v_mb = v_max sgn(v_mb)                    if |v_mb| > v_max             (Eq. 4)

RECTANGULAR applies Eqs. 3-4 element-wise to x and y, as the paper's footnote says
it was implemented (vertical ignored). CIRCULAR applies them to the magnitude of
the planar displacement and velocity, the paper's proposed future work: the band
and the limit no longer depend on direction. With the rectangular band a diagonal
push needs sqrt(2) δ_db before anything moves, and its speed can reach
sqrt(2) v_max; the safety supervisor caps the resulting speed separately.

The optional yaw term (not in the paper, off unless k_yaw > 0) treats the end
effector's heading in the base frame the same way, with its own band and limit.
"""

from __future__ import annotations

import math

import numpy as np

from gateway.config import Condition, DeadbandShape
from gateway.kinematics.frames import Pose, Twist2D, Vec3, reference_point_in_base, reference_point_xyz, relative_yaw, wrap_angle

__all__ = ["DisplacementController", "NotZeroedError", "deadband_velocity", "deadband_scalar"]


class NotZeroedError(RuntimeError):
    """step() was called before zero() captured p_{b->e,0}; call zero() with the arm at rest first."""


def deadband_scalar(delta: float, k: float, band: float, limit: float) -> float:
    """Eqs. 3-4 on one axis."""
    magnitude = abs(delta)
    if magnitude <= band:
        return 0.0
    v = k * (magnitude - band)
    return math.copysign(min(v, limit), delta)


def deadband_velocity(delta_p_xy: tuple[float, float], condition: Condition) -> tuple[float, float]:
    """v_mb (x, y) from the planar displacement Δp (x, y) under the condition's band shape."""
    dx, dy = delta_p_xy
    if condition.deadband_shape is DeadbandShape.RECTANGULAR:
        return (
            deadband_scalar(dx, condition.k_p, condition.delta_db, condition.v_max),
            deadband_scalar(dy, condition.k_p, condition.delta_db, condition.v_max),
        )
    magnitude = math.hypot(dx, dy)
    if magnitude <= condition.delta_db:
        return 0.0, 0.0
    speed = min(condition.k_p * (magnitude - condition.delta_db), condition.v_max)
    return speed * dx / magnitude, speed * dy / magnitude


class DisplacementController:
    """Algorithm 1 as a small state object: ``zero`` captures the rest pose, ``step`` maps to a twist.

    Inputs are body poses in the world (base body and end-effector body, after the
    tracker offsets); the reference point (CMO centre or end effector) comes from
    the condition. Changing the condition drops the zero, because p_{b->e,0} is the
    rest position of the *chosen* point.
    """

    def __init__(self, condition: Condition, ee_to_cmo_centre: Pose) -> None:
        self._condition = condition
        self._ee_to_cmo_centre = ee_to_cmo_centre
        self._p0: Vec3 | None = None
        self._yaw0 = 0.0
        self._delta_p: Vec3 = (0.0, 0.0, 0.0)

    @property
    def condition(self) -> Condition:
        return self._condition

    @property
    def zeroed(self) -> bool:
        return self._p0 is not None

    @property
    def p0(self) -> np.ndarray | None:
        """p_{b->e,0}^{mb} of the chosen reference point, or None before zero()."""
        return None if self._p0 is None else np.array(self._p0)

    @property
    def delta_p(self) -> np.ndarray:
        """The last Δp^{mb} (x, y, z; z is measured but never used)."""
        return np.array(self._delta_p)

    @property
    def delta_p_xyz(self) -> Vec3:
        """``delta_p`` as three floats."""
        return self._delta_p

    def set_condition(self, condition: Condition) -> None:
        """New set, new parameters; the next step needs a fresh zero()."""
        self._condition = condition
        self._p0 = None

    def reference_point(self, base: Pose, end_effector: Pose) -> np.ndarray:
        """p_{b->ref,t}^{mb} for the condition's reference point."""
        return reference_point_in_base(base, end_effector, self._condition.reference_point, self._ee_to_cmo_centre)

    def zero(self, base: Pose, end_effector: Pose) -> np.ndarray:
        """Algorithm 1 line 1: capture p_{b->e,0}^{mb} (and the rest heading); returns it."""
        self._p0 = reference_point_xyz(base, end_effector, self._condition.reference_point, self._ee_to_cmo_centre)
        self._yaw0 = relative_yaw(base, end_effector)
        self._delta_p = (0.0, 0.0, 0.0)
        return np.array(self._p0)

    def step(self, base: Pose, end_effector: Pose) -> Twist2D:
        """Algorithm 1 lines 3-12 for one tick: the base twist command in the base frame."""
        if self._p0 is None:
            raise NotZeroedError("DisplacementController.step before zero(): capture p_{b->e,0} with the arm at rest")
        c = self._condition
        x, y, z = reference_point_xyz(base, end_effector, c.reference_point, self._ee_to_cmo_centre)
        x0, y0, z0 = self._p0
        self._delta_p = (x - x0, y - y0, z - z0)
        v_x, v_y = deadband_velocity((x - x0, y - y0), c)
        omega = 0.0
        if c.k_yaw > 0.0:
            d_yaw = wrap_angle(relative_yaw(base, end_effector) - self._yaw0)
            omega = deadband_scalar(d_yaw, c.k_yaw, c.delta_db_yaw, c.omega_max)
        return Twist2D(v_x, v_y, omega)
