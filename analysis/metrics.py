"""Per-trial metrics of the paper's Results section, from a CMO trajectory in the world frame.

Pure numpy, no I/O. A trajectory is four equal-length arrays: `t_ns` (int, strictly increasing,
server monotonic ns, the clock of the trial's go and completion times), `x`, `y` (m) and `yaw`
(rad). Definitions (see docs/analysis.md):

- completion time: completed_ns - go_ns, in seconds.
- path length: the planar length of the CMO path between go and completion. The pose at go and
  at completion is linearly interpolated between the bracketing samples, so the figure does not
  depend on where the sample clock happens to fall relative to the events.
- scaled path length: path length / the direct distance between the trial's start and end points
  (the CMO position at go and at completion), as the paper defines it, so 1.0 is the shortest
  possible path. (Dividing by the distance to the goal instead would let a trial that completes
  inside the position tolerance, short of the goal, score below 1.)
- world-frame velocities: finite differences in time, no filtering by default (np.gradient:
  second-order central differences, exact for a constant velocity even with uneven sampling);
  optionally a symmetric difference over a fixed span, a moving-average-like smoothing with a
  documented width.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NS_PER_S = 1_000_000_000
# Below this direct distance (m) the scaled path length is undefined (the CMO barely moved).
MIN_DIRECT_DISTANCE_M = 0.05
# An event this close outside the recorded samples (ns) takes the nearest sample's pose.
EDGE_TOLERANCE_NS = 100_000_000


class MetricsError(ValueError):
    """A trajectory or trial that cannot give a metric; the message says why."""


class NoCoverage(MetricsError):
    """The recorded poses do not span the trial (a truncated recording, a pose stream that dropped)."""


@dataclass(frozen=True)
class TrialMetrics:
    """The paper's per-trial numbers plus what is needed to judge them."""

    completion_time_s: float
    path_length_m: float
    direct_distance_m: float
    scaled_path_length: float  # nan when the direct distance is below MIN_DIRECT_DISTANCE_M
    go_x: float  # CMO position at go (interpolated)
    go_y: float
    n_samples: int  # recorded samples strictly inside (go, completion)
    max_gap_s: float  # the longest interval without a sample inside the trial


def check_trajectory(t_ns: np.ndarray, x: np.ndarray, y: np.ndarray, yaw: np.ndarray | None = None) -> None:
    """Raise MetricsError unless the arrays are 1-D, equally long, finite and t strictly increasing."""
    arrays = [t_ns, x, y] + ([] if yaw is None else [yaw])
    if any(np.ndim(a) != 1 for a in arrays):
        raise MetricsError("trajectory arrays must be one-dimensional")
    if len({len(a) for a in arrays}) != 1:
        raise MetricsError(f"trajectory arrays differ in length: {[len(a) for a in arrays]}")
    if len(t_ns) and np.any(np.diff(t_ns) <= 0):
        raise MetricsError("trajectory time stamps are not strictly increasing")
    if not all(np.all(np.isfinite(a)) for a in arrays[1:]):
        raise MetricsError("trajectory holds non-finite positions")


def _interp_at(t_ns: np.ndarray, v: np.ndarray, at_ns: int) -> float:
    """Linear interpolation of v at at_ns (int64-safe: times are taken relative to t_ns[0])."""
    rel = (t_ns - t_ns[0]).astype(np.float64)
    return float(np.interp(float(at_ns - t_ns[0]), rel, v))


def clip_to_trial(
    t_ns: np.ndarray, x: np.ndarray, y: np.ndarray, go_ns: int, completed_ns: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The path between go and completion: interpolated end points plus every sample in between."""
    check_trajectory(t_ns, x, y)
    if completed_ns <= go_ns:
        raise MetricsError(f"completion ({completed_ns}) is not after go ({go_ns})")
    if len(t_ns) == 0:
        raise NoCoverage("no CMO pose samples")
    if go_ns < t_ns[0] - EDGE_TOLERANCE_NS or completed_ns > t_ns[-1] + EDGE_TOLERANCE_NS:
        covered = f"{(t_ns[0] - go_ns) / NS_PER_S:+.3f} s .. {(t_ns[-1] - go_ns) / NS_PER_S:+.3f} s"
        span = f"0 .. {(completed_ns - go_ns) / NS_PER_S:.3f} s"
        raise NoCoverage(f"CMO poses cover {covered} from go, the trial needs {span}")
    inside = (t_ns > go_ns) & (t_ns < completed_ns)
    ends_t = np.array([go_ns, completed_ns], dtype=np.int64)
    ends_x = [_interp_at(t_ns, x, int(e)) for e in ends_t]
    ends_y = [_interp_at(t_ns, y, int(e)) for e in ends_t]
    tc = np.concatenate([ends_t[:1], t_ns[inside], ends_t[1:]])
    xc = np.concatenate([ends_x[:1], x[inside], ends_x[1:]])
    yc = np.concatenate([ends_y[:1], y[inside], ends_y[1:]])
    return tc, xc, yc


def path_length(x: np.ndarray, y: np.ndarray) -> float:
    """Planar path length: the sum of the straight segments between consecutive samples."""
    if len(x) < 2:
        return 0.0
    return float(np.sum(np.hypot(np.diff(x), np.diff(y))))


def trial_metrics(
    t_ns: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    go_ns: int,
    completed_ns: int,
) -> TrialMetrics:
    """Completion time, path length and scaled path length of one completed trial."""
    tc, xc, yc = clip_to_trial(t_ns, x, y, go_ns, completed_ns)
    length = path_length(xc, yc)
    direct = float(np.hypot(xc[-1] - xc[0], yc[-1] - yc[0]))
    scaled = length / direct if direct >= MIN_DIRECT_DISTANCE_M else float("nan")
    return TrialMetrics(
        completion_time_s=(completed_ns - go_ns) / NS_PER_S,
        path_length_m=length,
        direct_distance_m=direct,
        scaled_path_length=scaled,
        go_x=float(xc[0]),
        go_y=float(yc[0]),
        n_samples=len(tc) - 2,
        max_gap_s=float(np.max(np.diff(tc))) / NS_PER_S,
    )


def velocities(
    t_ns: np.ndarray, x: np.ndarray, y: np.ndarray, span_s: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """World-frame velocities (vx, vy) in m/s at every sample time.

    span_s == 0: np.gradient, i.e. central differences weighted for uneven spacing, one-sided at
    the ends. span_s > 0: (p(t + span/2) - p(t - span/2)) / span with p linearly interpolated and
    the window shortened at the ends of the recording, which averages out tracker jitter over
    span_s.
    """
    check_trajectory(t_ns, x, y)
    if len(t_ns) < 2:
        raise MetricsError("velocities need at least two samples")
    if span_s < 0:
        raise MetricsError(f"velocity span must be >= 0 s, got {span_s}")
    ts = (t_ns - t_ns[0]).astype(np.float64) / NS_PER_S
    if span_s == 0:
        return np.gradient(x, ts), np.gradient(y, ts)
    lo = np.maximum(ts - span_s / 2, ts[0])
    hi = np.minimum(ts + span_s / 2, ts[-1])
    width = hi - lo
    vx = (np.interp(hi, ts, x) - np.interp(lo, ts, x)) / width
    vy = (np.interp(hi, ts, y) - np.interp(lo, ts, y)) / width
    return vx, vy


def trial_x_velocities(
    t_ns: np.ndarray, x: np.ndarray, y: np.ndarray, go_ns: int, completed_ns: int, span_s: float = 0.0
) -> np.ndarray:
    """World-frame x-velocity at each recorded sample from go to completion (for the histogram).

    The derivative is taken over the whole recording given (which may extend past the trial),
    then restricted to the trial, so samples next to go and completion use their true neighbours.
    """
    vx, _ = velocities(t_ns, x, y, span_s)
    return vx[(t_ns >= go_ns) & (t_ns <= completed_ns)]
