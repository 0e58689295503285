"""Simulated robot: a planar plant (base, compliant arm, CMO) and the bellows joints for MRAC.

Pure: no clocks or I/O; the caller passes the time step. Two models:

``PlanarPlant`` - what the displacement controller acts on. The base is a kinematic
holonomic body that follows the commanded twist through an acceleration limit (the
ODrive velocity ramp, see ``swerve.accel_from_vel_ramp``); its wheels are strong
enough that the arm's reaction does not slow it. The arm is a planar spring-damper
(x, y in the base frame, plus yaw) between its rest point on the base and the end
effector, with the stiffness preset's values; ``PlantParams.k_y_scale`` makes it stiffer
sideways and in twist than along the arm, and ``bellows_bias`` stiffer when pushed toward the
base than when pulled (both 1 and 0 by default; the paper's direction effects, docs/simulation.md). The CMO is a rigid plate fixed to the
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
from collections.abc import Sequence
from dataclasses import dataclass
from operator import mul, sub

import numpy as np

from gateway.config import ArmGeometry, JointSimParams, PlantParams, StiffnessPreset
from gateway.kinematics.constant_curvature import arm_forward
from gateway.kinematics.frames import Pose, Twist2D, tracker_pose_from_body, wrap_angle

__all__ = ["ArmJointsSim", "PlanarPlant", "PlantState", "TrackerPoses"]

# The arm's inverse kinematics runs its forward model and Jacobian a few times per solve;
# these plain-float helpers (rotation matrices row-major 9-tuples) keep numpy's per-call
# overhead on 3-vectors out of it. Poses themselves are ``frames.Pose`` (floats inside).
Vec3 = tuple[float, float, float]
Mat3 = tuple[float, float, float, float, float, float, float, float, float]
Frame = tuple[Mat3, Vec3]  # (rotation, position): T_a_b


def _rot(yaw: float, x: float, y: float) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return c * x - s * y, s * x + c * y


def _mat_quat(m: Mat3) -> tuple[float, float, float, float]:
    """Quaternion (w >= 0) of a rotation matrix (as ``frames.quat_from_matrix``; Pose normalises it)."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = ((m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = (0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s)
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s)
    return (-q[0], -q[1], -q[2], -q[3]) if q[3] < 0 else q


def _mm(a: Mat3, b: Mat3) -> Mat3:
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = b
    return (a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8,
            a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8,
            a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8)


def _mv(m: Mat3, v: Sequence[float]) -> Vec3:
    x, y, z = v
    return (m[0] * x + m[1] * y + m[2] * z, m[3] * x + m[4] * y + m[5] * z, m[6] * x + m[7] * y + m[8] * z)


def _compose(a: Frame, b: Frame) -> Frame:
    """T_a_c = T_a_b * T_b_c."""
    ra, pa = a
    rb, pb = b
    q = _mv(ra, pb)
    return _mm(ra, rb), (pa[0] + q[0], pa[1] + q[1], pa[2] + q[2])


@dataclass(frozen=True, slots=True)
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
        self._chain = _ArmChain(params.arm)
        self._q_rest = np.array(q_rest, dtype=float)
        rest = arm_forward(self._q_rest, params.arm).end_effector
        r = rest.rotation
        if abs(r[2, 0]) > 1e-6 or abs(r[2, 1]) > 1e-6:
            raise ValueError("PlanarPlant needs an arm rest pose that holds the end effector level (z up)")
        self._rest_xyz = rest.xyz  # T_base_ee at rest
        self._rest_q = rest.xyzw
        self._rest_yaw = rest.yaw
        self._cmo_inertia = params.cmo.yaw_inertia
        self._r_ec = (float(params.cmo.ee_to_centre.position[0]), float(params.cmo.ee_to_centre.position[1]))
        self._r_eh = (float(params.cmo.ee_to_handles.position[0]), float(params.cmo.ee_to_handles.position[1]))
        if base_pose is None:  # where the base must stand for the CMO to start at params.cmo_start
            cx, cy, cyaw = params.cmo_start
            psib = cyaw - self._rest_yaw
            rx, ry = _rot(psib, self._rest_xyz[0], self._rest_xyz[1])
            ox, oy = _rot(cyaw, *self._r_ec)
            base_pose = Pose.from_xy_yaw(cx - rx - ox, cy - ry - oy, psib)
        self._xb, self._yb, self._psib = float(base_pose.position[0]), float(base_pose.position[1]), base_pose.yaw
        self._vx = self._vy = self._w = 0.0  # the base's actual twist, base frame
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
        self._x_rest = [float(v) for v in self._q_rest] + [1.0] * len(params.arm.joint_lengths)
        self._x_arm = list(self._x_rest)
        self._x_arm_before = self._x_arm  # the solution before last: with the last, the start of the next solve
        self._state = self._read()

    # ----------------------------------------------------------------- geometry

    def _anchor(self) -> tuple[float, float]:
        rx, ry = _rot(self._psib, self._rest_xyz[0], self._rest_xyz[1])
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
        self._substeps(twist_cmd.v_x, twist_cmd.v_y, twist_cmd.omega, h, n)
        self._t += dt
        self._state = self._read()
        return self._state

    def _substeps(self, cmd_vx: float, cmd_vy: float, cmd_w: float, h: float, n: int) -> None:
        """n explicit Euler substeps of h; the state is kept in locals meanwhile (the plant's inner loop)."""
        p, k = self._p, self._preset
        kx, ky, cx, cy, k_yaw, c_yaw = k.k_xy[0], k.k_xy[1] * p.k_y_scale, k.c_xy[0], k.c_xy[1], k.k_yaw * p.k_y_scale, k.c_yaw
        kx_in = kx * (1.0 + p.bellows_bias)  # pushed toward the base, the bellows are stiffer
        lim = p.base_accel_max * h
        yaw_lim = p.base_yaw_accel_max * h
        m, inertia = p.cmo.mass, self._cmo_inertia
        rx, ry = self._rest_xyz[0], self._rest_xyz[1]
        ecx, ecy = self._r_ec
        hx, hy = self._r_eh[0] - ecx, self._r_eh[1] - ecy
        fhx, fhy = self._force
        torque_h, rest_yaw = self._torque, self._rest_yaw
        vx, vy, w = self._vx, self._vy, self._w
        xb, yb, psib = self._xb, self._yb, self._psib
        xc, yc, psic, vxc, vyc, wc = self._xc, self._yc, self._psic, self._vxc, self._vyc, self._wc
        fax = fay = 0.0
        c, s = math.cos(psib), math.sin(psib)
        for _ in range(n):
            # Base: rate-limited twist, then pose.
            dvx, dvy = cmd_vx - vx, cmd_vy - vy
            dv = math.hypot(dvx, dvy)
            if dv > lim:
                dvx, dvy = dvx * lim / dv, dvy * lim / dv
            dw = max(-yaw_lim, min(yaw_lim, cmd_w - w))
            vx, vy, w = vx + dvx, vy + dvy, w + dw
            wx, wy = c * vx - s * vy, s * vx + c * vy
            xb += wx * h
            yb += wy * h
            psib += w * h

            # Arm: spring-damper in the base frame between its rest point and the end effector.
            c, s = math.cos(psib), math.sin(psib)
            rrx, rry = c * rx - s * ry, s * rx + c * ry
            ax, ay = xb + rrx, yb + rry
            vax, vay = wx - w * rry, wy + w * rrx
            cc, sc = math.cos(psic), math.sin(psic)
            ocx, ocy = cc * ecx - sc * ecy, sc * ecx + cc * ecy  # end effector -> centre, world
            ex, ey = xc - ocx, yc - ocy
            vex, vey = vxc + wc * ocy, vyc - wc * ocx
            ux, uy = ex - ax, ey - ay
            dx, dy = c * ux + s * uy, -s * ux + c * uy  # by -psib
            ux, uy = vex - vax, vey - vay
            dvx_b, dvy_b = c * ux + s * uy, -s * ux + c * uy
            fbx = -(kx_in if dx < 0.0 else kx) * dx - cx * dvx_b
            fby = -ky * dy - cy * dvy_b
            fax, fay = c * fbx - s * fby, s * fbx + c * fby
            d_yaw = wrap_angle(psic - psib - rest_yaw)
            tau_arm = -k_yaw * d_yaw - c_yaw * (wc - w)

            # CMO: rigid body about its centre, forces at the end effector and the handles.
            ohx, ohy = cc * hx - sc * hy, sc * hx + cc * hy
            torque = (ohx * fhy - ohy * fhx) + (-ocx * fay + ocy * fax) + tau_arm + torque_h
            vxc += (fhx + fax) / m * h
            vyc += (fhy + fay) / m * h
            wc += torque / inertia * h
            xc += vxc * h
            yc += vyc * h
            psic += wc * h
        self._vx, self._vy, self._w = vx, vy, w
        self._xb, self._yb, self._psib = xb, yb, psib
        self._xc, self._yc, self._psic, self._vxc, self._vyc, self._wc = xc, yc, psic, vxc, vyc, wc
        self._arm_force = (fax, fay)

    # ----------------------------------------------------------------- readings

    @property
    def state(self) -> PlantState:
        return self._state

    def _read(self) -> PlantState:
        base = Pose.from_xy_yaw(self._xb, self._yb, self._psib)
        ex, ey = self._ee_xy()
        d_yaw = wrap_angle(self._psic - self._psib - self._rest_yaw)
        # The end effector: the rest orientation turned about z by the base's heading and the arm's yaw.
        half = (self._psib + d_yaw) / 2.0
        sz, cz = math.sin(half), math.cos(half)
        rx, ry, rz, rw = self._rest_q
        ee_q = (cz * rx - sz * ry, cz * ry + sz * rx, cz * rz + sz * rw, cz * rw - sz * rz)  # (0, 0, sz, cz) ⊗ rest
        ee = Pose((ex, ey, self._rest_xyz[2]), ee_q)
        cmo = ee * self._p.cmo.ee_to_centre
        ax, ay = self._anchor()
        dx, dy = _rot(-self._psib, ex - ax, ey - ay)
        return PlantState(
            t_s=self._t,
            base_pose=base,
            base_twist=Twist2D(self._vx, self._vy, self._w),
            ee_pose=ee,
            cmo_pose=cmo,
            cmo_velocity=(self._vxc, self._vyc, self._wc),
            arm_displacement=(dx, dy, d_yaw),
            human_force=self._force,
            human_torque=self._torque,
            arm_force=self._arm_force,
        )

    def _solve(self) -> tuple[list[float], list[float], list[Frame], list[Frame], Frame]:
        """The arm's joint coordinates for the current state, and its frames in the base (IK, warm-started)."""
        d = self._state.arm_displacement
        rest = self._rest_xyz
        target = (rest[0] + d[0], rest[1] + d[1], rest[2], self._rest_yaw + d[2])
        # Start from the last two solutions extrapolated (the arm moves smoothly between the
        # link trackers' samples): a step or two fewer than starting from the last one.
        start = [2.0 * a - b for a, b in zip(self._x_arm, self._x_arm_before)]
        self._x_arm_before, self._x_arm = self._x_arm, self._chain.solve(start, self._x_rest, target)
        n = len(self._p.arm.joint_lengths)
        q, scale = self._x_arm[:2 * n], self._x_arm[2 * n:]
        bases, tips, ee = self._chain.frames(self._x_arm)
        return q, [length * s for length, s in zip(self._p.arm.joint_lengths, scale, strict=True)], bases, tips, ee

    def _in_world(self, frame: Frame) -> Pose:
        r, p = frame
        return self._state.base_pose * Pose(p, _mat_quat(r))

    def joint_tips_in_world(self) -> tuple[Pose, ...]:
        """The tip disk of every joint in the world, where the link trackers sit (solves the arm's joint angles)."""
        _q, _lengths, _bases, tips, _ee = self._solve()
        return tuple(self._in_world(f) for f in tips)

    def tracker_poses(self) -> TrackerPoses:
        """Tracker readings for the current state (solves the arm's joint angles; not free, call when needed)."""
        q, lengths, bases, tips, ee = self._solve()
        offsets = self._p.trackers
        return TrackerPoses(
            base=tracker_pose_from_body(self._state.base_pose, offsets.base),
            end_effector=tracker_pose_from_body(self._in_world(ee), offsets.end_effector),
            joint_bases=tuple(self._in_world(f) for f in bases),
            joint_tips=tuple(self._in_world(f) for f in tips),
            q=np.array(q),
            joint_lengths=np.array(lengths),
        )


def _sinc_terms(phi: float) -> tuple[float, float]:
    """sin(phi)/phi and (1 - cos phi)/phi^2, by series near zero (as in constant_curvature)."""
    if phi < 1e-4:
        p2 = phi * phi
        return 1.0 - p2 / 6.0, 0.5 - p2 / 24.0
    return math.sin(phi) / phi, (1.0 - math.cos(phi)) / (phi * phi)


def _sinc_slopes(phi: float) -> tuple[float, float]:
    """(d/dphi of the two ``_sinc_terms``) / phi, for their derivatives along u and v; series near zero."""
    p2 = phi * phi
    if phi < 0.1:
        return -1.0 / 3.0 + p2 / 30.0 - p2 * p2 / 840.0, -1.0 / 12.0 + p2 / 180.0 - p2 * p2 / 6720.0
    s, c = math.sin(phi), math.cos(phi)
    return (phi * c - s) / (p2 * phi), (phi * s - 2.0 * (1.0 - c)) / (p2 * p2)


class _ArmChain:
    """The constant-curvature arm of ``arm_forward`` in plain floats, with its analytic Jacobian.

    x = (u0, v0, u1, v1, ..., arc length / rest length of each joint). The features are
    the end effector's (x, y, z, yaw) in the base frame.
    """

    def __init__(self, arm: ArmGeometry) -> None:
        self._n = len(arm.joint_lengths)
        self._lengths = tuple(float(v) for v in arm.joint_lengths)
        self._links = tuple(float(v) for v in arm.link_lengths)
        self._mount: Frame = (arm.mount.rotation_rows, arm.mount.xyz)
        self._tip_to_ee: Frame = (arm.tip_to_ee.rotation_rows, arm.tip_to_ee.xyz)

    @staticmethod
    def _joint(u: float, v: float, length: float) -> tuple[Mat3, Vec3, float, float]:
        a, b = _sinc_terms(math.hypot(u, v))
        rot = (1.0 - b * v * v, b * u * v, a * v,
               b * u * v, 1.0 - b * u * u, -a * u,
               -a * v, a * u, 1.0 - b * (u * u + v * v))
        return rot, (length * v * b, -length * u * b, length * a), a, b

    def frames(self, x: Sequence[float]) -> tuple[list[Frame], list[Frame], Frame]:
        """Every joint's base and tip disk, and the end effector, in the base frame (``arm_forward``)."""
        bases: list[Frame] = []
        tips: list[Frame] = []
        frame = self._mount
        for j in range(self._n):
            bases.append(frame)
            rot, pos, _a, _b = self._joint(x[2 * j], x[2 * j + 1], self._lengths[j] * x[2 * self._n + j])
            frame = _compose(frame, (rot, pos))
            tips.append(frame)
            if j < len(self._links):
                r, p = frame
                link = self._links[j]
                frame = (r, (p[0] + r[2] * link, p[1] + r[5] * link, p[2] + r[8] * link))
        return bases, tips, _compose(frame, self._tip_to_ee)

    def features(self, x: Sequence[float]) -> tuple[Vec3, float, list[list[float]]]:
        """End-effector position, yaw, and d(x, y, z, yaw)/dx (4 rows), at x.

        d/dθ of the end effector for a coordinate θ of joint j is P_j (dJ_j/dθ) S_j, with P_j
        the base disk's frame and S_j the end effector seen from the tip disk; written out
        entry by entry (the inner loop of the solver).
        """
        n = self._n
        lengths, links = self._lengths, self._links
        prefix: list[Mat3] = []
        joints: list[tuple[Mat3, Vec3, float, float]] = []
        r, (px, py, pz) = self._mount
        for j in range(n):
            prefix.append(r)
            jr, (qx, qy, qz), a, b = joint = self._joint(x[2 * j], x[2 * j + 1], lengths[j] * x[2 * n + j])
            joints.append(joint)
            r0, r1, r2, r3, r4, r5, r6, r7, r8 = r
            px += r0 * qx + r1 * qy + r2 * qz
            py += r3 * qx + r4 * qy + r5 * qz
            pz += r6 * qx + r7 * qy + r8 * qz
            r = _mm(r, jr)
            if j < len(links):
                link = links[j]
                px, py, pz = px + r[2] * link, py + r[5] * link, pz + r[8] * link
        er, ep = self._tip_to_ee
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = r
        ex, ey, ez = ep
        pos = (px + r0 * ex + r1 * ey + r2 * ez, py + r3 * ex + r4 * ey + r5 * ez, pz + r6 * ex + r7 * ey + r8 * ez)
        t00 = r0 * er[0] + r1 * er[3] + r2 * er[6]
        t10 = r3 * er[0] + r4 * er[3] + r5 * er[6]
        yaw_den = t00 * t00 + t10 * t10
        size = 3 * n
        jx, jy, jz, jw = [0.0] * size, [0.0] * size, [0.0] * size, [0.0] * size
        # Backward: the end effector seen from each joint's tip disk (position, and its x axis).
        sx, sy, sz = ep
        cx, cy, cz = er[0], er[3], er[6]
        for j in range(n - 1, -1, -1):
            if j < len(links):
                sz += links[j]
            jr, (qx, qy, qz), a, b = joints[j]
            u, v = x[2 * j], x[2 * j + 1]
            rest_length = lengths[j]
            length = rest_length * x[2 * n + j]
            big_a, big_b = _sinc_slopes(math.hypot(u, v))
            uu, vv, uv = u * u, v * v, u * v
            k22 = big_b * (uu + vv) + 2.0 * b
            p0, p1, p2, p3, p4, p5, p6, p7, p8 = prefix[j]
            # dR/du and dp/du
            e01 = big_b * uu * v + b * v
            d00, d02, d11, d12 = -big_b * u * vv, big_a * uv, -big_b * uu * u - 2.0 * b * u, -big_a * uu - a
            d20, d21, d22 = -big_a * uv, big_a * uu + a, -k22 * u
            mx = d00 * sx + e01 * sy + d02 * sz + length * big_b * uv
            my = e01 * sx + d11 * sy + d12 * sz - length * (big_b * uu + b)
            mz = d20 * sx + d21 * sy + d22 * sz + length * big_a * u
            wx, wy, wz = d00 * cx + e01 * cy + d02 * cz, e01 * cx + d11 * cy + d12 * cz, d20 * cx + d21 * cy + d22 * cz
            col = 2 * j
            jx[col] = p0 * mx + p1 * my + p2 * mz
            jy[col] = p3 * mx + p4 * my + p5 * mz
            jz[col] = p6 * mx + p7 * my + p8 * mz
            jw[col] = (t00 * (p3 * wx + p4 * wy + p5 * wz) - t10 * (p0 * wx + p1 * wy + p2 * wz)) / yaw_den
            # dR/dv and dp/dv
            e01 = big_b * u * vv + b * u
            d00, d02, d11, d12 = -big_b * vv * v - 2.0 * b * v, big_a * vv + a, -big_b * uu * v, -big_a * uv
            d20, d21, d22 = -big_a * vv - a, big_a * uv, -k22 * v
            mx = d00 * sx + e01 * sy + d02 * sz + length * (big_b * vv + b)
            my = e01 * sx + d11 * sy + d12 * sz - length * big_b * uv
            mz = d20 * sx + d21 * sy + d22 * sz + length * big_a * v
            wx, wy, wz = d00 * cx + e01 * cy + d02 * cz, e01 * cx + d11 * cy + d12 * cz, d20 * cx + d21 * cy + d22 * cz
            col += 1
            jx[col] = p0 * mx + p1 * my + p2 * mz
            jy[col] = p3 * mx + p4 * my + p5 * mz
            jz[col] = p6 * mx + p7 * my + p8 * mz
            jw[col] = (t00 * (p3 * wx + p4 * wy + p5 * wz) - t10 * (p0 * wx + p1 * wy + p2 * wz)) / yaw_den
            # d/d(extension): the arc scales, the rotation does not change
            mx, my, mz = rest_length * v * b, -rest_length * u * b, rest_length * a
            col = 2 * n + j
            jx[col] = p0 * mx + p1 * my + p2 * mz
            jy[col] = p3 * mx + p4 * my + p5 * mz
            jz[col] = p6 * mx + p7 * my + p8 * mz
            # Step back over the joint: the end effector seen from its base disk.
            q0, q1, q2, q3, q4, q5, q6, q7, q8 = jr
            sx, sy, sz = (q0 * sx + q1 * sy + q2 * sz + qx, q3 * sx + q4 * sy + q5 * sz + qy,
                          q6 * sx + q7 * sy + q8 * sz + qz)
            cx, cy, cz = q0 * cx + q1 * cy + q2 * cz, q3 * cx + q4 * cy + q5 * cz, q6 * cx + q7 * cy + q8 * cz
        return pos, math.atan2(t10, t00), [jx, jy, jz, jw]

    def solve(self, x0: Sequence[float], x_rest: Sequence[float], target: Sequence[float]) -> list[float]:
        """Joint angles and bellows extensions that put the end effector at (x, y, z, yaw), nearest rest.

        Minimum-norm Gauss-Newton: each step solves the linearised constraint for the point
        nearest the rest configuration, x <- x_rest + J^+ (r - J (x_rest - x)), with the
        analytic Jacobian (J^+ = J^T (J J^T)^-1, J has full row rank away from a singular
        arm); warm-started it converges in a few steps, to a step below 1e-8 (the joint angles
        then satisfy the minimum-norm condition ten times more closely than the earlier
        finite-difference solver's 1e-7 left them). Roll and pitch follow.
        """
        x = list(x0)
        prev: list[float] | None = None
        for _ in range(30):
            pos, yaw, jac = self.features(x)
            r = (target[0] - pos[0], target[1] - pos[1], target[2] - pos[2], wrap_angle(target[3] - yaw))
            dr = list(map(sub, x_rest, x))
            e = [rk - sum(map(mul, row, dr)) for rk, row in zip(r, jac)]
            j0, j1, j2, j3 = jac
            d01, d02, d03 = sum(map(mul, j0, j1)), sum(map(mul, j0, j2)), sum(map(mul, j0, j3))
            d12, d13, d23 = sum(map(mul, j1, j2)), sum(map(mul, j1, j3)), sum(map(mul, j2, j3))
            gram = [[sum(map(mul, j0, j0)), d01, d02, d03], [d01, sum(map(mul, j1, j1)), d12, d13],
                    [d02, d12, sum(map(mul, j2, j2)), d23], [d03, d13, d23, sum(map(mul, j3, j3))]]
            y = _spd_solve4(gram, e)
            if y is None:  # a singular arm: the pseudo-inverse's least-squares answer
                j_np = np.array(jac)
                x_new = [float(v) for v in np.asarray(x_rest) + np.linalg.pinv(j_np) @ (np.array(r) - j_np @ np.array(dr))]
            else:
                y0, y1, y2, y3 = y
                x_new = [xr + a * y0 + b * y1 + c * y2 + d * y3 for xr, a, b, c, d in zip(x_rest, j0, j1, j2, j3)]
            step = list(map(sub, x_new, x))
            if max(map(abs, step)) < 1e-8 and max(map(abs, r)) < 1e-9:
                return x_new
            # The minimum-norm condition converges linearly: each step is a nearly constant
            # fraction rho of the last along the same line (alternating: rho < 0). Jump the rest
            # of that geometric series (Aitken's extrapolation); the next Gauss-Newton step
            # restores the constraint and is the one the stopping test judges.
            if prev is not None:
                dot = sum(map(mul, step, prev))
                prev_sq = sum(map(mul, prev, prev))
                rho = dot / prev_sq if prev_sq > 0.0 else 0.0
                if -0.5 < rho < 0.5 and dot * dot > 0.81 * prev_sq * sum(map(mul, step, step)):
                    gain = rho / (1.0 - rho)
                    x_new = [v + gain * d for v, d in zip(x_new, step)]
            prev = step
            x = x_new
        return x


def _spd_solve4(a: list[list[float]], b: Sequence[float]) -> tuple[float, float, float, float] | None:
    """Solve A y = b for a symmetric positive-definite 4 x 4 A (Cholesky); None if A is (nearly) singular."""
    (a00, a01, a02, a03), (_, a11, a12, a13), (_, _, a22, a23), (_, _, _, a33) = a
    tiny = 1e-14 * max(a00, a11, a22, a33)
    if a00 <= tiny:
        return None
    l00 = math.sqrt(a00)
    l10, l20, l30 = a01 / l00, a02 / l00, a03 / l00
    s = a11 - l10 * l10
    if s <= tiny:
        return None
    l11 = math.sqrt(s)
    l21, l31 = (a12 - l20 * l10) / l11, (a13 - l30 * l10) / l11
    s = a22 - l20 * l20 - l21 * l21
    if s <= tiny:
        return None
    l22 = math.sqrt(s)
    l32 = (a23 - l30 * l20 - l31 * l21) / l22
    s = a33 - l30 * l30 - l31 * l31 - l32 * l32
    if s <= tiny:
        return None
    l33 = math.sqrt(s)
    z0 = b[0] / l00
    z1 = (b[1] - l10 * z0) / l11
    z2 = (b[2] - l20 * z0 - l21 * z1) / l22
    z3 = (b[3] - l30 * z0 - l31 * z1 - l32 * z2) / l33
    y3 = z3 / l33
    y2 = (z2 - l32 * y3) / l22
    y1 = (z1 - l21 * y2 - l31 * y3) / l11
    y0 = (z0 - l10 * y1 - l20 * y2 - l30 * y3) / l00
    return y0, y1, y2, y3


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
