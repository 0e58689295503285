"""The gateway's own tick: its compute per tick, phase by phase, on the simulated robot.

Run: .venv/bin/python bench/tick.py [--sim-seconds 20] [--repeats 3] [--rate 200]

Each repetition runs the unpaced gateway (simulated clock, the real drivers and wire protocols,
the scripted operator arming and running tasks so the base moves and MRAC adapts) and records
``TickResult.compute_ns`` of every tick (and the thread's CPU time in it, which a busy machine's
preemptions do not inflate), split by what it spends in: reading each driver, the
estimate, the health record, the controllers, the supervisor, writing the motors and the
pressures, and the gateway_state message (built here after every tick, as a command port would
every ``rate/state_rate`` ticks; its time is reported apart, not inside compute_ns). The
simulated devices a driver catches up to now inside its read (lockstep sim only; real devices
talk on their own) are timed apart and shown as "sim catch-up in reads".

Baseline, in the same run and interleaved with the ticks: a fixed pure-Python workload
(``reference``, a 3x3 rotation product and a quaternion normalisation in floats) whose cost
tracks how fast this interpreter runs right now, so "tick / reference" compares runs on a busy
and a quiet machine. Prints median and spread (p10-p90) over ticks in RUNNING, the median over
repetitions, the ratio to the baseline and the fraction of a 200 Hz and a 500 Hz period.

``--hot`` instead replays each phase on one RUNNING tick's inputs (warm, no garbage collection,
min over repeats): the code's own cost, for comparing changes on a busy machine.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from gateway.drivers.config import load_hardware_config  # noqa: E402
from gateway.loop import GatewayLoop, LoopConfig, SimClock, TickResult, run  # noqa: E402
from gateway.sim.backend import build_sim  # noqa: E402
from gateway.sim.operator import OperatorPlan, SimOperator, parse_tasks  # noqa: E402

HW = load_hardware_config()
CONDITION = {"name": "bench", "stiffness_preset": "medium", "reference_point": "cmo_centre", "k_p": 1.0,
             "deadband_shape": "circular", "deadband_m": 0.05, "v_max_mps": 0.5}
TASKS = parse_tasks(["t_x+", "t_xy--", "t_xy-+", "t_xy++", "t_xy+-", "t_x-", "t_y+", "t_y-"])


def reference() -> float:
    """The machine-speed baseline: small float math in plain Python, as a tick is made of."""
    x, y, z, w = 0.1, 0.2, 0.3, 0.9
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    r = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    acc = 0.0
    for i in range(3):
        for j in range(3):
            acc += r[i][0] * r[0][j] + r[i][1] * r[1][j] + r[i][2] * r[2][j]
    return acc


def _time_reference(n: int = 20) -> int:
    t0 = time.perf_counter_ns()
    for _ in range(n):
        reference()
    return (time.perf_counter_ns() - t0) // n


class PhaseTimer:
    """Wraps bound methods so each call's time adds to a named bucket for the current tick."""

    def __init__(self) -> None:
        self.current: dict[str, int] = defaultdict(int)
        self.in_tick = False

    def wrap(self, owner: Any, attr: str, name: str, *, only_in_tick: bool = False) -> None:
        fn: Callable[..., Any] = getattr(owner, attr)
        current = self.current

        def timed(*args: Any, **kwargs: Any) -> Any:
            if only_in_tick and not self.in_tick:
                return fn(*args, **kwargs)
            t0 = time.perf_counter_ns()
            try:
                return fn(*args, **kwargs)
            finally:
                current[name] += time.perf_counter_ns() - t0

        setattr(owner, attr, timed)


def one_run(sim_seconds: float, rate: float, seed: int) -> dict[str, Any]:
    clock = SimClock()
    cfg = LoopConfig(rate_hz=rate, swerve=HW.swerve)
    holder: dict[str, SimOperator] = {}
    devices, wiring, world = build_sim(HW, cfg, clock, goal_source=lambda t: holder["op"].goal(t), seed=seed)
    loop = GatewayLoop(devices, wiring, cfg)
    op = SimOperator(loop, world, OperatorPlan(condition=CONDITION, tasks=TASKS, pause_s=1.0))
    holder["op"] = op
    world.on_step.append(op)
    loop.connect()

    timer = PhaseTimer()
    d = devices
    timer.wrap(loop, "_read", "read (all drivers)")
    timer.wrap(loop, "_write", "write (kinematics + drivers)")
    timer.wrap(d.motors, "read", "read motors (CAN)")
    timer.wrap(d.pressure, "read", "read pressure (MAVLink)")
    timer.wrap(d.poses, "read", "read poses")
    for name, sensor in d.force.items():
        timer.wrap(sensor, "read", "read F/T (RDT x3)")
    timer.wrap(loop, "_estimate_from", "estimate")
    timer.wrap(loop, "_health_from", "health")
    timer.wrap(loop, "_control", "controllers")
    timer.wrap(loop.supervisor, "step", "supervisor")
    timer.wrap(d.motors, "write", "write motors (CAN)")
    timer.wrap(d.pressure, "write", "write pressure (MAVLink)")
    sims = [d.motors.simulator, d.pressure.simulator, *(s.simulator for s in d.force.values())]
    for sim in sims:
        timer.wrap(sim, "step_to", "sim catch-up in reads", only_in_tick=True)

    # The tick's compute: timed from the world's step to the tick's end via the in_tick flag.
    tick = loop.tick

    cpu = {"start": 0}

    def timed_tick(now_ns: int, dt: float) -> TickResult:
        timer.in_tick = True
        cpu["start"] = time.thread_time_ns()
        try:
            return tick(now_ns, dt)
        finally:
            timer.in_tick = False

    loop.tick = timed_tick  # type: ignore[method-assign]
    rows: list[tuple[int, int, int, int, dict[str, int]]] = []  # (compute, cpu, state_payload, reference, phases)

    def listener(r: TickResult) -> None:  # runs at the end of the tick, after compute_ns was taken
        cpu_ns = time.thread_time_ns() - cpu["start"]
        t0 = time.perf_counter_ns()
        loop.state_payload(r.decision, r.estimate, r.health, r.t_ns, r.setpoints)
        payload_ns = time.perf_counter_ns() - t0
        if r.decision.state.value == "RUNNING":
            rows.append((r.compute_ns, cpu_ns, payload_ns, _time_reference(), dict(timer.current)))
        timer.current.clear()

    loop.listeners.append(listener)
    try:
        run(loop, clock, world=world, duration_s=sim_seconds)
    finally:
        loop.close()
        world.close()
    if not rows:
        raise RuntimeError("no tick reached RUNNING: the scripted operator did not arm")
    keys = {k for *_, ph in rows for k in ph}
    phases = {k: [ph.get(k, 0) for *_, ph in rows] for k in keys}
    return {
        "ticks": len(rows),
        "compute_us": np.array([row[0] for row in rows]) / 1e3,
        "cpu_us": np.array([row[1] for row in rows]) / 1e3,
        "state_payload_us": np.array([row[2] for row in rows]) / 1e3,
        "reference_us": np.array([row[3] for row in rows]) / 1e3,
        "phases_us": {k: np.array(v) / 1e3 for k, v in phases.items()},
    }


def hot_phases(rate: float, number: int = 300, repeat: int = 15) -> dict[str, float]:
    """Each pure phase replayed on one RUNNING tick's inputs: min over repeats of the mean per call (us).

    Warm caches and no garbage collection (timeit's), so the figure is the code's own cost, which
    a busy machine inflates far less than a live tick's; the drivers' rows include their devices'
    lockstep catch-up (none: the clock stands still) and, for the motors' write, eight CAN frames.
    """
    import timeit

    clock = SimClock()
    cfg = LoopConfig(rate_hz=rate, swerve=HW.swerve)
    holder: dict[str, SimOperator] = {}
    devices, wiring, world = build_sim(HW, cfg, clock, goal_source=lambda t: holder["op"].goal(t), seed=0)
    loop = GatewayLoop(devices, wiring, cfg)
    op = SimOperator(loop, world, OperatorPlan(condition=CONDITION, tasks=TASKS[:1], pause_s=1.0))
    holder["op"] = op
    world.on_step.append(op)
    loop.connect()
    try:
        run(loop, clock, world=world, duration_s=5.0)  # armed and driving by now
        if loop.supervisor.state.value != "RUNNING":
            raise RuntimeError(f"the replayed tick is not RUNNING ({loop.supervisor.state.value})")
        now, dt = clock.now_ns(), 1.0 / rate
        snap = loop._read()
        est = loop._estimate_from(snap)
        health = loop._health_from(snap, est, now)
        cand = loop._control(est, dt)
        dec = loop.supervisor.step(cand, health, now)
        setpoints = dict(loop._write(dec, est, dt))
        motors = devices.motors

        def write_motors() -> None:
            motors._next_send_ns = 0  # due every call: the eight frames go out each time
            motors.write(setpoints)

        phases: dict[str, Callable[[], object]] = {
            "estimate": lambda: loop._estimate_from(snap),
            "health": lambda: loop._health_from(snap, est, now),
            "controllers": lambda: loop._control(est, dt),
            "supervisor": lambda: loop.supervisor.step(cand, health, now),
            "swerve step": lambda: loop.swerve.step(dec.command.twist, dt),
            "state payload": lambda: loop.state_payload(dec, est, health, now, setpoints),
            "read motors (CAN)": motors.read,
            "write motors (CAN, 8 frames)": write_motors,
            "read pressure (MAVLink)": devices.pressure.read,
            "read poses": devices.poses.read,
            "read F/T (one sensor)": next(iter(devices.force.values())).read,
            "reference workload": reference,
        }
        return {k: min(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6 for k, fn in phases.items()}
    finally:
        loop.close()
        world.close()


def spread(values: np.ndarray) -> str:
    p10, p50, p90 = np.percentile(values, [10, 50, 90])
    return f"p50 {p50:8.1f}  (p10 {p10:7.1f} .. p90 {p90:7.1f})"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-seconds", type=float, default=20.0, help="simulated seconds per repetition")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rate", type=float, default=200.0, help="loop rate (the tick's dt and the drivers' schedule)")
    ap.add_argument("--json", type=Path, help="also write the medians here")
    ap.add_argument("--hot", action="store_true", help="only each phase replayed on one tick's inputs (robust on a busy machine)")
    args = ap.parse_args()
    if args.hot:
        costs = hot_phases(args.rate)
        print("each phase replayed on one RUNNING tick's inputs, warm, no GC (min over repeats, us per call):")
        for k, v in costs.items():
            print(f"  {k:30s} {v:8.2f}")
        if args.json:
            args.json.write_text(json.dumps(costs, indent=2) + "\n")
        return 0
    runs = [one_run(args.sim_seconds, args.rate, seed) for seed in range(args.repeats)]
    p50 = lambda key: statistics.median(float(np.median(r[key])) for r in runs)  # noqa: E731
    compute, ref = p50("compute_us"), p50("reference_us")
    print(f"gateway tick at {args.rate:g} Hz, unpaced sim, {args.repeats} x {args.sim_seconds:g} simulated s, "
          f"RUNNING ticks only ({sum(r['ticks'] for r in runs)}):")
    for i, r in enumerate(runs):
        print(f"  run {i}: compute (us)  {spread(r['compute_us'])};  thread CPU (us) {spread(r['cpu_us'])}")
    print(f"  median over runs: compute p50 {compute:.1f} us = {compute / (1e6 / 200):.1%} of a 200 Hz period, "
          f"{compute / (1e6 / 500):.1%} of a 500 Hz period")
    print(f"  thread CPU time per tick (not counting time the OS gave to others): p50 {p50('cpu_us'):.1f} us")
    print(f"  baseline (reference workload, same run): p50 {ref:.3f} us; tick / reference = {compute / ref:.0f}x")
    print(f"  gateway_state payload (every {max(1, round(args.rate / 100.0))} ticks, not in compute): "
          f"p50 {p50('state_payload_us'):.1f} us")
    names = sorted(runs[0]["phases_us"], key=lambda k: -float(np.median(runs[0]["phases_us"][k])))
    print("  by phase (us, median over runs of each run's p50; the drivers' rows and the sim catch-up nest\n"
          "  inside 'read (all drivers)' and 'write (...)'):")
    for k in names:
        med = statistics.median(float(np.median(r["phases_us"].get(k, np.zeros(1)))) for r in runs)
        print(f"    {k:28s} {med:8.1f}")
    if args.json:
        out = {"compute_p50_us": compute, "cpu_p50_us": p50("cpu_us"), "reference_p50_us": ref, "tick_over_reference": compute / ref,
               "state_payload_p50_us": p50("state_payload_us"),
               "phases_p50_us": {k: statistics.median(float(np.median(r["phases_us"].get(k, np.zeros(1)))) for r in runs)
                                 for k in names}}
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
