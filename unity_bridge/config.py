"""Configuration of the headset link, loaded once and checked field by field.

Loopback is the default bind, so a fresh install never listens on the network; bind to
anything else and CURVE turns on (curve="auto"), which then needs the server key pair and
an allow-list directory of headset public keys (see protocols/keys.py for the layout).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from protocols import headset_rules as rules
from protocols.links import HEADSET_REQUEST_PORT, HEADSET_STREAM_PORT, LOOPBACK
from protocols.transport import (CURVE_MODES, REQUEST_OPTIONS, STREAM_OPTIONS, CurveServerKeys,
                                 TransportOptions, curve_required)


class ConfigError(ValueError):
    """A bad configuration value; the message names the source and the field."""

    def __init__(self, message: str, detail: str | None = None) -> None:
        super().__init__(message)
        self.detail = detail if detail is not None else message


@dataclass(frozen=True)
class HeadsetLinkConfig:
    """Where the headset link binds and how it watches its peers.

    Ports 0 pick free ports (tests). `heartbeat_interval_ms` is what clients are told to
    use in `welcome`; a welcomed client silent for `heartbeat_timeout_ms` is dropped.
    Clock sync: a burst of `clock_sync_burst` pings, one at a time, right after welcome
    and then every `clock_sync_interval_s`; a ping unanswered for `clock_ping_timeout_ms`
    is counted lost.
    """

    host: str = LOOPBACK
    stream_port: int = HEADSET_STREAM_PORT
    request_port: int = HEADSET_REQUEST_PORT
    curve: str = "auto"
    keys_dir: Path | None = None
    server_secret_file: Path | None = None
    allowed_clients_dir: Path | None = None
    server_id: str = "experiment-server"
    heartbeat_interval_ms: int = rules.HEARTBEAT_INTERVAL_MS
    heartbeat_timeout_ms: int = rules.HEARTBEAT_TIMEOUT_MS
    clock_sync_burst: int = rules.CLOCK_SYNC_BURST
    clock_sync_interval_s: float = rules.CLOCK_SYNC_INTERVAL_S
    clock_ping_timeout_ms: int = rules.CLOCK_PING_TIMEOUT_MS
    stream_options: TransportOptions = field(default=STREAM_OPTIONS, repr=False)
    request_options: TransportOptions = field(default=REQUEST_OPTIONS, repr=False)

    def __post_init__(self) -> None:
        try:
            self._check()
        except ConfigError as exc:
            raise ConfigError(f"headset link config: {exc.detail}", exc.detail) from None

    def _check(self) -> None:
        def bad(name: str, why: str) -> ConfigError:
            return ConfigError(f"{name}: {why} (got {getattr(self, name)!r})")

        if not isinstance(self.host, str) or not self.host:
            raise bad("host", "must be a host name or address")
        for name in ("stream_port", "request_port"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not 0 <= v <= 65535:
                raise bad(name, "must be an integer port 0..65535 (0 = any free port)")
        if self.stream_port and self.stream_port == self.request_port:
            raise bad("request_port", "must differ from stream_port")
        if self.curve not in CURVE_MODES:
            raise bad("curve", f"must be one of {', '.join(CURVE_MODES)}")
        for name in ("heartbeat_interval_ms", "heartbeat_timeout_ms", "clock_sync_burst", "clock_ping_timeout_ms"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise bad(name, "must be a positive integer")
        if self.heartbeat_timeout_ms <= self.heartbeat_interval_ms:
            raise bad("heartbeat_timeout_ms", "must exceed heartbeat_interval_ms")
        if not isinstance(self.clock_sync_interval_s, (int, float)) or self.clock_sync_interval_s <= 0:
            raise bad("clock_sync_interval_s", "must be a positive number of seconds")

    @classmethod
    def from_mapping(cls, data: Any, source: str = "headset link config") -> HeadsetLinkConfig:
        """Build from a parsed YAML/JSON mapping; unknown keys and bad values name the field."""
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: expected a mapping, got {type(data).__name__}")
        known = {f.name for f in fields(cls)} - {"stream_options", "request_options"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"{source}: unknown field(s) {', '.join(map(str, unknown))}; "
                              f"known: {', '.join(sorted(known))}")
        kwargs = dict(data)
        for name in ("keys_dir", "server_secret_file", "allowed_clients_dir"):
            if kwargs.get(name) is not None:
                kwargs[name] = Path(kwargs[name])
        try:
            return cls(**kwargs)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc.detail}", exc.detail) from None

    @property
    def curve_enabled(self) -> bool:
        return curve_required(self.host, self.curve)

    def server_keys(self) -> CurveServerKeys | None:
        """The CURVE keys to use, or None when CURVE is off; a missing file names itself."""
        if not self.curve_enabled:
            return None
        secret = self.server_secret_file or (self.keys_dir / "server.key_secret" if self.keys_dir else None)
        allowed = self.allowed_clients_dir or (self.keys_dir / "clients" if self.keys_dir else None)
        if secret is None or allowed is None:
            why = "binds to a non-loopback address" if self.curve == "auto" else "has curve=on"
            raise ConfigError(f"headset link {why} so CURVE is required: set keys_dir (holding server.key_secret "
                              f"and clients/) or server_secret_file and allowed_clients_dir; create keys with "
                              f"`comanip keys server --dir DIR` and `comanip keys headset-1 --dir DIR/clients`")
        try:
            return CurveServerKeys.load(secret, allowed)
        except (OSError, ValueError) as exc:
            raise ConfigError(f"headset link CURVE keys: {exc}") from None
