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
from collections.abc import Sequence
from dataclasses import FrozenInstanceError, dataclass
from enum import Enum

import numpy as np

from protocols.records import fast_init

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
    "reference_point_xyz",
    "relative_yaw",
    "tracker_pose_from_body",
    "wrap_angle",
    "yaw_of",
]


def wrap_angle(a: float) -> float:
    """Wrap to (-pi, pi]."""
    w = math.remainder(a, 2.0 * math.pi)
    return math.pi if w == -math.pi else w


Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]
Rot = tuple[float, float, float, float, float, float, float, float, float]  # row-major 3x3


# -- float kernels ---------------------------------------------------------------------
# The control tick composes a handful of poses per tick; numpy's per-call overhead on
# 3- and 4-element arrays is ~20x the arithmetic, so the math is done on Python floats and
# arrays are built only where a caller asks for one. The formulas and their order are the
# numpy versions' (the same IEEE operations), so results agree bit for bit except where
# numpy's 3x3 matrix-vector product fuses a multiply-add (there they differ in the last bit).


def _floats(value: object, n: int) -> tuple[float, ...]:
    """``value`` as n Python floats (an n-vector in any array-like shape numpy reshapes to (n,))."""
    if type(value) is np.ndarray and value.shape == (n,):
        return tuple(map(float, value.tolist()))
    if type(value) in (tuple, list) and len(value) == n:  # type: ignore[arg-type]
        try:
            return tuple(map(float, value))  # type: ignore[call-overload]
        except TypeError:
            pass
    return tuple(map(float, np.asarray(value, dtype=float).reshape(n).tolist()))


def _qmul(a: Quat, b: Quat) -> Quat:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def _qnorm(q: Quat) -> float:
    x, y, z, w = q
    return math.sqrt(x * x + y * y + z * z + w * w)


def _qunit(q: Quat) -> Quat:
    n = _qnorm(q)
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def _qrot(q: Quat) -> Rot:
    """Rotation matrix (row-major) of a quaternion, normalised on the way as ``quat_to_matrix``."""
    x, y, z, w = _qunit(q)
    return (
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    )


def _yaw(q: Quat) -> float:
    x, y, z, w = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


# -- the numpy-facing functions (same results; for callers outside the tick) -------------


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b, (x, y, z, w) order."""
    return np.array(_qmul(_floats(a, 4), _floats(b, 4)))  # type: ignore[arg-type]


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate: the inverse rotation of a unit quaternion."""
    return np.array([-q[0], -q[1], -q[2], q[3]])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a (normalised on the way) quaternion."""
    return np.array(_qrot(_floats(q, 4))).reshape(3, 3)  # type: ignore[arg-type]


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


def _readonly(values: tuple[float, ...], shape: tuple[int, ...] | None = None) -> np.ndarray:
    a = np.array(values)
    if shape is not None:
        a = a.reshape(shape)
    a.flags.writeable = False
    return a


class Pose:
    """Rigid transform T_a_b: position of b's origin in a, and b's orientation in a.

    Immutable. The constructor validates (finite position, non-zero quaternion, which it
    normalises); poses made from poses (``*``, ``inverse``) are valid by construction and
    skip that. ``position``, ``quaternion`` and ``rotation`` are read-only numpy arrays built
    on first use; ``xyz``, ``xyzw`` and ``rotate`` give the same as floats, which is what
    the control tick uses.
    """

    # _p, _q: the values; the rest are computed on first use (unset until then).
    __slots__ = ("_p", "_q", "_r", "_inv", "_pa", "_qa", "_ra")

    _p: Vec3
    _q: Quat
    _r: Rot
    _inv: Pose
    _pa: np.ndarray
    _qa: np.ndarray
    _ra: np.ndarray

    def __init__(self, position: np.ndarray | Sequence[float], quaternion: np.ndarray | Sequence[float]) -> None:
        p = _floats(position, 3)
        q = _floats(quaternion, 4)
        n = _qnorm(q)  # type: ignore[arg-type]
        isfinite = math.isfinite
        if not isfinite(n) or n < 1e-9 or not (isfinite(p[0]) and isfinite(p[1]) and isfinite(p[2])):
            raise ValueError(f"Pose needs a finite position and a non-zero quaternion, got {np.array(p)}, {np.array(q)}")
        _init(self, p, (q[0] / n, q[1] / n, q[2] / n, q[3] / n))  # type: ignore[arg-type]

    @staticmethod
    def _of(p: Vec3, q: Quat) -> Pose:
        """A pose from floats known to be finite, with q normalised here (no validation)."""
        pose = object.__new__(Pose)
        n = _qnorm(q)
        _init(pose, p, (q[0] / n, q[1] / n, q[2] / n, q[3] / n))
        return pose

    @staticmethod
    def identity() -> Pose:
        return Pose._of((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))

    @staticmethod
    def from_xy_yaw(x: float, y: float, yaw: float, z: float = 0.0) -> Pose:
        return Pose((x, y, z), (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)))

    @staticmethod
    def from_matrix(position: np.ndarray, rotation: np.ndarray) -> Pose:
        return Pose(np.asarray(position, dtype=float), quat_from_matrix(rotation))

    # -- values ------------------------------------------------------------------------
    @property
    def xyz(self) -> Vec3:
        return self._p

    @property
    def xyzw(self) -> Quat:
        return self._q

    @property
    def position(self) -> np.ndarray:
        try:
            return self._pa
        except AttributeError:
            a = _readonly(self._p)
            _set_pa(self, a)
            return a

    @property
    def quaternion(self) -> np.ndarray:
        try:
            return self._qa
        except AttributeError:
            a = _readonly(self._q)
            _set_qa(self, a)
            return a

    @property
    def rotation_rows(self) -> Rot:
        """The rotation matrix, row-major, as nine floats (computed once per pose)."""
        try:
            return self._r
        except AttributeError:
            r = _qrot(self._q)
            _set_r(self, r)
            return r

    @property
    def rotation(self) -> np.ndarray:
        try:
            return self._ra
        except AttributeError:
            a = _readonly(self.rotation_rows, (3, 3))
            _set_ra(self, a)
            return a

    @property
    def yaw(self) -> float:
        return _yaw(self._q)

    # -- algebra -----------------------------------------------------------------------
    def rotate(self, x: float, y: float, z: float) -> Vec3:
        """R v: a vector given in frame b, in frame a (no translation)."""
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = self.rotation_rows
        return (r0 * x + r1 * y + r2 * z, r3 * x + r4 * y + r5 * z, r6 * x + r7 * y + r8 * z)

    def unrotate(self, x: float, y: float, z: float) -> Vec3:
        """R^T v: a vector given in frame a, in frame b."""
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = self.rotation_rows
        return (r0 * x + r3 * y + r6 * z, r1 * x + r4 * y + r7 * z, r2 * x + r5 * y + r8 * z)

    def apply(self, x: float, y: float, z: float) -> Vec3:
        """A point given in frame b, expressed in frame a, as floats."""
        px, py, pz = self._p
        rx, ry, rz = self.rotate(x, y, z)
        return (px + rx, py + ry, pz + rz)

    def __mul__(self, other: Pose) -> Pose:
        """Compose: (T_a_b * T_b_c) = T_a_c."""
        return Pose._of(self.apply(*other._p), _qmul(self._q, other._q))

    def orientation_of(self, other: Pose) -> Quat:
        """``(self * other).xyzw`` without the position (when only an orientation is needed)."""
        return _qunit(_qmul(self._q, other._q))

    def inverse(self) -> Pose:
        try:
            return self._inv
        except AttributeError:
            px, py, pz = self._p
            rx, ry, rz = self.unrotate(px, py, pz)
            x, y, z, w = self._q
            inv = Pose._of((-rx, -ry, -rz), (-x, -y, -z, w))
            _set_inv(self, inv)
            return inv

    def transform_point(self, p: np.ndarray) -> np.ndarray:
        """A point given in frame b, expressed in frame a."""
        return np.array(self.apply(*_floats(p, 3)))

    # -- an immutable value ------------------------------------------------------------
    def __setattr__(self, name: str, value: object) -> None:
        raise FrozenInstanceError(f"cannot assign to field {name!r}")

    def __delattr__(self, name: str) -> None:
        raise FrozenInstanceError(f"cannot delete field {name!r}")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Pose):
            return NotImplemented
        return self._p == other._p and self._q == other._q

    def __hash__(self) -> int:
        return hash((self._p, self._q))

    def __repr__(self) -> str:
        return f"Pose(position={self.position!r}, quaternion={self.quaternion!r})"

    def __reduce__(self) -> tuple[type[Pose], tuple[Vec3, Quat]]:
        return Pose, (self._p, self._q)


# The slots' own setters: they bypass Pose.__setattr__ (which refuses every assignment).
_set_p, _set_q, _set_r, _set_inv, _set_pa, _set_qa, _set_ra = (
    getattr(Pose, name).__set__ for name in Pose.__slots__)


def _init(pose: Pose, p: Vec3, q: Quat) -> None:
    _set_p(pose, p)
    _set_q(pose, q)


@fast_init
@dataclass(frozen=True, slots=True)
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
    return np.array(reference_point_xyz(base, end_effector, reference_point, ee_to_cmo_centre))


def reference_point_xyz(base: Pose, end_effector: Pose, reference_point: ReferencePoint,
                        ee_to_cmo_centre: Pose) -> Vec3:
    """``reference_point_in_base`` as three floats (the control tick's form)."""
    if reference_point is ReferencePoint.CMO_CENTRE:
        wx, wy, wz = end_effector.apply(*ee_to_cmo_centre.xyz)
    else:
        wx, wy, wz = end_effector.xyz
    bx, by, bz = base.xyz
    return base.unrotate(wx - bx, wy - by, wz - bz)


def relative_yaw(base: Pose, end_effector: Pose) -> float:
    """Heading of the end effector in the mobile-base frame (for the optional yaw gain)."""
    x, y, z, w = base.xyzw
    return _yaw(_qmul((-x, -y, -z, w), end_effector.xyzw))
