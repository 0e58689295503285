"""A socket fuzzer for the four sockets that listen: hostile frames of every kind, then a legitimate peer.

In `comanip`, the room that wires the others together: it starts the headset link and the gateway's
command port side by side (docs/architecture.md).

The sockets are the real ones, bound on loopback in this process by the real classes: the headset
link's request ROUTER and stream XPUB (`unity_bridge.server.HeadsetLink`) and the gateway's command
ROUTER and state PUB (`gateway.command_port.CommandPort`). The hostile peers are raw pyzmq sockets
(DEALER for the ROUTERs, XSUB for the publishers, which may send them anything) and plain TCP
connections that never speak ZMTP. After the flood a legitimate headset must still be welcomed and
answered and receive the stream, and a legitimate experiment server must still be welcomed by the
gateway, answered and receive its state stream.

`run` returns a `FuzzReport` (frames sent, exceptions raised while serving, log lines written, RSS
growth, rejections counted per socket). tests/test_fuzz.py runs a few thousand frames of every kind;
bench/fuzz.py the 100k-frame version. No timing is judged here: deadlines only stop a hang.
"""

from __future__ import annotations

import json
import logging
import random
import socket
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zmq

from protocols.codec import MAX_MESSAGE_BYTES, Encoder
from protocols.schema import message_types
from protocols.transport import REQUEST_OPTIONS, STREAM_OPTIONS, connect_url, make_socket

HOST = "127.0.0.1"
KINDS = ("random_bytes", "truncated_json", "huge", "wrong_types", "non_finite", "deep_nesting",
         "invalid_payload", "wrong_version", "wrong_parts", "unknown_type", "raw_tcp")
"""Every kind of hostile frame, each sent to every socket."""
SOCKETS = ("headset.requests", "headset.stream", "gateway.commands", "gateway.state")
COUNTED = frozenset(KINDS) - {"huge", "raw_tcp"}
"""Kinds a ROUTER's codec must count one rejection each for (a huge frame is dropped by libzmq's
ZMQ_MAXMSGSIZE with its connection, raw TCP never completes a ZMTP handshake)."""
DEADLINE_S = 600.0  # stops a hang; nothing is judged on time


def _envelope(type_name: str, payload_json: str, *, version: str = "1", seq: str = "0", stamp: str = "0") -> bytes:
    return (f'{{"type":"{type_name}","version":{version},"seq":{seq},"stamp_ns":{stamp},'
            f'"payload":{payload_json}}}').encode()


def hostile_parts(kind: str, rnd: random.Random) -> list[bytes]:
    """One message of `kind` as ZeroMQ frames (for a ROUTER: what a DEALER sends)."""
    ping = '{"ping_id":1,"t1_ns":5}'
    if kind == "random_bytes":
        return [rnd.randbytes(rnd.randrange(1, 256))]
    if kind == "truncated_json":
        good = _envelope("clock_ping", ping)
        return [good[:rnd.randrange(1, len(good) - 1)]]
    if kind == "huge":
        return [b"{" + b" " * (MAX_MESSAGE_BYTES * 2) + b"}"]
    if kind == "wrong_types":
        return [rnd.choice([_envelope("clock_ping", ping, seq='"x"'), _envelope("clock_ping", ping, version="true"),
                            b'{"type":7,"version":1,"seq":0,"stamp_ns":0,"payload":{}}',
                            _envelope("clock_ping", "[1,2]"), b"[]", b'"hello"', b"null"])]
    if kind == "non_finite":
        return [rnd.choice([_envelope("clock_ping", ping, stamp="1e400"), _envelope("clock_ping", ping, stamp="-1e400"),
                            _envelope("clock_ping", '{"ping_id":1,"t1_ns":%s}' % ("9" * rnd.randrange(20, 5000))),
                            _envelope("clock_ping", ping, seq=str(2 ** 63)), b'{"x":NaN}', b'{"x":-Infinity}'])]
    if kind == "deep_nesting":
        depth = rnd.randrange(1_000, 20_000)
        return [rnd.choice([b"[" * depth + b"]" * depth, b'{"a":' * depth + b"1" + b"}" * depth])]
    if kind == "invalid_payload":
        return [rnd.choice([_envelope("clock_ping", '{"ping_id":"x","t1_ns":5}'), _envelope("hello", "{}"),
                            _envelope("heartbeat", '{"client_id":"h","status":"ok","extra":[[[]]]}'),
                            _envelope("gateway_command", '{"command_id":1,"command":"fly","condition":null,"reason":""}')])]
    if kind == "wrong_version":
        return [_envelope("clock_ping", ping, version=str(rnd.choice([0, 2, 9, 255, -1])))]
    if kind == "wrong_parts":
        return [b"a"] * rnd.randrange(2, 6)
    if kind == "unknown_type":
        return [_envelope(rnd.choice(["teleport", "no_such_type", "", "x" * 60]), "{}")]
    raise ValueError(f"no such kind {kind!r}")


@dataclass
class FuzzReport:
    frames: Counter[str] = field(default_factory=Counter)  # per socket
    frames_per_kind: Counter[str] = field(default_factory=Counter)
    rejected: dict[str, dict[str, int]] = field(default_factory=dict)  # ROUTER sockets: per reason
    crashes: list[str] = field(default_factory=list)  # exceptions raised while serving a socket
    log_lines: int = 0  # WARNING and above, from every comanip logger
    rss_before: int = 0
    rss_after: int = 0
    legitimate: dict[str, bool] = field(default_factory=dict)
    elapsed_s: float = 0.0

    @property
    def total_frames(self) -> int:
        return sum(self.frames.values())

    def to_dict(self) -> dict[str, Any]:
        return {"frames": self.total_frames, "frames_per_socket": dict(self.frames),
                "frames_per_kind": dict(self.frames_per_kind), "rejected": self.rejected,
                "crashes": len(self.crashes), "crash_messages": self.crashes[:10], "log_lines": self.log_lines,
                "rss_growth_mb": round((self.rss_after - self.rss_before) / 2 ** 20, 1),
                "legitimate_peers_served": self.legitimate, "elapsed_s": round(self.elapsed_s, 1)}


class _LineCounter(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.lines = 0

    def emit(self, record: logging.LogRecord) -> None:
        self.lines += 1


def _rss() -> int:
    """Resident memory held now: after a collection and glibc's malloc_trim, so memory freed but kept by
    the allocator (the hostile senders' queues of huge frames live in this process too) is not counted."""
    import ctypes
    import gc

    import psutil

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass  # not glibc: the figure includes the allocator's free lists
    return int(psutil.Process().memory_info().rss)


class _Target:
    """One listening socket: how to reach it, how to let its owner serve it, what it counted."""

    def __init__(self, name: str, port: int, peer_kind: int, serve: Callable[[], None],
                 counted: Callable[[], int] | None) -> None:
        self.name, self.port, self.peer_kind, self.serve, self.counted = name, port, peer_kind, serve, counted


def run(frames_per_kind_per_socket: int = 300, *, seed: int = 14, batch: int = 200, warmup: int = 0,
        progress: Callable[[str], None] | None = None) -> FuzzReport:
    """Fuzz the four sockets with `frames_per_kind_per_socket` frames of every kind each, then check a
    legitimate headset and a legitimate experiment server are still served. `warmup` frames of every
    kind go first, outside the report, so its RSS growth is what the flood kept, not the allocator's
    first buffers (the first huge frames, libzmq's queues, the validators' caches)."""
    from gateway.command_port import CommandPort, PortConfig
    from unity_bridge.config import HeadsetLinkConfig
    from unity_bridge.server import HeadsetLink

    report = FuzzReport()
    counter = _LineCounter()
    comanip_log = logging.getLogger("comanip")
    comanip_log.addHandler(counter)
    rnd = random.Random(seed)
    ctx = zmq.Context()
    link = HeadsetLink(HeadsetLinkConfig(stream_port=0, request_port=0))
    port = CommandPort(PortConfig(command_port=0, state_port=0))
    t0 = time.monotonic()

    def guarded(name: str, fn: Callable[[], Any]) -> Callable[[], None]:
        def serve() -> None:
            try:
                fn()
            except Exception as exc:  # noqa: BLE001 - a crash is what the fuzzer reports
                report.crashes.append(f"{name}: {type(exc).__name__}: {exc}")
        return serve

    serve_headset = guarded("headset", lambda: link.poll(1))
    serve_gateway = guarded("gateway", lambda: port.service(0.001))
    targets = [
        _Target("headset.requests", link.request_port, zmq.DEALER, serve_headset, lambda: link.stats().rejected_total),
        _Target("headset.stream", link.stream_port, zmq.XSUB, serve_headset, None),
        _Target("gateway.commands", port.command_port, zmq.DEALER, serve_gateway, lambda: sum(port.rejected.values())),
        _Target("gateway.state", port.state_port, zmq.XSUB, serve_gateway, None),
    ]
    try:
        if warmup:
            for target in targets:
                _flood(ctx, target, warmup, rnd, batch, FuzzReport())
        warm_counts = (dict(link.stats().rejected), dict(port.rejected))
        report.rss_before = _rss()
        for target in targets:
            _flood(ctx, target, frames_per_kind_per_socket, rnd, batch, report)
            if progress:
                progress(f"{target.name}: {report.frames[target.name]} frames")
        report.rejected = {"headset.requests": dict(link.stats().rejected), "gateway.commands": dict(port.rejected)}
        if warmup:  # the warm-up's own rejections are not the flood's
            report.rejected = {k: {r: n - warm.get(r, 0) for r, n in v.items() if n - warm.get(r, 0)}
                               for (k, v), warm in zip(report.rejected.items(), warm_counts)}
        report.rss_after = _rss()  # before the legitimate peers (their imports are not the flood's memory)
        report.legitimate["headset"] = _legitimate_headset(link, serve_headset)
        report.legitimate["experiment_server"] = _legitimate_server(ctx, port, serve_gateway)
    finally:
        link.close()
        port.close()
        ctx.term()
        comanip_log.removeHandler(counter)
        report.log_lines = counter.lines
        report.elapsed_s = time.monotonic() - t0
    return report


def _flood(ctx: zmq.Context, target: _Target, n: int, rnd: random.Random, batch: int, report: FuzzReport) -> None:
    """n frames of every kind at one socket: the counted kinds in batches the owner must count before the
    next (so nothing is lost at a high-water mark), huge frames and raw TCP on connections of their own."""
    options = REQUEST_OPTIONS if target.peer_kind == zmq.DEALER else STREAM_OPTIONS
    peer = make_socket(ctx, target.peer_kind, options)
    peer.connect(connect_url(HOST, target.port))
    deadline = time.monotonic() + DEADLINE_S
    try:
        for kind in KINDS:
            if kind == "raw_tcp":
                for _ in range(max(1, n // 10)):  # a TCP connection each: fewer, still every one refused
                    _raw_tcp(target.port, rnd.randbytes(rnd.randrange(1, 128)))
                    report.frames[target.name] += 1
                    report.frames_per_kind[kind] += 1
                    target.serve()
                continue
            sender = peer
            if kind == "huge":  # libzmq drops the connection that sent it: use one of its own
                sender = make_socket(ctx, target.peer_kind, options)
                sender.connect(connect_url(HOST, target.port))
            sent = 0
            while sent < n:
                start = target.counted() if target.counted else 0
                this = min(batch, n - sent)
                for _ in range(this):
                    parts = hostile_parts(kind, rnd)
                    if target.peer_kind == zmq.XSUB and rnd.random() < 0.2:
                        parts = [bytes([rnd.choice((0, 1))]) + rnd.randbytes(rnd.randrange(0, 16))]  # (un)subscribe
                    sender.send_multipart(parts)
                report.frames[target.name] += this
                report.frames_per_kind[kind] += this
                sent += this
                want = start + this if target.counted and kind in COUNTED else None
                quiet_until = time.monotonic() + 0.05
                while True:
                    target.serve()
                    if want is not None:
                        if target.counted() >= want:
                            break
                    elif time.monotonic() >= quiet_until:
                        break
                    if time.monotonic() > deadline:
                        raise TimeoutError(f"{target.name}: {kind} frames not served within {DEADLINE_S:g} s")
            if sender is not peer:
                sender.close(0)
    finally:
        peer.close(0)


def _raw_tcp(port: int, data: bytes) -> None:
    """A connection that sends bytes that are not ZMTP and closes."""
    with socket.create_connection((HOST, port), timeout=5) as s:
        try:
            s.sendall(data)
        except OSError:
            pass  # the socket may refuse it and close first: that is the point


def _wait(cond: Callable[[], Any], serve: Callable[[], None], also: Callable[[], None] = lambda: None) -> bool:
    end = time.monotonic() + 60.0
    while time.monotonic() < end:
        serve()
        also()
        if cond():
            return True
    return False


def _legitimate_headset(link: Any, serve: Callable[[], None]) -> bool:
    """A headset is welcomed, a clock-sync burst completes (requests and replies both ways), and it gets the stream."""
    from unity_bridge.headset_sim import HeadsetSim

    sim = HeadsetSim(HOST, link.stream_port, link.request_port, client_id="headset-1")
    try:
        sim.connect()
        welcomed = _wait(lambda: sim.welcomed and link.is_live("headset-1"), serve, lambda: sim.step(1))
        state = {"session_id": "S-FUZZ", "participant_id": "P-FUZZ", "state": "consent", "set_index": None,
                 "n_sets": 16, "task_index": None, "n_tasks": 8, "paused": False}
        link.publish("session_state", state)
        streamed = _wait(lambda: "session_state" in sim.latest, serve, lambda: sim.step(1))
        # The server's clock pings answered by the headset and turned into an estimate: requests both ways.
        answered = _wait(lambda: any(c.client_id == "headset-1" and c.estimate is not None for c in link.clients()),
                         serve, lambda: sim.step(1))
        return bool(welcomed and streamed and answered)
    finally:
        sim.close(goodbye=False)


def _legitimate_server(ctx: zmq.Context, port: Any, serve: Callable[[], None]) -> bool:
    """An experiment server is welcomed as the commanding peer, its clock ping answered, its SUB fed."""
    dealer = make_socket(ctx, zmq.DEALER, REQUEST_OPTIONS)
    sub = make_socket(ctx, zmq.SUB, STREAM_OPTIONS)
    sub.setsockopt(zmq.SUBSCRIBE, b"gateway_state")
    try:
        dealer.connect(connect_url(HOST, port.command_port))
        sub.connect(connect_url(HOST, port.state_port))
        enc = Encoder()
        dealer.send(enc.encode("hello", {"client_id": "experiment-server", "role": "experiment_server",
                                         "min_version": 1, "max_version": 1, "software": "fuzz"}))
        replies: list[dict[str, Any]] = []

        def read() -> None:
            while dealer.poll(0):
                replies.append(json.loads(dealer.recv()))
        welcomed = _wait(lambda: any(r["type"] == "welcome" and r["payload"]["accepted"] for r in replies), serve, read)
        dealer.send(enc.encode("clock_ping", {"ping_id": 7, "t1_ns": 1}))
        answered = _wait(lambda: any(r["type"] == "clock_pong" and r["payload"]["ping_id"] == 7 for r in replies),
                         serve, read)
        example = message_types()["gateway_state"].examples[0]
        got: list[bytes] = []

        def publish_and_read() -> None:
            port.publish("gateway_state", example)  # a SUB's subscription takes a moment: publish until seen
            while sub.poll(0):
                got.append(sub.recv_multipart()[0])
        streamed = _wait(lambda: bool(got), serve, publish_and_read)
        return bool(welcomed and answered and streamed and port.owner == "experiment-server")
    finally:
        dealer.close(0)
        sub.close(0)
