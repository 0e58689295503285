"""The pneumatic MAVLink 2 link: generated code in sync with the XML, signing, and the client
against the simulated controller over real UDP on 127.0.0.1."""

from __future__ import annotations

import os
import socket
import struct
import time
from collections.abc import Callable
from typing import Any

import pytest
import yaml

from gateway.drivers.base import DriverError, Lifecycle
from gateway.drivers.config import DEFAULT_PATH, PneumaticConfig, parse_hardware_config
from gateway.drivers.pneumatic import MavlinkPressureLink
from gateway.drivers.pneumatic_sim import PressureControllerSim, SimulatedPressureLink
from protocols import pneumatic as pn
from protocols import pneumatic_gen

WAIT_S = 10.0
KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


def pneumatic_config(**overrides: Any) -> PneumaticConfig:
    data = yaml.safe_load(DEFAULT_PATH.read_text())
    data["pneumatic"].update({"state_timeout_s": 0.5, "connect_timeout_s": 3.0})
    sim = overrides.pop("sim", {})
    data["pneumatic"].update(overrides)
    data["pneumatic"]["sim"].update(sim)
    return parse_hardware_config(data).pneumatic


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


# --------------------------------------------------------------------------- the dialect


def test_generated_module_matches_the_xml() -> None:
    fresh = pneumatic_gen.render()
    committed = pneumatic_gen.GENERATED.read_text(encoding="utf-8")
    assert fresh == committed, "protocols/pneumatic_mavlink.py is stale: run python -m protocols.pneumatic_gen"
    assert committed.splitlines()[1].startswith("# (pymavlink mavgen") and "do not edit" in committed.splitlines()[1]


def test_message_ids_are_in_the_private_block_and_unused_publicly() -> None:
    from pymavlink.dialects.v20 import all as public

    assert all(58800 <= i < 58820 for i in pn.MESSAGE_IDS)
    assert not set(pn.MESSAGE_IDS) & set(public.mavlink_map)


def test_frame_layout_is_mavlink2_signed() -> None:
    codec = pn.PneumaticCodec(KEY, 1, 1, link_id=7, initial_timestamp=1000)
    frame = codec.pressure_command(5, 9, [100000.0, 0.0, 0.0, 0.0], target_system=2, target_component=1, joint=0,
                                   mode=pn.PNEU_MODE_TRACK)
    assert frame[0] == 0xFD and frame[2] == 0x01  # MAVLink 2, signed
    assert (frame[5], frame[6]) == (1, 1)  # system, component
    assert int.from_bytes(frame[7:10], "little") == 58801
    assert len(frame) == 10 + frame[1] + 2 + 13
    link_id, ts_low, ts_high = struct.unpack("<BIH", frame[-13:-6])
    assert link_id == 7 and ts_low | ts_high << 32 == 1000


def _pymavlink_frame(codec: pn.PneumaticCodec, message: Any) -> bytes:
    """What pymavlink's own pack() sends for ``message`` from a copy of ``codec``'s link state."""
    ref = pn.mav.MAVLink(None, srcSystem=codec.system_id, srcComponent=codec.component_id)
    ref.seq = codec._mav.seq
    for name in ("secret_key", "sign_outgoing", "link_id", "timestamp"):
        setattr(ref.signing, name, getattr(codec._mav.signing, name))
    return message.pack(ref)


@pytest.mark.parametrize("signed", [True, False])
def test_frames_are_byte_for_byte_pymavlinks(signed: bool) -> None:
    codec = pn.PneumaticCodec(KEY, 1, 1, link_id=3, initial_timestamp=123_456_789)
    codec._mav.signing.sign_outgoing = signed
    for i in range(300):  # past a seq wrap; zeros at the end exercise MAVLink 2's payload truncation
        p = [150000.0 + i, -0.0, 1e-3 * i, 0.0] if i % 3 else [0.0] * 4
        cases = [
            (lambda: codec.pressure_command(10**9 + i, 2**32 + i, p, target_system=2, target_component=1,
                                            joint=i % 3, mode=i % 3),
             pn.PressureCommand(10**9 + i, i, p, 2, 1, i % 3, i % 3)),
            (lambda: codec.pressure_state(i, i, p, p[::-1], [-400, i, 0, 400], fault_flags=i % 64, joint=i % 3, mode=0),
             pn.PressureState(i, i, p, p[::-1], [-400, i, 0, 400], i % 64, i % 3, 0)),
            (lambda: codec.heartbeat(i, role=pn.PNEU_ROLE_GATEWAY, max_pressure=2e5, fault_flags=0),
             pn.PneuHeartbeat(i, 2e5, 0, pn.PNEU_ROLE_GATEWAY, 3, 4)),
        ]
        for ours, theirs in cases:
            expected = _pymavlink_frame(codec, theirs)
            assert ours() == expected


def test_decoded_messages_are_pymavlinks() -> None:
    tx = pn.PneumaticCodec(KEY, 1, 1, link_id=1)
    rx = pn.PneumaticCodec(KEY, 2, 1)
    ref = pn.mav.MAVLink(None, srcSystem=2, srcComponent=1)
    ref.signing.secret_key, ref.signing.timestamp = KEY, rx._mav.signing.timestamp
    frames = [tx.pressure_state(7, 9, [1.5e5, 0.0, 2.0, 0.0], [1e5] * 4, [-400, 0, 1, 400], fault_flags=2, joint=1,
                                mode=pn.PNEU_MODE_TRACK),
              tx.pressure_command(8, 10, [0.0] * 4, target_system=2, target_component=1, joint=2, mode=0),
              tx.heartbeat(9, role=pn.PNEU_ROLE_CONTROLLER, max_pressure=2e5)]
    for frame in frames:
        [ours] = rx.decode(frame)
        theirs = ref.decode(bytearray(frame))
        assert type(ours) is type(theirs) and ours == theirs
        assert ours.to_dict() == theirs.to_dict()
        assert {k: v for k, v in vars(ours).items() if k != "_header"} == \
               {k: v for k, v in vars(theirs).items() if k != "_header"}
        assert vars(ours.get_header()) == vars(theirs.get_header())
        assert (ours.get_seq(), ours.get_srcSystem(), ours.get_srcComponent(), ours.get_signed(), ours.get_link_id(),
                ours.get_crc(), ours.get_msgbuf(), ours.get_payload()) == \
               (theirs.get_seq(), theirs.get_srcSystem(), theirs.get_srcComponent(), theirs.get_signed(),
                theirs.get_link_id(), theirs.get_crc(), theirs.get_msgbuf(), theirs.get_payload())
    assert rx._mav.signing.stream_timestamps == ref.signing.stream_timestamps
    assert rx._mav.signing.timestamp == ref.signing.timestamp


# ------------------------------------------------------------------------- codec rejects


def command(codec: pn.PneumaticCodec, joint: int = 1, p: float = 150000.0) -> bytes:
    return codec.pressure_command(1, 1, [p] * 4, target_system=2, target_component=1, joint=joint, mode=pn.PNEU_MODE_TRACK)


def test_codec_round_trip_and_every_rejection_counted() -> None:
    tx = pn.PneumaticCodec(KEY, 1, 1, link_id=1)
    rx = pn.PneumaticCodec(KEY, 2, 1, link_id=2)
    good = command(tx)
    [message] = rx.decode(good)
    assert isinstance(message, pn.PressureCommand)
    assert list(message.pressure) == [150000.0] * 4 and message.joint == 1

    unsigned = pn.PneumaticCodec(KEY, 1, 1)
    unsigned._mav.signing.sign_outgoing = False
    assert rx.decode(command(unsigned)) == []
    assert rx.stats.unsigned_rejected == 1

    assert rx.decode(command(pn.PneumaticCodec(OTHER_KEY, 1, 1, link_id=1))) == []
    assert rx.stats.bad_signature == 1

    tampered = bytearray(command(tx))
    tampered[12] ^= 0x40  # a payload bit flipped on the wire
    assert rx.decode(bytes(tampered)) == []
    assert rx.stats.crc_errors == 1

    assert rx.decode(good) == []  # the same signed frame again
    assert rx.stats.replay_rejected == 1

    assert rx.decode(b"\xfe\x05" + bytes(20)) == []  # MAVLink 1 is never accepted
    assert rx.decode(good[:15]) == []  # truncated
    assert rx.stats.malformed == 2
    assert rx.stats.received == 1 and rx.stats.rejected == 6


def test_forged_future_timestamp_cannot_lock_out_the_sender() -> None:
    tx = pn.PneumaticCodec(KEY, 1, 1, link_id=1)
    rx = pn.PneumaticCodec(KEY, 2, 1)
    forger = pn.PneumaticCodec(OTHER_KEY, 1, 1, link_id=1, initial_timestamp=tx._mav.signing.timestamp + 10**12)
    assert rx.decode(command(forger)) == []  # same stream, wrong key, far-future timestamp
    assert len(rx.decode(command(tx))) == 1  # the genuine sender is still heard
    assert rx.stats.bad_signature == 1


def test_several_frames_per_datagram_and_sequence_gaps() -> None:
    tx = pn.PneumaticCodec(KEY, 1, 1, link_id=1)
    rx = pn.PneumaticCodec(KEY, 2, 1)
    frames = [command(tx, joint=j) for j in range(3)]
    assert [m.joint for m in rx.decode(frames[0] + frames[1])] == [0, 1]
    command(tx)  # sent but lost
    rx.decode(command(tx))
    assert rx.stats.seq_gaps == 2  # frames[2] and the lost one


def test_key_must_be_32_bytes() -> None:
    with pytest.raises(ValueError, match="32"):
        pn.PneumaticCodec(b"short", 1, 1)
    cfg = pneumatic_config()
    with pytest.raises(DriverError, match="signing key"):
        MavlinkPressureLink(cfg)  # the real back end never runs unsigned


# ---------------------------------------------------------------- client vs the simulator


def test_signed_round_trip_over_udp_tracks_pressures() -> None:
    cfg = pneumatic_config()
    with SimulatedPressureLink(cfg) as link:
        status = link.connect()
        assert status.ok, status.faults
        assert link.simulator.address[0] == "127.0.0.1"
        assert link.lifecycle is Lifecycle.CONNECTED
        assert link.write({"joint_0": [1e5] * 4}).sent is False  # nothing before enable
        assert link.simulator.modes() == [pn.PNEU_MODE_VENT] * 3  # boots vented, untouched by connect
        assert link.enable().ok
        target = {"joint_0": [120e3, 80e3, 120e3, 80e3], "joint_1": [150e3] * 4, "joint_2": [250e3, 0, 0, -5e3]}
        step = lambda: link.write(target)  # noqa: E731
        reading = wait_for(lambda: (r := link.read()) and r.joints["joint_1"].measured
                           and abs(r.joints["joint_1"].measured[0] - 150e3) < 500 and r, step=step)
        out = link.write(target)
        assert out.commanded["joint_2"] == (200e3, 0.0, 0.0, 0.0)  # clamped to [0, max_pressure_pa]
        assert out.clamped == ("joint_2",)
        wait_for(lambda: abs(link.read().joints["joint_0"].measured[1] - 80e3) < 500, step=step)
        assert reading.joints["joint_1"].mode == pn.PNEU_MODE_TRACK
        assert link.simulator.setpoints()[2] == (200e3, 0.0, 0.0, 0.0)  # the sim never saw the unclamped value
        stats = link.read().link
        assert stats.received > 0 and stats.rejected == 0
        assert link.disable().ok
        wait_for(lambda: link.simulator.modes() == [pn.PNEU_MODE_HOLD] * 3)


def test_enable_is_bumpless() -> None:
    with SimulatedPressureLink(pneumatic_config()) as link:
        assert link.connect().ok and link.enable().ok
        wait_for(lambda: abs(link.read().joints["joint_0"].measured[0] - 100e3) < 500,
                 step=lambda: link.write({"joint_0": [100e3] * 4}))
        assert link.disable().ok
        assert link.enable().ok  # re-arming starts from what the board holds, not from zero
        assert link.write({}).commanded["joint_0"] == (100e3,) * 4


def test_unsigned_and_badly_signed_commands_are_rejected_by_the_controller() -> None:
    with SimulatedPressureLink(pneumatic_config()) as link:
        assert link.connect().ok
        sim = link.simulator
        rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            unsigned = pn.PneumaticCodec(KEY, 1, 1)
            unsigned._mav.signing.sign_outgoing = False
            rogue.sendto(command(unsigned, joint=0, p=190e3), sim.address)
            rogue.sendto(command(pn.PneumaticCodec(OTHER_KEY, 1, 1), joint=0, p=190e3), sim.address)
            wait_for(lambda: sim.codec.stats.unsigned_rejected == 1 and sim.codec.stats.bad_signature == 1)
        finally:
            rogue.close()
        assert sim.commands_applied == 0 and sim.setpoints()[0] == (0.0,) * 4
        before = link.read().link.received
        wait_for(lambda: link.read().link.received > before)  # the rogue did not become the controller's peer


def test_client_rejects_a_controller_with_another_key() -> None:
    impostor = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    impostor.bind(("127.0.0.1", 0))
    cfg = pneumatic_config(controller_port=impostor.getsockname()[1], connect_timeout_s=0.3)
    link = MavlinkPressureLink(cfg, key=KEY)
    try:
        status = link.connect()  # heartbeats go out; nothing valid comes back
        assert not status.ok and {f.code for f in status.faults} == {"link_lost"}
        _, client = impostor.recvfrom(4096)
        wrong = pn.PneumaticCodec(OTHER_KEY, 2, 1)
        unsigned = pn.PneumaticCodec(KEY, 2, 1)
        unsigned._mav.signing.sign_outgoing = False
        for codec in (wrong, unsigned):
            impostor.sendto(codec.pressure_state(1, 0, [1e5] * 4, [1e5] * 4, [0] * 4, fault_flags=0, joint=0,
                                                 mode=pn.PNEU_MODE_TRACK), client)
        reading = wait_for(lambda: (r := link.read()) and r.link.rejected == 2 and r)
        assert (reading.link.bad_signature, reading.link.unsigned_rejected, reading.link.received) == (1, 1, 0)
        assert "rejected_frames" in {f.code for f in reading.faults}
        assert reading.joints["joint_0"].t_ns == 0  # nothing from the impostor was taken
    finally:
        link.close()
        impostor.close()


def test_controller_command_timeout_holds_and_is_reported() -> None:
    with SimulatedPressureLink(pneumatic_config(sim={"command_timeout_s": 0.2})) as link:
        assert link.connect().ok and link.enable().ok
        wait_for(lambda: abs(link.read().joints["joint_2"].measured[3] - 90e3) < 500,
                 step=lambda: link.write({"joint_2": [90e3] * 4}))
        # the gateway stops commanding (but keeps reading)
        reading = wait_for(lambda: (r := link.read()) and "controller_fault" in {f.code for f in r.faults} and r)
        assert any("COMMAND_TIMEOUT" in f.detail for f in reading.faults)
        assert link.simulator.modes() == [pn.PNEU_MODE_HOLD] * 3
        assert link.simulator.pressures()[2][3] == pytest.approx(90e3, abs=1e3)  # held, not vented


def test_vent_on_disable_when_configured() -> None:
    with SimulatedPressureLink(pneumatic_config(disable_action="vent")) as link:
        assert link.connect().ok and link.enable().ok
        assert link.disable().ok
        wait_for(lambda: link.simulator.modes() == [pn.PNEU_MODE_VENT] * 3)


def test_link_loss_is_a_fault() -> None:
    with SimulatedPressureLink(pneumatic_config(state_timeout_s=0.2)) as link:
        assert link.connect().ok
        wait_for(lambda: link.read().ok)
        link.simulator.pause()
        reading = wait_for(lambda: (r := link.read()) and {f.code for f in r.faults} == {"link_lost"} and r)
        assert sorted(f.source for f in reading.faults) == ["joint_0", "joint_1", "joint_2"]
        link.simulator.resume()
        wait_for(lambda: link.read().ok)


def test_simulator_binds_loopback_only() -> None:
    with pytest.raises(ValueError, match="loopback"):
        PressureControllerSim(os.urandom(32), host="0.0.0.0")


def test_simulated_chambers_are_first_order() -> None:
    t = [10**9]
    sim = PressureControllerSim(KEY, sim=pneumatic_config(sim={"tau_s": 0.08}).sim, clock=lambda: t[0])
    sim.start(threaded=False)
    gateway = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        tx = pn.PneumaticCodec(KEY, 1, 1, link_id=1)
        gateway.sendto(tx.pressure_command(0, 1, [100e3] * 4, target_system=2, target_component=1, joint=0,
                                           mode=pn.PNEU_MODE_TRACK), sim.address)
        wait_for(lambda: (sim.step_to(t[0]), sim.commands_applied)[1])  # lockstep: time stands still
        for _ in range(80):  # one time constant in 1 ms steps
            t[0] += 1_000_000
            sim.step_to(t[0])
        p = sim.pressures()[0][0]
        assert 0.62 * 100e3 < p < 0.645 * 100e3  # 1 - (1 - 1/80)^80 = 0.634
        assert sim.pressures()[1] == (0.0,) * 4  # other joints untouched
    finally:
        gateway.close()
        sim.stop()


def test_rearm_after_the_gateway_went_silent() -> None:
    cfg = pneumatic_config(sim={"command_timeout_s": 0.2})
    with PressureControllerSim(KEY, sim=cfg.sim) as sim:
        cfg = pneumatic_config(sim={"command_timeout_s": 0.2}, controller_port=sim.address[1])
        crashed = MavlinkPressureLink(cfg, key=KEY)
        assert crashed.connect().ok and crashed.enable().ok
        # that gateway hangs for good: the bridge times out into HOLD and says so
        wait_for(lambda: any("COMMAND_TIMEOUT" in f.detail for f in crashed.read().faults))
        with MavlinkPressureLink(cfg, key=KEY) as restarted:
            assert restarted.connect().ok
            assert "controller_fault" in {f.code for f in restarted.read().faults}  # the left-over flag ...
            status = restarted.enable()  # ... which does not block arming; the first TRACK clears it
            assert status.ok, status.faults
            assert restarted.read().ok
            assert sim.modes() == [pn.PNEU_MODE_TRACK] * 3
        crashed.close()
