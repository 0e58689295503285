"""Safety of the whole gateway: real sockets on 127.0.0.1, the real drivers, simulated hardware.

Two harnesses:

* the deadman, with the gateway and a commanding "server" (tests/gateway_peer.py) as two
  real processes: the server is SIGKILLed, goes silent, or closes its socket, and the
  gateway's own trace (tick times, heartbeat receipts, and every CAN frame it put on the
  virtual bus) must show the wheels commanded to zero within the stated deadline. The
  assertions are on that recorded sequence, never on wall-clock sleeps.
* everything else in-process (``Rig``): the real loop, command port and drivers on the
  lockstep-simulated robot, stepped tick by tick by the test on a simulated clock, the
  test acting as the experiment server over a real DEALER socket. Faults are injected
  into the simulated hardware (an ODrive axis error, an occluded tracker, a push).
"""

from __future__ import annotations

import json
import os
import selectors
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zmq

from gateway.command_port import CommandPort, PortConfig
from gateway.drivers.config import load_hardware_config
from gateway.kinematics.frames import Pose
from gateway.loop import GatewayLoop, LoopConfig, SimClock
from gateway.sim.backend import build_sim
from gateway.supervisor import FaultCode, SupervisorLimits
from protocols import odrive_can as oc
from protocols.codec import Encoder, Inbox

ROOT = Path(__file__).resolve().parents[1]
HW = load_hardware_config()
WHEELS = {a.node_id for a in HW.odrive.axes if a.role == "wheel"}
RATE = 200.0
LIMITS = SupervisorLimits()
CONDITION = {"name": "safety", "stiffness_preset": "medium", "reference_point": "cmo_centre", "k_p": 2.5,
             "deadband_shape": "circular", "deadband_m": 0.05, "v_max_mps": 0.5}


# == the deadman, two processes ===============================================================

def _readline(proc: subprocess.Popen, what: str, timeout_s: float = 90.0, log: Path | None = None) -> str:
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if sel.select(timeout=0.5):
            line = proc.stdout.readline()
            if line:
                return line.strip()
            break
        if proc.poll() is not None:
            break
    err = proc.stderr.read() if proc.poll() is not None and proc.stderr else "(still running)"
    extra = f"\ngateway log: {log.read_text()[-3000:]}" if log is not None and log.exists() else ""
    raise AssertionError(f"no {what} line from {proc.args}: {err[-3000:]}{extra}")


def _wait_for(path: Path, text: str, proc: subprocess.Popen, log: Path, timeout_s: float = 60.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if path.exists() and text in path.read_text():
            return
        if proc.poll() is not None:
            raise AssertionError(f"gateway exited: {log.read_text()[-3000:]}")
        time.sleep(0.1)
    raise AssertionError(f"{text!r} never appeared in {path}; gateway log: {log.read_text()[-3000:]}")


def _run_deadman(tmp_path: Path, action: str) -> list[dict]:
    trace, log = tmp_path / "trace.jsonl", tmp_path / "gateway.log"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    peer = subprocess.Popen([sys.executable, str(ROOT / "tests" / "gateway_peer.py")], cwd=ROOT, env=env, text=True,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    gateway = None
    try:
        goal_url = _readline(peer, "goal").split()[1]
        gateway = subprocess.Popen(
            [sys.executable, "-m", "comanip", "gateway", "--sim", "--command-port", "0", "--state-port", "0",
             "--goal-from", goal_url, "--trace", str(trace), "--log-level", "INFO"],
            cwd=ROOT, env=env, text=True, stdout=subprocess.PIPE, stderr=log.open("w"))
        words = _readline(gateway, "gateway").split()
        command_port = words[2].rsplit(":", 1)[1]
        state_port = words[4].rsplit(":", 1)[1]
        peer.stdin.write(f"connect {command_port} {state_port}\n")
        peer.stdin.flush()
        assert _readline(peer, "moving", log=log) == "moving"
        if action == "kill":
            peer.send_signal(signal.SIGKILL)
            peer.wait(timeout=10)
        else:
            peer.stdin.write(action + "\n")
            peer.stdin.flush()
        _wait_for(trace, '"state":"ESTOP"', gateway, log)
        time.sleep(0.5)  # let a few more ticks reach the trace (only so there is more to check)
    finally:
        if gateway is not None:
            gateway.send_signal(signal.SIGTERM)
            try:
                gateway.wait(timeout=20)
            except subprocess.TimeoutExpired:
                gateway.kill()
        if peer.poll() is None:
            peer.kill()
        peer.wait(timeout=10)
    return [json.loads(line) for line in trace.read_text().splitlines() if line.strip()]


def _wheel_velocities(rows: list[dict]) -> list[tuple[int, int, float]]:
    """(tick time, wheel node, input_vel) of every Set_Input_Vel the gateway sent to a wheel."""
    out = []
    for r in rows:
        for node, cmd, data in r["can"]:
            if cmd == oc.CmdId.SET_INPUT_VEL and node in WHEELS:
                out.append((r["t_ns"], node, struct.unpack("<f", bytes.fromhex(data)[:4])[0]))
    return out


def _assert_stopped_within_deadline(rows: list[dict], code: str) -> None:
    heard = [r["hb_ns"] for r in rows if r["hb_ns"] is not None]
    last_heartbeat = max(heard)
    timeout_ns = int(LIMITS.deadman_timeout_s * 1e9)
    deadline_ns = last_heartbeat + int(LIMITS.deadman_deadline_s(RATE) * 1e9)
    frames = _wheel_velocities(rows)
    assert any(abs(v) > 1e-3 and t <= last_heartbeat for t, _, v in frames), "the base never moved: the test proves nothing"
    last_nonzero = max(t for t, _, v in frames if v != 0.0)
    assert last_nonzero <= deadline_ns, f"a wheel was still commanded {(last_nonzero - last_heartbeat) / 1e6:.1f} ms after the last heartbeat"
    assert (last_nonzero - last_heartbeat) / 1e9 <= 0.250  # the figure docs/gateway.md states
    assert [v for t, _, v in frames if t > last_nonzero], "no zero command followed"
    assert all(v == 0.0 for t, _, v in frames if t > last_heartbeat + timeout_ns)
    first_late = next(r for r in rows if r["t_ns"] > last_heartbeat + timeout_ns)
    assert first_late["state"] == "ESTOP" and any(x.startswith(code) for x in first_late["reasons"]), first_late
    assert all(r["state"] == "ESTOP" for r in rows if r["t_ns"] >= first_late["t_ns"])  # latched
    if code == "server_lost":  # a closed link stops at once, before the deadman's timeout could
        first_stop = next(r for r in rows if r["t_ns"] > last_heartbeat and r["state"] == "ESTOP")
        assert any(x.startswith("server_lost") for x in first_stop["reasons"]), first_stop
        assert first_stop["t_ns"] < last_heartbeat + timeout_ns


@pytest.mark.parametrize(("action", "code"), [("kill", "server_lost"), ("silence", "deadman"), ("close", "server_lost")])
def test_losing_the_server_commands_the_base_to_zero_within_the_deadline(tmp_path, action, code):
    """Killed or closed: the link's close stops the base at once (server_lost); silent: the deadman's 200 ms."""
    rows = _run_deadman(tmp_path, action)
    _assert_stopped_within_deadline(rows, code)


def test_a_server_whose_loop_stalls_stops_the_base_as_its_own_fault(tmp_path):
    """Heartbeats keep coming (the server is alive) but say its loop is stalled: server_stalled, not deadman."""
    rows = _run_deadman(tmp_path, "stall")
    first = next(r for r in rows if r["state"] == "ESTOP")
    assert any(x.startswith("server_stalled") for x in first["reasons"]), first
    assert not any(x.startswith("deadman") for x in first["reasons"]), first
    later = [r["hb_ns"] for r in rows if r["t_ns"] > first["t_ns"] and r["hb_ns"] is not None]
    assert later and max(later) > first["hb_ns"], "the heartbeats should have kept coming"
    frames = _wheel_velocities(rows)
    assert any(abs(v) > 1e-3 and t < first["t_ns"] for t, _, v in frames), "the base never moved: the test proves nothing"
    assert all(v == 0.0 for t, _, v in frames if t >= first["t_ns"])


# == everything else, in-process ==============================================================

class Rig:
    """The gateway stepped by the test; the test is the experiment server on a DEALER socket."""

    def __init__(self, limits: SupervisorLimits | None = None) -> None:
        self.clock = SimClock()
        cfg = LoopConfig(rate_hz=RATE, swerve=HW.swerve, limits=limits or SupervisorLimits())
        self.port = CommandPort(PortConfig(command_port=0, state_port=0), clock_ns=self.clock)
        self.goal = None
        self.devices, wiring, self.world = build_sim(HW, cfg, self.clock, goal_source=lambda t: self.goal,
                                                     capture_can=True)
        self.loop = GatewayLoop(self.devices, wiring, cfg, port=self.port)
        self.ctx = zmq.Context()
        self.dealer = self.ctx.socket(zmq.DEALER)
        self.dealer.setsockopt(zmq.LINGER, 0)
        self.dealer.connect(f"tcp://127.0.0.1:{self.port.command_port}")
        self.enc, self.inbox = Encoder(self.clock), Inbox("test-server")
        self.period_ns = int(1e9 / RATE)
        self.frames: list[tuple[int, int, float]] = []
        self.results = []
        self.loop.listeners.append(self._record)
        self.loop.connect()
        self.dealer.send(self.enc.encode("hello", {"client_id": "test-server", "role": "experiment_server",
                                                   "min_version": 1, "max_version": 1, "software": "pytest"}))
        self._await(lambda m: m.type == "welcome")
        self.next_id = 0

    def _record(self, r) -> None:
        self.results.append(r)
        for f in self.world.capture.drain():
            if f.cmd == oc.CmdId.SET_INPUT_VEL and f.node_id in WHEELS:
                self.frames.append((r.t_ns, f.node_id, struct.unpack("<f", f.data[:4])[0]))

    def tick(self, n: int = 1, heartbeat: bool = True):
        for _ in range(n):
            if heartbeat:
                seen = self.port.heartbeats
                self.dealer.send(self.enc.encode("heartbeat", {"client_id": "test-server", "status": "ok"}))
                end = time.monotonic() + 10.0
                while self.port.heartbeats == seen and time.monotonic() < end:
                    self.port.service(0.05)  # wait for it to arrive, so the sim clock cannot outrun it
            now = self.clock.now_ns()
            self.world.step(now)
            self.loop.tick(now, self.period_ns / 1e9)
            self.clock.advance_to(now + self.period_ns)
        return self.results[-1]

    def _await(self, match, ticks: int = 400):
        for _ in range(ticks):
            while self.dealer.poll(0):
                msg = self.inbox.accept(self.dealer.recv())
                if msg is not None and match(msg):
                    return msg
            self.port.service(0.01)
            self.tick()
        raise AssertionError("no answer from the gateway")

    def command(self, name: str, condition=None) -> dict:
        cid = self.next_id
        self.next_id += 1
        self.dealer.send(self.enc.encode("gateway_command", {"command_id": cid, "command": name,
                                                             "condition": condition, "reason": "test"}))
        return self._await(lambda m: m.type == "gateway_ack" and m.payload["command_id"] == cid).payload

    def run_until(self, predicate, max_ticks: int = 2000):
        for _ in range(max_ticks):
            r = self.tick()
            if predicate(r):
                return r
        raise AssertionError(f"not reached in {max_ticks} ticks; state {r.decision.state}, reasons {r.decision.stop_reasons}")

    def start_moving(self):
        self.tick(20)
        assert self.command("set_condition", CONDITION)["ok"]
        assert self.command("zero")["ok"]
        ack = self.command("arm")
        assert ack["ok"], ack
        self.run_until(lambda r: r.decision.state.value == "RUNNING")
        p = self.world.state.cmo_pose.position
        self.goal = Pose(p + [1.0, 0.0, 0.0], self.world.state.cmo_pose.quaternion)
        return self.run_until(lambda r: r.decision.command.twist.v_x > 0.1)

    def close(self):
        self.loop.close()
        self.world.close()
        self.dealer.close(0)
        self.port.close()
        self.ctx.term()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def _stopped_by(rig: Rig, code: FaultCode, max_ticks: int = 200):
    """Tick until the supervisor latches ESTOP; check why, and that the wheels were told zero."""
    r = rig.run_until(lambda r: r.decision.state.value == "ESTOP", max_ticks)
    assert r.decision.command.twist.speed() == 0.0
    assert any(x.startswith(code.value + ":") for x in r.decision.stop_reasons), r.decision.stop_reasons
    trip = r.t_ns
    rig.tick(3)
    assert all(v == 0.0 for t, _, v in rig.frames if t >= trip)
    assert any(v != 0.0 for t, _, v in rig.frames if t < trip)
    return r


def test_stale_trackers_stop_the_base(rig):
    moving = rig.start_moving()
    rig.world.occluded.add("end_effector")
    r = _stopped_by(rig, FaultCode.STALE_POSE)
    assert (r.t_ns - moving.t_ns) / 1e9 <= LIMITS.pose_timeout_s + 2 / RATE
    assert "tracker end_effector" in " ".join(r.decision.stop_reasons)


def test_an_odrive_error_heartbeat_stops_the_base(rig):
    rig.start_moving()
    rig.world.odrive.inject_error(0, oc.AxisError.MOTOR_FAILED, oc.MotorError.DRV_FAULT)
    r = _stopped_by(rig, FaultCode.ODRIVE_ERROR)
    assert "MOTOR_FAILED" in " ".join(r.decision.stop_reasons)


def test_a_push_above_the_force_limit_stops_the_base(rig):
    rig.start_moving()
    rig.world.extra_force = (LIMITS.f_human_max_n + 40.0, 0.0)
    _stopped_by(rig, FaultCode.LIMIT_FORCE)


def test_a_measured_speed_above_the_limit_stops_the_base():
    rig = Rig(SupervisorLimits(speed_trip_mps=0.12))
    try:
        rig.start_moving()
        r = _stopped_by(rig, FaultCode.LIMIT_SPEED)
        assert r.health.base_speed_mps > 0.12
    finally:
        rig.close()


def test_estop_stays_latched_until_clear_estop_then_needs_a_fresh_arm(rig):
    rig.start_moving()
    rig.world.extra_force = (200.0, 0.0)
    _stopped_by(rig, FaultCode.LIMIT_FORCE)
    rig.world.extra_force = (0.0, 0.0)
    rig.goal = None
    rig.tick(200)  # one second with the fault gone: still latched, wheels still at zero
    last = rig.results[-1]
    assert last.decision.state.value == "ESTOP" and last.decision.command.twist.speed() == 0.0
    assert any("limit_force" in x for x in last.decision.stop_reasons)
    refused = rig.command("arm")
    assert not refused["ok"] and "not allowed in ESTOP" in refused["reason"]
    cleared = rig.command("clear_estop")
    assert cleared["ok"] and cleared["supervisor"] == "DISARMED", cleared
    assert rig.command("zero")["ok"]
    assert rig.command("arm")["ok"]
    rig.run_until(lambda r: r.decision.state.value == "RUNNING")


def test_a_held_estop_logs_what_changed_not_every_tick(rig, caplog):
    """Three seconds in ESTOP (600 ticks) are a handful of lines: the transition, then one summary per 10 s."""
    rig.start_moving()
    caplog.clear()
    with caplog.at_level("INFO", logger="comanip.gateway.loop"):
        rig.world.extra_force = (200.0, 0.0)
        _stopped_by(rig, FaultCode.LIMIT_FORCE)
        rig.tick(600)
        lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("supervisor")]
        assert any(x.startswith("supervisor RUNNING -> ESTOP") and "limit_force" in x for x in lines), lines
        assert not any(x.startswith("supervisor ESTOP -> ESTOP") for x in lines), lines
        assert len(lines) <= 3, lines
        rig.tick(int(8 * RATE))  # past the 10 s summary interval: one "ESTOP for N s" line
    summaries = [r.getMessage() for r in caplog.records if " for " in r.getMessage() and "ESTOP" in r.getMessage()]
    assert len(summaries) == 1 and "limit_force" in summaries[0], summaries


def test_set_condition_is_refused_while_the_base_moves(rig):
    rig.start_moving()
    ack = rig.command("set_condition", {**CONDITION, "name": "other"})
    assert not ack["ok"] and "base is moving" in ack["reason"] and ack["supervisor"] == "RUNNING"
    assert rig.loop.condition_name == "safety"


def test_commands_from_a_second_client_are_refused_and_its_heartbeats_do_not_count(rig):
    other = rig.ctx.socket(zmq.DEALER)
    other.setsockopt(zmq.LINGER, 0)
    other.connect(f"tcp://127.0.0.1:{rig.port.command_port}")
    enc = Encoder()
    try:
        other.send(enc.encode("gateway_command", {"command_id": 1, "command": "arm", "condition": None, "reason": ""}))
        rig.tick(5)
        assert other.poll(2000)
        ack = Inbox("other").accept(other.recv())
        assert ack.type == "gateway_ack" and not ack.payload["ok"] and "not the commanding" in ack.payload["reason"]
        before, ignored = rig.port.heartbeats, rig.port.ignored
        other.send(enc.encode("heartbeat", {"client_id": "intruder", "status": "ok"}))
        end = time.monotonic() + 10.0
        while rig.port.ignored == ignored and time.monotonic() < end:
            rig.port.service(0.05)
        assert rig.port.ignored == ignored + 1 and rig.port.heartbeats == before
        hello = {"client_id": "headset-1", "role": "headset", "min_version": 1, "max_version": 1, "software": "x"}
        other.send(enc.encode("hello", hello))
        rig.tick(5)
        assert other.poll(2000)
        welcome = Inbox("other").accept(other.recv())
        assert welcome.type == "welcome" and not welcome.payload["accepted"] and "may not command" in welcome.payload["reason"]
    finally:
        other.close(0)


def test_a_repeated_command_id_gets_its_first_ack_and_is_not_executed_twice(rig):
    rig.tick(20)
    first = rig.command("set_condition", CONDITION)
    rig.next_id -= 1  # resend the same id, as a server does when an ack is late
    again = rig.command("set_condition", {**CONDITION, "name": "changed"})
    assert again == first and rig.loop.condition_name == "safety"


def test_binding_off_loopback_requires_curve_keys():
    from gateway.command_port import PortError

    with pytest.raises(PortError, match="needs CURVE keys"):
        PortConfig(host="0.0.0.0")
    with pytest.raises(PortError, match="requires CURVE"):
        PortConfig(host="0.0.0.0", curve="off")


def test_state_stream_carries_the_supervisor_state_and_reasons(rig):
    sub = rig.ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"gateway_state")
    sub.connect(f"tcp://127.0.0.1:{rig.port.state_port}")
    try:
        msg = None
        for _ in range(400):
            rig.tick()
            if sub.poll(0):
                topic, data = sub.recv_multipart()
                msg = Inbox("state").accept(data)
                break
        assert msg is not None and topic == b"gateway_state" and msg.type == "gateway_state"
        assert msg.payload["supervisor"] == "DISARMED" and "disarmed" in msg.payload["stop_reasons"]
        assert len(msg.payload["steer_angle"]) == 4 and msg.payload["base_pose"]["frame_id"] == "world"
    finally:
        sub.close(0)



def test_a_can_bus_error_frame_stops_the_base(rig):
    import can

    rig.start_moving()
    spy = can.Bus(interface="virtual", channel=rig.devices.motors.channel, receive_own_messages=False)
    try:
        spy.send(can.Message(arbitration_id=0x0, is_error_frame=True, is_extended_id=False, dlc=8,
                             data=bytes(8)))
        r = _stopped_by(rig, FaultCode.CAN_BUS)
        assert "error frame" in " ".join(r.decision.stop_reasons)
    finally:
        spy.shutdown()


def test_only_an_allow_listed_curve_key_may_command(tmp_path):
    from protocols.keys import create_keypair
    from protocols.transport import REQUEST_OPTIONS, CurveClientKeys, CurveServerKeys, make_socket

    keys, allowed = tmp_path / "keys", tmp_path / "allowed"
    gateway = create_keypair(keys, "gateway")
    server = create_keypair(keys, "experiment-server")
    stranger = create_keypair(keys, "stranger")
    allowed.mkdir()
    (allowed / "experiment-server.key").write_bytes(server.public_file.read_bytes())
    clock = SimClock()
    port = CommandPort(PortConfig(command_port=0, state_port=0, curve="on",
                                  server_keys=CurveServerKeys.load(gateway.secret_file, allowed)), clock_ns=clock)
    ctx = zmq.Context()
    try:
        assert port.curve
        answers = {}
        for who, pair in (("server", server), ("stranger", stranger)):
            sock = make_socket(ctx, zmq.DEALER, REQUEST_OPTIONS,
                               client_keys=CurveClientKeys.load(pair.secret_file, gateway.public_file))
            sock.connect(f"tcp://127.0.0.1:{port.command_port}")
            sock.send(Encoder().encode("hello", {"client_id": who, "role": "experiment_server", "min_version": 1,
                                                 "max_version": 1, "software": "pytest"}))
            end = time.monotonic() + 3.0
            while time.monotonic() < end and not sock.poll(0):
                port.service(0.05)
            answers[who] = (Inbox(who).accept(sock.recv()) if sock.poll(0) else None, port.owner)
            sock.close(0)
        assert answers["server"][0] is not None and answers["server"][0].payload["accepted"]
        assert answers["server"][1] == "server"
        assert answers["stranger"][0] is None  # refused in the CURVE handshake: nothing reaches the gateway
        assert port.rejected == {} and port.ignored == 0
    finally:
        port.close()
        ctx.term()


def test_bad_or_missing_conditions_are_refused_with_the_field_named(rig):
    rig.tick(20)
    ack = rig.command("zero")
    assert not ack["ok"] and "no condition set" in ack["reason"]
    ack = rig.command("arm")
    assert not ack["ok"] and "no condition set" in ack["reason"]
    ack = rig.command("set_condition", {**CONDITION, "stiffness_preset": "granite"})
    assert not ack["ok"] and "condition.stiffness" in ack["reason"] and "granite" in ack["reason"]
    ack = rig.command("set_condition", None)
    assert not ack["ok"] and "needs a condition" in ack["reason"]
    assert rig.loop.condition_name is None


def test_a_loop_with_no_slack_still_reads_heartbeats_and_commands():
    """A tick that overran leaves no time to wait; the Pacer still serves the command port once,
    so a late loop keeps hearing the server (no spurious deadman) and its commands."""
    from gateway.loop import Pacer, RealClock

    clock = RealClock()
    port = CommandPort(PortConfig(command_port=0, state_port=0), clock_ns=clock.now_ns)
    pacer = Pacer(clock, 5_000_000, port=port)
    ctx = zmq.Context()
    dealer = ctx.socket(zmq.DEALER)
    dealer.setsockopt(zmq.LINGER, 0)
    dealer.connect(f"tcp://127.0.0.1:{port.command_port}")
    enc = Encoder()
    try:
        dealer.send(enc.encode("hello", {"client_id": "late-test", "role": "experiment_server",
                                         "min_version": 1, "max_version": 1, "software": "pytest"}))
        end = time.monotonic() + 10
        while port.owner is None and time.monotonic() < end:
            pacer.wait_until(clock.now_ns() - 1)  # the deadline has already passed: no slack at all
        assert port.owner == "late-test"
        before = port.heartbeats
        dealer.send(enc.encode("heartbeat", {"client_id": "late-test", "status": "ok"}))
        dealer.send(enc.encode("gateway_command", {"command_id": 1, "command": "arm", "condition": None,
                                                   "reason": "late"}))
        taken: list = []
        while (port.heartbeats == before or not taken) and time.monotonic() < end:
            pacer.wait_until(clock.now_ns() - 1)
            taken += port.take_commands()
        assert port.heartbeats == before + 1 and [c.command for c in taken] == ["arm"]
    finally:
        dealer.close(0)
        ctx.term()
        port.close()
