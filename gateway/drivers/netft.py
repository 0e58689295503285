"""ATI Net F/T client: RDT over UDP, counts converted with the sensor's calibration.

One driver per sensor (the robot's end-effector plate, and each handle). The UDP
socket is *connected* to the sensor's address, so datagrams from anyone else
never reach the decoder. ``connect()`` asks for real-time streaming (command
0x0002, sample_count 0 = until told to stop); ``read()`` drains every record
that arrived, keeps the newest in-order one and counts lost and out-of-order
records from ``rdt_sequence`` (``protocols.netft.SequenceTracker``).

A sensor takes orders from the last client that spoke (the Axia manual says a
new request takes over), and a rebooted box forgets it was streaming; so when
records stop for ``stale_after_s`` the driver reports ``stale`` and asks again,
at most once a second, restarting the sequence accounting.
"""

from __future__ import annotations

import select
import socket
import time

from gateway.drivers.base import Clock, Fault, ForceTorqueSensor, Readable, Status, WrenchReading
from gateway.drivers.config import NetFtConfig, NetFtSensorConfig
from protocols import netft as rdt

_REREQUEST_NS = 1_000_000_000
_MAX_DRAIN = 20_000


class NetFtSensor(ForceTorqueSensor):
    """The ``netft`` back end for one named sensor of the config."""

    def __init__(self, config: NetFtConfig, name: str, *, clock: Clock = time.monotonic_ns) -> None:
        super().__init__(clock=clock)
        self._cfg = config
        self._sensor: NetFtSensorConfig = config.sensor(name)
        self.calibration = rdt.Calibration(
            self._sensor.counts_per_force,
            self._sensor.counts_per_torque,
            self._sensor.force_units,
            self._sensor.torque_units,
        )
        self._address = (self._sensor.host, self._sensor.port)
        self._sock: socket.socket | None = None
        self._tracker = rdt.SequenceTracker()
        self._wrench: tuple[float, float, float, float, float, float] | None = None
        self._record: rdt.RdtRecord | None = None
        self._sample_t_ns = 0
        self._requested_ns = 0
        self._events: list[Fault] = []

    @property
    def name(self) -> str:
        return self._sensor.name

    @property
    def source(self) -> str:
        return f"{self._sensor.name} ({self._address[0]}:{self._address[1]})"

    # -------------------------------------------------------------------- lifecycle

    def _link_open(self) -> bool:
        return self._sock is not None

    def _connect(self) -> Status:
        try:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind((self._cfg.local_host, 0))
            sock.connect(self._address)
            sock.setblocking(False)
        except OSError as exc:
            return Status.failed(self.fault(self.source, "link_error", f"cannot open UDP to the sensor: {exc}"))
        self._sock = sock
        fault = self._start_streaming()
        if fault is not None:
            return Status.failed(fault)
        deadline = self.now() + int(self._cfg.connect_timeout_s * 1e9)
        while self._record is None and self.now() < deadline:
            self._drain(wait_s=0.01)
        if self._record is None:
            return Status.failed(self.fault(self.source, "stale",
                                            f"no RDT record within {self._cfg.connect_timeout_s} s of the start request"))
        return Status.success()

    def _close(self) -> None:
        if self._sock is None:
            return
        try:
            self._sock.send(rdt.encode_request(rdt.RdtCommand.STOP_STREAMING))
        except OSError:
            pass  # the sensor stops on its own when nobody asks again
        finally:
            self._sock.close()
            self._sock = None

    # ------------------------------------------------------------------------ reads

    def read(self) -> WrenchReading:
        self._require_connected("read")
        self._drain()
        now = self.now()
        faults = self._events
        self._events = []
        stale_ns = int(self._cfg.stale_after_s * 1e9)
        if not self._sample_t_ns or now - self._sample_t_ns > stale_ns:
            age = "none yet" if not self._sample_t_ns else f"newest {(now - self._sample_t_ns) / 1e9:.3f} s old"
            faults.append(self.fault(self.source, "stale", f"no RDT record within stale_after_s ({age})"))
            if now - self._requested_ns > _REREQUEST_NS:
                fault = self._start_streaming()
                if fault is not None:
                    faults.append(fault)
        status = self._record.status if self._record is not None else 0
        if status:
            faults.append(self.fault(self.source, "sensor_status", f"status word 0x{status:08X}"))
        t = self._tracker
        return WrenchReading(
            now, self._sensor.name, self._wrench, self._sample_t_ns, status,
            t.received, t.lost, t.out_of_order, tuple(faults),
            rdt_sequence=self._record.rdt_sequence if self._record is not None else 0,
        )

    def pollables(self) -> tuple[Readable, ...]:
        return (Readable(self._sock.fileno(), self._receive),) if self._sock is not None else ()

    def bias(self) -> Status:
        """Software bias in the sensor (RDT 0x0042): its current load reads as zero."""
        self._require_connected("bias")
        fault = self._send(rdt.encode_request(rdt.RdtCommand.SET_SOFTWARE_BIAS))
        return Status.success() if fault is None else Status.failed(fault)

    # ---------------------------------------------------------------------- helpers

    def _start_streaming(self) -> Fault | None:
        self._requested_ns = self.now()
        self._tracker.restart()
        return self._send(rdt.encode_request(rdt.RdtCommand.START_REALTIME_STREAMING, 0))

    def _send(self, payload: bytes) -> Fault | None:
        assert self._sock is not None
        try:
            self._sock.send(payload)
        except OSError as exc:
            return self.fault(self.source, "link_error", f"send failed: {exc}")
        return None

    def _drain(self, wait_s: float = 0.0) -> None:
        assert self._sock is not None
        if wait_s:
            if self.wait_hook is not None:
                self.wait_hook(wait_s)
            else:
                select.select([self._sock], [], [], wait_s)
        self._receive()

    def _receive(self) -> None:
        """Every record that has arrived, without waiting (the loop's poller calls it as they come)."""
        if self._sock is None:
            return
        for _ in range(_MAX_DRAIN):
            try:
                data = self._sock.recv(2048)
            except BlockingIOError:
                return
            except OSError as exc:  # e.g. ICMP port unreachable on a connected socket
                self._events.append(self.fault(self.source, "link_error", str(exc)))
                return
            self._take(data)

    def _take(self, data: bytes) -> None:
        try:
            record = rdt.decode_record(data)
        except ValueError as exc:
            self._events.append(self.fault(self.source, "malformed", str(exc)))
            return
        if not self._tracker.update(record.rdt_sequence).accept:
            return
        self._record = record
        self._wrench = self.calibration.to_si(record.counts)
        self._sample_t_ns = self.now()
