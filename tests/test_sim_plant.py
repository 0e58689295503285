"""Simulated plant and participant, and the closed loop over whole sets (simulated time only)."""

from __future__ import annotations

import math
import statistics

import numpy as np
import pytest

from gateway.config import (
    STIFFNESS_PRESETS,
    Condition,
    DeadbandShape,
    JointSimParams,
    LeaderParams,
    MracGains,
    PlantParams,
    SwerveGeometry,
    TrackerOffsets,
    WrapStrategy,
)
from gateway.kinematics.constant_curvature import arm_forward, joint_angles_from_frames
from gateway.kinematics.frames import Pose, ReferencePoint, Twist2D, body_pose_from_tracker, quat_from_axis_angle, reference_point_in_base, relative_yaw
from gateway.sim.episode import EpisodeConfig, TaskResult, run_set
from gateway.sim.leader import LeaderPhase, SimulatedLeader, minimum_jerk
from gateway.sim.plant import ArmJointsSim, PlanarPlant

MEDIUM = STIFFNESS_PRESETS["medium"]
Q_REST = MracGains().q_ref
# One of the paper's valid sets: all eight tasks, inside the 2 m x 2 m region, back at the start.
PAPER_SET = [(1, 0), (0, 1), (-1, -1), (1, -1), (-1, 0), (-1, 1), (1, 1), (0, -1)]
FAST = EpisodeConfig(dt=0.01, pause_s=1.0)
SEEDS = (0, 1, 2)


def _hold(plant: PlanarPlant, force: tuple[float, float], seconds: float, dt: float = 0.005) -> None:
    for _ in range(round(seconds / dt)):
        plant.step(Twist2D(), force, 0.0, dt)


# ---------------------------------------------------------------- plant


def test_the_cmo_starts_at_the_workspace_centre() -> None:
    """The paper's sets start in the centre: the base stands where the CMO's centre is at cmo_start."""
    st = PlanarPlant(PlantParams(), MEDIUM, Q_REST).state
    assert st.cmo_pose.position[:2] == pytest.approx((0.0, 0.0), abs=1e-12) and st.cmo_pose.yaw == pytest.approx(0.0)
    assert st.base_pose.position[0] < -1.0  # the base stands behind the arm and the CMO
    st = PlanarPlant(PlantParams(cmo_start=(0.4, -0.3, 0.5)), MEDIUM, Q_REST).state
    assert st.cmo_pose.position[:2] == pytest.approx((0.4, -0.3), abs=1e-12) and st.cmo_pose.yaw == pytest.approx(0.5)
    assert st.arm_displacement == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)  # at rest, only placed elsewhere


def test_base_follows_the_twist_through_the_acceleration_limit() -> None:
    plant = PlanarPlant(PlantParams(base_accel_max=1.0), MEDIUM, Q_REST, base_pose=Pose.identity())
    for _ in range(50):  # 0.25 s at 1 m/s^2
        st = plant.step(Twist2D(0.5, 0.0, 0.0), (0.0, 0.0), 0.0, 0.005)
    assert st.base_twist.v_x == pytest.approx(0.25)
    for _ in range(150):  # to 1.0 s: 0.5 s ramp (0.125 m) then 0.5 s at 0.5 m/s (0.25 m)
        st = plant.step(Twist2D(0.5, 0.0, 0.0), (0.0, 0.0), 0.0, 0.005)
    assert st.base_twist.v_x == pytest.approx(0.5)
    assert st.base_pose.position[0] == pytest.approx(0.375, abs=2e-3)
    # The arm trails the base, and the CMO with it.
    assert st.arm_displacement[0] < 0.0


def test_static_push_displaces_the_arm_by_force_over_stiffness() -> None:
    plant = PlanarPlant(PlantParams(), MEDIUM, Q_REST, base_pose=Pose.identity())
    rest = plant.state
    assert rest.arm_displacement == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    rest_ee = arm_forward(Q_REST, PlantParams().arm).end_effector
    assert np.allclose(rest.ee_pose.position, rest_ee.position)
    assert np.allclose(rest.cmo_pose.position, rest_ee.position + [0.60, 0.0, 0.0])
    _hold(plant, (18.0, 0.0), 8.0)
    st = plant.state
    assert st.arm_displacement[0] == pytest.approx(18.0 / MEDIUM.k_xy[0], rel=1e-3)  # 0.1 m
    assert abs(st.arm_displacement[1]) < 1e-9
    assert st.human_force == (18.0, 0.0)
    assert st.arm_force[0] == pytest.approx(-18.0, rel=1e-3)


def test_lateral_push_at_the_handles_also_turns_the_cmo() -> None:
    plant = PlanarPlant(PlantParams(), MEDIUM, Q_REST)
    _hold(plant, (0.0, 2.0), 8.0)
    st = plant.state
    assert st.arm_displacement[1] == pytest.approx(2.0 / MEDIUM.k_xy[1], rel=1e-2)
    # Torque about the end effector: 2 N at the handles 1.25 m out, against k_yaw.
    assert st.arm_displacement[2] == pytest.approx(1.25 * 2.0 / MEDIUM.k_yaw, rel=1e-2)


def test_tracker_poses_give_back_the_plant_through_both_estimators() -> None:
    offsets = TrackerOffsets(
        base=Pose(np.array([0.1, -0.05, 0.6]), quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), 0.3)),
        end_effector=Pose(np.array([0.02, 0.0, 0.08]), quat_from_axis_angle(np.array([1.0, 0.0, 0.0]), math.pi / 2)),
    )
    params = PlantParams(trackers=offsets)
    plant = PlanarPlant(params, MEDIUM, Q_REST, base_pose=Pose.from_xy_yaw(0.5, -0.2, 0.4))
    rest_ee = arm_forward(Q_REST, params.arm).end_effector.position
    for force in ((0.0, 0.0), (25.0, 8.0), (-10.0, -20.0)):
        _hold(plant, force, 3.0)
        st = plant.state
        tp = plant.tracker_poses()
        base = body_pose_from_tracker(tp.base, offsets.base)
        ee = body_pose_from_tracker(tp.end_effector, offsets.end_effector)
        p = reference_point_in_base(base, ee, ReferencePoint.END_EFFECTOR, params.cmo.ee_to_centre)
        assert np.allclose(p - rest_ee, [st.arm_displacement[0], st.arm_displacement[1], 0.0], atol=1e-9)
        assert relative_yaw(base, ee) == pytest.approx(st.arm_displacement[2], abs=1e-9)
        # The joint trackers give back the joint angles they were made from ...
        q = joint_angles_from_frames(tp.joint_bases, tp.joint_tips)
        assert np.allclose(q, tp.q, atol=1e-9)
        # ... and those angles (with the bellows' lengths) put the end effector where it is.
        fk = base * arm_forward(q, params.arm, tp.joint_lengths).end_effector
        assert np.allclose(fk.position, ee.position, atol=1e-9)
    assert np.max(np.abs(np.asarray(tp.q) - Q_REST)) > math.radians(2.0)  # the push bent the joints


def test_arm_joint_sim_equilibrium_hand_computed() -> None:
    sim = ArmJointsSim(JointSimParams(stiffness=60.0), np.zeros(6))
    p = np.tile([130.0, 70.0, 100.0, 100.0], (3, 1))  # (p+ - p-)/2 = 30 on every u
    for _ in range(2000):
        sim.step(p, 0.005)
    assert np.allclose(sim.q[0::2], 30.0 / 60.0, atol=1e-4)
    assert np.allclose(sim.q[1::2], 0.0, atol=1e-9)


# ---------------------------------------------------------------- leader


def test_minimum_jerk_shape() -> None:
    assert minimum_jerk(0.0) == (0.0, 0.0)
    assert minimum_jerk(0.5) == (pytest.approx(0.5), pytest.approx(1.875))
    assert minimum_jerk(1.0) == (pytest.approx(1.0), pytest.approx(0.0))
    assert minimum_jerk(2.0) == minimum_jerk(1.0)


def test_leader_waits_its_reaction_time_then_pushes_within_its_limit() -> None:
    params = LeaderParams(reaction_s=(0.4, 0.0), noise_n=0.0)
    leader = SimulatedLeader(params, np.random.default_rng(0))
    cmo = Pose.from_xy_yaw(1.0, 0.0, 0.0)
    goal = Pose.from_xy_yaw(2.0, 0.0, 0.0)
    dt, now = 0.01, 0
    assert leader.step(None, cmo, (0.0, 0.0, 0.0), now, dt).phase is LeaderPhase.WAITING
    forces = []
    for i in range(1, 300):  # the goal appears at 0.01 s
        now = round(i * dt * 1e9)
        action = leader.step(goal, cmo, (0.0, 0.0, 0.0), now, dt)  # the CMO does not move
        if i * dt < 0.01 + 0.4 - 1e-9:
            assert action.phase is LeaderPhase.REACTING and action.force == (0.0, 0.0)
        else:
            assert action.phase is LeaderPhase.MOVING
        forces.append(math.hypot(*action.force))
    # Pushing on an object that will not move: the force grows, then stays at the limit.
    assert max(forces) == pytest.approx(params.force_max)
    assert all(f <= params.force_max + 1e-9 for f in forces)


# ---------------------------------------------------------------- closed loop over sets


@pytest.fixture(scope="module")
def sets() -> dict[DeadbandShape, list[list[TaskResult]]]:
    return {shape: [run_set(PAPER_SET, Condition(deadband_shape=shape), seed, FAST) for seed in SEEDS] for shape in DeadbandShape}


def test_a_full_set_completes_with_plausible_times(sets: dict[DeadbandShape, list[list[TaskResult]]]) -> None:
    for runs in sets.values():
        for results in runs:
            assert [r.offset for r in results] == PAPER_SET
            for r in results:
                assert r.completion_s is not None, r
                assert 2.0 <= r.completion_s <= 20.0, r  # the paper's human-robot tasks: ~5-7 s
                assert 0.85 <= r.path_length_m / math.hypot(*r.offset) <= 1.6, r
                assert r.peak_speed < 1.0


def test_diagonals_are_slower_with_the_rectangular_deadband(sets: dict[DeadbandShape, list[list[TaskResult]]]) -> None:
    def mean(shape: DeadbandShape, diagonal: bool) -> float:
        return statistics.mean(r.completion_s for results in sets[shape] for r in results if (0 not in r.offset) == diagonal)  # type: ignore[misc]

    rect_diag, circ_diag = mean(DeadbandShape.RECTANGULAR, True), mean(DeadbandShape.CIRCULAR, True)
    rect_axis, circ_axis = mean(DeadbandShape.RECTANGULAR, False), mean(DeadbandShape.CIRCULAR, False)
    assert rect_diag > circ_diag
    # The penalty is the diagonal's: along one axis the two bands are the same band.
    assert rect_diag / circ_diag > rect_axis / circ_axis


def test_reorient_stops_the_base_mid_task_and_better_never_does(sets: dict[DeadbandShape, list[list[TaskResult]]]) -> None:
    better = sets[DeadbandShape.RECTANGULAR][0]  # the default strategy is BETTER
    reorient = run_set(PAPER_SET, Condition(), SEEDS[0], FAST, swerve=SwerveGeometry(strategy=WrapStrategy.REORIENT))
    assert all(r.held_s == 0.0 for r in better)
    stopped = [i for i, r in enumerate(reorient) if r.held_s > 0.0]
    assert stopped, "REORIENT never had to unwind a module in this set"
    # The start-stop costs time on those tasks (in total: a short unwind may cost nothing).
    assert sum(reorient[i].completion_s for i in stopped) > sum(better[i].completion_s for i in stopped)  # type: ignore[misc]
    assert max(reorient[i].held_s for i in stopped) > 1.0  # a full unwinding turn at π rad/s takes 2 s
