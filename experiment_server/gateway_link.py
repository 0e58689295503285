"""The experiment server's end of the gateway link.

Two sockets, both connecting to the gateway (docs/protocol.md), owned by the link's own I/O
thread so that no slow work on the session loop (a disk flush, SQLite, a busy PC) can silence
the robot's deadman:

* DEALER to the gateway's command port (ROUTER, default 5571): `hello` (role
  experiment_server) until `welcome`; then a `heartbeat` every `heartbeat_interval_ms` the
  gateway asked for. The heartbeat tells the truth about the server: `status: "ok"` while the
  session loop turns, `status: "loop_stalled"` once the loop has not turned (called `poll`) for
  more than `SERVER_LOOP_STALL_S` — the gateway stops the robot for that with its own stop
  reason (`server_stalled`), and for silence (the process hung or gone) at the deadman.
  `gateway_command`s with a fresh `command_id`, each answered by a `gateway_ack` (resent with
  the same id if the ack is late: the gateway answers a repeated id with its first ack and
  does not execute it twice); clock-sync bursts.
* SUB to the gateway's state stream (PUB, default 5570): every `gateway_state`, with its receive
  time on the server clock. The latest CMO pose is kept for the session.

The session loop calls `poll()` each turn: it takes what the I/O thread saw (states, acks,
clock estimates) in arrival order, and passes every message to the tap (the recorder) with the
time it crossed the socket. Commands go the other way through `send_command`, which only
queues them and rings the I/O thread's doorbell (an inproc PAIR).

Times are on the injected clock (`clock_ns`, or a `protocols.timebase.Timebase`, whose
`wall_s` turns the I/O thread's socket waits into wall time under `--speed N`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from itertools import count
from typing import Any

import zmq

from protocols.clock import ClockEstimate, ClockSample, best_estimate, clock_sample
from protocols.codec import PROTOCOL_VERSION, Encoder, Inbox, Message, check_payload, encode_message
from protocols.links import GATEWAY_COMMAND_PORT, GATEWAY_STATE_PORT, LOOPBACK
from protocols.poses import planar
from protocols.realtime import SERVER_LINK_PRIORITY, RealtimeResult, request_realtime
from protocols.transport import (REQUEST_OPTIONS, STREAM_OPTIONS, CurveClientKeys, SocketMonitor, connect_url,
                                 make_socket)

__all__ = ["GatewayAcked", "GatewayClock", "GatewayHealth", "GatewayLink", "GatewayLost", "GatewayState",
           "GatewayWelcomed", "HEARTBEAT_LOOP_STALLED", "HEARTBEAT_OK", "READY_SUPERVISOR", "SERVER_LOOP_STALL_S"]

log = logging.getLogger("comanip.gateway_link")

SOFTWARE = "comanip-experiment-server 0.1.0"
READY_SUPERVISOR = "RUNNING"
"""The supervisor state in which the base follows the participant: the session's 'robot ready'."""

SERVER_LOOP_STALL_S = 1.0
"""A session loop that has not turned for longer than this (simulated seconds under --speed) is
reported to the gateway as `loop_stalled`: the server is alive but not running the session."""
HEARTBEAT_OK = "ok"
HEARTBEAT_LOOP_STALLED = "loop_stalled"

MAX_BACKLOG = 50_000
"""States the I/O thread keeps for a loop that does not take them (about 4 min at 200 Hz); beyond,
states are counted in `states_dropped` and logged, never silently lost. Acks are always kept."""

_GOODBYE_WAIT_S = 0.02  # LINGER is 0: give the goodbye a moment to leave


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


@dataclass(frozen=True, slots=True)
class _Tapped:
    """A message that crossed the link, for the tap: when (server clock) and its bytes on the wire."""

    direction: str
    message: Message
    t_ns: int
    data: bytes


@dataclass
class _Pending:
    command_id: int
    command: str
    purpose: str
    message: Message
    data: bytes
    sent_ns: int
    resends: int = 0


@dataclass
class _Burst:
    samples: list[ClockSample] = field(default_factory=list)
    ping_id: int | None = None
    t1_ns: int = 0
    sent: int = 0


Tap = Callable[[str, Message, int, bytes], None]
"""tap(direction "in"/"out", message, t_ns, data): every message on the link, the time it was
sent or received (server clock) and its bytes on the wire. Called on the session loop (in `poll`)."""

_link_ids = count()


class GatewayLink:
    """Connects to the gateway's command port and state stream; its I/O thread starts at the first `poll`."""

    def __init__(self, host: str = LOOPBACK, command_port: int = GATEWAY_COMMAND_PORT,
                 state_port: int = GATEWAY_STATE_PORT, *, client_id: str = "experiment-server",
                 keys: CurveClientKeys | None = None, clock_ns: Callable[[], int] = time.monotonic_ns,
                 tap: Tap | None = None, context: zmq.Context | None = None,
                 state_timeout_ms: int = 500, ack_timeout_ms: int = 300, max_resends: int = 5,
                 clock_sync_interval_s: float = 10.0, clock_sync_burst: int = 8,
                 loop_stall_s: float = SERVER_LOOP_STALL_S, realtime: bool = False) -> None:
        self.host, self.command_port, self.state_port = host, command_port, state_port
        self._realtime = realtime  # `serve --realtime`: the I/O thread asks for SCHED_FIFO for itself
        self.realtime_granted: RealtimeResult | None = None  # I/O thread: what it got, once asked
        self.client_id = client_id
        self._clock_ns = clock_ns
        wall_s = getattr(clock_ns, "wall_s", None)  # a Timebase: socket waits are wall time
        self._wall_s: Callable[[float], float] = wall_s if callable(wall_s) else (lambda s: s)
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
        # The loop rings the I/O thread's doorbell after queueing a command (inproc PAIR).
        bell = f"inproc://gateway-link-doorbell-{id(self)}-{next(_link_ids)}"
        self._bell_in = self._ctx.socket(zmq.PAIR)
        self._bell_in.setsockopt(zmq.LINGER, 0)
        self._bell_in.bind(bell)
        self._bell_out = self._ctx.socket(zmq.PAIR)
        self._bell_out.setsockopt(zmq.LINGER, 0)
        self._bell_out.connect(bell)
        self._poller = zmq.Poller()
        for s in (self._dealer, self._sub, self._monitor.socket, self._bell_in):
            self._poller.register(s, zmq.POLLIN)
        self._encoder = Encoder(clock_ns)
        self._inbox = Inbox("gateway.commands", expected=frozenset({"welcome", "gateway_ack", "clock_pong", "clock_ping"}),
                            logger=log)
        self._state_inbox = Inbox("gateway.state", expected=frozenset({"gateway_state"}), logger=log)
        self.state_timeout_ns = state_timeout_ms * 1_000_000
        self.ack_timeout_ns = ack_timeout_ms * 1_000_000
        self.max_resends = max_resends
        self.loop_stall_ns = int(loop_stall_s * 1e9)
        # Shared with the I/O thread: plain attributes, each written by one side only.
        self.welcomed = False                 # I/O thread
        self.gateway_id: str | None = None    # I/O thread
        self.heartbeat_interval_ns = 50_000_000
        self.heartbeats_sent = 0              # I/O thread
        self.stalled_heartbeats = 0           # I/O thread: heartbeats sent with status loop_stalled
        self.states_dropped = 0               # I/O thread: beyond MAX_BACKLOG
        self.estimate: ClockEstimate | None = None
        self._last_turn_ns = clock_ns()       # the loop
        self._outbox: deque[GatewayEvent | _Tapped] = deque()   # I/O thread -> loop
        self._commands: deque[tuple[str, Any]] = deque()        # loop -> I/O thread
        self._arrived = threading.Event()
        # The I/O thread's own state.
        self._next_hello_ns = 0
        self._next_heartbeat_ns = 0
        self._pending: dict[int, _Pending] = {}
        self._sync_interval_ns = int(clock_sync_interval_s * 1e9)
        self._burst_size = clock_sync_burst
        self._burst: _Burst | None = None
        self._next_sync_ns = 0
        self._next_ping_id = 0
        self._stalled = False
        # The loop's view.
        self._next_command_id = 1
        self.latest: Message | None = None
        self.latest_recv_ns: int | None = None
        self.gateway_rejections: dict[str, Any] = {}
        """What the gateway itself refused, {link: {peer: {reason: count}}}, from the latest gateway_state
        that carried it (the gateway sends it only when it changes, and every 10 s)."""
        self._thread: threading.Thread | None = None
        self._closed = False

    # -- the loop's side ----------------------------------------------------------------------

    def send_command(self, command: str, condition: dict[str, Any] | None, reason: str, purpose: str) -> int:
        """Queue a gateway_command; its ack comes back from `poll` as GatewayAcked(purpose=...)."""
        if self._closed:
            raise RuntimeError("GatewayLink is closed")
        cid = self._next_command_id
        self._next_command_id += 1
        payload = {"command_id": cid, "command": command, "condition": condition, "reason": reason[:256]}
        check_payload("gateway_command", payload)  # a bad command is the caller's bug: raise here, not in the thread
        self._commands.append(("command", (cid, command, purpose, payload)))
        self._ring()
        return cid

    def health(self) -> GatewayHealth:
        now = self._clock_ns()
        age = None if self.latest_recv_ns is None else (now - self.latest_recv_ns) / 1e9
        fresh = self.latest_recv_ns is not None and now - self.latest_recv_ns <= self.state_timeout_ns
        p = self.latest.payload if self.latest is not None else {}
        return GatewayHealth(self.welcomed, fresh, p.get("supervisor"), p.get("condition"),
                             tuple(p.get("stop_reasons", ())), tuple(p.get("faults", ())), age)

    def rejections(self) -> dict[str, dict[str, dict[str, int]]]:
        """What this side refused, {link: {peer: {reason: count}}}. Read it after `close` (the I/O thread
        writes the counts while the link runs)."""
        return {inbox.link: inbox.rejections() for inbox in (self._inbox, self._state_inbox) if inbox.rejected}

    def latest_cmo(self) -> tuple[float, float, float] | None:
        """(x, y, yaw) of the latest CMO pose, world frame."""
        return None if self.latest is None else planar(self.latest.payload["cmo_pose"])

    def poll(self, timeout_ms: int = 0) -> list[GatewayEvent]:
        """One turn of the session loop: what the link saw since the last call, in arrival order.

        Calling it is what tells the gateway the loop turns (heartbeat status `ok`). Waits up to
        `timeout_ms` (on the link's clock) for something to arrive when nothing has.
        """
        if self._closed:
            raise RuntimeError("GatewayLink is closed")
        self._last_turn_ns = self._clock_ns()
        if self._thread is None:
            self.start()
        if not self._outbox and timeout_ms > 0:
            self._arrived.wait(self._wall_s(timeout_ms / 1000))
        self._arrived.clear()
        return self._drain()

    def close(self, reason: str = "server stopped") -> None:
        """Say goodbye (the gateway then stops the base at once rather than at the deadman)."""
        if self._closed:
            return
        self._closed = True
        if self._thread is not None:
            self._commands.append(("close", reason))
            self._ring()
            self._thread.join(timeout=max(2.0, self._wall_s(2.0)))
            stuck = self._thread.is_alive()
        else:
            self._close_sockets()
            stuck = False
        self._drain()  # the goodbye and the last acks reach the recorder
        self._bell_out.close(0)
        if stuck:
            log.error("gateway link: the I/O thread did not stop; closing its sockets anyway")
            if self._own_ctx:
                self._ctx.destroy(linger=0)
        elif self._own_ctx:
            self._ctx.term()

    def _ring(self) -> None:
        try:
            self._bell_out.send(b"", flags=zmq.NOBLOCK)
        except zmq.Again:
            pass  # the doorbell is already ringing

    def _drain(self) -> list[GatewayEvent]:
        events: list[GatewayEvent] = []
        out = self._outbox
        while out:
            item = out.popleft()
            if isinstance(item, _Tapped):
                if self._tap is not None:
                    self._tap(item.direction, item.message, item.t_ns, item.data)
                continue
            if isinstance(item, GatewayState):
                self.latest, self.latest_recv_ns = item.message, item.t_recv_ns
                if "link_rejections" in item.message.payload:
                    self.gateway_rejections = item.message.payload["link_rejections"]
            events.append(item)
        return events

    # -- the I/O thread -------------------------------------------------------------------------

    def start(self) -> RealtimeResult | None:
        """Start the I/O thread (the first `poll` does it too); with `realtime`, what its request got."""
        if self._thread is None:
            asked = threading.Event()
            self._thread = threading.Thread(target=self._run, args=(asked,), name="gateway-link-io", daemon=True)
            self._thread.start()
            asked.wait()
        return self.realtime_granted

    def _run(self, asked: threading.Event) -> None:
        if self._realtime:  # the heartbeats pre-empt ordinary programs; nothing this thread starts inherits it
            self.realtime_granted = request_realtime(SERVER_LINK_PRIORITY, lock_memory=False, inherit=False,
                                                     who="gateway link heartbeats", zmq_io=True)
        asked.set()
        try:
            while True:
                now = self._clock_ns()
                self._timers(now)
                wait_ns = max(0, self._next_due_ns() - self._clock_ns())
                wait_ms = self._wall_s(wait_ns / 1e9) * 1000
                if wait_ms > 0:
                    self._poller.poll(max(1, int(wait_ms + 0.999)))
                self._read()
                if self._commands and self._take_commands():
                    return
        except zmq.ZMQError as exc:  # a closed context: the process is going down
            if exc.errno != zmq.ETERM:
                log.error("gateway link: I/O thread stopped: %s", exc)
        except Exception:  # noqa: BLE001 - say why the heartbeats stopped, then let the deadman act
            log.exception("gateway link: I/O thread failed; heartbeats stop and the gateway's deadman will stop the robot")

    def _take_commands(self) -> bool:
        """Commands queued by the loop; True when told to close."""
        while True:
            try:
                self._bell_in.recv(flags=zmq.NOBLOCK)
            except zmq.Again:
                break
        while self._commands:
            kind, arg = self._commands.popleft()
            if kind == "close":
                if self.welcomed:
                    self._send("goodbye", {"client_id": self.client_id, "reason": str(arg)[:256]})
                    time.sleep(_GOODBYE_WAIT_S)
                self._close_sockets()
                return True
            cid, command, purpose, payload = arg
            msg = self._encoder.message("gateway_command", payload)  # one encoder, one seq counter: this thread's
            data = encode_message(msg)
            now = self._clock_ns()
            if not (self.welcomed and self._send_bytes(msg, data)):
                now -= self.ack_timeout_ns  # not sent: due at once (once welcomed)
            self._pending[cid] = _Pending(cid, command, purpose, msg, data, now)
        return False

    def _close_sockets(self) -> None:
        self._monitor.close()
        self._dealer.close(0)
        self._sub.close(0)
        self._bell_in.close(0)

    def _emit(self, item: GatewayEvent | _Tapped) -> None:
        self._outbox.append(item)
        self._arrived.set()

    def _send(self, type_name: str, payload: dict[str, Any]) -> bool:
        msg = self._encoder.message(type_name, payload)
        return self._send_bytes(msg, encode_message(msg))

    def _send_bytes(self, msg: Message, data: bytes) -> bool:
        try:
            self._dealer.send(data, flags=zmq.NOBLOCK)
        except zmq.Again:
            return False  # not connected (IMMEDIATE): the caller retries
        self._emit(_Tapped("out", msg, self._clock_ns(), data))
        return True

    def _read(self) -> None:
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
                self._state_inbox.reject("malformed", f"expected [topic, json], got {len(frames)} frames", "gateway")
                continue
            msg = self._state_inbox.accept(frames[1], "gateway")
            if msg is None:
                continue
            if len(self._outbox) >= MAX_BACKLOG:
                self.states_dropped += 1
                if self.states_dropped == 1 or self.states_dropped % 10_000 == 0:
                    log.error("gateway link: the session loop is not taking the gateway's states; %d dropped "
                              "(not recorded)", self.states_dropped)
                continue
            self._emit(_Tapped("in", msg, t, frames[1]))
            self._emit(GatewayState(msg, t))
        while True:
            try:
                data = self._dealer.recv(flags=zmq.NOBLOCK)
            except zmq.Again:
                break
            t4 = self._clock_ns()
            msg = self._inbox.accept(data, "gateway")
            if msg is None:
                continue
            self._emit(_Tapped("in", msg, t4, data))
            self._on_command_reply(msg, t4)

    def _on_command_reply(self, msg: Message, t4: int) -> None:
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
                    self._emit(GatewayWelcomed(p["server_id"], int(p["heartbeat_interval_ms"])))
            else:
                log.warning("gateway refused hello: %s", p["reason"])
                self._next_hello_ns = t4 + 1_000_000_000
        elif msg.type == "gateway_ack":
            if not p["ok"] and "send hello first" in p["reason"]:
                self.welcomed = False  # a restarted gateway that does not know us yet
                self._next_hello_ns = t4
                return
            pend = self._pending.pop(p["command_id"], None)
            if pend is not None:
                self._emit(GatewayAcked(pend.command_id, pend.command, pend.purpose, p["ok"], p["reason"],
                                        p["supervisor"]))
        elif msg.type == "clock_pong":
            self._on_pong(p, t4)
        elif msg.type == "clock_ping":
            self._send("clock_pong", {"ping_id": p["ping_id"], "t1_ns": p["t1_ns"], "t2_ns": t4,
                                      "t3_ns": self._clock_ns()})

    def _heartbeat_status(self, now: int) -> str:
        stalled = now - self._last_turn_ns > self.loop_stall_ns
        if stalled != self._stalled:
            self._stalled = stalled
            if stalled:
                log.warning("the session loop has not turned for %.1f s: telling the gateway %s",
                            (now - self._last_turn_ns) / 1e9, HEARTBEAT_LOOP_STALLED)
            else:
                log.warning("the session loop turns again: heartbeat %s", HEARTBEAT_OK)
        return HEARTBEAT_LOOP_STALLED if stalled else HEARTBEAT_OK

    def _timers(self, now: int) -> None:
        if not self.welcomed:
            if now >= self._next_hello_ns:
                self._send("hello", {"client_id": self.client_id, "role": "experiment_server",
                                     "min_version": PROTOCOL_VERSION, "max_version": PROTOCOL_VERSION,
                                     "software": SOFTWARE})
                self._next_hello_ns = now + 500_000_000
            return
        if now >= self._next_heartbeat_ns:
            status = self._heartbeat_status(now)
            if self._send("heartbeat", {"client_id": self.client_id, "status": status}):
                self.heartbeats_sent += 1
                if status != HEARTBEAT_OK:
                    self.stalled_heartbeats += 1
            # Fixed rate: the next beat is due one interval after this one was due, not after now.
            self._next_heartbeat_ns = max(self._next_heartbeat_ns + self.heartbeat_interval_ns, now)
        for pend in list(self._pending.values()):
            if now - pend.sent_ns >= self.ack_timeout_ns:
                if pend.resends > self.max_resends:
                    del self._pending[pend.command_id]
                    self._emit(GatewayLost(pend.command_id, pend.command, pend.purpose))
                    continue
                if self.welcomed:
                    self._send_bytes(pend.message, pend.data)  # same command_id: the gateway will not run it twice
                pend.sent_ns = now
                pend.resends += 1
        self._clock_sync(now)

    def _clock_sync(self, now: int) -> None:
        b = self._burst
        if b is None:
            if now >= self._next_sync_ns:
                self._burst = _Burst()
                self._ping(self._burst)
        elif b.ping_id is not None and now - b.t1_ns > 500_000_000:
            b.ping_id = None
            self._advance(b)

    def _ping(self, b: _Burst) -> None:
        b.ping_id = self._next_ping_id
        self._next_ping_id += 1
        b.sent += 1
        b.t1_ns = self._clock_ns()
        self._send("clock_ping", {"ping_id": b.ping_id, "t1_ns": b.t1_ns})

    def _on_pong(self, p: dict[str, Any], t4: int) -> None:
        b = self._burst
        if b is None or p["ping_id"] != b.ping_id or p["t1_ns"] != b.t1_ns:
            return
        b.samples.append(clock_sample(b.t1_ns, p["t2_ns"], p["t3_ns"], t4))
        b.ping_id = None
        self._advance(b)

    def _advance(self, b: _Burst) -> None:
        if b.sent < self._burst_size:
            self._ping(b)
            return
        self._burst = None
        self._next_sync_ns = self._clock_ns() + self._sync_interval_ns
        if b.samples:
            self.estimate = best_estimate(b.samples)
            self._emit(GatewayClock(self.estimate))

    def _next_due_ns(self) -> int:
        """When the I/O thread next has timed work (the heartbeat, mostly)."""
        if not self.welcomed:
            return self._next_hello_ns
        due = self._next_heartbeat_ns
        for pend in self._pending.values():
            due = min(due, pend.sent_ns + self.ack_timeout_ns)
        b = self._burst
        if b is None:
            due = min(due, self._next_sync_ns)
        elif b.ping_id is not None:
            due = min(due, b.t1_ns + 500_000_000)
        return due
