"""The control loop: read every device -> estimate -> controllers -> supervisor -> kinematics -> write.

One ``tick(now_ns, dt)`` is one pass of the ros2_control shape, with the time given:

1. read every driver into one snapshot (a driver that raises becomes a fault string,
   never an exception halfway through a tick);
2. estimate: base and end-effector body poses from their trackers, Δp of the
   condition's reference point (Eq. 1), the joint angles (u, v) of each bellows joint
   from the disks at its two ends (constant curvature), the base twist measured by
   the wheel and steering encoders, the participant's force from the handle F/T sensors;
3. operator commands (from the command port, or ``command()`` in-process) judged by
   the supervisor against this tick's health and acked;
4. controllers: displacement (Algorithm 1) -> base twist; MRAC -> chamber pressures;
5. the supervisor caps or zeroes that candidate; only what it returns is written;
6. swerve kinematics turns the allowed twist into module setpoints (skipped, and every
   wheel told zero with steering held, whenever the base may not move);
7. write motors and pressures; publish gateway_state every few ticks.

Why 200 Hz by default: 5 ms ticks resolve the deadman and a fault to one tick; the
human-in-the-loop follower has a bandwidth of a few hertz, the ODrive encoder
estimates arrive at 100 Hz and PneuDrive reports at 500 Hz, so faster ticks buy no
control; and 8 axes at 200 Hz setpoints + their cyclic feedback take 33.5 % of a
1 Mbit/s CAN bus (worst-case stuffing), under the 50 % budget, while the drivers rate
limit setpoints to ``command_rate_hz`` whatever the loop rate (bench/control.py).
"""

from __future__ import annotations

import gc
import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import zmq

from gateway.command_port import CommandPort
from gateway.config import (
    STIFFNESS_PRESETS,
    ArmGeometry,
    CmoGeometry,
    Condition,
    ConfigError,
    DeadbandShape,
    MracGains,
    TrackerOffsets,
)
from gateway.controllers.displacement import DisplacementController
from gateway.controllers.mrac import JointMrac
from gateway.drivers.base import (
    AxesReading,
    AxisSetpoint,
    Fault as DriverFault,
    ForceTorqueSensor,
    Lifecycle,
    MotorAxes,
    PoseReading,
    PoseSource,
    PressureLink,
    PressureReading,
    WrenchReading,
)
from gateway.kinematics.constant_curvature import joint_angles_from_orientations
from gateway.kinematics.frames import Pose, ReferencePoint, Twist2D, body_pose_from_tracker
from gateway.kinematics.swerve import (
    SwerveDrive,
    forward_kinematics,
    steer_angle_from_turns,
    to_odrive,
    wheel_speed_from_turns,
)
from gateway.supervisor import (
    ActuatorCommand,
    AxisHealth,
    Decision,
    Event,
    Health,
    Readiness,
    State,
    Supervisor,
    SupervisorLimits,
    Verdict,
)
from protocols.poses import pose_in_frame
from protocols.records import fast_init
from protocols.timebase import Timebase

__all__ = ["Devices", "GatewayLoop", "LoopConfig", "MracMode", "Pacer", "Pacing", "RealClock", "RunStats", "SimClock",
           "TickResult", "Wiring", "condition_from_message", "run"]

log = logging.getLogger("comanip.gateway.loop")

CLOSED_LOOP_CONTROL = 8  # ODrive AxisState
WATCHDOG_TIMER_EXPIRED = 0x800  # ODrive AxisError
_COVERED_AXIS_FAULTS = frozenset({"heartbeat_lost", "axis_error", "watchdog", "not_closed_loop"})
_CAN_FAULTS = frozenset({"bus_error", "bus_error_frame", "tx_failed", "bus_open_failed"})
_STALE_FAULTS = frozenset({"stale", "not_seen", "tracker_lost", "link_lost"})
MAX_GC_SKIPS = 200  # ticks in a row without the slack to collect, after which the next one collects anyway
SUMMARY_INTERVAL_S = 10.0  # while the base is held by a fault, one log line per this many clock seconds


class MracMode:
    OFF = "off"  # constant pressure: every chamber at the stiffness preset's bias
    SETTLE = "settle"
    FROZEN = "frozen"


@dataclass(frozen=True)
class Devices:
    """The four device kinds, real or simulated; the loop talks only to these interfaces."""

    motors: MotorAxes
    pressure: PressureLink
    force: Mapping[str, ForceTorqueSensor]
    poses: PoseSource

    def all(self) -> list[Any]:
        return [self.motors, self.pressure, *self.force.values(), self.poses]


@dataclass(frozen=True)
class Wiring:
    """Which axis drives which module, and which pressure joint is which arm joint."""

    modules: tuple[tuple[str, str, str], ...]  # (module, wheel axis, steer axis) in SwerveGeometry order
    joints: tuple[str, ...]  # pressure-link joint names, base to tip

    @classmethod
    def from_hardware(cls, hw: Any) -> Wiring:
        """From a gateway.drivers.config.HardwareConfig (axes carry module and role)."""
        rows = []
        for m in hw.swerve.modules:
            roles = {a.role: a.name for a in hw.odrive.axes if a.module == m.name}
            if set(roles) != {"wheel", "steer"}:
                raise ConfigError(f"odrive.axes: module {m.name} needs one wheel and one steer axis, has {sorted(roles)}")
            rows.append((m.name, roles["wheel"], roles["steer"]))
        return cls(tuple(rows), tuple(hw.pneumatic.joints))


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = 200.0
    state_rate_hz: float = 100.0  # gateway_state messages per second (every rate/state_rate ticks)
    swerve: Any = None  # gateway.config.SwerveGeometry (from the hardware file)
    arm: ArmGeometry = field(default_factory=ArmGeometry)
    cmo: CmoGeometry = field(default_factory=CmoGeometry)
    trackers: TrackerOffsets = field(default_factory=TrackerOffsets)
    mrac: MracGains = field(default_factory=MracGains)
    limits: SupervisorLimits = field(default_factory=SupervisorLimits)
    base_tracker: str = "base"
    ee_tracker: str = "end_effector"
    link_trackers: tuple[str, ...] = ("link_1", "link_2")  # on the links between the joints
    handle_sensors: tuple[str, ...] = ("handle_left", "handle_right")
    robot_sensor: str = "robot"

    def __post_init__(self) -> None:
        if not (isinstance(self.rate_hz, (int, float)) and 1.0 <= self.rate_hz <= 2000.0):
            raise ConfigError(f"loop.rate_hz: expected 1..2000 Hz, got {self.rate_hz!r}")
        if not (0 < self.state_rate_hz <= self.rate_hz):
            raise ConfigError(f"loop.state_rate_hz: expected (0, rate_hz], got {self.state_rate_hz!r}")
        if len(self.link_trackers) != len(self.arm.joint_lengths) - 1:
            raise ConfigError("loop.link_trackers: one tracker per link between joints")


@fast_init
@dataclass(frozen=True, slots=True)
class Estimate:
    """What the loop believes this tick (world frame unless noted); None = not known now."""

    base: Pose | None
    ee: Pose | None
    q: np.ndarray | None  # (u0, v0, u1, v1, u2, v2)
    twist_measured: Twist2D | None  # base frame, from the encoders
    steer_angles: tuple[float, ...] | None
    human_force: tuple[float, float, float] | None
    robot_force: tuple[float, float, float] | None
    cmo: Pose | None = None  # the CMO centre (end effector * ee_to_centre)


@dataclass(frozen=True)
class TickResult:
    tick: int
    t_ns: int
    dt: float
    decision: Decision
    candidate: ActuatorCommand
    setpoints: Mapping[str, AxisSetpoint]
    estimate: Estimate
    health: Health
    verdicts: tuple[tuple[str, Verdict], ...]
    compute_ns: int


class _Heartbeats(Protocol):
    last_heartbeat_ns: int | None
    server_gone: str
    server_stalled: bool


class _LocalDeadman:
    """The deadman source when no command port runs (in-process operator of an unpaced sim)."""

    last_heartbeat_ns: int | None = None
    server_gone = ""
    server_stalled = False


def condition_from_message(data: Mapping[str, Any]) -> tuple[str, Condition]:
    """A protocol Condition (gateway_command.condition) -> (name, gateway.config.Condition)."""
    try:
        return str(data["name"]), Condition(
            stiffness=data["stiffness_preset"],
            reference_point=ReferencePoint(data["reference_point"]),
            k_p=float(data["k_p"]),
            delta_db=float(data["deadband_m"]),
            deadband_shape=DeadbandShape(data["deadband_shape"]),
            v_max=float(data["v_max_mps"]),
        )
    except KeyError as exc:
        raise ConfigError(f"condition: missing field {exc.args[0]!r}") from None
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _world_vector(pose: Pose | None, local: tuple[float, float, float]) -> tuple[float, float, float]:
    """A vector given in a body frame, in the world (the sensors sit on the CMO, axes with its frame)."""
    if pose is None:
        return local
    return pose.rotate(*local)


class GatewayLoop:
    """The gateway's tick. Holds the controllers, the supervisor and the device handles."""

    def __init__(self, devices: Devices, wiring: Wiring, config: LoopConfig, *,
                 port: CommandPort | None = None, logger: logging.Logger = log) -> None:
        if config.swerve is None:
            raise ConfigError("loop.swerve: the swerve geometry is required (from the hardware file)")
        self.devices = devices
        self.wiring = wiring
        self.config = config
        self.port = port
        self._log = logger
        self.supervisor = Supervisor(config.limits)
        self.swerve = SwerveDrive(config.swerve)
        self._deadman: _Heartbeats = port if port is not None else _LocalDeadman()
        self.condition_name: str | None = None
        self.displacement: DisplacementController | None = None
        self.mrac: JointMrac | None = None
        self.mrac_mode = MracMode.OFF
        self.tick_count = 0
        self._health = Health()
        self._estimate = Estimate(None, None, None, None, None, None, None)
        self._last_pressures: tuple[tuple[float, ...], ...] | None = None
        self._pending_faults: list[str] = []
        self._enable_tried = False
        self._pneumatics_live = False  # the arm is actuated only after the operator's first arm/MRAC command
        self._swerve_synced = False
        self._state_every = max(1, round(config.rate_hz / config.state_rate_hz))
        self._last_poses: dict[str, tuple[Pose, int]] = {}  # for the state message while a tracker is out
        self.listeners: list[Callable[[TickResult], None]] = []
        self.defer_publish = False  # the runner publishes gateway_state in the tick's slack (publish_state)
        self._state_out: dict[str, Any] | None = None
        self._logged_codes: tuple[str, ...] = ()
        self._logged_state = State.DISARMED
        self._held_since_ns = self._summary_ns = 0

    @property
    def period_s(self) -> float:
        return 1.0 / self.config.rate_hz

    # -- lifecycle ---------------------------------------------------------------------
    def connect(self) -> list[str]:
        """Bring every device up read-only (axes idle); returns the faults reported."""
        faults: list[str] = []
        for dev in self.devices.all():
            status = dev.connect()
            faults += [self._fault_text(f) for f in status.faults]
        for text in faults:
            self._log.warning("connect: %s", text)
        return faults

    def pollables(self) -> tuple[Pollable, ...]:
        """Every connected device's descriptors, for the runner's poller."""
        out: list[Pollable] = []
        for dev in self.devices.all():
            try:
                out += dev.pollables()
            except Exception as exc:  # a device without a descriptor is still read at every tick
                self._log.warning("pollables of %s: %s", type(dev).__name__, exc)
        return tuple(out)

    def close(self) -> None:
        """Stop the base, then release every device (safe twice)."""
        for dev in self.devices.all():
            try:
                if dev is self.devices.motors and dev.lifecycle is not Lifecycle.CLOSED:
                    dev.write({})
                dev.close()
            except Exception as exc:  # closing must reach every device
                self._log.error("close %s: %s", type(dev).__name__, exc)

    # -- in-process operator -----------------------------------------------------------
    def feed_local_heartbeat(self, now_ns: int) -> None:
        """Deadman input when there is no command port (unpaced simulation runs only)."""
        if self.port is not None:
            raise RuntimeError("the deadman is fed by the command port's server heartbeats")
        self._deadman.last_heartbeat_ns = now_ns

    def command(self, name: str, now_ns: int, *, condition: Mapping[str, Any] | None = None, reason: str = "") -> Verdict:
        """Apply one operator command now, against the last tick's health (as an ack would say)."""
        return self._apply(name, condition, reason, now_ns)

    # -- the tick ------------------------------------------------------------------------
    def tick(self, now_ns: int, dt: float) -> TickResult:
        t_start = time.perf_counter_ns()
        snap = self._read()
        est = self._estimate_from(snap)
        health = self._health_from(snap, est, now_ns)
        self._health, self._estimate = health, est
        verdicts: list[tuple[str, Verdict]] = []
        if self.port is not None:
            for req in self.port.take_commands():
                verdict = self._apply(req.command, req.condition, req.reason, now_ns)
                self.port.ack(req, verdict.ok, verdict.reason, verdict.state.value)
                verdicts.append((req.command, verdict))
        candidate = self._control(est, dt)
        decision = self.supervisor.step(candidate, health, now_ns)
        self._log_supervisor(decision, now_ns)
        setpoints = self._write(decision, est, dt)
        if self.port is not None:
            self.port.supervisor_state = decision.state.value
            if self.tick_count % self._state_every == 0:
                self._state_out = self.state_payload(decision, est, health, now_ns, setpoints)
                if not self.defer_publish:
                    self.publish_state()
        result = TickResult(self.tick_count, now_ns, dt, decision, candidate, setpoints, est, health,
                            tuple(verdicts), time.perf_counter_ns() - t_start)
        self.tick_count += 1
        for listener in self.listeners:
            listener(result)
        return result

    def publish_state(self) -> None:
        """Encode, validate and send the tick's gateway_state, if it made one (the runner calls this in
        the slack after the tick: the encoding is I/O, not control, and costs ~0.2 ms)."""
        if self._state_out is not None and self.port is not None:
            payload, self._state_out = self._state_out, None
            self.port.publish("gateway_state", payload)

    def _log_supervisor(self, decision: Decision, now_ns: int) -> None:
        """Log what changed, not every tick: a transition to another state, a change in the stop
        reasons' codes, and while the base is held a summary every SUMMARY_INTERVAL_S."""
        moved = False
        for t in decision.transitions:
            if t.source is t.target:
                continue  # e.g. ESTOP -> ESTOP on each tick's fault: the reasons below say it once
            moved = True
            level = logging.WARNING if t.target is State.ESTOP else logging.INFO
            self._log.log(level, "supervisor %s -> %s on %s%s", t.source.value, t.target.value, t.event.value,
                          (": " + "; ".join(t.reasons)) if t.reasons else "")
        codes = tuple(dict.fromkeys(r.split(":", 1)[0] for r in decision.stop_reasons))
        state = decision.state
        if codes != self._logged_codes or state is not self._logged_state:
            if codes and codes != self._logged_codes and state is not State.DISARMED and not moved:
                self._log.log(logging.WARNING if state is State.ESTOP else logging.INFO, "supervisor %s: %s",
                              state.value, "; ".join(decision.stop_reasons[:4]))
            self._logged_codes, self._logged_state, self._held_since_ns = codes, state, now_ns
            self._summary_ns = now_ns
        elif codes and state is not State.DISARMED and now_ns - self._summary_ns >= SUMMARY_INTERVAL_S * 1e9:
            self._summary_ns = now_ns
            self._log.info("supervisor %s for %.1f s: %s", state.value, (now_ns - self._held_since_ns) / 1e9,
                           "; ".join(decision.stop_reasons[:4]))

    # -- 1. read -------------------------------------------------------------------------
    def _read(self) -> dict[str, Any]:
        snap: dict[str, Any] = {"faults": list(self._pending_faults)}
        self._pending_faults.clear()

        def guarded(key: str, fn: Callable[[], Any]) -> None:
            try:
                snap[key] = fn()
            except Exception as exc:  # a driver fault becomes a stop, not a crash
                snap[key] = None
                snap["faults"].append(f"{key}.read raised {type(exc).__name__}: {exc}")

        d = self.devices
        guarded("axes", d.motors.read)
        guarded("pressure", d.pressure.read)
        guarded("poses", d.poses.read)
        wrenches = {}
        for name, sensor in d.force.items():
            try:
                wrenches[name] = sensor.read()
            except Exception as exc:
                wrenches[name] = None
                snap["faults"].append(f"force[{name}].read raised {type(exc).__name__}: {exc}")
        snap["wrenches"] = wrenches
        return snap

    # -- 2. estimate -----------------------------------------------------------------------
    def _estimate_from(self, snap: dict[str, Any]) -> Estimate:
        cfg = self.config
        poses: PoseReading | None = snap["poses"]
        seen = poses.poses if poses is not None else {}
        base = body_pose_from_tracker(seen[cfg.base_tracker].pose, cfg.trackers.base) if cfg.base_tracker in seen else None
        ee = body_pose_from_tracker(seen[cfg.ee_tracker].pose, cfg.trackers.end_effector) if cfg.ee_tracker in seen else None
        q = None
        if base is not None and ee is not None and all(n in seen for n in cfg.link_trackers):
            # Joint j runs from the disk before it to the disk after it: the arm mount on the
            # base, then the link trackers (mounted square to their disks), then the plate
            # under the end effector.
            links = [seen[n].pose.xyzw for n in cfg.link_trackers]
            bases = [base.orientation_of(cfg.arm.mount), *links]
            tips = [*links, ee.orientation_of(cfg.arm.tip_to_ee.inverse())]
            q = joint_angles_from_orientations(bases, tips)
        axes: AxesReading | None = snap["axes"]
        twist = steer = None
        if axes is not None:
            try:
                angles, speeds = [], []
                for (module, wheel, steer_axis), geom in zip(self.wiring.modules, cfg.swerve.modules, strict=True):
                    angles.append(steer_angle_from_turns(axes.axes[steer_axis].pos_estimate, geom, cfg.swerve))
                    speeds.append(wheel_speed_from_turns(axes.axes[wheel].vel_estimate, geom, cfg.swerve))
                steer = tuple(angles)
                twist = forward_kinematics(angles, speeds, cfg.swerve)
            except KeyError as exc:
                snap["faults"].append(f"motors: no axis {exc.args[0]!r} in the reading")
        cmo = ee * cfg.cmo.ee_to_centre if ee is not None else None
        human = robot = None
        wrenches: dict[str, WrenchReading | None] = snap["wrenches"]
        handles = [wrenches.get(n) for n in cfg.handle_sensors]
        if handles and all(w is not None and w.wrench is not None for w in handles):
            fx, fy, fz = 0.0, 0.0, 0.0
            for i, w in enumerate(handles):  # summed in order, as numpy's sum over axis 0
                wx, wy, wz = w.wrench[:3]  # type: ignore[union-attr]
                fx, fy, fz = (wx, wy, wz) if i == 0 else (fx + wx, fy + wy, fz + wz)
            human = _world_vector(cmo, (float(fx), float(fy), float(fz)))
        rw = wrenches.get(cfg.robot_sensor)
        if rw is not None and rw.wrench is not None:
            robot = _world_vector(cmo, tuple(map(float, rw.wrench[:3])))  # type: ignore[arg-type]
        return Estimate(base, ee, q, twist, steer, human, robot, cmo)

    def _health_from(self, snap: dict[str, Any], est: Estimate, now_ns: int) -> Health:
        cfg = self.config
        driver_faults: list[str] = list(snap["faults"])
        can_errors: list[str] = []
        axes_health: list[AxisHealth] = []
        axes: AxesReading | None = snap["axes"]
        if axes is not None:
            errors = {f.source.split(" ")[0]: f.detail for f in axes.faults if f.code in ("axis_error", "watchdog")} \
                if axes.faults else {}
            for name, fb in axes.axes.items():
                axes_health.append(AxisHealth(name, fb.axis_error, errors.get(name, ""), fb.state == CLOSED_LOOP_CONTROL,
                                              fb.heartbeat_t_ns or None, fb.axis_error == WATCHDOG_TIMER_EXPIRED))
            for f in axes.faults:
                if f.code in _CAN_FAULTS:
                    can_errors.append(f"{f.source}: {f.detail}")
                elif f.code not in _COVERED_AXIS_FAULTS:
                    driver_faults.append(self._fault_text(f))
        else:
            can_errors.append("motors: no reading this tick")
        required = [cfg.base_tracker, cfg.ee_tracker]
        if self.mrac_mode != MracMode.OFF:
            required += list(cfg.link_trackers)
        poses: PoseReading | None = snap["poses"]
        seen = poses.poses if poses is not None else {}
        stamps = {n: (seen[n].t_ns if n in seen else None) for n in required}
        if poses is not None:
            driver_faults += [self._fault_text(f) for f in poses.faults
                              if f.code not in _STALE_FAULTS and (f.source in required or f.source == "")]
        pressure: PressureReading | None = snap["pressure"]
        chambers: tuple[tuple[float, ...], ...] = ()
        p_stamp = None
        if pressure is not None:
            joints = [pressure.joints.get(j) for j in self.wiring.joints]
            if all(j is not None and j.t_ns for j in joints):
                chambers = tuple([tuple([p / 1000.0 for p in j.measured]) for j in joints])  # type: ignore[union-attr]
                p_stamp = min([j.t_ns for j in joints])  # type: ignore[union-attr]
            driver_faults += [self._fault_text(f) for f in pressure.faults if f.code not in _STALE_FAULTS]
        wrenches: dict[str, WrenchReading | None] = snap["wrenches"]
        f_stamps = [w.sample_t_ns if w is not None and w.sample_t_ns else None for n, w in wrenches.items()
                    if n in cfg.handle_sensors]
        force_stamp = None if not f_stamps or None in f_stamps else min(f_stamps)  # type: ignore[type-var]
        for w in wrenches.values():
            if w is not None:
                if w.status:
                    driver_faults.append(f"force[{w.sensor}]: status word 0x{w.status:08x}")
                if w.faults:
                    driver_faults += [self._fault_text(f) for f in w.faults if f.code not in _STALE_FAULTS]
        speed = est.twist_measured.speed() if est.twist_measured is not None else None
        return Health(
            server_heartbeat_ns=self._deadman.last_heartbeat_ns,
            server_gone=self._deadman.server_gone,
            server_stalled=self._deadman.server_stalled,
            pose_stamps_ns=stamps,
            axes=tuple(axes_health),
            can_errors=tuple(can_errors),
            driver_faults=tuple(dict.fromkeys(driver_faults)),
            base_speed_mps=speed,
            human_force_n=est.human_force,
            force_stamp_ns=force_stamp,
            chamber_pressures_kpa=chambers,
            pressure_stamp_ns=p_stamp,
        )

    @staticmethod
    def _fault_text(f: DriverFault) -> str:
        return f"{f.device} {f.source}: {f.code}: {f.detail}"[:128]

    # -- 3. operator commands -----------------------------------------------------------
    def _apply(self, name: str, condition: Mapping[str, Any] | None, reason: str, now_ns: int) -> Verdict:
        sup = self.supervisor
        try:
            event = Event(name)
        except ValueError:
            return Verdict(False, f"refused: unknown command {name!r}", sup.state)
        ready = Readiness(condition_set=self.displacement is not None,
                          zeroed=self.displacement is not None and self.displacement.zeroed)
        parsed: tuple[str, Condition] | None = None
        if event is Event.SET_CONDITION:
            if condition is None:
                return Verdict(False, "refused: set_condition needs a condition", sup.state)
            try:
                parsed = condition_from_message(condition)
            except ConfigError as exc:
                return Verdict(False, f"refused: {exc}", sup.state)
        if event is Event.ZERO and self.displacement is None:
            return Verdict(False, "refused: no condition set (the reference point comes with it)", sup.state)
        verdict = sup.request(event, now_ns, self._health, ready, reason)
        self._log.info("command %s%s: %s%s", name, f" ({reason})" if reason else "",
                       "ok" if verdict.ok else "refused", f" - {verdict.reason}" if verdict.reason else "")
        if not verdict.ok:
            return verdict
        est = self._estimate
        if event is Event.SET_CONDITION and parsed is not None:
            self.condition_name, cond = parsed
            if self.displacement is None:
                self.displacement = DisplacementController(cond, self.config.cmo.ee_to_centre)
            else:
                self.displacement.set_condition(cond)  # drops p_{b->e,0}: zero again
            if self.mrac is not None:
                self.mrac.set_pressure_bias(cond.preset.p_bias_kpa)
        elif event is Event.ZERO and self.displacement is not None:
            if est.base is None or est.ee is None:
                return Verdict(False, "refused: base or end-effector pose unknown", sup.state)
            p0 = self.displacement.zero(est.base, est.ee)
            self._log.info("zero: p_{b->e,0} = (%.3f, %.3f, %.3f) m", *p0)
        elif event is Event.MRAC_SETTLE:
            if self.mrac is None:
                self.mrac = JointMrac(self.config.mrac, self._bias_kpa())
            self.mrac.settle()
            self.mrac_mode = MracMode.SETTLE
        elif event is Event.MRAC_FREEZE:
            if self.mrac is None:
                self.mrac = JointMrac(self.config.mrac, self._bias_kpa())
            self.mrac.freeze()
            self.mrac_mode = MracMode.FROZEN
        if event in (Event.ARM, Event.MRAC_SETTLE, Event.MRAC_FREEZE):
            self._pneumatics_live = True
        if event is Event.CLEAR_ESTOP and verdict.clear_axis_errors:
            try:
                status = self.devices.motors.clear_errors()
                self._pending_faults += [self._fault_text(f) for f in status.faults]
            except Exception as exc:
                self._pending_faults.append(f"motors.clear_errors raised {type(exc).__name__}: {exc}")
        return verdict

    def _bias_kpa(self) -> float:
        cond = self.displacement.condition if self.displacement is not None else Condition()
        return STIFFNESS_PRESETS[cond.stiffness].p_bias_kpa

    # -- 4. controllers --------------------------------------------------------------------
    def _control(self, est: Estimate, dt: float) -> ActuatorCommand:
        twist = Twist2D()
        disp = self.displacement
        if disp is not None and disp.zeroed and est.base is not None and est.ee is not None:
            twist = disp.step(est.base, est.ee)
        n_joints = len(self.wiring.joints)
        if self.mrac_mode == MracMode.OFF or self.mrac is None:
            bias = self._bias_kpa()
            pressures = tuple((bias,) * 4 for _ in range(n_joints))
        elif est.q is not None and dt > 0:
            out = self.mrac.step(est.q, dt)
            pressures = out.pressure_rows
        else:  # joint angles unknown this tick: hold (the supervisor stops the base anyway)
            pressures = self._last_pressures or tuple((self._bias_kpa(),) * 4 for _ in range(n_joints))
        return ActuatorCommand(twist, pressures)

    # -- 6./7. kinematics and write -------------------------------------------------------
    def _write(self, decision: Decision, est: Estimate, dt: float) -> Mapping[str, AxisSetpoint]:
        motors = self.devices.motors
        self._drives(decision, est)
        setpoints: dict[str, AxisSetpoint] = {}
        if decision.base_may_move and motors.lifecycle is Lifecycle.ENABLED and dt > 0:
            if not self._swerve_synced:
                self._sync_swerve(est)
            cmd = self.swerve.step(decision.command.twist, dt)
            for (module, wheel, steer), sp in zip(self.wiring.modules, to_odrive(cmd, self.config.swerve), strict=True):
                setpoints[wheel] = AxisSetpoint(vel=sp.wheel_vel_turns_s)
                setpoints[steer] = AxisSetpoint(vel=sp.steer_vel_ff_turns_s, pos=sp.steer_pos_turns)
        else:
            self._swerve_synced = False  # steering may drift while stopped: re-read it before moving
        try:
            result = motors.write(setpoints)  # {} = every wheel to zero, steering held
            self._pending_faults += [self._fault_text(f) for f in result.faults]
        except Exception as exc:
            self._pending_faults.append(f"motors.write raised {type(exc).__name__}: {exc}")
        pressures = decision.command.pressures_kpa
        if pressures and self._pneumatics_live:
            self._last_pressures = pressures
            try:
                if self.devices.pressure.lifecycle is Lifecycle.CONNECTED:
                    status = self.devices.pressure.enable()  # bumpless: starts from the boards' setpoints
                    if not status.ok:  # a fault (-> ESTOP); tried again on the next arm/MRAC command
                        self._pneumatics_live = False
                        self._pending_faults += ["pressure enable failed: " + self._fault_text(f) for f in status.faults]
                out = self.devices.pressure.write({j: [p * 1000.0 for p in row] for j, row in zip(self.wiring.joints, pressures)})
                self._pending_faults += [self._fault_text(f) for f in out.faults]
            except Exception as exc:
                self._pending_faults.append(f"pressure.write raised {type(exc).__name__}: {exc}")
        return setpoints

    def _drives(self, decision: Decision, est: Estimate) -> None:
        motors = self.devices.motors
        try:
            if decision.drives_enabled and motors.lifecycle is Lifecycle.CONNECTED:
                if not self._enable_tried:  # one attempt per arm; a failure is a fault (-> ESTOP)
                    self._enable_tried = True
                    status = motors.enable()
                    if not status.ok:
                        self._pending_faults += ["enable failed: " + self._fault_text(f) for f in status.faults]
            elif not decision.drives_enabled:
                self._enable_tried = False
                if motors.lifecycle is Lifecycle.ENABLED:
                    motors.disable()
        except Exception as exc:
            self._pending_faults.append(f"motors enable/disable raised {type(exc).__name__}: {exc}")

    def _sync_swerve(self, est: Estimate) -> None:
        if est.steer_angles is not None:
            try:
                self.swerve.reset(est.steer_angles)
            except ValueError as exc:
                self._pending_faults.append(f"swerve: {exc}")
                return
        self._swerve_synced = True

    # -- state message ----------------------------------------------------------------------
    def state_payload(self, decision: Decision, est: Estimate, health: Health, now_ns: int,
                      setpoints: Mapping[str, AxisSetpoint]) -> dict[str, Any]:
        def pose(name: str, p: Pose | None) -> dict[str, Any]:
            if p is not None:
                self._last_poses[name] = (p, now_ns)
            if name not in self._last_poses:
                return pose_in_frame(0.0, 0.0, 0.0, t_ns=0)  # never seen: identity, time 0
            p, t_ns = self._last_poses[name]
            x, y, z = p.xyz
            return pose_in_frame(x, y, z, quaternion=p.xyzw, t_ns=t_ns)

        def vec(v: Any) -> dict[str, float]:
            x, y, z = (0.0, 0.0, 0.0) if v is None else v
            return {"x": float(x), "y": float(y), "z": float(z)}

        def twist(t: Twist2D | None) -> dict[str, float]:
            t = t or Twist2D()
            return {"vx": t.v_x, "vy": t.v_y, "wz": t.omega}

        cmo = est.cmo if est.cmo is not None or est.ee is None else est.ee * self.config.cmo.ee_to_centre
        dp = self.displacement.delta_p_xyz if self.displacement is not None and self.displacement.zeroed else None
        q = None if est.q is None else est.q.tolist()
        joints = [] if q is None else [{"u": q[2 * j], "v": q[2 * j + 1]} for j in range(len(q) // 2)]
        wheel_cmd = [float(setpoints[w].vel) if w in setpoints else 0.0 for _, w, _ in self.wiring.modules]
        return {
            "tick": self.tick_count,
            "supervisor": decision.state.value,
            "stop_reasons": [r[:128] for r in decision.stop_reasons][:32],
            "condition": self.condition_name,
            "mrac_mode": self.mrac_mode,
            "cmo_pose": pose("cmo", cmo),
            "base_pose": pose("base", est.base),
            "ee_pose": pose("ee", est.ee),
            "base_twist_cmd": twist(decision.command.twist),
            "base_twist_measured": twist(est.twist_measured),
            "arm_displacement": vec(dp),
            "joint_angles": joints[:8],
            "chamber_pressures_kpa": [list(r) for r in health.chamber_pressures_kpa][:8],
            "pressure_cmd_kpa": [list(r) for r in decision.command.pressures_kpa][:8],
            "human_force": vec(est.human_force),
            "robot_force": vec(est.robot_force),
            "wheel_speed_cmd": wheel_cmd[:8],
            "steer_angle": list(est.steer_angles or ())[:8],
            "faults": [f[:128] for f in health.driver_faults + health.can_errors][:32],
        }


# -- clocks and the runner ------------------------------------------------------------------

class RealClock:
    """The machine's monotonic clock through a Timebase: real time, or ``speed`` times faster.

    At a speed above 1 every rate, timeout, deadman and watchdog of the gateway keeps its value
    in simulated time (protocols/timebase.py), so each is that many times tighter on the wall.
    """

    paced = True

    def __init__(self, timebase: Timebase | None = None) -> None:
        self.timebase = timebase or Timebase(1.0)
        self.speed = self.timebase.speed
        tb = self.timebase
        # Real time with no offset is the machine's clock itself: read it without the Timebase's frame.
        self.now_ns = time.monotonic_ns if tb.speed == 1.0 and not tb.offset_ns else tb.now_ns

    def __call__(self) -> int:
        return self.now_ns()

    def sleep(self, seconds: float) -> None:
        self.timebase.sleep(seconds)


class SimClock:
    """Simulated monotonic time: advances only when the runner (or a driver's wait) says so."""

    paced = False
    speed = math.inf

    def __init__(self, start_ns: int = 1_000_000_000) -> None:
        self._t = int(start_ns)

    def now_ns(self) -> int:
        return self._t

    __call__ = now_ns

    def advance_to(self, t_ns: int) -> None:
        self._t = max(self._t, int(t_ns))

    def sleep(self, seconds: float) -> None:
        self._t += max(0, int(seconds * 1e9))


class World(Protocol):
    """A simulated world the runner brings to each tick's time before the loop reads it."""

    def step(self, now_ns: int) -> None: ...


@dataclass(frozen=True)
class Pacing:
    """How a paced loop waits for its deadlines (wall-clock seconds; docs/gateway.md).

    The slack of each tick is slept in the one poller (command port, devices) until
    ``spin_margin_s`` before the deadline, then spun on the clock: the kernel's wake-up latency
    lands in the spin, not in the tick. The margin is capped at a fifth of the period, and a
    sped-up simulation (``--speed`` above 1) does not spin at all: its simulated world and peers
    need that CPU more than it needs sub-millisecond wake-ups.
    """

    spin_margin_s: float = 0.0005
    gc_slack_s: float = 0.001  # collect the youngest generation only when this much wall time is left

    def __post_init__(self) -> None:
        if not (0.0 <= self.spin_margin_s <= 0.01):
            raise ConfigError(f"--spin-margin: expected 0..10 ms, got {self.spin_margin_s * 1e3:g} ms")


class Pollable(Protocol):
    """A device's socket for the loop's poller: ``fileno()`` to watch, ``pump()`` to read it."""

    def fileno(self) -> int: ...
    def pump(self) -> None: ...


class Pacer:
    """Waits on the loop's one thread, serving the command port and the devices meanwhile.

    The loop's wait for its next deadline and every driver's blocking wait (``Driver.wait_hook``)
    come here, so heartbeats are stamped when they arrive and clock pings are answered at once
    while no other thread competes with the loop for the interpreter.
    """

    def __init__(self, clock: RealClock | SimClock, period_ns: int, *, port: CommandPort | None = None,
                 pollables: tuple[Pollable, ...] = (), pacing: Pacing = Pacing()) -> None:
        self._clock = clock
        self._port = port
        self.pacing = pacing
        self._period_wall_s = period_ns / 1e9 / clock.speed
        # Spinning buys sub-millisecond wake-ups for the real robot; a sped-up simulation needs
        # its CPU for the simulated world and its peers instead.
        self.spin_margin_s = min(pacing.spin_margin_s, self._period_wall_s / 5) if clock.speed == 1.0 else 0.0
        self._poller = zmq.Poller()
        self._port_sockets = frozenset(port.sockets) if port is not None else frozenset()
        for sock in self._port_sockets:
            self._poller.register(sock, zmq.POLLIN)
        self._pumps: dict[int, Callable[[], None]] = {}
        self.watch(pollables)

    def watch(self, pollables: Iterable[Pollable]) -> tuple[int, ...]:
        """Serve these descriptors in every wait from now on; returns them for ``unwatch``."""
        fds = []
        for p in pollables:
            fd = p.fileno()
            if fd not in self._pumps:
                self._pumps[fd] = p.pump
                self._poller.register(fd, zmq.POLLIN)
                fds.append(fd)
        return tuple(fds)

    def unwatch(self, fds: Iterable[int]) -> None:
        """Stop serving these descriptors (before their devices close them)."""
        for fd in fds:
            if self._pumps.pop(fd, None) is not None:
                self._poller.unregister(fd)

    def wall_left_s(self, t_ns: int) -> float:
        if not self._clock.paced:
            return math.inf
        return (t_ns - self._clock.now_ns()) / 1e9 / self._clock.speed

    def wait(self, seconds: float) -> None:
        """A driver's wait: `seconds` of clock time pass with the sockets served."""
        self.wait_until(self._clock.now_ns() + int(seconds * 1e9), spin=False)

    def wait_until(self, t_ns: int, *, spin: bool = True) -> None:
        clock = self._clock
        if not clock.paced:
            clock.advance_to(t_ns)  # type: ignore[union-attr]
            if self._port is not None:
                self._port.handle_ready()
            return
        margin = self.spin_margin_s if spin else 0.0
        # Serve the sockets at least once per wait, even a loop that is late and has no slack left:
        # otherwise a loop falling behind would stop reading heartbeats and commands altogether.
        self._dispatch(self._poller.poll(0))
        while True:
            left = self.wall_left_s(t_ns)
            if left <= margin:
                break
            nap = left - margin
            if nap >= 0.001:
                self._dispatch(self._poller.poll(int(nap * 1000)))
            else:  # below the poller's millisecond resolution
                time.sleep(nap)
                self._dispatch(self._poller.poll(0))
        if spin:
            now = clock.now_ns
            while now() < t_ns:
                pass

    def _dispatch(self, events: list[tuple[Any, int]]) -> None:
        port_ready = False
        for item, _ in events:
            if item in self._port_sockets:
                port_ready = True
            else:
                pump = self._pumps.get(item)
                if pump is not None:
                    try:
                        pump()
                    except Exception as exc:  # the tick's own read meets it again and reports it as a fault
                        log.debug("pump of fd %s raised %s: %s", item, type(exc).__name__, exc)
        if port_ready and self._port is not None:
            self._port.handle_ready()


@dataclass
class RunStats:
    ticks: int = 0
    overruns: int = 0  # ticks that started more than a period late (the schedule was reset)
    gc_collections: int = 0  # young-generation collections run in the slack
    gc_skipped: int = 0  # ticks whose slack was too short to collect in


class _SlackCollector:
    """Garbage collection only where it cannot pause a tick: automatic collection is off (and
    everything alive at start-up frozen out of it), and the slack after a tick collects the
    youngest generation, with an older one every so often, when enough wall time is left and it
    holds as many new objects as would have started an automatic collection."""

    def __init__(self, pacing: Pacing, stats: RunStats) -> None:
        self._pacing = pacing
        self._stats = stats
        self._n = 0
        self._skipped = 0
        self._was_enabled = gc.isenabled()
        self._young_min = gc.get_threshold()[0]  # when automatic collection would have run (700 by default)
        gc.collect()
        gc.freeze()
        gc.disable()

    def __call__(self, wall_left_s: float) -> None:
        if gc.get_count()[0] < self._young_min:
            return  # too few new objects to be worth a pass (most of a tick's are freed by reference counting)
        if wall_left_s < self._pacing.gc_slack_s and self._skipped < MAX_GC_SKIPS:
            self._stats.gc_skipped += 1
            self._skipped += 1
            return
        self._skipped = 0  # a loop that never has the slack (a sped-up sim) still collects, bounded memory first
        self._n += 1
        generation = 2 if self._n % 10_000 == 0 else 1 if self._n % 100 == 0 else 0
        gc.collect(generation)
        self._stats.gc_collections += 1

    def close(self) -> None:
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()


def run(loop: GatewayLoop, clock: RealClock | SimClock, *, world: World | None = None,
        duration_s: float | None = None, should_stop: Callable[[], bool] = lambda: False,
        pacing: Pacing = Pacing(), pollables: tuple[Pollable, ...] = (),
        pacer: Pacer | None = None) -> RunStats:
    """Tick at the loop's rate until `duration_s` (clock time) or `should_stop()`.

    Each tick starts at an absolute deadline (start + k periods). After the tick its gateway_state
    (if due) is encoded and sent, the simulated world, if any, is brought to the next deadline's time (so at the deadline the tick reads at
    once), garbage is collected if the slack allows, and the rest of the slack is the Pacer's
    wait. dt handed to the tick is always the nominal period. The discrete controllers keep one
    discretisation (MRAC's reference model is an exact discretisation, expensive to redo), and
    after a late tick the caps err on the safe side: the supervisor's acceleration cap and the
    steering rate limit then allow less change per second, never more. A tick more than a period
    late resets the schedule instead of bunching ticks to catch up.
    """
    period_ns = round(1e9 / loop.config.rate_hz)
    stats = RunStats()
    if pacer is None:
        pacer = Pacer(clock, period_ns, port=loop.port, pollables=pollables, pacing=pacing)
    # The devices' descriptors (CAN, UDP) are served by the same poller from now on (connected by now).
    watched = pacer.watch(loop.pollables()) if clock.paced else ()
    collector = _SlackCollector(pacing, stats)
    next_ns = clock.now_ns()
    end_ns = None if duration_s is None else next_ns + int(duration_s * 1e9)
    dt = period_ns / 1e9
    if world is not None:
        world.step(next_ns)
    loop.defer_publish = True
    try:
        while not should_stop():
            now = clock.now_ns()
            if end_ns is not None and now >= end_ns:
                break
            loop.tick(now, dt)
            loop.publish_state()
            stats.ticks += 1
            next_ns += period_ns
            if clock.now_ns() > next_ns + period_ns:
                stats.overruns += 1
                next_ns = clock.now_ns()
            if world is not None:
                world.step(next_ns)
            collector(pacer.wall_left_s(next_ns))
            pacer.wait_until(next_ns)
    finally:
        pacer.unwatch(watched)
        loop.defer_publish = False
        collector.close()
    return stats
