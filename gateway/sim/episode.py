"""Closed-loop co-simulation of participant, CMO, arm and base, unpaced (plain function calls).

One tick is the gateway's data flow with ideal drivers in between: plant state ->
displacement controller (Algorithm 1) -> swerve modules -> the twist those modules
actually produce (least-squares forward kinematics, so REORIENT's stops and BETTER's
fades show up as base motion) -> plant, with the simulated leader's wrench on the
handles. It runs as fast as the CPU allows, for tests and parameter sweeps; the
gateway's real loop runs the same pieces behind its drivers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from gateway.config import Condition, LeaderParams, MracGains, PlantParams, SwerveGeometry
from gateway.controllers.displacement import DisplacementController
from gateway.kinematics.frames import Pose, Twist2D, wrap_angle
from gateway.kinematics.swerve import SwerveCommand, SwerveDrive, forward_kinematics
from gateway.sim.leader import LeaderAction, SimulatedLeader
from gateway.sim.plant import PlanarPlant, PlantState

__all__ = ["CoSimulation", "EpisodeConfig", "TaskResult", "run_set"]


@dataclass(frozen=True)
class EpisodeConfig:
    """Timing of a simulated set; completion mirrors the study's rule (tolerance held for a dwell)."""

    dt: float = 0.005
    settle_s: float = 1.0  # before the first goal
    pause_s: float = 5.0  # between tasks, as in the paper
    timeout_s: float = 60.0
    completion_tol_m: float = 0.05
    completion_yaw_tol: float = math.radians(5.0)
    dwell_s: float = 0.5


@dataclass(frozen=True)
class TaskResult:
    """One simulated task: time from the goal appearing to entering (and staying in) tolerance."""

    offset: tuple[float, float]
    completion_s: float | None  # None: timed out
    path_length_m: float  # travelled by the CMO centre until completion
    peak_speed: float  # of the CMO centre, m/s
    held_s: float  # time the swerve modules held the base still (REORIENT)
    samples: int


@dataclass
class CoSimulation:
    """Participant + plant + displacement controller + swerve, advanced by ``step``."""

    condition: Condition
    seed: int
    plant_params: PlantParams = field(default_factory=PlantParams)
    leader_params: LeaderParams = field(default_factory=LeaderParams)
    swerve: SwerveGeometry = field(default_factory=SwerveGeometry)
    q_rest: tuple[float, ...] = MracGains().q_ref

    def __post_init__(self) -> None:
        self.plant = PlanarPlant(self.plant_params, self.condition.preset, self.q_rest)
        self.leader = SimulatedLeader(self.leader_params, np.random.default_rng(self.seed))
        self.controller = DisplacementController(self.condition, self.plant_params.cmo.ee_to_centre)
        self.drive = SwerveDrive(self.swerve)
        st = self.plant.state
        self.controller.zero(st.base_pose, st.ee_pose)
        self.now_ns = 0

    def step(self, goal: Pose | None, dt: float) -> tuple[PlantState, Twist2D, SwerveCommand, LeaderAction]:
        """One control tick; returns the state after it, the commands and the participant's action."""
        st = self.plant.state
        twist = self.controller.step(st.base_pose, st.ee_pose)
        cmd = self.drive.step(twist, dt)
        actual = forward_kinematics([m.steer_angle for m in cmd.modules], [m.wheel_speed for m in cmd.modules], self.swerve)
        action = self.leader.step(goal, st.cmo_pose, st.cmo_velocity, self.now_ns, dt)
        st = self.plant.step(actual, action.force, action.torque, dt)
        self.now_ns += round(dt * 1e9)
        return st, twist, cmd, action


def run_set(
    offsets: Sequence[tuple[float, float]],
    condition: Condition,
    seed: int,
    config: EpisodeConfig | None = None,
    *,
    swerve: SwerveGeometry | None = None,
    leader_params: LeaderParams | None = None,
    plant_params: PlantParams | None = None,
) -> list[TaskResult]:
    """Run a set of tasks (each an (x, y) move of the CMO goal from the previous goal)."""
    cfg = config or EpisodeConfig()
    sim = CoSimulation(
        condition,
        seed,
        plant_params=plant_params or PlantParams(),
        leader_params=leader_params or LeaderParams(),
        swerve=swerve or SwerveGeometry(),
    )
    dt = cfg.dt
    for _ in range(round(cfg.settle_s / dt)):
        sim.step(None, dt)
    start = sim.plant.state.cmo_pose
    gx, gy, gyaw = float(start.position[0]), float(start.position[1]), start.yaw
    results = []
    for dx, dy in offsets:
        gx, gy = gx + dx, gy + dy
        goal = Pose.from_xy_yaw(gx, gy, gyaw, z=float(start.position[2]))
        results.append(_run_task(sim, goal, (dx, dy), cfg))
        for _ in range(round(cfg.pause_s / dt)):
            sim.step(goal, dt)
    return results


def _run_task(sim: CoSimulation, goal: Pose, offset: tuple[float, float], cfg: EpisodeConfig) -> TaskResult:
    dt = cfg.dt
    prev = sim.plant.state.cmo_pose.position[:2].copy()
    path = peak = held = 0.0
    inside_since: float | None = None
    path_at_entry = 0.0
    n = round(cfg.timeout_s / dt)
    for i in range(1, n + 1):
        st, _, cmd, _ = sim.step(goal, dt)
        pos = st.cmo_pose.position[:2]
        path += float(np.hypot(*(pos - prev)))
        prev = pos.copy()
        peak = max(peak, math.hypot(st.cmo_velocity[0], st.cmo_velocity[1]))
        held += dt if cmd.holding else 0.0
        t = i * dt
        inside = float(np.hypot(*(pos - goal.position[:2]))) <= cfg.completion_tol_m and abs(wrap_angle(st.cmo_pose.yaw - goal.yaw)) <= cfg.completion_yaw_tol
        if inside and inside_since is None:
            inside_since, path_at_entry = t, path
        elif not inside:
            inside_since = None
        if inside_since is not None and t - inside_since >= cfg.dwell_s:
            return TaskResult(offset, inside_since, path_at_entry, peak, held, i)
    return TaskResult(offset, None, path, peak, held, n)
