"""The safety supervisor alone: its table, its guards, its caps and its latch (no I/O)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from gateway.kinematics.frames import Twist2D
from gateway.supervisor import (
    OPERATOR_COMMANDS,
    TRANSITIONS,
    ActuatorCommand,
    AxisHealth,
    Event,
    FaultCode,
    Health,
    Readiness,
    State,
    Supervisor,
    SupervisorLimits,
    transition_table_markdown,
)

MS = 1_000_000
T0 = 10_000 * MS
READY = Readiness(condition_set=True, zeroed=True)
AXES = ("fl_wheel", "fl_steer", "fr_wheel", "fr_steer")


def healthy(now: int, **changes) -> Health:
    """Every source fresh, every axis in closed loop, nothing wrong."""
    base = Health(
        server_heartbeat_ns=now - 10 * MS,
        pose_stamps_ns={"base": now - 2 * MS, "end_effector": now - 2 * MS},
        axes=tuple(AxisHealth(n, 0, "", True, now - 20 * MS) for n in AXES),
        base_speed_mps=0.0,
        human_force_n=(5.0, 0.0, -50.0),
        force_stamp_ns=now - 1 * MS,
        chamber_pressures_kpa=((100.0, 100.0, 100.0, 100.0),),
        pressure_stamp_ns=now - 3 * MS,
    )
    return dataclasses.replace(base, **changes)


def move(vx: float, vy: float = 0.0, wz: float = 0.0, p: float = 100.0) -> ActuatorCommand:
    return ActuatorCommand(Twist2D(vx, vy, wz), ((p, p, p, p),))


def running(limits: SupervisorLimits | None = None) -> tuple[Supervisor, int]:
    sup = Supervisor(limits)
    assert sup.request(Event.ARM, T0, healthy(T0), READY).ok
    d = sup.step(move(0.0), healthy(T0), T0)
    assert d.state is State.RUNNING, d.stop_reasons
    return sup, T0


def drive(sup: Supervisor, t: int, vx: float, ticks: int, dt: int = 5 * MS, **health) -> tuple[int, list]:
    out = []
    for _ in range(ticks):
        t += dt
        out.append(sup.step(move(vx), healthy(t, **health), t))
    return t, out


# -- the table -------------------------------------------------------------------------

def test_every_state_answers_faults_and_only_clear_estop_leaves_estop():
    for state in State:
        assert Event.FAULT in TRANSITIONS[state]
        if state in (State.ARMED, State.RUNNING):
            assert TRANSITIONS[state][Event.FAULT] is State.ESTOP
    assert [e for e, s in TRANSITIONS[State.ESTOP].items() if s is not State.ESTOP] == [Event.CLEAR_ESTOP]
    assert TRANSITIONS[State.ESTOP][Event.CLEAR_ESTOP] is State.DISARMED
    # RUNNING is reachable only from ARMED, by the drives reporting ready
    into_running = [(s, e) for s, row in TRANSITIONS.items() for e, t in row.items() if t is State.RUNNING and s is not t]
    assert into_running == [(State.ARMED, Event.DRIVES_READY)]


@pytest.mark.parametrize("state,event", [(s, e) for s in State for e in OPERATOR_COMMANDS if e not in TRANSITIONS[s]])
def test_events_missing_from_the_table_are_refused_with_the_state_named(state, event):
    sup = Supervisor()
    sup.state = state
    v = sup.request(event, T0, healthy(T0), READY)
    assert not v.ok and sup.state is state
    assert f"{event.value} is not allowed in {state.value}" in v.reason


def test_internal_events_cannot_be_sent_as_commands():
    sup = Supervisor()
    v = sup.request(Event.DRIVES_READY, T0, healthy(T0), READY)
    assert not v.ok and "not an operator command" in v.reason and sup.state is State.DISARMED


def test_docs_hold_the_table_the_code_runs():
    doc = Path(__file__).resolve().parents[1] / "docs" / "gateway.md"
    assert transition_table_markdown() in doc.read_text(encoding="utf-8")


# -- arming ----------------------------------------------------------------------------

def test_arm_needs_condition_zero_and_no_fault():
    sup = Supervisor()
    v = sup.request(Event.ARM, T0, healthy(T0), Readiness(condition_set=False, zeroed=True))
    assert not v.ok and "no condition set" in v.reason
    v = sup.request(Event.ARM, T0, healthy(T0), Readiness(condition_set=True, zeroed=False))
    assert not v.ok and "zero" in v.reason
    v = sup.request(Event.ARM, T0, healthy(T0, server_heartbeat_ns=None), READY)
    assert not v.ok and "deadman" in v.reason and sup.state is State.DISARMED
    v = sup.request(Event.ARM, T0, healthy(T0), READY)
    assert v.ok and sup.state is State.ARMED and v.transition.source is State.DISARMED


def test_armed_sends_zero_until_every_axis_is_in_closed_loop_then_runs():
    sup = Supervisor()
    sup.request(Event.ARM, T0, healthy(T0), READY)
    waiting = tuple(dataclasses.replace(a, closed_loop=i != 2) for i, a in enumerate(healthy(T0).axes))
    d = sup.step(move(0.3), healthy(T0 + 5 * MS, axes=waiting), T0 + 5 * MS)
    assert d.state is State.ARMED and d.command.twist == Twist2D() and d.drives_enabled
    assert any("waiting" in r for r in d.stop_reasons)
    d = sup.step(move(0.3), healthy(T0 + 10 * MS), T0 + 10 * MS)
    assert d.state is State.RUNNING and d.transitions[0].event is Event.DRIVES_READY
    assert d.command.twist.v_x > 0


def test_armed_that_never_reaches_closed_loop_latches_estop():
    sup = Supervisor()
    sup.request(Event.ARM, T0, healthy(T0), READY)
    t = T0 + int(2.0 * 1e9)
    idle = tuple(dataclasses.replace(a, closed_loop=False) for a in healthy(t).axes)
    assert sup.step(move(0.0), healthy(t, axes=idle), t).state is State.ARMED
    d = sup.step(move(0.0), healthy(t + MS, axes=idle), t + MS)
    assert d.state is State.ESTOP and d.faults[0].code is FaultCode.DRIVES_TIMEOUT


def test_repeated_arm_and_estop_are_accepted_without_effect():
    sup, t = running()
    assert sup.request(Event.ARM, t, healthy(t), READY).ok and sup.state is State.RUNNING
    assert sup.request(Event.ESTOP, t, healthy(t), READY, reason="operator button").ok
    assert sup.request(Event.ESTOP, t, healthy(t), READY).ok and sup.state is State.ESTOP


# -- caps ------------------------------------------------------------------------------

def test_speed_cap_keeps_the_direction_of_a_rectangular_diagonal():
    sup, t = running(SupervisorLimits(a_max_mps2=1000.0))
    d = sup.step(move(0.5, 0.5), healthy(t + 5 * MS), t + 5 * MS)
    assert math.isclose(d.command.twist.speed(), 0.5) and math.isclose(d.command.twist.v_x, d.command.twist.v_y)
    assert "speed" in d.limited


def test_acceleration_cap_ramps_the_twist():
    sup, t = running()
    t, out = drive(sup, t, 0.4, ticks=3)
    assert [round(d.command.twist.v_x, 6) for d in out] == [0.005, 0.01, 0.015]
    assert all("accel" in d.limited for d in out)
    t, out = drive(sup, t, 0.4, ticks=200)
    assert out[-1].command.twist.v_x == pytest.approx(0.4) and not out[-1].limited


def test_rotation_is_capped_too():
    sup, t = running(SupervisorLimits(alpha_max_rps2=1000.0))
    d = sup.step(move(0.0, 0.0, wz=3.0), healthy(t + 5 * MS), t + 5 * MS)
    assert d.command.twist.omega == pytest.approx(0.5) and "omega" in d.limited


def test_non_finite_candidate_sends_zero():
    sup, t = running()
    d = sup.step(move(math.nan), healthy(t + 5 * MS), t + 5 * MS)
    assert d.command.twist == Twist2D() and "non_finite" in d.limited


def test_pressures_are_clamped_in_every_state_and_held_in_estop():
    sup, t = running()
    d = sup.step(ActuatorCommand(Twist2D(), ((250.0, -5.0, 120.0, math.nan),)), healthy(t + MS), t + MS)
    assert d.command.pressures_kpa == ((200.0, 0.0, 120.0, 0.0),) and "pressure" in d.limited
    d = sup.step(ActuatorCommand(Twist2D(), ((100.0,) * 4, (100.0, math.nan, 100.0, 100.0))), healthy(t + MS), t + MS)
    assert d.command.pressures_kpa == ((100.0,) * 4, (100.0, 0.0, 100.0, 100.0)) and "pressure" in d.limited  # a NaN alone
    d = sup.step(ActuatorCommand(Twist2D(), ((0.0, 200.0, 100.0, 100.0),)), healthy(t + MS), t + MS)
    assert d.command.pressures_kpa == ((0.0, 200.0, 100.0, 100.0),) and "pressure" not in d.limited  # the limits pass
    sup.step(move(0.0, p=150.0), healthy(t + 2 * MS), t + 2 * MS)
    sup.request(Event.ESTOP, t + 3 * MS, healthy(t + 3 * MS), READY)
    d = sup.step(move(0.0, p=20.0), healthy(t + 4 * MS), t + 4 * MS)
    assert d.command.pressures_kpa == ((150.0,) * 4,)


# -- stops -----------------------------------------------------------------------------

def test_deadman_stops_on_the_first_tick_past_the_timeout():
    sup, t = running(SupervisorLimits(a_max_mps2=1000.0))
    hb = t
    timeout = int(sup.limits.deadman_timeout_s * 1e9)
    d = sup.step(move(0.3), healthy(hb + timeout, server_heartbeat_ns=hb), hb + timeout)
    assert d.state is State.RUNNING and d.command.twist.v_x == pytest.approx(0.3)
    d = sup.step(move(0.3), healthy(hb + timeout + 1, server_heartbeat_ns=hb), hb + timeout + 1)
    assert d.state is State.ESTOP and d.command.twist == Twist2D()
    assert d.faults[0].code is FaultCode.DEADMAN and "0.200 s" in d.stop_reasons[0]
    assert d.transitions[0].source is State.RUNNING and d.transitions[0].target is State.ESTOP


def test_stated_deadline_is_the_timeout_plus_one_tick():
    lim = SupervisorLimits()
    assert lim.deadman_deadline_s(200.0) == pytest.approx(0.205)
    assert lim.deadman_deadline_s(200.0) <= 0.250


@pytest.mark.parametrize("change,code", [
    (dict(pose_stamps_ns={"base": T0, "end_effector": None}), FaultCode.STALE_POSE),
    (dict(axes=(AxisHealth("fl_wheel", 0x800, "WATCHDOG_TIMER_EXPIRED", False, T0),)), FaultCode.ODRIVE_ERROR),
    (dict(axes=(AxisHealth("fl_wheel", 0, "", True, T0 - 10**9),)), FaultCode.ODRIVE_HEARTBEAT),
    (dict(axes=(AxisHealth("fl_wheel", 0, "", False, None),)), FaultCode.ODRIVE_HEARTBEAT),
    (dict(can_errors=("bus-off: send failed",)), FaultCode.CAN_BUS),
    (dict(driver_faults=("netft: socket closed",)), FaultCode.DRIVER),
    (dict(base_speed_mps=0.9), FaultCode.LIMIT_SPEED),
    (dict(human_force_n=(70.0, 60.0, -50.0)), FaultCode.LIMIT_FORCE),
    (dict(force_stamp_ns=None), FaultCode.STALE_FORCE),
    (dict(chamber_pressures_kpa=((100.0, 260.0, 100.0, 100.0),)), FaultCode.LIMIT_PRESSURE),
    (dict(pressure_stamp_ns=T0 - 10**9), FaultCode.STALE_PRESSURE),
])
def test_each_fault_stops_the_base_and_says_why(change, code):
    sup, t = running(SupervisorLimits(a_max_mps2=1000.0))
    t, _ = drive(sup, t, 0.3, ticks=2)
    now = T0 + 20 * MS
    d = sup.step(move(0.3), dataclasses.replace(healthy(now), **change), now)
    assert d.state is State.ESTOP and d.command.twist == Twist2D()
    assert code in {f.code for f in d.faults}
    assert any(r.startswith(code.value + ":") for r in d.stop_reasons)


def test_odrive_error_text_and_hex_reach_the_reason():
    sup, t = running()
    axes = (AxisHealth("rr_steer", 0x4000, "ESTOP_REQUESTED", False, t),)
    d = sup.step(move(0.1), healthy(t + MS, axes=axes), t + MS)
    assert "odrive_error: axis rr_steer error 0x4000 (ESTOP_REQUESTED)" in d.stop_reasons


def test_an_axis_leaving_closed_loop_while_running_is_a_fault():
    sup, t = running()
    axes = tuple(dataclasses.replace(a, closed_loop=a.name != "fr_wheel") for a in healthy(t).axes)
    d = sup.step(move(0.1), healthy(t + MS, axes=axes), t + MS)
    assert d.state is State.ESTOP and d.faults[0].code is FaultCode.ODRIVE_STATE


def test_faults_while_disarmed_block_arming_but_do_not_latch():
    sup = Supervisor()
    d = sup.step(move(0.3), healthy(T0, server_heartbeat_ns=None), T0)
    assert d.state is State.DISARMED and d.command.twist == Twist2D()
    assert d.stop_reasons[0] == "disarmed" and "deadman" in d.stop_reasons[1]


# -- the latch -------------------------------------------------------------------------

def test_estop_is_latched_until_the_operator_clears_it():
    sup, t = running()
    d = sup.step(move(0.3), healthy(t + MS, human_force_n=(120.0, 0.0, 0.0)), t + MS)
    assert d.state is State.ESTOP
    t += 2 * MS
    for _ in range(50):  # the fault is gone, the latch stays
        t += 5 * MS
        d = sup.step(move(0.3), healthy(t), t)
        assert d.state is State.ESTOP and d.command.twist == Twist2D()
        assert any("limit_force" in r for r in d.stop_reasons)
    for event in (Event.ARM, Event.DISARM):
        assert not sup.request(event, t, healthy(t), READY).ok
    v = sup.request(Event.CLEAR_ESTOP, t, healthy(t), READY)
    assert v.ok and sup.state is State.DISARMED and v.clear_axis_errors
    d = sup.step(move(0.3), healthy(t + MS), t + MS)
    assert d.state is State.DISARMED and d.command.twist == Twist2D() and "limit_force" not in " ".join(d.stop_reasons)


def test_clear_estop_is_refused_while_a_fault_is_active_or_the_base_moves():
    sup, t = running()
    sup.step(move(0.0), healthy(t + MS, server_heartbeat_ns=None), t + MS)
    v = sup.request(Event.CLEAR_ESTOP, t + 2 * MS, healthy(t + 2 * MS, pose_stamps_ns={"base": None}), READY)
    assert not v.ok and "stale_pose" in v.reason and sup.state is State.ESTOP
    v = sup.request(Event.CLEAR_ESTOP, t + 2 * MS, healthy(t + 2 * MS, base_speed_mps=0.2), READY)
    assert not v.ok and "moving (0.20 m/s)" in v.reason
    error = (AxisHealth("fl_wheel", 0x4000, "ESTOP_REQUESTED", False, t),)
    v = sup.request(Event.CLEAR_ESTOP, t + 2 * MS, healthy(t + 2 * MS, axes=error), READY)
    assert v.ok and v.clear_axis_errors and sup.state is State.DISARMED


# -- commands that must not happen while the base moves ---------------------------------

def test_set_condition_and_zero_are_refused_while_moving():
    sup, t = running(SupervisorLimits(a_max_mps2=1000.0))
    t, _ = drive(sup, t, 0.2, ticks=1)
    for event in (Event.SET_CONDITION, Event.ZERO):
        v = sup.request(event, t, healthy(t), READY)  # measured still 0, but commanded 0.2
        assert not v.ok and "base is moving (0.20 m/s)" in v.reason
    t, _ = drive(sup, t, 0.0, ticks=1)
    v = sup.request(Event.SET_CONDITION, t, healthy(t, base_speed_mps=0.15), READY)
    assert not v.ok and "0.15 m/s" in v.reason
    assert sup.request(Event.SET_CONDITION, t, healthy(t), READY).ok
    assert sup.state is State.RUNNING


def test_zero_needs_fresh_trackers():
    sup = Supervisor()
    v = sup.request(Event.ZERO, T0, healthy(T0, pose_stamps_ns={"base": T0, "end_effector": T0 - 10**9}), READY)
    assert not v.ok and "end_effector" in v.reason
    assert sup.request(Event.ZERO, T0, healthy(T0), READY).ok


def test_mrac_settle_is_refused_in_estop_and_with_faults_freeze_always_allowed():
    sup = Supervisor()
    v = sup.request(Event.MRAC_SETTLE, T0, healthy(T0, pressure_stamp_ns=None), READY)
    assert not v.ok and "stale_pressure" in v.reason
    assert sup.request(Event.MRAC_SETTLE, T0, healthy(T0), READY).ok
    sup.request(Event.ESTOP, T0, healthy(T0), READY)
    assert not sup.request(Event.MRAC_SETTLE, T0, healthy(T0), READY).ok
    assert sup.request(Event.MRAC_FREEZE, T0, healthy(T0), READY).ok


# -- drives ------------------------------------------------------------------------------

def test_drives_brake_in_closed_loop_after_a_stop_then_go_idle():
    sup, t = running()
    sup.request(Event.DISARM, t, healthy(t), READY)
    d = sup.step(move(0.3), healthy(t + MS, base_speed_mps=0.3), t + MS)
    assert d.state is State.DISARMED and d.command.twist == Twist2D() and d.drives_enabled
    d = sup.step(move(0.3), healthy(t + 300 * MS, base_speed_mps=0.01), t + 300 * MS)
    assert not d.drives_enabled
    sup2, t2 = running()
    sup2.request(Event.ESTOP, t2, healthy(t2), READY)
    assert sup2.step(move(0.0), healthy(t2 + MS, base_speed_mps=None), t2 + MS).drives_enabled
    assert not sup2.step(move(0.0), healthy(t2 + 2010 * MS, base_speed_mps=None), t2 + 2010 * MS).drives_enabled


def test_limits_from_a_mapping_name_bad_fields():
    assert SupervisorLimits.from_mapping({"v_max_mps": 0.4}).v_max_mps == 0.4
    with pytest.raises(ValueError, match=r"robot.yaml:supervisor: unknown field\(s\) \['vmax'\]"):
        SupervisorLimits.from_mapping({"vmax": 0.4}, where="robot.yaml:supervisor")
    with pytest.raises(ValueError, match="robot.yaml:supervisor.v_max_mps"):
        SupervisorLimits.from_mapping({"v_max_mps": -1}, where="robot.yaml:supervisor")


def test_an_expired_watchdog_on_an_idle_axis_does_not_block_arming_but_stops_a_running_base():
    expired = (AxisHealth("fl_wheel", 0x800, "WATCHDOG_TIMER_EXPIRED", False, T0, watchdog_only=True),)
    sup = Supervisor()
    assert sup.request(Event.ARM, T0, healthy(T0, axes=expired), READY).ok  # the driver clears it on enable
    assert sup.step(move(0.0), healthy(T0 + MS, axes=expired), T0 + MS).state is State.ARMED
    other = (AxisHealth("fl_wheel", 0x840, "MOTOR_FAILED|WATCHDOG_TIMER_EXPIRED", False, T0),)
    assert not Supervisor().request(Event.ARM, T0, healthy(T0, axes=other), READY).ok
    run, t = running()
    d = run.step(move(0.1), healthy(t + MS, axes=expired), t + MS)
    assert d.state is State.ESTOP and d.faults[0].code is FaultCode.ODRIVE_ERROR


def test_a_held_fault_latches_one_reason_per_code_not_one_per_tick():
    """The deadman's detail (the silence's age) changes every tick: still one latched reason, no self-transitions."""
    sup, t = running()
    last_hb = t
    transitions = []
    for k in range(1, 200):  # one second of ticks with the server silent
        now = t + k * 5 * MS
        d = sup.step(move(0.0), healthy(now, server_heartbeat_ns=last_hb), now)
        transitions += d.transitions
    assert d.state is State.ESTOP
    assert [(x.source, x.target) for x in transitions] == [(State.RUNNING, State.ESTOP)]
    assert [r.split(":")[0] for r in sup.latched] == ["deadman"]
    assert sum(r.startswith("deadman") for r in d.stop_reasons) <= 2  # the latched one and the live one
    later = t + 205 * 5 * MS
    d = sup.step(move(0.0), healthy(later, server_heartbeat_ns=last_hb, human_force_n=(500.0, 0.0, 0.0)), later)
    assert [x.source for x in d.transitions] == [State.ESTOP]  # a new kind of fault is a transition of its own
    assert [r.split(":")[0] for r in sup.latched] == ["deadman", "limit_force"]
