"""Per-trial metrics against trajectories whose answers are worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from analysis import metrics
from analysis.metrics import MetricsError

S = 1_000_000_000


def ns(seconds) -> np.ndarray:
    return np.round(np.asarray(seconds, dtype=np.float64) * S).astype(np.int64)


def test_straight_line():
    # 0.2 m/s along +x for 5 s at 10 Hz: 1 m, the shortest path.
    t = np.arange(51) * 0.1
    x, y = 0.2 * t, np.zeros_like(t)
    m = metrics.trial_metrics(ns(t), x, y, go_ns=0, completed_ns=5 * S)
    assert m.completion_time_s == pytest.approx(5.0)
    assert m.path_length_m == pytest.approx(1.0)
    assert m.direct_distance_m == pytest.approx(1.0)
    assert m.scaled_path_length == pytest.approx(1.0)
    assert m.n_samples == 49 and m.max_gap_s == pytest.approx(0.1)
    vx, vy = metrics.velocities(ns(t), x, y)
    np.testing.assert_allclose(vx, 0.2)
    np.testing.assert_allclose(vy, 0.0, atol=1e-12)


def test_l_shape():
    # (0,0) -> (1,0) -> (1,1): path 2 m, direct sqrt(2) m, scaled sqrt(2).
    t = ns([0, 1, 2])
    x, y = np.array([0.0, 1.0, 1.0]), np.array([0.0, 0.0, 1.0])
    m = metrics.trial_metrics(t, x, y, 0, 2 * S)
    assert m.path_length_m == pytest.approx(2.0)
    assert m.direct_distance_m == pytest.approx(math.sqrt(2))
    assert m.scaled_path_length == pytest.approx(math.sqrt(2))
    # np.gradient: one-sided at the ends, the mean of both slopes at the corner.
    vx, vy = metrics.velocities(t, x, y)
    np.testing.assert_allclose(vx, [1.0, 0.5, 0.0])
    np.testing.assert_allclose(vy, [0.0, 0.5, 1.0])


def test_stopping_short_of_the_goal_still_scores_one_for_a_straight_path():
    # (0,0) -> (1,1) in four equal steps, completing inside the tolerance 0.1 m short of a goal at
    # (1.1, 1): the path is straight from start to end, so its scaled length is exactly 1.
    t = ns([0, 1, 2, 3, 4])
    x = y = np.linspace(0.0, 1.0, 5)
    m = metrics.trial_metrics(t, x, y, 0, 4 * S)
    assert m.path_length_m == pytest.approx(math.sqrt(2))
    assert m.direct_distance_m == pytest.approx(math.sqrt(2))
    assert m.scaled_path_length == pytest.approx(1.0)


def test_stationary_period_adds_no_length_and_zero_velocity():
    # Still for 2 s, 1 m along -y in 1 s, still again for 1 s; 20 Hz.
    t = np.arange(81) * 0.05
    y = np.where(t <= 2, 0.0, np.where(t >= 3, -1.0, -(t - 2)))
    x = np.full_like(t, 0.3)
    m = metrics.trial_metrics(ns(t), x, y, 0, 4 * S)
    assert m.path_length_m == pytest.approx(1.0)
    assert m.scaled_path_length == pytest.approx(1.0)
    assert m.completion_time_s == pytest.approx(4.0)
    _, vy = metrics.velocities(ns(t), x, y)
    assert np.all(vy[t < 1.95] == 0) and np.all(vy[t > 3.05] == 0)
    np.testing.assert_allclose(vy[(t > 2.05) & (t < 2.95)], -1.0)


def test_unevenly_spaced_samples():
    t = np.array([0.0, 0.1, 0.15, 0.6, 1.0, 2.0])
    x = 0.5 * t
    y = np.zeros_like(t)
    m = metrics.trial_metrics(ns(t), x, y, 0, 2 * S)
    assert m.path_length_m == pytest.approx(1.0)
    assert m.max_gap_s == pytest.approx(1.0)
    vx, _ = metrics.velocities(ns(t), x, y)
    np.testing.assert_allclose(vx, 0.5)  # exact for a constant velocity on any spacing
    # A zigzag on uneven times: segments (0,0)->(0.3,0.4)->(0.3,1.4)->(1.0,1.4) = 0.5 + 1.0 + 0.7.
    t2 = ns([0.0, 0.3, 1.7, 2.0])
    m2 = metrics.trial_metrics(t2, np.array([0, 0.3, 0.3, 1.0]), np.array([0, 0.4, 1.4, 1.4]), 0, 2 * S)
    assert m2.path_length_m == pytest.approx(2.2)
    assert m2.scaled_path_length == pytest.approx(2.2 / math.hypot(1.0, 1.4))


def test_go_and_completion_between_samples_are_interpolated():
    # 1 m/s along x sampled each second; go at 0.5 s, completion at 2.5 s.
    t = ns([0, 1, 2, 3])
    x = np.array([0.0, 1.0, 2.0, 3.0])
    m = metrics.trial_metrics(t, x, np.zeros(4), S // 2, 5 * S // 2)
    assert m.go_x == pytest.approx(0.5)
    assert m.path_length_m == pytest.approx(2.0)
    assert m.direct_distance_m == pytest.approx(2.0)
    assert m.n_samples == 2


def test_large_absolute_timestamps_keep_precision():
    base = 9_000_000_000_000_000_000 // 2  # ~ 143 years of monotonic ns
    t = base + ns([0, 1, 2])
    m = metrics.trial_metrics(t, np.array([0.0, 0.5, 1.0]), np.zeros(3), base + S // 2, base + 2 * S)
    assert m.go_x == pytest.approx(0.25)
    assert m.path_length_m == pytest.approx(0.75)


def test_no_movement_gives_undefined_scaled_length():
    t = ns([0, 1])
    m = metrics.trial_metrics(t, np.array([0.0, 0.01]), np.zeros(2), 0, S)
    assert math.isnan(m.scaled_path_length)


def test_bad_trajectories_are_refused():
    t = ns([0, 1, 2])
    z = np.zeros(3)
    with pytest.raises(MetricsError, match="not after go"):
        metrics.trial_metrics(t, z, z, S, S)
    with pytest.raises(MetricsError, match="cover"):
        metrics.trial_metrics(t, z, z, 0, 5 * S)
    with pytest.raises(MetricsError, match="strictly increasing"):
        metrics.trial_metrics(ns([0, 1, 1]), z, z, 0, S)
    with pytest.raises(MetricsError, match="differ in length"):
        metrics.trial_metrics(t, z[:2], z, 0, S)
    with pytest.raises(MetricsError, match="non-finite"):
        metrics.trial_metrics(t, np.array([0, np.nan, 0]), z, 0, S)
    with pytest.raises(MetricsError, match="no CMO pose"):
        metrics.trial_metrics(ns([]), np.zeros(0), np.zeros(0), 0, S)
    with pytest.raises(MetricsError, match="two samples"):
        metrics.velocities(ns([0]), np.zeros(1), np.zeros(1))


def test_span_velocity_and_trial_selection():
    # Still until 1 s, then 1 m/s; samples every 0.1 s.
    t = np.arange(31) * 0.1
    x = np.maximum(t - 1.0, 0.0)
    y = np.zeros_like(t)
    vx, _ = metrics.velocities(ns(t), x, y, span_s=0.4)
    i = int(np.argmin(abs(t - 1.0)))
    assert vx[i] == pytest.approx((0.2 - 0.0) / 0.4)  # p(1.2) - p(0.8) over 0.4 s
    assert vx[0] == pytest.approx(0.0) and vx[-1] == pytest.approx(1.0)  # shortened end windows
    sel = metrics.trial_x_velocities(ns(t), x, y, go_ns=2 * S, completed_ns=3 * S)
    assert len(sel) == 11
    np.testing.assert_allclose(sel, 1.0)
    with pytest.raises(MetricsError, match=">= 0"):
        metrics.velocities(ns(t), x, y, span_s=-1)
