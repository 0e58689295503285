"""Kabsch fit headset <- tracking on synthetic point sets with known transforms and noise."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from protocols.codec import check_payload
from protocols.schema import message_types
from unity_bridge.alignment import AlignmentLimits, fit_from_payload, fit_rigid, to_json

SPREAD = 0.3  # half-extent of the synthetic point cloud's smallest side, metres


def cloud(rng: np.random.Generator, n: int = 8) -> np.ndarray:
    """Points over a CMO-sized box (1.4 x 0.6 x 0.6 m) around the origin."""
    return rng.uniform(-1.0, 1.0, size=(n, 3)) * np.array([0.7, SPREAD, SPREAD])


def transformed(p: np.ndarray, rot: Rotation, t: np.ndarray) -> np.ndarray:
    return rot.apply(p) + t


def angle_between(a: Rotation, b: Rotation) -> float:
    return float((a.inv() * b).magnitude())


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("sigma", [0.0, 0.001, 0.004])
def test_known_transform_recovered_within_noise(seed: int, sigma: float) -> None:
    rng = np.random.default_rng(seed)
    rot = Rotation.random(random_state=seed)
    t = rng.uniform(-3, 3, size=3)
    p = cloud(rng, 12)
    q = transformed(p, rot, t) + rng.normal(0.0, sigma, size=p.shape)
    fit = fit_rigid(p, q)
    assert fit.ok, fit.reason
    got = Rotation.from_quat(fit.rotation)
    # errors scale with the noise: ~sigma/sqrt(n) in translation, ~sigma/(spread*sqrt(n)) in angle
    assert angle_between(got, rot) <= 6 * sigma / SPREAD + 1e-9
    assert np.linalg.norm(np.asarray(fit.translation) - t) <= 6 * sigma + 1e-9
    assert fit.rms_residual_m <= 3 * sigma + 1e-9
    assert fit.max_residual_m >= fit.rms_residual_m
    assert fit.rotation[3] >= 0
    assert np.isclose(np.linalg.det(fit.matrix[:3, :3]), 1.0)
    np.testing.assert_allclose(fit.apply(p[0]), q[0], atol=6 * sigma + 1e-9)


def test_large_noise_is_refused_with_the_residual_in_the_reason() -> None:
    rng = np.random.default_rng(7)
    p = cloud(rng, 10)
    q = transformed(p, Rotation.from_euler("z", 30, degrees=True), np.array([1.0, 2.0, 0.0]))
    fit = fit_rigid(p, q + rng.normal(0, 0.03, size=p.shape))
    assert not fit.ok
    assert "RMS residual" in fit.reason and "2.0 cm" in fit.reason
    assert fit.rms_residual_m > 0.02


def test_one_bad_point_is_refused_even_when_the_rms_passes() -> None:
    rng = np.random.default_rng(3)
    p = cloud(rng, 40)
    q = transformed(p, Rotation.from_euler("xyz", [5, -3, 40], degrees=True), np.array([0.5, -0.2, 0.1]))
    q = q + rng.normal(0, 0.001, size=p.shape)
    q[17] += np.array([0.0, 0.08, 0.0])  # the controller slipped off the corner
    fit = fit_rigid(p, q)
    assert fit.rms_residual_m < 0.02
    assert not fit.ok
    assert "pair 17" in fit.reason
    looser = fit_rigid(p, q, AlignmentLimits(max_point_m=0.2))
    assert looser.ok


def test_mirror_image_gives_a_rotation_not_a_reflection() -> None:
    rng = np.random.default_rng(11)
    p = cloud(rng, 9)
    q = p * np.array([1.0, -1.0, 1.0])  # a left-handed copy: no rotation maps p onto it
    fit = fit_rigid(p, q, AlignmentLimits(max_rms_m=10, max_point_m=10))
    r = fit.matrix[:3, :3]
    assert np.isclose(np.linalg.det(r), 1.0)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert fit.rms_residual_m > 0.01
    assert not fit_rigid(p, q).ok


def test_coplanar_points_still_give_a_proper_rotation() -> None:
    # Four CMO corners lie in one plane: the third singular value is 0 and an uncorrected SVD
    # may return a reflection about that plane.
    corners = np.array([[0.685, 0.275, 0], [0.685, -0.275, 0], [-0.685, -0.275, 0], [-0.685, 0.275, 0]])
    for seed in range(20):
        rot = Rotation.random(random_state=seed)
        t = np.array([0.3, -1.0, 0.9])
        fit = fit_rigid(corners, transformed(corners, rot, t))
        assert fit.ok
        assert np.isclose(np.linalg.det(fit.matrix[:3, :3]), 1.0)
        assert angle_between(Rotation.from_quat(fit.rotation), rot) < 1e-9
        assert fit.rms_residual_m < 1e-9


def test_collinear_and_too_few_points_are_refused() -> None:
    line = np.array([[0, 0, 0], [0.5, 0, 0], [1.0, 0, 0], [1.5, 0.001, 0]])
    fit = fit_rigid(line, line + 1.0)
    assert not fit.ok and "collinear" in fit.reason
    two = fit_rigid([[0, 0, 0], [1, 0, 0]], [[0, 0, 0], [1, 0, 0]])
    assert not two.ok and "at least 3" in two.reason
    with pytest.raises(ValueError):
        fit_rigid([[0, 0, 0]], [[0, 0, 0], [1, 1, 1]])
    with pytest.raises(ValueError):
        fit_rigid([[0, 0, float("nan")]] * 3, [[0, 0, 0]] * 3)
    with pytest.raises(ValueError):
        AlignmentLimits(min_points=2)


def test_schema_example_round_trips_to_the_result_example() -> None:
    points = message_types()["alignment_points"].examples[0]
    expected = message_types()["alignment_result"].examples[0]
    fit = fit_from_payload(points, AlignmentLimits(min_spread_m=0.01))
    assert fit.ok
    payload = fit.to_payload()
    check_payload("alignment_result", payload)
    for axis in "xyzw":
        assert payload["rotation"][axis] == pytest.approx(expected["rotation"][axis], abs=1e-6)
    for axis in "xyz":
        assert payload["translation"][axis] == pytest.approx(expected["translation"][axis], abs=1e-9)


def test_refusals_are_valid_payloads_and_the_session_record_is_json() -> None:
    points = {"pairs": [{"tracking": {"x": float(i), "y": 0.0, "z": 0.0},
                         "headset": {"x": float(i), "y": 0.0, "z": 0.0}} for i in range(4)]}
    fit = fit_from_payload(points)
    assert not fit.ok
    check_payload("alignment_result", fit.to_payload())
    limits = AlignmentLimits()
    record = json.loads(json.dumps(to_json(fit, points, limits, t_ns=123)))
    assert record["result"]["ok"] is False
    assert record["points"] == points
    assert record["limits"]["max_rms_m"] == 0.02
    assert len(record["matrix"]) == 4


@pytest.mark.parametrize("scale", [1e150, 1e200, 1e300])
def test_absurd_coordinates_are_refused_not_raised(scale: float) -> None:
    # Valid JSON numbers, but not metres in a lab: overflow must become a refusal with a valid payload.
    p = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 1.0, 0]]) * scale
    fit = fit_rigid(p, p[::-1])
    assert not fit.ok
    check_payload("alignment_result", fit.to_payload())
    if scale >= 1e200:  # squares overflow: no fit at all (1e150 still fits, with an absurd residual)
        assert "too far from the origin" in fit.reason
