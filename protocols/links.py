"""Where each link lives. The server binds the headset link; the gateway binds its own.

Ports are defaults; every endpoint is configurable. Loopback is the default bind so a
fresh install never listens on the network; binding elsewhere turns CURVE on.
"""

from __future__ import annotations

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
        return self.host in ("127.0.0.1", "localhost", "::1") or self.host.startswith("127.")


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


def is_loopback_host(host: str) -> bool:
    return Endpoint(host, 0).is_loopback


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
