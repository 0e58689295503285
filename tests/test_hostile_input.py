"""Hostile input at the codec and at the real sockets: refused, counted, never a crash or a log flood."""

from __future__ import annotations

import json
import logging
import time

import pytest
import zmq

from protocols.codec import INT64_MAX, INT64_MIN, Inbox, NonFiniteNumber, IntegerOutOfRange, decode
from protocols.transport import REQUEST_OPTIONS, connect_url, make_socket
from unity_bridge.config import HeadsetLinkConfig
from unity_bridge.headset_sim import HeadsetSim
from unity_bridge.server import HeadsetConnected, HeadsetLink

HOST = "127.0.0.1"
WAIT_S = 30.0  # generous: the machine is shared; nothing here is a timing assertion


def envelope(payload_json: str, type_name: str = "clock_ping", seq: str = "0", stamp: str = "0") -> bytes:
    """A raw frame written by hand, so numbers reach the parser exactly as typed."""
    return (f'{{"type":"{type_name}","version":1,"seq":{seq},"stamp_ns":{stamp},'
            f'"payload":{payload_json}}}').encode()


ALIGNMENT = ('{{"pairs":[{{"tracking":{{"x":{x},"y":0.0,"z":0.0}},"headset":{{"x":1.0,"y":2.0,"z":0.0}}}},'
             '{{"tracking":{{"x":1,"y":0,"z":0}},"headset":{{"x":1,"y":3,"z":0}}}},'
             '{{"tracking":{{"x":0,"y":1,"z":0}},"headset":{{"x":0,"y":2,"z":0}}}}]}}')


@pytest.mark.parametrize("wire, reason", [
    (envelope('{"ping_id":1,"t1_ns":5}', stamp="1e400"), "non_finite"),
    (envelope(ALIGNMENT.format(x="1e400"), "alignment_points"), "non_finite"),
    (envelope(ALIGNMENT.format(x="-1e400"), "alignment_points"), "non_finite"),
    (envelope(ALIGNMENT.format(x="1" + "0" * 400 + ".5"), "alignment_points"), "non_finite"),
    (envelope(ALIGNMENT.format(x="NaN"), "alignment_points"), "malformed"),
    (envelope(ALIGNMENT.format(x="-Infinity"), "alignment_points"), "malformed"),
    (envelope('{"ping_id":1,"t1_ns":5}', seq=str(INT64_MAX + 1)), "integer_out_of_range"),
    (envelope('{"ping_id":1,"t1_ns":%d}' % (INT64_MIN - 1)), "integer_out_of_range"),
    (envelope('{"ping_id":1,"t1_ns":%s}' % ("9" * 5000)), "integer_out_of_range"),  # int() itself would raise
])
def test_numbers_that_are_not_finite_doubles_or_int64_are_refused_and_counted(wire, reason):
    inbox = Inbox("headset.requests")
    assert inbox.accept(wire, "raw") is None
    assert dict(inbox.rejected) == {reason: 1}
    assert inbox.last_error is not None and inbox.last_error.reason == reason


def test_the_extremes_that_are_finite_still_pass():
    msg = decode(envelope(ALIGNMENT.format(x="1.7976931348623157e308"), "alignment_points",
                          seq=str(INT64_MAX), stamp="0"))
    assert msg.seq == INT64_MAX and msg.payload["pairs"][0]["tracking"]["x"] == 1.7976931348623157e308
    assert decode(envelope(ALIGNMENT.format(x="1e-400"), "alignment_points")).payload["pairs"][0]["tracking"]["x"] == 0.0
    with pytest.raises(NonFiniteNumber):
        decode(envelope(ALIGNMENT.format(x="1e309"), "alignment_points"))
    with pytest.raises(IntegerOutOfRange):
        decode(envelope('{"ping_id":1,"t1_ns":5}', seq="-" + "9" * 30))


def test_non_finite_frames_on_the_real_request_socket_are_counted_and_a_headset_still_works():
    link = HeadsetLink(HeadsetLinkConfig(stream_port=0, request_port=0))
    ctx = zmq.Context()
    raw = make_socket(ctx, zmq.DEALER, REQUEST_OPTIONS)
    raw.connect(connect_url(HOST, link.request_port))
    sim = HeadsetSim(HOST, link.stream_port, link.request_port, client_id="headset-1")
    try:
        for x in ("1e400", "-1e400"):
            raw.send(envelope(ALIGNMENT.format(x=x), "alignment_points"))
        raw.send(envelope('{"ping_id":1,"t1_ns":%s}' % ("9" * 5000)))
        deadline = time.monotonic() + WAIT_S
        while link.stats().rejected_total < 3 and time.monotonic() < deadline:
            link.poll(5)
        assert link.stats().rejected == {"non_finite": 2, "integer_out_of_range": 1}
        sim.connect()
        events = []
        while not any(isinstance(e, HeadsetConnected) for e in events) and time.monotonic() < deadline:
            events += link.poll(2)
            sim.step(2)
        assert sim.welcomed and link.is_live("headset-1")
    finally:
        sim.close(goodbye=False)
        raw.close(0)
        ctx.term()
        link.close()
