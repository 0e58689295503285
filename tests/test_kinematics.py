"""Kinematics against hand-computed cases: frames and Δp, constant-curvature joints, swerve modules."""

from __future__ import annotations

import copy
import dataclasses
import math
import pickle

import numpy as np
import pytest

from gateway.config import ArmGeometry, MracGains, SwerveGeometry, WrapStrategy
from gateway.kinematics.constant_curvature import (
    arm_forward,
    joint_angles,
    joint_angles_from_frames,
    joint_angles_from_orientations,
    joint_rotation,
    joint_transform,
)
from gateway.kinematics.frames import (
    Pose,
    ReferencePoint,
    Twist2D,
    body_pose_from_tracker,
    quat_from_axis_angle,
    quat_from_matrix,
    quat_mul,
    quat_to_matrix,
    reference_point_in_base,
    relative_yaw,
    tracker_pose_from_body,
    wrap_angle,
)
from gateway.kinematics.swerve import (
    SwerveDrive,
    accel_from_vel_ramp,
    desaturate,
    equivalent_headings,
    forward_kinematics,
    inverse_kinematics,
    optimize_heading,
    steer_angle_from_turns,
    to_odrive,
    wheel_speed_from_turns,
)

RNG = np.random.default_rng(7)


def _random_quat() -> np.ndarray:
    q = RNG.normal(size=4)
    return q / np.linalg.norm(q)


def _rot_y(a: float) -> np.ndarray:
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


# ---------------------------------------------------------------- frames


def test_quaternion_matrix_round_trip_and_product() -> None:
    for _ in range(50):
        a, b = _random_quat(), _random_quat()
        back = quat_from_matrix(quat_to_matrix(a))
        assert np.allclose(back, a if a[3] >= 0 else -a)
        assert np.allclose(quat_to_matrix(quat_mul(a, b)), quat_to_matrix(a) @ quat_to_matrix(b))


def test_pose_compose_inverse() -> None:
    t = Pose(np.array([1.0, -2.0, 0.5]), _random_quat())
    ident = t * t.inverse()
    assert np.allclose(ident.position, 0.0, atol=1e-12)
    assert abs(abs(ident.quaternion[3]) - 1.0) < 1e-12
    p = np.array([0.3, 0.2, -0.1])
    assert np.allclose(t.inverse().transform_point(t.transform_point(p)), p)


def test_orientation_of_is_the_composed_pose_orientation_and_joint_angles_agree() -> None:
    for _ in range(200):
        a, b = Pose(RNG.normal(size=3), _random_quat()), Pose(RNG.normal(size=3), _random_quat())
        assert a.orientation_of(b) == (a * b).xyzw  # bit for bit, not just close
        tips = [Pose(RNG.normal(size=3), _random_quat()) for _ in range(3)]
        bases = [a * b, *tips[:2]]
        assert np.array_equal(joint_angles_from_frames(bases, tips),
                              joint_angles_from_orientations([p.xyzw for p in bases], [p.xyzw for p in tips]))


def test_pose_is_an_immutable_value() -> None:
    p = Pose(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 0.0, 2.0]))  # normalised on the way
    assert p.xyzw == (0.0, 0.0, 0.0, 1.0) and p.xyz == (1.0, 2.0, 3.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.foo = 1  # type: ignore[attr-defined]
    for array in (p.position, p.quaternion, p.rotation):
        with pytest.raises(ValueError, match="read-only"):
            array[0] = 9.0  # a caller cannot change a pose (or its cached rotation) behind its back
    assert p == Pose([1, 2, 3], [0, 0, 0, 1]) and hash(p) == hash(Pose([1, 2, 3], [0, 0, 0, 1]))
    assert p != Pose.identity()
    assert pickle.loads(pickle.dumps(p)) == p and copy.deepcopy(p) == p
    assert p.inverse() is p.inverse()  # computed once


def test_pose_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="non-zero quaternion"):
        Pose(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError):
        Pose(np.array([math.nan, 0, 0]), np.array([0, 0, 0, 1.0]))


def test_wrap_angle() -> None:
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-0.5) == -0.5
    assert wrap_angle(2 * math.pi + 0.25) == pytest.approx(0.25)


def test_reference_point_end_effector_hand_computed() -> None:
    # Base at (1, 2) facing +y (yaw 90°); end effector at world (1, 3, 0.9): one metre
    # ahead of the base, so in the base frame it is at (1, 0, 0.9).
    base = Pose.from_xy_yaw(1.0, 2.0, math.pi / 2)
    ee = Pose.from_xy_yaw(1.0, 3.0, math.pi / 2, z=0.9)
    offset = Pose(np.array([0.6, 0.0, 0.0]), np.array([0, 0, 0, 1.0]))
    p = reference_point_in_base(base, ee, ReferencePoint.END_EFFECTOR, offset)
    assert np.allclose(p, [1.0, 0.0, 0.9])
    c = reference_point_in_base(base, ee, ReferencePoint.CMO_CENTRE, offset)
    assert np.allclose(c, [1.6, 0.0, 0.9])


def test_reference_point_cmo_centre_includes_lever_arm() -> None:
    base = Pose.identity()
    ee = Pose.from_xy_yaw(1.0, 0.0, math.radians(10.0))
    offset = Pose(np.array([0.6, 0.0, 0.0]), np.array([0, 0, 0, 1.0]))
    c = reference_point_in_base(base, ee, ReferencePoint.CMO_CENTRE, offset)
    assert np.allclose(c, [1.0 + 0.6 * math.cos(math.radians(10)), 0.6 * math.sin(math.radians(10)), 0.0])
    assert relative_yaw(base, ee) == pytest.approx(math.radians(10.0))


def test_tracker_offsets_round_trip() -> None:
    offset = Pose(np.array([0.05, -0.02, 0.12]), quat_from_axis_angle(np.array([1.0, 0.0, 0.0]), math.pi))
    body = Pose(np.array([2.0, 1.0, 0.3]), _random_quat())
    tracker = tracker_pose_from_body(body, offset)
    back = body_pose_from_tracker(tracker, offset)
    assert np.allclose(back.position, body.position)
    assert np.allclose(back.rotation, body.rotation)


# ---------------------------------------------------------------- constant curvature


def test_joint_rotation_single_axis_is_rot_y() -> None:
    assert np.allclose(joint_rotation(0.0, 0.4), _rot_y(0.4))
    # u about +x: z tilts toward -y.
    assert joint_rotation(0.4, 0.0)[1, 2] == pytest.approx(-math.sin(0.4))


def test_joint_transform_hand_computed_arc() -> None:
    length, v = 0.225, math.radians(30.0)
    t = joint_transform(0.0, v, length)
    # A planar arc of length L bent by angle v: x = L (1 - cos v)/v, z = L sin v / v.
    assert np.allclose(t.position, [length * (1 - math.cos(v)) / v, 0.0, length * math.sin(v) / v])
    straight = joint_transform(0.0, 0.0, length)
    assert np.allclose(straight.position, [0.0, 0.0, length])


def test_joint_angles_round_trip_random_and_in_any_common_frame() -> None:
    for _ in range(100):
        u, v = RNG.uniform(-1.2, 1.2, size=2)
        tip = joint_transform(u, v, 0.2)
        world = _random_quat()  # both disks seen from an arbitrary frame
        q_base = world
        q_tip = quat_mul(world, tip.quaternion)
        assert np.allclose(joint_angles(q_base, q_tip), (u, v), atol=1e-9)


def test_joint_angles_straight_and_tiny_bends() -> None:
    ident = np.array([0.0, 0.0, 0.0, 1.0])
    assert joint_angles(ident, ident) == (0.0, 0.0)
    for u, v in ((1e-8, -2e-8), (1e-5, 2e-5)):
        tip = joint_transform(u, v, 0.2)
        assert np.allclose(joint_angles(ident, tip.quaternion), (u, v), rtol=1e-6, atol=1e-12)


def test_arm_forward_at_reference_faces_forward_and_round_trips() -> None:
    arm = ArmGeometry()
    q = MracGains().q_ref
    frames = arm_forward(q, arm)
    # 3 x 30° about y: the last tip disk's z points forward, the end-effector frame is level.
    assert np.allclose(frames.joint_tips[-1].rotation[:, 2], [1.0, 0.0, 0.0], atol=1e-12)
    assert np.allclose(frames.end_effector.rotation, np.eye(3), atol=1e-12)
    assert frames.end_effector.position[1] == pytest.approx(0.0)
    q2 = np.array([0.1, 0.4, -0.2, 0.6, 0.05, 0.3])
    f2 = arm_forward(q2, arm)
    assert np.allclose(joint_angles_from_frames(f2.joint_bases, f2.joint_tips), q2, atol=1e-9)
    with pytest.raises(ValueError, match="6 joint coordinates"):
        arm_forward([0.0] * 4, arm)


# ---------------------------------------------------------------- swerve

GEOM = SwerveGeometry()


def test_inverse_kinematics_pure_translation() -> None:
    for heading, speed in inverse_kinematics(Twist2D(0.3, 0.0, 0.0), GEOM):
        assert (heading, speed) == (0.0, pytest.approx(0.3))
    drive = SwerveDrive(GEOM)
    cmd = drive.step(Twist2D(0.0, 0.2, 0.0), dt=1.0)  # dt long enough to reach the angle
    for m in cmd.modules:
        assert m.steer_angle == pytest.approx(math.pi / 2)
        assert m.wheel_speed == pytest.approx(0.2)


def test_inverse_kinematics_pure_rotation_hand_computed() -> None:
    # Front-left at (0.30, 0.25), ω = 1 rad/s: v = (-0.25, 0.30), heading 129.81°, 0.3905 m/s.
    (heading, speed), *_ = inverse_kinematics(Twist2D(0.0, 0.0, 1.0), GEOM)
    assert heading == pytest.approx(math.atan2(0.30, -0.25))
    assert speed == pytest.approx(math.hypot(0.25, 0.30))
    drive = SwerveDrive(GEOM)
    cmd = drive.step(Twist2D(0.0, 0.0, 1.0), dt=1.0)
    fl = cmd.modules[0]
    # From 0 the flip turns -50.19° and reverses the wheel rather than turning +129.81°.
    assert fl.steer_angle == pytest.approx(math.atan2(0.30, -0.25) - math.pi)
    assert fl.wheel_speed == pytest.approx(-math.hypot(0.25, 0.30))
    fk = forward_kinematics([m.steer_angle for m in cmd.modules], [m.wheel_speed for m in cmd.modules], GEOM)
    assert (fk.v_x, fk.v_y, fk.omega) == (pytest.approx(0.0, abs=1e-12), pytest.approx(0.0, abs=1e-12), pytest.approx(1.0))


def test_flip_reverses_wheel_instead_of_turning_past_90() -> None:
    assert optimize_heading(math.pi, 0.3, 0.0) == (pytest.approx(0.0), -0.3)
    assert optimize_heading(math.radians(100), 0.3, 0.0) == (pytest.approx(math.radians(-80)), -0.3)
    assert optimize_heading(math.radians(80), 0.3, 0.0) == (pytest.approx(math.radians(80)), 0.3)
    # On the unwrapped angle: at 350° a heading of 10° is 20° away, not -340°.
    assert optimize_heading(math.radians(10), 0.3, math.radians(350)) == (pytest.approx(math.radians(370)), 0.3)
    drive = SwerveDrive(GEOM)
    cmd = drive.step(Twist2D(-0.3, 0.0, 0.0), dt=0.01)
    assert all(m.steer_angle == 0.0 and m.wheel_speed == pytest.approx(-0.3) for m in cmd.modules)


def test_hold_heading_at_near_zero_speed() -> None:
    drive = SwerveDrive(GEOM)
    drive.step(Twist2D(0.0, 0.3, 0.0), dt=1.0)
    for twist in (Twist2D(), Twist2D(0.001, -0.002, 0.0)):
        cmd = drive.step(twist, dt=0.01)
        assert all(m.steer_angle == pytest.approx(math.pi / 2) and m.wheel_speed == 0.0 for m in cmd.modules)


def test_desaturation_scales_all_modules_alike() -> None:
    assert desaturate([0.5, -2.0, 1.0], 1.0) == ([0.25, -1.0, 0.5], 0.5)
    assert desaturate([0.5, 0.9], 1.0) == ([0.5, 0.9], 1.0)
    twist = Twist2D(0.8, 0.0, 2.0)
    raw = inverse_kinematics(twist, GEOM)
    peak = max(s for _, s in raw)  # front-right/rear-right: (0.8 + 0.5, 0.6) -> 1.4318
    assert peak == pytest.approx(math.hypot(1.3, 0.6))
    cmd = SwerveDrive(GEOM).step(twist, dt=1.0)
    assert cmd.scale == pytest.approx(1.0 / peak)
    assert max(abs(m.wheel_speed) for m in cmd.modules) == pytest.approx(1.0)
    fk = forward_kinematics([m.steer_angle for m in cmd.modules], [m.wheel_speed for m in cmd.modules], GEOM)
    assert (fk.v_x, fk.omega) == (pytest.approx(0.8 / peak), pytest.approx(2.0 / peak))


def test_steer_rate_limit_and_cosine_compensation() -> None:
    drive = SwerveDrive(GEOM)
    cmd = drive.step(Twist2D(0.0, 0.4, 0.0), dt=0.1)  # 90° turn at π rad/s: 0.1 s moves 18°
    m = cmd.modules[0]
    assert m.steer_angle == pytest.approx(0.1 * math.pi)
    assert m.steer_rate == pytest.approx(math.pi)
    assert m.wheel_speed == pytest.approx(0.4 * math.cos(math.pi / 2 - 0.1 * math.pi))


def test_nearest_heading_is_the_min_with_its_tie_rule() -> None:
    """The module's choice: nearest angle, then the wheel's direction kept, then the first (ties exact)."""
    from gateway.kinematics.swerve import _nearest

    rng = np.random.default_rng(3)
    for _ in range(5000):
        candidates = [(float(rng.choice([rng.uniform(-7, 7), 1.0, -1.0, 0.5, math.nan])), float(rng.choice([1.0, -1.0, 0.0])))
                      for _ in range(int(rng.integers(1, 6)))]
        ref = float(rng.choice([0.0, 0.75, 1.0, math.nan, rng.uniform(-3, 3)]))
        assert _nearest(candidates, ref) is min(candidates, key=lambda c: (abs(c[0] - ref), c[1] < 0))
    with pytest.raises(ValueError):
        _nearest([], 0.0)


def test_equivalent_headings_inside_limits() -> None:
    got = equivalent_headings(0.5, 0.3, -math.pi, math.pi)
    assert got == [(pytest.approx(0.5 - math.pi), -0.3), (0.5, 0.3)]
    got = equivalent_headings(0.0, 0.3, -2 * math.pi, 2 * math.pi)
    assert [a for a, _ in got] == pytest.approx([-2 * math.pi, -math.pi, 0.0, math.pi, 2 * math.pi])


def _near_limit_case(strategy: WrapStrategy) -> tuple[SwerveDrive, Twist2D]:
    """Front-left sits at π - 0.05 (near +π); the others point the same line at 0.05 reversed.

    The command is a heading of π + 0.05 (just past the limit for front-left).
    """
    drive = SwerveDrive(dataclasses.replace(GEOM, strategy=strategy), [math.pi - 0.05, 0.05, 0.05, 0.05])
    heading = math.pi + 0.05
    return drive, Twist2D(0.3 * math.cos(heading), 0.3 * math.sin(heading), 0.0)


def test_reorient_stops_every_wheel_and_turns_a_full_turn_back() -> None:
    drive, twist = _near_limit_case(WrapStrategy.REORIENT)
    dt = 0.01
    held = 0
    for _ in range(400):
        cmd = drive.step(twist, dt)
        if not cmd.holding:
            break
        held += 1
        assert all(m.wheel_speed == 0.0 for m in cmd.modules)
    # Front-left turned from π - 0.05 to -π + 0.05: 2π - 0.1 rad at π rad/s.
    assert held == math.ceil((2 * math.pi - 0.1) / (math.pi * dt))
    assert drive.steer_angles[0] == pytest.approx(-math.pi + 0.05)
    assert cmd.modules[0].wheel_speed == pytest.approx(0.3)
    fk = forward_kinematics([m.steer_angle for m in cmd.modules], [m.wheel_speed for m in cmd.modules], drive.geometry)
    assert (fk.v_x, fk.v_y) == (pytest.approx(twist.v_x), pytest.approx(twist.v_y))


def test_better_turns_at_most_half_a_turn_and_keeps_the_base_moving() -> None:
    drive, twist = _near_limit_case(WrapStrategy.BETTER)
    dt = 0.01
    slowest = math.inf
    for step in range(400):
        cmd = drive.step(twist, dt)
        assert not cmd.holding
        fk = forward_kinematics([m.steer_angle for m in cmd.modules], [m.wheel_speed for m in cmd.modules], drive.geometry)
        along = (fk.v_x * twist.v_x + fk.v_y * twist.v_y) / 0.3
        slowest = min(slowest, along)
        if cmd.modules[0].steer_angle == cmd.modules[0].target_angle:
            break
    # Front-left takes the reversed equivalent 0.05 (π - 0.1 away), not -π + 0.05 (2π - 0.1).
    assert drive.steer_angles[0] == pytest.approx(0.05)
    assert step + 1 == math.ceil((math.pi - 0.1) / (math.pi * dt))
    assert cmd.modules[0].wheel_speed == pytest.approx(-0.3)
    # Three of four modules keep driving: the base never drops below 3/4 of the command.
    assert slowest >= 0.75 * 0.3 - 1e-9


def test_better_unwinds_while_stationary_or_slow_only() -> None:
    geom = dataclasses.replace(GEOM, strategy=WrapStrategy.BETTER)
    # Stationary at 2.6 rad (past 0.75π): unwind half a turn to 2.6 - π, same line.
    drive = SwerveDrive(geom, [2.6, 0.0, 0.0, 0.0])
    for _ in range(200):
        cmd = drive.step(Twist2D(), 0.01)
    assert drive.steer_angles[0] == pytest.approx(2.6 - math.pi)
    assert all(m.wheel_speed == 0.0 for m in cmd.modules)
    # Stationary at 2.0 rad (inside 0.75π): stays.
    drive = SwerveDrive(geom, [2.0, 2.0, 2.0, 2.0])
    drive.step(Twist2D(), 0.01)
    assert drive.steer_angles == (2.0, 2.0, 2.0, 2.0)
    # Moving slowly along 2.6 rad: unwinds to the reversed equivalent.
    slow = Twist2D(0.02 * math.cos(2.6), 0.02 * math.sin(2.6), 0.0)
    drive = SwerveDrive(geom, [2.6] * 4)
    cmd = drive.step(slow, 0.01)
    assert cmd.modules[0].target_angle == pytest.approx(2.6 - math.pi)
    # Moving at speed along 2.6 rad: keeps the angle rather than stopping to unwind.
    fast = Twist2D(0.3 * math.cos(2.6), 0.3 * math.sin(2.6), 0.0)
    drive = SwerveDrive(geom, [2.6] * 4)
    cmd = drive.step(fast, 0.01)
    assert cmd.modules[0].target_angle == pytest.approx(2.6)
    assert cmd.modules[0].wheel_speed == pytest.approx(0.3)


def test_odrive_unit_conversion_hand_computed() -> None:
    geom = SwerveGeometry()
    drive = SwerveDrive(geom)
    cmd = drive.step(Twist2D(0.0, 0.5, 0.0), dt=1.0)  # every module at π/2, 0.5 m/s
    sp = to_odrive(cmd, geom)[0]
    assert sp.steer_pos_turns == pytest.approx(0.25 * 20.0)  # a quarter steering turn x 20:1
    assert sp.wheel_vel_turns_s == pytest.approx(0.5 / (2 * math.pi * 0.0825))  # 0.9646 turns/s
    module = dataclasses.replace(geom.modules[0], steer_offset_turns=1.5, steer_direction=-1, wheel_direction=-1)
    geom2 = dataclasses.replace(geom, modules=(module, *geom.modules[1:]))
    sp2 = to_odrive(cmd, geom2)[0]
    assert sp2.steer_pos_turns == pytest.approx(1.5 - 5.0)
    assert sp2.wheel_vel_turns_s == pytest.approx(-0.5 / (2 * math.pi * 0.0825))
    assert steer_angle_from_turns(sp2.steer_pos_turns, module, geom2) == pytest.approx(math.pi / 2)
    assert wheel_speed_from_turns(sp2.wheel_vel_turns_s, module, geom2) == pytest.approx(0.5)
    assert accel_from_vel_ramp(2.0, geom) == pytest.approx(2.0 * 2 * math.pi * 0.0825)


def test_reset_refuses_angles_outside_the_wrap_limits() -> None:
    with pytest.raises(ValueError, match="front_left.*outside"):
        SwerveDrive(GEOM, [4.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="needs 4 angles"):
        SwerveDrive(GEOM, [0.0])
