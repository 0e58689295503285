"""ODrive v3 "CAN Simple" codec (firmware 0.5.1 … 0.5.6): bytes in, messages out, no I/O.

Source of every layout: ../shared/reference/hardware-protocols.md §1 (ODrive
``docs/can-protocol.rst``, ``Firmware/communication/can/can_simple.cpp`` at the
fw-v0.5.x tags). Rules this module keeps:

* Standard 11-bit identifiers only: ``arbitration_id = node_id << 5 | cmd_id``,
  node 0..0x3F, command 0..0x1F. An ODrive axis configured for standard IDs
  ignores extended frames, so nothing here ever builds one.
* Every multi-byte value is little endian; floats are IEEE-754 single.
* Commands that carry a payload are padded to 8 bytes, like ODrive's own
  examples and its published DBC (every message there is 8 bytes long), so the
  traffic decodes with the official tools. The firmware reads only the bytes of
  the signals it needs, and all of them are always present.
* Nothing non-finite or out of range is ever encoded: an encoder raises
  ``ValueError`` instead, because a NaN velocity reaching a motor is worse than
  an exception in the caller.

Two directions share identifiers (0x009 is both the cyclic encoder estimate an
axis sends and the getter a host requests), so decoding is split:
``decode_command`` reads host → axis frames (what a simulated node needs) and
``decode_reply`` reads axis → host frames (what the driver needs).

Firmware differences (reference §1.3) are selected by a ``Firmware`` value:

=====================  ===========================  =============================
item                   0.5.1 / 0.5.2                later
=====================  ===========================  =============================
heartbeat bytes 4–7    u32 axis state               u8 state + flag bytes 5, 6, 7
0x003 motor error      u32 (0.5.1)                  u64 (0.5.2+)
0x00F                  Set_Vel_Limit (0.5.1)        Set_Limits (vel, current)
0x017                  Get_Vbus_Voltage (1 float)   Get_Bus_Voltage_Current (0.5.6)
getter without RTR     no                           DLC 0 accepted from 0.5.5
=====================  ===========================  =============================

In 0.5.3–0.5.5 the heartbeat's motor and encoder flag bytes are reserved (sent
as 0) and only the trajectory-done bit of byte 7 is meaningful; decoding reports
the flags it cannot know as ``None`` rather than as a reassuring ``False``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, fields
from enum import IntEnum, IntFlag
from typing import Any, ClassVar, NamedTuple, Union

from protocols.records import fast_init

NODE_ID_MAX = 0x3F
CMD_ID_BITS = 5
CMD_ID_MASK = 0x1F
STANDARD_ID_MAX = 0x7FF
#: Filter mask that selects every command of one node (the firmware's own mask).
NODE_MASK = 0x7E0
#: Data length of every reply and of padded commands.
FRAME_LEN = 8


class CmdId(IntEnum):
    """Command identifiers (lower 5 bits of the arbitration ID), firmware 0.5.6 names.

    0x000 and 0x700 are reserved for CANopen coexistence and not used by CAN
    Simple; 0x700 is an arbitration ID (node 0x38, command 0), not a command.
    """

    CANOPEN_NMT = 0x000
    HEARTBEAT = 0x001
    ESTOP = 0x002
    GET_MOTOR_ERROR = 0x003
    GET_ENCODER_ERROR = 0x004
    GET_SENSORLESS_ERROR = 0x005
    SET_AXIS_NODE_ID = 0x006
    SET_AXIS_STATE = 0x007
    SET_AXIS_STARTUP_CONFIG = 0x008
    GET_ENCODER_ESTIMATES = 0x009
    GET_ENCODER_COUNT = 0x00A
    SET_CONTROLLER_MODE = 0x00B
    SET_INPUT_POS = 0x00C
    SET_INPUT_VEL = 0x00D
    SET_INPUT_TORQUE = 0x00E
    SET_LIMITS = 0x00F  # Set_Vel_Limit (one float) in 0.5.1
    START_ANTICOGGING = 0x010
    SET_TRAJ_VEL_LIMIT = 0x011
    SET_TRAJ_ACCEL_LIMITS = 0x012
    SET_TRAJ_INERTIA = 0x013
    GET_IQ = 0x014
    GET_SENSORLESS_ESTIMATES = 0x015
    REBOOT = 0x016
    GET_BUS_VOLTAGE_CURRENT = 0x017  # Get_Vbus_Voltage (one float) before 0.5.6
    CLEAR_ERRORS = 0x018
    SET_LINEAR_COUNT = 0x019
    SET_POS_GAIN = 0x01A
    SET_VEL_GAINS = 0x01B
    GET_ADC_VOLTAGE = 0x01C
    GET_CONTROLLER_ERROR = 0x01D


class AxisState(IntEnum):
    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8
    LOCKIN_SPIN = 9
    ENCODER_DIR_FIND = 10
    HOMING = 11
    ENCODER_HALL_POLARITY_CALIBRATION = 12
    ENCODER_HALL_PHASE_CALIBRATION = 13


class ControlMode(IntEnum):
    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(IntEnum):
    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3
    MIX_CHANNELS = 4
    TRAP_TRAJ = 5
    TORQUE_RAMP = 6
    MIRROR = 7
    TUNING = 8


class AxisError(IntFlag):
    NONE = 0
    INVALID_STATE = 0x1
    MOTOR_FAILED = 0x40
    SENSORLESS_ESTIMATOR_FAILED = 0x80
    ENCODER_FAILED = 0x100
    CONTROLLER_FAILED = 0x200
    WATCHDOG_TIMER_EXPIRED = 0x800
    MIN_ENDSTOP_PRESSED = 0x1000
    MAX_ENDSTOP_PRESSED = 0x2000
    ESTOP_REQUESTED = 0x4000
    HOMING_WITHOUT_ENDSTOP = 0x20000
    OVER_TEMP = 0x40000
    UNKNOWN_POSITION = 0x80000


class MotorError(IntFlag):
    NONE = 0
    PHASE_RESISTANCE_OUT_OF_RANGE = 0x1
    PHASE_INDUCTANCE_OUT_OF_RANGE = 0x2
    DRV_FAULT = 0x8
    CONTROL_DEADLINE_MISSED = 0x10
    MODULATION_MAGNITUDE = 0x80
    CURRENT_SENSE_SATURATION = 0x400
    CURRENT_LIMIT_VIOLATION = 0x1000
    MODULATION_IS_NAN = 0x10000
    MOTOR_THERMISTOR_OVER_TEMP = 0x20000
    FET_THERMISTOR_OVER_TEMP = 0x40000
    TIMER_UPDATE_MISSED = 0x80000
    CURRENT_MEASUREMENT_UNAVAILABLE = 0x100000
    CONTROLLER_FAILED = 0x200000
    I_BUS_OUT_OF_RANGE = 0x400000
    BRAKE_RESISTOR_DISARMED = 0x800000
    SYSTEM_LEVEL = 0x1000000
    BAD_TIMING = 0x2000000
    UNKNOWN_PHASE_ESTIMATE = 0x4000000
    UNKNOWN_PHASE_VEL = 0x8000000
    UNKNOWN_TORQUE = 0x10000000
    UNKNOWN_CURRENT_COMMAND = 0x20000000
    UNKNOWN_CURRENT_MEASUREMENT = 0x40000000
    UNKNOWN_VBUS_VOLTAGE = 0x80000000
    UNKNOWN_VOLTAGE_COMMAND = 0x100000000
    UNKNOWN_GAINS = 0x200000000
    CONTROLLER_INITIALIZING = 0x400000000
    UNBALANCED_PHASES = 0x800000000


class EncoderError(IntFlag):
    NONE = 0
    UNSTABLE_GAIN = 0x1
    CPR_POLEPAIRS_MISMATCH = 0x2
    NO_RESPONSE = 0x4
    UNSUPPORTED_ENCODER_MODE = 0x8
    ILLEGAL_HALL_STATE = 0x10
    INDEX_NOT_FOUND_YET = 0x20
    ABS_SPI_TIMEOUT = 0x40
    ABS_SPI_COM_FAIL = 0x80
    ABS_SPI_NOT_READY = 0x100
    HALL_NOT_CALIBRATED_YET = 0x200


class ControllerError(IntFlag):
    NONE = 0
    OVERSPEED = 0x1
    INVALID_INPUT_MODE = 0x2
    UNSTABLE_GAIN = 0x4
    INVALID_MIRROR_AXIS = 0x8
    INVALID_LOAD_ENCODER = 0x10
    INVALID_ESTIMATE = 0x20
    INVALID_CIRCULAR_RANGE = 0x40
    SPINOUT_DETECTED = 0x80


class Firmware(NamedTuple):
    """An ODrive v3 firmware version; tuples compare in release order."""

    major: int
    minor: int
    patch: int

    @classmethod
    def parse(cls, text: str) -> Firmware:
        """Parse ``"0.5.6"`` (an optional leading ``v`` or ``fw-v`` is accepted)."""
        raw = str(text).strip().removeprefix("fw-").removeprefix("v")
        parts = raw.split(".")
        try:
            version = cls(*(int(p) for p in parts))
        except (TypeError, ValueError):
            raise ValueError(f"firmware {text!r}: expected a version like '0.5.6'") from None
        if not FIRMWARE_OLDEST <= version <= FIRMWARE_NEWEST:
            raise ValueError(
                f"firmware {text!r}: CAN Simple layouts are known for 0.5.1 … 0.5.6 only"
            )
        return version

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}.{self.patch}"


FIRMWARE_OLDEST = Firmware(0, 5, 1)
FIRMWARE_NEWEST = Firmware(0, 5, 6)
#: First firmware that answers a getter sent as a zero-length data frame.
FIRMWARE_DLC0_GETTERS = Firmware(0, 5, 5)
_FW_052, _FW_053, _FW_056 = Firmware(0, 5, 2), Firmware(0, 5, 3), Firmware(0, 5, 6)

#: Commands that exist only from a given firmware on.
_INTRODUCED: dict[CmdId, Firmware] = {
    CmdId.SET_LINEAR_COUNT: Firmware(0, 5, 2),
    CmdId.SET_POS_GAIN: Firmware(0, 5, 4),
    CmdId.SET_VEL_GAINS: Firmware(0, 5, 4),
    CmdId.GET_ADC_VOLTAGE: Firmware(0, 5, 6),
    CmdId.GET_CONTROLLER_ERROR: Firmware(0, 5, 6),
}

#: Call-and-response getters: a request is an RTR frame (any firmware) or, from
#: 0.5.5, a zero-length data frame. Get_ADC_Voltage is not here: its request is
#: a data frame carrying the GPIO number.
GETTERS: frozenset[CmdId] = frozenset(
    {
        CmdId.GET_MOTOR_ERROR,
        CmdId.GET_ENCODER_ERROR,
        CmdId.GET_SENSORLESS_ERROR,
        CmdId.GET_ENCODER_ESTIMATES,
        CmdId.GET_ENCODER_COUNT,
        CmdId.GET_IQ,
        CmdId.GET_SENSORLESS_ESTIMATES,
        CmdId.GET_BUS_VOLTAGE_CURRENT,
        CmdId.GET_CONTROLLER_ERROR,
    }
)


def supports(cmd: CmdId, firmware: Firmware) -> bool:
    """Whether ``firmware`` implements command ``cmd``."""
    return firmware >= _INTRODUCED.get(cmd, FIRMWARE_OLDEST)


# ----------------------------------------------------------------------------- frames


@fast_init
@dataclass(frozen=True, slots=True)
class Frame:
    """One standard-ID CAN frame, independent of any CAN library.

    ``dlc`` is the data length code: ``len(data)`` for a data frame; for a
    remote (RTR) frame it is the length of the reply asked for.
    """

    arbitration_id: int
    data: bytes = b""
    is_remote: bool = False
    dlc: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.arbitration_id <= STANDARD_ID_MAX:
            raise ValueError(f"arbitration_id 0x{self.arbitration_id:X} is not an 11-bit ID")
        if len(self.data) > FRAME_LEN:
            raise ValueError(f"CAN frame data is {len(self.data)} bytes; classic CAN carries 8")
        if self.is_remote:
            if self.data:
                raise ValueError("a remote (RTR) frame carries no data")
            if not 0 <= self.dlc <= FRAME_LEN:
                raise ValueError(f"dlc {self.dlc} is outside 0..{FRAME_LEN}")
        elif self.dlc != len(self.data):
            object.__setattr__(self, "dlc", len(self.data))

    @property
    def node_id(self) -> int:
        return self.arbitration_id >> CMD_ID_BITS

    @property
    def cmd_id(self) -> int:
        return self.arbitration_id & CMD_ID_MASK


def arbitration_id(node_id: int, cmd: int) -> int:
    """``node_id << 5 | cmd``, with both checked against their bit widths."""
    n, c = int(node_id), int(cmd)
    if not 0 <= n <= NODE_ID_MAX:
        raise ValueError(f"node_id {node_id} is outside 0..{NODE_ID_MAX} (6 bits)")
    if not 0 <= c <= CMD_ID_MASK:
        raise ValueError(f"command id {cmd} is outside 0..{CMD_ID_MASK} (5 bits)")
    return n << CMD_ID_BITS | c


def split_id(can_id: int) -> tuple[int, int]:
    """(node_id, cmd_id) of a standard arbitration ID."""
    if not 0 <= can_id <= STANDARD_ID_MAX:
        raise ValueError(f"arbitration_id 0x{can_id:X} is not an 11-bit ID")
    return can_id >> CMD_ID_BITS, can_id & CMD_ID_MASK


# ------------------------------------------------------------------------ value checks


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} = {value!r}: refusing to send a non-finite value to an ODrive")
    if abs(value) > 3.4028234663852886e38:
        raise ValueError(f"{name} = {value!r} does not fit an IEEE-754 single")
    return value


def _int_range(name: str, value: int, lo: int, hi: int) -> int:
    if isinstance(value, float) and not value.is_integer():
        raise ValueError(f"{name} = {value!r} must be an integer")
    value = int(value)
    if not lo <= value <= hi:
        raise ValueError(f"{name} = {value} is outside {lo}..{hi}")
    return value


def _scaled_i16(name: str, value: float, scale: float) -> int:
    raw = round(_finite(name, value) / scale)
    if not -0x8000 <= raw <= 0x7FFF:
        raise ValueError(
            f"{name} = {value} does not fit the int16 × {scale} signal "
            f"({-0x8000 * scale:g} … {0x7FFF * scale:g})"
        )
    return raw


def _pad(payload: bytes) -> bytes:
    return payload.ljust(FRAME_LEN, b"\x00")


# Compiled once: a control tick encodes eight setpoints and decodes a few replies.
_F32 = struct.Struct("<f")
_F32X2 = struct.Struct("<ff")
_F32_I16X2 = struct.Struct("<fhh")
_U32 = struct.Struct("<I")
_U32X2 = struct.Struct("<II")
_U32_U8X4 = struct.Struct("<IBBBB")
_U64 = struct.Struct("<Q")
_I32 = struct.Struct("<i")
_I32X2 = struct.Struct("<ii")
_U8 = struct.Struct("<B")


# ---------------------------------------------------------------- host → axis commands
#
# Each command is a small frozen record; ``encode`` turns it into a Frame. The
# records double as what ``decode_command`` returns, so a simulated node sees
# exactly the types the driver sent.


@fast_init
@dataclass(frozen=True, slots=True)
class Estop:
    CMD: ClassVar[CmdId] = CmdId.ESTOP


@fast_init
@dataclass(frozen=True, slots=True)
class SetAxisNodeId:
    CMD: ClassVar[CmdId] = CmdId.SET_AXIS_NODE_ID
    node_id: int


@fast_init
@dataclass(frozen=True, slots=True)
class SetAxisState:
    CMD: ClassVar[CmdId] = CmdId.SET_AXIS_STATE
    requested_state: AxisState


@fast_init
@dataclass(frozen=True, slots=True)
class SetControllerMode:
    CMD: ClassVar[CmdId] = CmdId.SET_CONTROLLER_MODE
    control_mode: ControlMode
    input_mode: InputMode


@fast_init
@dataclass(frozen=True, slots=True)
class SetInputPos:
    """Position setpoint [turn]; feed-forwards travel as int16 × 0.001."""

    CMD: ClassVar[CmdId] = CmdId.SET_INPUT_POS
    input_pos: float
    vel_ff: float = 0.0  # turn/s
    torque_ff: float = 0.0  # Nm


@fast_init
@dataclass(frozen=True, slots=True)
class SetInputVel:
    CMD: ClassVar[CmdId] = CmdId.SET_INPUT_VEL
    input_vel: float  # turn/s (the 0.5.6 DBC mislabels the unit as rev)
    input_torque_ff: float = 0.0  # Nm


@fast_init
@dataclass(frozen=True, slots=True)
class SetInputTorque:
    CMD: ClassVar[CmdId] = CmdId.SET_INPUT_TORQUE
    input_torque: float  # Nm


@fast_init
@dataclass(frozen=True, slots=True)
class SetLimits:
    """0x00F from 0.5.2 on: velocity limit [turn/s] and current limit [A]."""

    CMD: ClassVar[CmdId] = CmdId.SET_LIMITS
    velocity_limit: float
    current_limit: float


@fast_init
@dataclass(frozen=True, slots=True)
class SetVelLimit:
    """0x00F in 0.5.1: velocity limit [turn/s] only."""

    CMD: ClassVar[CmdId] = CmdId.SET_LIMITS
    velocity_limit: float


@fast_init
@dataclass(frozen=True, slots=True)
class StartAnticogging:
    CMD: ClassVar[CmdId] = CmdId.START_ANTICOGGING


@fast_init
@dataclass(frozen=True, slots=True)
class SetTrajVelLimit:
    CMD: ClassVar[CmdId] = CmdId.SET_TRAJ_VEL_LIMIT
    traj_vel_limit: float


@fast_init
@dataclass(frozen=True, slots=True)
class SetTrajAccelLimits:
    CMD: ClassVar[CmdId] = CmdId.SET_TRAJ_ACCEL_LIMITS
    traj_accel_limit: float
    traj_decel_limit: float


@fast_init
@dataclass(frozen=True, slots=True)
class SetTrajInertia:
    CMD: ClassVar[CmdId] = CmdId.SET_TRAJ_INERTIA
    traj_inertia: float


@fast_init
@dataclass(frozen=True, slots=True)
class Reboot:
    """Resets the whole board (both axes), not one axis."""

    CMD: ClassVar[CmdId] = CmdId.REBOOT


@fast_init
@dataclass(frozen=True, slots=True)
class ClearErrors:
    """0.5.2+ clears every error on the board (both axes); 0.5.1 cleared one axis."""

    CMD: ClassVar[CmdId] = CmdId.CLEAR_ERRORS


@fast_init
@dataclass(frozen=True, slots=True)
class SetLinearCount:
    CMD: ClassVar[CmdId] = CmdId.SET_LINEAR_COUNT
    position: int  # counts


@fast_init
@dataclass(frozen=True, slots=True)
class SetPosGain:
    CMD: ClassVar[CmdId] = CmdId.SET_POS_GAIN
    pos_gain: float


@fast_init
@dataclass(frozen=True, slots=True)
class SetVelGains:
    CMD: ClassVar[CmdId] = CmdId.SET_VEL_GAINS
    vel_gain: float
    vel_integrator_gain: float


@fast_init
@dataclass(frozen=True, slots=True)
class GetAdcVoltage:
    """Get_ADC_Voltage request: a *data* frame whose byte 0 is the GPIO number."""

    CMD: ClassVar[CmdId] = CmdId.GET_ADC_VOLTAGE
    gpio: int


@fast_init
@dataclass(frozen=True, slots=True)
class Request:
    """A getter request (RTR, or a zero-length data frame from 0.5.5)."""

    cmd: CmdId
    remote: bool = True


Command = Union[
    Estop,
    SetAxisNodeId,
    SetAxisState,
    SetControllerMode,
    SetInputPos,
    SetInputVel,
    SetInputTorque,
    SetLimits,
    SetVelLimit,
    StartAnticogging,
    SetTrajVelLimit,
    SetTrajAccelLimits,
    SetTrajInertia,
    Reboot,
    ClearErrors,
    SetLinearCount,
    SetPosGain,
    SetVelGains,
    GetAdcVoltage,
    Request,
]

def _one_float(name: str) -> Callable[[Any], bytes]:
    return lambda c: _F32.pack(_finite(name, getattr(c, name)))


def _two_floats(a: str, b: str) -> Callable[[Any], bytes]:
    return lambda c: _F32X2.pack(_finite(a, getattr(c, a)), _finite(b, getattr(c, b)))


#: Command type -> its unpadded payload; every packer validates every value it packs.
_PAYLOAD: dict[type, Callable[[Any], bytes]] = {
    Estop: lambda c: b"",
    StartAnticogging: lambda c: b"",
    Reboot: lambda c: b"",
    ClearErrors: lambda c: b"",
    SetInputTorque: _one_float("input_torque"),
    SetVelLimit: _one_float("velocity_limit"),
    SetTrajVelLimit: _one_float("traj_vel_limit"),
    SetTrajInertia: _one_float("traj_inertia"),
    SetPosGain: _one_float("pos_gain"),
    SetInputVel: _two_floats("input_vel", "input_torque_ff"),
    SetLimits: _two_floats("velocity_limit", "current_limit"),
    SetTrajAccelLimits: _two_floats("traj_accel_limit", "traj_decel_limit"),
    SetVelGains: _two_floats("vel_gain", "vel_integrator_gain"),
    SetAxisState: lambda c: _U32.pack(AxisState(c.requested_state)),
    SetAxisNodeId: lambda c: _U32.pack(_int_range("node_id", c.node_id, 0, NODE_ID_MAX)),
    SetControllerMode: lambda c: _I32X2.pack(ControlMode(c.control_mode), InputMode(c.input_mode)),
    SetInputPos: lambda c: _F32_I16X2.pack(
        _finite("input_pos", c.input_pos),
        _scaled_i16("vel_ff", c.vel_ff, 0.001),
        _scaled_i16("torque_ff", c.torque_ff, 0.001),
    ),
    SetLinearCount: lambda c: _I32.pack(_int_range("position", c.position, -(2**31), 2**31 - 1)),
    GetAdcVoltage: lambda c: _U8.pack(_int_range("gpio", c.gpio, 0, 255)),
}


def _payload(command: Command) -> bytes:
    """The unpadded payload of a command; validates every value."""
    pack = _PAYLOAD.get(type(command))
    if pack is None:
        raise TypeError(f"not an ODrive command: {command!r}")
    return pack(command)


def encode(node_id: int, command: Command, firmware: Firmware = FIRMWARE_NEWEST) -> Frame:
    """The frame that sends ``command`` to axis ``node_id`` running ``firmware``."""
    if isinstance(command, Request):
        cmd = CmdId(command.cmd)
        if cmd not in GETTERS:
            raise ValueError(f"{cmd.name} is not a call-and-response getter")
        if not supports(cmd, firmware):
            raise ValueError(f"{cmd.name} does not exist before firmware {_INTRODUCED[cmd]}")
        can_id = arbitration_id(node_id, cmd)
        if command.remote:
            return Frame(can_id, b"", is_remote=True, dlc=FRAME_LEN)
        if firmware < FIRMWARE_DLC0_GETTERS:
            raise ValueError(
                f"firmware {firmware} answers getters only to RTR frames (DLC 0 needs 0.5.5+)"
            )
        return Frame(can_id, b"")
    cmd = command.CMD
    if isinstance(command, SetLimits) and firmware < _FW_052:
        raise ValueError("firmware 0.5.1 has Set_Vel_Limit (one float) at 0x00F, not Set_Limits")
    if isinstance(command, SetVelLimit) and firmware >= _FW_052:
        raise ValueError(f"firmware {firmware} has Set_Limits (velocity, current) at 0x00F")
    if cmd in _INTRODUCED and not supports(cmd, firmware):
        raise ValueError(f"{cmd.name} does not exist before firmware {_INTRODUCED[cmd]}")
    payload = _payload(command)
    return Frame(arbitration_id(node_id, cmd), _pad(payload) if payload else b"")


def input_vel_frame(node_id: int, input_vel: float, input_torque_ff: float = 0.0) -> Frame:
    """``encode(node_id, SetInputVel(input_vel, input_torque_ff))``, without building the command
    record: the control tick sends one per velocity axis per tick (every firmware has it)."""
    return Frame(arbitration_id(node_id, CmdId.SET_INPUT_VEL),
                 _F32X2.pack(_finite("input_vel", input_vel), _finite("input_torque_ff", input_torque_ff)))


def input_pos_frame(node_id: int, input_pos: float, vel_ff: float = 0.0, torque_ff: float = 0.0) -> Frame:
    """``encode(node_id, SetInputPos(input_pos, vel_ff, torque_ff))``, the position axes' per-tick frame."""
    return Frame(arbitration_id(node_id, CmdId.SET_INPUT_POS),
                 _F32_I16X2.pack(_finite("input_pos", input_pos), _scaled_i16("vel_ff", vel_ff, 0.001),
                                 _scaled_i16("torque_ff", torque_ff, 0.001)))


def _need(cmd: CmdId, data: bytes, n: int, what: str = "") -> None:
    if len(data) < n:
        raise ValueError(f"{cmd.name}{what} needs {n} data bytes, frame has {len(data)}")


def _set_axis_state(data: bytes, fw: Firmware) -> SetAxisState:
    _need(CmdId.SET_AXIS_STATE, data, 4)
    raw = _I32.unpack_from(data)[0]
    try:
        return SetAxisState(AxisState(raw))
    except ValueError:
        raise ValueError(f"SET_AXIS_STATE carries unknown state {raw}") from None


def _set_controller_mode(data: bytes, fw: Firmware) -> SetControllerMode:
    _need(CmdId.SET_CONTROLLER_MODE, data, 8)
    control, inp = _I32X2.unpack_from(data)
    return SetControllerMode(ControlMode(control), InputMode(inp))


def _set_input_pos(data: bytes, fw: Firmware) -> SetInputPos:
    _need(CmdId.SET_INPUT_POS, data, 8)
    pos, vel_ff, torque_ff = _F32_I16X2.unpack_from(data)
    return SetInputPos(pos, vel_ff * 0.001, torque_ff * 0.001)


def _set_limits(data: bytes, fw: Firmware) -> SetLimits | SetVelLimit:
    if fw < _FW_052:
        _need(CmdId.SET_LIMITS, data, 4)
        return SetVelLimit(*_F32.unpack_from(data))
    _need(CmdId.SET_LIMITS, data, 8)
    return SetLimits(*_F32X2.unpack_from(data))


def _unpacked(cmd: CmdId, layout: struct.Struct, kind: Callable[..., Any]) -> Callable[[bytes, Firmware], Any]:
    def decode(data: bytes, fw: Firmware) -> Any:
        _need(cmd, data, layout.size)
        return kind(*layout.unpack_from(data))
    return decode


def _get_adc_voltage(data: bytes, fw: Firmware) -> GetAdcVoltage:
    _need(CmdId.GET_ADC_VOLTAGE, data, 1)
    return GetAdcVoltage(data[0])


#: Host -> axis command id -> its decoder (ids absent here carry nothing an axis acts on).
_COMMAND_DECODERS: dict[CmdId, Callable[[bytes, Firmware], Any]] = {
    CmdId.ESTOP: lambda data, fw: Estop(),
    CmdId.START_ANTICOGGING: lambda data, fw: StartAnticogging(),
    CmdId.REBOOT: lambda data, fw: Reboot(),
    CmdId.CLEAR_ERRORS: lambda data, fw: ClearErrors(),
    CmdId.SET_AXIS_NODE_ID: _unpacked(CmdId.SET_AXIS_NODE_ID, _U32, SetAxisNodeId),
    CmdId.SET_AXIS_STATE: _set_axis_state,
    CmdId.SET_CONTROLLER_MODE: _set_controller_mode,
    CmdId.SET_INPUT_POS: _set_input_pos,
    CmdId.SET_INPUT_VEL: _unpacked(CmdId.SET_INPUT_VEL, _F32X2, SetInputVel),
    CmdId.SET_INPUT_TORQUE: _unpacked(CmdId.SET_INPUT_TORQUE, _F32, SetInputTorque),
    CmdId.SET_LIMITS: _set_limits,
    CmdId.SET_TRAJ_VEL_LIMIT: _unpacked(CmdId.SET_TRAJ_VEL_LIMIT, _F32, SetTrajVelLimit),
    CmdId.SET_TRAJ_ACCEL_LIMITS: _unpacked(CmdId.SET_TRAJ_ACCEL_LIMITS, _F32X2, SetTrajAccelLimits),
    CmdId.SET_TRAJ_INERTIA: _unpacked(CmdId.SET_TRAJ_INERTIA, _F32, SetTrajInertia),
    CmdId.SET_LINEAR_COUNT: _unpacked(CmdId.SET_LINEAR_COUNT, _I32, SetLinearCount),
    CmdId.SET_POS_GAIN: _unpacked(CmdId.SET_POS_GAIN, _F32, SetPosGain),
    CmdId.SET_VEL_GAINS: _unpacked(CmdId.SET_VEL_GAINS, _F32X2, SetVelGains),
    CmdId.GET_ADC_VOLTAGE: _get_adc_voltage,
}
_CMD_BY_ID: dict[int, CmdId] = {int(c): c for c in CmdId}


def decode_command(frame: Frame, firmware: Firmware = FIRMWARE_NEWEST) -> Command | None:
    """Read a host → axis frame the way firmware ``firmware`` would.

    Returns None for frames the firmware ignores (reserved IDs, Heartbeat sent
    to an axis, a getter the firmware would not answer, unknown commands).
    Raises ``ValueError`` for a frame too short for its command.
    """
    cmd = _CMD_BY_ID.get(frame.arbitration_id & CMD_ID_MASK)
    if cmd is None:
        return None
    if cmd in _INTRODUCED and not supports(cmd, firmware):
        return None
    if cmd in GETTERS:
        if frame.is_remote:
            return Request(cmd, remote=True)
        if frame.dlc == 0 and firmware >= FIRMWARE_DLC0_GETTERS:
            return Request(cmd, remote=False)
        return None
    if frame.is_remote:
        return None
    decode = _COMMAND_DECODERS.get(cmd)
    return None if decode is None else decode(frame.data, firmware)  # type: ignore[no-any-return]


# ------------------------------------------------------------------ axis → host replies


def _state(raw: int) -> AxisState | int:
    try:
        return AxisState(raw)
    except ValueError:
        return raw


@fast_init
@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Cyclic status (default every 100 ms).

    Flags a firmware does not report are ``None``: 0.5.1/0.5.2 send none, and
    0.5.3–0.5.5 report only ``trajectory_done``.
    """

    CMD: ClassVar[CmdId] = CmdId.HEARTBEAT
    axis_error: AxisError
    axis_state: AxisState | int
    motor_error_flag: bool | None = None
    encoder_error_flag: bool | None = None
    controller_error_flag: bool | None = None
    trajectory_done: bool | None = None


@fast_init
@dataclass(frozen=True, slots=True)
class EncoderEstimates:
    """Cyclic (default every 10 ms) or on request: position [turn], velocity [turn/s]."""

    CMD: ClassVar[CmdId] = CmdId.GET_ENCODER_ESTIMATES
    pos_estimate: float
    vel_estimate: float


@fast_init
@dataclass(frozen=True, slots=True)
class MotorErrorReply:
    CMD: ClassVar[CmdId] = CmdId.GET_MOTOR_ERROR
    motor_error: MotorError


@fast_init
@dataclass(frozen=True, slots=True)
class EncoderErrorReply:
    CMD: ClassVar[CmdId] = CmdId.GET_ENCODER_ERROR
    encoder_error: EncoderError


@fast_init
@dataclass(frozen=True, slots=True)
class SensorlessErrorReply:
    CMD: ClassVar[CmdId] = CmdId.GET_SENSORLESS_ERROR
    sensorless_error: int


@fast_init
@dataclass(frozen=True, slots=True)
class ControllerErrorReply:
    CMD: ClassVar[CmdId] = CmdId.GET_CONTROLLER_ERROR
    controller_error: ControllerError


@fast_init
@dataclass(frozen=True, slots=True)
class EncoderCount:
    CMD: ClassVar[CmdId] = CmdId.GET_ENCODER_COUNT
    shadow_count: int
    count_in_cpr: int


@fast_init
@dataclass(frozen=True, slots=True)
class Iq:
    CMD: ClassVar[CmdId] = CmdId.GET_IQ
    iq_setpoint: float
    iq_measured: float


@fast_init
@dataclass(frozen=True, slots=True)
class SensorlessEstimates:
    CMD: ClassVar[CmdId] = CmdId.GET_SENSORLESS_ESTIMATES
    pos_estimate: float
    vel_estimate: float


@fast_init
@dataclass(frozen=True, slots=True)
class BusVoltageCurrent:
    """0x017 reply in 0.5.6 (board level: either node of the board answers)."""

    CMD: ClassVar[CmdId] = CmdId.GET_BUS_VOLTAGE_CURRENT
    bus_voltage: float
    bus_current: float


@fast_init
@dataclass(frozen=True, slots=True)
class VbusVoltage:
    """0x017 reply before 0.5.6 (Get_Vbus_Voltage)."""

    CMD: ClassVar[CmdId] = CmdId.GET_BUS_VOLTAGE_CURRENT
    bus_voltage: float


@fast_init
@dataclass(frozen=True, slots=True)
class AdcVoltage:
    CMD: ClassVar[CmdId] = CmdId.GET_ADC_VOLTAGE
    voltage: float


Reply = Union[
    Heartbeat,
    EncoderEstimates,
    MotorErrorReply,
    EncoderErrorReply,
    SensorlessErrorReply,
    ControllerErrorReply,
    EncoderCount,
    Iq,
    SensorlessEstimates,
    BusVoltageCurrent,
    VbusVoltage,
    AdcVoltage,
]


def encode_reply(node_id: int, reply: Reply, firmware: Firmware = FIRMWARE_NEWEST) -> Frame:
    """The frame an axis running ``firmware`` sends for ``reply`` (always 8 bytes)."""
    if isinstance(reply, Heartbeat):
        state = int(reply.axis_state)
        _int_range("axis_state", state, 0, 255)
        error = _int_range("axis_error", int(reply.axis_error), 0, 2**32 - 1)
        if firmware < Firmware(0, 5, 3):
            data = struct.pack("<II", error, state)
        else:
            traj = 0x80 if reply.trajectory_done else 0
            if firmware < Firmware(0, 5, 6):
                flags = (0, 0, traj)  # motor/encoder bytes reserved, sent as zero
            else:
                flags = (
                    int(bool(reply.motor_error_flag)),
                    int(bool(reply.encoder_error_flag)),
                    int(bool(reply.controller_error_flag)) | traj,
                )
            data = struct.pack("<IBBBB", error, state, *flags)
    elif isinstance(reply, (EncoderEstimates, SensorlessEstimates)):
        data = struct.pack(
            "<ff", _finite("pos_estimate", reply.pos_estimate), _finite("vel_estimate", reply.vel_estimate)
        )
    elif isinstance(reply, MotorErrorReply):
        width = 32 if firmware < Firmware(0, 5, 2) else 64
        value = _int_range("motor_error", int(reply.motor_error), 0, 2**width - 1)
        data = struct.pack("<I" if width == 32 else "<Q", value)
    elif isinstance(reply, (EncoderErrorReply, SensorlessErrorReply, ControllerErrorReply)):
        value = int(getattr(reply, fields(reply)[0].name))
        data = struct.pack("<I", _int_range("error", value, 0, 2**32 - 1))
    elif isinstance(reply, EncoderCount):
        data = struct.pack("<ii", reply.shadow_count, reply.count_in_cpr)
    elif isinstance(reply, Iq):
        data = struct.pack("<ff", _finite("iq_setpoint", reply.iq_setpoint), _finite("iq_measured", reply.iq_measured))
    elif isinstance(reply, BusVoltageCurrent):
        if firmware < Firmware(0, 5, 6):
            raise ValueError(f"firmware {firmware} answers 0x017 with Vbus voltage only")
        data = struct.pack("<ff", _finite("bus_voltage", reply.bus_voltage), _finite("bus_current", reply.bus_current))
    elif isinstance(reply, VbusVoltage):
        if firmware >= Firmware(0, 5, 6):
            raise ValueError("firmware 0.5.6 answers 0x017 with bus voltage and current")
        data = struct.pack("<f", _finite("bus_voltage", reply.bus_voltage))
    elif isinstance(reply, AdcVoltage):
        data = struct.pack("<f", _finite("voltage", reply.voltage))
    else:
        raise TypeError(f"not an ODrive reply: {reply!r}")
    if not supports(reply.CMD, firmware):
        raise ValueError(f"{reply.CMD.name} does not exist before firmware {_INTRODUCED[reply.CMD]}")
    return Frame(arbitration_id(node_id, reply.CMD), _pad(data))


def _heartbeat(data: bytes, fw: Firmware) -> Heartbeat:
    _need(CmdId.HEARTBEAT, data, 8, " reply")
    if fw < _FW_053:
        error, state = _U32X2.unpack_from(data)
        return Heartbeat(AxisError(error), _state(state))
    error, state, motor, encoder, controller = _U32_U8X4.unpack_from(data)
    trajectory_done = bool(controller & 0x80)
    if fw < _FW_056:
        return Heartbeat(AxisError(error), _state(state), trajectory_done=trajectory_done)
    return Heartbeat(
        AxisError(error),
        _state(state),
        motor_error_flag=bool(motor & 0x01),
        encoder_error_flag=bool(encoder & 0x01),
        controller_error_flag=bool(controller & 0x01),
        trajectory_done=trajectory_done,
    )


def _reply(cmd: CmdId, layout: struct.Struct, kind: Callable[..., Any],
           flag: Callable[[int], Any] | None = None) -> Callable[[bytes, Firmware], Any]:
    def decode(data: bytes, fw: Firmware) -> Any:
        _need(cmd, data, layout.size, " reply")
        values = layout.unpack_from(data)
        return kind(flag(values[0])) if flag is not None else kind(*values)
    return decode


def _motor_error(data: bytes, fw: Firmware) -> MotorErrorReply:
    layout = _U32 if fw < _FW_052 else _U64
    _need(CmdId.GET_MOTOR_ERROR, data, layout.size, " reply")
    return MotorErrorReply(MotorError(layout.unpack_from(data)[0]))


def _bus_voltage(data: bytes, fw: Firmware) -> BusVoltageCurrent | VbusVoltage:
    if fw < _FW_056:
        _need(CmdId.GET_BUS_VOLTAGE_CURRENT, data, 4, " reply")
        return VbusVoltage(*_F32.unpack_from(data))
    _need(CmdId.GET_BUS_VOLTAGE_CURRENT, data, 8, " reply")
    return BusVoltageCurrent(*_F32X2.unpack_from(data))


#: Axis -> host command id -> its decoder (ids absent here carry no reply).
_REPLY_DECODERS: dict[int, tuple[CmdId, Callable[[bytes, Firmware], Any]]] = {
    int(cmd): (cmd, fn) for cmd, fn in {
        CmdId.HEARTBEAT: _heartbeat,
        CmdId.GET_ENCODER_ESTIMATES: _reply(CmdId.GET_ENCODER_ESTIMATES, _F32X2, EncoderEstimates),
        CmdId.GET_MOTOR_ERROR: _motor_error,
        CmdId.GET_ENCODER_ERROR: _reply(CmdId.GET_ENCODER_ERROR, _U32, EncoderErrorReply, EncoderError),
        CmdId.GET_SENSORLESS_ERROR: _reply(CmdId.GET_SENSORLESS_ERROR, _U32, SensorlessErrorReply),
        CmdId.GET_CONTROLLER_ERROR: _reply(CmdId.GET_CONTROLLER_ERROR, _U32, ControllerErrorReply, ControllerError),
        CmdId.GET_ENCODER_COUNT: _reply(CmdId.GET_ENCODER_COUNT, _I32X2, EncoderCount),
        CmdId.GET_IQ: _reply(CmdId.GET_IQ, _F32X2, Iq),
        CmdId.GET_SENSORLESS_ESTIMATES: _reply(CmdId.GET_SENSORLESS_ESTIMATES, _F32X2, SensorlessEstimates),
        CmdId.GET_BUS_VOLTAGE_CURRENT: _bus_voltage,
        CmdId.GET_ADC_VOLTAGE: _reply(CmdId.GET_ADC_VOLTAGE, _F32, AdcVoltage),
    }.items()
}


def decode_reply(frame: Frame, firmware: Firmware = FIRMWARE_NEWEST) -> Reply | None:
    """Read an axis → host frame; None for a request, or an ID that carries no reply.

    Raises ``ValueError`` for a reply shorter than its layout.
    """
    if frame.is_remote:
        return None
    return decode_reply_data(frame.arbitration_id, frame.data, firmware)


def decode_reply_data(arbitration_id: int, data: bytes | bytearray, firmware: Firmware = FIRMWARE_NEWEST) -> Reply | None:
    """``decode_reply`` of a data frame given as its identifier and bytes (at most 8, the caller's
    check): the driver's per-frame path, which has no use for a ``Frame`` in between."""
    entry = _REPLY_DECODERS.get(arbitration_id & CMD_ID_MASK)
    if entry is None:
        return None
    cmd, decode = entry
    if cmd in _INTRODUCED and not supports(cmd, firmware):
        return None
    return decode(data, firmware)  # type: ignore[no-any-return]


# ---------------------------------------------------------------------- bus arithmetic


def frame_bits(data_len: int, *, extended: bool = False, worst_case_stuffing: bool = True) -> int:
    """Bits one classic CAN data frame occupies on the wire, interframe space included.

    Fixed part of a standard frame: SOF 1 + ID 11 + RTR 1 + IDE 1 + r0 1 + DLC 4
    + data 8n + CRC 15 + CRC delimiter 1 + ACK 2 + EOF 7 + IFS 3 = 47 + 8n bits.
    Bit stuffing covers SOF … CRC (g + 8n bits, g = 34 standard / 54 extended)
    and adds at most ⌊(g + 8n − 1)/4⌋ bits (Davis et al., "Controller Area
    Network (CAN) schedulability analysis", 2007). An 8-byte standard frame is
    111 bits unstuffed and 135 bits worst case.
    """
    n = _int_range("data_len", data_len, 0, FRAME_LEN)
    g = 54 if extended else 34
    bits = g + 8 * n + 13
    if worst_case_stuffing:
        bits += (g + 8 * n - 1) // 4
    return bits


def bus_load(frames_per_s: dict[int, float], bitrate: int, *, worst_case_stuffing: bool = True) -> float:
    """Fraction of ``bitrate`` used by ``{data_len: frames per second}`` of standard frames."""
    if bitrate <= 0:
        raise ValueError(f"bitrate {bitrate} must be positive")
    bits = sum(rate * frame_bits(n, worst_case_stuffing=worst_case_stuffing) for n, rate in frames_per_s.items())
    return bits / bitrate
