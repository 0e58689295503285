"""A simulated pressure controller on 127.0.0.1: the pneumatic dialect, signed, first-order chambers.

It plays the bridge of docs/hardware.md: one "board" per joint, 4 chambers each,
booting vented like PneuDrive (valves at −400). It accepts only frames that pass
``PneumaticCodec`` (signed with the shared key) and addressed to its system and
component, answers to the address of the last valid sender, and streams
PRESSURE_STATE per joint at ``state_rate_hz`` plus a PNEU_HEARTBEAT at 10 Hz.

Chamber model: ``dp/dt = (p_target − p) / tau_s`` with p_target the setpoint
(clamped to [0, max_pressure], flagged SETPOINT_CLAMPED) limited by the supply
pressure (SUPPLY_LOW when a setpoint is above it); venting drives toward 0 at
the same rate. The valve command shown is the PneuDrive-style proportional term
``clamp(400 · (p_target − p) / 40 kPa, ±400)``.

Command watchdog: in TRACK, no valid command for ``command_timeout_s`` applies
``timeout_action`` (HOLD keeps the setpoints, VENT lets the arm go limp) and
raises COMMAND_TIMEOUT until the next command.

``pressures()`` is the plant's view; ``inject_fault`` and ``pause`` are test hooks.
``start(threaded=False)`` and ``step_to(now)`` run it in lockstep with a simulated clock.
"""

from __future__ import annotations

import itertools
import os
import select
import socket
import threading
import time

from gateway.drivers.base import Clock, SimulatedDevice, SimulatedPeer, clock_reader
from gateway.drivers.config import PneumaticConfig, PneumaticSimConfig
from gateway.drivers.pneumatic import MavlinkPressureLink
from protocols import pneumatic as pn

_HEARTBEAT_NS = 100_000_000
_VALVE_FULL_SCALE_PA = 40_000.0  # error at which the valve saturates (PneuDrive kp = 400/40 counts)


class PressureControllerSim(SimulatedDevice):
    def __init__(
        self,
        key: bytes,
        *,
        joints: int = 3,
        system_id: int = 2,
        component_id: int = 1,
        max_pressure_pa: float = 200_000.0,
        sim: PneumaticSimConfig | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        clock: Clock = time.monotonic_ns,
    ) -> None:
        if host not in ("127.0.0.1", "localhost"):
            raise ValueError(f"the simulated pressure controller binds loopback only, not {host!r}")
        self.codec = pn.PneumaticCodec(key, system_id, component_id, link_id=2)
        self.sim = sim or PneumaticSimConfig()
        self.max_pressure_pa = max_pressure_pa
        self.commands_applied = 0
        self._n = joints
        self._host, self._port = host, port
        self._clock = clock_reader(clock)
        self._p = [[0.0] * 4 for _ in range(joints)]
        self._set = [[0.0] * 4 for _ in range(joints)]
        self._mode = [pn.PNEU_MODE_VENT] * joints
        self._flags = [0] * joints
        self._injected = [0] * joints
        self._last_seq = [0] * joints
        self._last_cmd_ns = [0] * joints
        self._peer: tuple[str, int] | None = None
        self._lock = threading.Lock()
        super().__init__()
        self._paused = threading.Event()
        self._sock: socket.socket | None = None
        self._readable = select.poll()
        self._state_ns = int(1e9 / self.sim.state_rate_hz)
        self._last_ns = self._next_state_ns = self._next_hb_ns = 0

    @property
    def address(self) -> tuple[str, int]:
        assert self._sock is not None, "start() first"
        return self._sock.getsockname()

    def start(self, *, threaded: bool = True) -> PressureControllerSim:
        """Bind the port; ``threaded=False`` leaves the stepping to ``step_to``."""
        if self._sock is not None:
            return self
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((self._host, self._port))
        self._sock.setblocking(False)
        self._readable = select.poll()  # asking is cheaper than a recvfrom that fails
        self._readable.register(self._sock, select.POLLIN)
        now = self._clock()
        self._last_ns = self._next_state_ns = self._next_hb_ns = now
        self._launch(threaded, "pressure-sim")
        return self

    def _release(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    # ------------------------------------------------------------ plant / tests

    def pressures(self) -> list[tuple[float, ...]]:
        with self._lock:
            return [tuple(p) for p in self._p]

    def mean_pressure_pa(self) -> float:
        """Mean over every chamber (the arm's bias pressure, which sets its stiffness)."""
        with self._lock:
            return sum(itertools.chain.from_iterable(self._p)) / (4 * self._n)  # the same additions, in order

    def modes(self) -> list[int]:
        with self._lock:
            return list(self._mode)

    def setpoints(self) -> list[tuple[float, ...]]:
        with self._lock:
            return [tuple(s) for s in self._set]

    def inject_fault(self, joint: int, flags: int) -> None:
        with self._lock:
            self._injected[joint] = flags

    def pause(self) -> None:
        """Stop answering (the bridge hung or the cable is out)."""
        self._paused.set()

    def resume(self) -> None:
        self._paused.clear()

    # ------------------------------------------------------------------ thread

    def due(self, now: int) -> bool:
        """Whether a state or heartbeat is due by ``now`` (a pass before then sends nothing)."""
        return now >= self._next_state_ns or now >= self._next_hb_ns

    def step_to(self, now: int) -> None:
        """One pass at time ``now``: take commands, move the chambers, send what is due."""
        sock = self._sock
        if sock is None:
            return
        if not self._receive(sock) and now == self._last_ns and now < min(self._next_state_ns, self._next_hb_ns):
            return  # the same instant again, nothing new and nothing due: this pass would change nothing
        with self._lock:
            self._step(now, max(0.0, (now - self._last_ns) / 1e9))
        self._last_ns = now
        out = b""
        if now >= self._next_state_ns:
            self._next_state_ns = (self._next_state_ns + self._state_ns if now - self._next_state_ns < self._state_ns
                                   else now + self._state_ns)
            out += self._states(now)
        if now >= self._next_hb_ns:
            self._next_hb_ns = now + _HEARTBEAT_NS
            with self._lock:
                flags = 0
                for f in self._flags:
                    flags |= f
            out += self.codec.heartbeat(now, role=pn.PNEU_ROLE_CONTROLLER, max_pressure=self.max_pressure_pa,
                                        fault_flags=flags, num_joints=self._n)
        if out and self._peer is not None and not self._paused.is_set():
            try:
                sock.sendto(out, self._peer)
            except OSError:
                pass  # the gateway went away; keep controlling

    def _run(self) -> None:
        sock = self._sock
        assert sock is not None
        while not self._stop.is_set():
            wait = max(0.0, (min(self._next_state_ns, self._next_hb_ns) - self._clock()) / 1e9)
            select.select([sock], [], [], min(wait, 0.01))
            self.step_to(self._clock())

    def _receive(self, sock: socket.socket) -> int:
        """Take every datagram waiting; how many there were."""
        count = 0
        if not self._readable.poll(0):
            return count
        while True:
            try:
                data, addr = sock.recvfrom(4096)
            except (BlockingIOError, OSError):
                return count
            count += 1
            if self._paused.is_set():
                continue
            messages = self.codec.decode(data)
            if messages:
                self._peer = addr  # only a validly signed sender becomes the peer
            now = self._clock()
            with self._lock:
                for message in messages:
                    if isinstance(message, pn.PressureCommand):
                        self._command(message, now)

    def _command(self, cmd: pn.PressureCommand, now: int) -> None:
        if (cmd.target_system, cmd.target_component) != (self.codec.system_id, self.codec.component_id):
            return
        j = cmd.joint
        if not 0 <= j < self._n:
            return
        self._last_seq[j] = cmd.command_seq
        self._last_cmd_ns[j] = now
        self._flags[j] &= ~pn.mav.PNEU_FAULT_COMMAND_TIMEOUT
        self.commands_applied += 1
        if cmd.mode == pn.PNEU_MODE_TRACK:
            clamped = [min(max(float(p), 0.0), self.max_pressure_pa) for p in cmd.pressure]
            if clamped != [float(p) for p in cmd.pressure]:
                self._flags[j] |= pn.mav.PNEU_FAULT_SETPOINT_CLAMPED
            else:
                self._flags[j] &= ~pn.mav.PNEU_FAULT_SETPOINT_CLAMPED
            self._set[j] = clamped
            self._mode[j] = pn.PNEU_MODE_TRACK
        elif cmd.mode == pn.PNEU_MODE_HOLD:
            self._mode[j] = pn.PNEU_MODE_HOLD
        elif cmd.mode == pn.PNEU_MODE_VENT:
            self._mode[j] = pn.PNEU_MODE_VENT

    def _step(self, now: int, dt: float) -> None:
        sim = self.sim
        timeout_ns = int(sim.command_timeout_s * 1e9)
        alpha = min(1.0, dt / sim.tau_s)
        supply = sim.supply_pressure_pa
        vent = pn.PNEU_MODE_VENT
        for j in range(self._n):
            if self._mode[j] == pn.PNEU_MODE_TRACK and now - self._last_cmd_ns[j] > timeout_ns:
                self._flags[j] |= pn.mav.PNEU_FAULT_COMMAND_TIMEOUT
                self._mode[j] = vent if sim.timeout_action == "vent" else pn.PNEU_MODE_HOLD
            p = self._p[j]
            supply_low = False
            if self._mode[j] == vent:
                for c in range(4):
                    p[c] += alpha * (0.0 - p[c])
            else:
                setpoints = self._set[j]
                for c in range(4):
                    sp = setpoints[c]
                    supply_low |= sp > supply
                    p[c] += alpha * (min(sp, supply) - p[c])
            if supply_low:
                self._flags[j] |= pn.mav.PNEU_FAULT_SUPPLY_LOW
            else:
                self._flags[j] &= ~pn.mav.PNEU_FAULT_SUPPLY_LOW

    def _states(self, now: int) -> bytes:
        out = b""
        with self._lock:
            for j in range(self._n):
                targets = [0.0] * 4 if self._mode[j] == pn.PNEU_MODE_VENT else self._set[j]
                valve = [-400 if self._mode[j] == pn.PNEU_MODE_VENT else
                         int(max(-400.0, min(400.0, 400.0 * (t - p) / _VALVE_FULL_SCALE_PA)))
                         for t, p in zip(targets, self._p[j])]
                out += self.codec.pressure_state(now, self._last_seq[j], self._p[j], self._set[j], valve,
                                                 fault_flags=self._flags[j] | self._injected[j], joint=j,
                                                 mode=self._mode[j])
        return out


class SimulatedPressureLink(SimulatedPeer, MavlinkPressureLink):
    """The ``mavlink_udp_sim`` back end: the real client against ``PressureControllerSim``.

    Without ``signing_key_file`` both ends share a fresh random key for the run.
    """

    def __init__(self, config: PneumaticConfig, *, clock: Clock = time.monotonic_ns, key: bytes | None = None) -> None:
        key = key if key is not None else (config.signing_key(None) or os.urandom(pn.KEY_LEN))
        super().__init__(config, clock=clock, key=key)
        self.simulator = PressureControllerSim(
            key, joints=len(config.joints), system_id=config.controller_system_id,
            component_id=config.controller_component_id, max_pressure_pa=config.max_pressure_pa,
            sim=config.sim, port=config.controller_port,
        )


