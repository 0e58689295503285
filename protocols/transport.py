"""The ZeroMQ transport rules every comanip link follows (headset link, gateway command port).

Why one module: the headset's NetMQ client, the experiment server and the gateway must
agree on heartbeats, size limits and security, and a rule fixed here is fixed everywhere.

Public API
----------
``TransportOptions``          per-socket options (ZMTP heartbeats, MAXMSGSIZE, HWMs, LINGER 0).
``STREAM_OPTIONS``            defaults for PUB/XPUB/SUB streams (small SNDHWM: newest wins).
``REQUEST_OPTIONS``           defaults for ROUTER/DEALER request links.
``CurveServerKeys``           server key pair + allow-list directory of client public keys.
``CurveClientKeys``           client key pair + the server's public key.
``curve_required(host, mode)``  "auto" -> CURVE on unless ``host`` is loopback; "on"/"off" as said.
``make_socket(ctx, kind, options, *, server_keys=None, client_keys=None, zap_domain=...)``
                              a socket with every option set; CURVE server/client when keys given.
``bind(sock, host, port) -> int``  bind, port 0 = a free port; returns the bound port.
``connect_url(host, port)``   "tcp://host:port".
``send_routed(sock, identity, frames) -> str | None``
                              ROUTER send with ROUTER_MANDATORY + DONTWAIT; returns None on
                              success or "unroutable"/"would_block" instead of blocking or raising.
``start_authenticator(ctx, domain, allowed_dir)``
                              start an ``AllowListAuthenticator`` for the server sockets of `ctx`
                              whose ZAP domain is `domain` (``make_socket(..., zap_domain=domain)``).
``AllowListAuthenticator``    ZAP handler (a ``zmq.auth.thread.ThreadAuthenticator``) accepting only
                              client keys found in a directory, re-read at every handshake; every
                              refusal is logged with the key and the peer address, and counted. An
                              accepted key's ZAP User-Id (``frame.get("User-Id")`` on each message)
                              is its file's stem, the one client_id that key may claim.
``SocketMonitor``             non-blocking reader of a socket's monitor events (ACCEPTED,
                              HANDSHAKE_SUCCEEDED, HANDSHAKE_FAILED_*, DISCONNECTED) as ``LinkEvent``.
``frame_fd(frame)``           the connection (file descriptor) a received frame came in on, which
                              is what the monitor's ACCEPTED/DISCONNECTED events name.

Framing (fixed for every link, see docs/protocol.md): PUB/XPUB frames are multipart
``[topic (utf-8 type name), envelope JSON]``; DEALER->ROUTER requests and replies are one
frame ``[envelope JSON]`` (the ROUTER sees ``[identity, json]``).

Size limit: MAXMSGSIZE is a transport guard against memory exhaustion, set to
``TRANSPORT_MAX_BYTES`` = 4 x MAX_MESSAGE_BYTES. libzmq answers a frame above MAXMSGSIZE by
disconnecting the peer without telling anyone why, so the guard sits above the codec's
limit: a frame between the two reaches ``codec.Inbox`` and is rejected with a (rate-limited) logged line
naming the sender and counted as "oversized", and only a grossly oversized frame costs the
sender its connection (which it re-establishes by itself).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth
import zmq.utils.z85
from zmq.auth.thread import ThreadAuthenticator
from zmq.utils.monitor import recv_monitor_message

from protocols.codec import MAX_MESSAGE_BYTES
from protocols.keys import allowed_keys, load_public_key, load_secret_certificate
from protocols.links import is_loopback_host

log = logging.getLogger("comanip.transport")

TRANSPORT_MAX_BYTES = 4 * MAX_MESSAGE_BYTES
"""ZMQ_MAXMSGSIZE: frames above it cost the sender its connection (see module docstring)."""

CURVE_MODES = ("auto", "on", "off")


@dataclass(frozen=True, slots=True)
class TransportOptions:
    """Socket options shared by both ends of a link.

    ZMTP heartbeats: a PING every ``heartbeat_ivl_ms``; no traffic for ``heartbeat_timeout_ms``
    after it and the connection is closed, so a frozen or unplugged peer is noticed within
    about IVL + TIMEOUT (~0.8 s) instead of never (a half-open TCP connection stays open).
    ``heartbeat_ttl_ms`` tells the remote end to apply the same rule to us (libzmq rounds it
    down to deciseconds; below 100 it has no effect).
    """

    heartbeat_ivl_ms: int = 200
    heartbeat_timeout_ms: int = 600
    heartbeat_ttl_ms: int = 1000
    max_msg_size: int = TRANSPORT_MAX_BYTES
    sndhwm: int = 1000
    rcvhwm: int = 1000
    linger_ms: int = 0
    reconnect_ivl_ms: int = 100
    reconnect_ivl_max_ms: int = 1000

    def __post_init__(self) -> None:
        for name in ("heartbeat_ivl_ms", "heartbeat_timeout_ms", "max_msg_size", "sndhwm", "rcvhwm"):
            if getattr(self, name) <= 0:
                raise ValueError(f"TransportOptions.{name} must be > 0, got {getattr(self, name)}")


STREAM_OPTIONS = TransportOptions(sndhwm=16, rcvhwm=1000)
"""Streams carry latest-value data: a slow subscriber loses old frames, never blocks the server
(the publisher's small SNDHWM drops them). The subscriber's RCVHWM is deliberately large: when a
receive pipe fills, libzmq stops reading that connection, misses the peer's PINGs, times it out,
and on the reconnect libzmq 4.3.5 can abort the process (assertion `_input_stopped`,
zeromq/libzmq#3937). Clients drain the SUB every frame anyway, keeping the newest per topic."""

REQUEST_OPTIONS = TransportOptions()


@dataclass(frozen=True, slots=True)
class CurveServerKeys:
    """The server's own key pair and the directory of client public keys it accepts."""

    public: bytes
    secret: bytes
    allowed_clients_dir: Path

    @classmethod
    def load(cls, secret_file: str | Path, allowed_clients_dir: str | Path) -> CurveServerKeys:
        public, secret = load_secret_certificate(secret_file)
        allowed = Path(allowed_clients_dir)
        if not allowed.is_dir():
            raise FileNotFoundError(f"CURVE allow-list directory {allowed} does not exist "
                                    f"(put the headsets' public .key files there)")
        return cls(public, secret, allowed)


@dataclass(frozen=True, slots=True)
class CurveClientKeys:
    """A client's own key pair and the public key of the server it trusts."""

    public: bytes
    secret: bytes
    server_public: bytes

    @classmethod
    def load(cls, secret_file: str | Path, server_public_file: str | Path) -> CurveClientKeys:
        public, secret = load_secret_certificate(secret_file)
        return cls(public, secret, load_public_key(server_public_file))


def curve_required(host: str, mode: str) -> bool:
    """CURVE is on by default whenever a socket binds to anything but loopback."""
    if mode not in CURVE_MODES:
        raise ValueError(f"curve must be one of {CURVE_MODES}, got {mode!r}")
    if mode == "auto":
        return not is_loopback_host(host)
    return mode == "on"


def make_socket(ctx: zmq.Context, kind: int, options: TransportOptions = REQUEST_OPTIONS, *,
                server_keys: CurveServerKeys | None = None,
                client_keys: CurveClientKeys | None = None,
                zap_domain: str = "comanip") -> zmq.Socket:
    """A socket of `kind` with every transport rule applied (set before bind/connect)."""
    if server_keys is not None and client_keys is not None:
        raise ValueError("a socket is either a CURVE server or a CURVE client, not both")
    sock = ctx.socket(kind)
    sock.setsockopt(zmq.LINGER, options.linger_ms)
    sock.setsockopt(zmq.HEARTBEAT_IVL, options.heartbeat_ivl_ms)
    sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, options.heartbeat_timeout_ms)
    sock.setsockopt(zmq.HEARTBEAT_TTL, options.heartbeat_ttl_ms)
    sock.setsockopt(zmq.MAXMSGSIZE, options.max_msg_size)
    sock.setsockopt(zmq.SNDHWM, options.sndhwm)
    sock.setsockopt(zmq.RCVHWM, options.rcvhwm)
    sock.setsockopt(zmq.RECONNECT_IVL, options.reconnect_ivl_ms)
    sock.setsockopt(zmq.RECONNECT_IVL_MAX, options.reconnect_ivl_max_ms)
    if kind == zmq.ROUTER:
        # Unroutable replies raise EHOSTUNREACH instead of vanishing; send with DONTWAIT.
        sock.setsockopt(zmq.ROUTER_MANDATORY, 1)
    if kind == zmq.XPUB:
        # Pass every subscription up, duplicates included, so each (re)joining
        # subscriber triggers a last-value-cache answer.
        sock.setsockopt(zmq.XPUB_VERBOSE, 1)
    if server_keys is not None:
        sock.setsockopt(zmq.ZAP_DOMAIN, zap_domain.encode())
        sock.curve_secretkey = server_keys.secret
        sock.curve_publickey = server_keys.public
        sock.curve_server = True
    if client_keys is not None:
        sock.curve_secretkey = client_keys.secret
        sock.curve_publickey = client_keys.public
        sock.curve_serverkey = client_keys.server_public
    return sock


def connect_url(host: str, port: int) -> str:
    return f"tcp://{host}:{port}"


def bind(sock: zmq.Socket, host: str, port: int) -> int:
    """Bind to host:port (port 0 picks a free one) and return the port actually bound."""
    try:
        sock.bind(f"tcp://{host}:{port if port else '*'}")
    except zmq.ZMQError as exc:
        raise OSError(f"cannot bind tcp://{host}:{port}: {exc}") from None
    endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
    return int(endpoint.rsplit(":", 1)[1])


def send_routed(sock: zmq.Socket, identity: bytes, frames: list[bytes]) -> str | None:
    """Send to one ROUTER peer without ever blocking; None on success, else why it failed."""
    try:
        sock.send_multipart([identity, *frames], flags=zmq.DONTWAIT)
    except zmq.ZMQError as exc:
        if exc.errno == zmq.EHOSTUNREACH:
            return "unroutable"
        if exc.errno == zmq.EAGAIN:
            return "would_block"
        raise
    return None


def frame_peer(frame: zmq.Frame, name: str | None = None) -> str:
    """Who sent `frame`, as rejections are counted: its network address (libzmq's Peer-Address), with
    `name` (a client_id once welcomed) or else the CURVE key's allow-list name in front. Not the ZeroMQ
    connection: a peer that reconnects for every frame must stay one peer in the counts and the log."""
    try:
        address = frame.get("Peer-Address") or "?"
    except (zmq.ZMQError, AttributeError, TypeError, ValueError):
        address = "?"
    if name is None:
        try:
            key = frame.get("User-Id")
        except (zmq.ZMQError, AttributeError, TypeError, ValueError):
            key = None
        name = f"key {key}" if key else None
    return f"{name}@{address}" if name else str(address)


def frame_fd(frame: zmq.Frame) -> int | None:
    """The file descriptor of the connection `frame` arrived on (None if libzmq will not say)."""
    try:
        return int(frame.get(zmq.SRCFD))
    except (zmq.ZMQError, AttributeError, TypeError, ValueError):
        return None


class AllowListAuthenticator(ThreadAuthenticator):
    """ZAP handler: a CURVE client is let in only if its public key file is in the allow-list.

    The directory is re-read at every handshake, so adding or removing a headset's
    ``.key`` file takes effect without a restart. A refusal is logged at WARNING with the
    Z85 key and the peer address (the only place both are known) and counted in `refused`;
    a refused client retries forever, so repeats of one key are logged at most every 10 s.
    One per context (libzmq allows one ZAP handler per context); `add_domain` covers more
    server sockets with other allow-lists.
    """

    def __init__(self, context: zmq.Context, *, logger: logging.Logger = log) -> None:
        super().__init__(context=context, log=logging.getLogger("comanip.transport.zap"))
        self._logger = logger
        self._lock = threading.Lock()
        self._address = ""
        self._dirs: dict[str, Path] = {}
        self.refused = 0
        self.accepted = 0
        self.refusals: list[tuple[str, str]] = []  # (z85 key, peer address), newest last, bounded
        self._last_logged: dict[str, tuple[float, int]] = {}
        self._names: dict[bytes, str] = {}  # z85 key -> the stem of the .key file that let it in

    def add_domain(self, domain: str, allowed_clients_dir: Path) -> None:
        self._dirs[domain] = Path(allowed_clients_dir)
        self.configure_curve_callback(domain=domain, credentials_provider=self)

    async def handle_zap_message(self, msg: list[bytes]) -> None:
        # Frame 3 of a ZAP request is the peer address; the key check below wants it for its log.
        self._address = msg[3].decode("utf-8", "replace") if len(msg) > 3 else "?"
        await super().handle_zap_message(msg)

    def curve_user_id(self, client_public_key: bytes) -> str:
        """The ZAP User-Id of an accepted key: the name of its allow-list file (`comanip keys NAME`
        writes NAME.key), which libzmq then attaches to every message of that connection
        (``frame.get("User-Id")``), so a link can hold a key to the one client_id it was issued for."""
        z85 = zmq.utils.z85.encode(client_public_key)
        with self._lock:
            return self._names.get(z85, z85.decode("ascii"))

    def callback(self, domain: str, key: bytes) -> bool:
        """Called by the ZAP thread with the client's Z85 public key."""
        directory = self._dirs.get(domain)
        allowed: dict[bytes, str] = {}
        if directory is not None:
            try:
                allowed = allowed_keys(directory)
            except (OSError, ValueError) as exc:
                self._logger.error("CURVE: cannot read allow-list %s: %s", directory, exc)
        z85 = key.decode("ascii", "replace")
        with self._lock:
            if key in allowed:
                self.accepted += 1
                self._names[key] = allowed[key]
                return True
            self.refused += 1
            self.refusals = [*self.refusals[-31:], (z85, self._address)]
            # A refused client keeps reconnecting: log a key once, then at most every 10 s.
            now = time.monotonic()
            last, repeats = self._last_logged.get(z85, (float("-inf"), 0))
            if now - last < 10.0:
                self._last_logged[z85] = (last, repeats + 1)
                return False
            self._last_logged[z85] = (now, 0)
        again = f" ({repeats} more attempts since last logged)" if repeats else ""
        self._logger.warning("CURVE: refused client key %s from %s (domain %s): not in allow-list %s%s",
                             z85, self._address, domain, directory, again)
        return False


def start_authenticator(ctx: zmq.Context, domain: str, allowed_clients_dir: Path,
                        *, logger: logging.Logger = log) -> AllowListAuthenticator:
    auth = AllowListAuthenticator(ctx, logger=logger)
    auth.start()
    auth.add_domain(domain, allowed_clients_dir)
    return auth


@dataclass(frozen=True, slots=True)
class LinkEvent:
    """One socket monitor event: what happened and on which connection (fd), if known."""

    kind: str          # "accepted", "handshake_succeeded", "handshake_failed", "disconnected", ...
    fd: int | None
    endpoint: str
    detail: int = 0


_EVENT_NAMES = {
    zmq.EVENT_ACCEPTED: "accepted",
    zmq.EVENT_CONNECTED: "connected",
    zmq.EVENT_HANDSHAKE_SUCCEEDED: "handshake_succeeded",
    zmq.EVENT_HANDSHAKE_FAILED_AUTH: "handshake_failed_auth",
    zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL: "handshake_failed_protocol",
    zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL: "handshake_failed",
    zmq.EVENT_DISCONNECTED: "disconnected",
}
_FD_EVENTS = (zmq.EVENT_ACCEPTED, zmq.EVENT_CONNECTED, zmq.EVENT_DISCONNECTED)


class SocketMonitor:
    """Reads a socket's monitor pipe without blocking; `sock` is the monitored socket.

    Register `.socket` in a poller to wake on events. Only the events in _EVENT_NAMES are
    requested, so the pipe stays quiet.
    """

    def __init__(self, sock: zmq.Socket) -> None:
        mask = 0
        for ev in _EVENT_NAMES:
            mask |= ev
        self.socket = sock.get_monitor_socket(events=mask)
        self._monitored = sock

    def read(self) -> list[LinkEvent]:
        out: list[LinkEvent] = []
        while True:
            try:
                raw = recv_monitor_message(self.socket, flags=zmq.NOBLOCK)
            except zmq.Again:
                return out
            event = int(raw["event"])
            value = int(raw["value"])
            endpoint = raw["endpoint"].decode("utf-8", "replace") if isinstance(raw["endpoint"], bytes) else str(raw["endpoint"])
            out.append(LinkEvent(_EVENT_NAMES.get(event, f"event_{event}"),
                                 value if event in _FD_EVENTS else None, endpoint, value))

    def close(self) -> None:
        try:
            self._monitored.disable_monitor()
        except zmq.ZMQError:
            pass
        self.socket.close(0)


__all__ = ["TRANSPORT_MAX_BYTES", "CURVE_MODES", "TransportOptions", "STREAM_OPTIONS", "REQUEST_OPTIONS",
           "CurveServerKeys", "CurveClientKeys", "curve_required", "make_socket", "connect_url", "bind",
           "send_routed", "frame_fd", "AllowListAuthenticator", "start_authenticator", "LinkEvent",
           "SocketMonitor"]
