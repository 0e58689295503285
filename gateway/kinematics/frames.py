"""Quaternions, poses, and the end-effector displacement estimate.

Conventions (project-wide): right-handed, z up, +x forward, +y left, metres,
quaternions stored (x, y, z, w). A ``Pose`` is the transform T_a_b of frame b
expressed in frame a, so ``T_w_b = T_w_a * T_a_b``.

The estimator here is the input side of the paper's Eq. 1: the position of the
controller's reference point (end effector, or CMO centre) relative to a fixed
point b on the mobile base, expressed in the mobile-base frame mb, from the two
VIVE tracker poses in the world frame and the fixed tracker-to-body offsets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

__all__ = [
    "Pose",
    "ReferencePoint",
    "Twist2D",
    "body_pose_from_tracker",
    "quat_conj",
    "quat_from_axis_angle",
    "quat_from_matrix",
    "quat_from_yaw",
    "quat_mul",
    "quat_to_matrix",
    "reference_point_in_base",
    "relative_yaw",
    "tracker_pose_from_body",
    "wrap_angle",
    "yaw_of",
]


def wrap_angle(a: float) -> float:
    """Wrap to (-pi, pi]."""
    w = math.remainder(a, 2.0 * math.pi)
    return math.pi if w == -math.pi else w


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b, (x, y, z, w) order."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate: the inverse rotation of a unit quaternion."""
    return np.array([-q[0], -q[1], -q[2], q[3]])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a (normalised on the way) quaternion."""
    x, y, z, w = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_from_matrix(r: np.ndarray) -> np.ndarray:
    """Quaternion (w >= 0) of a rotation matrix (Shepperd's branch choice, stable everywhere)."""
    m = np.asarray(r, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    out = np.array(q)
    out /= np.linalg.norm(out)
    return -out if out[3] < 0 else out


def quat_from_axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` (rad) about ``axis`` (any non-zero length)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    s = math.sin(angle / 2.0)
    return np.array([a[0] * s, a[1] * s, a[2] * s, math.cos(angle / 2.0)])


def quat_from_yaw(yaw: float) -> np.ndarray:
    """Rotation about +z (the planar heading)."""
    return np.array([0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)])


def yaw_of(q: np.ndarray) -> float:
    """Heading of the frame's x axis projected on the world xy plane."""
    x, y, z, w = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@dataclass(frozen=True)
class Pose:
    """Rigid transform T_a_b: position of b's origin in a, and b's orientation in a."""

    position: np.ndarray
    quaternion: np.ndarray

    def __post_init__(self) -> None:
        p = np.asarray(self.position, dtype=float).reshape(3)
        q = np.asarray(self.quaternion, dtype=float).reshape(4)
        n = float(np.linalg.norm(q))
        if not math.isfinite(n) or n < 1e-9 or not np.all(np.isfinite(p)):
            raise ValueError(f"Pose needs a finite position and a non-zero quaternion, got {p}, {q}")
        object.__setattr__(self, "position", p)
        object.__setattr__(self, "quaternion", q / n)

    @staticmethod
    def identity() -> Pose:
        return Pose(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))

    @staticmethod
    def from_xy_yaw(x: float, y: float, yaw: float, z: float = 0.0) -> Pose:
        return Pose(np.array([x, y, z]), quat_from_yaw(yaw))

    @staticmethod
    def from_matrix(position: np.ndarray, rotation: np.ndarray) -> Pose:
        return Pose(np.asarray(position, dtype=float), quat_from_matrix(rotation))

    @property
    def rotation(self) -> np.ndarray:
        return quat_to_matrix(self.quaternion)

    @property
    def yaw(self) -> float:
        return yaw_of(self.quaternion)

    def __mul__(self, other: Pose) -> Pose:
        """Compose: (T_a_b * T_b_c) = T_a_c."""
        return Pose(
            self.position + self.rotation @ other.position,
            quat_mul(self.quaternion, other.quaternion),
        )

    def inverse(self) -> Pose:
        r_t = self.rotation.T
        return Pose(-r_t @ self.position, quat_conj(self.quaternion))

    def transform_point(self, p: np.ndarray) -> np.ndarray:
        """A point given in frame b, expressed in frame a."""
        return self.position + self.rotation @ np.asarray(p, dtype=float)


@dataclass(frozen=True)
class Twist2D:
    """Planar base twist in the mobile-base frame mb: v_x, v_y (m/s), omega (rad/s)."""

    v_x: float = 0.0
    v_y: float = 0.0
    omega: float = 0.0

    def speed(self) -> float:
        return math.hypot(self.v_x, self.v_y)


class ReferencePoint(str, Enum):
    """Which point's displacement drives the base (a per-condition parameter in the study)."""

    CMO_CENTRE = "cmo_centre"
    END_EFFECTOR = "end_effector"


def body_pose_from_tracker(tracker_in_world: Pose, tracker_to_body: Pose) -> Pose:
    """T_w_body = T_w_tracker * T_tracker_body (the offset is measured once per mounting)."""
    return tracker_in_world * tracker_to_body


def tracker_pose_from_body(body_in_world: Pose, tracker_to_body: Pose) -> Pose:
    """Inverse of ``body_pose_from_tracker``: where a tracker on the body reads (simulation)."""
    return body_in_world * tracker_to_body.inverse()


def reference_point_in_base(
    base: Pose,
    end_effector: Pose,
    reference_point: ReferencePoint,
    ee_to_cmo_centre: Pose,
) -> np.ndarray:
    """p_{b->ref}^{mb}: the reference point relative to the base point b, in the base frame.

    ``base`` and ``end_effector`` are body poses in the world. For the CMO centre the
    rigid offset from the end effector is applied first, so a yaw of the end effector
    moves the CMO centre by the lever arm (that is what makes the two reference points
    behave differently).
    """
    if reference_point is ReferencePoint.CMO_CENTRE:
        point_w = end_effector.transform_point(ee_to_cmo_centre.position)
    else:
        point_w = end_effector.position
    return base.rotation.T @ (point_w - base.position)


def relative_yaw(base: Pose, end_effector: Pose) -> float:
    """Heading of the end effector in the mobile-base frame (for the optional yaw gain)."""
    return yaw_of(quat_mul(quat_conj(base.quaternion), end_effector.quaternion))
