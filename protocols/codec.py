"""Encode and check every message that crosses a process boundary.

Bytes in, messages out, no sockets (the h11 shape): links call `Encoder.encode`
before sending and `Inbox.accept` on what they receive. A bad frame from a peer is
never a crash and never silently accepted: `Inbox` counts it per peer and reason, logs a line
saying what was wrong and from whom, and returns None. The log is rate-limited per peer and reason
(`RejectionLog`): the first rejection at once, then at most one summary line per 10 s with the
count since, so a peer sending garbage in a loop cannot fill the disk; the counts stay exact. A peer
is its network address (plus the client_id or key name once known), not its ZeroMQ connection: a
fuzzer that reconnects for every frame is still one peer. At most `MAX_PEERS` peers are told apart;
the rest are counted together as `OTHER_PEERS`, so neither the counts nor the log grow with them.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any, Callable

import fastjsonschema

from protocols.schema import envelope_validator, message_types, payload_validator

PROTOCOL_VERSION = 1
SUPPORTED_VERSIONS = (1,)
MAX_MESSAGE_BYTES = 64 * 1024
"""Largest accepted frame; also set as ZMQ_MAXMSGSIZE so the transport drops bigger ones first."""

log = logging.getLogger("comanip.protocols")


class ProtocolError(Exception):
    """A message that breaks the protocol. `reason` is a short stable code for counting."""

    reason = "protocol_error"


class MalformedMessage(ProtocolError):
    reason = "malformed"


class OversizedMessage(ProtocolError):
    reason = "oversized"


class UnknownType(ProtocolError):
    reason = "unknown_type"


class UnexpectedType(UnknownType):
    """A known type that has no business on this link (e.g. gateway_state sent to the headset port)."""

    reason = "unexpected_type"


class VersionMismatch(ProtocolError):
    reason = "wrong_version"


class InvalidPayload(ProtocolError):
    reason = "invalid_payload"


class NonFiniteNumber(ProtocolError):
    """A number that parses to infinity (e.g. `1e400`): valid JSON text, never a valid pose or gain."""

    reason = "non_finite"


class IntegerOutOfRange(ProtocolError):
    """An integer outside int64 (what the C# side and every ns stamp use), however many digits."""

    reason = "integer_out_of_range"


INT64_MIN, INT64_MAX = -(2 ** 63), 2 ** 63 - 1
_INT64_DIGITS = len(str(INT64_MIN))


@dataclass(frozen=True, slots=True)
class Message:
    """One decoded, validated message."""

    type: str
    version: int
    seq: int
    stamp_ns: int
    payload: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"type": self.type, "version": self.version, "seq": self.seq,
                "stamp_ns": self.stamp_ns, "payload": self.payload}


def check_payload(type_name: str, payload: Any) -> None:
    """Raise UnknownType / InvalidPayload unless `payload` is valid for `type_name`."""
    if type_name not in message_types():
        raise UnknownType(f"unknown message type {type_name!r}")
    try:
        payload_validator(type_name)(payload)
    except fastjsonschema.JsonSchemaValueException as exc:
        raise InvalidPayload(f"{type_name}: {exc.message}") from None


def decode(data: bytes, *, max_bytes: int = MAX_MESSAGE_BYTES,
           versions: tuple[int, ...] = SUPPORTED_VERSIONS) -> Message:
    """Parse and validate one frame; raise a ProtocolError subclass saying what is wrong."""
    if len(data) > max_bytes:
        raise OversizedMessage(f"{len(data)} bytes > limit {max_bytes}")
    try:
        obj = json.loads(data, parse_constant=_reject_constant, parse_float=_finite_float, parse_int=_int64)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MalformedMessage(f"not JSON: {exc}") from None
    except RecursionError:
        raise MalformedMessage("not JSON: nested too deeply") from None
    try:
        envelope_validator()(obj)
    except fastjsonschema.JsonSchemaValueException as exc:
        raise MalformedMessage(f"bad envelope: {exc.message}") from None
    if obj["version"] not in versions:
        raise VersionMismatch(f"version {obj['version']} not in supported {list(versions)}")
    check_payload(obj["type"], obj["payload"])
    # JSON Schema counts 3.0 as an integer; hand the rest of the program real ints.
    return Message(obj["type"], int(obj["version"]), int(obj["seq"]), int(obj["stamp_ns"]), obj["payload"])


def _reject_constant(name: str) -> float:
    """NaN and Infinity are not JSON (RFC 8259) and must never reach a pose or a controller."""
    raise json.JSONDecodeError(f"{name} is not allowed", name, 0)


def _finite_float(text: str) -> float:
    """`1e400` is valid JSON but overflows to infinity: refuse it like the word Infinity."""
    value = float(text)
    if not math.isfinite(value):
        raise NonFiniteNumber(f"number {text[:32]!r} is not finite as a double")
    return value


def _int64(text: str) -> int:
    """Refuse integers beyond int64 before converting (a 5,000-digit integer would raise ValueError)."""
    if len(text) > _INT64_DIGITS:
        raise IntegerOutOfRange(f"integer of {len(text)} digits is outside int64")
    value = int(text)
    if not INT64_MIN <= value <= INT64_MAX:
        raise IntegerOutOfRange(f"integer {text} is outside int64")
    return value


class Encoder:
    """Stamps and serialises one sender's messages: one sequence counter per sender."""

    def __init__(self, clock_ns: Callable[[], int] = time.monotonic_ns, *,
                 version: int = PROTOCOL_VERSION, validate: bool = True) -> None:
        self._clock_ns = clock_ns
        self._seq = 0
        self.version = version
        self.validate = validate

    def message(self, type_name: str, payload: dict[str, Any]) -> Message:
        """Build (and by default validate) the next message; a bad payload here is a local bug."""
        if self.validate:
            check_payload(type_name, payload)
        msg = Message(type_name, self.version, self._seq, self._clock_ns(), payload)
        self._seq += 1
        return msg

    def encode(self, type_name: str, payload: dict[str, Any]) -> bytes:
        return encode_message(self.message(type_name, payload))


def encode_message(msg: Message) -> bytes:
    return json.dumps(msg.to_dict(), separators=(",", ":"), allow_nan=False).encode("utf-8")


REJECTION_LOG_INTERVAL_S = 10.0
"""After the first logged rejection of a peer and reason, at most one summary line per this many seconds."""
MAX_PEERS = 64
"""Peers told apart in the counts and the log of one link; later ones are counted as OTHER_PEERS."""
OTHER_PEERS = "(other peers)"


class RejectionLog:
    """Rate-limited warnings, one stream per key (a link's peer and reason): the first line at once, then
    at most one line per `interval_s` saying how many were not logged since. Why: every rejected
    frame is counted, but a line per frame lets any peer that can reach a socket flood the log."""

    def __init__(self, logger: logging.Logger, *, interval_s: float = REJECTION_LOG_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._logger = logger
        self.interval_s = interval_s
        self._clock = clock
        self._last: dict[str, float] = {}
        self._unlogged: Counter[str] = Counter()
        self.lines = 0

    def warn(self, key: str, fmt: str, *args: object) -> bool:
        """Log `fmt % args` unless `key` was logged less than `interval_s` ago; True if logged."""
        now = self._clock()
        last = self._last.get(key)
        if last is not None and now - last < self.interval_s:
            self._unlogged[key] += 1
            return False
        self._last[key] = now
        self._emit(key, fmt, *args)
        return True

    def flush(self) -> None:
        """One closing line per key with rejections not yet logged (e.g. when the link closes)."""
        for key, n in list(self._unlogged.items()):
            if n:
                self._unlogged[key] = 0
                self.lines += 1
                self._logger.warning("%s: %d more not logged since the last line", key, n)

    def _emit(self, key: str, fmt: str, *args: object) -> None:
        n = self._unlogged.pop(key, 0)
        more = (f" [{n} more {key} since the last line; logged at most every {self.interval_s:g} s]"
                if n else "")
        self.lines += 1
        self._logger.warning(fmt + "%s", *args, more)


class Inbox:
    """Receive side of one link: decode, count rejections per peer and reason, log them rate-limited."""

    def __init__(self, link: str, *, max_bytes: int = MAX_MESSAGE_BYTES,
                 versions: tuple[int, ...] = SUPPORTED_VERSIONS,
                 expected: frozenset[str] | None = None,
                 logger: logging.Logger = log,
                 log_interval_s: float = REJECTION_LOG_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic,
                 max_peers: int = MAX_PEERS) -> None:
        self.link = link
        self.max_bytes = max_bytes
        self.versions = versions
        self.expected = expected
        self.max_peers = max_peers
        self.rejected: Counter[str] = Counter()
        """Rejections per reason, all peers together."""
        self.rejected_by_peer: dict[str, Counter[str]] = {}
        """Rejections per peer (at most `max_peers`, then OTHER_PEERS) and reason."""
        self.accepted = 0
        self.last_error: ProtocolError | None = None
        """Why the latest rejected frame was rejected (a link may answer some, e.g. a hello of another version)."""
        self.rejection_log = RejectionLog(logger, interval_s=log_interval_s, clock=clock)

    def accept(self, data: bytes, peer: str = "?", detail: str = "") -> Message | None:
        """The message in `data`, or None (counted and logged) if it breaks the protocol. `peer` is who
        sent it as counted (an address, or a name once known); `detail` adds to the log line only."""
        self.last_error = None
        try:
            msg = decode(data, max_bytes=self.max_bytes, versions=self.versions)
            if self.expected is not None and msg.type not in self.expected:
                raise UnexpectedType(f"type {msg.type!r} is not expected on link {self.link}")
        except ProtocolError as exc:
            self.last_error = exc
            self.reject(exc.reason, f"{detail}: {exc}" if detail else str(exc), peer)
            return None
        self.accepted += 1
        return msg

    def reject(self, reason: str, detail: str, peer: str = "?") -> None:
        """Count and (rate-limited) log a frame refused, also one refused before decoding (wrong frame count)."""
        self.rejected[reason] += 1
        counts = self.rejected_by_peer.get(peer)
        if counts is None:
            if len(self.rejected_by_peer) >= self.max_peers and peer != OTHER_PEERS:
                peer = OTHER_PEERS
                counts = self.rejected_by_peer.get(peer)
            if counts is None:
                counts = self.rejected_by_peer[peer] = Counter()
        counts[reason] += 1
        self.rejection_log.warn(f"{self.link} {peer} {reason}", "%s: rejected message from %s (%s): %s",
                                self.link, peer, reason, detail[:200])

    def flush_log(self) -> None:
        """Log the rejections not yet logged (call when the link closes)."""
        self.rejection_log.flush()

    def rejections(self) -> dict[str, dict[str, int]]:
        """{peer: {reason: count}}, sorted: what a session's records keep of this link's rejections."""
        return {peer: dict(sorted(counts.items())) for peer, counts in sorted(self.rejected_by_peer.items())}

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())


def negotiate_version(min_version: int, max_version: int,
                      supported: tuple[int, ...] = SUPPORTED_VERSIONS) -> int | None:
    """The highest version both sides speak, or None."""
    common = [v for v in supported if min_version <= v <= max_version]
    return max(common) if common else None
