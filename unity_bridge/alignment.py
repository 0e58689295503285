"""Rigid frame alignment headset <- tracking from point pairs (Kabsch), pure math.

The headset app collects pairs of the same physical point seen in the tracking (VIVE)
world and in the headset's own tracking space (for example a controller touching the
CMO's tracked corners) and sends them as `alignment_points`. `fit_rigid` finds the
rotation R and translation t (no scale: both systems measure metres) minimising
sum |R p_i + t - q_i|^2, the Kabsch/Umeyama solution with the determinant correction
that keeps R a rotation when the best orthogonal matrix would be a reflection. A fit is
refused, with the reason, when the points cannot determine a rotation (fewer than three,
or all on one line) or when the residual shows that the pairs do not agree (a touched
point missed, a tracker slipped): a wrong alignment puts the goal CMO in the wrong place
in VR, which is worse than asking for the points again.

`AlignmentFit.to_payload()` is the `alignment_result` message; `to_json()` is what the
session writer stores as `alignment.json`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

Point = Sequence[float]


@dataclass(frozen=True, slots=True)
class AlignmentLimits:
    """When a fit is refused. Defaults: 2 cm RMS, 4 cm at any single point, 5 cm spread."""

    max_rms_m: float = 0.02
    max_point_m: float = 0.04
    min_points: int = 3
    min_spread_m: float = 0.05
    """RMS distance of the points from their best-fit line: below it they are (nearly) collinear."""

    def __post_init__(self) -> None:
        if not (self.max_rms_m > 0 and self.max_point_m > 0 and self.min_spread_m > 0):
            raise ValueError("AlignmentLimits: max_rms_m, max_point_m and min_spread_m must be > 0")
        if self.min_points < 3:
            raise ValueError("AlignmentLimits.min_points must be >= 3 (a rigid fit needs three points)")


@dataclass(frozen=True, slots=True)
class AlignmentFit:
    """Result of one fit headset <- tracking: q = R p + t."""

    ok: bool
    reason: str
    rotation: tuple[float, float, float, float]
    """Quaternion (x, y, z, w), w >= 0."""
    translation: tuple[float, float, float]
    rms_residual_m: float
    max_residual_m: float
    residuals_m: tuple[float, ...]
    n_points: int

    @property
    def matrix(self) -> np.ndarray:
        """4x4 homogeneous transform headset <- tracking."""
        m = np.eye(4)
        m[:3, :3] = Rotation.from_quat(self.rotation).as_matrix()
        m[:3, 3] = self.translation
        return m

    def apply(self, tracking_point: Point) -> tuple[float, float, float]:
        """A tracking-world point in the headset's space."""
        r = Rotation.from_quat(self.rotation).apply(np.asarray(tracking_point, dtype=float))
        return tuple(float(v) for v in r + np.asarray(self.translation))

    def to_payload(self) -> dict[str, Any]:
        """The `alignment_result` payload."""
        x, y, z, w = self.rotation
        tx, ty, tz = self.translation
        return {"ok": self.ok, "reason": self.reason[:256],
                "rotation": {"x": x, "y": y, "z": z, "w": w},
                "translation": {"x": tx, "y": ty, "z": tz},
                "rms_residual_m": self.rms_residual_m, "max_residual_m": self.max_residual_m}


def _spread_from_line(points: np.ndarray) -> float:
    """RMS distance of the points from their principal line (0 for collinear points)."""
    centred = points - points.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    return float(math.sqrt((s[1] ** 2 + s[2] ** 2) / len(points)))


def _refusal(reason: str, n: int) -> AlignmentFit:
    return AlignmentFit(False, reason, (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), 0.0, 0.0, (), n)


def fit_rigid(tracking: Sequence[Point], headset: Sequence[Point],
              limits: AlignmentLimits = AlignmentLimits()) -> AlignmentFit:
    """Least-squares rotation + translation mapping `tracking` points onto `headset` points.

    Raises ValueError only for arguments that are not point lists of equal length; every
    geometric problem is a refused fit with its reason.
    """
    p = np.asarray(tracking, dtype=float)
    q = np.asarray(headset, dtype=float)
    if p.ndim != 2 or p.shape[1:] != (3,) or q.shape != p.shape:
        raise ValueError(f"need two equally long lists of 3-D points, got shapes {p.shape} and {q.shape}")
    if not (np.isfinite(p).all() and np.isfinite(q).all()):
        raise ValueError("alignment points must be finite numbers")
    n = len(p)
    if n < limits.min_points:
        return _refusal(f"need at least {limits.min_points} point pairs, got {n}", n)
    try:
        # Coordinates so large that squaring them overflows are not metres in a lab; refuse
        # them instead of letting the SVD fail or an infinite residual reach the reply.
        with np.errstate(over="raise", invalid="raise"):
            return _fit_checked(p, q, n, limits)
    except (FloatingPointError, np.linalg.LinAlgError):
        return _refusal("the points are too far from the origin to fit (coordinates must be metres)", n)


def _fit_checked(p: np.ndarray, q: np.ndarray, n: int, limits: AlignmentLimits) -> AlignmentFit:
    for name, pts in (("tracking", p), ("headset", q)):
        spread = _spread_from_line(pts)
        if spread < limits.min_spread_m:
            return _refusal(f"{name} points are (nearly) collinear: {spread * 100:.1f} cm from their line, "
                            f"need {limits.min_spread_m * 100:.1f} cm; touch points spread over the CMO", n)
    p_mean, q_mean = p.mean(axis=0), q.mean(axis=0)
    h = (p - p_mean).T @ (q - q_mean)
    u, _, vt = np.linalg.svd(h)
    d = 1.0 if np.linalg.det(vt.T @ u.T) >= 0 else -1.0  # reflection -> the nearest proper rotation
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = q_mean - r @ p_mean
    residuals = np.linalg.norm(p @ r.T + t - q, axis=1)
    rms = float(math.sqrt(float(np.mean(residuals ** 2))))
    worst = float(residuals.max())
    quat = Rotation.from_matrix(r).as_quat()
    if quat[3] < 0:
        quat = -quat
    problems = []
    if rms > limits.max_rms_m:
        problems.append(f"RMS residual {rms * 100:.1f} cm exceeds {limits.max_rms_m * 100:.1f} cm")
    if worst > limits.max_point_m:
        problems.append(f"pair {int(residuals.argmax())} is off by {worst * 100:.1f} cm "
                        f"(limit {limits.max_point_m * 100:.1f} cm)")
    reason = "; ".join(problems) + ("; collect the points again" if problems else "")
    return AlignmentFit(not problems, reason, tuple(float(c) for c in quat), tuple(float(c) for c in t),
                        rms, worst, tuple(float(e) for e in residuals), n)


def pairs_from_payload(payload: dict[str, Any]) -> tuple[list[Point], list[Point]]:
    """(tracking points, headset points) of a validated `alignment_points` payload."""
    def xyz(v: dict[str, float]) -> tuple[float, float, float]:
        return (float(v["x"]), float(v["y"]), float(v["z"]))

    pairs = payload["pairs"]
    return [xyz(pr["tracking"]) for pr in pairs], [xyz(pr["headset"]) for pr in pairs]


def fit_from_payload(payload: dict[str, Any], limits: AlignmentLimits = AlignmentLimits()) -> AlignmentFit:
    return fit_rigid(*pairs_from_payload(payload), limits=limits)


def to_json(fit: AlignmentFit, points: dict[str, Any], limits: AlignmentLimits, *,
            t_ns: int | None = None) -> dict[str, Any]:
    """What the session folder keeps as alignment.json: the fit, the pairs it came from, the limits."""
    return {
        "frame": "headset <- tracking: q = R p + t, protocol axes (right-handed, z up, metres)",
        "result": fit.to_payload(),
        "matrix": [[float(v) for v in row] for row in fit.matrix],
        "residuals_m": list(fit.residuals_m),
        "n_points": fit.n_points,
        "limits": {"max_rms_m": limits.max_rms_m, "max_point_m": limits.max_point_m,
                   "min_points": limits.min_points, "min_spread_m": limits.min_spread_m},
        "points": points,
        "t_ns": t_ns,
    }
