"""`comanip gateway`: run the gateway, on the simulated robot (``--sim``) or the real one.

Paced (default): real time (or ``--speed N`` times faster with ``--sim``: every rate, wait,
deadman and watchdog on one simulated clock shared with the server and headset simulator), the
command port and state stream bound (loopback unless ``--bind``), the simulated participant
walking to the goal the experiment server streams (``--goal-from``). Prints one line with the
bound ports, then runs until SIGINT/SIGTERM or ``--duration``; on exit the base is told zero and
every device is closed.

Unpaced (``--sim --unpaced``): a simulated clock, as fast as the CPU allows, no sockets: a
scripted operator (gateway/sim/operator.py) sets the condition, zeroes, settles and freezes
MRAC, arms, and runs one set of tasks; the completion times are printed.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import time
from pathlib import Path
from typing import Any

from gateway.command_port import CommandPort, PortConfig, PortError, server_keys_from_files
from gateway.config import ConfigError
from gateway.drivers.base import DriverError
from gateway.drivers.config import DEFAULT_PATH, HardwareConfigError, load_hardware_config
from gateway.loop import GatewayLoop, LoopConfig, Pacer, Pacing, RealClock, SimClock, TickResult
from gateway.loop import run as run_loop
from gateway.supervisor import SupervisorLimits
from protocols.links import (GATEWAY_COMMAND_PORT, GATEWAY_STATE_PORT, HEADSET_STREAM_PORT, LOOPBACK, bind_host_option,
                             connect_url_option, port_option)
from protocols.timebase import Timebase

log = logging.getLogger("comanip.gateway")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sim", action="store_true", help="run on the simulated robot (the shipped config's *_sim back ends)")
    parser.add_argument("--unpaced", action="store_true", help="with --sim: simulated clock, faster than real time, scripted operator, no sockets")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="with --sim: run N times faster than real time on one simulated clock (1 = real time); "
                             "the server and headset simulator must be given the same --speed")
    parser.add_argument("--world", choices=("inline", "process"), default="inline",
                        help="with --sim: where the simulated world runs: inline (default), stepped on the loop's "
                             "thread in its slack; or, paced only, in its own process beside the gateway "
                             "(docs/gateway.md)")
    parser.add_argument("--spin-margin", type=float, default=Pacing().spin_margin_s * 1e3,
                        help="ms of each tick's slack spent spinning before the deadline (default %(default)g)")
    parser.add_argument("--realtime", action="store_true",
                        help="ask for SCHED_FIFO and locked memory (a refusal is a warning); docs/gateway.md")
    parser.add_argument("--rate", type=float, default=200.0, help="control loop rate, Hz (default 200; docs/gateway.md says why)")
    parser.add_argument("--config", type=Path, default=DEFAULT_PATH, help="hardware configuration (default gateway/robot.yaml)")
    parser.add_argument("--limits", type=Path, help="YAML mapping of supervisor limits (SupervisorLimits fields) overriding the defaults")
    parser.add_argument("--bind", default=LOOPBACK, type=bind_host_option(),
                        help="address, host name, interface name or * for the command port and state stream "
                             "(off loopback needs CURVE keys)")
    parser.add_argument("--command-port", type=port_option(allow_zero=True), default=GATEWAY_COMMAND_PORT,
                        help="ROUTER port (0 = a free one)")
    parser.add_argument("--state-port", type=port_option(allow_zero=True), default=GATEWAY_STATE_PORT,
                        help="PUB port (0 = a free one)")
    parser.add_argument("--curve", choices=("auto", "on", "off"), default="auto", help="CURVE on the gateway's sockets (auto = whenever not on loopback)")
    parser.add_argument("--curve-secret", type=Path, help="the gateway's CURVE .key_secret file")
    parser.add_argument("--curve-allow", type=Path, help="directory holding the experiment server's public .key (the allow-list)")
    parser.add_argument("--goal-from", default=f"tcp://{LOOPBACK}:{HEADSET_STREAM_PORT}",
                        type=connect_url_option(HEADSET_STREAM_PORT),
                        help="with --sim: the experiment server's headset stream, whose task_goal the simulated "
                             "participant follows: tcp://host:port, host:port or host")
    parser.add_argument("--duration", type=float, help="stop after this many seconds (clock time)")
    parser.add_argument("--trace", type=Path, help="write one JSON line per tick (time, state, heartbeat, commands, CAN frames in --sim)")
    parser.add_argument("--seed", type=int, default=0, help="with --sim: the simulated participant's random seed")
    parser.add_argument("--tasks", default=None, help="with --unpaced: comma-separated task names (default: one valid set of the paper's 8)")
    parser.add_argument("--deadband", choices=("rectangular", "circular"), default="rectangular", help="with --unpaced: the condition's deadband shape")
    parser.add_argument("--k-p", type=float, default=1.0, help="with --unpaced: k_p of the condition, 1/s")
    parser.add_argument("--deadband-m", type=float, default=0.05, help="with --unpaced: delta_db of the condition, m")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))


def _fail(message: str) -> int:
    print(f"comanip gateway: {message}", file=sys.stderr)
    return 2


def _limits(path: Path | None) -> SupervisorLimits:
    if path is None:
        return SupervisorLimits()
    import yaml

    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: {exc}") from None
    try:
        return SupervisorLimits.from_mapping(data, where=f"{path.name}")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


class TraceWriter:
    """One JSON line per tick: what the gateway decided and sent, on its own clock."""

    def __init__(self, path: Path, capture: Any = None) -> None:
        self._f = path.open("w", encoding="utf-8")
        self._capture = capture
        self._lines = 0

    def __call__(self, r: TickResult) -> None:
        t = r.decision.command.twist
        row: dict[str, Any] = {
            "tick": r.tick, "t_ns": r.t_ns, "state": r.decision.state.value,
            "hb_ns": r.health.server_heartbeat_ns, "twist": [t.v_x, t.v_y, t.omega],
            "reasons": list(r.decision.stop_reasons), "compute_ns": r.compute_ns,
        }
        if self._capture is not None:
            row["can"] = [[f.node_id, f.cmd, f.data.hex()] for f in self._capture.drain()]
        self._f.write(json.dumps(row, separators=(",", ":")) + "\n")
        self._lines += 1
        if self._lines % 50 == 0:
            self._f.flush()

    def close(self) -> None:
        self._f.close()


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=getattr(logging, args.log_level), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.unpaced and not args.sim:
        return _fail("--unpaced needs --sim (real hardware runs in real time)")
    if args.speed != 1.0 and not args.sim:
        return _fail("--speed needs --sim (real hardware runs in real time)")
    if args.world == "process" and not args.sim:
        return _fail("--world process needs --sim (it says where the simulated world runs)")
    if args.world == "process" and args.unpaced:
        return _fail("--unpaced runs the world inline, in lockstep with the loop (docs/gateway.md says why)")
    if args.speed != 1.0 and args.unpaced:
        return _fail("--speed and --unpaced exclude each other (unpaced runs as fast as the CPU allows)")
    try:
        timebase = Timebase(args.speed)
        pacing = Pacing(spin_margin_s=args.spin_margin / 1e3)
    except (ValueError, ConfigError) as exc:
        return _fail(str(exc))
    args.timebase, args.pacing = timebase, pacing
    try:
        hw = load_hardware_config(args.config)
        limits = _limits(args.limits)
        cfg = LoopConfig(rate_hz=args.rate, swerve=hw.swerve, limits=limits)
    except (HardwareConfigError, ConfigError) as exc:
        return _fail(str(exc))
    if args.sim and not hw.simulated:
        return _fail(f"{args.config}: --sim needs every back end to be a simulated one (*_sim); this file names real hardware")
    if not args.sim and hw.simulated:
        return _fail(f"{args.config}: every back end is simulated: pass --sim (or give the robot's configuration)")
    if args.unpaced:
        return _run_unpaced(args, hw, cfg)
    return _run_paced(args, hw, cfg)


def real_devices(hw: Any, clock: Any) -> Any:
    """The configured back ends from the drivers' registry (the robot, no simulated world)."""
    from gateway.drivers import backend_class
    from gateway.loop import Devices

    return Devices(
        motors=backend_class("motors", hw.odrive.backend)(hw.odrive, clock=clock),
        pressure=backend_class("pressure", hw.pneumatic.backend)(hw.pneumatic, clock=clock),
        force={s.name: backend_class("force_torque", hw.netft.backend)(hw.netft, s.name, clock=clock)
               for s in hw.netft.sensors},
        poses=backend_class("poses", hw.poses.backend)(hw.poses, clock=clock),
    )


def _run_paced(args: argparse.Namespace, hw: Any, cfg: LoopConfig) -> int:
    try:
        keys = server_keys_from_files(args.curve_secret, args.curve_allow)
        port_cfg = PortConfig(host=args.bind, command_port=args.command_port, state_port=args.state_port,
                              curve=args.curve, server_keys=keys)
    except PortError as exc:
        return _fail(str(exc))
    clock = RealClock(args.timebase)
    try:
        port = CommandPort(port_cfg, clock_ns=clock.now_ns)
    except PortError as exc:
        return _fail(str(exc))
    world = goal = remote = capture = None
    try:
        if args.sim and args.world == "process":
            from gateway.sim.world_process import build_sim_process

            devices, wiring, remote = build_sim_process(hw, args.config, cfg, clock, goal_from=args.goal_from,
                                                        seed=args.seed, capture_can=args.trace is not None)
            capture = remote.capture
        elif args.sim:
            from gateway.sim.backend import GoalSubscriber, build_sim

            goal = GoalSubscriber(args.goal_from)
            devices, wiring, world = build_sim(hw, cfg, clock, goal_source=goal, seed=args.seed,
                                               capture_can=args.trace is not None)
            capture = world.capture
        else:
            from gateway.loop import Wiring

            for key in hw.unmeasured:
                log.warning("%s: %s is a placeholder that must be measured on the robot (docs/hardware.md)",
                            args.config, key)
            devices, wiring = real_devices(hw, clock), Wiring.from_hardware(hw)
    except (DriverError, ConfigError, RuntimeError) as exc:
        port.close()
        return _fail(str(exc))
    loop = GatewayLoop(devices, wiring, cfg, port=port)
    pacer = Pacer(clock, round(1e9 / cfg.rate_hz), port=port, pacing=args.pacing)
    for dev in devices.all():  # a driver's wait serves the sockets instead of blocking the one thread
        dev.wait_hook = pacer.wait
    if world is not None:
        world.wait = pacer.wait
    trace = TraceWriter(args.trace, capture) if args.trace else None
    if trace is not None:
        loop.listeners.append(trace)
    stop = {"now": False}

    def on_signal(signum: int, _frame: Any) -> None:
        stop["now"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        if args.realtime:
            from protocols.realtime import request_realtime

            granted = request_realtime(zmq_io=True)  # the command port's and state stream's I/O threads too
            (log.info if granted.granted else log.warning)("%s", granted.line())
        faults = loop.connect()
        speed = f" speed {clock.speed:g}x" if clock.speed != 1.0 else ""
        print(f"gateway: command tcp://{args.bind}:{port.command_port} state tcp://{args.bind}:{port.state_port} "
              f"rate {cfg.rate_hz:g} Hz {'sim' if args.sim else 'robot'}{speed}{' CURVE' if port.curve else ''}"
              f"{' (connect faults: ' + '; '.join(faults) + ')' if faults else ''}", flush=True)
        stats = run_loop(loop, clock, world=world, duration_s=args.duration, should_stop=lambda: stop["now"],
                         pacer=pacer, pacing=args.pacing)
        log.info("stopped after %d ticks (%d overruns; %d collections in the slack, %d skipped)",
                 stats.ticks, stats.overruns, stats.gc_collections, stats.gc_skipped)
    finally:
        loop.close()
        if trace is not None:
            trace.close()
        if world is not None:
            world.close()
        if remote is not None:
            remote.close()
        if goal is not None:
            goal.close()
        port.close()
    return 0


def _run_unpaced(args: argparse.Namespace, hw: Any, cfg: LoopConfig) -> int:
    from gateway.sim.backend import build_sim
    from gateway.sim.operator import DEFAULT_TASKS, OperatorPlan, SimOperator, parse_tasks

    if args.bind != LOOPBACK or args.command_port != GATEWAY_COMMAND_PORT or args.state_port != GATEWAY_STATE_PORT:
        return _fail("--unpaced runs have no command port (a server's heartbeats run on wall time, the run does not)")
    try:
        tasks = parse_tasks(args.tasks.split(",") if args.tasks else DEFAULT_TASKS)
    except ValueError as exc:
        return _fail(str(exc))
    condition = {"name": f"sim-{args.deadband}", "stiffness_preset": "medium", "reference_point": "cmo_centre",
                 "k_p": args.k_p, "deadband_shape": args.deadband, "deadband_m": args.deadband_m, "v_max_mps": 0.5}
    clock = SimClock()
    holder: dict[str, SimOperator] = {}
    devices, wiring, world = build_sim(hw, cfg, clock, goal_source=lambda t: holder["op"].goal(t), seed=args.seed,
                                       capture_can=args.trace is not None)
    loop = GatewayLoop(devices, wiring, cfg)
    operator = SimOperator(loop, world, OperatorPlan(condition=condition, tasks=tasks))
    holder["op"] = operator
    world.on_step.append(operator)
    trace = TraceWriter(args.trace, world.capture) if args.trace else None
    if trace is not None:
        loop.listeners.append(trace)
    limit_s = args.duration if args.duration is not None else 30.0 + 70.0 * len(tasks)
    wall = time.perf_counter()
    try:
        loop.connect()
        stats = run_loop(loop, clock, world=world, duration_s=limit_s, should_stop=lambda: operator.done)
    finally:
        loop.close()
        if trace is not None:
            trace.close()
        world.close()
    wall = time.perf_counter() - wall
    sim_s = stats.ticks / cfg.rate_hz
    for r in operator.results:
        shown = "timed out" if r.completion_s is None else f"{r.completion_s:6.2f} s"
        print(f"{r.name:8s} {shown}  path {r.path_m:.2f} m")
    done = [r.completion_s for r in operator.results if r.completion_s is not None]
    if done:
        print(f"mean {sum(done) / len(done):.2f} s over {len(done)}/{len(tasks)} tasks; "
              f"{sim_s:.1f} s simulated in {wall:.1f} s ({sim_s / wall:.1f}x real time)")
    if operator.failed:
        return _fail(f"the scripted operator stopped: {operator.failed}")
    return 0 if len(done) == len(tasks) else 1
