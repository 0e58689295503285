"""Constant-curvature bellows joints: (u, v) from end-disk orientations, and the forward model.

Allen et al., "Closed-form non-singular constant-curvature continuum manipulator
kinematics", RoboSoft 2020, as implemented in BYU's joint-angle estimator
(reference file §5.2): a joint is a rotation by phi = sqrt(u^2 + v^2) about the
in-plane axis (u, v, 0)/phi of its base disk, so

    q_rel = conj(q_base) ⊗ q_tip,  R = R(q_rel)
    phi = acos(R33),  u = R32 phi / sin(phi),  v = R13 phi / sin(phi)

(for phi -> 0, phi / sin(phi) -> 1). The tip position of an inextensible arc of
length L is L [v (1-cos phi)/phi^2, -u (1-cos phi)/phi^2, sin(phi)/phi], with the
series limits at straight, so nothing is singular where the joint is straight.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from gateway.config import ArmGeometry
from gateway.kinematics.frames import Pose, Quat, _floats, _qmul, _qunit, quat_from_matrix

__all__ = [
    "ArmFrames",
    "arm_forward",
    "joint_angles",
    "joint_angles_from_frames",
    "joint_angles_from_orientations",
    "joint_rotation",
    "joint_transform",
    "joint_transform_position",
]

_SMALL_PHI = 1e-6


def joint_angles(q_base: np.ndarray, q_tip: np.ndarray) -> tuple[float, float]:
    """(u, v) of one joint from its base- and tip-disk orientations (any common frame)."""
    return _joint_angles(_floats(q_base, 4), _floats(q_tip, 4))  # type: ignore[arg-type]


def _joint_angles(q_base: Quat, q_tip: Quat) -> tuple[float, float]:
    """``joint_angles`` on float quaternions: only the three entries of R(q_rel) it needs."""
    bx, by, bz, bw = q_base
    x, y, z, w = _qunit(_qmul((-bx, -by, -bz, bw), q_tip))
    r22 = 1 - 2 * (x * x + y * y)
    r21 = 2 * (y * z + x * w)
    r02 = 2 * (x * z + y * w)
    phi = math.acos(min(1.0, max(-1.0, r22)))
    scale = 1.0 if phi < _SMALL_PHI else phi / math.sin(phi)
    return r21 * scale, r02 * scale


def _sinc_terms(phi: float) -> tuple[float, float]:
    """sin(phi)/phi and (1 - cos phi)/phi^2, by series near zero."""
    if phi < 1e-4:
        p2 = phi * phi
        return 1.0 - p2 / 6.0, 0.5 - p2 / 24.0
    return math.sin(phi) / phi, (1.0 - math.cos(phi)) / (phi * phi)


def joint_rotation(u: float, v: float) -> np.ndarray:
    """R = I + (sin phi/phi)[w]x + ((1 - cos phi)/phi^2)[w]x^2 with w = (u, v, 0)."""
    a, b = _sinc_terms(math.hypot(u, v))
    wx = np.array([[0.0, 0.0, v], [0.0, 0.0, -u], [-v, u, 0.0]])
    return np.eye(3) + a * wx + b * (wx @ wx)


def joint_transform_position(u: float, v: float, length: float) -> np.ndarray:
    """Tip-disk origin in the base-disk frame: L [v (1-cos phi)/phi^2, -u (1-cos phi)/phi^2, sin phi/phi]."""
    a, b = _sinc_terms(math.hypot(u, v))
    return length * np.array([v * b, -u * b, a])


def joint_transform(u: float, v: float, length: float) -> Pose:
    """Tip disk in the base-disk frame for an inextensible arc of the given length."""
    return Pose(joint_transform_position(u, v, length), quat_from_matrix(joint_rotation(u, v)))


@dataclass(frozen=True)
class ArmFrames:
    """Every disk of the arm and the end effector, in the mobile-base body frame."""

    joint_bases: tuple[Pose, ...]
    joint_tips: tuple[Pose, ...]
    end_effector: Pose


def arm_forward(q: Sequence[float], arm: ArmGeometry, lengths: Sequence[float] | None = None) -> ArmFrames:
    """Forward model of the 3-joint arm: q = (u0, v0, u1, v1, u2, v2).

    ``lengths`` overrides the joints' arc lengths (bellows extend and compress); the
    joint angles, and so their estimate from disk orientations, do not depend on them.
    """
    if len(q) != 2 * len(arm.joint_lengths):
        raise ValueError(f"arm_forward needs {2 * len(arm.joint_lengths)} joint coordinates, got {len(q)}")
    arcs = arm.joint_lengths if lengths is None else tuple(lengths)
    if len(arcs) != len(arm.joint_lengths):
        raise ValueError(f"arm_forward needs {len(arm.joint_lengths)} joint lengths, got {len(arcs)}")
    bases: list[Pose] = []
    tips: list[Pose] = []
    frame = arm.mount
    for j, length in enumerate(arcs):
        bases.append(frame)
        frame = frame * joint_transform(q[2 * j], q[2 * j + 1], length)
        tips.append(frame)
        if j < len(arm.link_lengths):
            frame = frame * Pose(np.array([0.0, 0.0, arm.link_lengths[j]]), np.array([0.0, 0.0, 0.0, 1.0]))
    return ArmFrames(tuple(bases), tuple(tips), frame * arm.tip_to_ee)


def joint_angles_from_frames(joint_bases: Sequence[Pose], joint_tips: Sequence[Pose]) -> np.ndarray:
    """q = (u0, v0, u1, v1, ...) from each joint's two disk poses (e.g. its two trackers)."""
    return joint_angles_from_orientations([b.xyzw for b in joint_bases], [t.xyzw for t in joint_tips])


def joint_angles_from_orientations(joint_bases: Sequence[Quat], joint_tips: Sequence[Quat]) -> np.ndarray:
    """``joint_angles_from_frames`` from the disks' unit quaternions (x, y, z, w) alone."""
    out: list[float] = []
    for base, tip in zip(joint_bases, joint_tips, strict=True):
        out.extend(_joint_angles(base, tip))
    return np.array(out)
