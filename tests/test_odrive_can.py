"""ODrive CAN Simple codec, byte for byte against ../shared/reference/hardware-protocols.md §1."""

from __future__ import annotations

import math
import struct

import pytest

from protocols import odrive_can as oc
from protocols.odrive_can import AxisError, AxisState, CmdId, ControlMode, Firmware, Frame, InputMode

FW_051 = Firmware.parse("0.5.1")
FW_052 = Firmware.parse("0.5.2")
FW_054 = Firmware.parse("0.5.4")
FW_055 = Firmware.parse("0.5.5")
FW_056 = Firmware.parse("0.5.6")
ALL_FW = [Firmware(0, 5, p) for p in range(1, 7)]


def hexbytes(text: str) -> bytes:
    return bytes.fromhex(text.replace(" ", ""))


# ------------------------------------------------------------ the reference's worked examples


def test_set_input_vel_worked_example() -> None:
    frame = oc.encode(1, oc.SetInputVel(-2.5, 0.25))
    assert frame.arbitration_id == 0x02D
    assert frame.data == hexbytes("00 00 20 c0 00 00 80 3e")
    assert not frame.is_remote


def test_set_axis_state_worked_example() -> None:
    frame = oc.encode(3, oc.SetAxisState(AxisState.CLOSED_LOOP_CONTROL))
    assert frame.arbitration_id == 0x067
    # ODrive's own can_example.py pads to 8: data=[8,0,0,0,0,0,0,0]
    assert frame.data == hexbytes("08 00 00 00 00 00 00 00")


def test_set_controller_mode_worked_example() -> None:
    frame = oc.encode(0, oc.SetControllerMode(ControlMode.VELOCITY_CONTROL, InputMode.VEL_RAMP))
    assert frame.arbitration_id == 0x00B
    assert frame.data == hexbytes("02 00 00 00 02 00 00 00")


def test_doc_arbitration_id_example() -> None:
    assert oc.arbitration_id(0x01, 0x0C) == 0x2C
    assert oc.split_id(0x2C) == (1, 0x0C)


@pytest.mark.parametrize(
    ("candump", "node", "state"),
    [
        ("001 [8] 00 00 00 00 01 00 00 00", 0, AxisState.IDLE),
        ("021 [8] 00 00 00 00 08 00 00 00", 1, AxisState.CLOSED_LOOP_CONTROL),
    ],
)
@pytest.mark.parametrize("firmware", ALL_FW, ids=str)
def test_candump_heartbeats_decode_on_every_firmware(candump: str, node: int, state: AxisState, firmware: Firmware) -> None:
    can_id, _, data = candump.partition(" [8] ")
    frame = Frame(int(can_id, 16), hexbytes(data))
    assert frame.node_id == node and frame.cmd_id == CmdId.HEARTBEAT
    hb = oc.decode_reply(frame, firmware)
    assert isinstance(hb, oc.Heartbeat)
    assert hb.axis_state == state
    assert hb.axis_error == AxisError.NONE


# ------------------------------------------------------------------------- heartbeat shapes


def test_heartbeat_056_flags_and_layout() -> None:
    hb = oc.Heartbeat(
        AxisError.MOTOR_FAILED | AxisError.WATCHDOG_TIMER_EXPIRED,
        AxisState.IDLE,
        motor_error_flag=True,
        encoder_error_flag=False,
        controller_error_flag=True,
        trajectory_done=True,
    )
    frame = oc.encode_reply(5, hb, FW_056)
    assert frame.arbitration_id == 5 << 5 | 0x01
    # [0:4] u32 error, [4] state, [5] motor flag, [6] encoder flag, [7] ctrl flag | traj<<7
    assert frame.data == hexbytes("40 08 00 00 01 01 00 81")
    assert oc.decode_reply(frame, FW_056) == hb


def test_heartbeat_053_to_055_reports_only_trajectory_done() -> None:
    data = hexbytes("00 00 00 00 08 00 00 80")
    for fw in (Firmware(0, 5, 3), FW_054, FW_055):
        hb = oc.decode_reply(Frame(0x001, data), fw)
        assert hb == oc.Heartbeat(AxisError.NONE, AxisState.CLOSED_LOOP_CONTROL, trajectory_done=True)
        assert hb.motor_error_flag is None and hb.encoder_error_flag is None
    # and the encoder writes reserved zeros for the motor/encoder flag bytes
    sent = oc.encode_reply(0, oc.Heartbeat(AxisError.NONE, AxisState.IDLE, motor_error_flag=True, trajectory_done=True), FW_054)
    assert sent.data == hexbytes("00 00 00 00 01 00 00 80")


def test_heartbeat_051_state_is_u32() -> None:
    frame = oc.encode_reply(2, oc.Heartbeat(AxisError.ESTOP_REQUESTED, AxisState.IDLE), FW_051)
    assert frame.data == hexbytes("00 40 00 00 01 00 00 00")
    hb = oc.decode_reply(frame, FW_051)
    assert hb.axis_error == AxisError.ESTOP_REQUESTED
    assert hb.controller_error_flag is None and hb.trajectory_done is None


def test_heartbeat_unknown_error_bits_are_kept() -> None:
    hb = oc.decode_reply(Frame(0x001, hexbytes("00 00 00 80 01 00 00 00")))
    assert int(hb.axis_error) == 0x80000000


# ------------------------------------------------------------------------- every command


COMMANDS_056 = [
    (oc.Estop(), CmdId.ESTOP, ""),
    (oc.SetAxisNodeId(9), CmdId.SET_AXIS_NODE_ID, "09 00 00 00 00 00 00 00"),
    (oc.SetAxisState(AxisState.IDLE), CmdId.SET_AXIS_STATE, "01 00 00 00 00 00 00 00"),
    (oc.SetControllerMode(ControlMode.VELOCITY_CONTROL, InputMode.PASSTHROUGH), CmdId.SET_CONTROLLER_MODE, "02 00 00 00 01 00 00 00"),
    (oc.SetInputPos(1.0, 2.0, -0.5), CmdId.SET_INPUT_POS, "00 00 80 3f d0 07 0c fe"),
    (oc.SetInputVel(1.0, 0.0), CmdId.SET_INPUT_VEL, "00 00 80 3f 00 00 00 00"),
    (oc.SetInputTorque(0.5), CmdId.SET_INPUT_TORQUE, "00 00 00 3f 00 00 00 00"),
    (oc.SetLimits(4.0, 20.0), CmdId.SET_LIMITS, "00 00 80 40 00 00 a0 41"),
    (oc.StartAnticogging(), CmdId.START_ANTICOGGING, ""),
    (oc.SetTrajVelLimit(2.0), CmdId.SET_TRAJ_VEL_LIMIT, "00 00 00 40 00 00 00 00"),
    (oc.SetTrajAccelLimits(1.0, 2.0), CmdId.SET_TRAJ_ACCEL_LIMITS, "00 00 80 3f 00 00 00 40"),
    (oc.SetTrajInertia(0.25), CmdId.SET_TRAJ_INERTIA, "00 00 80 3e 00 00 00 00"),
    (oc.Reboot(), CmdId.REBOOT, ""),
    (oc.ClearErrors(), CmdId.CLEAR_ERRORS, ""),
    (oc.SetLinearCount(-2), CmdId.SET_LINEAR_COUNT, "fe ff ff ff 00 00 00 00"),
    (oc.SetPosGain(20.0), CmdId.SET_POS_GAIN, "00 00 a0 41 00 00 00 00"),
    (oc.SetVelGains(0.5, 1.0), CmdId.SET_VEL_GAINS, "00 00 00 3f 00 00 80 3f"),
    (oc.GetAdcVoltage(3), CmdId.GET_ADC_VOLTAGE, "03 00 00 00 00 00 00 00"),
]


@pytest.mark.parametrize(("command", "cmd", "data"), COMMANDS_056, ids=lambda v: type(v).__name__ if not isinstance(v, (str, CmdId)) else None)
def test_every_command_bytes_and_round_trip(command: oc.Command, cmd: CmdId, data: str) -> None:
    frame = oc.encode(7, command, FW_056)
    assert frame.arbitration_id == 7 << 5 | cmd
    assert frame.data == hexbytes(data)
    assert not frame.is_remote
    assert oc.decode_command(frame, FW_056) == command


def test_set_input_pos_feed_forward_scaling_matches_struct() -> None:
    frame = oc.encode(0, oc.SetInputPos(-3.25, vel_ff=1.234, torque_ff=-0.002))
    assert frame.data == struct.pack("<fhh", -3.25, 1234, -2)


def test_commands_refuse_non_finite_and_out_of_range_values() -> None:
    for bad in (math.nan, math.inf, -math.inf, 1e39):
        with pytest.raises(ValueError, match="input_vel"):
            oc.encode(1, oc.SetInputVel(bad))
    with pytest.raises(ValueError, match="vel_ff"):
        oc.encode(1, oc.SetInputPos(0.0, vel_ff=40.0))  # int16 × 0.001 tops out at 32.767
    with pytest.raises(ValueError):
        oc.encode(1, oc.SetAxisState(5))  # 5 is not an AxisState
    with pytest.raises(ValueError, match="node_id"):
        oc.encode(64, oc.Estop())
    with pytest.raises(ValueError, match="node_id"):
        oc.encode(-1, oc.Estop())


def test_setpoint_shortcuts_send_what_encode_sends() -> None:
    """The control tick's setpoint encoders are encode() of the same command, byte for byte."""
    values = [0.0, -0.0, 1e-9, 0.1, -2.5, 1.234567, 11.0, -12.0, 32.767, -32.768, 3.4e38, 1e-45]
    for node in (0, 7, oc.NODE_ID_MAX):
        for a in values:
            for b in (0.0, 0.25, -1.0005, 12.3456):
                assert oc.input_vel_frame(node, a, b) == oc.encode(node, oc.SetInputVel(a, b))
                if abs(b) <= 32.767:
                    assert oc.input_pos_frame(node, a, b, -b) == oc.encode(node, oc.SetInputPos(a, b, -b))
    for bad in (math.nan, math.inf, 1e39):
        with pytest.raises(ValueError, match="input_vel"):
            oc.input_vel_frame(1, bad)
        with pytest.raises(ValueError, match="input_pos"):
            oc.input_pos_frame(1, bad)
    with pytest.raises(ValueError, match="vel_ff"):
        oc.input_pos_frame(1, 0.0, vel_ff=40.0)
    with pytest.raises(ValueError, match="node_id"):
        oc.input_vel_frame(64, 0.0)


def test_frames_are_standard_ids_only() -> None:
    with pytest.raises(ValueError, match="11-bit"):
        Frame(0x800)
    assert oc.encode(oc.NODE_ID_MAX, oc.ClearErrors()).arbitration_id == 0x7F8


# ---------------------------------------------------------------------------------- getters


def test_getter_request_is_rtr_on_every_firmware() -> None:
    for fw in ALL_FW:
        frame = oc.encode(2, oc.Request(CmdId.GET_ENCODER_ESTIMATES), fw)
        assert frame.is_remote and frame.data == b"" and frame.dlc == 8
        assert frame.arbitration_id == 0x049
        assert oc.decode_command(frame, fw) == oc.Request(CmdId.GET_ENCODER_ESTIMATES, remote=True)


def test_dlc0_getters_from_055_only() -> None:
    with pytest.raises(ValueError, match="RTR"):
        oc.encode(2, oc.Request(CmdId.GET_IQ, remote=False), FW_054)
    frame = oc.encode(2, oc.Request(CmdId.GET_IQ, remote=False), FW_055)
    assert not frame.is_remote and frame.dlc == 0
    assert oc.decode_command(frame, FW_055) == oc.Request(CmdId.GET_IQ, remote=False)
    assert oc.decode_command(frame, FW_054) is None  # 0.5.4 ignores a DLC-0 getter


def test_non_getters_cannot_be_requested() -> None:
    with pytest.raises(ValueError, match="getter"):
        oc.encode(0, oc.Request(CmdId.SET_INPUT_VEL))
    # a remote frame on a command ID is ignored by the firmware
    assert oc.decode_command(Frame(0x00D, is_remote=True, dlc=8)) is None
    # the heartbeat ID is never answered (0.5.6 "does nothing" with it)
    assert oc.decode_command(Frame(0x001, is_remote=True, dlc=8)) is None


REPLIES_056 = [
    (oc.EncoderEstimates(12.5, -0.75), "00 00 48 41 00 00 40 bf"),
    (oc.MotorErrorReply(oc.MotorError.UNKNOWN_GAINS | oc.MotorError.DRV_FAULT), "08 00 00 00 02 00 00 00"),
    (oc.EncoderErrorReply(oc.EncoderError.NO_RESPONSE), "04 00 00 00 00 00 00 00"),
    (oc.SensorlessErrorReply(1), "01 00 00 00 00 00 00 00"),
    (oc.ControllerErrorReply(oc.ControllerError.OVERSPEED), "01 00 00 00 00 00 00 00"),
    (oc.EncoderCount(-8192, 100), "00 e0 ff ff 64 00 00 00"),
    (oc.Iq(1.5, 1.25), "00 00 c0 3f 00 00 a0 3f"),
    (oc.SensorlessEstimates(0.5, 2.0), "00 00 00 3f 00 00 00 40"),
    (oc.BusVoltageCurrent(24.0, 1.5), "00 00 c0 41 00 00 c0 3f"),
    (oc.AdcVoltage(3.0), "00 00 40 40 00 00 00 00"),
]


@pytest.mark.parametrize(("reply", "data"), REPLIES_056, ids=lambda v: type(v).__name__ if not isinstance(v, str) else None)
def test_every_reply_bytes_and_round_trip(reply: oc.Reply, data: str) -> None:
    frame = oc.encode_reply(4, reply, FW_056)
    assert frame.arbitration_id == 4 << 5 | reply.CMD
    assert frame.data == hexbytes(data)
    assert oc.decode_reply(frame, FW_056) == reply
    assert oc.decode_reply_data(frame.arbitration_id, bytearray(frame.data), FW_056) == reply  # the driver's path


# ------------------------------------------------------------------ firmware-dependent shapes


def test_0x00f_shape_by_firmware() -> None:
    assert oc.encode(1, oc.SetVelLimit(4.0), FW_051).data == hexbytes("00 00 80 40 00 00 00 00")
    assert oc.decode_command(Frame(0x02F, hexbytes("00 00 80 40 00 00 00 00")), FW_051) == oc.SetVelLimit(4.0)
    with pytest.raises(ValueError, match="Set_Vel_Limit"):
        oc.encode(1, oc.SetLimits(4.0, 10.0), FW_051)
    with pytest.raises(ValueError, match="Set_Limits"):
        oc.encode(1, oc.SetVelLimit(4.0), FW_052)


def test_0x017_shape_by_firmware() -> None:
    old = oc.encode_reply(0, oc.VbusVoltage(24.0), FW_055)
    assert old.data == hexbytes("00 00 c0 41 00 00 00 00")
    assert oc.decode_reply(old, FW_055) == oc.VbusVoltage(24.0)
    assert oc.decode_reply(old, FW_056) == oc.BusVoltageCurrent(24.0, 0.0)
    with pytest.raises(ValueError):
        oc.encode_reply(0, oc.BusVoltageCurrent(24.0, 1.0), FW_055)


def test_motor_error_width_by_firmware() -> None:
    high = oc.MotorErrorReply(oc.MotorError.UNBALANCED_PHASES)  # bit 35
    assert oc.decode_reply(oc.encode_reply(0, high, FW_052), FW_052) == high
    with pytest.raises(ValueError):
        oc.encode_reply(0, high, FW_051)  # 0.5.1 sends 32 bits
    low = oc.MotorErrorReply(oc.MotorError.DRV_FAULT)
    assert oc.encode_reply(0, low, FW_051).data == hexbytes("08 00 00 00 00 00 00 00")


def test_commands_missing_from_old_firmware() -> None:
    with pytest.raises(ValueError, match="0.5.4"):
        oc.encode(0, oc.SetVelGains(1.0, 1.0), FW_052)
    with pytest.raises(ValueError, match="0.5.6"):
        oc.encode(0, oc.Request(CmdId.GET_CONTROLLER_ERROR), FW_055)
    assert oc.decode_command(Frame(0x01B, hexbytes("00" * 8)), FW_052) is None


def test_firmware_parse() -> None:
    assert Firmware.parse("fw-v0.5.6") == FW_056
    assert str(FW_054) == "0.5.4"
    for bad in ("0.4.1", "0.6.0", "latest", "0.5"):
        with pytest.raises(ValueError, match="firmware"):
            Firmware.parse(bad)


def test_short_frames_are_errors_not_garbage() -> None:
    with pytest.raises(ValueError, match="needs 8"):
        oc.decode_command(Frame(0x00D, hexbytes("00 00 80 3f")))
    with pytest.raises(ValueError, match="needs 8"):
        oc.decode_reply(Frame(0x009, hexbytes("00 00")))


# ---------------------------------------------------------------------------- bus arithmetic


def test_frame_bits() -> None:
    assert oc.frame_bits(8, worst_case_stuffing=False) == 111
    assert oc.frame_bits(8) == 135  # 111 + ⌊97/4⌋
    assert oc.frame_bits(0) == 55
    assert oc.frame_bits(8, extended=True) == 160


def test_eight_axes_do_not_fit_250k() -> None:
    # 8 axes × (200 Hz Set_Input_Vel + 100 Hz encoder estimates + 10 Hz heartbeat)
    traffic = {8: 8 * (200 + 100 + 10)}
    assert oc.bus_load(traffic, 250_000) > 1.0
    assert oc.bus_load(traffic, 500_000) > 0.5
    assert oc.bus_load(traffic, 1_000_000) == pytest.approx(0.3348)
