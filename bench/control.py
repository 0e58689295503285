"""Control loop timing and CAN bus load on the simulated robot, and the unpaced simulation's speed.

Run: .venv/bin/python bench/control.py [--seconds 30] [--loaded-seconds 60] [--rates 200 500] [--repeats 3]
     [--world process|inline] [--speeds 4 10] [--realtime-runs] [--json FILE]

Paced runs (real clock, the command port bound on 127.0.0.1 and a server process heartbeating at 20 Hz,
the scripted operator arming and running tasks so the base moves; the simulated world in the loop's
slack as ``comanip gateway --sim`` runs it, or ``--world process`` in its own process): per tick, the start-to-start
period, lateness against the schedule, and the loop's compute time (read -> write, excluding the
simulated world); CAN frames per second on the virtual bus, in both directions, and the bus load
they would put on the configured bitrate and on the ODrive v3 default of 250 kbit/s (worst-case
bit stuffing). Baseline in the same run: a bare loop paced the same way that does nothing, which
is the scheduling floor of this machine. The loaded 200 Hz run (two CPU-bound processes the bench
starts) is run twice: ordinary, and with `--realtime` as a lab would run a busy robot PC (SCHED_FIFO
for the loop and its ZeroMQ I/O threads, and for the heartbeats' process; the bare loop likewise;
granted only with the privilege, else it says so and the two runs are alike). Unpaced: simulated seconds per wall second over
``--repeats`` runs, against the ideal-driver co-simulation (gateway/sim/episode.py, the same
controllers and plant with no drivers or wire protocols) measured in the same run.
``--realtime-runs`` adds each rate paced for 10 s and one unpaced run under SCHED_FIFO (the bare
loop likewise): the gateway's own timing when other programs load the machine. The JSON also
records the 1-minute load average at the start and at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import subprocess
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from gateway.command_port import CommandPort, PortConfig  # noqa: E402
from gateway.config import Condition, DeadbandShape, ReferencePoint  # noqa: E402
from gateway.drivers.config import DEFAULT_PATH, load_hardware_config  # noqa: E402
from gateway.loop import GatewayLoop, LoopConfig, Pacer, Pacing, RealClock, SimClock, run  # noqa: E402
from gateway.sim.backend import build_sim  # noqa: E402
from gateway.sim.episode import CoSimulation  # noqa: E402
from gateway.sim.operator import OperatorPlan, SimOperator, parse_tasks  # noqa: E402
from gateway.sim.world_process import build_sim_process  # noqa: E402
from protocols.realtime import RealtimeResult, request_realtime, zmq_io_threads  # noqa: E402
from protocols.timebase import Timebase  # noqa: E402
from gateway.kinematics.frames import Pose  # noqa: E402

HW = load_hardware_config()
CONDITION = {"name": "bench", "stiffness_preset": "medium", "reference_point": "cmo_centre", "k_p": 1.0,
             "deadband_shape": "circular", "deadband_m": 0.05, "v_max_mps": 0.5}
TASKS = parse_tasks(["t_x+", "t_xy--", "t_xy-+", "t_xy++", "t_xy+-", "t_x-", "t_y+", "t_y-"])


def pct(values, q):
    return float(np.percentile(np.asarray(values, dtype=float), q))


HEARTBEATER = """
import sys, time, zmq
from protocols.codec import Encoder
from protocols.realtime import SERVER_LINK_PRIORITY, request_realtime
s = zmq.Context().socket(zmq.DEALER)
s.setsockopt(zmq.LINGER, 0)
s.connect(f"tcp://127.0.0.1:{sys.argv[1]}")
if sys.argv[2:] == ["realtime"]:  # as `serve --realtime` asks for its heartbeat thread
    request_realtime(SERVER_LINK_PRIORITY, lock_memory=False, zmq_io=True)
enc = Encoder()
s.send(enc.encode("hello", {"client_id": "bench", "role": "experiment_server", "min_version": 1,
                            "max_version": 1, "software": "bench/control.py"}))
while True:
    s.send(enc.encode("heartbeat", {"client_id": "bench", "status": "ok"}))
    while s.poll(0):
        s.recv()
    time.sleep(0.05)
"""


def heartbeater(port: int, realtime: bool = False) -> subprocess.Popen:
    """The commanding server's deadman heartbeats, from its own process as in a session."""
    return subprocess.Popen([sys.executable, "-c", HEARTBEATER, str(port), *(["realtime"] if realtime else [])],
                            cwd=Path(__file__).resolve().parents[1])


class _Realtime:
    """`--realtime` for the loop of this process (and its ZeroMQ I/O threads) for one run, then ordinary again."""

    def __init__(self, on: bool) -> None:
        self.on = on
        self.granted: RealtimeResult | None = None

    def __enter__(self) -> _Realtime:
        if self.on:
            self.granted = request_realtime(lock_memory=False, zmq_io=True, who="bench loop")
            print(f"  {self.granted.line()}")
        return self

    def __exit__(self, *exc: object) -> None:
        if self.on:
            for tid in (0, *zmq_io_threads()):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))


HOG = "while True: pass"


def hogs(n: int) -> list[subprocess.Popen]:
    """CPU-bound competitors (the other software of a robot PC): one busy process each."""
    return [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(n)]


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds a process has used (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def paced(rate: float, seconds: float, *, competitors: int = 0, pacing: Pacing = Pacing(), world_mode: str = "inline",
          speed: float = 1.0, realtime: bool = False) -> dict:
    """The gateway paced on the simulated robot: the world stepped in the loop's slack (``inline``, the
    CLI's default) or in its own process (``process``); the scripted operator arms and runs tasks."""
    clock = RealClock(Timebase(speed))
    cfg = LoopConfig(rate_hz=rate, swerve=HW.swerve)
    port = CommandPort(PortConfig(command_port=0, state_port=0), clock_ns=clock.now_ns)
    holder = {}
    remote = world = None
    if world_mode == "process":
        devices, wiring, remote = build_sim_process(HW, DEFAULT_PATH, cfg, clock, goal_from=None, capture_can=True)
        capture = remote.capture
    else:
        devices, wiring, world = build_sim(HW, cfg, clock, goal_source=lambda t: holder["op"].goal(t), capture_can=True)
        capture = world.capture
    loop = GatewayLoop(devices, wiring, cfg, port=port)
    pacer = Pacer(clock, round(1e9 / rate), port=port, pacing=pacing)
    for dev in devices.all():
        dev.wait_hook = pacer.wait
    starts, compute = [], []
    trips: list[str] = []
    last = {"cmo": None, "goal": None}
    plan = OperatorPlan(condition=CONDITION, tasks=TASKS, pause_s=1.0)
    if world is not None:
        world.wait = pacer.wait
        op = SimOperator(loop, world, plan)
        world.on_step.append(op)
        world.on_step.append(lambda _now: capture.drain())
    else:  # the operator in this process, on the gateway's estimate of the CMO; its goals sent to the world
        op = SimOperator(loop, None, plan, cmo=lambda: last["cmo"])
    holder["op"] = op

    def listener(r) -> None:
        starts.append(r.t_ns)
        compute.append(r.compute_ns)
        for t in r.decision.transitions:
            if t.target.value == "ESTOP" and t.source.value != "ESTOP":
                trips.append("; ".join(t.reasons))
        if remote is not None:
            capture.drain()
            if r.estimate.cmo is not None:
                last["cmo"] = r.estimate.cmo
            if last["cmo"] is not None:
                op(r.t_ns)
                goal = op.goal(r.t_ns)
                if goal is not last["goal"]:
                    last["goal"] = goal
                    remote.show_goal(goal)

    loop.listeners.append(listener)
    hb = heartbeater(port.command_port, realtime)
    load = hogs(competitors)
    world_cpu = 0.0
    try:
        # The operator's first command needs the server's heartbeats: on a loaded machine the
        # heartbeats' process can take seconds to start, so wait for the first before the devices
        # (and the world, and the operator with it) start.
        hb_deadline = time.monotonic() + 30.0
        while port.heartbeats == 0 and time.monotonic() < hb_deadline:
            pacer.wait(0.01)
        loop.connect()
        cpu0 = _cpu_s(remote.proc.pid) if remote is not None else 0.0
        c0 = time.process_time()
        with _Realtime(realtime):
            stats = run(loop, clock, world=world, duration_s=seconds, pacer=pacer, pacing=pacing)
        gateway_cpu = time.process_time() - c0
        if remote is not None:
            world_cpu = _cpu_s(remote.proc.pid) - cpu0
    finally:
        for proc in (hb, *load):
            proc.kill()
            proc.wait()
        loop.close()
        if world is not None:
            world.close()
        if remote is not None:
            remote.close()
        port.close()
    if len(starts) < 2:  # starved: the loop never got the CPU for two ticks (say so, do not divide by zero)
        print(f"  paced {rate:g} Hz at --speed {speed:g}: only {len(starts)} tick(s) ran; no timing figures")
        starts = [0, 0] if not starts else [starts[0], starts[0]]
        compute = compute or [float("nan")]
    elapsed = max((starts[-1] - starts[0]) / 1e9, 1e-9)
    periods = np.diff(np.asarray(starts)) / 1e6
    period_ms = 1000.0 / rate
    lateness = (np.asarray(starts) - starts[0] - np.arange(len(starts)) * period_ms * 1e6) / 1e6
    return {
        "rate": rate, "ticks": stats.ticks, "overruns": stats.overruns, "periods": periods,
        "jitter": np.abs(periods - period_ms), "compute_us": np.asarray(compute) / 1e3,
        "frames_per_s": capture.frames_total / elapsed, "bits_per_s": capture.bits_total / elapsed,
        "tasks_done": len(op.results), "late_ms_final": float(lateness[-1]), "trips": trips,
        "gc": (stats.gc_collections, stats.gc_skipped), "running": op.loop.supervisor.state.value,
        "gateway_cpu_frac": gateway_cpu / (elapsed / speed), "world_cpu_frac": world_cpu / (elapsed / speed),
        "world": world_mode, "speed": speed,
    }


class _Idle:
    """An empty loop for the baseline: the same runner and Pacer, a tick that does nothing."""

    def __init__(self, rate: float) -> None:
        self.config = LoopConfig(rate_hz=rate, swerve=HW.swerve)
        self.port = None
        self.defer_publish = False
        self.starts: list[int] = []

    def tick(self, now_ns: int, dt: float) -> None:
        self.starts.append(now_ns)

    def publish_state(self) -> None:
        pass

    def pollables(self) -> tuple:
        return ()


def bare(rate: float, seconds: float, *, competitors: int = 0, pacing: Pacing = Pacing(),
         realtime: bool = False) -> np.ndarray:
    """The scheduling floor: the same deadline pacing (sleep in the poller, then spin) around an empty tick."""
    idle = _Idle(rate)
    load = hogs(competitors)
    try:
        with _Realtime(realtime):
            run(idle, RealClock(), duration_s=seconds, pacing=pacing)  # type: ignore[arg-type]
    finally:
        for proc in load:
            proc.kill()
            proc.wait()
    return np.abs(np.diff(np.asarray(idle.starts)) / 1e6 - 1000.0 / rate)


def unpaced(sim_seconds: float, seed: int, realtime: bool = False) -> tuple[float, float]:
    """(simulated s per wall s, per CPU s) of the full gateway on the lockstep simulated robot
    (``realtime``: under SCHED_FIFO, so other programs on the machine do not take its core)."""
    clock = SimClock()
    cfg = LoopConfig(swerve=HW.swerve)
    holder = {}
    devices, wiring, world = build_sim(HW, cfg, clock, goal_source=lambda t: holder["op"].goal(t), seed=seed)
    loop = GatewayLoop(devices, wiring, cfg)
    op = SimOperator(loop, world, OperatorPlan(condition=CONDITION, tasks=TASKS, pause_s=1.0))
    holder["op"] = op
    world.on_step.append(op)
    loop.connect()
    with _Realtime(realtime):
        w0, c0 = time.perf_counter(), time.process_time()
        stats = run(loop, clock, world=world, duration_s=sim_seconds)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    loop.close()
    world.close()
    return stats.ticks / cfg.rate_hz / wall, stats.ticks / cfg.rate_hz / cpu


def ideal(sim_seconds: float, seed: int) -> tuple[float, float]:
    cond = Condition(k_p=1.0, deadband_shape=DeadbandShape.CIRCULAR, reference_point=ReferencePoint.CMO_CENTRE)
    sim = CoSimulation(cond, seed)
    dt = 0.005
    start = sim.plant.state.cmo_pose
    w0, c0 = time.perf_counter(), time.process_time()
    goal = Pose(start.position + np.array([1.0, 0.0, 0.0]), start.quaternion)
    for _ in range(int(sim_seconds / dt)):
        sim.step(goal, dt)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    return sim_seconds / wall, sim_seconds / cpu


def fmt(label: str, values, unit: str) -> str:
    return (f"  {label:34s} p50 {pct(values, 50):8.3f}  p99 {pct(values, 99):8.3f}  max {np.max(values):8.3f} {unit}"
            f"  (n={len(values)})")


def report_paced(r: dict, floor: np.ndarray, label: str) -> float:
    rate = r["rate"]
    print(f"\n{label}: {r['ticks']} ticks, {r['overruns']} overruns, {r['tasks_done']} tasks completed, "
          f"supervisor {r['running']}, {len(r['trips'])} trips{': ' + ' | '.join(r['trips'][:3]) if r['trips'] else ''}")
    print(fmt("period (ms)", r["periods"], "ms"))
    print(fmt("|period - nominal| (ms)", r["jitter"], "ms"))
    print(fmt("baseline: bare loop |jitter| (ms)", floor, "ms"))
    print(fmt("compute per tick (us)", r["compute_us"], "us"))
    ratio = pct(r["jitter"], 99) / max(pct(floor, 99), 1e-6)
    print(f"  jitter p99 ratio to the bare loop: {ratio:.2f}x; compute p50 is "
          f"{pct(r['compute_us'], 50) / (1e6 / rate):.1%} of the period; "
          f"gc in the slack {r['gc'][0]}, skipped {r['gc'][1]}")
    bitrate = HW.odrive.bitrate
    world_cpu = f", the world's process {r['world_cpu_frac']:.0%}" if r["world"] == "process" else " (world inline)"
    print(f"  CPU: the gateway's process {r['gateway_cpu_frac']:.0%} of a core{world_cpu}")
    print(f"  CAN {r['frames_per_s']:.0f} frames/s, {r['bits_per_s'] / 1000:.1f} kbit/s: "
          f"{r['bits_per_s'] / bitrate:.1%} of {bitrate / 1000:g} kbit/s, "
          f"{r['bits_per_s'] / 250_000:.1%} of 250 kbit/s")
    return ratio


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="paced run length per rate")
    ap.add_argument("--loaded-seconds", type=float, default=60.0, help="the 200 Hz run beside two CPU-bound processes")
    ap.add_argument("--rates", type=float, nargs="+", default=[200.0, 500.0])
    ap.add_argument("--repeats", type=int, default=3, help="unpaced repetitions")
    ap.add_argument("--sim-seconds", type=float, default=20.0, help="simulated seconds per unpaced repetition")
    ap.add_argument("--spin-margin", type=float, default=Pacing().spin_margin_s * 1e3, help="ms spun before each deadline")
    ap.add_argument("--world", choices=("inline", "process"), default="inline",
                    help="paced runs: the simulated world inline in the slack (the CLI's default) or in its own process")
    ap.add_argument("--speeds", type=float, nargs="*", default=[4.0, 10.0],
                    help="extra 200 Hz paced runs this many times faster than real time (--speed), 10 s simulated each")
    ap.add_argument("--realtime-runs", action="store_true",
                    help="also each rate paced for 10 s, and one unpaced run, with --realtime (SCHED_FIFO where "
                         "granted; the bare loop likewise): the gateway's own timing on a machine others load "
                         "(keys realtime_*; about 40 s more)")
    ap.add_argument("--json", type=Path, help="write the headline figures to this file")
    args = ap.parse_args()
    figures0_load = os.getloadavg()[0]
    pacing = Pacing(spin_margin_s=args.spin_margin / 1e3)
    bitrate = HW.odrive.bitrate
    figures: dict[str, float] = {"can_bus_load_predicted": HW.odrive.bus_load(), "load_average_1min_start": figures0_load}
    print(f"CAN: {len(HW.odrive.axes)} axes, {HW.odrive.command_rate_hz:g} Hz setpoints, encoder every "
          f"{HW.odrive.encoder_rate_ms} ms, heartbeat every {HW.odrive.heartbeat_rate_ms} ms; configured "
          f"{bitrate / 1000:g} kbit/s, predicted load {HW.odrive.bus_load():.1%} (worst-case stuffing), "
          f"{HW.odrive.bus_load() * bitrate / 250_000:.1%} at 250 kbit/s; spin margin {args.spin_margin:g} ms")
    for rate in args.rates:
        floor = bare(rate, min(10.0, args.seconds), pacing=pacing)
        r = paced(rate, args.seconds, pacing=pacing, world_mode=args.world)
        ratio = report_paced(r, floor, f"paced {rate:g} Hz, {args.seconds:g} s")
        key = f"{rate:g}hz"
        figures[f"jitter_p99_ratio_{key}"] = ratio
        figures[f"period_err_p99_ms_{key}"] = pct(r["jitter"], 99)
        figures[f"bare_period_err_p99_ms_{key}"] = pct(floor, 99)
        figures[f"compute_p50_frac_{key}"] = pct(r["compute_us"], 50) / (1e6 / rate)
        figures[f"compute_p50_us_{key}"] = pct(r["compute_us"], 50)
        figures[f"overruns_{key}"] = r["overruns"]
        figures[f"can_bus_load_{key}"] = r["bits_per_s"] / bitrate
        if args.realtime_runs:
            floor = bare(rate, 5.0, pacing=pacing, realtime=True)
            r = paced(rate, 10.0, pacing=pacing, world_mode=args.world, realtime=True)
            ratio = report_paced(r, floor, f"paced {rate:g} Hz, --realtime, 10 s")
            figures[f"realtime_jitter_p99_ratio_{key}"] = ratio
            figures[f"realtime_period_err_p99_ms_{key}"] = pct(r["jitter"], 99)
            figures[f"realtime_bare_period_err_p99_ms_{key}"] = pct(floor, 99)
            figures[f"realtime_compute_p50_frac_{key}"] = pct(r["compute_us"], 50) / (1e6 / rate)
            figures[f"realtime_compute_p50_us_{key}"] = pct(r["compute_us"], 50)
            figures[f"realtime_overruns_{key}"] = r["overruns"]
    floor = bare(200.0, min(10.0, args.loaded_seconds), competitors=2, pacing=pacing)
    r = paced(200.0, args.loaded_seconds, competitors=2, pacing=pacing, world_mode=args.world)
    ratio = report_paced(r, floor, f"paced 200 Hz beside 2 CPU-bound processes, {args.loaded_seconds:g} s")
    figures["loaded_jitter_p99_ratio_200hz"] = ratio
    figures["loaded_period_err_p99_ms_200hz"] = pct(r["jitter"], 99)
    figures["loaded_bare_period_err_p99_ms_200hz"] = pct(floor, 99)
    figures["loaded_watchdog_trips"] = len(r["trips"])
    # The same beside the same two processes, with `--realtime` (SCHED_FIFO for the loop and its ZeroMQ
    # I/O threads, the heartbeats' process as `serve --realtime`), the bare loop likewise.
    floor = bare(200.0, min(10.0, args.loaded_seconds), competitors=2, pacing=pacing, realtime=True)
    r = paced(200.0, args.loaded_seconds, competitors=2, pacing=pacing, world_mode=args.world, realtime=True)
    ratio = report_paced(r, floor, f"paced 200 Hz beside 2 CPU-bound processes, --realtime, {args.loaded_seconds:g} s")
    figures["loaded_realtime_jitter_p99_ratio_200hz"] = ratio
    figures["loaded_realtime_period_err_p99_ms_200hz"] = pct(r["jitter"], 99)
    figures["loaded_realtime_watchdog_trips"] = len(r["trips"])
    for speed in args.speeds:
        r = paced(200.0, 10.0, pacing=pacing, world_mode=args.world, speed=speed)
        key = f"speed{speed:g}"
        print(f"\npaced 200 Hz at --speed {speed:g}, 10 simulated s: {r['ticks']} ticks, {r['overruns']} overruns "
              f"({r['overruns'] / max(1, r['ticks']):.1%}), {r['tasks_done']} tasks, {len(r['trips'])} trips"
              f"{': ' + ' | '.join(t[:100] for t in r['trips'][:2]) if r['trips'] else ''}")
        print(fmt("compute per tick (us)", r["compute_us"], "us"))
        world_cpu = f", the world's process {r['world_cpu_frac']:.0%}" if r["world"] == "process" else " (world inline)"
        print(f"  CPU: the gateway's process {r['gateway_cpu_frac']:.0%} of a core{world_cpu}")
        figures[f"overrun_frac_{key}"] = r["overruns"] / max(1, r["ticks"])
        figures[f"trips_{key}"] = len(r["trips"])
    speeds = [unpaced(args.sim_seconds, seed) for seed in range(args.repeats)]
    ideals = [ideal(args.sim_seconds, seed) for seed in range(args.repeats)]
    wall = [s for s, _ in speeds]
    cpu = [c for _, c in speeds]
    iw = [s for s, _ in ideals]
    print(f"\nunpaced, {args.repeats} x {args.sim_seconds:g} simulated s at 200 Hz:")
    print(f"  gateway on the simulated robot: median {statistics.median(wall):.2f}x real time "
          f"(min {min(wall):.2f}, max {max(wall):.2f}); per CPU second {statistics.median(cpu):.2f}x")
    print(f"  baseline, ideal-driver co-simulation: median {statistics.median(iw):.2f}x real time "
          f"(min {min(iw):.2f}, max {max(iw):.2f})")
    print(f"  the real drivers and wire protocols cost {statistics.median(iw) / statistics.median(wall):.2f}x")
    figures["unpaced_real_time_factor"] = statistics.median(wall)
    figures["unpaced_cpu_time_factor"] = statistics.median(cpu)
    figures["cosim_real_time_factor"] = statistics.median(iw)
    if args.realtime_runs:
        w, c = unpaced(args.sim_seconds, 0, realtime=True)
        print(f"  the same with --realtime (SCHED_FIFO): {w:.2f}x real time, per CPU second {c:.2f}x")
        figures["realtime_unpaced_real_time_factor"] = w
    figures["load_average_1min_end"] = os.getloadavg()[0]
    if args.json is not None:
        args.json.write_text(json.dumps({k: round(float(v), 6) for k, v in figures.items()}, indent=2) + "\n")
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
