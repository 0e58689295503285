"""A CAN bus between two processes of one machine: python-can's interface over a Unix socket.

The simulated robot can run in its own process (``gateway.sim.world_process``); its ODrive
nodes and the gateway's real ODrive driver then need a bus between the processes, and this
machine has no ``vcan``. ``SocketBridgeBus`` is that bus: a python-can ``BusABC`` over one end
of a ``SOCK_SEQPACKET`` Unix socket pair, one packet per CAN frame, so the driver sees the same
``can.Message`` objects (filters, ``recv``, ``send``, ``fileno``) as on any other interface and
does not know which one it is on.

Each packet is a Linux SocketCAN classic ``struct can_frame`` (``can_id`` with the EFF/RTR/ERR
flags in its top bits, ``len``, three pad bytes, eight data bytes), preceded by the sender's
clock at send time (int64 ns): like a hardware receive timestamp, it says when the frame was on
the wire, which is what the simulated nodes' watchdogs must judge even when their process ran
late. A received message's ``timestamp`` is that time in seconds of the sender's clock.

Semantics of the bus: two ends, no arbitration, no bit timing, no loss while the socket buffer
has room (about a thousand frames); a full buffer makes ``send`` wait up to its timeout and then
raise ``CanOperationError``, as a full transmit queue would. The other end closing (its process
gone) is a ``CanOperationError`` on the next ``recv``: the driver reports it as a bus error.
"""

from __future__ import annotations

import select
import socket
import struct
import time
from collections.abc import Callable

import can

from protocols import odrive_can as oc

__all__ = ["FRAME_SIZE", "SocketBridgeBus", "decode_packet", "encode_packet"]

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
_PACKET = struct.Struct("<qIB3x8s")  # sender's clock (ns), then struct can_frame
FRAME_SIZE = _PACKET.size  # 24 bytes


def encode_packet(t_ns: int, arbitration_id: int, data: bytes | bytearray, *, dlc: int | None = None,
                  extended: bool = False, remote: bool = False, error: bool = False) -> bytes:
    """One frame as the bridge carries it (classic CAN: at most 8 data bytes)."""
    if len(data) > 8:
        raise ValueError(f"classic CAN carries at most 8 data bytes, got {len(data)}")
    can_id = arbitration_id & CAN_EFF_MASK
    if extended:
        can_id |= CAN_EFF_FLAG
    if remote:
        can_id |= CAN_RTR_FLAG
    if error:
        can_id |= CAN_ERR_FLAG
    return _PACKET.pack(t_ns, can_id, len(data) if dlc is None else dlc, bytes(data))


def decode_packet(packet: bytes) -> tuple[int, int, bool, bool, bool, int, bytes]:
    """(t_ns, arbitration id, extended, remote, error, dlc, data) of one packet."""
    t_ns, can_id, dlc, data = _PACKET.unpack(packet)
    remote = bool(can_id & CAN_RTR_FLAG)
    return (t_ns, can_id & CAN_EFF_MASK, bool(can_id & CAN_EFF_FLAG), remote, bool(can_id & CAN_ERR_FLAG), dlc,
            b"" if remote else data[:min(dlc, 8)])


class SocketBridgeBus(can.BusABC):
    """One end of a two-process CAN bus (a connected ``SOCK_SEQPACKET`` socket).

    ``clock`` stamps sent frames (the run's clock, simulated when sped up). ``tap``, when given,
    sees every frame this end sends (``tap(msg, True)``) and receives (``tap(msg, False)``), in order
    (a capture for traces and bus load).
    """

    def __init__(self, sock: socket.socket, *, channel: str = "bridge", clock: Callable[[], int] = time.monotonic_ns,
                 can_filters: can.typechecking.CanFilters | None = None,
                 tap: Callable[[can.Message, bool], None] | None = None, **kwargs: object) -> None:
        if sock.type != socket.SOCK_SEQPACKET:
            raise ValueError("the CAN bridge needs a SOCK_SEQPACKET socket (one packet per frame)")
        self._sock = sock
        self._sock.setblocking(False)
        self._clock = clock
        self._tap = tap
        self._readable = select.poll()
        self._readable.register(sock.fileno(), select.POLLIN)
        self.channel_info = f"CAN bridge {channel} (unix seqpacket)"
        self._closed = False
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    # -- python-can's interface ----------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._send_packet(encode_packet(self._clock(), msg.arbitration_id, msg.data, dlc=msg.dlc,
                                        extended=msg.is_extended_id, remote=msg.is_remote_frame,
                                        error=msg.is_error_frame), timeout)
        if self._tap is not None:
            self._tap(msg, True)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._receive_one()
        if msg is None and timeout != 0.0:
            if self._readable.poll(-1 if timeout is None else max(0, int(timeout * 1000))):
                msg = self._receive_one()
        return msg, False

    def fileno(self) -> int:
        return self._sock.fileno()

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        super().shutdown()
        self._sock.close()

    # -- the simulated nodes' end (gateway.drivers.odrive_sim.OdriveSimulator's bus) -----------
    def send_frame(self, frame: oc.Frame) -> None:
        """Send an ``odrive_can.Frame`` (the simulated nodes' replies)."""
        self._send_packet(encode_packet(self._clock(), frame.arbitration_id, frame.data, dlc=frame.dlc,
                                        remote=frame.is_remote), None)

    def pending(self) -> list[can.Message]:
        """Every frame received so far, at once (this end has no filters)."""
        out = []
        msg = self._receive_one()
        while msg is not None:
            out.append(msg)
            msg = self._receive_one()
        return out

    # -- internals ----------------------------------------------------------------------------
    def _send_packet(self, packet: bytes, timeout: float | None) -> None:
        if self._closed:
            raise can.CanOperationError("the CAN bridge is shut down")
        try:
            self._sock.send(packet)
            return
        except BlockingIOError:
            pass
        except OSError as exc:
            raise can.CanOperationError(f"CAN bridge send failed: {exc}") from exc
        _, writable, _ = select.select([], [self._sock], [], timeout)
        try:
            if not writable:
                raise can.CanOperationError("CAN bridge: transmit buffer full")
            self._sock.send(packet)
        except OSError as exc:
            raise can.CanOperationError(f"CAN bridge send failed: {exc}") from exc

    def _receive_one(self) -> can.Message | None:
        try:
            packet = self._sock.recv(FRAME_SIZE)
        except BlockingIOError:
            return None
        except OSError as exc:
            raise can.CanOperationError(f"CAN bridge receive failed: {exc}") from exc
        if not packet:
            raise can.CanOperationError("CAN bridge: the other end closed (its process is gone)")
        t_ns, arbitration_id, extended, remote, error, dlc, data = decode_packet(packet)
        msg = can.Message(timestamp=t_ns / 1e9, arbitration_id=arbitration_id, is_extended_id=extended,
                          is_remote_frame=remote, is_error_frame=error, dlc=dlc, data=data, is_rx=True,
                          channel=self.channel_info)
        if self._tap is not None:
            self._tap(msg, False)
        return msg
