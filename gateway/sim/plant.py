"""Simulated robot: a planar plant (base, compliant arm, CMO) and the bellows joints for MRAC.

Pure: no clocks or I/O; the caller passes the time step. Two models:

``PlanarPlant`` - what the displacement controller acts on. The base is a kinematic
holonomic body that follows the commanded twist through an acceleration limit (the
ODrive velocity ramp, see ``swerve.accel_from_vel_ramp``); its wheels are strong
enough that the arm's reaction does not slow it. The arm is a planar spring-damper
(x, y in the base frame, plus yaw) between its rest point on the base and the end
effector, with the stiffness preset's values. The CMO is a rigid plate fixed to the
end effector (11 kg, 1.37 m x 0.55 m); the participant's force and torque act at the
handles. Tracker poses are produced on request by solving the arm's
constant-curvature model (with extensible bellows) for the joint angles and lengths,
nearest the rest configuration, that put the end effector where the spring model has
it (x, y, yaw, at the rest height; roll and pitch follow from the arm), so the Δp and
joint-angle estimators see one consistent arm.

``ArmJointsSim`` - the six bellows coordinates as independent second-order systems
with an unknown load torque, driven by chamber pressures; MRAC is tested on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gateway.config import ArmGeometry, JointSimParams, PlantParams, StiffnessPreset
from gateway.kinematics.constant_curvature import arm_forward, joint_rotation, joint_transform_position
from gateway.kinematics.frames import Pose, Twist2D, quat_from_yaw, quat_mul, tracker_pose_from_body, wrap_angle, yaw_of

__all__ = ["ArmJointsSim", "PlanarPlant", "PlantState", "TrackerPoses"]


def _rot(yaw: float, x: float, y: float) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return c * x - s * y, s * x + c * y


@dataclass(frozen=True)
class PlantState:
    """Everything a simulated sensor could read, at one instant (world frame unless noted)."""

    t_s: float
    base_pose: Pose
    base_twist: Twist2D  # actual, base frame
    ee_pose: Pose
    cmo_pose: Pose  # the CMO centre
    cmo_velocity: tuple[float, float, float]  # (v_x, v_y, yaw rate), world
    arm_displacement: tuple[float, float, float]  # end effector from its rest, base frame (x, y, yaw)
    human_force: tuple[float, float]  # at the handles, world, N
    human_torque: float  # N m about z
    arm_force: tuple[float, float]  # the arm on the CMO at the end effector, world, N


@dataclass(frozen=True)
class TrackerPoses:
    """What the VIVE trackers would read: base, end effector, and both disks of every joint."""

    base: Pose
    end_effector: Pose
    joint_bases: tuple[Pose, ...]
    joint_tips: tuple[Pose, ...]
    q: np.ndarray  # the joint angles the poses were generated from (ground truth)
    joint_lengths: np.ndarray  # and the bellows' arc lengths


class PlanarPlant:
    """Base + arm spring-damper + CMO, stepped with ``step(twist_cmd, force, torque, dt)``."""

    def __init__(self, params: PlantParams, preset: StiffnessPreset, q_rest: tuple[float, ...], base_pose: Pose | None = None) -> None:
        self._p = params
        self._preset = preset
        self._q_rest = np.array(q_rest, dtype=float)
        rest = arm_forward(self._q_rest, params.arm).end_effector
        r = rest.rotation
        if abs(r[2, 0]) > 1e-6 or abs(r[2, 1]) > 1e-6:
            raise ValueError("PlanarPlant needs an arm rest pose that holds the end effector level (z up)")
        self._rest = rest  # T_base_ee at rest
        self._rest_yaw = yaw_of(rest.quaternion)
        self._r_ec = (float(params.cmo.ee_to_centre.position[0]), float(params.cmo.ee_to_centre.position[1]))
        self._r_eh = (float(params.cmo.ee_to_handles.position[0]), float(params.cmo.ee_to_handles.position[1]))
        base = base_pose if base_pose is not None else Pose.identity()
        self._xb, self._yb, self._psib = float(base.position[0]), float(base.position[1]), base.yaw
        self._twist = Twist2D()
        # CMO state: centre position, yaw, and their rates, starting at rest.
        ax, ay = self._anchor()
        self._psic = self._psib + self._rest_yaw
        ox, oy = _rot(self._psic, *self._r_ec)
        self._xc, self._yc = ax + ox, ay + oy
        self._vxc = self._vyc = self._wc = 0.0
        self._t = 0.0
        self._force = (0.0, 0.0)
        self._torque = 0.0
        self._arm_force = (0.0, 0.0)
        self._x_rest = np.concatenate([self._q_rest, np.ones(len(params.arm.joint_lengths))])
        self._x_arm = self._x_rest.copy()
        self._state = self._read()

    # ----------------------------------------------------------------- geometry

    def _anchor(self) -> tuple[float, float]:
        rx, ry = _rot(self._psib, float(self._rest.position[0]), float(self._rest.position[1]))
        return self._xb + rx, self._yb + ry

    def _ee_xy(self) -> tuple[float, float]:
        ox, oy = _rot(self._psic, *self._r_ec)
        return self._xc - ox, self._yc - oy

    @property
    def preset(self) -> StiffnessPreset:
        return self._preset

    def set_stiffness(self, preset: StiffnessPreset) -> None:
        self._preset = preset

    # ----------------------------------------------------------------- dynamics

    def step(self, twist_cmd: Twist2D, human_force: tuple[float, float], human_torque: float, dt: float) -> PlantState:
        """Advance by dt under the commanded base twist and the participant's wrench at the handles."""
        if dt <= 0.0:
            raise ValueError(f"PlanarPlant.step needs dt > 0, got {dt}")
        n = max(1, math.ceil(dt / self._p.substep_s - 1e-9))
        h = dt / n
        self._force = (float(human_force[0]), float(human_force[1]))
        self._torque = float(human_torque)
        for _ in range(n):
            self._substep(twist_cmd, h)
        self._t += dt
        self._state = self._read()
        return self._state

    def _substep(self, cmd: Twist2D, h: float) -> None:
        p, k = self._p, self._preset
        # Base: rate-limited twist, then pose.
        dvx, dvy = cmd.v_x - self._twist.v_x, cmd.v_y - self._twist.v_y
        dv = math.hypot(dvx, dvy)
        lim = p.base_accel_max * h
        if dv > lim:
            dvx, dvy = dvx * lim / dv, dvy * lim / dv
        dw = max(-p.base_yaw_accel_max * h, min(p.base_yaw_accel_max * h, cmd.omega - self._twist.omega))
        tw = Twist2D(self._twist.v_x + dvx, self._twist.v_y + dvy, self._twist.omega + dw)
        self._twist = tw
        wx, wy = _rot(self._psib, tw.v_x, tw.v_y)
        self._xb += wx * h
        self._yb += wy * h
        self._psib += tw.omega * h

        # Arm: spring-damper in the base frame between its rest point and the end effector.
        ax, ay = self._anchor()
        rrx, rry = _rot(self._psib, float(self._rest.position[0]), float(self._rest.position[1]))
        vax, vay = wx - tw.omega * rry, wy + tw.omega * rrx
        ex, ey = self._ee_xy()
        ocx, ocy = _rot(self._psic, *self._r_ec)  # end effector -> centre, world
        vex, vey = self._vxc + self._wc * ocy, self._vyc - self._wc * ocx
        dx, dy = _rot(-self._psib, ex - ax, ey - ay)
        dvx_b, dvy_b = _rot(-self._psib, vex - vax, vey - vay)
        fbx = -k.k_xy[0] * dx - k.c_xy[0] * dvx_b
        fby = -k.k_xy[1] * dy - k.c_xy[1] * dvy_b
        fax, fay = _rot(self._psib, fbx, fby)
        d_yaw = wrap_angle(self._psic - self._psib - self._rest_yaw)
        tau_arm = -k.k_yaw * d_yaw - k.c_yaw * (self._wc - tw.omega)
        self._arm_force = (fax, fay)

        # CMO: rigid body about its centre, forces at the end effector and the handles.
        fhx, fhy = self._force
        ohx, ohy = _rot(self._psic, self._r_eh[0] - self._r_ec[0], self._r_eh[1] - self._r_ec[1])
        torque = (ohx * fhy - ohy * fhx) + (-ocx * fay + ocy * fax) + tau_arm + self._torque
        m, inertia = p.cmo.mass, p.cmo.yaw_inertia
        self._vxc += (fhx + fax) / m * h
        self._vyc += (fhy + fay) / m * h
        self._wc += torque / inertia * h
        self._xc += self._vxc * h
        self._yc += self._vyc * h
        self._psic += self._wc * h

    # ----------------------------------------------------------------- readings

    @property
    def state(self) -> PlantState:
        return self._state

    def _read(self) -> PlantState:
        base = Pose.from_xy_yaw(self._xb, self._yb, self._psib)
        ex, ey = self._ee_xy()
        d_yaw = wrap_angle(self._psic - self._psib - self._rest_yaw)
        ee_q = quat_mul(quat_from_yaw(self._psib + d_yaw), self._rest.quaternion)
        ee = Pose(np.array([ex, ey, float(self._rest.position[2])]), ee_q)
        cmo = ee * self._p.cmo.ee_to_centre
        ax, ay = self._anchor()
        dx, dy = _rot(-self._psib, ex - ax, ey - ay)
        return PlantState(
            t_s=self._t,
            base_pose=base,
            base_twist=self._twist,
            ee_pose=ee,
            cmo_pose=cmo,
            cmo_velocity=(self._vxc, self._vyc, self._wc),
            arm_displacement=(dx, dy, d_yaw),
            human_force=self._force,
            human_torque=self._torque,
            arm_force=self._arm_force,
        )

    def tracker_poses(self) -> TrackerPoses:
        """Tracker readings for the current state (solves the arm's joint angles; not free, call when needed)."""
        st = self.state
        d = st.arm_displacement
        rest = self._rest.position
        target = np.array([float(rest[0]) + d[0], float(rest[1]) + d[1], float(rest[2]), self._rest_yaw + d[2]])
        self._x_arm = _solve_arm(self._x_arm, self._x_rest, target, self._p.arm)
        q, lengths = self._x_arm[:6], np.asarray(self._p.arm.joint_lengths) * self._x_arm[6:]
        frames = arm_forward(q, self._p.arm, lengths)
        base = st.base_pose
        offsets = self._p.trackers
        return TrackerPoses(
            base=tracker_pose_from_body(base, offsets.base),
            end_effector=tracker_pose_from_body(base * frames.end_effector, offsets.end_effector),
            joint_bases=tuple(base * f for f in frames.joint_bases),
            joint_tips=tuple(base * f for f in frames.joint_tips),
            q=q.copy(),
            joint_lengths=lengths,
        )


def _matrix(pose: Pose) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = pose.rotation
    t[:3, 3] = pose.position
    return t


def _ee_features(x: np.ndarray, arm: ArmGeometry) -> np.ndarray:
    """(x, y, z, yaw) of the end effector for x = (q (6), arc lengths / rest lengths (3)).

    The same chain as ``arm_forward`` in 4 x 4 matrices: this runs inside the solver's
    finite differences, where building Pose objects would dominate.
    """
    t = _matrix(arm.mount)
    joint = np.eye(4)
    for j, length in enumerate(arm.joint_lengths):
        u, v = x[2 * j], x[2 * j + 1]
        joint[:3, :3] = joint_rotation(u, v)
        joint[:3, 3] = joint_transform_position(u, v, length * x[6 + j])
        t = t @ joint
        if j < len(arm.link_lengths):
            t[:3, 3] += t[:3, 2] * arm.link_lengths[j]
    t = t @ _matrix(arm.tip_to_ee)
    return np.array([t[0, 3], t[1, 3], t[2, 3], math.atan2(t[1, 0], t[0, 0])])


def _solve_arm(x0: np.ndarray, x_rest: np.ndarray, target: np.ndarray, arm: ArmGeometry) -> np.ndarray:
    """Joint angles and bellows extensions that put the end effector at (x, y, z, yaw), nearest rest.

    Minimum-norm Gauss-Newton: each step solves the linearised constraint for the point
    nearest the rest configuration, x <- x_rest + J^+ (r - J (x_rest - x)); warm-started
    from the previous solution it converges in a few steps. Roll and pitch follow.
    """
    x = x0.copy()
    jac = np.empty((4, x.size))
    for _ in range(30):
        f = _ee_features(x, arm)
        r = target - f
        r[3] = wrap_angle(r[3])
        for i in range(x.size):
            dx = np.zeros(x.size)
            dx[i] = 1e-7
            jac[:, i] = (_ee_features(x + dx, arm) - f) / 1e-7
        x_new = x_rest + np.linalg.pinv(jac) @ (r - jac @ (x_rest - x))
        done = np.max(np.abs(x_new - x)) < 1e-7 and np.max(np.abs(r)) < 1e-9
        x = x_new
        if done:
            break
    return x


class ArmJointsSim:
    """Six bellows coordinates driven by chamber pressures (3 joints x [u+, u-, v+, v-])."""

    def __init__(self, params: JointSimParams, q0: np.ndarray, substep_s: float = 0.001) -> None:
        self._p = params
        self.q = np.array(q0, dtype=float)
        self.qdot = np.zeros_like(self.q)
        self.load = np.zeros_like(self.q)  # unknown to the controller (the CMO's weight, a push)
        self._substep = substep_s

    def step(self, pressures_kpa: np.ndarray, dt: float) -> np.ndarray:
        """Advance by dt holding the pressures; returns the new joint angles."""
        pr = np.asarray(pressures_kpa, dtype=float).reshape(-1, 4)
        drive = self._p.torque_per_kpa * 0.5 * np.stack([pr[:, 0] - pr[:, 1], pr[:, 2] - pr[:, 3]], axis=1).reshape(-1)
        n = max(1, math.ceil(dt / self._substep - 1e-9))
        h = dt / n
        p = self._p
        for _ in range(n):
            acc = (drive - p.damping * self.qdot - p.stiffness * (self.q - p.rest) - self.load) / p.inertia
            self.qdot = self.qdot + acc * h
            self.q = self.q + self.qdot * h
        return self.q.copy()
