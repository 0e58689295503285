"""The real ODrive driver against simulated nodes, real CAN frames on python-can's virtual bus.

No timing thresholds: every wait is for an event (a frame, a state, a fault) with a
generous timeout, and the assertions are about behaviour.
"""

from __future__ import annotations

import dataclasses
import time
import uuid
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest
import yaml

from gateway.drivers.base import AxisSetpoint, Lifecycle, NotConnectedError
from gateway.drivers.config import DEFAULT_PATH, OdriveConfig, parse_hardware_config
from gateway.drivers.odrive import OdriveAxes, from_message, node_filters, to_message
from gateway.drivers.odrive_sim import OdriveSimulator, SimulatedOdriveAxes
from protocols import odrive_can as oc
from protocols.odrive_can import AxisError, AxisState, CmdId, ControlMode, InputMode

WAIT_S = 10.0


def odrive_config(**overrides: Any) -> OdriveConfig:
    """The shipped configuration with test-friendly (generous) timeouts."""
    data = yaml.safe_load(DEFAULT_PATH.read_text())
    data["odrive"].update(
        {
            "watchdog_timeout_s": 0.5,
            "heartbeat_timeout_s": 1.0,
            "encoder_timeout_s": 0.5,
            "connect_timeout_s": 3.0,
            "enable_timeout_s": 3.0,
        }
    )
    data["odrive"].update(overrides)
    return parse_hardware_config(data).odrive


def wait_for(predicate: Callable[[], Any], *, step: Callable[[], None] | None = None, timeout: float = WAIT_S) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if step is not None:
            step()
        value = predicate()
        if value:
            return value
        time.sleep(0.005)
    raise AssertionError("condition not reached")


@pytest.fixture
def axes() -> Iterator[SimulatedOdriveAxes]:
    driver = SimulatedOdriveAxes(odrive_config())
    try:
        yield driver
    finally:
        driver.close()


def enabled(driver: SimulatedOdriveAxes) -> SimulatedOdriveAxes:
    assert driver.connect().ok
    status = driver.enable()
    assert status.ok, status.faults
    return driver


def codes(reading, source_part: str = "") -> set[str]:
    return {f.code for f in reading.faults if source_part in f.source}


class Sniffer:
    """A second node on the virtual bus that records everything and can send frames."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.frames: list[can.Message] = []

    def pump(self) -> None:
        msg = self.bus.recv(timeout=0.0)
        while msg is not None:
            self.frames.append(msg)
            msg = self.bus.recv(timeout=0.0)

    def host_commands(self, fw: oc.Firmware) -> list[tuple[int, oc.Command]]:
        out = []
        for msg in self.frames:
            command = oc.decode_command(from_message(msg), fw)
            if command is not None:
                out.append((msg.arbitration_id >> 5, command))
        return out

    def close(self) -> None:
        self.bus.shutdown()


@pytest.mark.parametrize("nodes", [list(range(8)), [0, 1, 2, 3, 5], [7, 8], [1, 2, 3, 4, 5, 6], list(range(64)), [63], []])
def test_receive_filters_pass_exactly_the_configured_nodes(nodes: list[int]) -> None:
    filters = node_filters(nodes)
    for can_id in range(oc.STANDARD_ID_MAX + 1):
        passed = any((f["can_id"] ^ can_id) & f["can_mask"] == 0 for f in filters)
        assert passed == (can_id >> oc.CMD_ID_BITS in nodes), hex(can_id)
    assert all(f["extended"] is False for f in filters)
    if nodes == list(range(8)):
        assert filters == [{"can_id": 0, "can_mask": 0x700, "extended": False}]  # one comparison per frame


# ----------------------------------------------------------------------------- bring-up


@pytest.mark.parametrize("firmware", ["0.5.1", "0.5.4", "0.5.6"])
def test_bring_up_sequence(firmware: str) -> None:
    cfg = odrive_config(firmware=firmware)
    fw = cfg.firmware
    driver = SimulatedOdriveAxes(cfg)
    sniffer = Sniffer(driver.channel)
    try:
        assert driver.connect().ok
        assert driver.lifecycle is Lifecycle.CONNECTED
        for state in driver.simulator.snapshot().values():
            assert state.state is AxisState.IDLE  # connect() moves nothing
        status = driver.enable()
        assert status.ok, status.faults
        assert driver.lifecycle is Lifecycle.ENABLED
        sniffer.pump()
        assert all(not m.is_extended_id for m in sniffer.frames)
        commands = sniffer.host_commands(fw)
        for ax in cfg.axes:
            mine = [c for node, c in commands if node == ax.node_id]
            closed = mine.index(oc.SetAxisState(AxisState.CLOSED_LOOP_CONTROL))
            mode = mine.index(oc.SetControllerMode(
                ControlMode.VELOCITY_CONTROL if ax.control == "velocity" else ControlMode.POSITION_CONTROL,
                InputMode.VEL_RAMP if ax.input_mode == "vel_ramp" else InputMode.PASSTHROUGH,
            ))
            assert mode < closed
            before = mine[:mode]
            if ax.control == "velocity":
                assert before[-1] == oc.SetInputVel(0.0, 0.0)  # a zero setpoint right before arming
            else:
                assert isinstance(before[-1], oc.SetInputPos) and before[-1].vel_ff == 0.0
            state = driver.simulator.axis(ax.node_id)
            assert state.state is AxisState.CLOSED_LOOP_CONTROL
            assert state.input_vel == 0.0
        reading = wait_for(lambda: (r := driver.read()).ok and r)
        assert {a.state for a in reading.axes.values()} == {AxisState.CLOSED_LOOP_CONTROL}
    finally:
        driver.close()
        sniffer.close()
    assert driver.lifecycle is Lifecycle.CLOSED
    driver.close()  # safe twice


def test_lifecycle_misuse_is_named() -> None:
    driver = SimulatedOdriveAxes(odrive_config())
    with pytest.raises(NotConnectedError, match="connect"):
        driver.read()
    with pytest.raises(NotConnectedError, match="connect"):
        driver.enable()
    driver.close()


def test_write_before_enable_sends_only_zeros(axes: SimulatedOdriveAxes) -> None:
    assert axes.connect().ok
    result = axes.write({"front_left_wheel": AxisSetpoint(1.0)})
    assert result.commanded["front_left_wheel"] == AxisSetpoint(0.0)
    wait_for(lambda: axes.simulator.axis(0).frames_received > 0)
    sniffed = axes.simulator.axis(0)
    assert sniffed.input_vel == 0.0 and sniffed.state is AxisState.IDLE


def test_missing_node_is_reported_and_blocks_enable() -> None:
    cfg = odrive_config(channel=f"test-missing-{uuid.uuid4().hex[:6]}", interface="virtual", backend="odrive",
                        connect_timeout_s=0.5)
    nodes = [(a.node_id, a.board) for a in cfg.axes if a.node_id != 6]
    with OdriveSimulator(cfg.channel, nodes, watchdog_timeout_s=cfg.watchdog_timeout_s):
        with OdriveAxes(cfg) as driver:
            status = driver.connect()
            assert not status.ok
            assert [(f.code, f.source) for f in status.faults] == [("heartbeat_lost", "rear_right_wheel (node 6)")]
            assert driver.lifecycle is Lifecycle.CONNECTED  # the rest of the bus is readable
            refused = driver.enable()
            assert not refused.ok and {f.code for f in refused.faults} == {"heartbeat_lost"}
            assert driver.lifecycle is Lifecycle.CONNECTED


# ------------------------------------------------------------------------ velocity following


def test_velocity_follows_with_ramp_and_clamp(axes: SimulatedOdriveAxes) -> None:
    enabled(axes)
    seen: list[float] = []

    def drive(vel: float) -> Callable[[], None]:
        def step() -> None:
            axes.write({"front_left_wheel": AxisSetpoint(vel)})
            seen.append(axes.read().axes["front_left_wheel"].vel_estimate)
        return step

    wait_for(lambda: abs(seen[-1] - 1.5) < 1e-6 if seen else False, step=drive(1.5))
    rising = seen[:]
    assert all(b >= a - 1e-9 for a, b in zip(rising, rising[1:])), "the ramp never goes backwards"
    assert any(0.1 < v < 1.4 for v in rising), "velocity ramps (VEL_RAMP) instead of jumping"
    others = axes.read().axes
    assert others["front_right_wheel"].vel_estimate == 0.0  # axes left out are stopped

    result = axes.write({"front_left_wheel": AxisSetpoint(50.0)})
    assert result.commanded["front_left_wheel"].vel == 2.0  # vel_limit clamp
    assert result.clamped == ("front_left_wheel",)
    result = axes.write({"front_left_wheel": AxisSetpoint(float("nan"))})
    assert result.commanded["front_left_wheel"].vel == 0.0
    assert "non_finite_command" in {f.code for f in result.faults}

    seen.clear()
    wait_for(lambda: seen and seen[-1] == 0.0, step=drive(0.0))
    assert any(0.1 < v < 1.4 for v in seen), "stopping ramps down too"


def test_steering_follows_position_and_is_clamped(axes: SimulatedOdriveAxes) -> None:
    enabled(axes)
    step = lambda: axes.write({"rear_left_steer": AxisSetpoint(0.0, 3.0)})  # noqa: E731
    wait_for(lambda: abs(axes.read().axes["rear_left_steer"].pos_estimate - 3.0) < 0.01, step=step)
    result = axes.write({"rear_left_steer": AxisSetpoint(1.0, 40.0)})
    assert result.commanded["rear_left_steer"] == AxisSetpoint(0.0, 11.0)  # pos_max, feed-forward dropped
    held = axes.write({})
    assert held.commanded["rear_left_steer"].pos == 11.0  # left out = hold the last position


def test_rate_limit_keeps_the_bus_budget() -> None:
    manual = {"on": False, "t": 0}
    clock = lambda: manual["t"] if manual["on"] else time.monotonic_ns()  # noqa: E731
    driver = SimulatedOdriveAxes(odrive_config(command_rate_hz=100), clock=clock)
    try:
        assert driver.connect().ok
        manual.update(on=True, t=time.monotonic_ns() + 10**9)
        sent_at = []
        for ms in range(1000):  # a 1 kHz loop for 1 s (fake clock) against a 100 Hz budget
            if driver.write({}).sent:
                sent_at.append(ms)
            manual["t"] += 1_000_000
        assert sent_at[0] == 0
        assert len(sent_at) == 101  # 100 per second on average, plus the first
        gaps = [b - a for a, b in zip(sent_at, sent_at[1:])]
        assert min(gaps) >= 7.5 and max(gaps) <= 10  # a quarter period early at most, never late
    finally:
        driver.close()


# ---------------------------------------------------------------------------- watchdog


def test_watchdog_trips_when_starved_and_enable_recovers(axes: SimulatedOdriveAxes) -> None:
    enabled(axes)
    axes.write({"front_left_wheel": AxisSetpoint(1.0)})
    # Starve: read only (read sends nothing), as if the control loop had hung.
    reading = wait_for(lambda: (r := axes.read()) and len([f for f in r.faults if f.code == "watchdog"]) == 8 and r)
    assert all("WATCHDOG_TIMER_EXPIRED" in f.detail for f in reading.faults if f.code == "watchdog")
    for state in axes.simulator.snapshot().values():
        assert AxisError.WATCHDOG_TIMER_EXPIRED in state.axis_error
        assert state.state is AxisState.IDLE
    assert axes.disable().ok
    status = axes.enable()  # a watchdog-only error is cleared by the bring-up
    assert status.ok, status.faults
    assert wait_for(lambda: axes.read().ok, step=lambda: axes.write({}))


# ------------------------------------------------------------------------------- faults


def test_error_heartbeat_surfaces_as_fault_with_details(axes: SimulatedOdriveAxes) -> None:
    enabled(axes)
    feed = lambda: axes.write({})  # noqa: E731
    axes.simulator.inject_error(2, AxisError.MOTOR_FAILED, oc.MotorError.DRV_FAULT)
    fault = wait_for(
        lambda: next((f for f in axes.read().faults if f.code == "axis_error" and "node 2" in f.source
                      and "DRV_FAULT" in f.detail), None),
        step=feed,
    )
    assert "MOTOR_FAILED" in fault.detail  # axis word from the heartbeat, motor word fetched by RTR
    assert axes.simulator.axis(2).state is AxisState.IDLE
    others = axes.read()
    assert codes(others) == {"axis_error"}  # the other axes carry on in closed loop
    assert axes.disable().ok
    refused = axes.enable()
    assert not refused.ok and {f.code for f in refused.faults} == {"axis_error"}
    assert axes.clear_errors().ok
    wait_for(lambda: axes.read().ok, step=feed)
    assert axes.enable().ok


def test_heartbeat_loss_detected_and_recovered(axes: SimulatedOdriveAxes) -> None:
    assert axes.connect().ok
    feed = lambda: axes.write({})  # noqa: E731
    axes.simulator.set_powered(5, False)
    reading = wait_for(lambda: (r := axes.read()) and "heartbeat_lost" in codes(r, "node 5") and r, step=feed)
    assert codes(reading) == {"heartbeat_lost"}
    assert [f.source for f in reading.faults] == ["rear_left_steer (node 5)"]
    axes.simulator.set_powered(5, True)
    wait_for(lambda: axes.read().ok, step=feed)


def test_estop_latches_until_cleared(axes: SimulatedOdriveAxes) -> None:
    enabled(axes)
    feed = lambda: axes.write({})  # noqa: E731
    assert axes.estop().ok
    assert axes.lifecycle is Lifecycle.CONNECTED
    reading = wait_for(lambda: (r := axes.read()) and len([f for f in r.faults if "ESTOP_REQUESTED" in f.detail]) == 8 and r,
                       step=feed)
    assert all(s.state is AxisState.IDLE for s in axes.simulator.snapshot().values())
    assert not axes.enable().ok  # an estop is not cleared by arming
    assert axes.clear_errors().ok
    wait_for(lambda: axes.read().ok, step=feed)
    assert reading.faults


# ------------------------------------------------------------------- the simulated firmware


@pytest.fixture
def bare_sim() -> Iterator[tuple[OdriveSimulator, Sniffer]]:
    channel = f"test-sim-{uuid.uuid4().hex[:8]}"
    sim = OdriveSimulator(channel, [(0, 0), (1, 0)], firmware=oc.Firmware(0, 5, 4), watchdog_timeout_s=None)
    sniffer = Sniffer(channel)
    with sim:
        yield sim, sniffer
    sniffer.close()


def next_reply(sniffer: Sniffer, can_id: int) -> can.Message:
    def find() -> can.Message | None:
        sniffer.pump()
        for i, msg in enumerate(sniffer.frames):
            if msg.arbitration_id == can_id and not msg.is_remote_frame:
                return sniffer.frames.pop(i)
        return None
    return wait_for(find)


def test_sim_ignores_extended_frames(bare_sim: tuple[OdriveSimulator, Sniffer]) -> None:
    sim, sniffer = bare_sim
    closed = oc.encode(1, oc.SetAxisState(AxisState.CLOSED_LOOP_CONTROL))
    sniffer.bus.send(can.Message(arbitration_id=closed.arbitration_id, data=closed.data, is_extended_id=True))
    probe = oc.encode(1, oc.Request(CmdId.GET_ENCODER_COUNT))
    sniffer.bus.send(to_message(probe))
    next_reply(sniffer, probe.arbitration_id)  # frames are handled in order: the extended one came first
    state = sim.axis(1)
    assert state.frames_received == 1  # only the standard probe counted (and fed the watchdog)
    assert state.state is AxisState.IDLE


def test_sim_getters_rtr_always_dlc0_from_055(bare_sim: tuple[OdriveSimulator, Sniffer]) -> None:
    sim, sniffer = bare_sim  # firmware 0.5.4
    can_id = oc.arbitration_id(0, CmdId.GET_BUS_VOLTAGE_CURRENT)
    sniffer.bus.send(can.Message(arbitration_id=can_id, data=b"", is_extended_id=False))  # DLC 0: ignored on 0.5.4
    sniffer.bus.send(to_message(oc.encode(0, oc.Request(CmdId.GET_BUS_VOLTAGE_CURRENT), sim.firmware)))
    reply = next_reply(sniffer, can_id)
    assert oc.decode_reply(from_message(reply), sim.firmware) == oc.VbusVoltage(24.0)
    probe = oc.encode(0, oc.Request(CmdId.GET_ENCODER_COUNT))
    sniffer.bus.send(to_message(probe))
    next_reply(sniffer, probe.arbitration_id)
    sniffer.pump()
    assert not [m for m in sniffer.frames if m.arbitration_id == can_id and not m.is_remote_frame]


def test_sim_answers_dlc0_getter_on_056() -> None:
    channel = f"test-sim-{uuid.uuid4().hex[:8]}"
    sniffer = Sniffer(channel)
    with OdriveSimulator(channel, [(3, 1)], watchdog_timeout_s=None):
        frame = oc.encode(3, oc.Request(CmdId.GET_BUS_VOLTAGE_CURRENT, remote=False))
        assert frame.dlc == 0 and not frame.is_remote
        sniffer.bus.send(to_message(frame))
        reply = next_reply(sniffer, frame.arbitration_id)
        assert oc.decode_reply(from_message(reply)) == oc.BusVoltageCurrent(24.0, 0.0)
    sniffer.close()


def test_sim_clear_errors_is_board_wide(bare_sim: tuple[OdriveSimulator, Sniffer]) -> None:
    sim, sniffer = bare_sim
    sim.inject_error(0, AxisError.ENCODER_FAILED)
    sim.inject_error(1, AxisError.ENCODER_FAILED)
    sniffer.bus.send(to_message(oc.encode(1, oc.ClearErrors(), sim.firmware)))  # sent to axis1 only
    probe = oc.encode(0, oc.Request(CmdId.GET_ENCODER_COUNT))
    sniffer.bus.send(to_message(probe))
    next_reply(sniffer, probe.arbitration_id)
    assert sim.axis(0).axis_error == AxisError.NONE and sim.axis(1).axis_error == AxisError.NONE


def test_sim_lockstep_ramp_is_exact() -> None:
    t = [10**9]
    channel = f"test-lockstep-{uuid.uuid4().hex[:8]}"
    sim = OdriveSimulator(channel, [(0, 0, 2.0)], watchdog_timeout_s=None, vel_ramp_rate=4.0, clock=lambda: t[0])
    sniffer = Sniffer(channel)
    sim.start(threaded=False)
    try:
        for command in (oc.SetControllerMode(ControlMode.VELOCITY_CONTROL, InputMode.VEL_RAMP),
                        oc.SetInputVel(1.0), oc.SetAxisState(AxisState.CLOSED_LOOP_CONTROL)):
            sniffer.bus.send(to_message(oc.encode(0, command)))
        sim.step_to(t[0])
        assert sim.axis(0).state is AxisState.CLOSED_LOOP_CONTROL
        for _ in range(100):  # 0.1 s in 1 ms steps at 4 turn/s^2
            t[0] += 1_000_000
            sim.step_to(t[0])
        assert sim.axis(0).vel == pytest.approx(0.4)
        sniffer.pump()
        estimates = [oc.decode_reply(from_message(m)) for m in sniffer.frames if m.arbitration_id == 0x009]
        assert len(estimates) == 11  # at t = 0, 10, …, 100 ms: the 10 ms default rate
        assert estimates[-1].vel_estimate == pytest.approx(0.4, abs=1e-6)
    finally:
        sim.stop()
        sniffer.close()


def test_sim_disarmed_axis_coasts_at_its_own_rate() -> None:
    """Estop mid-turn: a castor motor behind its gearbox stops within a few degrees of steering, a hub
    wheel rolls out. (Coasting every axis at the wheel's rate once swung an unwinding steering module
    3.9 rad past its range after a server kill, and the base could never be armed again.)"""
    hw = parse_hardware_config(yaml.safe_load(DEFAULT_PATH.read_text()), DEFAULT_PATH)
    wheel = next(a for a in hw.odrive.axes if a.role == "wheel")
    steer = next(a for a in hw.odrive.axes if a.role == "steer")
    t = [10**9]
    channel = f"test-coast-{uuid.uuid4().hex[:8]}"
    sim = OdriveSimulator.from_config(dataclasses.replace(hw.odrive, watchdog_timeout_s=None), channel, clock=lambda: t[0])
    sniffer = Sniffer(channel)
    sim.start(threaded=False)
    try:
        for axis in (wheel, steer):
            for command in (oc.SetControllerMode(ControlMode.VELOCITY_CONTROL, InputMode.PASSTHROUGH),
                            oc.SetInputVel(2.0 if axis is wheel else 10.0),
                            oc.SetAxisState(AxisState.CLOSED_LOOP_CONTROL)):
                sniffer.bus.send(to_message(oc.encode(axis.node_id, command)))
        for _ in range(500):  # 0.5 s at 1 ms: both at speed
            t[0] += 1_000_000
            sim.step_to(t[0])
        assert sim.axis(wheel.node_id).vel == pytest.approx(2.0) and sim.axis(steer.node_id).vel == pytest.approx(10.0)
        start = {a.node_id: sim.axis(a.node_id).pos for a in (wheel, steer)}
        for axis in (wheel, steer):
            sniffer.bus.send(to_message(oc.encode(axis.node_id, oc.Estop())))
        for _ in range(3000):
            t[0] += 1_000_000
            sim.step_to(t[0])
        travel = {n: sim.axis(n).pos - p for n, p in start.items()}
        steer_turns = travel[steer.node_id] / 20.0  # steer_gear_ratio: motor turns per steering turn
        assert sim.axis(steer.node_id).state is AxisState.IDLE and sim.axis(steer.node_id).vel == 0.0
        assert 0.0 < steer_turns * 360.0 < 5.0  # 10²/(2·200) = 0.25 motor turn = 4.5° of steering
        assert travel[wheel.node_id] == pytest.approx(2.0**2 / (2 * 4.0), rel=0.02)  # rolls out at 4 turn/s²
    finally:
        sim.stop()
        sniffer.close()


def test_simulated_channel_has_a_descriptor_readable_while_frames_wait() -> None:
    """As socketcan, the simulated channel's end gives the loop's poller a descriptor: readable
    while frames wait for it, not once they are read."""
    import select

    from gateway.drivers.odrive_sim import SimulatorBus

    channel = f"test-fd-{uuid.uuid4().hex}"
    reader = SimulatorBus(channel=channel, receive_own_messages=False)
    sender = SimulatorBus(channel=channel, receive_own_messages=False)
    try:
        fd = reader.fileno()
        assert select.select([fd], [], [], 0)[0] == []
        sender.send(can.Message(arbitration_id=0x009, data=b"\x01\x02", is_extended_id=False))
        sender.send(can.Message(arbitration_id=0x029, data=b"\x03", is_extended_id=False))
        assert select.select([fd], [], [], 0)[0] == [fd]
        assert reader.recv(timeout=0).arbitration_id == 0x009
        assert select.select([fd], [], [], 0)[0] == [fd]  # one still waits
        assert reader.recv(timeout=0).arbitration_id == 0x029
        assert reader.recv(timeout=0) is None
        assert select.select([fd], [], [], 0)[0] == []
        sender.send(can.Message(arbitration_id=0x009, data=b"\x04", is_extended_id=False))
        assert [bytes(m.data) for m in reader.pending()] == [b"\x04"]
        assert select.select([fd], [], [], 0)[0] == []
    finally:
        reader.shutdown()
        sender.shutdown()
