"""The protocol frame and Unity's, related in one place (mirrored by the Unity package).

Protocol: right-handed, z up, x forward, y left. Unity: left-handed, y up, z forward,
x right. Position: unity = (-y, z, x). Because the map is a reflection, a rotation by
theta about axis a becomes a rotation by -theta about the mapped axis, which for a
quaternion means the vector part is mapped and negated: unity q = (qy, -qz, -qx, qw).
"""

from __future__ import annotations


def position_to_unity(x: float, y: float, z: float) -> tuple[float, float, float]:
    return (-y, z, x)


def position_from_unity(ux: float, uy: float, uz: float) -> tuple[float, float, float]:
    return (uz, -ux, uy)


def quaternion_to_unity(qx: float, qy: float, qz: float, qw: float) -> tuple[float, float, float, float]:
    return (qy, -qz, -qx, qw)


def quaternion_from_unity(ux: float, uy: float, uz: float, uw: float) -> tuple[float, float, float, float]:
    return (-uz, ux, -uy, uw)
