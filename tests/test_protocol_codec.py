"""The codec against the schemas and the shared vectors (no sockets here; see test_headset_link.py)."""

from __future__ import annotations

import json
import logging

import pytest

from protocols import docs, vectors
from protocols.clock import best_estimate, clock_sample
from protocols.codec import (MAX_MESSAGE_BYTES, PROTOCOL_VERSION, Encoder, InvalidPayload, Inbox, Message,
                             MalformedMessage, UnknownType, decode, encode_message, negotiate_version)
from protocols.schema import message_types

VECTORS = vectors.VECTOR_DIR


def load(name: str) -> dict:
    return json.loads((VECTORS / name).read_text(encoding="utf-8"))


@pytest.mark.parametrize("type_name", sorted(message_types()))
def test_every_type_round_trips(type_name):
    mt = message_types()[type_name]
    assert mt.examples, f"protocols/schemas/{type_name}.json needs an example"
    clock = iter(range(5_000, 10**9, 7))
    enc = Encoder(lambda: next(clock))
    for example in mt.examples:
        wire = enc.encode(type_name, example)
        msg = decode(wire)
        assert (msg.type, msg.version, msg.payload) == (type_name, PROTOCOL_VERSION, example)
        assert encode_message(msg) == wire  # decoding loses nothing
    assert decode(enc.encode(type_name, mt.examples[0])).seq == len(mt.examples)


def test_encoder_refuses_a_bad_payload_as_a_local_bug():
    with pytest.raises(InvalidPayload, match="cmo_pose"):
        Encoder().encode("cmo_pose", {"frame_id": "world"})
    with pytest.raises(UnknownType):
        Encoder().encode("teleport", {})
    with pytest.raises(ValueError):  # NaN is not JSON and never leaves this process
        Encoder(validate=False).encode("heartbeat", {"client_id": "h", "status": float("nan")})


def test_every_valid_vector_is_accepted():
    data = load("messages.json")
    assert data["protocol_version"] == PROTOCOL_VERSION and data["max_message_bytes"] == MAX_MESSAGE_BYTES
    inbox = Inbox("vectors")
    covered = set()
    for v in data["valid"]:
        msg = inbox.accept(v["wire"].encode(), "vectors")
        assert msg is not None and msg.type == v["type"], v
        covered.add(v["type"])
    assert covered == set(message_types())
    assert inbox.rejected_total == 0


def test_every_invalid_vector_is_rejected_for_its_stated_reason(caplog):
    caplog.set_level(logging.WARNING, logger="comanip.protocols")
    for v in load("messages.json")["invalid"]:
        inbox = Inbox("vectors")
        assert inbox.accept(v["wire"].encode(), "peer-x") is None, v["name"]
        assert dict(inbox.rejected) == {v["reason"]: 1}, v["name"]
        assert inbox.last_error is not None and inbox.last_error.reason == v["reason"]
    # One line per rejection, saying what and from whom.
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == len(load("messages.json")["invalid"])
    assert all("peer-x" in line and "rejected" in line for line in lines)


def test_hostile_frames_are_rejected_not_raised():
    env = {"type": "heartbeat", "version": 1, "seq": 0, "stamp_ns": 0, "payload": {"client_id": "h", "status": "ok"}}
    cases = {
        b"[" * 20_000: "malformed",                                         # RecursionError in json
        json.dumps({**env, "payload": {"client_id": "h", "status": "x", "deep": [[[]]]}}).encode(): "invalid_payload",
        b"\xff\xfe\x00": "malformed",
        b"[1, 2]": "malformed",
        json.dumps({**env, "seq": True}).encode(): "malformed",
        b'{"type": "heartbeat", "version": 1, "seq": 0, "stamp_ns": 0, "payload": {"client_id": "h", "status": Infinity}}': "malformed",
    }
    for wire, reason in cases.items():
        inbox = Inbox("hostile")
        assert inbox.accept(wire) is None
        assert dict(inbox.rejected) == {reason: 1}, wire[:60]


def test_integral_floats_become_ints_and_unexpected_types_are_named():
    env = {"type": "heartbeat", "version": 1.0, "seq": 3.0, "stamp_ns": 7.0, "payload": {"client_id": "h", "status": "ok"}}
    msg = decode(json.dumps(env).encode())
    assert (msg.version, msg.seq, msg.stamp_ns) == (1, 3, 7) and all(
        type(v) is int for v in (msg.version, msg.seq, msg.stamp_ns))
    inbox = Inbox("headset.requests", expected=frozenset({"hello"}))
    assert inbox.accept(json.dumps({**env, "version": 1}).encode()) is None
    assert dict(inbox.rejected) == {"unexpected_type": 1}
    with pytest.raises(MalformedMessage):
        decode(b"")


def test_version_negotiation():
    assert negotiate_version(1, 1) == 1
    assert negotiate_version(1, 5) == 1
    assert negotiate_version(2, 3) is None
    assert negotiate_version(1, 3, supported=(1, 2)) == 2


def test_clock_vectors_follow_the_ntp_formulas():
    data = load("clock.json")
    for row in data["samples"]:
        t1, t2, t3, t4 = row["t1_ns"], row["t2_ns"], row["t3_ns"], row["t4_ns"]
        assert row["offset_ns"] == ((t2 - t1) + (t3 - t4)) // 2
        assert row["delay_ns"] == (t4 - t1) - (t3 - t2)
    best = min(data["samples"], key=lambda r: r["delay_ns"])
    assert data["burst_best"]["offset_ns"] == best["offset_ns"]
    # A symmetric path recovers the offset exactly; asymmetry biases it by half the difference.
    assert clock_sample(100, 1_000_150, 1_000_160, 210).offset_ns == 1_000_000
    est = best_estimate([clock_sample(0, 5_000_900, 5_000_900, 1_000), clock_sample(0, 5_000_050, 5_000_050, 100)])
    assert (est.offset_ns, est.delay_ns, est.samples) == (5_000_000, 100, 2)


def test_vectors_on_disk_are_up_to_date():
    for name, text in vectors.render_all().items():
        assert (VECTORS / name).read_text(encoding="utf-8") == text, \
            f"protocols/vectors/{name} is stale: run `python -m protocols.vectors`"


def test_protocol_doc_is_up_to_date():
    assert docs.OUTPUT.read_text(encoding="utf-8") == docs.render(), \
        "docs/protocol.md is stale: run `python -m protocols.docs`"


def test_protocol_doc_covers_every_message_and_link():
    text = docs.render()
    for name, mt in message_types().items():
        assert f"### {name}\n" in text
        for link in mt.links:
            assert f"`{link}`" in text
    assert "{{" not in text


def test_message_objects_are_frozen():
    msg = Message("heartbeat", 1, 0, 0, {"client_id": "h", "status": "ok"})
    with pytest.raises(AttributeError):
        msg.seq = 2  # type: ignore[misc]


def test_frame_vectors_convert_both_ways():
    from protocols.frames import position_from_unity, position_to_unity, quaternion_from_unity, quaternion_to_unity

    cases = load("frames.json")["cases"]
    assert cases
    for case in cases:
        p, q = case["protocol"]["position"], case["protocol"]["quaternion"]
        up, uq = case["unity"]["position"], case["unity"]["quaternion"]
        assert list(position_to_unity(*p)) == up and list(quaternion_to_unity(*q)) == uq
        assert list(position_from_unity(*up)) == pytest.approx(p) and list(quaternion_from_unity(*uq)) == pytest.approx(q)
