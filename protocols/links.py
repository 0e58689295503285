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
