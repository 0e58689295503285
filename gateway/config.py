"""Typed parameters of the gateway's pure parts: conditions, swerve geometry, MRAC, arm, plant.

Every value the paper states is cited; every value it does not give is marked
"chosen" with the reason (docs/controllers.md lists them together). Dataclasses
are frozen and validated when built, so a bad value fails where it was written,
with its field named, never halfway through a control tick.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from enum import Enum
from typing import Any

import numpy as np

from gateway.kinematics.frames import Pose, ReferencePoint, quat_from_axis_angle

__all__ = [
    "STIFFNESS_PRESETS",
    "ArmGeometry",
    "CmoGeometry",
    "Condition",
    "ConfigError",
    "DeadbandShape",
    "JointSimParams",
    "LeaderParams",
    "MracGains",
    "ModuleGeometry",
    "PlantParams",
    "ReferencePoint",
    "StiffnessPreset",
    "SwerveGeometry",
    "TrackerOffsets",
    "WrapStrategy",
]


class ConfigError(ValueError):
    """A parameter is missing, unknown or out of range; the message names where and which."""


def _require(ok: bool, where: str, message: str) -> None:
    if not ok:
        raise ConfigError(f"{where}: {message}")


def _positive(value: float, where: str) -> None:
    _require(isinstance(value, (int, float)) and math.isfinite(value) and value > 0, where, f"must be a positive number, got {value!r}")


def _non_negative(value: float, where: str) -> None:
    _require(isinstance(value, (int, float)) and math.isfinite(value) and value >= 0, where, f"must be a number >= 0, got {value!r}")


class DeadbandShape(str, Enum):
    """RECTANGULAR is the paper's per-axis band; CIRCULAR is its proposed future work."""

    RECTANGULAR = "rectangular"
    CIRCULAR = "circular"


class WrapStrategy(str, Enum):
    """How a steering module keeps within its wire-wrap limits (see gateway/kinematics/swerve.py)."""

    REORIENT = "reorient"
    BETTER = "better"


@dataclass(frozen=True)
class StiffnessPreset:
    """Arm stiffness setting of a condition.

    On the robot the stiffness is set by the chambers' bias (co-contraction) pressure;
    the planar spring-damper values are what the simulated plant uses for that preset.
    """

    name: str
    p_bias_kpa: float
    k_xy: tuple[float, float]  # N/m along the base's x and y
    c_xy: tuple[float, float]  # N s/m
    k_yaw: float  # N m/rad
    c_yaw: float  # N m s/rad

    def __post_init__(self) -> None:
        where = f"stiffness preset {self.name!r}"
        _positive(self.p_bias_kpa, f"{where}.p_bias_kpa")
        for i, (k, c) in enumerate(zip(self.k_xy, self.c_xy, strict=True)):
            _positive(k, f"{where}.k_xy[{i}]")
            _non_negative(c, f"{where}.c_xy[{i}]")
        _positive(self.k_yaw, f"{where}.k_yaw")
        _non_negative(self.c_yaw, f"{where}.c_yaw")


# Chosen (the paper names "relative stiffness" settings without values): three bias
# pressures inside the ~200 kPa regulator limit, and planar stiffnesses such that a
# comfortable push (20-40 N) displaces the end effector 0.1-0.3 m.
STIFFNESS_PRESETS: dict[str, StiffnessPreset] = {
    p.name: p
    for p in (
        StiffnessPreset("soft", 70.0, (120.0, 120.0), (40.0, 40.0), 30.0, 12.0),
        StiffnessPreset("medium", 100.0, (180.0, 180.0), (50.0, 50.0), 45.0, 15.0),
        StiffnessPreset("stiff", 130.0, (260.0, 260.0), (60.0, 60.0), 65.0, 18.0),
    )
}


@dataclass(frozen=True)
class Condition:
    """One set's robot parameters (the study varies these between sets).

    k_p, delta_db and v_max are the paper's symbols (Eqs. 2-4). The yaw gain is not in
    the paper (planar translation only) and is off by default.
    """

    stiffness: str = "medium"
    reference_point: ReferencePoint = ReferencePoint.CMO_CENTRE  # the paper's analysed sets
    k_p: float = 2.5  # 1/s, chosen: 0.5 m/s needs 0.2 m beyond the band
    delta_db: float = 0.05  # m, studies/paper.yaml's (chosen there: above tracker noise and arm sag)
    deadband_shape: DeadbandShape = DeadbandShape.RECTANGULAR  # the paper's
    v_max: float = 0.5  # m/s, the paper's safety limit
    k_yaw: float = 0.0  # 1/s, 0 = off (the paper commands no rotation)
    delta_db_yaw: float = math.radians(5.0)  # rad, chosen, only used when k_yaw > 0
    omega_max: float = 0.5  # rad/s, chosen, only used when k_yaw > 0

    def __post_init__(self) -> None:
        _require(self.stiffness in STIFFNESS_PRESETS, "condition.stiffness", f"unknown preset {self.stiffness!r}, expected one of {sorted(STIFFNESS_PRESETS)}")
        _require(isinstance(self.reference_point, ReferencePoint), "condition.reference_point", f"expected one of {[r.value for r in ReferencePoint]}, got {self.reference_point!r}")
        _require(isinstance(self.deadband_shape, DeadbandShape), "condition.deadband_shape", f"expected one of {[s.value for s in DeadbandShape]}, got {self.deadband_shape!r}")
        _positive(self.k_p, "condition.k_p")
        _non_negative(self.delta_db, "condition.delta_db")
        _positive(self.v_max, "condition.v_max")
        _non_negative(self.k_yaw, "condition.k_yaw")
        _non_negative(self.delta_db_yaw, "condition.delta_db_yaw")
        _positive(self.omega_max, "condition.omega_max")

    @property
    def preset(self) -> StiffnessPreset:
        return STIFFNESS_PRESETS[self.stiffness]

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], where: str = "condition") -> Condition:
        """Build from a parsed YAML/JSON mapping; unknown or mistyped fields are named."""
        _require(isinstance(data, Mapping), where, f"expected a mapping, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        _require(not unknown, where, f"unknown field(s) {unknown}, expected some of {sorted(known)}")
        kwargs: dict[str, Any] = dict(data)
        for name, enum in (("reference_point", ReferencePoint), ("deadband_shape", DeadbandShape)):
            if name in kwargs:
                try:
                    kwargs[name] = enum(kwargs[name])
                except ValueError:
                    raise ConfigError(f"{where}.{name}: expected one of {[e.value for e in enum]}, got {kwargs[name]!r}") from None
        try:
            return cls(**kwargs)
        except ConfigError as exc:
            raise ConfigError(str(exc).replace("condition", where, 1)) from None


@dataclass(frozen=True)
class ModuleGeometry:
    """One steerable module: steering axis position in the base frame and how its motors are wired."""

    name: str
    x: float
    y: float
    steer_offset_turns: float = 0.0  # steering motor position (turns) when the wheel faces +x
    steer_direction: int = 1  # +1 if a positive motor turn steers counter-clockwise seen from above
    wheel_direction: int = 1  # +1 if a positive hub turn drives the wheel forward at 0 steering

    def __post_init__(self) -> None:
        _require(self.steer_direction in (1, -1), f"module {self.name}.steer_direction", "must be +1 or -1")
        _require(self.wheel_direction in (1, -1), f"module {self.name}.wheel_direction", "must be +1 or -1")


def _default_modules() -> tuple[ModuleGeometry, ...]:
    # Chosen: a 0.6 m x 0.5 m wheel base (the paper gives no dimensions).
    return (
        ModuleGeometry("front_left", 0.30, 0.25),
        ModuleGeometry("front_right", 0.30, -0.25),
        ModuleGeometry("rear_left", -0.30, 0.25),
        ModuleGeometry("rear_right", -0.30, -0.25),
    )


@dataclass(frozen=True)
class SwerveGeometry:
    """Four steerable modules (hub motor + castor motor), their limits and the wrap strategy."""

    modules: tuple[ModuleGeometry, ...] = field(default_factory=_default_modules)
    wheel_radius: float = 0.0825  # m, chosen: a 6.5-inch hub-motor wheel
    wheel_gear_ratio: float = 1.0  # hub motor turns per wheel turn (hub motors are direct drive)
    steer_gear_ratio: float = 20.0  # castor motor turns per steering turn, chosen (90° castor gearbox)
    steer_min: float = -math.pi  # rad, unwrapped; chosen (wire wrap), the paper gives none
    steer_max: float = math.pi
    wheel_speed_max: float = 1.0  # m/s per module, chosen: above the diagonal 0.5*sqrt(2) of Eq. 4
    steer_rate_max: float = math.pi  # rad/s, chosen: half a steering turn per second
    hold_speed: float = 0.005  # m/s: below this a module keeps its heading
    strategy: WrapStrategy = WrapStrategy.BETTER
    unwind_speed: float = 0.05  # m/s: BETTER may unwind a module moving slower than this
    unwind_angle: float = 0.75 * math.pi  # rad from mid-range beyond which BETTER unwinds

    def __post_init__(self) -> None:
        _require(len(self.modules) >= 2, "swerve.modules", "needs at least two modules")
        names = [m.name for m in self.modules]
        _require(len(set(names)) == len(names), "swerve.modules", f"duplicate module names {names}")
        for name in ("wheel_radius", "wheel_gear_ratio", "steer_gear_ratio", "wheel_speed_max", "steer_rate_max", "hold_speed", "unwind_speed"):
            _positive(getattr(self, name), f"swerve.{name}")
        _require(self.steer_max - self.steer_min >= math.pi, "swerve.steer_min/steer_max", "the steering range must span at least pi so every heading has an equivalent inside it")
        _require(isinstance(self.strategy, WrapStrategy), "swerve.strategy", f"expected one of {[s.value for s in WrapStrategy]}")
        half = 0.5 * (self.steer_max - self.steer_min)
        _require(math.pi / 2 < self.unwind_angle <= half, "swerve.unwind_angle", f"must be in (pi/2, {half:.3f}] so unwinding cannot oscillate")

    @property
    def steer_mid(self) -> float:
        return 0.5 * (self.steer_min + self.steer_max)


@dataclass(frozen=True)
class MracGains:
    """Slotine-Li adaptive joint controller, per generalized coordinate (u, v of each joint).

    Reference model and Lambda follow the BYU lab's settings (tau = 1 s, zeta = 1,
    Lambda = 5); the regressor gains and K_D are chosen for the physical regressor
    [q_r'', q_r', q, 1] used here (see docs/controllers.md).
    """

    q_ref: tuple[float, ...] = (0.0, math.radians(30.0)) * 3  # (u0, v0, u1, v1, u2, v2), the paper's 30°
    tau_ref: float = 1.0  # s, reference-model time constant
    zeta_ref: float = 1.0
    lam: float = 5.0  # 1/s, sliding-surface slope Lambda
    k_d: float = 10.0  # kPa s/rad, chosen
    gamma: tuple[float, float, float, float] = (1.0, 5.0, 50.0, 50.0)  # for [q_r'', q_r', q, 1], chosen
    theta0: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    rate_cutoff_hz: float = 10.0  # low-pass on the differentiated joint angle
    steady_angle_tol: float = math.radians(1.0)
    steady_rate_tol: float = math.radians(2.0)  # rad/s
    steady_hold_s: float = 2.0
    kpa_per_torque: float = 1.0  # torque is the pair's ± pressure offset in kPa (as BYU's p = 200 ± tau)
    p_min_kpa: float = 10.0  # chosen: keep every bellows inflated
    p_max_kpa: float = 200.0  # the paper's regulator limit

    def __post_init__(self) -> None:
        _require(len(self.q_ref) == 6, "mrac.q_ref", f"needs 6 values (u, v per joint), got {len(self.q_ref)}")
        for name in ("tau_ref", "zeta_ref", "lam", "k_d", "rate_cutoff_hz", "steady_angle_tol", "steady_rate_tol", "kpa_per_torque"):
            _positive(getattr(self, name), f"mrac.{name}")
        _non_negative(self.steady_hold_s, "mrac.steady_hold_s")
        _require(len(self.gamma) == 4 and all(g >= 0 for g in self.gamma), "mrac.gamma", "needs 4 values >= 0")
        _require(len(self.theta0) == 4, "mrac.theta0", "needs 4 values")
        _require(0 <= self.p_min_kpa < self.p_max_kpa, "mrac.p_min_kpa/p_max_kpa", "need 0 <= p_min < p_max")


def _rot_y(angle: float) -> np.ndarray:
    return quat_from_axis_angle(np.array([0.0, 1.0, 0.0]), angle)


@dataclass(frozen=True)
class ArmGeometry:
    """The three bellows joints and rigid links, for the constant-curvature forward model."""

    joint_lengths: tuple[float, float, float] = (0.225, 0.225, 0.225)  # m, BYU params.yaml joint_height
    link_lengths: tuple[float, float] = (0.25, 0.20)  # m between joints, chosen
    mount: Pose = field(default_factory=lambda: Pose(np.array([0.15, 0.0, 0.15]), np.array([0.0, 0.0, 0.0, 1.0])))
    # Last tip disk -> end-effector body frame: a short plate, then turn the disk's z
    # (pointing forward when the arm sits at 3 x 30°) back to x forward, z up.
    tip_to_ee: Pose = field(default_factory=lambda: Pose(np.array([0.0, 0.0, 0.10]), _rot_y(-math.pi / 2)))

    def __post_init__(self) -> None:
        for i, length in enumerate(self.joint_lengths):
            _positive(length, f"arm.joint_lengths[{i}]")
        for i, length in enumerate(self.link_lengths):
            _non_negative(length, f"arm.link_lengths[{i}]")


@dataclass(frozen=True)
class TrackerOffsets:
    """Fixed tracker-to-body transforms T_tracker_body, measured at bring-up (docs/hardware.md)."""

    base: Pose = field(default_factory=Pose.identity)
    end_effector: Pose = field(default_factory=Pose.identity)


@dataclass(frozen=True)
class CmoGeometry:
    """The co-manipulation object: 1.37 m x 0.55 m, 11 kg (the paper), rigid on the end effector."""

    length: float = 1.37
    width: float = 0.55
    mass: float = 11.0
    ee_to_centre: Pose = field(default_factory=lambda: Pose(np.array([0.60, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, 1.0])))
    ee_to_handles: Pose = field(default_factory=lambda: Pose(np.array([1.25, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, 1.0])))

    @property
    def yaw_inertia(self) -> float:
        """About the centre, a uniform plate: m (l^2 + w^2) / 12."""
        return self.mass * (self.length**2 + self.width**2) / 12.0


@dataclass(frozen=True)
class JointSimParams:
    """One simulated bellows coordinate: m q'' + b q' + k (q - rest) + load = c (p+ - p-)/2.

    Chosen to look like a pressurised bellows joint (a few hertz, lightly damped) with
    the torque unit of MracGains (kPa of pair offset); the controller is not told them.
    """

    inertia: float = 0.25
    damping: float = 2.5
    stiffness: float = 60.0  # per rad
    rest: float = 0.0  # rad, where the joint sits with equal pair pressures
    torque_per_kpa: float = 1.0

    def __post_init__(self) -> None:
        for name in ("inertia", "stiffness", "torque_per_kpa"):
            _positive(getattr(self, name), f"joint_sim.{name}")
        _non_negative(self.damping, "joint_sim.damping")


@dataclass(frozen=True)
class PlantParams:
    """Simulated planar plant (base + arm spring-damper + CMO)."""

    base_accel_max: float = 1.0  # m/s^2, chosen; see swerve.accel_from_vel_ramp for the ODrive link
    base_yaw_accel_max: float = 2.0  # rad/s^2, chosen
    substep_s: float = 0.002  # integration step inside one plant step
    # Where the CMO's centre starts (world x, y in m, yaw in rad): the workspace centre of
    # studies/paper.yaml, where the paper's participants started and ended each set.
    cmo_start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # The arm's direction effects (the paper saw y-tasks slower than x-tasks and x- slower than x+):
    # its sideways (base y) and twist stiffness are the preset's times k_y_scale (a push at the handles
    # sideways also turns the CMO, which moves its centre sideways), and pushed toward the base
    # (base -x) the bellows are stiffer by the factor 1 + bellows_bias. Fitted values: gateway/sim/population.yaml.
    k_y_scale: float = 1.0
    bellows_bias: float = 0.0
    cmo: CmoGeometry = field(default_factory=CmoGeometry)
    arm: ArmGeometry = field(default_factory=ArmGeometry)
    trackers: TrackerOffsets = field(default_factory=TrackerOffsets)

    def __post_init__(self) -> None:
        for name in ("base_accel_max", "base_yaw_accel_max", "substep_s", "k_y_scale"):
            _positive(getattr(self, name), f"plant.{name}")
        _require(self.bellows_bias > -1.0, "plant.bellows_bias", "must be > -1 (the stiffness stays positive)")


@dataclass(frozen=True)
class LeaderParams:
    """Simulated participant (chosen values; human-like, not fitted to the study's data)."""

    reaction_s: tuple[float, float] = (0.35, 0.08)  # mean, SD of the time from goal shown to first push
    duration_base_s: float = 3.0  # planned minimum-jerk duration = base + per_m * distance
    duration_per_m_s: float = 1.5
    duration_sd: float = 0.12  # relative spread of the planned duration
    k_hand: float = 350.0  # N/m, arm impedance of the participant toward the planned point
    c_hand: float = 90.0  # N s/m
    k_hold: float = 1000.0  # N/m, holding still (co-contracted) at the goal or before moving
    c_hold: float = 150.0  # N s/m
    k_hand_yaw: float = 120.0  # N m/rad, the participant also holds the CMO's heading
    c_hand_yaw: float = 25.0
    force_max: float = 40.0  # N, the most the participant pushes (horizontal)
    torque_max: float = 20.0  # N m (two hands ~0.45 m apart)
    noise_n: float = 2.0  # N, SD of the slowly varying force noise
    noise_tau_s: float = 0.3  # s, its correlation time
    tolerance_m: float = 0.03  # the participant stops walking within this of the goal
    stop_speed: float = 0.05  # m/s, and slower than this
    lean_rate: float = 2.0  # 1/s, how fast the push grows when the CMO is stuck short of the goal
    rejoin_m: float = 0.045  # walks it back if it drifts this far (below the study's completion tolerance)
    wobble: float = 0.0  # SD of a planned path's sideways bulge, per metre of the move (0: a straight line)
    split_diagonal: float = 0.0  # probability of making a diagonal move x first, then y (as some of the paper's did)

    def __post_init__(self) -> None:
        for name in ("duration_base_s", "k_hand", "k_hold", "force_max", "torque_max", "noise_tau_s", "tolerance_m", "stop_speed", "rejoin_m"):
            _positive(getattr(self, name), f"leader.{name}")
        for name in ("duration_per_m_s", "duration_sd", "lean_rate", "c_hand", "c_hold", "k_hand_yaw", "c_hand_yaw", "noise_n", "wobble"):
            _non_negative(getattr(self, name), f"leader.{name}")
        _require(self.reaction_s[0] >= 0 and self.reaction_s[1] >= 0, "leader.reaction_s", "mean and SD must be >= 0")
        _require(self.rejoin_m > self.tolerance_m, "leader.rejoin_m", "must exceed tolerance_m, or the participant never settles")
        _require(0.0 <= self.split_diagonal <= 1.0, "leader.split_diagonal", "is a probability, in [0, 1]")
