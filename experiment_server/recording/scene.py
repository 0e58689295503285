"""The Foxglove 3D scene of a session (`foxglove.SceneUpdate`): what a user sees instead of bare axes.

One pure builder, used by the recorder (the MCAP's `/foxglove/scene`) and by the live Foxglove
server (`serve --foxglove`): the workspace region (2 m x 2 m in the paper) as a line loop on the
floor with its nine nodes (the corners, edge midpoints and centre: every place a task starts or
ends), the CMO as its 1.37 m x 0.55 m box and the base as its footprint, both frame-locked to the
`cmo` and `base` frames of `/foxglove/tf` (so they move with it without a scene message per
state), and the current goal as a translucent CMO box in the world frame.

A whole scene is a few kilobytes; it is sent again with every new goal and at least once a
second of session time, so a viewer that opens a recording in the middle (or joins late) draws
everything at once.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger("comanip.recorder")

CMO_SIZE = (1.37, 0.55, 0.03)   # the paper's CMO, metres (the rerun view draws these too)
BASE_SIZE = (0.9, 0.7, 0.35)    # chosen: the paper gives no base footprint
SCENE_EVERY_NS = 1_000_000_000  # the whole scene again at least this often (session time)

_REGION = {"r": 0.6, "g": 0.6, "b": 0.6, "a": 1.0}
_NODE = {"r": 0.9, "g": 0.9, "b": 0.9, "a": 1.0}
_CMO = {"r": 0.31, "g": 0.63, "b": 1.0, "a": 0.9}
_GOAL = {"r": 1.0, "g": 0.67, "b": 0.0, "a": 0.45}
_BASE = {"r": 0.5, "g": 0.5, "b": 0.55, "a": 0.8}
_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


@dataclass(frozen=True)
class Workspace:
    """The region of a study in the world frame: centre, yaw and half extents (task_sets' workspace)."""

    x: float = 0.0
    y: float = 0.0
    yaw_rad: float = 0.0
    half_x: float = 1.0
    half_y: float = 1.0
    goal_z: float = 0.0

    @classmethod
    def of_study(cls, study: Any) -> Workspace:
        ws = study.task_spec.workspace
        return cls(x=float(study.origin_x), y=float(study.origin_y), yaw_rad=math.radians(study.origin_yaw_deg),
                   half_x=float(ws.half_extent_x), half_y=float(ws.half_extent_y), goal_z=float(study.goal_z_m))

    @classmethod
    def of_folder(cls, folder: Path) -> Workspace | None:
        """The region of the study a session folder runs (its study.yaml), or None without one."""
        from experiment_server.study import StudyError, load_study

        path = Path(folder) / "study.yaml"
        try:
            return cls.of_study(load_study(path)) if path.is_file() else None
        except (OSError, StudyError) as exc:
            log.warning("no Foxglove scene: cannot read %s: %s", path, exc)
            return None

    def world(self, u: float, v: float) -> tuple[float, float]:
        """A point given in the workspace frame (metres from the centre) in the world frame."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return self.x + c * u - s * v, self.y + s * u + c * v

    def nodes(self) -> list[tuple[float, float]]:
        """The nine nodes: corners, edge midpoints and centre, row by row."""
        return [self.world(u * self.half_x, v * self.half_y) for v in (-1, 0, 1) for u in (-1, 0, 1)]

    def corners(self) -> list[tuple[float, float]]:
        return [self.world(u * self.half_x, v * self.half_y) for u, v in ((-1, -1), (1, -1), (1, 1), (-1, 1))]


def _time(t_ns: int) -> dict[str, int]:
    t_ns = max(0, int(t_ns))
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _point(x: float, y: float, z: float = 0.0) -> dict[str, float]:
    return {"x": x, "y": y, "z": z}


def _entity(t_ns: int, entity_id: str, frame_id: str, *, frame_locked: bool = False, cubes: list[Any] | None = None,
            lines: list[Any] | None = None, spheres: list[Any] | None = None,
            texts: list[Any] | None = None) -> dict[str, Any]:
    return {"timestamp": _time(t_ns), "frame_id": frame_id, "id": entity_id, "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": frame_locked, "metadata": [], "arrows": [], "cubes": cubes or [], "spheres": spheres or [],
            "cylinders": [], "lines": lines or [], "triangles": [], "texts": texts or [], "models": []}


def _cube(pose: dict[str, Any], size: tuple[float, float, float], color: dict[str, float]) -> dict[str, Any]:
    return {"pose": pose, "size": _point(*size), "color": color}


def _label(x: float, y: float, z: float, text: str) -> dict[str, Any]:
    return {"pose": {"position": _point(x, y, z), "orientation": _IDENTITY}, "billboard": True, "font_size": 14.0,
            "scale_invariant": True, "color": _NODE, "text": text}


def scene_update(t_ns: int, workspace: Workspace, goal: dict[str, Any] | None) -> dict[str, Any]:
    """The whole scene at `t_ns` (session clock): region, nodes, CMO, base, and the goal (a PoseInFrame) if any."""
    corners = workspace.corners()
    region = {"type": 1, "pose": {"position": _point(0, 0, 0), "orientation": _IDENTITY}, "thickness": 0.02,
              "scale_invariant": False, "points": [_point(x, y) for x, y in corners], "color": _REGION,
              "colors": [], "indices": []}
    nodes = workspace.nodes()
    spheres = [{"pose": {"position": _point(x, y), "orientation": _IDENTITY}, "size": _point(0.06, 0.06, 0.06),
                "color": _NODE} for x, y in nodes]
    texts = [_label(x, y, 0.08, f"n{i}") for i, (x, y) in enumerate(nodes)]
    flat = {"position": _point(0, 0, 0), "orientation": _IDENTITY}
    entities = [
        _entity(t_ns, "region", "world", lines=[region]),
        _entity(t_ns, "nodes", "world", spheres=spheres, texts=texts),
        _entity(t_ns, "cmo", "cmo", frame_locked=True, cubes=[_cube(flat, CMO_SIZE, _CMO)]),
        _entity(t_ns, "base", "base", frame_locked=True, cubes=[_cube(
            {"position": _point(0, 0, BASE_SIZE[2] / 2), "orientation": _IDENTITY}, BASE_SIZE, _BASE)]),
    ]
    deletions = []
    if goal is not None:
        entities.append(_entity(t_ns, "goal", goal.get("frame_id") or "world",
                                cubes=[_cube(goal["pose"], CMO_SIZE, _GOAL)]))
    else:
        deletions.append({"timestamp": _time(t_ns), "type": 0, "id": "goal"})
    return {"deletions": deletions, "entities": entities}


class SceneTracker:
    """Says when to send the scene again (a new goal, or SCENE_EVERY_NS since the last) and remembers the goal."""

    def __init__(self, workspace: Workspace, every_ns: int = SCENE_EVERY_NS) -> None:
        self.workspace = workspace
        self.every_ns = every_ns
        self.goal: dict[str, Any] | None = None
        self._sent_ns: int | None = None

    def on_goal(self, t_ns: int, goal: dict[str, Any] | None) -> dict[str, Any]:
        self.goal = goal
        return self._send(t_ns)

    def due(self, t_ns: int) -> dict[str, Any] | None:
        """The scene, if it has not been sent for `every_ns` (or ever); else None."""
        if self._sent_ns is not None and t_ns - self._sent_ns < self.every_ns:
            return None
        return self._send(t_ns)

    def _send(self, t_ns: int) -> dict[str, Any]:
        self._sent_ns = t_ns
        return scene_update(t_ns, self.workspace, self.goal)
