"""The experiment server's end of the gateway link.

Two sockets, both connecting to the gateway (docs/protocol.md):

* DEALER to the gateway's command port (ROUTER, default 5571): `hello` (role
  experiment_server) until `welcome`; then a `heartbeat` every `heartbeat_interval_ms` the
  gateway asked for — this heartbeat is the robot's deadman signal, so it is sent from the
  runner's own loop (`poll`), never from a helper thread: if the server hangs, the heartbeats
  stop and the gateway stops the base; `gateway_command`s with a fresh `command_id`, each
  answered by a `gateway_ack` (resent with the same id if the ack is late: the gateway answers
  a repeated id with its first ack and does not execute it twice); clock-sync bursts.
* SUB to the gateway's state stream (PUB, default 5570): every `gateway_state`, with its receive
  time on the server clock. The latest CMO pose is kept for the session.

Bring your own loop: `poll(timeout_ms)` does all pending work and returns what happened.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zmq

from protocols.clock import ClockEstimate, ClockSample, best_estimate, clock_sample
from protocols.codec import PROTOCOL_VERSION, Encoder, Inbox, Message, encode_message
from protocols.links import GATEWAY_COMMAND_PORT, GATEWAY_STATE_PORT, LOOPBACK
from protocols.poses import planar
from protocols.transport import (REQUEST_OPTIONS, STREAM_OPTIONS, CurveClientKeys, SocketMonitor, connect_url,
                                 make_socket)

__all__ = ["GatewayAcked", "GatewayClock", "GatewayHealth", "GatewayLink", "GatewayLost", "GatewayState",
           "GatewayWelcomed", "READY_SUPERVISOR"]

log = logging.getLogger("comanip.gateway_link")

SOFTWARE = "comanip-experiment-server 0.1.0"
READY_SUPERVISOR = "RUNNING"
"""The supervisor state in which the base follows the participant: the session's 'robot ready'."""


@dataclass(frozen=True, slots=True)
class GatewayWelcomed:
    gateway_id: str
    heartbeat_interval_ms: int


@dataclass(frozen=True, slots=True)
class GatewayState:
    """One state-stream message and when it arrived (server clock)."""

    message: Message
    t_recv_ns: int


@dataclass(frozen=True, slots=True)
class GatewayAcked:
    command_id: int
    command: str
    purpose: str
    ok: bool
    reason: str
    supervisor: str


@dataclass(frozen=True, slots=True)
class GatewayLost:
    """A command never got an ack after every resend."""

    command_id: int
    command: str
    purpose: str


@dataclass(frozen=True, slots=True)
class GatewayClock:
    estimate: ClockEstimate


GatewayEvent = GatewayWelcomed | GatewayState | GatewayAcked | GatewayLost | GatewayClock


@dataclass(frozen=True, slots=True)
class GatewayHealth:
    """What the console shows and what 'robot ready' is judged on."""

    welcomed: bool
    fresh: bool
    supervisor: str | None
    condition: str | None
    stop_reasons: tuple[str, ...]
    faults: tuple[str, ...]
    state_age_s: float | None

    @property
    def ready(self) -> bool:
        return self.welcomed and self.fresh and self.supervisor == READY_SUPERVISOR

    def why_not_ready(self) -> str:
        if not self.welcomed:
            return "gateway not answering hello"
        if not self.fresh:
            return "no gateway state" if self.state_age_s is None else f"no gateway state for {self.state_age_s:.1f} s"
        if self.supervisor != READY_SUPERVISOR:
            extra = f" ({', '.join(self.stop_reasons)})" if self.stop_reasons else ""
            return f"supervisor {self.supervisor}{extra}"
        return ""


@dataclass
class _Pending:
    command_id: int
    command: str
    purpose: str
    message: Message
    sent_ns: int
    resends: int = 0


@dataclass
class _Burst:
    samples: list[ClockSample] = field(default_factory=list)
    ping_id: int | None = None
    t1_ns: int = 0
    sent: int = 0


Tap = Callable[[str, Message], None]
"""tap(direction "in"/"out", message): sees every message on the link (the recorder)."""


class GatewayLink:
    """Connects to the gateway's command port and state stream."""

    def __init__(self, host: str = LOOPBACK, command_port: int = GATEWAY_COMMAND_PORT,
                 state_port: int = GATEWAY_STATE_PORT, *, client_id: str = "experiment-server",
                 keys: CurveClientKeys | None = None, clock_ns: Callable[[], int] = time.monotonic_ns,
                 tap: Tap | None = None, context: zmq.Context | None = None,
                 state_timeout_ms: int = 500, ack_timeout_ms: int = 300, max_resends: int = 5,
                 clock_sync_interval_s: float = 10.0, clock_sync_burst: int = 8) -> None:
        self.host, self.command_port, self.state_port = host, command_port, state_port
        self.client_id = client_id
        self._clock_ns = clock_ns
        self._tap = tap
        self._own_ctx = context is None
        self._ctx = context or zmq.Context()
        self._dealer = make_socket(self._ctx, zmq.DEALER, REQUEST_OPTIONS, client_keys=keys)
        self._dealer.setsockopt(zmq.IMMEDIATE, 1)  # no hello piling up while the gateway is away
        self._sub = make_socket(self._ctx, zmq.SUB, STREAM_OPTIONS, client_keys=keys)
        self._sub.setsockopt(zmq.SUBSCRIBE, b"gateway_state")
        self._monitor = SocketMonitor(self._dealer)  # a gateway restart must be greeted again
        self._dealer.connect(connect_url(host, command_port))
        self._sub.connect(connect_url(host, state_port))
        self._poller = zmq.Poller()
        self._poller.register(self._dealer, zmq.POLLIN)
        self._poller.register(self._sub, zmq.POLLIN)
        self._encoder = Encoder(clock_ns)
        self._inbox = Inbox("gateway.commands", expected=frozenset({"welcome", "gateway_ack", "clock_pong", "clock_ping"}),
                            logger=log)
        self._state_inbox = Inbox("gateway.state", expected=frozenset({"gateway_state"}), logger=log)
        self.state_timeout_ns = state_timeout_ms * 1_000_000
        self.ack_timeout_ns = ack_timeout_ms * 1_000_000
        self.max_resends = max_resends
        self.welcomed = False
        self.gateway_id: str | None = None
        self.heartbeat_interval_ns = 50_000_000
        self._next_hello_ns = 0
        self._next_heartbeat_ns = 0
        self._next_command_id = 1
        self._pending: dict[int, _Pending] = {}
        self.latest: Message | None = None
        self.latest_recv_ns: int | None = None
        self.heartbeats_sent = 0
        self.estimate: ClockEstimate | None = None
        self._sync_interval_ns = int(clock_sync_interval_s * 1e9)
        self._burst_size = clock_sync_burst
        self._burst: _Burst | None = None
        self._next_sync_ns = 0
        self._next_ping_id = 0
        self._closed = False

    # -- sending ------------------------------------------------------------------------------

    def _send(self, type_name: str, payload: dict[str, Any]) -> bool:
        return self._send_message(self._encoder.message(type_name, payload))

    def _send_message(self, msg: Message) -> bool:
        try:
            self._dealer.send(encode_message(msg), flags=zmq.NOBLOCK)
        except zmq.Again:
            return False  # not connected (IMMEDIATE): the caller retries
        if self._tap:
            self._tap("out", msg)
        return True

    def send_command(self, command: str, condition: dict[str, Any] | None, reason: str, purpose: str) -> int:
        """Queue a gateway_command; its ack comes back from `poll` as GatewayAcked(purpose=...)."""
        cid = self._next_command_id
        self._next_command_id += 1
        payload = {"command_id": cid, "command": command, "condition": condition, "reason": reason[:256]}
        msg = self._encoder.message("gateway_command", payload)
        now = self._clock_ns()
        if not (self.welcomed and self._send_message(msg)):
            now -= self.ack_timeout_ns  # not sent: due at the next poll (once welcomed)
        self._pending[cid] = _Pending(cid, command, purpose, msg, now)
        return cid

    # -- state --------------------------------------------------------------------------------

    def health(self) -> GatewayHealth:
        now = self._clock_ns()
        age = None if self.latest_recv_ns is None else (now - self.latest_recv_ns) / 1e9
        fresh = self.latest_recv_ns is not None and now - self.latest_recv_ns <= self.state_timeout_ns
        p = self.latest.payload if self.latest is not None else {}
        return GatewayHealth(self.welcomed, fresh, p.get("supervisor"), p.get("condition"),
                             tuple(p.get("stop_reasons", ())), tuple(p.get("faults", ())), age)

    def latest_cmo(self) -> tuple[float, float, float] | None:
        """(x, y, yaw) of the latest CMO pose, world frame."""
        return None if self.latest is None else planar(self.latest.payload["cmo_pose"])

    # -- the loop -----------------------------------------------------------------------------

    def poll(self, timeout_ms: int = 0) -> list[GatewayEvent]:
        if self._closed:
            raise RuntimeError("GatewayLink is closed")
        events: list[GatewayEvent] = []
        self._timers(events)
        if timeout_ms > 0:
            self._poller.poll(timeout_ms)
        self._read(events)
        self._timers(events)
        return events

    def _read(self, events: list[GatewayEvent]) -> None:
        for ev in self._monitor.read():
            if ev.kind == "disconnected" and self.welcomed:
                log.warning("gateway link: connection to the command port closed; saying hello again")
                self.welcomed = False
                self._next_hello_ns = self._clock_ns()
        while True:
            try:
                frames = self._sub.recv_multipart(flags=zmq.NOBLOCK)
            except zmq.Again:
                break
            t = self._clock_ns()
            if len(frames) != 2:
                continue
            msg = self._state_inbox.accept(frames[1], "gateway")
            if msg is None:
                continue
            if self._tap:
                self._tap("in", msg)
            self.latest, self.latest_recv_ns = msg, t
            events.append(GatewayState(msg, t))
        while True:
            try:
                data = self._dealer.recv(flags=zmq.NOBLOCK)
            except zmq.Again:
                break
            t4 = self._clock_ns()
            msg = self._inbox.accept(data, "gateway")
            if msg is None:
                continue
            if self._tap:
                self._tap("in", msg)
            p = msg.payload
            if msg.type == "welcome":
                if p["accepted"]:
                    first = not self.welcomed
                    self.welcomed = True
                    self.gateway_id = p["server_id"]
                    self.heartbeat_interval_ns = int(p["heartbeat_interval_ms"]) * 1_000_000
                    self._next_heartbeat_ns = t4
                    self._next_sync_ns = t4
                    for pend in self._pending.values():  # send what waited for the link at once
                        pend.sent_ns = t4 - self.ack_timeout_ns
                    if first:
                        events.append(GatewayWelcomed(p["server_id"], int(p["heartbeat_interval_ms"])))
                else:
                    log.warning("gateway refused hello: %s", p["reason"])
                    self._next_hello_ns = t4 + 1_000_000_000
            elif msg.type == "gateway_ack":
                if not p["ok"] and "send hello first" in p["reason"]:
                    self.welcomed = False  # a restarted gateway that does not know us yet
                    self._next_hello_ns = t4
                    continue
                pend = self._pending.pop(p["command_id"], None)
                if pend is not None:
                    events.append(GatewayAcked(pend.command_id, pend.command, pend.purpose, p["ok"], p["reason"],
                                               p["supervisor"]))
            elif msg.type == "clock_pong":
                self._on_pong(p, t4, events)
            elif msg.type == "clock_ping":
                self._send("clock_pong", {"ping_id": p["ping_id"], "t1_ns": p["t1_ns"], "t2_ns": t4,
                                          "t3_ns": self._clock_ns()})

    def _timers(self, events: list[GatewayEvent]) -> None:
        now = self._clock_ns()
        if not self.welcomed:
            if now >= self._next_hello_ns:
                self._send("hello", {"client_id": self.client_id, "role": "experiment_server",
                                     "min_version": PROTOCOL_VERSION, "max_version": PROTOCOL_VERSION,
                                     "software": SOFTWARE})
                self._next_hello_ns = now + 500_000_000
            return
        if now >= self._next_heartbeat_ns:
            if self._send("heartbeat", {"client_id": self.client_id, "status": "ok"}):
                self.heartbeats_sent += 1
            # Fixed rate: the next beat is due one interval after this one was due, not after now.
            self._next_heartbeat_ns = max(self._next_heartbeat_ns + self.heartbeat_interval_ns, now)
        for pend in list(self._pending.values()):
            if now - pend.sent_ns >= self.ack_timeout_ns:
                if pend.resends > self.max_resends:
                    del self._pending[pend.command_id]
                    events.append(GatewayLost(pend.command_id, pend.command, pend.purpose))
                    continue
                if self.welcomed:
                    self._send_message(pend.message)  # same command_id: the gateway will not run it twice
                pend.sent_ns = now
                pend.resends += 1
        self._clock_sync(now, events)

    def _clock_sync(self, now: int, events: list[GatewayEvent]) -> None:
        b = self._burst
        if b is None:
            if now >= self._next_sync_ns:
                self._burst = _Burst()
                self._ping(self._burst)
        elif b.ping_id is not None and now - b.t1_ns > 500_000_000:
            b.ping_id = None
            self._advance(b, events)

    def _ping(self, b: _Burst) -> None:
        b.ping_id = self._next_ping_id
        self._next_ping_id += 1
        b.sent += 1
        b.t1_ns = self._clock_ns()
        self._send("clock_ping", {"ping_id": b.ping_id, "t1_ns": b.t1_ns})

    def _on_pong(self, p: dict[str, Any], t4: int, events: list[GatewayEvent]) -> None:
        b = self._burst
        if b is None or p["ping_id"] != b.ping_id or p["t1_ns"] != b.t1_ns:
            return
        b.samples.append(clock_sample(b.t1_ns, p["t2_ns"], p["t3_ns"], t4))
        b.ping_id = None
        self._advance(b, events)

    def _advance(self, b: _Burst, events: list[GatewayEvent]) -> None:
        if b.sent < self._burst_size:
            self._ping(b)
            return
        self._burst = None
        self._next_sync_ns = self._clock_ns() + self._sync_interval_ns
        if b.samples:
            self.estimate = best_estimate(b.samples)
            events.append(GatewayClock(self.estimate))

    def next_due_ns(self) -> int:
        """When `poll` next has timed work (the heartbeat, mostly)."""
        if not self.welcomed:
            return self._next_hello_ns
        due = self._next_heartbeat_ns
        for pend in self._pending.values():
            due = min(due, pend.sent_ns + self.ack_timeout_ns)
        return due

    def close(self, reason: str = "server stopped") -> None:
        """Say goodbye (the gateway then stops the base at once rather than at the deadman)."""
        if self._closed:
            return
        if self.welcomed:
            self._send("goodbye", {"client_id": self.client_id, "reason": reason[:256]})
            time.sleep(0.02)  # LINGER is 0: give the goodbye a moment to leave
        self._closed = True
        self._monitor.close()
        self._dealer.close(0)
        self._sub.close(0)
        if self._own_ctx:
            self._ctx.term()

