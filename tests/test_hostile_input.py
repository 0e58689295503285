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


# ---------------------------------------------------------------------------- no log floods

def test_rejection_log_says_the_first_then_one_summary_per_peer_and_reason_per_interval(caplog):
    now = [100.0]
    inbox = Inbox("headset.requests", clock=lambda: now[0], log_interval_s=10.0)
    caplog.set_level(logging.WARNING, logger="comanip.protocols")
    for _ in range(500):
        inbox.accept(b"garbage", "peer-a")
    inbox.accept(envelope('{"ping_id":1,"t1_ns":5}', stamp="1e400"), "peer-a")  # another reason: its own first line
    inbox.accept(b"garbage", "peer-b")  # another peer: its own first line
    assert [r.getMessage().split(" (")[0] for r in caplog.records] == [
        "headset.requests: rejected message from peer-a", "headset.requests: rejected message from peer-a",
        "headset.requests: rejected message from peer-b"]
    now[0] += 9.9
    inbox.accept(b"garbage", "peer-a")
    assert len(caplog.records) == 3
    now[0] += 0.1
    inbox.accept(b"garbage", "peer-a")
    summary = caplog.records[-1].getMessage()
    assert len(caplog.records) == 4 and "[500 more headset.requests peer-a malformed" in summary
    for _ in range(7):
        inbox.accept(b"garbage", "peer-a")
    inbox.flush_log()
    assert "headset.requests peer-a malformed: 7 more not logged" in caplog.records[-1].getMessage()
    assert dict(inbox.rejected) == {"malformed": 510, "non_finite": 1} and inbox.rejection_log.lines == 5
    assert inbox.rejections() == {"peer-a": {"malformed": 509, "non_finite": 1}, "peer-b": {"malformed": 1}}


def test_peers_beyond_the_limit_are_counted_together_so_neither_counts_nor_log_grow_with_them(caplog):
    from protocols.codec import OTHER_PEERS
    caplog.set_level(logging.WARNING, logger="comanip.protocols")
    inbox = Inbox("gateway.commands", max_peers=4, clock=lambda: 0.0)
    for i in range(1000):
        inbox.accept(b"garbage", f"10.0.0.{i % 250}")
    assert len(inbox.rejections()) == 5 and inbox.rejections()[OTHER_PEERS] == {"malformed": 1000 - 4 * 4}
    assert inbox.rejected_total == 1000 and inbox.rejection_log.lines == len(caplog.records) == 5


def hostile_frames(n: int) -> list[list[bytes]]:
    """n frames of every kind a fuzzer sends: random bytes, truncated JSON, non-finite numbers, wrong part
    counts, unknown types, wrong versions, deep nesting, valid envelope with an invalid payload."""
    import random
    rnd = random.Random(14)
    good = envelope('{"ping_id":1,"t1_ns":5}').decode()
    kinds = [
        lambda: [rnd.randbytes(rnd.randrange(1, 64))],
        lambda: [good[:rnd.randrange(1, len(good) - 1)].encode()],
        lambda: [envelope('{"ping_id":1,"t1_ns":5}', stamp="1e400")],
        lambda: [b"a", b"b"],
        lambda: [envelope("{}", "no_such_type")],
        lambda: [good.replace('"version":1', '"version":9').encode()],
        lambda: [b"[" * 5000],
        lambda: [envelope('{"ping_id":"x","t1_ns":5}')],
    ]
    return [kinds[i % len(kinds)]() for i in range(n)]


def flood(sock: zmq.Socket, frames: list[list[bytes]], counted: callable, service: callable) -> None:
    """Send in batches under the HWM and let the receiver count each batch (one thread, real sockets)."""
    deadline = time.monotonic() + 20 * WAIT_S
    for start in range(0, len(frames), 200):
        for parts in frames[start:start + 200]:
            sock.send_multipart(parts)
        while counted() < min(start + 200, len(frames)):
            assert time.monotonic() < deadline, f"only {counted()} of {start + 200} frames counted"
            service()


def warning_lines(caplog) -> int:
    return sum(1 for r in caplog.records if r.levelno >= logging.WARNING)


N_FLOOD = 10_000
REASONS = 8  # the kinds in hostile_frames, each one reason


def test_ten_thousand_hostile_frames_at_the_headset_link_log_a_bounded_number_of_lines(caplog):
    caplog.set_level(logging.INFO)
    link = HeadsetLink(HeadsetLinkConfig(stream_port=0, request_port=0))
    ctx = zmq.Context()
    raw = make_socket(ctx, zmq.DEALER, REQUEST_OPTIONS)
    raw.connect(connect_url(HOST, link.request_port))
    sim = HeadsetSim(HOST, link.stream_port, link.request_port, client_id="headset-1")
    try:
        t0 = time.monotonic()
        flood(raw, hostile_frames(N_FLOOD), lambda: link.stats().rejected_total, lambda: link.poll(5))
        elapsed = time.monotonic() - t0
        assert link.stats().rejected == {"malformed": 4 * N_FLOOD // 8, "non_finite": N_FLOOD // 8,
                                         "unknown_type": N_FLOOD // 8, "wrong_version": N_FLOOD // 8,
                                         "invalid_payload": N_FLOOD // 8}
        # per reason: the first line, then at most one per 10 s of the flood
        assert warning_lines(caplog) <= REASONS * (2 + elapsed / 10.0)
        sim.connect()
        deadline = time.monotonic() + WAIT_S
        events = []
        while not any(isinstance(e, HeadsetConnected) for e in events):
            assert time.monotonic() < deadline, "the legitimate headset was not welcomed after the flood"
            events += link.poll(2)
            sim.step(2)
        assert link.is_live("headset-1") and sim.welcomed
    finally:
        sim.close(goodbye=False)
        raw.close(0)
        ctx.term()
        link.close()


def test_ten_thousand_hostile_frames_at_the_gateway_command_port_log_a_bounded_number_of_lines(caplog):
    from gateway.command_port import CommandPort, PortConfig
    from protocols.codec import Encoder
    caplog.set_level(logging.INFO)
    port = CommandPort(PortConfig(command_port=0, state_port=0))
    ctx = zmq.Context()
    raw = make_socket(ctx, zmq.DEALER, REQUEST_OPTIONS)
    raw.connect(connect_url(HOST, port.command_port))
    server = make_socket(ctx, zmq.DEALER, REQUEST_OPTIONS)
    server.connect(connect_url(HOST, port.command_port))
    try:
        t0 = time.monotonic()
        flood(raw, hostile_frames(N_FLOOD), lambda: sum(port.rejected.values()), lambda: port.service(0.005))
        elapsed = time.monotonic() - t0
        assert port.rejected == {"malformed": 4 * N_FLOOD // 8, "non_finite": N_FLOOD // 8,
                                 "unknown_type": N_FLOOD // 8, "wrong_version": N_FLOOD // 8,
                                 "invalid_payload": N_FLOOD // 8}
        assert warning_lines(caplog) <= REASONS * (2 + elapsed / 10.0)
        server.send(Encoder().encode("hello", {"client_id": "experiment-server", "role": "experiment_server",
                                               "min_version": 1, "max_version": 1, "software": "test"}))
        deadline = time.monotonic() + WAIT_S
        while not server.poll(0):
            assert time.monotonic() < deadline, "no welcome after the flood"
            port.service(0.005)
        welcome = json.loads(server.recv())
        assert welcome["type"] == "welcome" and welcome["payload"]["accepted"], welcome
        assert port.owner == "experiment-server"
    finally:
        raw.close(0)
        server.close(0)
        port.close()
        ctx.term()


def test_frames_sent_to_the_state_publisher_are_not_kept_while_the_port_does_not_publish():
    """A PUB drops what subscribers send it, but only when its own thread uses it: a port that
    did not publish kept every hostile frame (up to RCVHWM per connection) and every closed
    connection's buffers. Servicing the port must let the PUB do that work."""
    from gateway.command_port import CommandPort, PortConfig
    from comanip.fuzzing import _rss
    from protocols.schema import message_types
    from protocols.transport import STREAM_OPTIONS
    port = CommandPort(PortConfig(command_port=0, state_port=0))
    ctx = zmq.Context()
    frame = b"[" * 30_000 + b"]" * 30_000  # 60 kB: 600 of them kept would be 36 MB
    try:
        before = _rss()
        for _ in range(5):  # a connection each, closed after its frames
            peer = make_socket(ctx, zmq.XSUB, STREAM_OPTIONS)
            peer.connect(connect_url(HOST, port.state_port))
            for _ in range(120 // 12):
                for _ in range(12):  # below the sender's SNDHWM (16), so none is dropped before it is sent
                    peer.send(frame)
                quiet = time.monotonic() + 0.05
                while time.monotonic() < quiet:
                    port.service(0.005)
            peer.close(0)
        quiet = time.monotonic() + 0.2
        while time.monotonic() < quiet:
            port.service(0.005)
        kept_mb = (_rss() - before) / 2 ** 20
        assert kept_mb < 12, f"the state PUB kept {kept_mb:.1f} MB of frames sent to it"
        # The port still publishes to a subscriber that connects afterwards.
        sub = make_socket(ctx, zmq.SUB, STREAM_OPTIONS)
        sub.setsockopt(zmq.SUBSCRIBE, b"gateway_state")
        sub.connect(connect_url(HOST, port.state_port))
        example = message_types()["gateway_state"].examples[0]
        deadline = time.monotonic() + WAIT_S
        while not sub.poll(0):
            assert time.monotonic() < deadline, "no gateway_state reached a subscriber after the flood"
            port.publish("gateway_state", example)
            port.service(0.005)
        assert sub.recv_multipart()[0] == b"gateway_state"
        sub.close(0)
    finally:
        port.close()
        ctx.term()


def test_gateway_state_carries_the_ports_rejection_counts_when_they_change_and_every_10_s():
    from gateway.command_port import REJECTIONS_MIN_INTERVAL_NS, REJECTIONS_REFRESH_NS, CommandPort, PortConfig
    from protocols.codec import decode
    from protocols.schema import message_types
    from protocols.transport import STREAM_OPTIONS
    now = [1_000_000_000]
    port = CommandPort(PortConfig(command_port=0, state_port=0), clock_ns=lambda: now[0])
    ctx = zmq.Context()
    raw = make_socket(ctx, zmq.DEALER, REQUEST_OPTIONS)
    raw.connect(connect_url(HOST, port.command_port))
    sub = make_socket(ctx, zmq.SUB, STREAM_OPTIONS)
    sub.setsockopt(zmq.SUBSCRIBE, b"gateway_state")
    sub.connect(connect_url(HOST, port.state_port))
    example = message_types()["gateway_state"].examples[0]
    marker = 0

    def published() -> dict | None:
        """Publish one state with a fresh tick and return its link_rejections (None when absent)."""
        nonlocal marker
        marker += 1
        port.publish("gateway_state", {**example, "tick": marker})
        deadline = time.monotonic() + WAIT_S
        while True:
            assert time.monotonic() < deadline, "the state did not arrive"
            if sub.poll(10):
                payload = decode(sub.recv_multipart()[1]).payload
                if payload["tick"] == marker:
                    return payload.get("link_rejections")

    def refuse(n: int) -> None:
        start = sum(port.rejected.values())
        for _ in range(n):
            raw.send(b"{not json")
        deadline = time.monotonic() + WAIT_S
        while sum(port.rejected.values()) < start + n:
            assert time.monotonic() < deadline, "the frames were not counted"
            port.service(0.005)

    try:
        deadline = time.monotonic() + WAIT_S
        while True:  # the subscription takes a moment to reach the PUB; nothing refused yet, nothing carried
            assert time.monotonic() < deadline, "the subscriber never got a state"
            port.publish("gateway_state", example)
            if sub.poll(10):
                assert "link_rejections" not in decode(sub.recv_multipart()[1]).payload
                break
        assert published() is None
        refuse(2)
        assert published() == {"gateway.commands": {"127.0.0.1": {"malformed": 2}}}  # changed: sent at once
        assert published() is None  # unchanged
        refuse(1)
        assert published() is None  # changed, but sent less than REJECTIONS_MIN_INTERVAL_NS ago
        now[0] += REJECTIONS_MIN_INTERVAL_NS
        assert published() == {"gateway.commands": {"127.0.0.1": {"malformed": 3}}}
        now[0] += REJECTIONS_REFRESH_NS - 1
        assert published() is None
        now[0] += 1
        assert published() == {"gateway.commands": {"127.0.0.1": {"malformed": 3}}}  # the refresh
    finally:
        raw.close(0)
        sub.close(0)
        port.close()
        ctx.term()


# ---------------------------------------------------------------------------- a key speaks for one headset

def pump_until(link: HeadsetLink, sims: list[HeadsetSim], events: list, cond, what: str):
    deadline = time.monotonic() + WAIT_S
    while not cond():
        assert time.monotonic() < deadline, f"gave up waiting for {what}; events: {events}"
        events += link.poll(2)
        for s in sims:
            s.step(2)


def test_a_curve_key_can_say_hello_only_as_the_client_id_it_was_issued_for(tmp_path, caplog):
    from protocols.keys import create_keypair
    from protocols.transport import CurveClientKeys
    from unity_bridge.server import HeadsetDropped, HeadsetRefused
    caplog.set_level(logging.WARNING, logger="comanip.unity_bridge")
    create_keypair(tmp_path, "server")
    for name in ("headset-1", "headset-2"):
        create_keypair(tmp_path / "clients", name)

    def client_keys(name: str) -> CurveClientKeys:
        return CurveClientKeys.load(tmp_path / f"clients/{name}.key_secret", tmp_path / "server.key")

    link = HeadsetLink(HeadsetLinkConfig(stream_port=0, request_port=0, curve="on", keys_dir=tmp_path))
    real = HeadsetSim(HOST, link.stream_port, link.request_port, client_id="headset-1", keys=client_keys("headset-1"))
    impostor = HeadsetSim(HOST, link.stream_port, link.request_port, client_id="headset-1",
                          keys=client_keys("headset-2"))
    honest_2 = HeadsetSim(HOST, link.stream_port, link.request_port, client_id="headset-2",
                          keys=client_keys("headset-2"))
    sims = [real, impostor, honest_2]
    events: list = []
    try:
        real.connect()
        pump_until(link, [real], events, lambda: real.welcomed, "the real headset-1 welcomed")
        impostor.connect()
        pump_until(link, sims[:2], events, lambda: impostor.welcome is not None, "an answer to the impostor")
        assert not impostor.welcomed and not impostor.welcome.payload["accepted"]
        assert impostor.welcome.payload["reason"].startswith("key_mismatch")
        assert "'headset-2'" in impostor.welcome.payload["reason"]
        assert any(isinstance(e, HeadsetRefused) and e.client_id == "headset-1" for e in events)
        assert not any(isinstance(e, HeadsetDropped) for e in events), events
        assert link.is_live("headset-1") and link.stats().rejected["key_mismatch"] >= 1
        assert [r for r in caplog.records if "key_mismatch" in r.getMessage()][:1], "the refusal is logged"
        honest_2.connect()  # the same key under its own name is welcome
        pump_until(link, sims, events, lambda: honest_2.welcomed, "headset-2 as itself")
        assert link.is_live("headset-1") and link.is_live("headset-2")
    finally:
        for s in sims:
            s.close(goodbye=False)
        link.close()


# ---------------------------------------------------------------------------- loopback is what libzmq binds

@pytest.mark.parametrize("host", ["127.0.0.1", "::1", "[::1]", "localhost", "127.0.0.9", "lo"])
def test_hosts_that_bind_to_loopback_are_loopback(host):
    from protocols.links import bound_address, is_loopback_host
    from protocols.transport import curve_required
    assert is_loopback_host(host) and not curve_required(host, "auto")
    assert bound_address(host) in ("127.0.0.1", "127.0.0.9", "::1")


@pytest.mark.parametrize("host", ["0.0.0.0", "*", "::", "203.0.113.7", "192.168.1.20", "fd00::99",
                                  "no-such-host.invalid", "no-such-interface9", "127.0.0.1.5"])
def test_anything_not_provably_loopback_is_off_loopback_and_needs_curve(host):
    from protocols.links import is_loopback_host
    from protocols.transport import curve_required
    from unity_bridge.config import ConfigError
    assert not is_loopback_host(host) and curve_required(host, "auto")
    with pytest.raises(ConfigError, match="CURVE is required"):
        HeadsetLinkConfig(host=host).server_keys()


def test_a_name_that_looks_like_loopback_is_judged_on_the_address_libzmq_picks():
    """`127.9` is 127.0.0.9 to libzmq (inet_aton), an interface of that name would win; either way the
    decision is the address bound, not the spelling (a string test would also pass 127.evil.example)."""
    from protocols.links import bound_address, is_loopback_host
    assert bound_address("127.9") == "127.0.0.9" and is_loopback_host("127.9")
    assert not is_loopback_host("127.evil.invalid")


# ---------------------------------------------------------------------------- address options: one line, exit 2

BAD_ADDRESS_OPTIONS = [
    ("gateway", "--sim", "--goal-from", "127.0.0.1:6560x"),
    ("gateway", "--sim", "--goal-from", "tcp://:6560"),
    ("gateway", "--sim", "--goal-from", "udp://127.0.0.1:6560"),
    ("gateway", "--sim", "--goal-from", "tcp://127.0.0.1"),
    ("gateway", "--sim", "--bind", "999.1.1.1"),
    ("gateway", "--sim", "--bind", "tcp://127.0.0.1:5571"),
    ("gateway", "--sim", "--command-port", "70000"),
    ("gateway", "--sim", "--state-port", "-1"),
    ("headset-sim", "--connect", "127.0.0.1:99999"),
    ("headset-sim", "--connect", "tcp://127.0.0.1:abc"),
    ("headset-sim", "--connect", "a b"),
    ("headset-sim", "--connect", "[nope]:5560"),
    ("headset-sim", "--request-port", "0"),
    ("serve", "--host", "a;b"),
    ("serve", "--host", "1.2.3.999"),
    ("serve", "--headset-stream-port", "65536"),
    ("serve", "--headset-request-port", "x"),
    ("serve", "--gateway", "10.0.0.1:5571"),
    ("serve", "--gateway", "tcp://10.0.0.1:5571"),
    ("serve", "--gateway-command-port", "0"),
    ("serve", "--gateway-state-port", "99999"),
    ("session", "resume", "--host", "::zz"),
    ("session", "resume", "--gateway", "[::1]:5571"),
]


@pytest.mark.parametrize("argv", BAD_ADDRESS_OPTIONS, ids=" ".join)
def test_every_bad_address_option_is_one_line_and_exit_2_without_a_traceback(argv):
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-m", "comanip", *argv], capture_output=True, text=True, timeout=120,
                         env={**__import__("os").environ, "TELEMETRY_ENABLED": "false"})
    assert out.returncode == 2, out
    assert "Traceback" not in out.stderr and out.stdout == ""
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert argv[-1] in out.stderr  # it names what was wrong


@pytest.mark.parametrize("text, host, port", [
    ("127.0.0.1", "127.0.0.1", 5560), ("127.0.0.1:6560", "127.0.0.1", 6560), ("tcp://127.0.0.1:6560", "127.0.0.1", 6560),
    ("robot-pc", "robot-pc", 5560), ("robot-pc.lab.example:7000", "robot-pc.lab.example", 7000),
    ("[::1]:5560", "[::1]", 5560), ("tcp://[::1]:6000", "[::1]", 6000), ("::1", "::1", 5560), ("lo", "lo", 5560),
])
def test_the_endpoint_forms_the_docs_show_are_accepted(text, host, port):
    from protocols.links import parse_endpoint
    assert parse_endpoint(text, 5560) == parse_endpoint(text, 5560, bind=True)
    ep = parse_endpoint(text, 5560)
    assert (ep.host, ep.port) == (host, port)


def test_goal_from_without_tcp_scheme_is_the_same_endpoint():
    """The issue's `--goal-from 127.0.0.1:6560` (no tcp://) now means tcp://127.0.0.1:6560, not a traceback."""
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-m", "comanip", "gateway", "--sim", "--command-port", "0", "--state-port", "0",
                          "--goal-from", "127.0.0.1:6560", "--duration", "0.3"], capture_output=True, text=True,
                         timeout=120, env={**__import__("os").environ, "TELEMETRY_ENABLED": "false"})
    assert out.returncode == 0 and "Traceback" not in out.stderr, out
