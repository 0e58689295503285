"""The server side of the headset link: a stream with a last-value cache and a request port.

Two sockets, both bound by the server (see docs/protocol.md):

* XPUB (stream, default port 5560): multipart ``[topic, envelope JSON]``. The latest message
  of every topic is cached; each subscription that arrives (XPUB_VERBOSE passes repeats
  too) is answered with the cached message of the topics it covers, so a headset that
  joins or rejoins late gets the current task_goal, cmo_pose, session_state and prompts at
  once instead of waiting for the next change.
* ROUTER (requests, default port 5561): one-frame envelopes from each headset's DEALER.
  hello/welcome, heartbeats, clock ping/pong and goodbye are handled here; answers
  (tlx_answer, survey_answer, alignment_points) go to the session as `HeadsetRequest`
  events, and the session answers each with `ack()` or `reply()` after validating it.

Bring your own loop (the h11 shape): the session calls `poll(timeout_ms)` often (every
few ms) and gets frozen event dataclasses back; nothing runs on a thread of ours except
the CURVE authenticator. `HeadsetLink` is not thread-safe: call it from one thread.

Presence: a headset is connected once welcomed; it is dropped when its connection closes
(socket monitor DISCONNECTED, which ZMTP heartbeats make happen within ~0.8 s of a freeze
or an unplugged cable), when it is silent for heartbeat_timeout_ms (the app hung while its
socket lives), or when it says goodbye. A later hello from the same client_id is a rejoin, and so
is a hello on the same connection once the headset has sent anything after its welcome (it thought
the link lost); a hello repeated before that is a retry and only gets the welcome again.
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Union

import zmq

from protocols.clock import ClockEstimate, ClockSample, best_estimate, clock_sample
from protocols.codec import (SUPPORTED_VERSIONS, Encoder, Inbox, Message, VersionMismatch, encode_message,
                             negotiate_version)
from protocols.headset_rules import ALIGNMENT_NEEDED, NOT_WELCOMED
from protocols.schema import message_types
from protocols.timebase import wall_seconds
from protocols.transport import (AllowListAuthenticator, SocketMonitor, bind, frame_fd, frame_peer, make_socket,
                                 send_routed, start_authenticator)
from unity_bridge.config import HeadsetLinkConfig

log = logging.getLogger("comanip.unity_bridge")

STREAM_LINK = "headset.stream"
CACHE_REFRESH_MS = 1000
"""Every cached stream message reaches the stream at least this often (link clock; docs/protocol.md)."""
REQUEST_LINK = "headset.requests"

_HANDLED = frozenset({"hello", "heartbeat", "clock_ping", "clock_pong", "goodbye"})
_PROMPT_OF_ANSWER = {"tlx_answer": "tlx_prompt", "survey_answer": "survey_prompt"}


def _types(link: str, *senders: str) -> frozenset[str]:
    return frozenset(n for n, mt in message_types().items()
                     if link in mt.links and mt.direction.split(" ->")[0] in senders)


def stream_types() -> frozenset[str]:
    """Types the server may publish on the headset stream."""
    return _types(STREAM_LINK, "server")


def request_types() -> frozenset[str]:
    """Types a headset may send on the request link."""
    return _types(REQUEST_LINK, "client", "headset", "either")


def reply_types() -> frozenset[str]:
    """Types the server may send to one headset on the request link."""
    return _types(REQUEST_LINK, "server", "either")


# ---------------------------------------------------------------------------- events

@dataclass(frozen=True, slots=True)
class HeadsetConnected:
    """A headset said hello for the first time and was welcomed."""

    client_id: str


@dataclass(frozen=True, slots=True)
class HeadsetDropped:
    """A welcomed headset is gone: reason is disconnected, heartbeat_timeout, goodbye, reconnected
    (a new connection said hello first), hello_again (it said hello again on its connection after
    speaking there: it had given the link up) or replaced (its connection took another client_id)."""

    client_id: str
    reason: str


@dataclass(frozen=True, slots=True)
class HeadsetRejoined:
    """A headset seen before said hello again; it has the cached stream state again. Always
    follows a HeadsetDropped (reason "reconnected" if it came back before its loss was noticed)."""

    client_id: str


@dataclass(frozen=True, slots=True)
class HeadsetRefused:
    """A hello was refused: no common protocol version, or (under CURVE) a client_id that is not
    the one its key was issued for (reason starts with "key_mismatch")."""

    client_id: str
    reason: str


@dataclass(frozen=True, slots=True)
class HeadsetRequest:
    """A request the session must validate and answer with `ack()` (or `reply()`)."""

    client_id: str
    message: Message


@dataclass(frozen=True, slots=True)
class ClockEstimated:
    """A finished clock-sync burst: estimate.offset_ns = headset clock - server clock."""

    client_id: str
    estimate: ClockEstimate


HeadsetEvent = Union[HeadsetConnected, HeadsetDropped, HeadsetRejoined, HeadsetRefused, HeadsetRequest,
                     ClockEstimated]


@dataclass(frozen=True, slots=True)
class ClientInfo:
    client_id: str
    live: bool
    version: int
    software: str
    estimate: ClockEstimate | None
    seq_gaps: int


@dataclass(frozen=True, slots=True)
class LinkStats:
    accepted: int
    rejected: dict[str, int]
    curve_refused: int
    published: int
    lvc_replays: int
    send_failures: dict[str, int]
    pings_lost: int
    clients: tuple[ClientInfo, ...]
    rejected_by_peer: dict[str, dict[str, int]] = field(default_factory=dict)
    """{peer: {reason: count}}: what the session's manifest keeps (`link_rejections`)."""

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())


# ---------------------------------------------------------------------------- state

@dataclass
class _Burst:
    samples: list[ClockSample] = field(default_factory=list)
    ping_id: int | None = None
    t1_ns: int = 0
    sent: int = 0


@dataclass
class _Client:
    client_id: str
    identity: bytes
    fd: int | None
    version: int
    software: str
    last_seen_ns: int
    encoder: Encoder
    live: bool = True
    last_seq: int | None = None
    seq_gaps: int = 0
    burst: _Burst | None = None
    next_sync_ns: int = 0
    next_ping_id: int = 0
    estimate: ClockEstimate | None = None
    round: int = 0
    spoke_since_welcome: bool = False
    """It sent something after its welcome: a hello from it now is a rejoin, not a retry."""


Tap = Callable[[str, str, Message], None]
"""tap(direction "in"/"out", peer client_id or "*" for the stream, message): sees every message."""


class HeadsetLink:
    """Server end of the headset link. See the module docstring for the rules."""

    def __init__(self, config: HeadsetLinkConfig | None = None, *,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 tap: Tap | None = None, context: zmq.Context | None = None) -> None:
        self.config = config or HeadsetLinkConfig()
        self._clock_ns = clock_ns
        self._wall_s = wall_seconds(clock_ns)
        self._tap = tap
        keys = self.config.server_keys()
        self._own_ctx = context is None
        self._ctx = context or zmq.Context()
        self._auth: AllowListAuthenticator | None = None
        try:
            if keys is not None:
                self._auth = start_authenticator(self._ctx, "headset", keys.allowed_clients_dir, logger=log)
            self._xpub = make_socket(self._ctx, zmq.XPUB, self.config.stream_options, server_keys=keys,
                                     zap_domain="headset")
            self._router = make_socket(self._ctx, zmq.ROUTER, self.config.request_options, server_keys=keys,
                                       zap_domain="headset")
            self._monitor = SocketMonitor(self._router)
            self.stream_port = bind(self._xpub, self.config.host, self.config.stream_port)
            self.request_port = bind(self._router, self.config.host, self.config.request_port)
        except BaseException:
            self._close_sockets()
            raise
        self._poller = zmq.Poller()
        for s in (self._router, self._xpub, self._monitor.socket):
            self._poller.register(s, zmq.POLLIN)
        self._stream_encoder = Encoder(clock_ns)
        self._inbox = Inbox(REQUEST_LINK, expected=request_types(), logger=log)
        self._stream_types = stream_types()
        self._reply_types = reply_types()
        self._cache: dict[str, tuple[bytes, bytes, Message]] = {}
        self._sent_ns: dict[str, int] = {}  # when each cached topic last reached the stream
        self._clients: dict[str, _Client] = {}
        self._by_identity: dict[bytes, _Client] = {}
        self._session_id: str | None = None
        self._published = 0
        self._lvc_replays = 0
        self._send_failures: Counter[str] = Counter()
        self._pings_lost = 0
        self._pending_drops: list[_Client] = []
        self._round = 0
        self._closed = False
        log.info("headset link: stream on %s:%d, requests on %s:%d, CURVE %s", self.config.host,
                 self.stream_port, self.config.host, self.request_port, "on" if keys else "off")

    # ------------------------------------------------------------------ public API

    @property
    def curve(self) -> bool:
        return self._auth is not None

    def set_session_id(self, session_id: str | None) -> None:
        """The session id told to headsets in `welcome` from now on."""
        self._session_id = session_id

    def publish(self, type_name: str, payload: dict) -> Message:
        """Validate, stamp, send to every subscriber and cache as the topic's latest value."""
        if type_name not in self._stream_types:
            raise ValueError(f"{type_name!r} is not a headset stream topic; topics: {sorted(self._stream_types)}")
        msg = self._stream_encoder.message(type_name, payload)
        topic, data = type_name.encode(), encode_message(msg)
        self._xpub.send_multipart([topic, data], flags=zmq.NOBLOCK)  # XPUB drops at HWM, never blocks
        self._cache[type_name] = (topic, data, msg)
        self._sent_ns[type_name] = self._clock_ns()
        self._published += 1
        if self._tap:
            self._tap("out", "*", msg)
        return msg

    def latest(self, type_name: str) -> Message | None:
        """The cached (current) message of a topic, if any."""
        entry = self._cache.get(type_name)
        return entry[2] if entry else None

    def retract(self, type_name: str) -> None:
        """Stop replaying a topic to late joiners (e.g. a prompt that has been answered)."""
        self._cache.pop(type_name, None)
        self._sent_ns.pop(type_name, None)

    def resend(self, type_name: str) -> bool:
        """Send a topic's cached (current) message again, unchanged (same seq), to every subscriber:
        what a headset that rejoined must act on. False if nothing is cached for it."""
        entry = self._cache.get(type_name)
        if entry is None:
            return False
        self._xpub.send_multipart([entry[0], entry[1]], flags=zmq.NOBLOCK)
        self._lvc_replays += 1
        self._sent_ns[type_name] = self._clock_ns()
        return True

    def request_alignment(self, client_id: str) -> bool:
        """Ask one headset to align the frames: an `alignment_result` refusing with ALIGNMENT_NEEDED
        that answers no `alignment_points` (docs/protocol.md). False if it could not be sent."""
        return self.reply(client_id, "alignment_result", {
            "ok": False, "reason": ALIGNMENT_NEEDED, "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            "translation": {"x": 0.0, "y": 0.0, "z": 0.0}, "rms_residual_m": 0.0, "max_residual_m": 0.0})

    def ack(self, client_id: str, message: Message, ok: bool, reason: str = "") -> bool:
        """Answer a HeadsetRequest. An accepted answer to the cached prompt retracts that prompt,
        so a headset rejoining later is not asked again. `reason` is cut to the schema's 256
        characters. Returns False if it could not be sent."""
        sent = self._send_to(client_id, "ack", {"ack_seq": message.seq, "ack_type": message.type,
                                                "ok": bool(ok), "reason": reason[:256]})
        prompt_type = _PROMPT_OF_ANSWER.get(message.type)
        if ok and prompt_type:
            cached = self.latest(prompt_type)
            if cached is not None and cached.payload.get("prompt_id") == message.payload.get("prompt_id"):
                self.retract(prompt_type)
        return sent

    def reply(self, client_id: str, type_name: str, payload: dict) -> bool:
        """Send an answer of its own type (e.g. alignment_result) to one headset."""
        if type_name not in self._reply_types:
            raise ValueError(f"{type_name!r} is not sent to a headset on the request link")
        return self._send_to(client_id, type_name, payload)

    def clients(self) -> tuple[ClientInfo, ...]:
        return tuple(ClientInfo(c.client_id, c.live, c.version, c.software, c.estimate, c.seq_gaps)
                     for c in self._clients.values())

    def is_live(self, client_id: str) -> bool:
        c = self._clients.get(client_id)
        return bool(c and c.live)

    def stats(self) -> LinkStats:
        return LinkStats(
            accepted=self._inbox.accepted, rejected=dict(self._inbox.rejected),
            curve_refused=self._auth.refused if self._auth else 0, published=self._published,
            lvc_replays=self._lvc_replays, send_failures=dict(self._send_failures),
            pings_lost=self._pings_lost, clients=self.clients(), rejected_by_peer=self._inbox.rejections())

    def sync_clock(self, client_id: str) -> None:
        """Start a clock-sync burst now (one also runs after welcome and every interval)."""
        c = self._clients.get(client_id)
        if c and c.live and c.burst is None:
            c.next_sync_ns = self._clock_ns()

    def poll(self, timeout_ms: int = 0) -> list[HeadsetEvent]:
        """Do all pending link work; wait up to timeout_ms for something to report."""
        if self._closed:
            raise RuntimeError("HeadsetLink is closed")
        events: list[HeadsetEvent] = []
        # The wait is real time; timers run on the (injectable) clock that stamps messages, which
        # under --speed N runs N times faster (a Timebase: its wall_s turns timer waits into wall time).
        deadline = time.monotonic_ns() + max(0, timeout_ms) * 1_000_000
        while True:
            self._service(events)
            left_ns = deadline - time.monotonic_ns()
            if events or left_ns <= 0:
                return events
            now = self._clock_ns()
            wait_ns = min(left_ns, int(self._wall_s((self._next_timer_ns(now) - now) / 1e9) * 1e9))
            self._poller.poll(max(1, -(-wait_ns // 1_000_000)))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._inbox.flush_log()
        self._close_sockets()

    def __enter__(self) -> HeadsetLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ internals

    def _close_sockets(self) -> None:
        for name in ("_monitor",):
            mon = getattr(self, name, None)
            if mon is not None:
                mon.close()
        for name in ("_xpub", "_router"):
            s = getattr(self, name, None)
            if s is not None:
                s.close(0)
        if self._auth is not None:
            self._auth.stop()
        if self._own_ctx:
            self._ctx.term()

    def _service(self, events: list[HeadsetEvent]) -> None:
        # Monitor events are read before the messages and applied after them: a goodbye sent
        # just before closing is then seen as a goodbye, and a DISCONNECTED only drops a client
        # still on that connection from an earlier round — a new connection given the same
        # file descriptor in this round is left alone.
        self._round += 1
        disconnected = [ev.fd for ev in self._monitor.read() if ev.kind == "disconnected" and ev.fd is not None]
        while True:
            try:
                frames = self._router.recv_multipart(flags=zmq.NOBLOCK, copy=False)
            except zmq.Again:
                break
            self._on_request(frames, self._clock_ns(), events)
        for fd in disconnected:
            for c in list(self._clients.values()):
                if c.live and c.fd == fd and c.round < self._round:
                    self._drop(c, "disconnected", events)
        while True:
            try:
                sub = self._xpub.recv(flags=zmq.NOBLOCK)
            except zmq.Again:
                break
            if sub[:1] == b"\x01":
                self._replay(sub[1:])
        while self._pending_drops:
            # The ROUTER has no pipe for it any more: its connection closed before the monitor said so.
            self._drop(self._pending_drops.pop(), "disconnected", events)
        self._run_timers(self._clock_ns(), events)

    def _replay(self, prefix: bytes) -> None:
        now = self._clock_ns()
        for name, (topic, data, _) in list(self._cache.items()):
            if topic.startswith(prefix):
                self._xpub.send_multipart([topic, data], flags=zmq.NOBLOCK)
                self._lvc_replays += 1
                self._sent_ns[name] = now

    def _on_request(self, frames: list[zmq.Frame], t_recv_ns: int, events: list[HeadsetEvent]) -> None:
        identity = frames[0].bytes
        client = self._by_identity.get(identity)
        peer = client.client_id if client else f"connection {identity.hex()}"
        counted_as = frame_peer(frames[-1], client.client_id if client else None)  # per address, not connection
        if len(frames) != 2:
            self._inbox.reject("malformed", f"{peer}: expected one frame, got {len(frames) - 1}", counted_as)
            return
        msg = self._inbox.accept(frames[1].bytes, counted_as, detail=peer)
        if msg is None:
            if isinstance(self._inbox.last_error, VersionMismatch):
                self._refuse_foreign_hello(identity, frames[1].bytes, events)
            return
        if self._tap:
            self._tap("in", peer, msg)
        if msg.type == "hello":
            if self._auth is not None and not self._key_matches(identity, frames[1], msg, events):
                return
            self._on_hello(identity, frame_fd(frames[1]), msg, t_recv_ns, events)
            return
        if client is None or not client.live:
            if msg.type != "goodbye":
                self._send_identity(identity, None, "ack", {"ack_seq": msg.seq, "ack_type": msg.type,
                                                            "ok": False, "reason": NOT_WELCOMED})
            return
        client.last_seen_ns = t_recv_ns
        client.spoke_since_welcome = True
        if client.last_seq is not None and msg.seq > client.last_seq + 1:
            client.seq_gaps += msg.seq - client.last_seq - 1
        client.last_seq = msg.seq
        if msg.type == "heartbeat":
            self._send_client(client, "ack", {"ack_seq": msg.seq, "ack_type": msg.type, "ok": True, "reason": ""})
        elif msg.type == "clock_ping":
            p = msg.payload
            self._send_client(client, "clock_pong", {"ping_id": p["ping_id"], "t1_ns": p["t1_ns"],
                                                      "t2_ns": t_recv_ns, "t3_ns": self._clock_ns()})
        elif msg.type == "clock_pong":
            self._on_pong(client, msg, t_recv_ns, events)
        elif msg.type == "goodbye":
            self._send_client(client, "ack", {"ack_seq": msg.seq, "ack_type": msg.type, "ok": True, "reason": ""})
            self._drop(client, "goodbye", events)
        else:
            events.append(HeadsetRequest(client.client_id, msg))

    def _on_hello(self, identity: bytes, fd: int | None, msg: Message, now: int,
                  events: list[HeadsetEvent]) -> None:
        p = msg.payload
        cid = p["client_id"]
        version = negotiate_version(p["min_version"], p["max_version"])
        if version is None:
            reason = (f"no common protocol version: client speaks {p['min_version']}..{p['max_version']}, "
                      f"server speaks {list(SUPPORTED_VERSIONS)}")
            self._send_identity(identity, None, "welcome", self._welcome(False, None, reason))
            self._inbox.rejection_log.warn(f"{REQUEST_LINK} refused_hello", "headset link: refused hello from %s: %s",
                                           cid, reason)
            events.append(HeadsetRefused(cid, reason))
            return
        old = self._clients.get(cid)
        if old is not None and old.live and old.identity == identity and not old.spoke_since_welcome:
            old.last_seen_ns = now  # hello repeated before its welcome arrived (a retry): answer again
            self._send_client(old, "welcome", self._welcome(True, version, ""))
            return
        if old is not None and old.live and old.identity == identity:
            # Hello again on the same connection after it had spoken: the headset believed the link
            # lost (the server was silent) and starts over, so the session must send it again what
            # is pending. Report the drop first, as for any rejoin.
            self._drop(old, "hello_again", events)
        elif old is not None and old.live:
            # Back on a new connection before the old one's loss was noticed: report the drop
            # first, so every HeadsetRejoined follows a HeadsetDropped.
            self._drop(old, "reconnected", events)
        other = self._by_identity.get(identity)
        if other is not None and other.client_id != cid:  # one connection renamed itself
            self._drop(other, "replaced", events)
        client = _Client(cid, identity, fd, version, p["software"], now, Encoder(self._clock_ns, version=version),
                         next_sync_ns=now, round=self._round)
        self._clients[cid] = client
        self._by_identity[identity] = client
        self._send_client(client, "welcome", self._welcome(True, version, ""))
        log.info("headset link: %s %s (%s, protocol %d)", cid, "rejoined" if old else "connected",
                 p["software"], version)
        events.append(HeadsetRejoined(cid) if old else HeadsetConnected(cid))

    def _key_matches(self, identity: bytes, frame: zmq.Frame, msg: Message, events: list[HeadsetEvent]) -> bool:
        """Under CURVE a key speaks for one headset: the client_id its allow-list file is named after.
        A hello naming another is refused (and the headset of that name, if running, is left alone)."""
        cid = msg.payload["client_id"]
        try:
            key_name = frame.get("User-Id")
        except zmq.ZMQError:
            key_name = None
        if key_name == cid:
            return True
        reason = (f"key_mismatch: this connection's CURVE key is allowed as {key_name!r}, "
                  f"not as {cid!r} (the allow-list file name is the client_id)")
        self._send_identity(identity, None, "welcome", self._welcome(False, None, reason[:256]))
        self._inbox.reject("key_mismatch", f"hello from {cid!r} refused: {reason}", frame_peer(frame))
        events.append(HeadsetRefused(cid, reason))
        return False

    def _refuse_foreign_hello(self, identity: bytes, data: bytes, events: list[HeadsetEvent]) -> None:
        """A hello in another protocol version still deserves an answer saying why not."""
        try:
            obj = json.loads(data)
            payload = obj["payload"]
            if obj.get("type") != "hello":
                return
            cid = str(payload["client_id"])[:64]
            spoken = f"{payload['min_version']}..{payload['max_version']}"
        except (ValueError, KeyError, TypeError):
            return
        reason = f"no common protocol version: client speaks {spoken}, server speaks {list(SUPPORTED_VERSIONS)}"
        self._send_identity(identity, None, "welcome", self._welcome(False, None, reason))
        events.append(HeadsetRefused(cid, reason))

    def _welcome(self, accepted: bool, version: int | None, reason: str) -> dict:
        return {"accepted": accepted, "version": version, "reason": reason, "server_id": self.config.server_id,
                "session_id": self._session_id, "heartbeat_interval_ms": self.config.heartbeat_interval_ms}

    def _drop(self, client: _Client, reason: str, events: list[HeadsetEvent]) -> None:
        if not client.live:
            return
        client.live = False
        client.burst = None
        self._by_identity.pop(client.identity, None)
        log.warning("headset link: %s dropped (%s)", client.client_id, reason)
        events.append(HeadsetDropped(client.client_id, reason))

    # clock sync ---------------------------------------------------------------

    def _send_ping(self, client: _Client, burst: _Burst) -> None:
        burst.ping_id = client.next_ping_id
        client.next_ping_id += 1
        burst.sent += 1
        burst.t1_ns = self._clock_ns()
        self._send_client(client, "clock_ping", {"ping_id": burst.ping_id, "t1_ns": burst.t1_ns})

    def _on_pong(self, client: _Client, msg: Message, t4_ns: int, events: list[HeadsetEvent]) -> None:
        burst, p = client.burst, msg.payload
        if burst is None or p["ping_id"] != burst.ping_id or p["t1_ns"] != burst.t1_ns:
            return  # late answer to a ping already given up on
        burst.samples.append(clock_sample(burst.t1_ns, p["t2_ns"], p["t3_ns"], t4_ns))
        burst.ping_id = None
        self._advance_burst(client, burst, events)

    def _advance_burst(self, client: _Client, burst: _Burst, events: list[HeadsetEvent]) -> None:
        if burst.sent < self.config.clock_sync_burst:
            self._send_ping(client, burst)
            return
        client.burst = None
        client.next_sync_ns = self._clock_ns() + int(self.config.clock_sync_interval_s * 1e9)
        if not burst.samples:
            log.warning("headset link: clock sync with %s got no answers", client.client_id)
            return
        est = best_estimate(burst.samples)
        client.estimate = est
        self.publish("clock_offset", {"peer": client.client_id, "offset_ns": est.offset_ns,
                                      "delay_ns": est.delay_ns, "samples": est.samples})
        events.append(ClockEstimated(client.client_id, est))

    # timers -------------------------------------------------------------------

    def _refresh_cache(self, now: int) -> None:
        """Send again each cached message the stream has not carried for CACHE_REFRESH_MS: a frame
        the publisher dropped at its high-water mark (a subscriber starved on a busy PC) is healed
        within that time, and a one-time message (a prompt, a state change) is never lost for good.
        Topics that stream faster (cmo_pose) are never due. Same `seq`: clients apply it again."""
        due = now - CACHE_REFRESH_MS * 1_000_000
        for name, (topic, data, _) in list(self._cache.items()):
            if self._sent_ns.get(name, now) <= due:
                self._xpub.send_multipart([topic, data], flags=zmq.NOBLOCK)
                self._lvc_replays += 1
                self._sent_ns[name] = now

    def _run_timers(self, now: int, events: list[HeadsetEvent]) -> None:
        self._refresh_cache(now)
        timeout_ns = self.config.heartbeat_timeout_ms * 1_000_000
        ping_timeout_ns = self.config.clock_ping_timeout_ms * 1_000_000
        for c in list(self._clients.values()):
            if not c.live:
                continue
            if now - c.last_seen_ns > timeout_ns:
                self._drop(c, "heartbeat_timeout", events)
                continue
            if c.burst is None and now >= c.next_sync_ns:
                c.burst = _Burst()
                self._send_ping(c, c.burst)
            elif c.burst is not None and c.burst.ping_id is not None and now - c.burst.t1_ns > ping_timeout_ns:
                self._pings_lost += 1
                c.burst.ping_id = None
                self._advance_burst(c, c.burst, events)

    def _next_timer_ns(self, now: int) -> int:
        nxt = now + 1_000_000_000
        for name in self._cache:
            nxt = min(nxt, self._sent_ns.get(name, now) + CACHE_REFRESH_MS * 1_000_000)
        timeout_ns = self.config.heartbeat_timeout_ms * 1_000_000
        for c in self._clients.values():
            if not c.live:
                continue
            nxt = min(nxt, c.last_seen_ns + timeout_ns + 1)
            if c.burst is None:
                nxt = min(nxt, c.next_sync_ns)
            elif c.burst.ping_id is not None:
                nxt = min(nxt, c.burst.t1_ns + self.config.clock_ping_timeout_ms * 1_000_000 + 1)
        return max(now, nxt)

    # sending ------------------------------------------------------------------

    def _send_to(self, client_id: str, type_name: str, payload: dict) -> bool:
        client = self._clients.get(client_id)
        if client is None or not client.live:
            self._send_failures["not_connected"] += 1
            log.warning("headset link: cannot send %s to %s: not connected", type_name, client_id)
            return False
        return self._send_client(client, type_name, payload)

    def _send_client(self, client: _Client, type_name: str, payload: dict) -> bool:
        return self._send_identity(client.identity, client, type_name, payload)

    def _send_identity(self, identity: bytes, client: _Client | None, type_name: str, payload: dict) -> bool:
        encoder = client.encoder if client else Encoder(self._clock_ns)
        msg = encoder.message(type_name, payload)
        failure = send_routed(self._router, identity, [encode_message(msg)])
        if failure:
            self._send_failures[failure] += 1
            who = client.client_id if client else identity.hex()
            log.warning("headset link: %s to %s not sent (%s)", type_name, who, failure)
            if client is not None and failure == "unroutable" and client.live:
                # The connection is gone; presence events are reported by the next poll.
                self._pending_drops.append(client)
            return False
        if self._tap:
            self._tap("out", client.client_id if client else identity.hex(), msg)
        return True


__all__ = ["HeadsetLink", "HeadsetConnected", "HeadsetDropped", "HeadsetRejoined", "HeadsetRefused",
           "HeadsetRequest", "ClockEstimated", "HeadsetEvent", "LinkStats", "ClientInfo", "ALIGNMENT_NEEDED",
           "NOT_WELCOMED", "stream_types", "request_types", "reply_types"]
