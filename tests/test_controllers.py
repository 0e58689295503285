"""Displacement controller (Algorithm 1, Eqs. 1-4) and the per-joint adaptive controller."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gateway.config import Condition, ConfigError, DeadbandShape, JointSimParams, MracGains
from gateway.controllers.displacement import DisplacementController, NotZeroedError, deadband_velocity
from gateway.controllers.mrac import JointMrac, MracMode, torques_to_pressures
from gateway.kinematics.frames import Pose, ReferencePoint
from gateway.sim.plant import ArmJointsSim

RECT = Condition(k_p=2.0, delta_db=0.05, v_max=0.5, deadband_shape=DeadbandShape.RECTANGULAR)
CIRC = dataclasses.replace(RECT, deadband_shape=DeadbandShape.CIRCULAR)
CMO_OFFSET = Pose(np.array([0.6, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, 1.0]))


def _v(delta: tuple[float, float], cond: Condition) -> tuple[float, float]:
    return deadband_velocity(delta, cond)


# ---------------------------------------------------------------- Eqs. 3-4 by hand


def test_inside_the_band_commands_nothing() -> None:
    for cond in (RECT, CIRC):
        assert _v((0.0, 0.0), cond) == (0.0, 0.0)
        assert _v((0.03, -0.04), cond) == (0.0, 0.0)  # |Δp| = 0.05 exactly: "<= δ_db" -> 0
    assert _v((-0.05, 0.05), RECT) == (0.0, 0.0)  # each axis on its edge


def test_just_outside_the_band() -> None:
    # k_p (|Δp| - δ_db) sgn(Δp): 2.0 x (0.06 - 0.05) = 0.02 m/s
    assert _v((0.06, 0.0), RECT) == (pytest.approx(0.02), 0.0)
    assert _v((0.0, -0.06), RECT) == (0.0, pytest.approx(-0.02))
    vx, vy = _v((0.06, 0.0), CIRC)
    assert (vx, vy) == (pytest.approx(0.02), pytest.approx(0.0))


def test_saturation_per_axis_versus_magnitude() -> None:
    # Rectangular clamps each axis to v_max (so a diagonal can reach v_max sqrt 2).
    assert _v((0.5, -0.5), RECT) == (0.5, -0.5)
    assert _v((0.2, 0.0), RECT) == (pytest.approx(0.3), 0.0)  # 2 x 0.15, under the limit
    # Circular clamps the magnitude: 0.5 m/s along (1, -1)/sqrt 2.
    vx, vy = _v((0.5, -0.5), CIRC)
    assert (vx, vy) == (pytest.approx(0.5 / math.sqrt(2)), pytest.approx(-0.5 / math.sqrt(2)))


def test_diagonal_push_rectangular_needs_sqrt2_band_circular_does_not() -> None:
    # A 45° push of magnitude 1.2 δ_db = 0.06: 0.0424 per axis, inside the rectangular band.
    d = 0.06 / math.sqrt(2)
    assert _v((d, d), RECT) == (0.0, 0.0)
    vx, vy = _v((d, d), CIRC)  # 2 x (0.06 - 0.05) = 0.02 m/s along 45°
    assert (vx, vy) == (pytest.approx(0.02 / math.sqrt(2)), pytest.approx(0.02 / math.sqrt(2)))
    # Past sqrt 2 δ_db the rectangular band moves too, but slower: 0.08 at 45°.
    d = 0.08 / math.sqrt(2)
    rx, ry = _v((d, d), RECT)
    assert rx == ry == pytest.approx(2.0 * (d - 0.05))
    assert math.hypot(rx, ry) < math.hypot(*_v((d, d), CIRC))


def test_near_diagonal_push_goes_along_one_axis_with_the_rectangular_band() -> None:
    # Slightly above δ_db on x only: the rectangular band moves the base straight along x
    # (the paper's "forward or sideways instead of diagonally"); the circular band moves it
    # along the push.
    assert _v((0.055, 0.045), RECT) == (pytest.approx(0.01), 0.0)
    vx, vy = _v((0.055, 0.045), CIRC)
    mag = math.hypot(0.055, 0.045)
    assert math.hypot(vx, vy) == pytest.approx(2.0 * (mag - 0.05))
    assert math.atan2(vy, vx) == pytest.approx(math.atan2(0.045, 0.055))


# ---------------------------------------------------------------- the controller object


def test_zero_captures_rest_and_step_uses_the_base_frame() -> None:
    ctl = DisplacementController(RECT, CMO_OFFSET)
    base = Pose.from_xy_yaw(2.0, 1.0, math.pi / 2)
    ee = Pose.from_xy_yaw(2.0, 2.0, math.pi / 2, z=0.9)
    with pytest.raises(NotZeroedError, match="zero"):
        ctl.step(base, ee)
    p0 = ctl.zero(base, ee)
    assert np.allclose(p0, [1.6, 0.0, 0.9])  # CMO centre 1 m + 0.6 m ahead of the base
    # Push the object 0.2 m toward world +x: that is the base's -y.
    twist = ctl.step(base, Pose.from_xy_yaw(2.2, 2.0, math.pi / 2, z=0.9))
    assert (twist.v_x, twist.v_y, twist.omega) == (pytest.approx(0.0, abs=1e-12), pytest.approx(-0.3), 0.0)
    assert np.allclose(ctl.delta_p, [0.0, -0.2, 0.0], atol=1e-12)


def test_vertical_displacement_is_ignored() -> None:
    ctl = DisplacementController(RECT, CMO_OFFSET)
    base, ee = Pose.identity(), Pose.from_xy_yaw(1.0, 0.0, 0.0, z=0.9)
    ctl.zero(base, ee)
    twist = ctl.step(base, Pose.from_xy_yaw(1.0, 0.0, 0.0, z=1.4))
    assert (twist.v_x, twist.v_y) == (0.0, 0.0)
    assert ctl.delta_p[2] == pytest.approx(0.5)


def test_reference_point_cmo_centre_sees_the_lever_arm() -> None:
    base, ee = Pose.identity(), Pose.from_xy_yaw(1.0, 0.0, 0.0)
    turned = Pose.from_xy_yaw(1.0, 0.0, math.radians(10.0))  # end effector yawed, not moved
    at_ee = DisplacementController(dataclasses.replace(RECT, reference_point=ReferencePoint.END_EFFECTOR), CMO_OFFSET)
    at_ee.zero(base, ee)
    assert at_ee.step(base, turned).speed() == 0.0
    at_cmo = DisplacementController(dataclasses.replace(RECT, reference_point=ReferencePoint.CMO_CENTRE), CMO_OFFSET)
    at_cmo.zero(base, ee)
    tw = at_cmo.step(base, turned)
    # Δp = 0.6 (cos 10° - 1, sin 10°) = (-0.0091, 0.1042): only y leaves the band.
    assert tw.v_x == 0.0
    assert tw.v_y == pytest.approx(2.0 * (0.6 * math.sin(math.radians(10.0)) - 0.05))


def test_yaw_is_off_by_default_and_optional() -> None:
    base, ee = Pose.identity(), Pose.from_xy_yaw(1.0, 0.0, 0.0)
    turned = Pose.from_xy_yaw(1.0, 0.0, math.radians(10.0))
    cond = dataclasses.replace(RECT, reference_point=ReferencePoint.END_EFFECTOR)
    ctl = DisplacementController(cond, CMO_OFFSET)
    ctl.zero(base, ee)
    assert ctl.step(base, turned).omega == 0.0
    ctl = DisplacementController(dataclasses.replace(cond, k_yaw=1.0, delta_db_yaw=math.radians(5.0)), CMO_OFFSET)
    ctl.zero(base, ee)
    assert ctl.step(base, turned).omega == pytest.approx(math.radians(5.0))


def test_set_condition_drops_the_zero() -> None:
    ctl = DisplacementController(RECT, CMO_OFFSET)
    ctl.zero(Pose.identity(), Pose.from_xy_yaw(1.0, 0.0, 0.0))
    ctl.set_condition(CIRC)
    assert not ctl.zeroed
    with pytest.raises(NotZeroedError):
        ctl.step(Pose.identity(), Pose.from_xy_yaw(1.0, 0.0, 0.0))


def test_condition_from_mapping_names_bad_fields() -> None:
    c = Condition.from_mapping({"deadband_shape": "circular", "reference_point": "end_effector", "k_p": 3.0})
    assert c.deadband_shape is DeadbandShape.CIRCULAR and c.reference_point is ReferencePoint.END_EFFECTOR
    with pytest.raises(ConfigError, match=r"sets\[2\]\.condition: unknown field\(s\) \['kp'\]"):
        Condition.from_mapping({"kp": 3.0}, where="sets[2].condition")
    with pytest.raises(ConfigError, match=r"deadband_shape: expected one of \['rectangular', 'circular'\]"):
        Condition.from_mapping({"deadband_shape": "square"})
    with pytest.raises(ConfigError, match=r"study\.k_p: must be a positive number"):
        Condition.from_mapping({"k_p": -1.0}, where="study")
    with pytest.raises(ConfigError, match="unknown preset 'rubber'"):
        Condition(stiffness="rubber")


# ---------------------------------------------------------------- MRAC

GAINS = MracGains()
Q_REF = np.array(GAINS.q_ref)
DT = 0.005
LOAD = np.array([10.0, 40.0, 8.0, 30.0, 5.0, 20.0])  # the CMO's weight on each coordinate


def _run(ctl: JointMrac, sim: ArmJointsSim, seconds: float) -> None:
    for _ in range(round(seconds / DT)):
        sim.step(ctl.step(sim.q, DT).pressures_kpa, DT)


def test_pressure_map_hand_computed_and_clamped() -> None:
    tau = np.array([20.0, -30.0, 0.0, 150.0, -500.0, 0.0])
    p, clamped = torques_to_pressures(tau, 100.0, GAINS)
    assert p.shape == (3, 4)
    assert p[0].tolist() == [120.0, 80.0, 70.0, 130.0]  # [u+, u-, v+, v-] = 100 ± τ
    assert p[1].tolist() == [100.0, 100.0, 200.0, 10.0]  # 250 -> p_max 200, -50 -> p_min 10
    assert p[2].tolist() == [10.0, 200.0, 100.0, 100.0]
    assert clamped.tolist() == [False, False, False, True, True, False]


def test_settle_drives_the_unloaded_arm_to_30_degrees() -> None:
    ctl = JointMrac(GAINS, 100.0)
    sim = ArmJointsSim(JointSimParams(), np.zeros(6))
    _run(ctl, sim, 15.0)
    assert np.max(np.abs(sim.q - Q_REF)) < math.radians(0.5)
    assert ctl.steady and ctl.mode is MracMode.SETTLE


def test_adaptation_builds_under_load_then_frozen_holds() -> None:
    ctl = JointMrac(GAINS, 100.0)
    sim = ArmJointsSim(JointSimParams(), np.zeros(6))
    _run(ctl, sim, 15.0)
    sim.load = LOAD.copy()  # the CMO is attached
    _run(ctl, sim, 0.5)
    assert not ctl.steady  # it sagged
    assert np.max(np.abs(sim.q - Q_REF)) > math.radians(1.0)
    for _ in range(round(40.0 / DT)):
        sim.step(ctl.step(sim.q, DT).pressures_kpa, DT)
        if ctl.steady:
            break
    assert ctl.steady
    assert np.max(np.abs(sim.q - Q_REF)) < math.radians(1.0)
    ctl.freeze()
    learned = ctl.theta
    # The participant pushes the arm for 2 s, then lets go: nothing accumulates.
    sim.load = LOAD + np.array([0.0, 25.0, 0.0, 25.0, 0.0, 25.0])
    _run(ctl, sim, 2.0)
    assert np.array_equal(ctl.theta, learned)
    sim.load = LOAD.copy()
    _run(ctl, sim, 5.0)
    assert np.max(np.abs(sim.q - Q_REF)) < math.radians(1.0)
    assert np.array_equal(ctl.theta, learned)
    assert ctl.step(sim.q, DT).mode is MracMode.FROZEN


def test_without_adaptation_the_loaded_arm_misses_the_reference() -> None:
    ctl = JointMrac(GAINS, 100.0)
    ctl.freeze()  # theta stays at theta0 = 0: only the K_D s term acts
    sim = ArmJointsSim(JointSimParams(), np.zeros(6))
    sim.load = LOAD.copy()
    _run(ctl, sim, 15.0)
    assert np.max(np.abs(sim.q - Q_REF)) > math.radians(10.0)
    assert not ctl.steady


def test_reset_forgets_and_settles_again() -> None:
    ctl = JointMrac(GAINS, 100.0)
    sim = ArmJointsSim(JointSimParams(), np.zeros(6))
    _run(ctl, sim, 3.0)
    ctl.freeze()
    assert np.any(ctl.theta != 0.0)
    ctl.reset()
    assert ctl.mode is MracMode.SETTLE and not ctl.steady
    assert np.array_equal(ctl.theta, np.zeros((6, 4)))
    out = ctl.step(sim.q, DT)  # the reference model restarts from the measured angles
    assert np.allclose(out.q_d, sim.q, atol=1e-3)
    with pytest.raises(ValueError, match="6 joint coordinates"):
        ctl.step(np.zeros(4), DT)
