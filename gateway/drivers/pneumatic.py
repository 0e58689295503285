"""The pressure link: MAVLink 2 (``protocols/pneumatic.xml``), signed, over UDP to the controller.

The controller is a bridge in front of the PneuDrive boards (docs/hardware.md)
or ``pneumatic_sim``. The socket is connected to the controller's address, so
the kernel drops datagrams from anyone else, and every frame that does arrive
must carry a valid signature (``protocols.pneumatic.PneumaticCodec``); the
rejections are counted in ``read().link``.

* ``connect()``: heartbeats start (``read()`` sends one every
  1/heartbeat_rate_hz), and every joint must report a PRESSURE_STATE. Nothing
  is commanded: the boards keep whatever they were doing.
* ``enable()``: the first command of every joint is the setpoint the board is
  already tracking (bumpless, so arming never vents or slams the arm); it
  returns once every board reports TRACK for that command. Flags left from an
  earlier session (COMMAND_TIMEOUT, SETPOINT_CLAMPED) do not block it.
* ``write()``: setpoints [Pa], clamped to [min_pressure_pa, max_pressure_pa],
  one datagram per call carrying a PRESSURE_COMMAND per joint (joints left out
  repeat their last setpoint), at most ``command_rate_hz``. Before ``enable()``
  nothing is sent.
* ``disable()``: every joint is told HOLD (keep the last setpoint) or VENT, as
  ``disable_action`` says. If the gateway dies instead, the bridge applies its
  own command timeout.
"""

from __future__ import annotations

import math
import select
import socket
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from gateway.drivers.base import (
    Clock,
    DriverError,
    Fault,
    JointPressure,
    Lifecycle,
    LinkStats,
    PressureLink,
    PressureReading,
    PressureWrite,
    Readable,
    Status,
)
from gateway.drivers.config import PneumaticConfig
from protocols import pneumatic as pn

_MAX_DRAIN = 10_000


@dataclass
class _Joint:
    name: str
    index: int
    state: pn.PressureState | None = None
    t_ns: int = 0
    setpoint: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    sent_seq: int = 0  # command_seq of the last command sent to this joint


def _seq_reached(seen: int, sent: int) -> bool:
    """``seen`` is ``sent`` or later, modulo 2**32."""
    return (seen - sent) % 2**32 < 2**31


class MavlinkPressureLink(PressureLink):
    """The ``mavlink_udp`` back end."""

    def __init__(self, config: PneumaticConfig, *, clock: Clock = time.monotonic_ns, key: bytes | None = None) -> None:
        super().__init__(clock=clock)
        self._cfg = config
        key = key if key is not None else config.signing_key(None)
        if key is None:
            raise DriverError("pneumatic: a signing key is required (pneumatic.signing_key_file)")
        self.codec = pn.PneumaticCodec(key, config.system_id, config.component_id, config.link_id)
        self._address = (config.controller_host, config.controller_port)
        self._joints = {name: _Joint(name, i) for i, name in enumerate(config.joints)}
        self._by_index = {j.index: j for j in self._joints.values()}
        self._sock: socket.socket | None = None
        self._seq = 0
        self._period_ns = int(1e9 / config.command_rate_hz)
        self._next_send_ns = 0
        self._hb_period_ns = int(1e9 / config.heartbeat_rate_hz)
        self._next_hb_ns = 0
        self._reported_rejects = 0
        self._events: list[Fault] = []

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(self._joints)

    @property
    def source(self) -> str:
        return f"pressure controller {self._address[0]}:{self._address[1]}"

    # ------------------------------------------------------------------ lifecycle

    def _link_open(self) -> bool:
        return self._sock is not None

    def _connect(self) -> Status:
        try:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind((self._cfg.local_host, self._cfg.local_port))
            sock.connect(self._address)
            sock.setblocking(False)
        except OSError as exc:
            return Status.failed(self.fault(self.source, "link_error", f"cannot open UDP: {exc}"))
        self._sock = sock
        deadline = self.now() + int(self._cfg.connect_timeout_s * 1e9)
        while self.now() < deadline and not all(j.t_ns for j in self._joints.values()):
            self._heartbeat_if_due()
            self._drain(wait_s=0.01)
        missing = [j for j in self._joints.values() if not j.t_ns]
        faults = self._events + [self.fault(j.name, "link_lost", f"no PRESSURE_STATE within {self._cfg.connect_timeout_s} s")
                                 for j in missing]
        self._events = []
        return Status(not faults, tuple(faults))

    def _enable(self) -> Status:
        refuse = [f for f in self.read().faults if not self._harmless_before_enable(f)]
        if refuse:
            return Status.failed(*refuse)
        for joint in self._joints.values():
            assert joint.state is not None
            joint.setpoint = self._clamp(tuple(joint.state.setpoint))[0]
        faults = self._send_commands(pn.PNEU_MODE_TRACK)
        if faults:
            return Status.failed(*faults)
        # Confirmed when every board reports TRACK for this very command (as the ODrive
        # driver waits for a closed-loop heartbeat), so no stale state reads as a fault.
        deadline = self.now() + int(self._cfg.connect_timeout_s * 1e9)
        while not all(j.state is not None and j.state.mode == pn.PNEU_MODE_TRACK
                      and _seq_reached(j.state.last_command_seq, j.sent_seq) for j in self._joints.values()):
            if self.now() >= deadline:
                self._disable()
                return Status.failed(*[self.fault(j.name, "enable_timeout", "the board did not confirm TRACK")
                                       for j in self._joints.values()
                                       if j.state is None or j.state.mode != pn.PNEU_MODE_TRACK])
            self._heartbeat_if_due()
            self._drain(wait_s=0.005)
        self._next_send_ns = self.now() + self._period_ns
        return Status.success()

    def _harmless_before_enable(self, fault: Fault) -> bool:
        """Left over from an earlier session: a timed-out or clamped command, or rejected frames."""
        if fault.code == "rejected_frames":
            return True
        if fault.code != "controller_fault":
            return False
        joint = self._joints[fault.source]
        leftover = pn.mav.PNEU_FAULT_COMMAND_TIMEOUT | pn.mav.PNEU_FAULT_SETPOINT_CLAMPED
        return joint.state is not None and not joint.state.fault_flags & ~leftover

    def _disable(self) -> Status:
        mode = pn.PNEU_MODE_VENT if self._cfg.disable_action == "vent" else pn.PNEU_MODE_HOLD
        faults = self._send_commands(mode)
        return Status(not faults, tuple(faults))

    def _close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    # ----------------------------------------------------------------- read/write

    def read(self) -> PressureReading:
        self._require_connected("read")
        self._heartbeat_if_due()
        self._drain()
        now = self.now()
        faults = self._events
        self._events = []
        joints = {}
        limit_ns = int(self._cfg.state_timeout_s * 1e9)
        enabled = self._lifecycle is Lifecycle.ENABLED
        for joint in self._joints.values():
            st = joint.state
            if st is None:
                joints[joint.name] = JointPressure(joint.name, (), (), (), pn.PNEU_MODE_VENT, 0, 0)
            else:
                joints[joint.name] = JointPressure(joint.name, tuple(st.pressure), tuple(st.setpoint),
                                                   tuple(st.valve), st.mode, st.fault_flags, joint.t_ns)
            if not joint.t_ns or now - joint.t_ns > limit_ns:
                age = "never" if not joint.t_ns else f"{(now - joint.t_ns) / 1e9:.3f} s ago"
                faults.append(self.fault(joint.name, "link_lost", f"last PRESSURE_STATE {age}"))
            elif st is not None and st.fault_flags:
                faults.append(self.fault(joint.name, "controller_fault", pn.fault_names(st.fault_flags)))
            if enabled and st is not None and st.mode != pn.PNEU_MODE_TRACK:
                faults.append(self.fault(joint.name, "not_tracking", f"board mode {st.mode} while enabled"))
        rejected = self.codec.stats.rejected
        if rejected > self._reported_rejects:
            s = self.codec.stats
            faults.append(self.fault(self.source, "rejected_frames",
                                     f"{rejected - self._reported_rejects} new (unsigned {s.unsigned_rejected}, "
                                     f"bad signature {s.bad_signature}, replay {s.replay_rejected}, crc {s.crc_errors}, "
                                     f"malformed {s.malformed})"))
            self._reported_rejects = rejected
        return PressureReading(now, self.lifecycle, joints, self.link_stats(), tuple(faults))

    def write(self, pressures: Mapping[str, Sequence[float]]) -> PressureWrite:
        self._require_connected("write")
        now = self.now()
        faults: list[Fault] = []
        clamped: list[str] = []
        enabled = self._lifecycle is Lifecycle.ENABLED
        for name, values in pressures.items():
            joint = self._joints.get(name)
            if joint is None:
                faults.append(self.fault(name, "unknown_joint", f"no joint named {name!r}; ignored"))
                continue
            values = tuple(map(float, values))
            if len(values) != self._cfg.chambers:
                faults.append(self.fault(name, "bad_command", f"{len(values)} pressures for {self._cfg.chambers} chambers; ignored"))
                continue
            if not all(map(math.isfinite, values)):
                faults.append(self.fault(name, "non_finite_command", f"{values}; last setpoint kept"))
                continue
            if enabled:
                joint.setpoint, changed = self._clamp(values)
                if changed:
                    clamped.append(name)
        commanded = {j.name: j.setpoint for j in self._joints.values()}
        sent = False
        if enabled and self._due(now):
            faults += self._send_commands(pn.PNEU_MODE_TRACK)
            sent = True
        return PressureWrite(now, sent, commanded, tuple(clamped), tuple(faults))

    def pollables(self) -> tuple[Readable, ...]:
        return (Readable(self._sock.fileno(), self._receive),) if self._sock is not None else ()

    def link_stats(self) -> LinkStats:
        s = self.codec.stats
        return LinkStats(s.received, s.sent, s.unsigned_rejected, s.bad_signature, s.replay_rejected,
                         s.crc_errors, s.malformed, s.unknown_messages, s.seq_gaps)

    # -------------------------------------------------------------------- helpers

    def _clamp(self, values: tuple[float, ...]) -> tuple[tuple[float, ...], bool]:
        lo, hi = self._cfg.min_pressure_pa, self._cfg.max_pressure_pa
        out = tuple([v if lo < v < hi else min(max(v, lo), hi) for v in values])  # inside: as it is
        return out, out != values

    def _due(self, now: int) -> bool:
        if now < self._next_send_ns - self._period_ns // 4:
            return False
        self._next_send_ns = now + self._period_ns if now - self._next_send_ns > self._period_ns else self._next_send_ns + self._period_ns
        return True

    def _send_commands(self, mode: int) -> list[Fault]:
        now = self.now()
        frames = b""
        for joint in self._joints.values():
            self._seq += 1
            joint.sent_seq = self._seq
            frames += self.codec.pressure_command(
                now, self._seq, joint.setpoint, target_system=self._cfg.controller_system_id,
                target_component=self._cfg.controller_component_id, joint=joint.index, mode=mode)
        return self._send(frames)

    def _heartbeat_if_due(self) -> None:
        now = self.now()
        if now < self._next_hb_ns:
            return
        self._next_hb_ns = now + self._hb_period_ns
        frame = self.codec.heartbeat(now, role=pn.PNEU_ROLE_GATEWAY, max_pressure=self._cfg.max_pressure_pa,
                                     num_joints=len(self._joints), chambers_per_joint=self._cfg.chambers)
        self._events += self._send(frame)

    def _send(self, payload: bytes) -> list[Fault]:
        assert self._sock is not None
        try:
            self._sock.send(payload)
        except OSError as exc:
            return [self.fault(self.source, "link_error", f"send failed: {exc}")]
        return []

    def _drain(self, wait_s: float = 0.0) -> None:
        assert self._sock is not None
        if wait_s:
            if self.wait_hook is not None:
                self.wait_hook(wait_s)
            else:
                select.select([self._sock], [], [], wait_s)
        self._receive()

    def _receive(self) -> None:
        """Every datagram that has arrived, without waiting (the loop's poller calls it as they come)."""
        if self._sock is None:
            return
        for _ in range(_MAX_DRAIN):
            try:
                data = self._sock.recv(4096)
            except BlockingIOError:
                return
            except OSError as exc:  # ICMP unreachable: nobody listens at the controller's port
                self._events.append(self.fault(self.source, "link_error", str(exc)))
                return
            for message in self.codec.decode(data):
                self._take(message)

    def _take(self, message: object) -> None:
        if isinstance(message, pn.PressureState):  # the controller's heartbeats carry nothing we act on
            joint = self._by_index.get(message.joint)
            if joint is not None:
                joint.state = message
                joint.t_ns = self.now()
