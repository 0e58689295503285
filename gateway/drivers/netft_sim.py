"""A simulated ATI Net F/T box on 127.0.0.1 that streams real RDT records.

``NetFtSimulator`` binds a UDP port on loopback and answers RDT requests the way
the box does (Net F/T manual §10): 0x0002/0x0003 start streaming to whoever
asked (``sample_count`` records, 0 = until stopped; a new request takes over and
restarts ``rdt_sequence`` at 1), 0x0000 stops, 0x0042 biases at the current
load. The wrench comes from a callable ``wrench_source(t_ns) -> (Fx, Fy, Fz,
Tx, Ty, Tz)`` in N and N·m, so the plant drives it; it is turned into counts
with the same calibration the client divides by.

Test hooks: ``drop`` (a predicate on the sequence number: skip sending that
record, as a lossy network would), ``status`` (the status word), ``pause()`` /
``resume()`` and ``send_raw()``.

``start(threaded=False)`` and ``step_to(now)`` run it in lockstep with a simulated clock.
"""

from __future__ import annotations

import select
import socket
import threading
import time
from collections.abc import Callable, Sequence
from operator import sub

from gateway.drivers.base import Clock, SimulatedDevice, SimulatedPeer, clock_reader
from gateway.drivers.config import NetFtConfig
from gateway.drivers.netft import NetFtSensor
from protocols import netft as rdt

WrenchSource = Callable[[int], Sequence[float]]
FT_RATE_HZ = 7000  # internal sample rate; ft_sequence counts these


def _zero_wrench(_t_ns: int) -> Sequence[float]:
    return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


class NetFtSimulator(SimulatedDevice):
    def __init__(
        self,
        calibration: rdt.Calibration,
        wrench_source: WrenchSource | None = None,
        *,
        rate_hz: float = 250.0,
        host: str = "127.0.0.1",
        port: int = 0,
        drop: Callable[[int], bool] | None = None,
        clock: Clock = time.monotonic_ns,
    ) -> None:
        if host not in ("127.0.0.1", "localhost"):
            raise ValueError(f"the simulated sensor binds loopback only, not {host!r}")
        self.calibration = calibration
        self.wrench_source = wrench_source or _zero_wrench
        self.drop = drop
        self.status = 0
        self.sent = 0
        self.dropped: list[int] = []
        self._period_ns = int(1e9 / rate_hz)
        self._host, self._port = host, port
        self._clock = clock_reader(clock)
        self._sock: socket.socket | None = None
        self._readable = select.poll()
        super().__init__()
        self._paused = threading.Event()
        self._lock = threading.Lock()
        self._client: tuple[str, int] | None = None
        self._remaining: int | None = None
        self._rdt_seq = 0
        self._ft_seq = 0
        self._bias = (0, 0, 0, 0, 0, 0)
        self._next_ns = 0

    @property
    def address(self) -> tuple[str, int]:
        assert self._sock is not None, "start() first"
        return self._sock.getsockname()

    def start(self, *, threaded: bool = True) -> NetFtSimulator:
        """Bind the port; ``threaded=False`` leaves the streaming to ``step_to``."""
        if self._sock is not None:
            return self
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((self._host, self._port))
        self._sock.setblocking(False)
        self._readable = select.poll()  # asking is cheaper than a recvfrom that fails
        self._readable.register(self._sock, select.POLLIN)
        self._next_ns = self._clock()
        self._launch(threaded, "netft-sim")
        return self

    def _release(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def pause(self) -> None:
        """Stop sending without telling the client (a cable pulled)."""
        self._paused.set()

    def resume(self) -> None:
        self._paused.clear()

    def send_raw(self, payload: bytes) -> None:
        """Send arbitrary bytes to the current client (malformed-datagram tests)."""
        assert self._sock is not None and self._client is not None
        self._sock.sendto(payload, self._client)

    @property
    def streaming(self) -> bool:
        with self._lock:
            return self._client is not None

    def _counts(self, t_ns: int) -> tuple[int, ...]:
        raw = self.calibration.to_counts(tuple(map(float, self.wrench_source(t_ns))))
        return tuple(map(sub, raw, self._bias))

    def due(self, now: int) -> bool:
        """Whether a record is due by ``now`` (a pass before then sends nothing)."""
        return now >= self._next_ns

    def step_to(self, now: int) -> None:
        """One pass at time ``now``: answer requests, send a record if one is due."""
        sock = self._sock
        if sock is None:
            return
        self._handle_requests(sock)
        if now < self._next_ns:
            return
        self._next_ns = self._next_ns + self._period_ns if now - self._next_ns < self._period_ns else now + self._period_ns
        with self._lock:
            client = self._client
            if client is None or self._paused.is_set():
                return
            self._rdt_seq = (self._rdt_seq + 1) % 2**32
            self._ft_seq = (self._ft_seq + FT_RATE_HZ * self._period_ns // 1_000_000_000) % 2**32
            record = rdt.RdtRecord(self._rdt_seq, self._ft_seq, self.status, self._counts(now))  # type: ignore[arg-type]
            if self._remaining is not None:
                self._remaining -= 1
                if self._remaining <= 0:
                    self._client = None
            seq = self._rdt_seq
        if self.drop is not None and self.drop(seq):
            self.dropped.append(seq)
            return
        try:
            sock.sendto(rdt.encode_record(record), client)
            self.sent += 1
        except OSError:
            pass  # a UDP client that went away; keep streaming as the box does

    def _run(self) -> None:
        sock = self._sock
        assert sock is not None
        while not self._stop.is_set():
            wait = max(0.0, (self._next_ns - self._clock()) / 1e9)
            select.select([sock], [], [], min(wait, 0.01))
            self.step_to(self._clock())

    def _handle_requests(self, sock: socket.socket) -> None:
        if not self._readable.poll(0):
            return
        while True:
            try:
                data, addr = sock.recvfrom(2048)
            except BlockingIOError:
                return
            except OSError:
                return
            try:
                command, count = rdt.decode_request(data)
            except ValueError:
                continue  # the box ignores what it does not understand
            with self._lock:
                if command in (rdt.RdtCommand.START_REALTIME_STREAMING, rdt.RdtCommand.START_BUFFERED_STREAMING):
                    self._client = addr
                    self._remaining = count or None
                    self._rdt_seq = 0
                elif command is rdt.RdtCommand.STOP_STREAMING:
                    self._client = None
                elif command is rdt.RdtCommand.SET_SOFTWARE_BIAS:
                    self._bias = (0, 0, 0, 0, 0, 0)
                    self._bias = self._counts(self._clock())  # type: ignore[assignment]


class SimulatedNetFtSensor(SimulatedPeer, NetFtSensor):
    """The ``netft_sim`` back end: the real client against a simulated box on loopback."""

    def __init__(self, config: NetFtConfig, name: str, *, clock: Clock = time.monotonic_ns,
                 wrench_source: WrenchSource | None = None, drop: Callable[[int], bool] | None = None) -> None:
        super().__init__(config, name, clock=clock)
        self.simulator = NetFtSimulator(self.calibration, wrench_source, rate_hz=config.sim_rate_hz, drop=drop)


