"""The gateway's two sockets: the command port (ROUTER) and the state stream (PUB).

Only one peer commands the robot: the experiment server that said ``hello`` with role
``experiment_server`` (and, off loopback, whose CURVE key is in the allow-list). Its
``heartbeat`` messages are the deadman signal; nobody else's count. The port never
blocks the loop and never decides anything about safety: it reports when the commanding
server was last heard (``last_heartbeat_ns``), whether the server says its session loop is
stalled (``server_stalled``), why its link is gone (``server_gone``), and hands the loop each
``gateway_command`` to be judged by the supervisor and acked.

The port has no thread: the control loop calls ``service(timeout)`` in the slack of every
tick (its wait for the next deadline is this poll) and from inside a driver's blocking wait,
so one thread touches the sockets and nothing competes with the loop for the interpreter.

Wire rules (protocols/transport.py): DEALER -> ROUTER single frames ``[envelope JSON]``;
PUB multipart ``[topic = type, envelope JSON]``. Replies: ``hello`` -> ``welcome``,
``clock_ping`` -> ``clock_pong`` (answered as soon as it is read, so the pacing wait of
the loop is the socket wait), ``gateway_command`` -> ``gateway_ack`` with the same
``command_id``. A repeated ``command_id`` gets its first ack again and is not re-executed,
so a server may retry a command whose ack it lost.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zmq

from protocols.codec import Encoder, Inbox, Message, negotiate_version
from protocols.links import GATEWAY_COMMAND_PORT, GATEWAY_STATE_PORT, LOOPBACK, is_loopback_host
from protocols.transport import (
    REQUEST_OPTIONS,
    STREAM_OPTIONS,
    AllowListAuthenticator,
    CurveServerKeys,
    SocketMonitor,
    bind,
    curve_required,
    frame_fd,
    frame_peer,
    make_socket,
    send_routed,
    start_authenticator,
)

__all__ = ["CommandPort", "CommandRequest", "PortConfig", "PortError", "HEARTBEAT_INTERVAL_MS", "SERVER_LOOP_STALLED"]

log = logging.getLogger("comanip.gateway.port")

HEARTBEAT_INTERVAL_MS = 50
"""Asked of the server in `welcome`: four heartbeats per 200 ms deadman timeout."""

SERVER_LOOP_STALLED = "loop_stalled"
"""The heartbeat status of a server whose I/O thread is alive but whose session loop has not
turned for longer than its stated bound (1 s): a fault of its own (``server_stalled``)."""

REJECTIONS_MIN_INTERVAL_NS = 100_000_000
"""gateway_state carries the rejection counts when they changed, at most this often (under a flood
they change every frame; 64 peers' counts are a few kB)."""
REJECTIONS_REFRESH_NS = 10_000_000_000
"""...and again this often while any were counted, so a state dropped at the HWM is made good."""

ZAP_DOMAIN = "comanip-gateway"
_EXPECTED = frozenset({"hello", "heartbeat", "clock_ping", "gateway_command", "goodbye"})
_ACK_CACHE = 256


class PortError(ValueError):
    """The port cannot be opened as configured (the message says which option to change)."""


@dataclass(frozen=True, slots=True)
class PortConfig:
    host: str = LOOPBACK
    command_port: int = GATEWAY_COMMAND_PORT
    state_port: int = GATEWAY_STATE_PORT
    curve: str = "auto"  # "auto" = on whenever host is not loopback
    server_keys: CurveServerKeys | None = None
    heartbeat_interval_ms: int = HEARTBEAT_INTERVAL_MS
    takeover_after_s: float = 0.5  # another server may take over once the owner is this silent
    gateway_id: str = "gateway"

    def __post_init__(self) -> None:
        if self.curve not in ("auto", "on", "off"):
            raise PortError(f"--curve must be auto, on or off, got {self.curve!r}")
        if not is_loopback_host(self.host) and self.curve == "off":
            raise PortError(f"binding {self.host} (off loopback) requires CURVE: "
                            "only the experiment server's key may command the robot; drop --curve off")
        if curve_required(self.host, self.curve) and self.server_keys is None:
            raise PortError(f"binding {self.host} needs CURVE keys: give the gateway's secret key file "
                            "and the directory holding the experiment server's public key")


@dataclass(frozen=True, slots=True)
class CommandRequest:
    """One gateway_command from the commanding server, waiting for the loop's verdict."""

    command_id: int
    command: str
    condition: dict[str, Any] | None
    reason: str
    peer: bytes = field(repr=False)
    received_ns: int


@dataclass(slots=True)
class _Peer:
    identity: bytes
    client_id: str
    fd: int | None
    version: int


class CommandPort:
    """Bind both sockets; the loop services them, takes commands, acks them and publishes state.

    Everything runs on the loop's thread: ``service()`` reads what has arrived (a heartbeat is
    stamped when it is read, a clock ping answered at once), and the loop calls it while it waits
    for its next deadline and while a driver waits (an ODrive ``enable()`` waits up to half a
    second for its axes), so the deadman judges the server on its real silence, not on how long
    the loop was busy. ``sockets`` are the poll items, for a poller that also watches devices.
    """

    def __init__(self, config: PortConfig, *, clock_ns: Callable[[], int] = time.monotonic_ns,
                 ctx: zmq.Context | None = None, logger: logging.Logger = log) -> None:
        self.config = config
        self._clock = clock_ns
        self._log = logger
        self._own_ctx = ctx is None
        self._ctx = ctx or zmq.Context()
        self._auth: AllowListAuthenticator | None = None
        keys = config.server_keys if curve_required(config.host, config.curve) else None
        if keys is not None:
            self._auth = start_authenticator(self._ctx, ZAP_DOMAIN, keys.allowed_clients_dir, logger=logger)
        self._router = make_socket(self._ctx, zmq.ROUTER, REQUEST_OPTIONS, server_keys=keys, zap_domain=ZAP_DOMAIN)
        self._pub = make_socket(self._ctx, zmq.PUB, STREAM_OPTIONS, server_keys=keys, zap_domain=ZAP_DOMAIN)
        try:
            self.command_port = bind(self._router, config.host, config.command_port)
            self.state_port = bind(self._pub, config.host, config.state_port)
        except OSError as exc:
            self.close()
            raise PortError(str(exc)) from None
        self._monitor = SocketMonitor(self._router)
        self._poller = zmq.Poller()
        self._poller.register(self._router, zmq.POLLIN)
        self._poller.register(self._monitor.socket, zmq.POLLIN)
        self._inbox = Inbox("gateway.commands", expected=_EXPECTED, logger=logger)
        self._out = Encoder(clock_ns)  # replies on the command link (its own sequence)
        self._out_state = Encoder(clock_ns)  # the state stream (its own sequence)
        self._owner: _Peer | None = None
        self.last_heartbeat_ns: int | None = None
        self.server_stalled = False  # the commanding server's last heartbeat said its loop is stalled
        self.server_gone = ""  # why the last commanding server's link is gone ("" while one is present or none ever was)
        self.heartbeats = 0
        self.ignored = 0  # messages from peers that do not command the robot
        self._pending: list[CommandRequest] = []
        self._acks: OrderedDict[tuple[bytes, int], bytes] = OrderedDict()
        self.curve = keys is not None
        self.supervisor_state = "DISARMED"  # kept current by the loop, for refusals sent from here
        self._rejections_sent: tuple[int, int] | None = None  # (total, clock ns) when gateway_state last carried them

    @property
    def owner(self) -> str | None:
        return self._owner.client_id if self._owner else None

    @property
    def sockets(self) -> tuple[zmq.Socket, ...]:
        """What a poller must watch for this port (the ROUTER and its monitor)."""
        return (self._router, self._monitor.socket)

    # -- reading ----------------------------------------------------------------------
    def service(self, timeout_s: float = 0.0) -> int:
        """Handle what has arrived, waiting up to `timeout_s` for the first message; returns count."""
        if timeout_s > 0:
            self._poller.poll(max(0, int(timeout_s * 1000)))
        return self.handle_ready()

    def handle_ready(self) -> int:
        """Handle everything already waiting on both sockets, without blocking; returns the count."""
        handled = 0
        self._link_events()
        self._let_the_publisher_work()
        while True:
            try:
                frames = self._router.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return handled
            handled += 1
            if len(frames) != 2:
                self._inbox.reject("malformed", f"connection {frames[0].bytes.hex()}: dropped a {len(frames)}-frame "
                                   "message (expected [identity, json])", peer=frame_peer(frames[-1]))
                continue
            self._handle(frames[0].bytes, frames[1])

    def _let_the_publisher_work(self) -> None:
        """Let the state PUB handle what its peers sent it and the connections that closed.

        libzmq does that only on the socket's own thread, when the socket is used: whatever a
        subscriber sends a PUB (its subscriptions, and any other frame, which a PUB drops) waits in
        that connection's pipe until then, up to RCVHWM frames of up to MAX_MESSAGE_BYTES each, and
        a closed connection keeps its buffers. A port that did not publish (the fuzzer's) kept
        +104 MB after 2,500 oversized frames (each closes its connection) and more with every new
        connection; asked here each time the port is serviced (ZMQ_EVENTS runs the socket's command
        queue without sending anything), it keeps under 1 MB (docs/security.md, Fuzzing)."""
        self._pub.getsockopt(zmq.EVENTS)

    def take_commands(self) -> list[CommandRequest]:
        out, self._pending = self._pending, []
        return out

    def _now(self) -> int:
        return self._clock()

    def _handle(self, identity: bytes, frame: zmq.Frame) -> None:
        msg = self._inbox.accept(frame.bytes, peer=frame_peer(frame), detail=f"connection {identity.hex()}")
        if msg is None:
            return
        now = self._now()
        owner = self._owner is not None and self._owner.identity == identity
        if msg.type == "hello":
            self._hello(identity, frame, msg, now)
        elif not owner:
            self.ignored += 1
            if msg.type == "gateway_command":
                self._reply(identity, "gateway_ack", {
                    "command_id": msg.payload["command_id"], "command": msg.payload["command"], "ok": False,
                    "reason": "refused: not the commanding experiment server (send hello first)",
                    "supervisor": self.supervisor_state})
        elif msg.type == "heartbeat":
            self.last_heartbeat_ns = now
            self.heartbeats += 1
            stalled = msg.payload["status"] == SERVER_LOOP_STALLED
            if stalled != self.server_stalled:
                self._log.warning("gateway.commands: %s says its session loop %s", self._owner.client_id,
                                  "is stalled" if stalled else "turns again")
            self.server_stalled = stalled
        elif msg.type == "clock_ping":
            self._reply(identity, "clock_pong", {"ping_id": msg.payload["ping_id"], "t1_ns": msg.payload["t1_ns"],
                                                 "t2_ns": now, "t3_ns": self._now()})
        elif msg.type == "goodbye":
            self._log.info("gateway.commands: %s said goodbye (%s); deadman open", self._owner.client_id,
                           msg.payload["reason"])
            self._drop_owner(f"{self._owner.client_id} said goodbye ({msg.payload['reason'][:64]})")
        elif msg.type == "gateway_command":
            p = msg.payload
            self.last_heartbeat_ns = now  # any message from the server shows it is alive
            cached = self._acks.get((identity, p["command_id"]))
            if cached is None:
                self._pending.append(CommandRequest(p["command_id"], p["command"], p["condition"], p["reason"],
                                                    identity, now))
            else:
                self._send(identity, cached)

    def _hello(self, identity: bytes, frame: zmq.Frame, msg: Message, now: int) -> None:
        p = msg.payload
        version = negotiate_version(p["min_version"], p["max_version"])
        reason = ""
        if p["role"] != "experiment_server":
            reason = f"role {p['role']!r} may not command the robot (only experiment_server)"
        elif version is None:
            reason = f"no common protocol version (client speaks {p['min_version']}..{p['max_version']})"
        elif self._owner is not None and self._owner.identity != identity and self.last_heartbeat_ns is not None \
                and now - self.last_heartbeat_ns <= self.config.takeover_after_s * 1e9:
            reason = f"the gateway is commanded by {self._owner.client_id}; it must say goodbye or go silent first"
        accepted = not reason
        self._reply(identity, "welcome", {
            "accepted": accepted, "version": version if accepted else None, "reason": reason,
            "server_id": self.config.gateway_id, "session_id": None,
            "heartbeat_interval_ms": self.config.heartbeat_interval_ms})
        if not accepted:
            self._inbox.rejection_log.warn("gateway.commands refused_hello", "gateway.commands: refused hello from %s: %s",
                                           p["client_id"], reason)
            return
        if self._owner is None or self._owner.identity != identity:
            self._log.info("gateway.commands: %s (%s) now commands the robot%s", p["client_id"], p["software"],
                           " (CURVE)" if self.curve else "")
            self._acks.clear()
            self.server_stalled = False
        self._owner = _Peer(identity, p["client_id"], frame_fd(frame), version)
        self.last_heartbeat_ns = now
        self.server_gone = ""

    def _link_events(self) -> None:
        for ev in self._monitor.read():
            if ev.kind == "disconnected" and self._owner is not None and ev.fd is not None and ev.fd == self._owner.fd:
                self._log.warning("gateway.commands: link to %s closed; deadman open", self._owner.client_id)
                self._drop_owner(f"the link to {self._owner.client_id} closed")
            elif ev.kind.startswith("handshake_failed"):
                self._inbox.rejection_log.warn(f"gateway.commands {ev.kind}", "gateway.commands: handshake failed (%s) on %s",
                                               ev.kind, ev.endpoint)

    def _drop_owner(self, why: str) -> None:
        self._owner = None
        self.last_heartbeat_ns = None
        self.server_stalled = False
        self.server_gone = why

    # -- writing ----------------------------------------------------------------------
    def ack(self, request: CommandRequest, ok: bool, reason: str, supervisor: str) -> None:
        """Answer one command (from the loop's thread)."""
        self.supervisor_state = supervisor
        data = self._encode("gateway_ack", {"command_id": request.command_id, "command": request.command[:32],
                                            "ok": ok, "reason": reason[:256], "supervisor": supervisor})
        self._acks[(request.peer, request.command_id)] = data
        while len(self._acks) > _ACK_CACHE:
            self._acks.popitem(last=False)
        self._send(request.peer, data)

    def publish(self, type_name: str, payload: dict[str, Any]) -> None:
        """One message on the state stream (never blocks: a slow subscriber loses old frames). A
        gateway_state gets this port's rejection counts when they are due (`_with_rejections`)."""
        if type_name == "gateway_state":
            payload = self._with_rejections(payload)
        data = self._out_state.encode(type_name, payload)
        try:
            self._pub.send_multipart([type_name.encode(), data], flags=zmq.NOBLOCK)
        except zmq.Again:
            pass

    def _with_rejections(self, payload: dict[str, Any]) -> dict[str, Any]:
        """`payload` plus `link_rejections` when this port refused frames and the counts changed since
        they were last sent (at most every REJECTIONS_MIN_INTERVAL_NS) or REJECTIONS_REFRESH_NS passed.
        Why here: the counts stay in the gateway otherwise, and the session's records (manifest.json)
        are written by the server, which hears the gateway only through this stream."""
        total = self._inbox.rejected_total
        if not total:
            return payload
        now = self._now()
        if self._rejections_sent is not None:
            sent_total, sent_ns = self._rejections_sent
            age = now - sent_ns
            if age < REJECTIONS_REFRESH_NS and (total == sent_total or age < REJECTIONS_MIN_INTERVAL_NS):
                return payload
        self._rejections_sent = (total, now)
        return {**payload, "link_rejections": {self._inbox.link: self.rejections()}}

    def _reply(self, identity: bytes, type_name: str, payload: dict[str, Any]) -> None:
        self._send(identity, self._encode(type_name, payload))

    def _encode(self, type_name: str, payload: dict[str, Any]) -> bytes:
        return self._out.encode(type_name, payload)

    def _send(self, identity: bytes, data: bytes) -> None:
        problem = send_routed(self._router, identity, [data])
        if problem:
            self._log.warning("gateway.commands: reply to %s not sent (%s)", identity.hex(), problem)

    @property
    def rejected(self) -> dict[str, int]:
        return dict(self._inbox.rejected)

    def rejections(self) -> dict[str, dict[str, int]]:
        """Rejected frames per peer (address) and reason."""
        return self._inbox.rejections()

    def close(self) -> None:
        inbox = getattr(self, "_inbox", None)
        if inbox is not None:
            inbox.flush_log()
        monitor = getattr(self, "_monitor", None)
        if monitor is not None:
            monitor.close()
        for sock in (getattr(self, "_router", None), getattr(self, "_pub", None)):
            if sock is not None:
                sock.close(0)
        if self._auth is not None:
            self._auth.stop()
        if self._own_ctx:
            self._ctx.term()


def server_keys_from_files(secret_file: str | Path | None, allow_dir: str | Path | None) -> CurveServerKeys | None:
    """CLI helper: both files or neither (one without the other is a mistake worth naming)."""
    if secret_file is None and allow_dir is None:
        return None
    if secret_file is None or allow_dir is None:
        raise PortError("CURVE needs both --curve-secret (the gateway's .key_secret) and "
                        "--curve-allow (directory with the experiment server's .key)")
    try:
        return CurveServerKeys.load(secret_file, allow_dir)
    except (OSError, ValueError) as exc:
        raise PortError(str(exc)) from None
