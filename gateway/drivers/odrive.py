"""ODrive v3 axes over CAN Simple, through python-can (socketcan on the robot, virtual in simulation).

The driver is single-threaded and owns no timer: ``read()`` drains whatever
frames arrived since the last call, ``write()`` sends setpoints, both return at
once. The control loop calls both every tick, armed or not, because every frame
addressed to an axis feeds that axis's watchdog: while the gateway is alive the
axes see traffic, and if it dies they trip ``AXIS_ERROR_WATCHDOG_TIMER_EXPIRED``
after ``watchdog_timeout`` and drop to IDLE by themselves — the deadman that
does not depend on this process.

Bring-up (``enable``), per axis, in this order and for these reasons:

1. refuse if an axis is silent or carries an error other than the watchdog's
   (an operator must look at it and call ``clear_errors()``);
2. a zero setpoint to every axis, so every watchdog is fed before …
3. … Clear_Errors, once per *board* (from 0.5.2 it clears both axes of a board),
   only where the sole error is an expired watchdog;
4. Set_Limits when a current limit is configured (the ODrive then enforces the
   velocity limit itself, below our own clamp);
5. a zero setpoint again in the axis's own mode — input_vel survives across
   closed-loop sessions, and a stale one would spin the wheel on arming;
6. Set_Controller_Mode, then Set_Axis_State(CLOSED_LOOP_CONTROL);
7. wait (at most ``enable_timeout_s``) for a heartbeat *sent after* the request
   that reports CLOSED_LOOP_CONTROL from every axis; otherwise IDLE everything.

Stopping is ``write({})`` (velocity 0 with the ODrive's own ramp, steering held);
``disable()`` turns the motors off (they coast); ``estop()`` sends CAN Estop,
which latches ``ESTOP_REQUESTED`` in every axis until ``clear_errors()``.
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import can

from gateway.drivers.base import (
    AxesReading,
    AxesWrite,
    AxisFeedback,
    AxisSetpoint,
    BusStats,
    Clock,
    Fault,
    Lifecycle,
    MotorAxes,
    Readable,
    Status,
)
from gateway.drivers.config import OdriveAxisConfig, OdriveConfig
from protocols import odrive_can as oc
from protocols.odrive_can import AxisError, AxisState, CmdId

_CONTROL = {"velocity": oc.ControlMode.VELOCITY_CONTROL, "position": oc.ControlMode.POSITION_CONTROL}
_INPUT = {
    "passthrough": oc.InputMode.PASSTHROUGH,
    "vel_ramp": oc.InputMode.VEL_RAMP,
    "pos_filter": oc.InputMode.POS_FILTER,
    "trap_traj": oc.InputMode.TRAP_TRAJ,
}
#: Frames drained per read() at most, so a babbling bus cannot stall a tick.
_MAX_DRAIN = 4096
_STOPPED = AxisSetpoint()
_CLOSED_LOOP = int(AxisState.CLOSED_LOOP_CONTROL)  # a module constant: enum member lookups are slow in 3.11
_NO_DETAILS: Mapping[str, int] = MappingProxyType({})
_BITS = struct.Struct("<dd")  # a setpoint's exact value (-0.0 is not 0.0 on the wire)


@dataclass
class _Axis:
    """Mutable receive-side state of one axis (the driver's cache)."""

    cfg: OdriveAxisConfig
    state: int | None = None
    axis_error: int = 0
    heartbeat_t_ns: int = 0
    pos: float = 0.0
    vel: float = 0.0
    encoder_t_ns: int = 0
    setpoint_bits: bytes = b""  # the last setpoint frame built, and the exact values it was built from
    setpoint_frame: oc.Frame | None = None
    details: dict[str, int] = field(default_factory=dict)
    requested_details: set[CmdId] = field(default_factory=set)

    def __post_init__(self) -> None:
        # Fixed by the configuration, looked up on every tick.
        self.node = self.cfg.node_id
        self.position = self.cfg.control == "position"
        self.source = f"{self.cfg.name} (node {self.cfg.node_id})"
        self.zero_frame = oc.input_vel_frame(self.node, 0.0, 0.0)  # Set_Input_Vel(0, 0): stop, feed the watchdog


def to_message(frame: oc.Frame) -> can.Message:
    return can.Message(
        arbitration_id=frame.arbitration_id,
        data=frame.data,
        is_extended_id=False,
        is_remote_frame=frame.is_remote,
        dlc=frame.dlc,
    )


def from_message(msg: can.Message) -> oc.Frame:
    if msg.is_remote_frame:
        return oc.Frame(msg.arbitration_id, b"", is_remote=True, dlc=msg.dlc)
    return oc.Frame(msg.arbitration_id, bytes(msg.data))


def node_filters(node_ids: list[int]) -> list[dict[str, int | bool]]:
    """python-can receive filters passing every command of exactly these nodes, standard IDs only.

    Nodes that fill an aligned power-of-two block share one filter (the eight axes 0..7: one
    filter, mask 0x700), so a received frame is matched in one comparison, not one per node
    (python-can filters the virtual bus in software; socketcan loads fewer kernel filters).
    """
    nodes = set(node_ids)
    filters: list[dict[str, int | bool]] = []
    for n in sorted(nodes):
        if n not in nodes:
            continue  # inside a block already taken
        size = 1
        while n % (2 * size) == 0 and 2 * size <= oc.NODE_ID_MAX + 1 and all(n + k in nodes for k in range(2 * size)):
            size *= 2
        nodes -= set(range(n, n + size))
        filters.append({"can_id": n << oc.CMD_ID_BITS, "can_mask": oc.NODE_MASK & ~((size - 1) << oc.CMD_ID_BITS),
                        "extended": False})
    return filters


class OdriveAxes(MotorAxes):
    """The real ODrive back end: one python-can bus, one CAN node per axis."""

    def __init__(self, config: OdriveConfig, *, clock: Clock = time.monotonic_ns) -> None:
        super().__init__(clock=clock)
        self._cfg = config
        self._fw = config.firmware
        self._axes = {a.name: _Axis(a) for a in config.axes}
        self._by_node = {a.node_id: self._axes[a.name] for a in config.axes}
        self._bus: can.BusABC | None = None
        self._channel = config.channel
        self._period_ns = int(1e9 / config.command_rate_hz)
        self._heartbeat_timeout_ns = config.heartbeat_timeout_s * 1e9
        self._encoder_timeout_ns = config.encoder_timeout_s * 1e9
        self._next_send_ns = 0
        self._commanded: dict[str, AxisSetpoint] = {n: AxisSetpoint() for n in self._axes}
        self._rx = self._tx = self._tx_errors = self._ignored = 0
        self._events: list[Fault] = []  # one-off faults (bus errors) to report once

    # ------------------------------------------------------------------ public surface

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(self._axes)

    @property
    def config(self) -> OdriveConfig:
        return self._cfg

    def read(self) -> AxesReading:
        self._require_connected("read")
        self._drain()
        now = self.now()
        faults = self._events
        self._events = []
        axes = {}
        enabled = self._lifecycle is Lifecycle.ENABLED
        for name, ax in self._axes.items():
            axes[name] = AxisFeedback(
                name, ax.node, ax.state, ax.axis_error, ax.pos, ax.vel,
                ax.heartbeat_t_ns, ax.encoder_t_ns, dict(ax.details) if ax.details else _NO_DETAILS,
            )
            faults.extend(self._axis_faults(ax, now, enabled))
        stats = BusStats(self._rx, self._tx, self._tx_errors, self._ignored)
        return AxesReading(now, self.lifecycle, axes, tuple(faults), stats)

    def write(self, setpoints: Mapping[str, AxisSetpoint]) -> AxesWrite:
        self._require_connected("write")
        now = self.now()
        faults: list[Fault] = []
        for name in setpoints:
            if name not in self._axes:
                faults.append(self.fault(name, "unknown_axis", f"no axis named {name!r}; ignored"))
        clamped: list[str] = []
        commanded: dict[str, AxisSetpoint] = {}
        frames: list[oc.Frame] = []
        enabled = self.lifecycle is Lifecycle.ENABLED
        for name, ax in self._axes.items():
            sp, note = self._limit(ax, setpoints.get(name), enabled, faults)
            if note:
                clamped.append(name)
            commanded[name] = sp
            frames.append(self._setpoint_frame(ax, sp, enabled))
        self._commanded = commanded
        sent = self._due(now)
        if sent:
            faults.extend(self._send_all(frames))
        return AxesWrite(now, sent, commanded, tuple(clamped), tuple(faults))

    def pollables(self) -> tuple[Readable, ...]:
        """The bus's descriptor (socketcan, the world process's bridge, the simulated channel), if it has one."""
        if self._bus is None:
            return ()
        try:
            fd = self._bus.fileno()
        except NotImplementedError:
            return ()
        return (Readable(fd, self._receive),) if isinstance(fd, int) and fd >= 0 else ()

    def estop(self) -> Status:
        self._require_connected("estop")
        faults = self._send_all([oc.encode(a.cfg.node_id, oc.Estop(), self._fw) for a in self._axes.values()])
        if self._lifecycle is Lifecycle.ENABLED:
            self._lifecycle = Lifecycle.CONNECTED  # the axes dropped out of closed loop
        return Status(not faults, tuple(faults))

    def clear_errors(self) -> Status:
        self._require_connected("clear_errors")
        self._drain()
        feed = self._send_all([self._zero_frame(a) for a in self._axes.values()])
        faults = feed + self._clear(list(self._axes.values()))
        return Status(not faults, tuple(faults))

    def request(self, name: str, cmd: CmdId) -> Status:
        """Ask one axis for a getter (the reply lands in ``read()``'s detail errors)."""
        self._require_connected("request")
        frame = oc.encode(self._axes[name].cfg.node_id, oc.Request(cmd, remote=self._cfg.request_style == "rtr"), self._fw)
        faults = self._send_all([frame])
        return Status(not faults, tuple(faults))

    # --------------------------------------------------------------------- lifecycle

    def _open_bus(self) -> can.BusABC:
        return can.Bus(
            interface=self._cfg.interface,
            channel=self._channel,
            bitrate=self._cfg.bitrate,
            receive_own_messages=False,
            can_filters=node_filters(sorted(self._by_node)),
        )

    def _link_open(self) -> bool:
        return self._bus is not None

    def _connect(self) -> Status:
        try:
            self._bus = self._open_bus()
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            return Status.failed(self.fault(self._channel, "bus_open_failed",
                                            f"{self._cfg.interface} channel {self._channel!r}: {exc}"))
        axes = list(self._axes.values())
        self._wait_heartbeats(axes, since_ns=0, timeout_s=self._cfg.connect_timeout_s)
        present = [a for a in axes if a.heartbeat_t_ns]
        fed_at = self.now()
        frames = [self._zero_frame(a) for a in present]
        # Axes are left IDLE: anything in closed loop from an earlier session is stopped.
        frames += [oc.encode(a.cfg.node_id, oc.SetAxisState(AxisState.IDLE), self._fw)
                   for a in present if a.state != AxisState.IDLE]
        faults = self._send_all(frames)
        # A watchdog that expired while no host was talking is not a hazard: look again
        # once every axis has been fed, and clear what is only that.
        self._wait_heartbeats(present, since_ns=fed_at, timeout_s=self._cfg.connect_timeout_s)
        faults += self._clear([a for a in present if a.axis_error == AxisError.WATCHDOG_TIMER_EXPIRED])
        faults += [self.fault(a.source, "heartbeat_lost", f"no heartbeat within {self._cfg.connect_timeout_s} s of connect")
                   for a in axes if not a.heartbeat_t_ns]
        return Status(not faults, tuple(faults))

    def _enable(self) -> Status:
        reading = self.read()
        refuse = [f for f in reading.faults if f.code != "watchdog"]
        if refuse:
            return Status.failed(*refuse)
        axes = list(self._axes.values())
        fed_at = self.now()
        faults = self._send_all([self._zero_frame(a) for a in axes])
        # Decide on errors from heartbeats sent after every watchdog was fed.
        if not self._wait_heartbeats(axes, since_ns=fed_at, timeout_s=self._cfg.enable_timeout_s):
            return Status.failed(*[self.fault(a.source, "enable_timeout", "no heartbeat after feeding the watchdog")
                                   for a in axes if a.heartbeat_t_ns <= fed_at])
        refuse = [f for f in self.read().faults if f.code != "watchdog"]
        if refuse:
            return Status.failed(*refuse)
        faults += self._clear([a for a in axes if a.axis_error == AxisError.WATCHDOG_TIMER_EXPIRED])
        frames: list[oc.Frame] = []
        for ax in axes:
            node = ax.cfg.node_id
            if ax.cfg.current_limit is not None:
                if self._fw < oc.Firmware(0, 5, 2):
                    frames.append(oc.encode(node, oc.SetVelLimit(ax.cfg.vel_limit), self._fw))
                else:
                    frames.append(oc.encode(node, oc.SetLimits(ax.cfg.vel_limit, ax.cfg.current_limit), self._fw))
            hold = AxisSetpoint(0.0, ax.pos if ax.cfg.control == "position" else None)
            self._commanded[ax.cfg.name] = hold
            frames.append(self._setpoint_frame(ax, hold, True))
            frames.append(oc.encode(node, oc.SetControllerMode(_CONTROL[ax.cfg.control], _INPUT[ax.cfg.input_mode]), self._fw))
            frames.append(oc.encode(node, oc.SetAxisState(AxisState.CLOSED_LOOP_CONTROL), self._fw))
        requested_at = self.now()
        faults += self._send_all(frames)
        if faults:
            self._disable()
            return Status.failed(*faults)
        deadline = requested_at + int(self._cfg.enable_timeout_s * 1e9)
        while True:
            self._drain(block_s=0.002)
            fresh = [a for a in axes if a.heartbeat_t_ns > requested_at]
            errored = [a for a in fresh if a.axis_error]
            if errored:
                self._disable()
                return Status.failed(*[self.fault(a.source, "enable_failed", f"axis error {_names(AxisError(a.axis_error))}")
                                       for a in errored])
            if len(fresh) == len(axes) and all(a.state == AxisState.CLOSED_LOOP_CONTROL for a in axes):
                self._next_send_ns = 0
                return Status.success()
            if self.now() >= deadline:
                self._disable()
                late = [a for a in axes if a not in fresh or a.state != AxisState.CLOSED_LOOP_CONTROL]
                return Status.failed(*[self.fault(a.source, "enable_timeout",
                                                  f"not in closed loop {self._cfg.enable_timeout_s} s after the request")
                                       for a in late])
            self._feed(axes)

    def _disable(self) -> Status:
        frames = [self._zero_frame(a) for a in self._axes.values()]
        frames += [oc.encode(a.cfg.node_id, oc.SetAxisState(AxisState.IDLE), self._fw) for a in self._axes.values()]
        self._commanded = {n: AxisSetpoint() for n in self._axes}
        faults = self._send_all(frames)
        return Status(not faults, tuple(faults))

    def _close(self) -> None:
        if self._bus is not None:
            try:
                self._bus.shutdown()
            finally:
                self._bus = None

    # ----------------------------------------------------------------------- helpers

    def _wait_heartbeats(self, axes: list[_Axis], since_ns: int, timeout_s: float) -> bool:
        """Drain (feeding the watchdogs) until each axis sent a heartbeat after ``since_ns``."""
        deadline = self.now() + int(timeout_s * 1e9)
        while not all(a.heartbeat_t_ns > since_ns for a in axes):
            if self.now() >= deadline:
                return False
            self._drain(block_s=0.002)
            self._feed([a for a in axes if a.heartbeat_t_ns])
        return True

    def _feed(self, axes: list[_Axis]) -> None:
        """Zero setpoints on the command schedule while a lifecycle call waits."""
        if axes and self._due(self.now()):
            self._send_all([self._zero_frame(a) for a in axes])

    def _due(self, now: int) -> bool:
        """Rate limit: at most command_rate_hz on average, tolerant of a tick's jitter."""
        if now < self._next_send_ns - self._period_ns // 4:
            return False
        if now - self._next_send_ns > self._period_ns:
            self._next_send_ns = now + self._period_ns
        else:
            self._next_send_ns += self._period_ns
        return True

    def _limit(self, ax: _Axis, sp: AxisSetpoint | None, enabled: bool, faults: list[Fault]) -> tuple[AxisSetpoint, bool]:
        """The setpoint actually sent, and whether a limit changed it."""
        cfg = ax.cfg
        if not enabled or sp is None:  # stop: velocity 0, a position axis holds its last position
            if not ax.position:
                return _STOPPED, False
            return AxisSetpoint(0.0, self._commanded.get(cfg.name, _STOPPED).pos), False
        vel, pos, changed = sp.vel, sp.pos, False
        if not math.isfinite(vel):
            faults.append(self.fault(ax.source, "non_finite_command", f"vel={vel!r} replaced by 0"))
            vel, changed = 0.0, True
        if abs(vel) > cfg.vel_limit:
            vel, changed = math.copysign(cfg.vel_limit, vel), True
        if not ax.position:
            return (sp if not changed and pos is None else AxisSetpoint(vel, None)), changed
        held = self._commanded.get(cfg.name, _STOPPED)
        if pos is None:
            pos = held.pos
        elif not math.isfinite(pos):
            faults.append(self.fault(ax.source, "non_finite_command", f"pos={pos!r}; position held"))
            pos, vel, changed = held.pos, 0.0, True
        assert cfg.pos_min is not None and cfg.pos_max is not None
        if pos is None:
            pos = ax.pos
        if not cfg.pos_min <= pos <= cfg.pos_max:
            pos, vel, changed = min(max(pos, cfg.pos_min), cfg.pos_max), 0.0, True
        return AxisSetpoint(vel, pos), changed

    def _setpoint_frame(self, ax: _Axis, sp: AxisSetpoint, enabled: bool) -> oc.Frame:
        if not enabled:
            return ax.zero_frame
        position = ax.position and sp.pos is not None
        # An axis held still gets the same setpoint tick after tick: the frame of the same exact
        # values is the same bytes, so it is built once (frames are immutable).
        bits = _BITS.pack(sp.pos if position else math.nan, sp.vel)  # type: ignore[arg-type]
        if bits == ax.setpoint_bits and ax.setpoint_frame is not None:
            return ax.setpoint_frame
        frame = oc.input_pos_frame(ax.node, sp.pos, sp.vel) if position else oc.input_vel_frame(ax.node, sp.vel, 0.0)  # type: ignore[arg-type]
        ax.setpoint_bits, ax.setpoint_frame = bits, frame
        return frame

    def _zero_frame(self, ax: _Axis) -> oc.Frame:
        return ax.zero_frame

    def _clear(self, axes: list[_Axis]) -> list[Fault]:
        """Clear_Errors to these axes: one frame per board from 0.5.2 (it clears the whole board)."""
        if self._fw < oc.Firmware(0, 5, 2):
            targets = [a.cfg.node_id for a in axes]
        else:
            by_board: dict[int, int] = {}
            for a in axes:
                by_board.setdefault(a.cfg.board, a.cfg.node_id)
            targets = list(by_board.values())
        for a in axes:
            a.axis_error = 0  # until the next heartbeat says otherwise
            a.details.clear()
            a.requested_details.clear()
        return self._send_all([oc.encode(n, oc.ClearErrors(), self._fw) for n in targets])

    def _send_all(self, frames: list[oc.Frame]) -> list[Fault]:
        assert self._bus is not None
        faults = []
        for frame in frames:
            try:
                self._transmit(frame)
                self._tx += 1
            except can.CanError as exc:
                self._tx_errors += 1
                faults.append(self.fault(self._channel, "tx_failed", f"0x{frame.arbitration_id:03X}: {exc}"))
        return faults

    def _transmit(self, frame: oc.Frame) -> None:
        """One frame onto the bus (raises python-can's CanError)."""
        self._bus.send(to_message(frame), timeout=0.005)  # type: ignore[union-attr]

    def _drain(self, block_s: float = 0.0) -> None:
        assert self._bus is not None
        timeout = block_s
        if block_s > 0 and self.wait_hook is not None:
            self.wait_hook(block_s)
            timeout = 0.0
        self._receive(timeout)

    def _receive(self, timeout: float = 0.0) -> None:
        """Every frame that has arrived (the first waited for up to ``timeout``; the loop's poller
        calls it with none as they come)."""
        if self._bus is None:
            return
        for _ in range(_MAX_DRAIN):
            try:
                msg = self._bus.recv(timeout=timeout)
            except can.CanError as exc:
                self._events.append(self.fault(self._channel, "bus_error", str(exc)))
                return
            if msg is None:
                return
            timeout = 0.0
            self._take(msg)

    def _take(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self._events.append(self.fault(self._channel, "bus_error_frame", f"error frame 0x{msg.arbitration_id:X}"))
            return
        ax = self._by_node.get(msg.arbitration_id >> oc.CMD_ID_BITS)
        if msg.is_extended_id or msg.is_remote_frame or ax is None or msg.arbitration_id > oc.STANDARD_ID_MAX \
                or len(msg.data) > oc.FRAME_LEN:
            self._ignored += 1
            return
        try:
            reply = oc.decode_reply_data(msg.arbitration_id, msg.data, self._fw)
        except ValueError:
            reply = None
        if reply is None:
            self._ignored += 1
            return
        self._rx += 1
        now = self.now()
        if type(reply) is oc.EncoderEstimates:  # the cyclic message, most of the traffic
            ax.pos, ax.vel, ax.encoder_t_ns = reply.pos_estimate, reply.vel_estimate, now
        elif isinstance(reply, oc.Heartbeat):
            ax.state = int(reply.axis_state)
            ax.axis_error = int(reply.axis_error)
            ax.heartbeat_t_ns = now
            self._ask_details(ax, reply)
        elif isinstance(reply, oc.MotorErrorReply):
            ax.details["motor"] = int(reply.motor_error)
        elif isinstance(reply, oc.EncoderErrorReply):
            ax.details["encoder"] = int(reply.encoder_error)
        elif isinstance(reply, oc.ControllerErrorReply):
            ax.details["controller"] = int(reply.controller_error)
        elif isinstance(reply, oc.SensorlessErrorReply):
            ax.details["sensorless"] = reply.sensorless_error
        elif isinstance(reply, (oc.BusVoltageCurrent, oc.VbusVoltage)):
            ax.details["bus_voltage_mv"] = round(reply.bus_voltage * 1000)

    def _ask_details(self, ax: _Axis, hb: oc.Heartbeat) -> None:
        """Fetch the sub-component error words once per error episode."""
        wanted = set()
        err = AxisError(hb.axis_error)
        if hb.motor_error_flag or AxisError.MOTOR_FAILED in err:
            wanted.add(CmdId.GET_MOTOR_ERROR)
        if hb.encoder_error_flag or AxisError.ENCODER_FAILED in err:
            wanted.add(CmdId.GET_ENCODER_ERROR)
        if (hb.controller_error_flag or AxisError.CONTROLLER_FAILED in err) and oc.supports(CmdId.GET_CONTROLLER_ERROR, self._fw):
            wanted.add(CmdId.GET_CONTROLLER_ERROR)
        if not wanted:
            ax.requested_details.clear()
            return
        remote = self._cfg.request_style == "rtr"
        new = wanted - ax.requested_details
        ax.requested_details |= new
        self._send_all([oc.encode(ax.cfg.node_id, oc.Request(c, remote=remote), self._fw) for c in sorted(new)])

    def _axis_faults(self, ax: _Axis, now: int, enabled: bool) -> list[Fault]:
        cfg = self._cfg
        if not ax.heartbeat_t_ns or now - ax.heartbeat_t_ns > self._heartbeat_timeout_ns:
            age = "never" if not ax.heartbeat_t_ns else f"{(now - ax.heartbeat_t_ns) / 1e9:.3f} s ago"
            return [self.fault(ax.source, "heartbeat_lost", f"last heartbeat {age}")]
        faults = []
        if cfg.encoder_rate_ms and (not ax.encoder_t_ns or now - ax.encoder_t_ns > self._encoder_timeout_ns):
            faults.append(self.fault(ax.source, "encoder_stale", "no encoder estimate within encoder_timeout_s"))
        if ax.axis_error:
            key = (ax.axis_error, *ax.details.items())  # a latched error reads the same tick after tick
            named = _ERROR_TEXT.get(key)
            if named is None:
                err = AxisError(ax.axis_error)
                code = "watchdog" if err == AxisError.WATCHDOG_TIMER_EXPIRED else "axis_error"
                extra = "".join(f", {k} error {_detail_names(k, v)}" for k, v in ax.details.items() if k != "bus_voltage_mv")
                if len(_ERROR_TEXT) >= 4096:
                    _ERROR_TEXT.clear()
                named = _ERROR_TEXT[key] = (code, f"axis error {_names(err)}{extra}")
            faults.append(self.fault(ax.source, *named))
        elif enabled and ax.state != _CLOSED_LOOP:
            faults.append(self.fault(ax.source, "not_closed_loop", f"state {_state_name(ax.state)} while enabled"))
        return faults


_ERROR_TEXT: dict[tuple, tuple[str, str]] = {}  # (axis error, details...) -> (fault code, detail text)


def _names(flag: oc.IntFlag) -> str:
    known = [m.name for m in type(flag) if m.value and m in flag]
    rest = int(flag) & ~sum(m.value for m in type(flag) if m in flag)
    if rest:
        known.append(f"0x{rest:X}")
    return "|".join(known) or "NONE"


def _detail_names(kind: str, value: int) -> str:
    table = {"motor": oc.MotorError, "encoder": oc.EncoderError, "controller": oc.ControllerError}.get(kind)
    return _names(table(value)) if table else f"0x{value:X}"


def _state_name(state: int | None) -> str:
    if state is None:
        return "unknown"
    try:
        return AxisState(state).name
    except ValueError:
        return str(state)
