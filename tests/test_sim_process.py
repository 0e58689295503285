"""The simulated world in its own process: the CAN bridge between the processes, and the gateway's
real drivers against the world's process (gateway/sim/world_process.py, gateway/drivers/can_bridge.py)."""

from __future__ import annotations

import os
import signal
import socket
from pathlib import Path

import can
import numpy as np
import pytest

from gateway.drivers.can_bridge import SocketBridgeBus, decode_packet, encode_packet
from gateway.drivers.config import DEFAULT_PATH, load_hardware_config
from gateway.drivers.odrive import node_filters
from gateway.kinematics.frames import Pose
from gateway.loop import GatewayLoop, LoopConfig, RealClock, TickResult, run
from gateway.sim.world_process import WorldProcess, build_sim_process
from gateway.supervisor import State
from protocols import odrive_can as oc
from protocols.timebase import Timebase

CONDITION = {"name": "process", "stiffness_preset": "medium", "reference_point": "cmo_centre", "k_p": 1.0,
             "deadband_shape": "circular", "deadband_m": 0.05, "v_max_mps": 0.5}


def _pair(clock_a=lambda: 111, clock_b=lambda: 222, filters=None) -> tuple[SocketBridgeBus, SocketBridgeBus]:
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    return SocketBridgeBus(a, clock=clock_a), SocketBridgeBus(b, clock=clock_b, can_filters=filters)


def test_the_bridge_carries_every_field_of_a_frame() -> None:
    a, b = _pair()
    sent = [
        can.Message(arbitration_id=0x00D, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x1FF, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x009, is_remote_frame=True, dlc=8, is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE, data=b"\x01\x02\x03", is_extended_id=True),
        can.Message(arbitration_id=0x004, is_error_frame=True, data=b"\x00" * 8, is_extended_id=False),
        can.Message(arbitration_id=0x7FF, data=b"\xff\x00\x80", is_extended_id=False),
    ]
    try:
        for msg in sent:
            a.send(msg)
        for msg in sent:
            got = b.recv(timeout=1.0)
            assert got is not None
            assert (got.arbitration_id, got.is_extended_id, got.is_remote_frame, got.is_error_frame, got.dlc) == \
                   (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame, msg.dlc)
            assert bytes(got.data) == (b"" if msg.is_remote_frame else bytes(msg.data))
            assert got.timestamp == pytest.approx(111e-9)  # the sender's clock at send time, in seconds
        assert b.recv(timeout=0.0) is None
        # the other way, as the simulated nodes send: an odrive_can.Frame
        frame = oc.input_vel_frame(3, 1.25, -0.5)
        b.send_frame(frame)
        got = a.recv(timeout=1.0)
        assert got is not None and (got.arbitration_id, bytes(got.data), got.dlc) == (frame.arbitration_id, frame.data, 8)
    finally:
        a.shutdown()
        b.shutdown()


def test_the_packet_is_a_socketcan_frame_behind_a_timestamp() -> None:
    packet = encode_packet(-5, 0x123, b"\xaa\xbb", remote=False)
    assert len(packet) == 24
    assert packet[8:12] == (0x123).to_bytes(4, "little") and packet[12] == 2 and packet[16:18] == b"\xaa\xbb"
    assert decode_packet(encode_packet(7, 0x10, b"", dlc=4, remote=True)) == (7, 0x10, False, True, False, 4, b"")
    assert decode_packet(encode_packet(0, 0x1FFFFFFF, b"x", extended=True))[1:3] == (0x1FFFFFFF, True)
    with pytest.raises(ValueError):
        encode_packet(0, 1, bytes(9))


def test_filters_apply_and_a_vanished_peer_is_a_bus_error() -> None:
    a, b = _pair(filters=node_filters([0, 1, 2, 3]))
    try:
        a.send(can.Message(arbitration_id=(9 << oc.CMD_ID_BITS) | 1, data=b"", is_extended_id=False))  # node 9: filtered
        a.send(can.Message(arbitration_id=(2 << oc.CMD_ID_BITS) | 1, data=b"\x01", is_extended_id=False))
        got = b.recv(timeout=1.0)
        assert got is not None and got.arbitration_id >> oc.CMD_ID_BITS == 2
        a.shutdown()
        with pytest.raises(can.CanOperationError):
            b.recv(timeout=1.0)
        with pytest.raises(can.CanOperationError):
            b.send(can.Message(arbitration_id=1, data=b"", is_extended_id=False), timeout=0.1)
    finally:
        a.shutdown()
        b.shutdown()


def test_the_world_process_ends_when_the_gateway_goes_away() -> None:
    world = WorldProcess(config_path=DEFAULT_PATH, rate_hz=200.0, speed=1.0, seed=0, goal_from=None,
                         key=os.urandom(32), clock=Timebase(1.0), tracker_names=())
    try:
        assert world.proc.poll() is None and "pressure" in world.addresses
        world._ctl.close()  # what the gateway's death does to its end of the control pair
        world.can_socket.close()
        assert world.proc.wait(timeout=30) == 0
    finally:
        if world.proc.poll() is None:
            world.proc.kill()
            world.proc.wait()


def test_the_gateway_drives_the_world_in_its_own_process_and_stops_when_it_dies() -> None:
    """Connect, arm and drive through the real drivers and wires (the participant pushes the CMO toward
    a goal 1 m ahead, the base follows); killing the world's process is a fault of the tick that
    notices it (the CAN bus gone, then the devices stale), never a crash. The script re-arms after a
    stop, so a busy machine's late tick (a deadman stop) only makes the run longer."""
    hw = load_hardware_config()
    clock = RealClock(Timebase(1.0))
    cfg = LoopConfig(swerve=hw.swerve)
    devices, wiring, world = build_sim_process(hw, Path(DEFAULT_PATH), cfg, clock, goal_from=None, capture_can=True)
    loop = GatewayLoop(devices, wiring, cfg)
    seen: dict = {"running": 0, "frames": set(), "start": None, "moved": 0.0, "after": [], "killed": False}

    def script(r: TickResult) -> None:
        now = r.t_ns
        loop.feed_local_heartbeat(now)
        assert world.capture is not None
        seen["frames"] |= {(f.node_id, f.cmd) for f in world.capture.drain()}
        if seen["killed"]:
            seen["after"].append(r)
            return
        state = loop.supervisor.state
        if state is State.ESTOP:
            loop.command("clear_estop", now)
        elif state is State.DISARMED:
            for command, kw in (("set_condition", {"condition": CONDITION}), ("zero", {}), ("arm", {})):
                if not loop.command(command, now, **kw).ok:
                    break
        elif state is State.RUNNING:
            seen["running"] += 1
            cmo = r.estimate.cmo
            if seen["start"] is None and cmo is not None:
                seen["start"] = cmo
                world.show_goal(Pose(cmo.position + np.array([1.0, 0.0, 0.0]), cmo.quaternion))
            elif cmo is not None:
                seen["moved"] = float(cmo.position[0] - seen["start"].position[0])

    loop.listeners.append(script)
    try:
        assert loop.connect() == []
        run(loop, clock, duration_s=60.0, should_stop=lambda: seen["moved"] > 0.1)
        assert seen["running"] > 0 and seen["moved"] > 0.1, (seen["running"], seen["moved"], loop._health)
        assert {(n, oc.CmdId.SET_INPUT_VEL) for n in (0, 2, 4, 6)} <= seen["frames"]  # the wheels, commanded
        os.kill(world.proc.pid, signal.SIGKILL)
        world.proc.wait()
        seen["killed"] = True
        run(loop, clock, duration_s=0.5)
    finally:
        loop.close()
        world.close()
    after = seen["after"]
    assert after and after[-1].decision.state is State.ESTOP
    assert after[-1].decision.command.twist.speed() == 0.0
    reasons = " ".join(" ".join(r.decision.stop_reasons) for r in after)
    assert "can_bus" in reasons, reasons
