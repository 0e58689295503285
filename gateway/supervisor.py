"""Safety supervisor: the last gate between the controllers and every actuator.

Rules of this module (everything that decides whether the base may move lives here):

* Pure. Values and the time in, the command actually to send out: no sockets, no CAN,
  no clock of its own and no logging (the loop logs the transitions returned here).
* The states and the events that move them are one table, ``TRANSITIONS``. An event a
  state has no entry for is refused with the reason; docs/gateway.md shows this table
  and a test keeps the two equal.
* Any fault while ARMED or RUNNING latches ESTOP. ESTOP leaves only by the operator's
  ``clear_estop``, and only when no fault is active and the base is measured stopped;
  it goes to DISARMED, so moving again needs a fresh ``arm``.
* Only RUNNING passes a non-zero base twist, and only through the hard caps (speed,
  acceleration). Every other state, and the very tick that detects a fault, sends a zero
  twist. The stop is a zero velocity command, not a drive cut: the ODrives brake the
  base on their velocity ramp, and go idle once the base is measured stopped.
* The arm is never vented: dropping the 11 kg object onto the participant is worse than
  holding it. Every pressure sent is clamped to the chamber limits, and in ESTOP the
  pressures are held at the last values sent.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum

from gateway.kinematics.frames import Twist2D
from protocols.records import fast_init

__all__ = [
    "ActuatorCommand",
    "AxisHealth",
    "Decision",
    "Event",
    "Fault",
    "FaultCode",
    "Health",
    "OPERATOR_COMMANDS",
    "Readiness",
    "State",
    "Supervisor",
    "SupervisorLimits",
    "TRANSITIONS",
    "Transition",
    "Verdict",
    "detect_faults",
    "transition_table_markdown",
]

NS = 1_000_000_000


class State(StrEnum):
    DISARMED = "DISARMED"  # drives idle (after braking); nothing may move the base
    ARMED = "ARMED"  # drives asked into closed loop; zero twist until every axis is there
    RUNNING = "RUNNING"  # the controllers' twist passes, through the caps
    ESTOP = "ESTOP"  # latched by a fault or the operator; zero twist, pressures held


class Event(StrEnum):
    # operator commands (gateway_command.command)
    ARM = "arm"
    DISARM = "disarm"
    ESTOP = "estop"
    CLEAR_ESTOP = "clear_estop"
    ZERO = "zero"
    SET_CONDITION = "set_condition"
    MRAC_SETTLE = "mrac_settle"
    MRAC_FREEZE = "mrac_freeze"
    # raised by the supervisor itself on a tick
    DRIVES_READY = "drives_ready"  # every axis reports closed-loop control
    FAULT = "fault"  # at least one fault is active


OPERATOR_COMMANDS: frozenset[Event] = frozenset(
    {Event.ARM, Event.DISARM, Event.ESTOP, Event.CLEAR_ESTOP, Event.ZERO, Event.SET_CONDITION,
     Event.MRAC_SETTLE, Event.MRAC_FREEZE})

_S, _E = State, Event

# state -> event -> next state. Missing = refused in that state. Repeats of arm / estop
# are accepted without effect so a retried command cannot fail just because it worked.
TRANSITIONS: dict[State, dict[Event, State]] = {
    _S.DISARMED: {
        _E.ARM: _S.ARMED, _E.DISARM: _S.DISARMED, _E.ESTOP: _S.ESTOP,
        _E.ZERO: _S.DISARMED, _E.SET_CONDITION: _S.DISARMED,
        _E.MRAC_SETTLE: _S.DISARMED, _E.MRAC_FREEZE: _S.DISARMED,
        _E.FAULT: _S.DISARMED,
    },
    _S.ARMED: {
        _E.ARM: _S.ARMED, _E.DISARM: _S.DISARMED, _E.ESTOP: _S.ESTOP,
        _E.ZERO: _S.ARMED, _E.SET_CONDITION: _S.ARMED,
        _E.MRAC_SETTLE: _S.ARMED, _E.MRAC_FREEZE: _S.ARMED,
        _E.DRIVES_READY: _S.RUNNING, _E.FAULT: _S.ESTOP,
    },
    _S.RUNNING: {
        _E.ARM: _S.RUNNING, _E.DISARM: _S.DISARMED, _E.ESTOP: _S.ESTOP,
        _E.ZERO: _S.RUNNING, _E.SET_CONDITION: _S.RUNNING,
        _E.MRAC_SETTLE: _S.RUNNING, _E.MRAC_FREEZE: _S.RUNNING,
        _E.FAULT: _S.ESTOP,
    },
    _S.ESTOP: {
        _E.ESTOP: _S.ESTOP, _E.CLEAR_ESTOP: _S.DISARMED,
        _E.ZERO: _S.ESTOP, _E.SET_CONDITION: _S.ESTOP, _E.MRAC_FREEZE: _S.ESTOP,
        _E.FAULT: _S.ESTOP,
    },
}

_GUARDS_TEXT: dict[Event, str] = {
    Event.ARM: "no fault active; a condition set; p_{b->e,0} captured (zero)",
    Event.CLEAR_ESTOP: "base stopped; no fault active except ODrive axis errors (clear_estop clears them)",
    Event.ZERO: "base not moving; base and end-effector trackers fresh",
    Event.SET_CONDITION: "base not moving",
    Event.MRAC_SETTLE: "no fault active",
    Event.DRIVES_READY: "every axis in closed-loop control, none in error",
}


class FaultCode(StrEnum):
    """Stable first word of every stop reason, for counting and for tests."""

    DEADMAN = "deadman"
    SERVER_LOST = "server_lost"
    SERVER_STALLED = "server_stalled"
    STALE_POSE = "stale_pose"
    STALE_FORCE = "stale_force"
    STALE_PRESSURE = "stale_pressure"
    ODRIVE_ERROR = "odrive_error"
    ODRIVE_HEARTBEAT = "odrive_heartbeat"
    ODRIVE_STATE = "odrive_state"
    DRIVES_TIMEOUT = "drives_timeout"
    CAN_BUS = "can_bus"
    DRIVER = "driver_fault"
    LIMIT_SPEED = "limit_speed"
    LIMIT_FORCE = "limit_force"
    LIMIT_PRESSURE = "limit_pressure"
    OPERATOR_ESTOP = "operator_estop"


@fast_init
@dataclass(frozen=True, slots=True)
class Fault:
    code: FaultCode
    detail: str

    def __str__(self) -> str:
        return f"{self.code.value}: {self.detail}"


@fast_init
@dataclass(frozen=True, slots=True)
class SupervisorLimits:
    """Hard caps and watchdog deadlines. Times in seconds, the paper's units elsewhere."""

    v_max_mps: float = 0.5  # the paper's safety limit on base speed
    omega_max_rps: float = 0.5  # chosen: the paper commands no rotation
    a_max_mps2: float = 1.0  # chosen: a brisk walking start, above what the leader asks
    alpha_max_rps2: float = 2.0  # chosen
    speed_trip_mps: float = 0.65  # measured base speed above this is a fault (cap + margin for ramp overshoot)
    p_min_kpa: float = 0.0
    p_max_kpa: float = 200.0  # the paper's regulator limit (~200 kPa)
    pressure_trip_kpa: float = 230.0  # measured chamber pressure above this is a fault
    f_human_max_n: float = 80.0  # chosen: horizontal force at the handles; the simulated leader pushes <= 45 N
    deadman_timeout_s: float = 0.200  # server heartbeat silence that stops the base
    pose_timeout_s: float = 0.100  # tracker sample age that stops the base
    force_timeout_s: float = 0.100
    pressure_timeout_s: float = 0.250
    odrive_heartbeat_timeout_s: float = 0.350  # 3 missed 100 ms ODrive heartbeats (+ jitter)
    drives_ready_timeout_s: float = 2.0  # ARMED must reach RUNNING within this
    stopped_speed_mps: float = 0.02  # "not moving" for zero / set_condition / clear_estop / idling
    brake_hold_s: float = 2.0  # without a speed measurement, idle the drives this long after a stop

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"supervisor.{name}: must be a finite number >= 0, got {value!r}")
        if self.p_min_kpa >= self.p_max_kpa:
            raise ValueError("supervisor.p_min_kpa/p_max_kpa: need p_min_kpa < p_max_kpa")
        for name in ("v_max_mps", "a_max_mps2", "deadman_timeout_s", "pose_timeout_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"supervisor.{name}: must be > 0")

    @classmethod
    def from_mapping(cls, data: Mapping[str, object], where: str = "supervisor") -> SupervisorLimits:
        """From a parsed YAML section; unknown keys are named, not ignored."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{where}: expected a mapping, got {type(data).__name__}")
        unknown = sorted(set(data) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {unknown}, expected some of {sorted(cls.__dataclass_fields__)}")
        try:
            return cls(**data)  # type: ignore[arg-type]
        except ValueError as exc:
            raise ValueError(str(exc).replace("supervisor", where, 1)) from None

    def deadman_deadline_s(self, rate_hz: float) -> float:
        """Heartbeat loss to zero command on the bus: the timeout plus at most one tick."""
        return self.deadman_timeout_s + 1.0 / rate_hz


@fast_init
@dataclass(frozen=True, slots=True)
class AxisHealth:
    """One ODrive axis as the CAN driver last heard it."""

    name: str
    axis_error: int  # 0 = none (heartbeat bytes 0..3)
    error_text: str  # decoded flag names, "" when none
    closed_loop: bool  # heartbeat state == CLOSED_LOOP_CONTROL
    heartbeat_ns: int | None  # receipt time of the newest heartbeat, None = never
    watchdog_only: bool = False  # the only error is WATCHDOG_TIMER_EXPIRED (the driver clears it on enable)


@fast_init
@dataclass(frozen=True, slots=True)
class Health:
    """Everything the supervisor judges on one tick, read from the drivers into plain values.

    Times are receipt times on the gateway's clock (the same clock as ``now``).
    """

    server_heartbeat_ns: int | None = None
    server_gone: str = ""  # why the commanding server's link is gone (closed, goodbye); "" = present or never seen
    server_stalled: bool = False  # the server's heartbeats say its session loop has stopped turning
    pose_stamps_ns: Mapping[str, int | None] = field(default_factory=dict)  # required trackers
    axes: tuple[AxisHealth, ...] = ()
    can_errors: tuple[str, ...] = ()
    driver_faults: tuple[str, ...] = ()
    base_speed_mps: float | None = None  # measured linear speed of the base
    human_force_n: tuple[float, float, float] | None = None  # sum at the handles, world frame
    force_stamp_ns: int | None = None
    chamber_pressures_kpa: tuple[tuple[float, ...], ...] = ()
    pressure_stamp_ns: int | None = None


@fast_init
@dataclass(frozen=True, slots=True)
class ActuatorCommand:
    """What the loop wants sent (candidate) or what the supervisor allows (decision)."""

    twist: Twist2D = field(default_factory=Twist2D)
    pressures_kpa: tuple[tuple[float, ...], ...] = ()


@fast_init
@dataclass(frozen=True, slots=True)
class Readiness:
    """Facts the gateway knows and the supervisor's guards need."""

    condition_set: bool = False
    zeroed: bool = False


@fast_init
@dataclass(frozen=True, slots=True)
class Transition:
    at_ns: int
    source: State
    event: Event
    target: State
    reasons: tuple[str, ...]


@fast_init
@dataclass(frozen=True, slots=True)
class Verdict:
    """The answer to one operator command (becomes a gateway_ack)."""

    ok: bool
    reason: str
    state: State
    transition: Transition | None = None
    clear_axis_errors: bool = False


@fast_init
@dataclass(frozen=True, slots=True)
class Decision:
    """The output of one tick: the command actually to send and why the base may not move."""

    state: State
    command: ActuatorCommand
    drives_enabled: bool  # closed loop (True) or idle (False)
    stop_reasons: tuple[str, ...]
    faults: tuple[Fault, ...]
    limited: tuple[str, ...]  # caps that changed the candidate this tick
    transitions: tuple[Transition, ...]

    @property
    def base_may_move(self) -> bool:
        return self.state is State.RUNNING and not self.faults


def _age_s(now_ns: int, stamp_ns: int | None) -> float:
    return math.inf if stamp_ns is None else (now_ns - stamp_ns) / NS


def detect_faults(health: Health, limits: SupervisorLimits, now_ns: int, state: State) -> tuple[Fault, ...]:
    """Every reason the base must not move right now (empty = healthy)."""
    faults: list[Fault] = []
    age = _age_s(now_ns, health.server_heartbeat_ns)
    if health.server_heartbeat_ns is None and health.server_gone:
        faults.append(Fault(FaultCode.SERVER_LOST, health.server_gone))
    elif age > limits.deadman_timeout_s:
        detail = "no heartbeat from the experiment server yet" if health.server_heartbeat_ns is None else \
            f"no server heartbeat for {age:.3f} s (> {limits.deadman_timeout_s:.3f} s)"
        faults.append(Fault(FaultCode.DEADMAN, detail))
    elif health.server_stalled:
        faults.append(Fault(FaultCode.SERVER_STALLED, "the experiment server is alive but its session loop "
                                                      "has not turned for over 1 s"))
    for name, stamp in sorted(health.pose_stamps_ns.items()):
        age = _age_s(now_ns, stamp)
        if age > limits.pose_timeout_s:
            detail = f"tracker {name} never seen" if stamp is None else \
                f"tracker {name} {age:.3f} s old (> {limits.pose_timeout_s:.3f} s)"
            faults.append(Fault(FaultCode.STALE_POSE, detail))
    running = state is State.RUNNING
    for axis in health.axes:
        # An idle axis whose watchdog expired (the gateway was late, or just started) is no hazard
        # before the drives are enabled, and the driver's enable clears exactly that (or fails,
        # which is a fault): it must not block arming. While RUNNING it is a fault.
        if axis.axis_error and not (axis.watchdog_only and state in (State.DISARMED, State.ARMED)):
            text = f" ({axis.error_text})" if axis.error_text else ""
            faults.append(Fault(FaultCode.ODRIVE_ERROR, f"axis {axis.name} error 0x{axis.axis_error:x}{text}"))
        age = _age_s(now_ns, axis.heartbeat_ns)
        if age > limits.odrive_heartbeat_timeout_s:
            detail = f"axis {axis.name} never sent a heartbeat" if axis.heartbeat_ns is None else \
                f"axis {axis.name} heartbeat {age:.3f} s old (> {limits.odrive_heartbeat_timeout_s:.3f} s)"
            faults.append(Fault(FaultCode.ODRIVE_HEARTBEAT, detail))
        elif running and not axis.closed_loop and not axis.axis_error:
            faults.append(Fault(FaultCode.ODRIVE_STATE, f"axis {axis.name} left closed-loop control"))
    faults += [Fault(FaultCode.CAN_BUS, e) for e in health.can_errors]
    faults += [Fault(FaultCode.DRIVER, e) for e in health.driver_faults]
    if health.base_speed_mps is not None and health.base_speed_mps > limits.speed_trip_mps:
        faults.append(Fault(FaultCode.LIMIT_SPEED, f"base at {health.base_speed_mps:.3f} m/s (> {limits.speed_trip_mps:.3f})"))
    age = _age_s(now_ns, health.force_stamp_ns)
    if age > limits.force_timeout_s or health.human_force_n is None:
        faults.append(Fault(FaultCode.STALE_FORCE, "no F/T sample yet" if health.force_stamp_ns is None else
                            f"F/T sample {age:.3f} s old (> {limits.force_timeout_s:.3f} s)"))
    if health.human_force_n is not None:
        f_xy = math.hypot(health.human_force_n[0], health.human_force_n[1])
        if f_xy > limits.f_human_max_n:
            faults.append(Fault(FaultCode.LIMIT_FORCE, f"horizontal force at the handles {f_xy:.1f} N (> {limits.f_human_max_n:.1f} N)"))
    age = _age_s(now_ns, health.pressure_stamp_ns)
    if age > limits.pressure_timeout_s:
        faults.append(Fault(FaultCode.STALE_PRESSURE, "no pressure reading yet" if health.pressure_stamp_ns is None else
                            f"pressure reading {age:.3f} s old (> {limits.pressure_timeout_s:.3f} s)"))
    for j, chambers in enumerate(health.chamber_pressures_kpa):
        for c, p in enumerate(chambers):
            if not math.isfinite(p) or p > limits.pressure_trip_kpa:
                faults.append(Fault(FaultCode.LIMIT_PRESSURE, f"joint {j} chamber {c} at {p:.1f} kPa (> {limits.pressure_trip_kpa:.1f})"))
    return tuple(faults)


def _cap(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


class Supervisor:
    """The state machine and the caps. One instance per gateway; feed it every tick."""

    def __init__(self, limits: SupervisorLimits | None = None) -> None:
        self.limits = limits or SupervisorLimits()
        self.state = State.DISARMED
        self.latched: tuple[str, ...] = ()
        self._last_sent = ActuatorCommand()
        self._last_step_ns: int | None = None
        self._entered_ns = 0
        self._stopped_since_ns: int | None = 0
        self._faults: tuple[Fault, ...] = ()
        self._speed: float | None = None

    # -- operator commands ------------------------------------------------------
    def request(self, event: Event, now_ns: int, health: Health, ready: Readiness = Readiness(),
                reason: str = "") -> Verdict:
        """Apply an operator command if the table and its guard allow it."""
        if event not in OPERATOR_COMMANDS:
            return Verdict(False, f"refused: {event.value} is not an operator command", self.state)
        target = TRANSITIONS[self.state].get(event)
        if target is None:
            return Verdict(False, f"refused: {event.value} is not allowed in {self.state.value}", self.state)
        faults = detect_faults(health, self.limits, now_ns, self.state)
        refusal = self._guard(event, faults, health, ready)
        if refusal:
            return Verdict(False, f"refused: {refusal}", self.state)
        reasons = (str(Fault(FaultCode.OPERATOR_ESTOP, reason or "operator")),) if event is Event.ESTOP else ()
        transition = self._move(event, target, now_ns, reasons) if target is not self.state or event is Event.ESTOP else None
        return Verdict(True, "", self.state, transition, clear_axis_errors=event is Event.CLEAR_ESTOP)

    def _moving(self, health: Health) -> float | None:
        """Speed that makes the base 'moving' (measured or last commanded), or None if still."""
        commanded = self._last_sent.twist
        speed = health.base_speed_mps
        if speed is not None and speed > self.limits.stopped_speed_mps:
            return speed
        if commanded.speed() > self.limits.stopped_speed_mps or abs(commanded.omega) > 1e-3:
            return commanded.speed()
        return None

    def _guard(self, event: Event, faults: tuple[Fault, ...], health: Health, ready: Readiness) -> str:
        moving = self._moving(health)
        if event is Event.ARM and self.state is State.DISARMED:
            if faults:
                return "cannot arm: " + "; ".join(str(f) for f in faults)
            if not ready.condition_set:
                return "cannot arm: no condition set (send set_condition first)"
            if not ready.zeroed:
                return "cannot arm: p_{b->e,0} not captured (send zero first)"
        if event in (Event.ZERO, Event.SET_CONDITION) and moving is not None:
            return f"base is moving ({moving:.2f} m/s)"
        if event is Event.ZERO:
            stale = [str(f) for f in faults if f.code is FaultCode.STALE_POSE]
            if stale:
                return "cannot zero: " + "; ".join(stale)
        if event is Event.CLEAR_ESTOP:
            if moving is not None:
                return f"base is moving ({moving:.2f} m/s)"
            blocking = [str(f) for f in faults if f.code is not FaultCode.ODRIVE_ERROR]
            if blocking:
                return "fault still active: " + "; ".join(blocking)
        if event is Event.MRAC_SETTLE and faults:
            return "cannot settle: " + "; ".join(str(f) for f in faults)
        return ""

    def _move(self, event: Event, target: State, now_ns: int, reasons: tuple[str, ...]) -> Transition:
        t = Transition(now_ns, self.state, event, target, reasons)
        if target is State.ESTOP:  # one latched reason per fault code: the first time it was seen
            codes = {_code(r) for r in self.latched}
            self.latched += tuple(dict.fromkeys(r for r in reasons if _code(r) not in codes))
        if self.state is State.ESTOP and target is not State.ESTOP:
            self.latched = ()
        if target is not self.state:
            self._entered_ns = now_ns
        self.state = target
        return t

    # -- the tick -----------------------------------------------------------------
    def step(self, candidate: ActuatorCommand, health: Health, now_ns: int) -> Decision:
        """Judge one tick: detect faults, move the state, and cap or zero the candidate."""
        lim = self.limits
        transitions: list[Transition] = []
        faults = detect_faults(health, lim, now_ns, self.state)
        if self.state is State.ARMED and not faults:
            age = (now_ns - self._entered_ns) / NS
            if health.axes and all(a.closed_loop and not a.axis_error for a in health.axes):
                transitions.append(self._move(Event.DRIVES_READY, State.RUNNING, now_ns, ()))
            elif age > lim.drives_ready_timeout_s:
                waiting = [a.name for a in health.axes if not a.closed_loop] or ["(no axes)"]
                faults = (Fault(FaultCode.DRIVES_TIMEOUT, f"axes {', '.join(waiting)} not in closed loop after {age:.2f} s"),)
        if faults:
            target = TRANSITIONS[self.state][Event.FAULT]
            if target is not self.state or self.state is State.ESTOP:
                latched = {_code(r) for r in self.latched}
                new = tuple(str(f) for f in faults if f.code.value not in latched)  # a new kind of fault, not a new age
                if target is not self.state or new:
                    transitions.append(self._move(Event.FAULT, target, now_ns, tuple(str(f) for f in faults)))

        dt = 0.0 if self._last_step_ns is None else max(0.0, (now_ns - self._last_step_ns) / NS)
        self._last_step_ns = now_ns
        limited: list[str] = []
        if self.state is State.RUNNING and not faults:
            twist = self._cap_twist(candidate.twist, dt, limited)
        else:
            twist = Twist2D()
        if self.state is State.ESTOP:
            pressures = self._last_sent.pressures_kpa or self._clamp_pressures(candidate.pressures_kpa, limited)
        else:
            pressures = self._clamp_pressures(candidate.pressures_kpa, limited)
        command = ActuatorCommand(twist, pressures)
        self._last_sent = command

        drives = self._drives_enabled(twist, health, now_ns)
        self._faults = faults
        return Decision(self.state, command, drives, self._stop_reasons(faults), faults, tuple(limited), tuple(transitions))

    def _cap_twist(self, want: Twist2D, dt: float, limited: list[str]) -> Twist2D:
        lim = self.limits
        vx, vy, wz = want.v_x, want.v_y, want.omega
        if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(wz)):
            limited.append("non_finite")
            return Twist2D()
        speed = math.hypot(vx, vy)
        if speed > lim.v_max_mps:
            vx, vy = vx * lim.v_max_mps / speed, vy * lim.v_max_mps / speed
            limited.append("speed")
        if abs(wz) > lim.omega_max_rps:
            wz = _cap(wz, lim.omega_max_rps)
            limited.append("omega")
        prev = self._last_sent.twist
        dvx, dvy = vx - prev.v_x, vy - prev.v_y
        dv = math.hypot(dvx, dvy)
        if dv > lim.a_max_mps2 * dt:
            s = lim.a_max_mps2 * dt / dv
            vx, vy = prev.v_x + dvx * s, prev.v_y + dvy * s
            limited.append("accel")
        dw = wz - prev.omega
        if abs(dw) > lim.alpha_max_rps2 * dt:
            wz = prev.omega + _cap(dw, lim.alpha_max_rps2 * dt)
            limited.append("alpha")
        return Twist2D(vx, vy, wz)

    def _clamp_pressures(self, pressures: Sequence[Sequence[float]], limited: list[str]) -> tuple[tuple[float, ...], ...]:
        lo, hi = self.limits.p_min_kpa, self.limits.p_max_kpa
        isfinite = math.isfinite
        out: list[tuple[float, ...]] = []
        clipped = False
        for chambers in pressures:
            # strictly inside passes as it is (the common case); the bounds themselves, -0.0 and
            # non-finite values take the clamp, exactly as before
            row = tuple([p if lo < p < hi else min(hi, max(lo, p)) if isfinite(p) else lo for p in chambers])
            clipped = clipped or row != tuple(chambers)  # a NaN is never equal: clipped
            out.append(row)
        if clipped:
            limited.append("pressure")
        return tuple(out)

    def _drives_enabled(self, twist: Twist2D, health: Health, now_ns: int) -> bool:
        """Closed loop while armed, and after a stop until the base has braked to a halt."""
        if self.state in (State.ARMED, State.RUNNING):
            self._stopped_since_ns = None
            return True
        if self._stopped_since_ns is None:
            self._stopped_since_ns = now_ns
        speed = health.base_speed_mps
        if speed is not None:
            return speed > self.limits.stopped_speed_mps and \
                (now_ns - self._stopped_since_ns) / NS <= self.limits.brake_hold_s
        return (now_ns - self._stopped_since_ns) / NS <= self.limits.brake_hold_s

    def _stop_reasons(self, faults: tuple[Fault, ...]) -> tuple[str, ...]:
        reasons = list(self.latched) if self.state is State.ESTOP else []
        if self.state is State.DISARMED:
            reasons.append("disarmed")
        elif self.state is State.ARMED:
            reasons.append("armed: waiting for every axis to reach closed-loop control")
        reasons += [str(f) for f in faults]
        return tuple(dict.fromkeys(reasons))[:32]


def _code(reason: str) -> str:
    """A stop reason's stable first word (its FaultCode value)."""
    return reason.split(":", 1)[0]


def transition_table_markdown() -> str:
    """The transition table as Markdown (docs/gateway.md holds a copy; a test compares them)."""
    events = list(Event)
    head = "| state \\ event | " + " | ".join(f"`{e.value}`" for e in events) + " |"
    rule = "|---|" + "---|" * len(events)
    rows = [head, rule]
    for state in State:
        cells = [TRANSITIONS[state][e].value if e in TRANSITIONS[state] else "—" for e in events]
        rows.append(f"| **{state.value}** | " + " | ".join(cells) + " |")
    guards = ["", "Guards (checked after the table allows the event):", ""]
    guards += [f"- `{e.value}`: {text}" for e, text in _GUARDS_TEXT.items()]
    return "\n".join(rows + guards) + "\n"
