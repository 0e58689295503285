"""The simulated world in its own process, behind the gateway's real drivers (paced ``--sim``).

Why a process: in the gateway's process the world's step (plant, participant, eight ODrive
nodes, the pressure controller, three F/T boxes, the trackers; ~0.45 ms a tick here) runs in
the loop's slack, on the loop's interpreter, and evicts the tick's caches; sped up (``--speed``)
the two together no longer fit a period. In its own process the world runs beside the gateway
on the other core, on the same clock (protocols/timebase.py: both read ``speed × monotonic``),
as the real devices run beside the robot PC, and the gateway's own timing is what is measured.

What crosses between the two processes, each on the wire protocol the real device speaks:

* CAN: the eight ODrive nodes and the gateway's unchanged ``OdriveAxes`` driver on the two ends
  of a ``SocketBridgeBus`` (gateway/drivers/can_bridge.py: SocketCAN frames over a Unix
  ``SOCK_SEQPACKET`` pair, stamped with the sender's clock); the frames are the driver's own;
* signed MAVLink over UDP on 127.0.0.1 to the pressure controller, RDT over UDP on 127.0.0.1
  from the three F/T boxes (the world binds free ports and says which);
* the tracker poses the simulated VIVE system sees, as packets on the control pair, taken by the
  gateway's ``SimulatedPoseSource`` (a real pose back end is a library in the gateway's process,
  so there is no wire protocol to keep here).

The world steps every loop period of the shared clock, to the clock's time (one step covering
the gap when it ran late), and the simulated ODrive nodes judge their watchdogs on the time each
frame was sent, not on when their process got round to it: a late world never hides a silent
gateway, nor blames a punctual one. The participant follows the experiment server's
``task_goal`` (``--goal-from``), as in the gateway's process. The world ends when the gateway
says so or its end of the control pair closes (the gateway died): the nodes go with it.

Unpaced runs keep the world in the gateway's process (gateway.sim.backend, lockstep): across
processes each tick would wait for the world's step and the world for the tick, a strictly
serial exchange that adds two round trips instead of running anything in parallel.
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import os
import select
import signal
import socket
import struct
import subprocess
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from gateway.drivers.base import Clock, Status
from gateway.drivers.can_bridge import SocketBridgeBus
from gateway.drivers.config import HardwareConfig, NetFtConfig, OdriveConfig, PneumaticConfig, load_hardware_config
from gateway.drivers.netft import NetFtSensor
from gateway.drivers.netft_sim import NetFtSimulator
from gateway.drivers.odrive import OdriveAxes, node_filters
from gateway.drivers.odrive_sim import OdriveSimulator
from gateway.drivers.pneumatic import MavlinkPressureLink
from gateway.drivers.poses import SimulatedPoseSource
from gateway.kinematics.frames import Pose
from gateway.loop import Devices, LoopConfig, Wiring
from gateway.sim.backend import HOST_COMMANDS, CanFrame, GoalSubscriber, SimWorld, TrackerFeed, new_world, pressure_simulator
from protocols import netft as rdt
from protocols import odrive_can as oc
from protocols import pneumatic as pn
from protocols.odrive_can import AxisError
from protocols.timebase import Timebase

__all__ = ["BridgeCapture", "WorldProcess", "build_sim_process", "main"]

log = logging.getLogger("comanip.gateway.world")

# Control pair messages: one packet each, the first byte says what it is.
_CONFIG, _QUIT, _GOAL, _READY, _FAILED, _POSES = b"C", b"Q", b"G", b"R", b"E", b"P"
_POSE = struct.Struct("<B7d")  # tracker index in the configuration, x y z qx qy qz qw
_GOAL_POSE = struct.Struct("<7d")  # the goal shown to the participant; an empty payload takes it away
_CTL_MAX = 65536
START_TIMEOUT_S = 30.0  # wall seconds for the world's process to import, bind and report


# -- the world's side -----------------------------------------------------------------------------

class BridgedOdriveSimulator(OdriveSimulator):
    """The simulated nodes on their end of the CAN bridge; each frame handled at its send time."""

    def __init__(self, *args: Any, sock: socket.socket, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._sock = sock

    def _open_bus(self) -> SocketBridgeBus:  # type: ignore[override]
        return SocketBridgeBus(self._sock, channel=self.channel, clock=self._clock)

    def _handle(self, msg: can.Message, now: int) -> list[oc.Frame]:
        # The frame was on the wire at its stamp: its watchdog feed and any state change date from
        # then, and a gap between two frames longer than the watchdog trips it even if both arrive
        # in one pass of a late world.
        sent = min(now, round(msg.timestamp * 1e9))
        node = self._nodes.get(msg.arbitration_id >> oc.CMD_ID_BITS)
        watchdog = self._watchdog_ns
        if (node is not None and node.powered and watchdog is not None and not msg.is_extended_id
                and not msg.is_error_frame and sent - node.last_feed_ns > watchdog):
            node.axis_error |= AxisError.WATCHDOG_TIMER_EXPIRED
        return super()._handle(msg, sent)


@dataclass
class _World:
    """The simulated world as its process runs it: the SimWorld, its devices and its tracker feed."""

    world: SimWorld
    feed: TrackerFeed
    devices: list[Any] = field(default_factory=list)

    def addresses(self) -> dict[str, Any]:
        assert self.world.pressure is not None
        return {"pressure": list(self.world.pressure.address),
                "netft": {name: list(sim.address) for name, sim in self.world.netft.items()}}

    def close(self) -> None:
        for dev in self.devices:
            dev.stop()


def build_world(hw: HardwareConfig, loop_config: LoopConfig, clock: Timebase, can_sock: socket.socket, key: bytes,
                goal_source: Callable[[int], Pose | None], *, seed: int, joint_tracker_hz: float = 25.0) -> _World:
    """Every simulated device of the configuration on its wire, started for stepping by ``step``."""
    odrive = BridgedOdriveSimulator.from_config(hw.odrive, clock=clock, sock=can_sock)
    world = new_world(hw, loop_config, clock, odrive, goal_source, seed=seed)
    out = _World(world, TrackerFeed(world, joint_tracker_hz))
    for s in hw.netft.sensors:
        calibration = rdt.Calibration(s.counts_per_force, s.counts_per_torque, s.force_units, s.torque_units)
        sim = NetFtSimulator(calibration, world.wrench_source(s.name), rate_hz=hw.netft.sim_rate_hz, clock=clock)
        world.netft[s.name] = sim
    world.pressure = pressure_simulator(hw.pneumatic, key, clock)
    world.steppers += [world.pressure.step_to, out.feed.update]
    for dev in (odrive, world.pressure, *world.netft.values()):
        dev.start(threaded=False)
        out.devices.append(dev)
    return out


def _pose_packet(poses: Mapping[str, Pose], index: Mapping[str, int]) -> bytes:
    parts = [_POSES]
    for name, pose in poses.items():
        i = index.get(name)
        if i is not None:
            parts.append(_POSE.pack(i, *pose.xyz, *pose.xyzw))
    return b"".join(parts)


def run_world(w: _World, ctl: socket.socket, clock: Timebase, period_ns: int, tracker_names: tuple[str, ...]) -> None:
    """Step every period of the shared clock until the gateway says quit or goes away."""
    index = {name: i for i, name in enumerate(tracker_names)}
    ctl.setblocking(False)
    next_ns = clock.now_ns()
    while True:
        now = clock.now_ns()
        try:
            w.world.step(now)
        except can.CanOperationError as exc:  # the gateway's end of the bus is gone: so is the gateway
            log.info("world: %s; ending", exc)
            return
        poses = w.feed(now)
        if poses:
            try:
                ctl.send(_pose_packet(poses, index))
            except BlockingIOError:
                pass  # the gateway is not reading: newer poses follow, as a tracker stream's would
        next_ns += period_ns
        if now > next_ns + period_ns:  # more than a period late: step again at once, from now
            next_ns = now
        left = (next_ns - clock.now_ns()) / 1e9 / clock.speed
        readable, _, _ = select.select([ctl], [], [], max(0.0, left))
        if readable:
            try:
                msg = ctl.recv(_CTL_MAX)
            except BlockingIOError:
                continue
            except OSError:
                return
            if not msg or msg[:1] == _QUIT:
                return
            if msg[:1] == _GOAL and isinstance(w.world.goal_source, ShownGoal):
                w.world.goal_source.take(msg[1:])


class ShownGoal:
    """The participant's goal as the gateway's process shows it (``WorldProcess.show_goal``: a
    scripted operator's, for benchmarks), when no experiment server streams one."""

    def __init__(self) -> None:
        self.goal: Pose | None = None

    def take(self, payload: bytes) -> None:
        if not payload:
            self.goal = None
        else:
            x, y, z, qx, qy, qz, qw = _GOAL_POSE.unpack(payload)
            self.goal = Pose((x, y, z), (qx, qy, qz, qw))

    def __call__(self, _now_ns: int) -> Pose | None:
        return self.goal


def main(argv: list[str] | None = None) -> int:
    """The world's process: ``python -m gateway.sim.world_process --ctl-fd N --can-fd M``."""
    ap = argparse.ArgumentParser(description="the simulated world of comanip gateway --sim (started by the gateway)")
    ap.add_argument("--ctl-fd", type=int, required=True)
    ap.add_argument("--can-fd", type=int, required=True)
    args = ap.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C is the gateway's to handle: it ends us
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    ctl = socket.socket(fileno=args.ctl_fd)
    can_sock = socket.socket(fileno=args.can_fd)
    msg = ctl.recv(_CTL_MAX)
    if msg[:1] != _CONFIG:
        return 2
    cfg = json.loads(msg[1:])
    goal: GoalSubscriber | ShownGoal | None = None
    world: _World | None = None
    try:
        hw = load_hardware_config(Path(cfg["config"]))
        loop_config = LoopConfig(rate_hz=cfg["rate_hz"], swerve=hw.swerve)
        clock = Timebase(cfg["speed"])
        goal = GoalSubscriber(cfg["goal_from"]) if cfg["goal_from"] else ShownGoal()
        world = build_world(hw, loop_config, clock, can_sock, bytes.fromhex(cfg["key"]), goal, seed=cfg["seed"],
                            joint_tracker_hz=cfg["joint_tracker_hz"])
        ctl.send(_READY + json.dumps(world.addresses()).encode())
    except Exception as exc:  # said to the gateway, which fails its start with it
        ctl.send(_FAILED + f"{type(exc).__name__}: {exc}".encode()[:4000])
        if world is not None:
            world.close()
        if isinstance(goal, GoalSubscriber):
            goal.close()
        return 2
    gc.collect()
    gc.freeze()  # the set-up's objects out of the collector: its passes stay short
    try:
        run_world(world, ctl, clock, round(1e9 / loop_config.rate_hz), tuple(t.name for t in hw.poses.trackers))
    finally:
        world.close()
        if isinstance(goal, GoalSubscriber):
            goal.close()
    return 0


# -- the gateway's side -----------------------------------------------------------------------

class BridgeCapture:
    """Every host command frame the gateway's end of the CAN bridge sent, stamped on the gateway
    clock when read (``drain``, as ``backend.CanCapture`` does on the virtual channel), and the
    frames and bits of both directions (for bus load)."""

    def __init__(self, clock: Clock) -> None:
        self._clock = clock
        self._sent: list[can.Message] = []
        self.frames_total = 0
        self.bits_total = 0  # on the wire, worst-case bit stuffing

    def __call__(self, msg: can.Message, sent: bool) -> None:
        self.frames_total += 1
        self.bits_total += oc.frame_bits(0 if msg.is_remote_frame else msg.dlc)
        if sent:
            self._sent.append(msg)

    def drain(self) -> list[CanFrame]:
        now = self._clock()
        sent, self._sent = self._sent, []
        out = []
        for msg in sent:
            node, cmd = msg.arbitration_id >> oc.CMD_ID_BITS, msg.arbitration_id & 0x1F
            if cmd in HOST_COMMANDS and not msg.is_remote_frame:
                out.append(CanFrame(now, node, cmd, bytes(msg.data)))
        return out

    def close(self) -> None:
        pass


class WorldProcess:
    """The gateway's handle on the world's process: starts it, takes its poses, ends it."""

    def __init__(self, *, config_path: Path, rate_hz: float, speed: float, seed: int, goal_from: str | None, key: bytes,
                 clock: Clock, joint_tracker_hz: float = 25.0, capture_can: bool = False,
                 tracker_names: tuple[str, ...] = ()) -> None:
        ctl, ctl_child = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self.can_socket, can_child = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self._ctl = ctl
        self._names = tracker_names
        self._latest: dict[str, Pose] = {}
        self.capture = BridgeCapture(clock) if capture_can else None
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "gateway.sim.world_process", "--ctl-fd", str(ctl_child.fileno()),
             "--can-fd", str(can_child.fileno())],
            pass_fds=(ctl_child.fileno(), can_child.fileno()), env=env, stdin=subprocess.DEVNULL)
        ctl_child.close()
        can_child.close()
        try:
            ctl.send(_CONFIG + json.dumps({"config": str(config_path), "rate_hz": rate_hz, "speed": speed, "seed": seed,
                                           "goal_from": goal_from, "key": key.hex(),
                                           "joint_tracker_hz": joint_tracker_hz}).encode())
            self.addresses = self._await_ready()
        except BaseException:
            self.close()
            raise
        ctl.setblocking(False)

    def _await_ready(self) -> dict[str, Any]:
        readable, _, _ = select.select([self._ctl], [], [], START_TIMEOUT_S)
        msg = self._ctl.recv(_CTL_MAX) if readable else b""
        if msg[:1] == _READY:
            return json.loads(msg[1:])
        reason = msg[1:].decode(errors="replace") if msg[:1] == _FAILED else (
            f"no answer within {START_TIMEOUT_S:g} s" if not readable else "it exited")
        raise RuntimeError(f"the simulated world's process did not start: {reason}")

    def poses(self, _now_ns: int) -> dict[str, Pose]:
        """The newest pose of each tracker the world sent since the last call (the pose source's
        ``pose_source``): a tracker the world did not send is not seen this tick."""
        latest, names = self._latest, self._names
        while True:
            try:
                msg = self._ctl.recv(_CTL_MAX)
            except BlockingIOError:
                break
            except OSError:
                break
            if not msg:
                break  # the world is gone: no more poses, the trackers go stale
            if msg[:1] != _POSES:
                continue
            for i, x, y, z, qx, qy, qz, qw in _POSE.iter_unpack(msg[1:]):
                latest[names[i]] = Pose((x, y, z), (qx, qy, qz, qw))
        self._latest = {}
        return latest

    def show_goal(self, goal: Pose | None) -> None:
        """The goal the participant walks the CMO to (only without ``goal_from``: a scripted operator)."""
        payload = b"" if goal is None else _GOAL_POSE.pack(*goal.xyz, *goal.xyzw)
        self._ctl.send(_GOAL + payload)

    def close(self) -> None:
        """End the world's process (it also ends by itself when this process dies)."""
        try:
            self._ctl.send(_QUIT)
        except OSError:
            pass
        try:
            self.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._ctl.close()
        self.can_socket.close()


class _RemoteDevice:
    """Mixin for a real UDP driver whose device is in the world's process: the address it reported."""

    remote_address: tuple[str, int]
    _address: tuple[str, int]

    def _connect(self) -> Status:
        self._address = self.remote_address
        return super()._connect()  # type: ignore[misc]


class RemotePressureLink(_RemoteDevice, MavlinkPressureLink):
    def __init__(self, config: PneumaticConfig, *, clock: Clock, key: bytes, address: tuple[str, int]) -> None:
        super().__init__(config, clock=clock, key=key)
        self.remote_address = address


class RemoteNetFtSensor(_RemoteDevice, NetFtSensor):
    def __init__(self, config: NetFtConfig, name: str, *, clock: Clock, address: tuple[str, int]) -> None:
        super().__init__(config, name, clock=clock)
        self.remote_address = address


class BridgedOdriveAxes(OdriveAxes):
    """The real ODrive driver, unchanged, on the gateway's end of the CAN bridge."""

    def __init__(self, config: OdriveConfig, *, clock: Clock, sock: socket.socket,
                 tap: Callable[[can.Message, bool], None] | None = None) -> None:
        super().__init__(config, clock=clock)
        self._sock, self._tap = sock, tap
        self._channel = f"{config.channel}/bridge"

    def _open_bus(self) -> can.BusABC:
        return SocketBridgeBus(self._sock, channel=self._channel, clock=self._clock,
                               can_filters=node_filters(sorted(self._by_node)), tap=self._tap)


def build_sim_process(hw: HardwareConfig, config_path: Path, loop_config: LoopConfig, clock: Any, *, goal_from: str | None,
                      seed: int = 0, capture_can: bool = False) -> tuple[Devices, Wiring, WorldProcess]:
    """The gateway's real drivers against the simulated world in its own process (paced runs).

    The participant follows the ``task_goal`` of the headset stream at ``goal_from``, or, given
    None, the goal ``WorldProcess.show_goal`` sends."""
    if not hw.simulated:
        raise ValueError("build_sim_process needs a configuration whose back ends are all simulated (the *_sim ones)")
    key = hw.pneumatic.signing_key(None) or os.urandom(pn.KEY_LEN)  # a fresh shared key per run
    names = tuple(t.name for t in hw.poses.trackers)
    world = WorldProcess(config_path=config_path, rate_hz=loop_config.rate_hz, speed=getattr(clock, "speed", 1.0),
                         seed=seed, goal_from=goal_from, key=key, clock=clock, capture_can=capture_can,
                         tracker_names=names)
    addr = world.addresses
    devices = Devices(
        motors=BridgedOdriveAxes(hw.odrive, clock=clock, sock=world.can_socket, tap=world.capture),
        pressure=RemotePressureLink(hw.pneumatic, clock=clock, key=key, address=tuple(addr["pressure"])),
        force={s.name: RemoteNetFtSensor(hw.netft, s.name, clock=clock, address=tuple(addr["netft"][s.name]))
               for s in hw.netft.sensors},
        poses=SimulatedPoseSource(hw.poses, clock=clock, pose_source=world.poses),
    )
    return devices, Wiring.from_hardware(hw), world


if __name__ == "__main__":
    sys.exit(main())
