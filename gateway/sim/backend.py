"""The simulated robot behind the gateway's real drivers: `comanip gateway --sim`.

What is simulated, and how it is reached (always the real wire protocol):

* eight ODrive v3 axes as CAN Simple nodes on a private python-can ``virtual`` channel,
  driven by the real ``OdriveAxes`` driver;
* the pressure controller answering signed MAVLink over UDP on 127.0.0.1, driven by the
  real pneumatic link driver;
* three Net F/T boxes streaming RDT records over UDP on 127.0.0.1 (the robot plate and the
  two handles), read by the real RDT client;
* the VIVE trackers as a simulated pose source;
* a planar plant (base + spring-damper arm + CMO, ``gateway.sim.plant``) that the wheels
  and steering of the simulated ODrives move, and that feeds the trackers and sensors.

The simulated participant is part of the simulated world, not of the gateway: a
``SimulatedLeader`` pushes on the CMO's handles toward the goal it is shown, and the goal
comes from outside the gateway — the experiment server's headset stream (``task_goal`` on
its XPUB, ``--goal-from``) when paced, or a scripted operator (``gateway.sim.operator``)
in unpaced runs.

Lockstep. The simulated devices here run without threads: ``SimWorld.step(now)`` brings
every device and the plant to the loop's clock before each tick, so the same code runs
paced (real clock) and unpaced (a simulated clock, faster than real time, deterministic
for a seed). The drivers' own blocking waits (connect, enable) are turned into
``SimWorld.idle`` — time passes for the simulated world too — by the small ``Lockstep*``
subclasses below, which otherwise run the drivers' and simulators' code unchanged. A
driver's read also brings its own device up to the clock first when the device has something
due by then: real devices keep talking while a paced loop runs late, and so must these.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np
import zmq

from gateway.config import STIFFNESS_PRESETS, LeaderParams, MracGains, PlantParams, StiffnessPreset
from gateway.drivers.base import Clock, SimulatedPeer, Status
from gateway.drivers.config import HardwareConfig, NetFtConfig, OdriveConfig, PneumaticConfig
from gateway.drivers.netft import NetFtSensor
from gateway.drivers.netft_sim import NetFtSimulator
from gateway.drivers.odrive import OdriveAxes, node_filters
from gateway.drivers.odrive_sim import OdriveSimulator, SimulatorBus
from gateway.drivers.pneumatic import MavlinkPressureLink
from gateway.drivers.pneumatic_sim import PressureControllerSim
from gateway.drivers.poses import SimulatedPoseSource
from gateway.kinematics.frames import Pose, Twist2D, tracker_pose_from_body
from gateway.kinematics.swerve import forward_kinematics, steer_angle_from_turns, wheel_speed_from_turns
from gateway.loop import Devices, LoopConfig, Wiring
from gateway.sim.leader import LeaderAction, SimulatedLeader
from gateway.sim.plant import PlanarPlant, PlantState
from protocols import odrive_can as oc
from protocols import pneumatic as pn
from protocols.codec import Inbox
from protocols.transport import STREAM_OPTIONS, make_socket

__all__ = ["CanCapture", "GoalSubscriber", "SimWorld", "build_sim", "new_world", "pressure_simulator"]

log = logging.getLogger("comanip.gateway.sim")

Idle = Callable[[float], None]
GoalSource = Callable[[int], Pose | None]

#: Command ids the host sends (what a trace of the gateway's output keeps).
HOST_COMMANDS = frozenset({oc.CmdId.ESTOP, oc.CmdId.SET_AXIS_STATE, oc.CmdId.SET_CONTROLLER_MODE,
                           oc.CmdId.SET_INPUT_POS, oc.CmdId.SET_INPUT_VEL, oc.CmdId.SET_LIMITS,
                           oc.CmdId.CLEAR_ERRORS})


# -- ODrive nodes in lockstep ---------------------------------------------------------------

def _catch_up(device: OdriveSimulator | NetFtSimulator | PressureControllerSim, now: int) -> None:
    """A driver's read brings its lockstep device to ``now`` when it has something to send by then:
    a loop running late still reads what a real device would have sent meanwhile. When nothing is
    due the pass would only split the world's next step in two (and bill the simulator's work to
    the gateway's tick), so it is left to that step, as in an unpaced run."""
    if device.due(now):
        device.step_to(now)


class LockstepOdriveAxes(OdriveAxes):
    """The real ODrive driver on a private virtual channel; its waits let the world run."""

    def __init__(self, config: OdriveConfig, *, clock: Clock, idle: Idle) -> None:
        super().__init__(config, clock=clock)
        self._channel = f"{config.channel}/lockstep-{id(self):x}"
        self.simulator = OdriveSimulator.from_config(config, channel=self._channel, clock=clock)
        self._idle = idle

    @property
    def channel(self) -> str:
        return self._channel

    def _open_bus(self) -> can.BusABC:
        # Still python-can's virtual bus (filters, queues, recv unchanged); it only copies a frame
        # for its receivers without deepcopy, as the simulated nodes' end does.
        return SimulatorBus(channel=self._channel, receive_own_messages=False, can_filters=node_filters(sorted(self._by_node)))

    def _connect(self) -> Status:
        self.simulator.start(threaded=False)  # stepped by the world
        return super()._connect()

    def _transmit(self, frame: oc.Frame) -> None:
        # The frame's copies for the channel's other ends built straight from it, as the nodes send
        # theirs: the same fields as send(to_message(frame)) gives them, without the message between.
        self._bus.send_frame(frame)  # type: ignore[union-attr]

    def _close(self) -> None:
        try:
            super()._close()
        finally:
            self.simulator.stop()

    def _drain(self, block_s: float = 0.0) -> None:
        if block_s > 0:
            self._idle(block_s)
        else:  # real nodes keep talking while the loop is late: catch them up to now
            _catch_up(self.simulator, self._clock())
        super()._drain(0.0)

    def _receive(self, timeout: float = 0.0) -> None:
        # Every frame queued for this end at once (the nodes are stepped, never waited for), through
        # the bus's own receive filters, as recv(timeout=0) one by one until None would give them.
        bus = self._bus
        if bus is None:
            return
        try:
            frames = bus.pending()  # type: ignore[attr-defined]
        except can.CanError as exc:
            self._events.append(self.fault(self._channel, "bus_error", str(exc)))
            return
        matches = bus._matches_filters
        take = self._take
        for msg in frames:
            if matches(msg):
                take(msg)


# -- Net F/T boxes in lockstep ----------------------------------------------------------------

class _LockstepPeer(SimulatedPeer):
    """A UDP driver's simulated device stepped by the world: the driver's waits let the world run,
    and a late loop catches the device up to now, as a real device would have kept sending."""

    sim_threaded = False
    _idle: Idle

    def _drain(self, wait_s: float = 0.0) -> None:
        if wait_s:
            self._idle(wait_s)
        else:  # a real device keeps sending while the loop is late: catch it up to now
            _catch_up(self.simulator, self._clock())  # type: ignore[arg-type]
        super()._drain(0.0)  # type: ignore[misc]


class LockstepNetFtSensor(_LockstepPeer, NetFtSensor):
    """The real RDT client against a lockstep box on loopback."""

    def __init__(self, config: NetFtConfig, name: str, *, clock: Clock, idle: Idle,
                 wrench_source: Callable[[int], Sequence[float]]) -> None:
        super().__init__(config, name, clock=clock)
        self.simulator = NetFtSimulator(self.calibration, wrench_source, rate_hz=config.sim_rate_hz, clock=clock)
        self._idle = idle



# -- CAN capture ------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class CanFrame:
    t_ns: int  # gateway clock when the capture read it (the tick that sent it)
    node_id: int
    cmd: int
    data: bytes


class CanCapture:
    """A listener on the simulated bus: every host command frame, stamped on the gateway clock."""

    def __init__(self, channel: str, clock: Clock) -> None:
        self._bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self._clock = clock
        self.frames_total = 0
        self.bits_total = 0  # on the wire, worst-case bit stuffing (for bus load)

    def drain(self) -> list[CanFrame]:
        out: list[CanFrame] = []
        now = self._clock()
        msg = self._bus.recv(timeout=0.0)
        while msg is not None:
            self.frames_total += 1
            self.bits_total += oc.frame_bits(0 if msg.is_remote_frame else msg.dlc)
            node, cmd = msg.arbitration_id >> oc.CMD_ID_BITS, msg.arbitration_id & 0x1F
            if cmd in HOST_COMMANDS and not msg.is_remote_frame:
                out.append(CanFrame(now, node, cmd, bytes(msg.data)))
            msg = self._bus.recv(timeout=0.0)
        return out

    def close(self) -> None:
        self._bus.shutdown()


def wheel_velocity(frame: CanFrame) -> float | None:
    """input_vel of a Set_Input_Vel frame, else None."""
    if frame.cmd != oc.CmdId.SET_INPUT_VEL:
        return None
    return float(np.frombuffer(frame.data[:4], dtype="<f4")[0])


# -- the goal the simulated participant sees -----------------------------------------------

GOAL_SILENT_S = 3.0
"""A live server's stream carries task_goal at least once a second (its cache refresh); silent for
this long (simulated s), the server is gone and the simulated participant sees no goal."""


class GoalSubscriber:
    """SUB to the experiment server's headset stream, keeping the newest ``task_goal``.

    When the stream falls silent (the server was killed) the goal goes away, as a headset's goal
    would, and the participant holds still instead of pushing on against a stopped robot.
    """

    def __init__(self, url: str, *, ctx: zmq.Context | None = None) -> None:
        self._own_ctx = ctx is None
        self._ctx = ctx or zmq.Context()
        self._sock = make_socket(self._ctx, zmq.SUB, STREAM_OPTIONS)
        self._sock.setsockopt(zmq.SUBSCRIBE, b"task_goal")
        self._sock.connect(url)
        self._inbox = Inbox("sim.goal", expected=frozenset({"task_goal"}))
        self.goal: Pose | None = None
        self.task: str | None = None
        self._heard_ns: int | None = None

    def __call__(self, now_ns: int) -> Pose | None:
        while True:
            try:
                _topic, data = self._sock.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                if self._heard_ns is not None and now_ns - self._heard_ns > GOAL_SILENT_S * 1e9:
                    self.goal = None
                return self.goal
            except ValueError:
                continue
            msg = self._inbox.accept(data, peer="headset-stream")
            if msg is None:
                continue
            self._heard_ns = now_ns
            goal = msg.payload["goal"]
            self.task = msg.payload["task"]
            if goal is None:
                self.goal = None
            else:
                p, o = goal["pose"]["position"], goal["pose"]["orientation"]
                self.goal = Pose(np.array([p["x"], p["y"], p["z"]]), np.array([o["x"], o["y"], o["z"], o["w"]]))

    def close(self) -> None:
        self._sock.close(0)
        if self._own_ctx:
            self._ctx.term()


# -- the world ---------------------------------------------------------------------------------

@dataclass
class SimWorld:
    """Plant + participant + simulated devices, brought to the loop's time by ``step``."""

    clock: Any  # gateway.loop.RealClock | SimClock
    config: HardwareConfig
    loop_config: LoopConfig
    plant: PlanarPlant
    leader: SimulatedLeader
    goal_source: GoalSource
    odrive: OdriveSimulator
    netft: dict[str, NetFtSimulator]
    steppers: list[Callable[[int], None]] = field(default_factory=list)  # pressure, poses
    on_step: list[Callable[[int], None]] = field(default_factory=list)  # e.g. the scripted operator
    capture: CanCapture | None = None
    pressure: PressureControllerSim | None = None
    occluded: set[str] = field(default_factory=set)  # test hook: trackers the lighthouses cannot see
    extra_force: tuple[float, float] = (0.0, 0.0)  # test hook: an extra push at the handles, world, N
    wait: Callable[[float], None] | None = None  # how a driver's wait lets time pass (set by the runner)
    _last_ns: int | None = None
    _module_nodes: list[tuple[Any, int, int]] = field(default_factory=list)
    _action: LeaderAction | None = None
    goal: Pose | None = None
    _twist_key: tuple[float, ...] = ()
    _twist: Twist2D = field(default_factory=Twist2D)
    _preset_for: tuple[float, StiffnessPreset | None] = (math.nan, None)

    def step(self, now_ns: int) -> None:
        """Advance the simulated world to `now_ns` (a no-op if time has not moved)."""
        for hook in self.on_step:
            hook(now_ns)
        self.odrive.step_to(now_ns)
        if self.pressure is not None:
            preset = self.stiffness_from_pressure(self.pressure.mean_pressure_pa() / 1000.0)
            if preset is not self.plant.preset:
                self.plant.set_stiffness(preset)
        if self._last_ns is not None and now_ns > self._last_ns:
            dt = (now_ns - self._last_ns) / 1e9
            self.goal = self.goal_source(now_ns)
            st = self.plant.state
            cmo = st.cmo_pose
            self._action = self.leader.act(self.goal, cmo.xyz[0], cmo.xyz[1], cmo.yaw, st.cmo_velocity, now_ns, dt)
            force = (self._action.force[0] + self.extra_force[0], self._action.force[1] + self.extra_force[1])
            self.plant.step(self._base_twist(), force, self._action.torque, dt)
        self._last_ns = now_ns if self._last_ns is None else max(self._last_ns, now_ns)
        for sim in self.netft.values():
            sim.step_to(now_ns)
        for stepper in self.steppers:
            stepper(now_ns)

    def idle(self, seconds: float) -> None:
        """A driver waits: time passes (really, or on the simulated clock) and the world follows.

        The time passes in ``wait`` — the gateway's Pacer when a loop runs, so its sockets are
        served meanwhile (heartbeats stamped, clock pings answered); the clock's sleep otherwise."""
        (self.wait or self.clock.sleep)(seconds)
        self.step(self.clock.now_ns())

    @property
    def state(self) -> PlantState:
        return self.plant.state

    @property
    def action(self) -> LeaderAction | None:
        return self._action

    def _base_twist(self) -> Twist2D:
        """What the simulated wheels and castors actually do, as a base twist (least squares)."""
        geom = self.loop_config.swerve
        if not self._module_nodes:
            node = {(a.module, a.role): a.node_id for a in self.config.odrive.axes}
            self._module_nodes = [(m, node[(m.name, "wheel")], node[(m.name, "steer")]) for m in geom.modules]
        motion = self.odrive.motion()
        angles = [steer_angle_from_turns(motion[steer][0], m, geom) for m, _, steer in self._module_nodes]
        speeds = [wheel_speed_from_turns(motion[wheel][1], m, geom) for m, wheel, _ in self._module_nodes]
        key = (*angles, *speeds)
        if key != self._twist_key:  # a base at rest (or cruising) gives the same twist tick after tick
            self._twist_key, self._twist = key, forward_kinematics(angles, speeds, geom)
        return self._twist

    # -- sensor feeds (the plant seen through each device) --------------------------------
    def wrench_source(self, sensor: str) -> Callable[[int], Sequence[float]]:
        """What the named F/T sensor measures: its share of the participant's push on a handle,
        or the arm's force on the CMO for the robot's sensor."""
        handles = self.loop_config.handle_sensors
        return self.handle_wrench(1.0 / len(handles)) if sensor in handles else self.robot_wrench

    def handle_wrench(self, share: float) -> Callable[[int], Sequence[float]]:
        """One handle sensor: `share` of the participant's force, in the CMO frame."""
        def source(_t_ns: int) -> Sequence[float]:
            st = self.plant.state
            fx, fy = st.human_force
            lx, ly, lz = st.cmo_pose.unrotate(fx, fy, 0.0)
            return (share * lx, share * ly, share * lz, 0.0, 0.0, share * st.human_torque)
        return source

    def robot_wrench(self, _t_ns: int) -> Sequence[float]:
        st = self.plant.state
        return (*st.cmo_pose.unrotate(st.arm_force[0], st.arm_force[1], 0.0), 0.0, 0.0, 0.0)

    def stiffness_from_pressure(self, mean_kpa: float) -> StiffnessPreset:
        """The arm's stiffness follows its bias pressure: the nearest preset to the mean chamber pressure."""
        if mean_kpa != self._preset_for[0]:  # settled chambers hold their pressure exactly
            self._preset_for = (mean_kpa, min(STIFFNESS_PRESETS.values(), key=lambda p: abs(p.p_bias_kpa - mean_kpa)))
        return self._preset_for[1]  # type: ignore[return-value]

    def close(self) -> None:
        if self.capture is not None:
            self.capture.close()


def _seed_rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed))


def build_sim(hw: HardwareConfig, loop_config: LoopConfig, clock: Any, *, goal_source: GoalSource,
              seed: int = 0, leader: LeaderParams | None = None, plant: PlantParams | None = None,
              capture_can: bool = False, joint_tracker_hz: float = 25.0) -> tuple[Devices, Wiring, SimWorld]:
    """The gateway's devices on simulated hardware, and the world that moves them."""
    if not hw.simulated:
        raise ValueError("build_sim needs a configuration whose back ends are all simulated (the *_sim ones); "
                         "this one names real hardware")
    world_ref: list[SimWorld] = []

    def idle(seconds: float) -> None:
        world_ref[0].idle(seconds)

    motors = LockstepOdriveAxes(hw.odrive, clock=clock, idle=idle)
    sensors: dict[str, LockstepNetFtSensor] = {}
    world = new_world(hw, loop_config, clock, motors.simulator, goal_source, seed=seed, leader=leader, plant=plant)
    world_ref.append(world)
    for s in hw.netft.sensors:
        sensors[s.name] = LockstepNetFtSensor(hw.netft, s.name, clock=clock, idle=idle,
                                              wrench_source=world.wrench_source(s.name))
        world.netft[s.name] = sensors[s.name].simulator
    pressure, poses = _pressure_and_poses(hw, clock, idle, world, joint_tracker_hz)
    if capture_can:
        world.capture = CanCapture(motors.channel, clock)
    devices = Devices(motors=motors, pressure=pressure, force=sensors, poses=poses)
    return devices, Wiring.from_hardware(hw), world


def new_world(hw: HardwareConfig, loop_config: LoopConfig, clock: Any, odrive: OdriveSimulator, goal_source: GoalSource,
              *, seed: int = 0, leader: LeaderParams | None = None, plant: PlantParams | None = None) -> SimWorld:
    """Plant and participant around the given ODrive nodes (the F/T, pressure and tracker feeds are
    added by the caller: in this process behind lockstep drivers, or in the world's own process)."""
    plant_params = plant or PlantParams(arm=loop_config.arm, cmo=loop_config.cmo, trackers=loop_config.trackers)
    the_plant = PlanarPlant(plant_params, STIFFNESS_PRESETS["medium"], MracGains().q_ref)
    return SimWorld(clock, hw, loop_config, the_plant, SimulatedLeader(leader or LeaderParams(), _seed_rng(seed)),
                    goal_source, odrive, {})


def pressure_simulator(config: PneumaticConfig, key: bytes, clock: Clock) -> PressureControllerSim:
    """The simulated pressure controller the configuration describes, signing with `key`."""
    return PressureControllerSim(key, joints=len(config.joints), system_id=config.controller_system_id,
                                 component_id=config.controller_component_id, max_pressure_pa=config.max_pressure_pa,
                                 sim=config.sim, port=config.controller_port, clock=clock)


def _pressure_and_poses(hw: HardwareConfig, clock: Any, idle: Idle, world: SimWorld,
                        joint_tracker_hz: float) -> tuple[LockstepPressureLink, SimulatedPoseSource]:
    pressure = LockstepPressureLink(hw.pneumatic, clock=clock, idle=idle)
    world.pressure = pressure.simulator
    world.steppers.append(pressure.simulator.step_to)
    feed = TrackerFeed(world, joint_tracker_hz)
    world.steppers.append(feed.update)
    poses = SimulatedPoseSource(hw.poses, clock=clock, pose_source=feed)
    return pressure, poses


class TrackerFeed:
    """What the simulated VIVE trackers see: the plant's bodies through the tracker offsets.

    Computed when the world steps (so the plant's cost is not billed to the gateway's read)
    and handed to the pose source on its next read. Base and end-effector trackers every
    step. The link trackers (mounted square to the disks they sit between) need the arm's
    joint angles, which the plant solves by inverse kinematics, the dearest part of a
    simulated tick, so they update at ``joint_tracker_hz``; a tracker left out of a read keeps
    its older time stamp. The two CMO trackers sit 0.2 m either side of the CMO centre.
    """

    def __init__(self, world: SimWorld, joint_tracker_hz: float) -> None:
        self._world = world
        self._period_ns = int(1e9 / joint_tracker_hz)
        self._next_ns = 0
        self._latest: dict[str, Pose] = {}
        self._cmo_trackers = (("cmo_left", Pose((0.0, 0.2, 0.05), (0.0, 0.0, 0.0, 1.0))),
                              ("cmo_right", Pose((0.0, -0.2, 0.05), (0.0, 0.0, 0.0, 1.0))))

    def update(self, now_ns: int) -> None:
        w = self._world
        cfg = w.loop_config
        st = w.plant.state
        occluded = w.occluded
        latest = self._latest  # a sample taken while nobody read (a driver's wait) is still the newest one
        offsets = cfg.trackers
        for name, body, offset in ((cfg.base_tracker, st.base_pose, offsets.base), (cfg.ee_tracker, st.ee_pose, offsets.end_effector)):
            if name not in occluded:
                latest[name] = tracker_pose_from_body(body, offset)
        for name, offset in self._cmo_trackers:
            if name not in occluded:
                latest[name] = st.cmo_pose * offset
        if now_ns >= self._next_ns:
            self._next_ns = now_ns + self._period_ns
            for name, tip in zip(cfg.link_trackers, w.plant.joint_tips_in_world(), strict=False):
                if name not in occluded:
                    latest[name] = tip

    def __call__(self, _now_ns: int) -> dict[str, Pose]:
        latest, self._latest = self._latest, {}
        return latest


class LockstepPressureLink(_LockstepPeer, MavlinkPressureLink):
    """The real MAVLink pressure link against ``PressureControllerSim`` stepped by the world."""

    def __init__(self, config: PneumaticConfig, *, clock: Clock, idle: Idle) -> None:
        key = config.signing_key(None) or os.urandom(pn.KEY_LEN)  # a fresh shared key per run
        super().__init__(config, clock=clock, key=key)
        self.simulator = pressure_simulator(config, key, clock)
        self._idle = idle

