"""Where each link lives. The server binds the headset link; the gateway binds its own.

Ports are defaults; every endpoint is configurable. Loopback is the default bind so a
fresh install never listens on the network; binding elsewhere turns CURVE on.
"""

from __future__ import annotations

import ipaddress
import re
import socket
from collections.abc import Callable
from dataclasses import dataclass

HEADSET_STREAM_PORT = 5560     # server XPUB -> headset SUB: goal, CMO, prompts, state
HEADSET_REQUEST_PORT = 5561    # headset DEALER -> server ROUTER: hello, pings, answers
GATEWAY_STATE_PORT = 5570      # gateway PUB -> server SUB: gateway_state
GATEWAY_COMMAND_PORT = 5571    # server DEALER -> gateway ROUTER: commands, heartbeat (deadman)

LOOPBACK = "127.0.0.1"


@dataclass(frozen=True, slots=True)
class Endpoint:
    host: str
    port: int

    def bind_url(self) -> str:
        return f"tcp://{self.host}:{self.port}"

    def connect_url(self) -> str:
        return f"tcp://{self.host}:{self.port}"

    @property
    def is_loopback(self) -> bool:
        return is_loopback_host(self.host)


ENDPOINT_FORMS = "host, host:port, tcp://host:port ([v6-address] in brackets when a port follows)"
_NAME = re.compile(r"[A-Za-z0-9_](?:[A-Za-z0-9_.-]{0,252})")  # a DNS name or a network interface name


class EndpointError(ValueError):
    """An address or endpoint option that is not one of ENDPOINT_FORMS; the message is one line."""


def check_port(text: str | int, *, allow_zero: bool = False) -> int:
    """A TCP port 1..65535 (or 0, "a free one", where a socket binds), or EndpointError."""
    t = str(text).strip()
    lo = 0 if allow_zero else 1
    if not t.isdigit() or not lo <= int(t) <= 65535:
        raise EndpointError(f"bad port {str(text)!r}: expected a number {lo}..65535")
    return int(t)


def check_host(text: str, *, bind: bool = False) -> str:
    """A host as written (IPv4, [IPv6] or IPv6, a name, an interface name; `*` only to bind), or
    EndpointError. Dotted digits must be an address (999.1.1.1 is refused, not looked up as a name)."""
    t = text.strip()
    if "://" in t:
        raise EndpointError(f"bad host {text!r}: give the address alone, not a URL (its port has its own option)")
    inner = t[1:-1] if t.startswith("[") and t.endswith("]") else t
    if t == "*" and bind:
        return t
    if ":" in inner:
        try:
            ipaddress.IPv6Address(inner.split("%", 1)[0])
        except ValueError:
            raise EndpointError(f"bad host {text!r}: not an IPv6 address") from None
        return t
    if inner is not t:
        raise EndpointError(f"bad host {text!r}: brackets are for IPv6 addresses")
    if inner and all(c.isdigit() or c == "." for c in inner):
        try:
            socket.inet_aton(inner)
        except OSError:
            raise EndpointError(f"bad host {text!r}: not an IPv4 address") from None
        return t
    if not _NAME.fullmatch(inner):
        raise EndpointError(f"bad host {text!r}: expected an address, a host name or an interface name"
                            + (" (or * for every interface)" if bind else ""))
    return t


def parse_endpoint(text: str, default_port: int, *, bind: bool = False) -> Endpoint:
    """One of ENDPOINT_FORMS -> Endpoint, or EndpointError saying what is wrong in one line."""
    t = text.strip()
    scheme, sep, rest = t.partition("://")
    if sep:
        if scheme != "tcp":
            raise EndpointError(f"bad endpoint {text!r}: only tcp:// endpoints (forms: {ENDPOINT_FORMS})")
        t = rest
    if t.startswith("[") and "]" in t:
        host, _, tail = t.partition("]")
        host += "]"
        if tail and not tail.startswith(":"):
            raise EndpointError(f"bad endpoint {text!r}: expected [v6-address]:port")
        port = tail[1:] if tail else None
    elif t.count(":") == 1:
        host, port = t.split(":")
    else:
        host, port = t, None  # no port, or an IPv6 address without one
    if sep and port is None:
        raise EndpointError(f"bad endpoint {text!r}: a tcp:// endpoint needs its port (tcp://host:port)")
    try:
        return Endpoint(check_host(host or "", bind=bind),
                        default_port if port is None else check_port(port, allow_zero=bind))
    except EndpointError as exc:
        raise EndpointError(f"bad endpoint {text!r}: {exc} (forms: {ENDPOINT_FORMS})") from None


def _option_type(convert: Callable[[str], object]) -> Callable[[str], object]:
    """An argparse `type`: EndpointError -> ArgumentTypeError, so the CLI prints one line and exits 2."""
    import argparse

    def parse(text: str) -> object:
        try:
            return convert(text)
        except EndpointError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    parse.__name__ = getattr(convert, "__name__", "value")
    return parse


def bind_host_option() -> Callable[[str], object]:
    """argparse type of an option naming where to bind (address, name, interface or *)."""
    return _option_type(lambda t: check_host(t, bind=True))


def host_option() -> Callable[[str], object]:
    """argparse type of an option naming a host to connect to."""
    def host(t: str) -> str:
        if t.strip().count(":") == 1 or t.strip().startswith("tcp://"):
            raise EndpointError(f"bad host {t!r}: give the host alone (its port has its own option)")
        return check_host(t)
    return _option_type(host)


def port_option(*, allow_zero: bool = False) -> Callable[[str], object]:
    """argparse type of a port option (0 = a free one, where a socket binds)."""
    return _option_type(lambda t: check_port(t, allow_zero=allow_zero))


def connect_url_option(default_port: int) -> Callable[[str], object]:
    """argparse type of an endpoint to connect to, given in any of ENDPOINT_FORMS: the tcp:// URL."""
    return _option_type(lambda t: parse_endpoint(t, default_port).connect_url())


def bound_address(host: str) -> str | None:
    """The IP address libzmq binds for `host`, or None if it cannot bind it here.

    libzmq takes an interface name before an IP literal (an interface may be named `127.9`), resolves
    names, and reads `127.9` as 127.0.0.9: rather than guess its rules, let it bind a throwaway
    socket on a free port and read the address it chose (ZMQ_LAST_ENDPOINT)."""
    import zmq  # here, not at import: the rest of this module is plain data

    text = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not text or text == "*":
        return "0.0.0.0"
    ctx = zmq.Context(io_threads=1)
    sock = ctx.socket(zmq.ROUTER)
    try:
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.IPV6, 1 if ":" in text else 0)
        sock.bind(f"tcp://{text}:0")
        endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
    except zmq.ZMQError:
        return None
    finally:
        sock.close(0)
        ctx.term()
    return endpoint.removeprefix("tcp://").rsplit(":", 1)[0].strip("[]")


def is_loopback_host(host: str) -> bool:
    """True only if `host` provably binds to a loopback address on this machine.

    Anything else — the wildcard, a routable address, a name that does not resolve here, an interface
    whose address is not loopback — is off loopback, where CURVE is required."""
    text = host.strip()
    try:
        literal = ipaddress.ip_address(text[1:-1] if text.startswith("[") and text.endswith("]") else text)
    except ValueError:
        literal = None
    if literal is not None and not literal.is_loopback:
        return False  # off loopback whatever an interface of that name would bind: no need to bind it
    address = bound_address(text)
    if address is None:
        return False
    try:
        return ipaddress.ip_address(address.split("%", 1)[0]).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True, slots=True)
class LinkSpec:
    """One link as the schemas name it (`x-links`): who binds, who connects, how frames look."""

    name: str
    binder: str
    bind_socket: str
    connector: str
    connect_socket: str
    default_port: int | None
    framing: str
    carries: str


LINKS: tuple[LinkSpec, ...] = (
    LinkSpec("headset.stream", "experiment server", "XPUB", "headset (Unity app, headset-sim)", "SUB",
             HEADSET_STREAM_PORT, "[topic, envelope JSON]",
             "goal, live CMO pose, prompts, session state, clock offsets; the latest message of each topic "
             "is replayed to every new subscription"),
    LinkSpec("headset.requests", "experiment server", "ROUTER", "headset (Unity app, headset-sim)", "DEALER",
             HEADSET_REQUEST_PORT, "[envelope JSON]",
             "hello/welcome, heartbeats, clock ping/pong, answers and their acks"),
    LinkSpec("gateway.state", "gateway", "PUB", "experiment server", "SUB", GATEWAY_STATE_PORT,
             "[topic, envelope JSON]", "the gateway's control-loop state"),
    LinkSpec("gateway.commands", "gateway", "ROUTER", "experiment server", "DEALER", GATEWAY_COMMAND_PORT,
             "[envelope JSON]", "commands and their acks; the server's heartbeat is the gateway's deadman"),
    LinkSpec("recorder", "-", "-", "-", "-", None, "-", "server-internal records: logged, never sent on a socket"),
)
