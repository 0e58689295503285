"""The pneumatic link's codec: MAVLink 2 frames of ``pneumatic.xml``, signed both ways. No sockets.

The dialect is defined in ``protocols/pneumatic.xml``; its Python is generated
by pymavlink's mavgen into ``protocols/pneumatic_mavlink.py`` (committed, marked
"do not edit"; ``tests/test_pneumatic_link.py`` regenerates it and compares, so
the two cannot drift). Regenerate with::

    python -m protocols.pneumatic_gen

``PneumaticCodec`` is bytes in, messages out (h11's shape): ``encode_*`` return
the signed frame to send, ``decode(datagram)`` returns the accepted messages and
counts every rejection by reason. What it accepts, in this order:

1. a MAVLink 2 frame (0xFD) with only the signed incompat flag (MAVLink 1 cannot
   be signed, so it is never accepted) — else ``malformed`` / ``unsigned_rejected``;
2. whose CRC, with the message's CRC_EXTRA, matches — else ``crc_errors``
   (line noise, or a peer built from another version of the XML);
3. whose signature, the first 6 bytes of SHA-256(key ‖ frame up to the
   signature), matches — else ``bad_signature``. This is checked *before* the
   replay rule, because pymavlink's own decoder records a stream's timestamp
   before it compares signatures, so one forged frame with a far-future
   timestamp could otherwise lock out the genuine sender;
4. whose signing timestamp is newer than the last one from that (link, system,
   component) stream — else ``replay_rejected`` (pymavlink's rule, kept in
   pymavlink's signing state).

Frames are built and read here, on pymavlink's generated message classes (their
layouts, CRC_EXTRA and ids) and pymavlink's signing state, byte for byte what
pymavlink's own ``pack``/``decode`` produce and accept (tests compare them), without
its per-frame second CRC and second SHA-256 and its generic parser: the gateway
sends a command per joint on every tick.

Signing authenticates and blocks replay; it does not encrypt. The key is 32
bytes shared out of band (a file named in the hardware config) and never sent
over the link. Signing timestamps are, as the MAVLink spec requires, wall-clock
units of 10 µs since 2015-01-01; everything else in the messages is monotonic.
"""

from __future__ import annotations

import hashlib
import struct
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from protocols import pneumatic_mavlink as mav

# A corrupted pressure command must never be accepted, whatever MAV_IGNORE_CRC says.
mav.MAVLINK_IGNORE_CRC = 0

KEY_LEN = 32
_SIGNING_EPOCH_S = 1_420_070_400  # 2015-01-01T00:00:00Z
_HEADER_LEN = mav.HEADER_LEN_V2
_SIG_LEN = mav.MAVLINK_SIGNATURE_BLOCK_LEN
_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_LINK_AND_TIMESTAMP = struct.Struct("<BQ")  # the first 7 bytes are the signature block's link id + 48-bit time
#: pymavlink accepts a new stream's first timestamp at most this far (10 µs units: one minute) behind ours.
_NEW_STREAM_SLACK = 6000 * 1000


def _field_slices(kind: type[mav.MAVLink_message]) -> tuple[tuple[str, int, int, bool], ...]:
    """(name, first wire value, count, is a char array) of each field in constructor order, from the
    generated layout tables (a char[N] field unpacks as one bytes value)."""
    return tuple((name, sum(kind.lengths[:order]), kind.lengths[order], kind.fieldtypes[i] == "char")
                 for i, (name, order) in enumerate(zip(kind.fieldnames, kind.orders)))


_SLICES = {kind.id: _field_slices(kind) for kind in mav.mavlink_map.values()}


def _field_reader(kind: type[mav.MAVLink_message]) -> Any:
    """``values -> {field: value}`` of a kind, from its slices: a scalar as it unpacks, an array as a
    list, a char array without its trailing NULs (what the generic loop over the slices gives, built
    once per kind instead of deciding per field and frame)."""
    slices = _SLICES[kind.id]
    if all(n == 1 and not chars for _, _, n, chars in slices):
        names = tuple(name for name, _, _, _ in slices)
        order = [i for _, i, _, _ in slices]
        if order == list(range(len(order))):
            return lambda values: dict(zip(names, values))

    def read(values: tuple[Any, ...]) -> dict[str, Any]:
        return {name: values[i].rstrip(b"\x00") if chars else values[i] if n == 1 else list(values[i:i + n])
                for name, i, n, chars in slices}
    return read


_READERS = {kind.id: _field_reader(kind) for kind in mav.mavlink_map.values()}
_CRC_EXTRA = {kind.id: bytes((kind.crc_extra,)) for kind in mav.mavlink_map.values()}
#: What pymavlink's message constructors store besides the fields (the same for every message of a kind).
_BOOKKEEPING = {kind.id: {"_fieldnames": kind.fieldnames, "_type": kind.msgname, "_instances": None,
                          "_instance_field": kind.instance_field, "_instance_offset": kind.instance_offset}
                for kind in mav.mavlink_map.values()}


_MCRF4XX = mav.mcrf4xx  # fastcrc's C function when the generated module found it, else None


def _x25(data: bytes) -> int:
    """MAVLink's CRC-16/MCRF4XX of ``data``: what ``mav.x25crc(data).crc`` computes, without its object."""
    return _MCRF4XX(data, 0xFFFF) if _MCRF4XX is not None else mav.x25crc(data).crc  # type: ignore[no-any-return]

PNEU_MODE_VENT = mav.PNEU_MODE_VENT
PNEU_MODE_HOLD = mav.PNEU_MODE_HOLD
PNEU_MODE_TRACK = mav.PNEU_MODE_TRACK
PNEU_ROLE_GATEWAY = mav.PNEU_ROLE_GATEWAY
PNEU_ROLE_CONTROLLER = mav.PNEU_ROLE_CONTROLLER
FAULT_NAMES = {
    mav.PNEU_FAULT_COMMAND_TIMEOUT: "COMMAND_TIMEOUT",
    mav.PNEU_FAULT_SETPOINT_CLAMPED: "SETPOINT_CLAMPED",
    mav.PNEU_FAULT_OVERPRESSURE: "OVERPRESSURE",
    mav.PNEU_FAULT_SENSOR_RANGE: "SENSOR_RANGE",
    mav.PNEU_FAULT_BOARD_LOST: "BOARD_LOST",
    mav.PNEU_FAULT_SUPPLY_LOW: "SUPPLY_LOW",
}
MESSAGE_IDS = (mav.MAVLINK_MSG_ID_PNEU_HEARTBEAT, mav.MAVLINK_MSG_ID_PRESSURE_COMMAND, mav.MAVLINK_MSG_ID_PRESSURE_STATE)

PneuHeartbeat = mav.MAVLink_pneu_heartbeat_message
PressureCommand = mav.MAVLink_pressure_command_message
PressureState = mav.MAVLink_pressure_state_message


def fault_names(flags: int) -> str:
    names = [name for bit, name in FAULT_NAMES.items() if flags & bit]
    rest = flags & ~sum(FAULT_NAMES)
    if rest:
        names.append(f"0x{rest:X}")
    return "|".join(names) or "NONE"


def signing_timestamp(now_s: float | None = None) -> int:
    """MAVLink signing time: 10 µs units since 2015-01-01 (wall clock, by the spec)."""
    return int(((time.time() if now_s is None else now_s) - _SIGNING_EPOCH_S) * 100_000)


@dataclass
class CodecStats:
    received: int = 0
    sent: int = 0
    unsigned_rejected: int = 0
    bad_signature: int = 0
    replay_rejected: int = 0
    crc_errors: int = 0
    malformed: int = 0
    unknown_messages: int = 0
    seq_gaps: int = 0
    _last_seq: dict[tuple[int, int], int] = field(default_factory=dict, repr=False)

    @property
    def rejected(self) -> int:
        return self.unsigned_rejected + self.bad_signature + self.replay_rejected + self.crc_errors + self.malformed


class PneumaticCodec:
    """One endpoint of the link: signs what it encodes, verifies what it decodes."""

    def __init__(self, key: bytes, system_id: int, component_id: int, link_id: int = 0,
                 *, initial_timestamp: int | None = None) -> None:
        if len(key) != KEY_LEN:
            raise ValueError(f"the signing key is {len(key)} bytes; MAVLink 2 signing uses {KEY_LEN}")
        self._key = bytes(key)
        self._mav = mav.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        signing = self._mav.signing
        signing.secret_key = self._key
        signing.sign_outgoing = True
        signing.link_id = link_id
        signing.timestamp = signing_timestamp() if initial_timestamp is None else initial_timestamp
        self.system_id, self.component_id = system_id, component_id
        self.stats = CodecStats()

    # ------------------------------------------------------------------- encoding

    def _pack(self, kind: type[mav.MAVLink_message], *values: Any) -> bytes:
        """One MAVLink 2 frame of ``kind`` (signed unless signing was switched off), as pymavlink packs it."""
        m = self._mav
        signing = m.signing
        payload = kind.unpacker.pack(*values)
        payload = payload.rstrip(b"\x00") or payload[:1]  # MAVLink 2 drops trailing zeros, keeps one byte
        signed = signing.sign_outgoing
        frame = _HEADER.pack(mav.PROTOCOL_MARKER_V2, len(payload), mav.MAVLINK_IFLAG_SIGNED if signed else 0, 0,
                             m.seq, m.srcSystem, m.srcComponent, kind.id & 0xFFFF, kind.id >> 16) + payload
        frame += _CRC.pack(_x25(frame[1:] + bytes((kind.crc_extra,))))
        if signed:
            frame += _LINK_AND_TIMESTAMP.pack(signing.link_id, signing.timestamp)[:7]
            frame += hashlib.sha256(signing.secret_key + frame).digest()[:6]
            signing.timestamp += 1
        m.seq = (m.seq + 1) % 256
        self.stats.sent += 1
        return frame

    def heartbeat(self, time_ns: int, *, role: int, max_pressure: float, fault_flags: int = 0,
                  num_joints: int = 3, chambers_per_joint: int = 4) -> bytes:
        return self._pack(mav.MAVLink_pneu_heartbeat_message,
                          time_ns, max_pressure, fault_flags, role, num_joints, chambers_per_joint)

    def pressure_command(self, time_ns: int, command_seq: int, pressure: Sequence[float], *,
                         target_system: int, target_component: int, joint: int, mode: int) -> bytes:
        p0, p1, p2, p3 = pressure
        return self._pack(mav.MAVLink_pressure_command_message, time_ns, command_seq % 2**32, p0, p1, p2, p3,
                          target_system, target_component, joint, mode)

    def pressure_state(self, time_ns: int, last_command_seq: int, pressure: Sequence[float],
                       setpoint: Sequence[float], valve: Sequence[int], *, fault_flags: int, joint: int,
                       mode: int) -> bytes:
        p0, p1, p2, p3 = pressure
        s0, s1, s2, s3 = setpoint
        v0, v1, v2, v3 = valve
        return self._pack(mav.MAVLink_pressure_state_message, time_ns, last_command_seq % 2**32, p0, p1, p2, p3,
                          s0, s1, s2, s3, v0, v1, v2, v3, fault_flags, joint, mode)

    # ------------------------------------------------------------------- decoding

    def decode(self, datagram: bytes) -> list[mav.MAVLink_message]:
        """Every accepted message in one datagram (a datagram may carry several frames)."""
        out = []
        data = bytes(datagram)
        i = 0
        while i < len(data):
            if data[i] != mav.PROTOCOL_MARKER_V2 or len(data) - i < _HEADER_LEN + 2:
                self.stats.malformed += 1  # MAVLink 1, garbage, or a truncated frame
                break
            length, incompat = data[i + 1], data[i + 2]
            signed = bool(incompat & mav.MAVLINK_IFLAG_SIGNED)
            total = _HEADER_LEN + length + 2 + (_SIG_LEN if signed else 0)
            if len(data) - i < total:
                self.stats.malformed += 1
                break
            frame = data[i:i + total]
            i += total
            message = self._accept(frame, signed, incompat)
            if message is not None:
                out.append(message)
        return out

    def _accept(self, frame: bytes, signed: bool, incompat: int) -> mav.MAVLink_message | None:
        s = self.stats
        if incompat & ~mav.MAVLINK_IFLAG_SIGNED:
            s.malformed += 1
            return None
        if not signed:
            s.unsigned_rejected += 1
            return None
        length = frame[1]
        msg_id = frame[7] | frame[8] << 8 | frame[9] << 16
        kind = mav.mavlink_map.get(msg_id)
        if kind is not None:
            crc = _x25(frame[1:_HEADER_LEN + length] + _CRC_EXTRA[msg_id])
            if crc != int.from_bytes(frame[_HEADER_LEN + length:_HEADER_LEN + length + 2], "little"):
                s.crc_errors += 1
                return None
        if hashlib.sha256(self._key + frame[:-6]).digest()[:6] != frame[-6:]:
            s.bad_signature += 1
            return None
        if kind is None:
            s.unknown_messages += 1
            return None
        if not self._fresh(frame):
            s.replay_rejected += 1  # signature was good: the timestamp went backwards
            return None
        try:
            message = self._message(kind, frame, length, incompat)
        except (struct.error, TypeError, ValueError):
            s.malformed += 1
            return None
        stream = (frame[5], frame[6])
        last = s._last_seq.get(stream)
        if last is not None:
            s.seq_gaps += (frame[4] - last - 1) % 256
        s._last_seq[stream] = frame[4]
        s.received += 1
        return message

    def _fresh(self, frame: bytes) -> bool:
        """pymavlink's replay rule on a frame whose signature is good: its timestamp must be newer
        than the last of its (link, system, component) stream; a new stream's may be at most a
        minute behind ours. Accepting one moves our own signing time up to it."""
        signing = self._mav.signing
        timestamp = int.from_bytes(frame[-12:-6], "little")
        stream_key = (frame[-13], frame[5], frame[6])
        last = signing.stream_timestamps.get(stream_key)
        signing.sig_count += 1
        if (timestamp <= last) if last is not None else (timestamp + _NEW_STREAM_SLACK < signing.timestamp):
            signing.badsig_count += 1
            return False
        signing.stream_timestamps[stream_key] = timestamp
        signing.goodsig_count += 1
        signing.timestamp = max(signing.timestamp, timestamp)
        return True

    @staticmethod
    def _message(kind: type[mav.MAVLink_message], frame: bytes, length: int, incompat: int) -> mav.MAVLink_message:
        """The message object of a verified frame, with the attributes pymavlink's decode gives it
        (filled in directly: pymavlink's constructors only store them)."""
        end = _HEADER_LEN + length
        payload = frame[_HEADER_LEN:end]
        size = kind.unpacker.size
        values = kind.unpacker.unpack(payload[:size] if len(payload) >= size else payload + bytes(size - len(payload)))
        msgbuf = bytearray(frame)
        header = object.__new__(mav.MAVLink_header)
        header.__dict__.update(mlen=length, seq=frame[4], srcSystem=frame[5], srcComponent=frame[6], msgId=kind.id,
                               incompat_flags=incompat, compat_flags=frame[3])
        message = object.__new__(kind)
        attrs = message.__dict__
        attrs.update(_BOOKKEEPING[kind.id])
        attrs.update(_header=header, _payload=msgbuf[6:end], _msgbuf=msgbuf, _crc=int.from_bytes(frame[end:end + 2], "little"),
                     _signed=True, _link_id=frame[-13])
        attrs.update(_READERS[kind.id](values))
        return message
