"""The fuzz suite: property-based tests of the codec and the wire codecs, and a socket fuzzer.

Bounded: Hypothesis runs a fixed number of examples per property (no deadline: the machine is
shared), and the socket fuzzer sends 500 frames of each of 11 kinds to each of the 4 listening
sockets. bench/fuzz.py runs the 100k-frame version. Nothing here is judged on time.
"""

from __future__ import annotations

import json
import math
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocols import netft, odrive_can
from protocols.codec import (INT64_MAX, INT64_MIN, MAX_MESSAGE_BYTES, Encoder, Inbox, ProtocolError, decode,
                             encode_message)
from protocols.schema import message_types

PROPERTY = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ---------------------------------------------------------------------------- the message codec

json_scalars = st.none() | st.booleans() | st.integers(min_value=-(2 ** 70), max_value=2 ** 70) \
    | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=20)
json_values = st.recursive(json_scalars, lambda inner: st.lists(inner, max_size=5)
                           | st.dictionaries(st.text(max_size=10), inner, max_size=5), max_leaves=30)


def finite_everywhere(obj: object) -> bool:
    if isinstance(obj, float):
        return math.isfinite(obj)
    if isinstance(obj, bool):
        return True
    if isinstance(obj, int):
        return INT64_MIN <= obj <= INT64_MAX
    if isinstance(obj, dict):
        return all(finite_everywhere(v) for v in obj.values())
    if isinstance(obj, list):
        return all(finite_everywhere(v) for v in obj)
    return True


@PROPERTY
@given(st.binary(max_size=2048))
def test_any_bytes_are_a_message_or_one_counted_rejection(data):
    inbox = Inbox("fuzz")
    msg = inbox.accept(data, "fuzzer")
    assert (msg is None) == (inbox.rejected_total == 1) and inbox.accepted == (msg is not None)


@PROPERTY
@given(st.sampled_from(sorted(message_types())), json_values, st.integers(), st.integers(),
       st.sampled_from(["", "1e400", "-1e400", "1" * 30, "-" + "9" * 25, "1e308"]))
def test_whatever_decodes_holds_only_finite_numbers_and_int64(type_name, payload, seq, stamp, extra):
    """Any envelope around any JSON value, with numbers typed in as text (overflowing ones too): either a
    ProtocolError subclass, or a message whose every number is a finite double or an int64."""
    text = json.dumps({"type": type_name, "version": 1, "seq": seq, "stamp_ns": stamp, "payload": payload})
    if extra:  # the stamp as typed text, so the parser itself meets the overflowing number
        text = text.replace(f'"stamp_ns": {stamp}', f'"stamp_ns": {extra}', 1)
    try:
        msg = decode(text.encode())
    except ProtocolError:
        return
    assert finite_everywhere(msg.to_dict())


@PROPERTY
@given(st.sampled_from(sorted(message_types())), st.data())
def test_every_example_with_any_stamp_round_trips(type_name, data):
    example = data.draw(st.sampled_from(message_types()[type_name].examples))
    stamp = data.draw(st.integers(min_value=0, max_value=INT64_MAX))
    wire = Encoder(lambda: stamp).encode(type_name, example)
    msg = decode(wire)
    assert msg.payload == example and msg.stamp_ns == stamp and encode_message(msg) == wire


@PROPERTY
@given(st.binary(min_size=1, max_size=64))
def test_frames_over_the_limit_are_refused_by_size_before_parsing(tail):
    frame = b"[" + b" " * MAX_MESSAGE_BYTES + tail
    inbox = Inbox("fuzz")
    assert inbox.accept(frame) is None and dict(inbox.rejected) == {"oversized": 1}


# ---------------------------------------------------------------------------- the wire codecs

@PROPERTY
@given(st.integers(min_value=0, max_value=0x7FF), st.binary(max_size=8),
       st.sampled_from([odrive_can.FIRMWARE_OLDEST, odrive_can.FIRMWARE_DLC0_GETTERS, odrive_can.FIRMWARE_NEWEST]))
def test_odrive_any_frame_decodes_or_raises_value_error_only(can_id, data, firmware):
    frame = odrive_can.Frame(can_id, data)
    for fn in (odrive_can.decode_reply, odrive_can.decode_command):
        try:
            fn(frame, firmware)
        except ValueError:
            pass


@PROPERTY
@given(st.integers(min_value=0, max_value=0x3F), st.floats(width=32, allow_nan=False, allow_infinity=False),
       st.floats(width=32, allow_nan=False, allow_infinity=False))
def test_odrive_input_vel_round_trips_and_refuses_non_finite(node, vel, torque):
    frame = odrive_can.input_vel_frame(node, vel, torque)
    cmd = odrive_can.decode_command(frame)
    assert (cmd.input_vel, cmd.input_torque_ff) == (vel, torque)
    for bad in (math.inf, -math.inf, math.nan):
        with pytest.raises(ValueError):
            odrive_can.input_vel_frame(node, bad)


rdt_records = st.builds(netft.RdtRecord, st.integers(0, 2 ** 32 - 1), st.integers(0, 2 ** 32 - 1),
                        st.integers(0, 2 ** 32 - 1), st.tuples(*[st.integers(-(2 ** 31), 2 ** 31 - 1)] * 6))


@PROPERTY
@given(rdt_records)
def test_netft_records_round_trip(record):
    assert netft.decode_record(netft.encode_record(record)) == record


@PROPERTY
@given(st.binary(max_size=64))
def test_netft_any_datagram_is_a_record_or_a_value_error(data):
    for fn in (netft.decode_record, netft.decode_request):
        try:
            fn(data)
        except (ValueError, struct.error):
            pass


def _pneumatic_pair():  # type: ignore[no-untyped-def]
    from protocols.pneumatic import PneumaticCodec
    key = bytes(range(32))
    return PneumaticCodec(key, 255, 190), PneumaticCodec(key, 1, 1)


@PROPERTY
@given(st.binary(max_size=600))
def test_pneumatic_any_datagram_is_counted_never_raised(data):
    _, gateway = _pneumatic_pair()
    assert gateway.decode(data) == []  # nothing unsigned by the key is ever accepted
    assert gateway.stats.received == 0 and (gateway.stats.rejected >= 1) == bool(data)  # and it is counted


@PROPERTY
@given(st.lists(st.floats(min_value=0, max_value=400, width=32), min_size=4, max_size=4),
       st.integers(0, 2 ** 32 - 1), st.binary(max_size=40), st.integers(0, 300))
def test_pneumatic_signed_command_round_trips_and_any_corruption_is_refused(pressure, seq, garbage, flip):
    server, gateway = _pneumatic_pair()
    frame = server.pressure_command(1, seq, pressure, target_system=1, target_component=1, joint=0, mode=1)
    (msg,) = gateway.decode(frame)
    assert list(msg.pressure) == pressure and msg.command_seq == seq
    corrupted = bytearray(frame)
    corrupted[flip % len(frame)] ^= 0x5A
    _, fresh = _pneumatic_pair()
    assert fresh.decode(bytes(corrupted)) == []  # a changed byte breaks the CRC, the signature or the framing
    assert fresh.decode(garbage) == [] and fresh.stats.received == 0


# ---------------------------------------------------------------------------- every socket

def test_every_socket_survives_every_kind_of_frame_and_still_serves_a_legitimate_peer():
    from comanip import fuzzing
    n = 500
    report = fuzzing.run(n)
    assert report.crashes == [], report.crashes
    assert report.legitimate == {"headset": True, "experiment_server": True}
    for kind in fuzzing.KINDS:
        assert report.frames_per_kind[kind] == 4 * (n if kind != "raw_tcp" else n // 10)
    for sock in ("headset.requests", "gateway.commands"):
        # every frame of a counted kind is one rejection (huge and deeply nested ones too, when libzmq passes them)
        assert sum(report.rejected[sock].values()) >= len(fuzzing.COUNTED) * n, report.rejected[sock]
    assert report.log_lines <= 1000, report.log_lines  # 22,000 frames, a few dozen lines
