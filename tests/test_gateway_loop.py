"""The whole gateway loop on the simulated robot, unpaced: real drivers, simulated clock.

A scripted operator (gateway/sim/operator.py) does what the experiment server does; the
simulated participant walks the CMO to each goal. Results are on the simulated clock and
deterministic for a seed.
"""

from __future__ import annotations

import numpy as np

from gateway.config import LeaderParams
from gateway.drivers.config import load_hardware_config
from gateway.loop import GatewayLoop, LoopConfig, SimClock, run
from gateway.sim.backend import build_sim
from gateway.sim.operator import DEFAULT_TASKS, OperatorPlan, SimOperator, parse_tasks
from gateway.supervisor import State
from task_sets.spec import default_spec

HW = load_hardware_config()


def condition(shape: str) -> dict:
    return {"name": shape, "stiffness_preset": "medium", "reference_point": "cmo_centre", "k_p": 1.0,
            "deadband_shape": shape, "deadband_m": 0.05, "v_max_mps": 0.5}


def run_set(shape: str, tasks, *, leader: LeaderParams | None = None, seed: int = 3):
    clock = SimClock()
    cfg = LoopConfig(swerve=HW.swerve)
    holder = {}
    devices, wiring, world = build_sim(HW, cfg, clock, goal_source=lambda t: holder["op"].goal(t), seed=seed, leader=leader)
    loop = GatewayLoop(devices, wiring, cfg)
    op = SimOperator(loop, world, OperatorPlan(condition=condition(shape), tasks=parse_tasks(tasks), pause_s=1.0))
    holder["op"] = op
    world.on_step.append(op)
    states = []
    loop.listeners.append(lambda r: states.append(r.decision.state))
    try:
        assert not loop.connect()
        run(loop, clock, world=world, duration_s=30.0 + 30.0 * len(tasks), should_stop=lambda: op.done)
        pressures = world.pressure.setpoints()
    finally:
        loop.close()
        world.close()
    assert op.failed is None, op.failed
    return op, states, pressures


def test_a_set_of_eight_tasks_completes_through_the_real_drivers():
    spec = default_spec()
    assert sorted(DEFAULT_TASKS) == sorted(spec.task_names)  # the default set is the paper's eight
    op, states, pressures = run_set("rectangular", DEFAULT_TASKS)
    assert [r.name for r in op.results] == list(DEFAULT_TASKS)
    times = [r.completion_s for r in op.results]
    assert all(t is not None for t in times), times
    assert 4.0 <= float(np.mean(times)) <= 9.0, times  # the paper's human-robot tasks took 5-7 s
    for r in op.results:  # the CMO went (roughly) straight, as the paper's scaled path lengths near 1.2
        assert 0.9 <= r.path_m / np.hypot(*r.offset) <= 1.6, r
    assert State.ESTOP not in states  # no stop on the way: nothing tripped the supervisor
    assert all(0.0 <= p <= 200_000.0 for joint in pressures for p in joint)  # MRAC pressures reached the boards
    assert any(abs(p - 100_000.0) > 1.0 for joint in pressures for p in joint)  # and were not just the bias


def test_rectangular_deadband_makes_diagonal_tasks_slower_than_circular():
    """The paper's discussion: a diagonal push must pass sqrt(2) delta_db per axis before the base moves."""
    steady = LeaderParams(noise_n=0.0, duration_sd=0.0, reaction_s=(0.35, 0.0))  # the same participant each time
    tasks = ("t_xy++", "t_xy--", "t_x+", "t_x-")
    times = {}
    for shape in ("rectangular", "circular"):
        op, states, _ = run_set(shape, tasks, leader=steady)
        assert State.ESTOP not in states
        times[shape] = {r.name: r.completion_s for r in op.results}
    rect, circ = times["rectangular"], times["circular"]
    diagonal = (rect["t_xy++"] + rect["t_xy--"]) - (circ["t_xy++"] + circ["t_xy--"])
    straight = abs((rect["t_x+"] + rect["t_x-"]) - (circ["t_x+"] + circ["t_x-"]))
    assert diagonal > 0.0, times
    assert diagonal > 2 * straight, times  # the shape matters on the diagonal, hardly along an axis


def test_the_pacer_serves_every_device_descriptor_while_it_waits():
    """CAN and UDP arrive in the loop's one poller: the frames a device sent while the loop waits are
    taken in the wait itself (decoded and stamped), before any tick reads the driver."""
    import time

    from gateway.loop import Pacer, RealClock

    clock = RealClock()
    cfg = LoopConfig(swerve=HW.swerve)
    devices, wiring, world = build_sim(HW, cfg, clock, goal_source=lambda t: None)
    loop = GatewayLoop(devices, wiring, cfg)
    pacer = Pacer(clock, 5_000_000)
    try:
        assert not loop.connect()
        fds = pacer.watch(loop.pollables())
        assert len(fds) == 1 + 1 + len(devices.force)  # the CAN channel, the pressure link, each F/T box
        motors, pressure = devices.motors, devices.pressure
        before = (motors._rx, pressure.codec.stats.received, [s._tracker.received for s in devices.force.values()])
        time.sleep(0.03)  # longer than every device's period: each has something to send
        world.step(clock.now_ns())
        pacer.wait(0.0)  # no read in between
        after = (motors._rx, pressure.codec.stats.received, [s._tracker.received for s in devices.force.values()])
        assert after[0] > before[0] and after[1] > before[1], (before, after)
        assert all(a > b for a, b in zip(after[2], before[2], strict=True)), (before, after)
        pacer.unwatch(fds)
        assert not pacer.watch(())
    finally:
        loop.close()
        world.close()
