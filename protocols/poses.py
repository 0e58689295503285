"""Build and read the foxglove.PoseInFrame layout used by every pose on the wire."""

from __future__ import annotations

import math
from typing import Any

WORLD_FRAME = "world"


def stamp(t_ns: int) -> dict[str, int]:
    """foxglove time from a non-negative ns count."""
    t_ns = max(0, int(t_ns))
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def stamp_ns(t: dict[str, int]) -> int:
    return int(t["sec"]) * 1_000_000_000 + int(t["nsec"])


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by `yaw` about +z."""
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


def quaternion_yaw(q: dict[str, float]) -> float:
    """Heading about +z of a quaternion (x, y, z, w), radians in (-pi, pi]."""
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def pose_in_frame(x: float, y: float, z: float = 0.0, *, yaw: float | None = None,
                  quaternion: tuple[float, float, float, float] | None = None,
                  t_ns: int = 0, frame_id: str = WORLD_FRAME) -> dict[str, Any]:
    """A PoseInFrame dict; orientation from `yaw` or an explicit (x, y, z, w)."""
    if quaternion is None:
        quaternion = yaw_quaternion(yaw or 0.0)
    qx, qy, qz, qw = (float(c) for c in quaternion)
    return {
        "timestamp": stamp(t_ns),
        "frame_id": frame_id,
        "pose": {"position": {"x": float(x), "y": float(y), "z": float(z)},
                 "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}},
    }


def planar(pose: dict[str, Any]) -> tuple[float, float, float]:
    """(x, y, yaw) of a PoseInFrame dict."""
    p = pose["pose"]
    return p["position"]["x"], p["position"]["y"], quaternion_yaw(p["orientation"])
