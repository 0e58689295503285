"""Simulated ODrive v3 nodes on python-can's virtual bus, speaking CAN Simple byte for byte.

``OdriveSimulator`` runs every configured axis on one thread and one
``VirtualBus`` (a real python-can back end: in-process, no arbitration, no
rate limiting — see its docstring). What each node does, after the 0.5.x
firmware (reference §1, ``can_simple.cpp``, ``axis.cpp``):

* sends Heartbeat every ``heartbeat_rate_ms`` and Get_Encoder_Estimates every
  ``encoder_rate_ms`` (defaults 100 ms / 10 ms), in the selected firmware's layout;
* accepts only standard-ID frames with its node ID (an extended frame is ignored,
  as the firmware checks ``is_extended == msg.isExt``); every accepted frame
  feeds its watchdog;
* answers getters sent as RTR, or as DLC 0 from 0.5.5;
* follows Set_Input_Vel with the VEL_RAMP ramp (``vel_ramp_rate``) or, in
  PASSTHROUGH, as fast as ``accel_limit`` allows; follows Set_Input_Pos in
  position mode; clamps to its velocity limit (Set_Limits);
* trips ``AXIS_ERROR_WATCHDOG_TIMER_EXPIRED`` when no frame arrived for
  ``watchdog_timeout`` — in any state, as the firmware's check runs every
  control cycle — and feeds the watchdog on entering closed loop;
* on any axis error leaves closed loop (motor disarmed): the axis coasts down at its
  ``coast_decel`` — a direct-drive hub wheel rolls out, a castor motor behind its
  20:1 gearbox stops within a few degrees of steering (its friction);
* Estop latches ``ESTOP_REQUESTED``; Clear_Errors clears the whole board (both
  axes) from 0.5.2, one axis in 0.5.1; closed loop is refused while errors stand;
* on entering closed loop in position mode sets input_pos to the current
  position (the firmware does the same to avoid a jump); input_vel is kept.

The plant reads wheel and steering motion through ``snapshot()``; tests inject
faults with ``inject_error()`` and cut a node off with ``set_powered()``.

By default a thread runs the nodes on the real clock; ``start(threaded=False)`` and
``step_to(now)`` run them in lockstep with a simulated clock instead (unpaced runs).
"""

from __future__ import annotations

import inspect
import os
import queue
import struct
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import can
from can.interfaces.virtual import VirtualBus

from gateway.drivers.base import Clock, SimulatedDevice, Status, clock_reader
from gateway.drivers.config import OdriveConfig
from gateway.drivers.odrive import OdriveAxes, from_message, node_filters
from protocols import odrive_can as oc
from protocols.odrive_can import AxisError, AxisState, ControlMode, Firmware, InputMode

_POS_VEL = struct.Struct("<dd")
_UNDECODABLE = object()  # a frame too short for its command: ignored, as the firmware does
COUNTS_PER_TURN = 8192  # a CUI AMT102-style encoder at its default CPR
CALIBRATION_S = 0.2  # how long a requested calibration state lasts before IDLE
BUS_VOLTAGE = 24.0


_MESSAGE_FIELDS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel",
                   "dlc", "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")


def _keyword_message(*values: object) -> can.Message:
    return can.Message(**dict(zip(_MESSAGE_FIELDS, values)))  # type: ignore[arg-type]


# Positional arguments cost half of keywords; used only while can.Message takes them in this order.
_message = (can.Message if tuple(inspect.signature(can.Message).parameters)[:len(_MESSAGE_FIELDS)] == _MESSAGE_FIELDS
            else _keyword_message)


class SimulatorBus(VirtualBus):
    """python-can's ``virtual`` bus, for both ends of a simulated channel (nodes and driver).

    Unchanged semantics (the same channel registry and queues, filters and ``recv``; every
    other end of the channel gets its own copy of each frame, stamped and marked received as
    ``VirtualBus.send`` does). The copy is built field by field instead of by
    ``copy.deepcopy``, which cost more than the rest of a simulated node's pass, and
    ``send_frame`` builds the copies straight from an ``odrive_can.Frame``. ``pending()``
    takes every frame queued for this end now, as ``recv(timeout=0)`` until None would on an
    end without filters (the simulator's).

    ``fileno()`` gives an end a descriptor, as socketcan has: an eventfd, made when first asked
    for, readable while frames wait in that end's queue, so the gateway's one poller serves the
    simulated channel as it would the real bus. Ends nobody polls (unpaced runs, the nodes) make
    no system call. With the threaded nodes a frame may land just as the reader empties its queue
    and find the signal still set; it then waits for the next read (the tick drains every read).
    """

    def fileno(self) -> int:
        self._check_if_open()
        rx = self.queue
        fd = getattr(rx, "signal_fd", None)
        if fd is None:
            fd = rx.signal_fd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)  # type: ignore[attr-defined]
            rx.signalled = False  # type: ignore[attr-defined]
            if rx.qsize():
                self._signal(rx)
        return fd

    @staticmethod
    def _signal(rx: queue.Queue) -> None:
        if not rx.signalled:  # type: ignore[attr-defined]
            rx.signalled = True  # type: ignore[attr-defined]
            os.eventfd_write(rx.signal_fd, 1)  # type: ignore[attr-defined]

    def _unsignal(self) -> None:
        """This end's queue is empty: its descriptor stops being readable."""
        rx = self.queue
        if rx.signalled:  # type: ignore[attr-defined]
            rx.signalled = False  # type: ignore[attr-defined]
            try:
                os.eventfd_read(rx.signal_fd)  # type: ignore[attr-defined]
            except BlockingIOError:
                pass

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        rx = self.queue
        if timeout == 0.0:  # a poll: the queue's head if there is one, without Queue.get's Empty exception
            self._check_if_open()
            with rx.mutex:
                msg = rx.queue.popleft() if rx.queue else None
                if msg is not None and rx.maxsize:
                    rx.not_full.notify()
        else:
            msg, _ = super()._recv_internal(timeout)
        if msg is None and getattr(rx, "signal_fd", None) is not None:
            self._unsignal()
        return msg, False

    def shutdown(self) -> None:
        fd = getattr(self.queue, "signal_fd", None)
        super().shutdown()
        if fd is not None:
            self.queue.signal_fd = None  # type: ignore[attr-defined]
            os.close(fd)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._deliver(msg.timestamp if self.preserve_timestamps else time.time(), msg.arbitration_id,
                      msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame, msg.dlc, msg.data, msg.is_fd,
                      msg.bitrate_switch, msg.error_state_indicator, timeout)

    def send_frame(self, frame: oc.Frame) -> None:
        """``send(to_message(frame))`` without the intermediate message."""
        self._deliver(time.time(), frame.arbitration_id, False, frame.is_remote, False, frame.dlc, frame.data,
                      False, False, False, None)

    def _deliver(self, timestamp: float, arbitration_id: int, is_extended_id: bool, is_remote_frame: bool,
                 is_error_frame: bool, dlc: int, data: bytes | bytearray, is_fd: bool, bitrate_switch: bool,
                 error_state_indicator: bool, timeout: float | None) -> None:
        self._check_if_open()
        all_sent = True
        for bus_queue in self.channel:
            if bus_queue is self.queue and not self.receive_own_messages:
                continue
            copy = _message(timestamp, arbitration_id, is_extended_id, is_remote_frame, is_error_frame, self.channel_id,
                            dlc, bytearray(data), is_fd, bus_queue is not self.queue, bitrate_switch, error_state_indicator)
            if bus_queue.maxsize:
                try:
                    bus_queue.put(copy, block=True, timeout=timeout)
                except queue.Full:
                    all_sent = False
                    continue
            else:  # unbounded (the virtual bus's default): what put() does, its notify only when someone waits
                with bus_queue.mutex:
                    bus_queue.queue.append(copy)
                    bus_queue.unfinished_tasks += 1
                    if bus_queue.not_empty._waiters:  # type: ignore[attr-defined]
                        bus_queue.not_empty.notify()
            if getattr(bus_queue, "signal_fd", None) is not None:
                self._signal(bus_queue)
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")

    def pending(self) -> list[can.Message]:
        self._check_if_open()
        rx = self.queue
        if rx.maxsize:  # a bounded queue: take them one by one, so blocked senders are woken
            n = rx.qsize()  # only this end takes from its queue: all n are there
            frames = [rx.get_nowait() for _ in range(n)]
        else:
            with rx.mutex:  # unbounded (this bus's default): nobody waits to put, empty it at once
                frames = list(rx.queue)
                rx.queue.clear()
        if getattr(rx, "signal_fd", None) is not None:
            self._unsignal()
        return frames


@dataclass(frozen=True)
class SimAxisState:
    """What one simulated axis is doing (for the plant, tests and logs)."""

    node_id: int
    board: int
    powered: bool
    state: AxisState
    axis_error: AxisError
    motor_error: oc.MotorError
    control_mode: ControlMode
    input_mode: InputMode
    input_vel: float
    input_pos: float
    pos: float
    vel: float
    vel_limit: float
    frames_received: int


@dataclass
class _Node:
    node_id: int
    board: int
    powered: bool = True
    state: AxisState = AxisState.IDLE
    axis_error: AxisError = AxisError.NONE
    motor_error: oc.MotorError = oc.MotorError.NONE
    encoder_error: oc.EncoderError = oc.EncoderError.NONE
    controller_error: oc.ControllerError = oc.ControllerError.NONE
    control_mode: ControlMode = ControlMode.POSITION_CONTROL  # the firmware's defaults
    input_mode: InputMode = InputMode.PASSTHROUGH
    input_vel: float = 0.0
    input_torque: float = 0.0
    input_pos: float = 0.0
    vel_limit: float = 2.0  # controller.config.vel_limit default [turn/s]
    coast_decel: float = 4.0  # turn/s² while disarmed (friction)
    current_limit: float = 10.0
    pos: float = 0.0
    vel: float = 0.0
    last_feed_ns: int = 0
    state_until_ns: int = 0
    frames_received: int = 0
    next_heartbeat_ns: int = 0
    next_encoder_ns: int = 0

    def snapshot(self) -> SimAxisState:
        return SimAxisState(
            self.node_id, self.board, self.powered, self.state, self.axis_error, self.motor_error,
            self.control_mode, self.input_mode, self.input_vel, self.input_pos, self.pos, self.vel,
            self.vel_limit, self.frames_received,
        )


class OdriveSimulator(SimulatedDevice):
    """A bus of simulated ODrive axes. ``start()`` / ``stop()`` (safe twice) or ``with``.

    ``nodes`` are ``(node_id, board)`` or ``(node_id, board, vel_limit)``; without a
    limit an axis has the firmware default of 2 turn/s until Set_Limits arrives.
    ``coast_decel`` maps a node to how fast it slows while disarmed (turn/s²); a node
    not in it coasts at ``vel_ramp_rate``.
    """

    def __init__(
        self,
        channel: str,
        nodes: Iterable[tuple[int, int] | tuple[int, int, float]],
        *,
        firmware: Firmware = oc.FIRMWARE_NEWEST,
        heartbeat_rate_ms: int = 100,
        encoder_rate_ms: int = 10,
        watchdog_timeout_s: float | None = 0.1,
        vel_ramp_rate: float = 4.0,
        accel_limit: float = 50.0,
        pos_gain: float = 20.0,
        coast_decel: Mapping[int, float] | None = None,
        clock: Clock = time.monotonic_ns,
    ) -> None:
        self.channel = channel
        self.firmware = firmware
        self._clock = clock_reader(clock)
        self._hb_ns = heartbeat_rate_ms * 1_000_000
        self._enc_ns = encoder_rate_ms * 1_000_000
        self._watchdog_ns = None if watchdog_timeout_s is None else int(watchdog_timeout_s * 1e9)
        self._vel_ramp_rate = vel_ramp_rate
        self._accel_limit = accel_limit
        self._pos_gain = pos_gain
        self._nodes: dict[int, _Node] = {}
        for spec in nodes:
            node = _Node(spec[0], spec[1])
            if len(spec) > 2:
                node.vel_limit = spec[2]  # as set over USB (controller.config.vel_limit)
            node.coast_decel = (coast_decel or {}).get(node.node_id, vel_ramp_rate)
            self._nodes[node.node_id] = node
        self._lock = threading.Lock()
        super().__init__()
        self._bus: SimulatorBus | None = None
        self._last_step_ns = 0
        self._next_due_ns = 0  # the earliest cyclic frame of any node
        self._touched = False  # a test hook changed a node since the last pass
        self._last_decoded: dict[int, tuple[tuple[bytes, bool, int, Firmware], object]] = {}  # arbitration ID -> (frame, command)
        self._last_encoder: dict[int, tuple[tuple[bytes, Firmware], oc.Frame]] = {}  # node -> ((pos, vel), frame)

    @classmethod
    def from_config(cls, config: OdriveConfig, channel: str | None = None, **kwargs) -> OdriveSimulator:
        return cls(
            channel or config.channel,
            [(a.node_id, a.board, a.vel_limit) for a in config.axes],
            firmware=config.firmware,
            heartbeat_rate_ms=config.heartbeat_rate_ms,
            encoder_rate_ms=config.encoder_rate_ms,
            watchdog_timeout_s=config.watchdog_timeout_s,
            vel_ramp_rate=config.sim.vel_ramp_rate,
            accel_limit=config.sim.accel_limit,
            pos_gain=config.sim.pos_gain,
            coast_decel={a.node_id: config.sim.steer_coast_decel if a.role == "steer" else config.sim.wheel_coast_decel
                         for a in config.axes},
            **kwargs,
        )

    # ------------------------------------------------------------------ control

    def start(self, *, threaded: bool = True) -> OdriveSimulator:
        """Open the bus and boot the nodes; ``threaded=False`` leaves the stepping to ``step_to``."""
        if self._bus is not None:
            return self
        self._bus = self._open_bus()
        now = self._clock()
        self._last_step_ns = now
        with self._lock:
            for i, node in enumerate(self._nodes.values()):
                node.last_feed_ns = now  # apply_config() feeds the watchdog at boot
                node.next_heartbeat_ns = now + (i * self._hb_ns) // max(1, len(self._nodes))
                node.next_encoder_ns = now + (i * self._enc_ns) // max(1, len(self._nodes))
            self._update_next_due()
        self._launch(threaded, f"odrive-sim-{self.channel}")
        return self

    def _open_bus(self) -> SimulatorBus:
        """The nodes' end of the channel (a subclass may put them on another bus with ``pending``
        and ``send_frame``, e.g. the CAN bridge of gateway/drivers/can_bridge.py)."""
        return SimulatorBus(channel=self.channel, receive_own_messages=False)

    def _release(self) -> None:
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    # --------------------------------------------------------- plant / test hooks

    def snapshot(self) -> dict[int, SimAxisState]:
        with self._lock:
            return {n: node.snapshot() for n, node in self._nodes.items()}

    def motion(self) -> dict[int, tuple[float, float]]:
        """Every axis's (pos, vel) in turns and turns/s: what the plant reads each step, without a snapshot's copy."""
        with self._lock:
            return {n: (node.pos, node.vel) for n, node in self._nodes.items()}

    def axis(self, node_id: int) -> SimAxisState:
        with self._lock:
            return self._nodes[node_id].snapshot()

    def inject_error(self, node_id: int, axis_error: AxisError, motor_error: oc.MotorError = oc.MotorError.NONE) -> None:
        """Raise an error in one axis, as a motor or encoder fault would."""
        with self._lock:
            node = self._nodes[node_id]
            node.axis_error |= axis_error
            node.motor_error |= motor_error
            self._touched = True

    def set_powered(self, node_id: int, powered: bool) -> None:
        """Cut a node off the bus (False: silent and deaf) or bring it back."""
        with self._lock:
            node = self._nodes[node_id]
            node.powered = powered
            if powered:
                node.last_feed_ns = self._clock()
            self._touched = True

    # ------------------------------------------------------------------ thread

    def due(self, now: int) -> bool:
        """Whether a cyclic frame is due by ``now`` or a test hook changed a node (else a pass would
        only take the host's frames and move the motors, with nothing to send)."""
        return now >= self._next_due_ns or self._touched

    def step_to(self, now: int) -> None:
        """One pass at time ``now``: take the host's frames, move the motors, send what is due.

        A second pass at the same instant with nothing received, nothing due and no test hook
        in between would change nothing (no time to move), so it is skipped.
        """
        bus = self._bus
        if bus is None:
            return
        received = bus.pending()
        if received:
            with self._lock:
                replies = [frame for msg in received for frame in self._handle(msg, now)]
            for frame in replies:  # each in the order its request came, as if answered one by one
                bus.send_frame(frame)
        elif now == self._last_step_ns and now < self._next_due_ns and not self._touched:
            return
        with self._lock:
            self._touched = False
            self._step(now)
            out = self._cyclic(now) if now >= self._next_due_ns else []
        for frame in out:
            bus.send_frame(frame)

    def _receive(self, bus: SimulatorBus, msg: can.Message, now: int) -> None:
        with self._lock:
            replies = self._handle(msg, now)
        for frame in replies:
            bus.send_frame(frame)

    def _run(self) -> None:
        bus = self._bus
        assert bus is not None
        while not self._stop.is_set():
            self.step_to(self._clock())
            with self._lock:
                wake = self._next_due_ns
            msg = bus.recv(timeout=min(max(0.0, (wake - self._clock()) / 1e9), 0.002))
            if msg is not None:  # answer at once; the next pass takes the rest
                self._receive(bus, msg, self._clock())

    def _cyclic(self, now: int) -> list[oc.Frame]:
        frames = []
        for node in self._nodes.values():
            if now >= node.next_heartbeat_ns:
                node.next_heartbeat_ns = _next(node.next_heartbeat_ns, self._hb_ns, now)
                if node.powered:
                    frames.append(self._heartbeat(node))
            if self._enc_ns and now >= node.next_encoder_ns:
                node.next_encoder_ns = _next(node.next_encoder_ns, self._enc_ns, now)
                if node.powered:
                    frames.append(self._encoder_frame(node))
        self._update_next_due()
        return frames

    def _encoder_frame(self, node: _Node) -> oc.Frame:
        """Get_Encoder_Estimates of a node; the last frame is reused while the axis has not moved."""
        key = (_POS_VEL.pack(node.pos, node.vel), self.firmware)  # the bits: -0.0 is sent as -0.0
        last = self._last_encoder.get(node.node_id)
        if last is None or last[0] != key:
            last = self._last_encoder[node.node_id] = (key, oc.encode_reply(node.node_id, oc.EncoderEstimates(node.pos, node.vel), self.firmware))
        return last[1]

    def _update_next_due(self) -> None:
        """The earliest cyclic frame of any node: before it, a pass has nothing to send."""
        due = None
        encoders = bool(self._enc_ns)
        for n in self._nodes.values():  # a loop, not two generators: this runs on most passes
            t = min(n.next_heartbeat_ns, n.next_encoder_ns) if encoders else n.next_heartbeat_ns
            if due is None or t < due:
                due = t
        self._next_due_ns = due if due is not None else 2**63 - 1  # no nodes: nothing is ever due

    def _heartbeat(self, node: _Node) -> oc.Frame:
        hb = oc.Heartbeat(
            node.axis_error,
            node.state,
            motor_error_flag=bool(node.motor_error),
            encoder_error_flag=bool(node.encoder_error),
            controller_error_flag=bool(node.controller_error),
            trajectory_done=True,
        )
        return oc.encode_reply(node.node_id, hb, self.firmware)

    def _step(self, now: int) -> None:
        dt = max(0.0, (now - self._last_step_ns) / 1e9)
        self._last_step_ns = now
        ramp_step, accel_step = self._vel_ramp_rate * dt, self._accel_limit * dt
        watchdog_ns = self._watchdog_ns
        idle, closed_loop = AxisState.IDLE, AxisState.CLOSED_LOOP_CONTROL
        for node in self._nodes.values():
            if not node.powered:
                node.vel = _toward(node.vel, 0.0, node.coast_decel * dt)
                node.pos += node.vel * dt
                continue
            if watchdog_ns is not None and now - node.last_feed_ns > watchdog_ns:
                node.axis_error |= AxisError.WATCHDOG_TIMER_EXPIRED
            state = node.state
            if state is not idle and node.axis_error:
                state = node.state = idle
            if state is not idle and state is not closed_loop and now >= node.state_until_ns:
                state = node.state = idle
            if state is closed_loop:
                target = self._target_velocity(node)
                if node.control_mode is ControlMode.VELOCITY_CONTROL and node.input_mode is InputMode.VEL_RAMP:
                    step = ramp_step
                else:
                    step = accel_step
                node.vel = _toward(node.vel, target, step)
            else:  # disarmed: the axis coasts down
                node.vel = _toward(node.vel, 0.0, node.coast_decel * dt)
            node.pos += node.vel * dt

    def _target_velocity(self, node: _Node) -> float:
        if node.control_mode is ControlMode.POSITION_CONTROL:
            target = self._pos_gain * (node.input_pos - node.pos) + node.input_vel
        elif node.control_mode is ControlMode.VELOCITY_CONTROL:
            target = node.input_vel
        else:  # torque/voltage control is not modelled: hold still
            target = 0.0
        return max(-node.vel_limit, min(node.vel_limit, target))

    def _handle(self, msg: can.Message, now: int) -> list[oc.Frame]:
        if msg.is_extended_id or msg.is_error_frame or msg.arbitration_id > oc.STANDARD_ID_MAX:
            return []
        node = self._nodes.get(msg.arbitration_id >> oc.CMD_ID_BITS)
        if node is None or not node.powered:
            return []
        node.last_feed_ns = now  # do_command(): every frame for the axis feeds the watchdog
        node.frames_received += 1
        # A setpoint is often the same as the last one for its ID (an axis held still): decoding
        # is a pure function of the frame, so the last result per ID is kept and reused.
        key = (bytes(msg.data), msg.is_remote_frame, msg.dlc, self.firmware)
        last = self._last_decoded.get(msg.arbitration_id)
        if last is not None and last[0] == key:
            command = last[1]
        else:
            try:
                command = oc.decode_command(from_message(msg), self.firmware)
            except ValueError:
                command = _UNDECODABLE
            self._last_decoded[msg.arbitration_id] = (key, command)
        if command is _UNDECODABLE:
            return []
        return self._apply(node, command, now)  # type: ignore[arg-type]

    def _apply(self, node: _Node, command: oc.Command | None, now: int) -> list[oc.Frame]:
        kind = type(command)  # the setpoints first: nearly every frame on the bus is one
        if kind is oc.SetInputVel:
            node.input_vel, node.input_torque = command.input_vel, command.input_torque_ff  # type: ignore[union-attr]
            return []
        if kind is oc.SetInputPos:
            node.input_pos, node.input_vel, node.input_torque = command.input_pos, command.vel_ff, command.torque_ff  # type: ignore[union-attr]
            return []
        fw = self.firmware
        if command is None:
            return []
        if isinstance(command, oc.Request):
            return [oc.encode_reply(node.node_id, self._answer(node, command.cmd), fw)]
        if isinstance(command, oc.Estop):
            node.axis_error |= AxisError.ESTOP_REQUESTED
        elif isinstance(command, oc.ClearErrors):
            board = [n for n in self._nodes.values() if n.board == node.board] if fw >= Firmware(0, 5, 2) else [node]
            for n in board:
                n.axis_error = AxisError.NONE
                n.motor_error = oc.MotorError.NONE
                n.encoder_error = oc.EncoderError.NONE
                n.controller_error = oc.ControllerError.NONE
        elif isinstance(command, oc.SetAxisState):
            self._request_state(node, command.requested_state, now)
        elif isinstance(command, oc.SetControllerMode):
            node.control_mode, node.input_mode = command.control_mode, command.input_mode
        elif isinstance(command, oc.SetInputVel):
            node.input_vel, node.input_torque = command.input_vel, command.input_torque_ff
        elif isinstance(command, oc.SetInputPos):
            node.input_pos, node.input_vel, node.input_torque = command.input_pos, command.vel_ff, command.torque_ff
        elif isinstance(command, oc.SetInputTorque):
            node.input_torque = command.input_torque
        elif isinstance(command, oc.SetLimits):
            node.vel_limit, node.current_limit = command.velocity_limit, command.current_limit
        elif isinstance(command, oc.SetVelLimit):
            node.vel_limit = command.velocity_limit
        elif isinstance(command, oc.SetLinearCount):
            node.pos = command.position / COUNTS_PER_TURN
        elif isinstance(command, oc.SetPosGain):
            self._pos_gain = command.pos_gain
        elif isinstance(command, oc.Reboot):
            for n in [n for n in self._nodes.values() if n.board == node.board]:
                fresh = _Node(n.node_id, n.board, last_feed_ns=now,
                              next_heartbeat_ns=n.next_heartbeat_ns, next_encoder_ns=n.next_encoder_ns)
                self._nodes[n.node_id] = fresh
        elif isinstance(command, oc.SetAxisNodeId):
            if command.node_id not in self._nodes:
                del self._nodes[node.node_id]
                node.node_id = command.node_id
                self._nodes[node.node_id] = node
        elif isinstance(command, oc.GetAdcVoltage):
            return [oc.encode_reply(node.node_id, oc.AdcVoltage(0.0), fw)]
        # Start_Anticogging, trajectory limits/inertia and gains do not change this model.
        return []

    def _request_state(self, node: _Node, state: AxisState, now: int) -> None:
        if state is AxisState.IDLE:
            node.state = AxisState.IDLE
        elif state is AxisState.CLOSED_LOOP_CONTROL:
            if node.axis_error:
                return  # the motor will not arm while an error stands
            node.last_feed_ns = now  # run_state_machine_loop feeds the watchdog on entry
            if node.control_mode is ControlMode.POSITION_CONTROL:
                node.input_pos = node.pos
            node.state = AxisState.CLOSED_LOOP_CONTROL
        elif not node.axis_error:
            node.state = state
            node.state_until_ns = now + int(CALIBRATION_S * 1e9)

    def _answer(self, node: _Node, cmd: oc.CmdId) -> oc.Reply:
        C = oc.CmdId
        if cmd is C.GET_ENCODER_ESTIMATES:
            return oc.EncoderEstimates(node.pos, node.vel)
        if cmd is C.GET_ENCODER_COUNT:
            shadow = round(node.pos * COUNTS_PER_TURN)
            return oc.EncoderCount(shadow, shadow % COUNTS_PER_TURN)
        if cmd is C.GET_MOTOR_ERROR:
            return oc.MotorErrorReply(node.motor_error)
        if cmd is C.GET_ENCODER_ERROR:
            return oc.EncoderErrorReply(node.encoder_error)
        if cmd is C.GET_SENSORLESS_ERROR:
            return oc.SensorlessErrorReply(0)
        if cmd is C.GET_CONTROLLER_ERROR:
            return oc.ControllerErrorReply(node.controller_error)
        if cmd is C.GET_IQ:
            return oc.Iq(0.0, 0.0)
        if cmd is C.GET_SENSORLESS_ESTIMATES:
            return oc.SensorlessEstimates(0.0, 0.0)
        if self.firmware >= Firmware(0, 5, 6):
            return oc.BusVoltageCurrent(BUS_VOLTAGE, 0.0)
        return oc.VbusVoltage(BUS_VOLTAGE)


def _toward(value: float, target: float, step: float) -> float:
    if value < target:
        return min(target, value + step)
    return max(target, value - step)


def _next(due: int, period: int, now: int) -> int:
    due += period
    return due if due > now else now + period


class SimulatedOdriveAxes(OdriveAxes):
    """The ``odrive_sim`` back end: the real driver, unchanged, against simulated nodes.

    Each instance runs its own simulator on a private virtual channel
    (``<channel>/<id>``) so several gateways in one process never share a bus.
    ``simulator`` is the plant's handle on wheel and steering motion.
    """

    _instances = 0

    def __init__(self, config: OdriveConfig, *, clock: Clock = time.monotonic_ns) -> None:
        super().__init__(config, clock=clock)
        SimulatedOdriveAxes._instances += 1
        self._channel = f"{config.channel}/{id(self):x}-{SimulatedOdriveAxes._instances}"
        self.simulator = OdriveSimulator.from_config(config, channel=self._channel)

    @property
    def channel(self) -> str:
        return self._channel

    def _open_bus(self) -> can.BusABC:
        return SimulatorBus(channel=self._channel, receive_own_messages=False, can_filters=node_filters(sorted(self._by_node)))

    def _connect(self) -> Status:
        self.simulator.start()
        status = super()._connect()
        if not self._link_open():
            self.simulator.stop()
        return status

    def _close(self) -> None:
        try:
            super()._close()
        finally:
            self.simulator.stop()


__all__ = ["OdriveSimulator", "SimAxisState", "SimulatedOdriveAxes", "SimulatorBus"]
