"""Where each link lives. The server binds the headset link; the gateway binds its own.

Ports are defaults; every endpoint is configurable. Loopback is the default bind so a
fresh install never listens on the network; binding elsewhere turns CURVE on.
"""

from __future__ import annotations

import ipaddress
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


def parse_endpoint(text: str, default_port: int) -> Endpoint:
    """'host', 'host:port' or 'tcp://host:port' -> Endpoint."""
    t = text.removeprefix("tcp://")
    host, _, port = t.rpartition(":") if ":" in t else (t, "", "")
    if not host:
        host, port = t, ""
    try:
        return Endpoint(host or LOOPBACK, int(port) if port else default_port)
    except ValueError:
        raise ValueError(f"bad endpoint {text!r}: expected host[:port]") from None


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
