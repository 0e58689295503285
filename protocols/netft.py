"""ATI Net F/T Raw Data Transfer (RDT) over UDP: request and record codec, no I/O.

Layouts from ../shared/reference/hardware-protocols.md §2 (Net F/T manual
9620-05 §10, ATI Axia manual §12, checked against netft_utils' RDTRecord and
rpi_ati_net_ft). Everything on the wire is big-endian (network order):

* request, 8 bytes: ``uint16 0x1234 | uint16 command | uint32 sample_count``
  (sample_count 0 = stream until told otherwise);
* record, 36 bytes: ``uint32 rdt_sequence | uint32 ft_sequence | uint32 status |
  int32 Fx Fy Fz Tx Ty Tz`` in counts.

Counts become physical values by dividing by the calibration's counts per force
(``cfgcpf``) and counts per torque (``cfgcpt``), read from the sensor's
``netftapi2.xml`` for *that* calibration — never hard-coded. The units are the
calibration's own (``scfgfu``/``scfgtu``); ``Calibration`` converts them to N
and N·m.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

from protocols.records import fast_init

RDT_PORT = 49152
RDT_HEADER = 0x1234
REQUEST_LEN = 8
RECORD_LEN = 36
_REQUEST = struct.Struct(">HHI")
_RECORD = struct.Struct(">IIIiiiiii")
_SEQ_MOD = 2**32


class RdtCommand(IntEnum):
    """Net F/T manual table 10.1."""

    STOP_STREAMING = 0x0000
    START_REALTIME_STREAMING = 0x0002
    START_BUFFERED_STREAMING = 0x0003
    START_MULTI_UNIT_STREAMING = 0x0004
    RESET_THRESHOLD_LATCH = 0x0041
    SET_SOFTWARE_BIAS = 0x0042


#: Calibration unit strings (netftapi2.xml scfgfu / scfgtu) → SI factor.
FORCE_UNITS: dict[str, float] = {
    "N": 1.0,
    "lbf": 4.4482216152605,
    "klbf": 4448.2216152605,
    "kN": 1000.0,
    "kg": 9.80665,
    "g": 0.00980665,
}
TORQUE_UNITS: dict[str, float] = {
    "N-m": 1.0,
    "N-mm": 0.001,
    "kN-m": 1000.0,
    "lbf-in": 0.1129848290276167,
    "lbf-ft": 1.3558179483314004,
    "kg-cm": 0.0980665,
}


def encode_request(command: RdtCommand | int, sample_count: int = 0) -> bytes:
    """The 8-byte RDT request; every field is written whole (netft_utils' pack is not)."""
    command = RdtCommand(command)
    if not 0 <= int(sample_count) < 2**32:
        raise ValueError(f"sample_count {sample_count} does not fit uint32")
    return _REQUEST.pack(RDT_HEADER, command, int(sample_count))


def decode_request(data: bytes) -> tuple[RdtCommand, int]:
    """(command, sample_count) of a request; ``ValueError`` for anything else."""
    if len(data) != REQUEST_LEN:
        raise ValueError(f"RDT request is {len(data)} bytes, expected {REQUEST_LEN}")
    header, command, count = _REQUEST.unpack(data)
    if header != RDT_HEADER:
        raise ValueError(f"RDT request header 0x{header:04X}, expected 0x{RDT_HEADER:04X}")
    try:
        return RdtCommand(command), count
    except ValueError:
        raise ValueError(f"unknown RDT command 0x{command:04X}") from None


@fast_init
@dataclass(frozen=True, slots=True)
class RdtRecord:
    """One RDT record as sent: sequence numbers, status word and raw counts."""

    rdt_sequence: int
    ft_sequence: int
    status: int
    counts: tuple[int, int, int, int, int, int]  # Fx, Fy, Fz, Tx, Ty, Tz


def encode_record(record: RdtRecord) -> bytes:
    if len(record.counts) != 6:
        raise ValueError(f"an RDT record carries 6 counts, got {len(record.counts)}")
    return _RECORD.pack(
        record.rdt_sequence % _SEQ_MOD, record.ft_sequence % _SEQ_MOD, record.status, *record.counts
    )


def decode_record(data: bytes) -> RdtRecord:
    if len(data) != RECORD_LEN:
        raise ValueError(f"RDT record is {len(data)} bytes, expected {RECORD_LEN}")
    rdt_seq, ft_seq, status, *counts = _RECORD.unpack(data)
    return RdtRecord(rdt_seq, ft_seq, status, tuple(counts))  # type: ignore[arg-type]


@fast_init
@dataclass(frozen=True, slots=True)
class Calibration:
    """Counts per unit of one calibration, plus its units (``cfgcpf``, ``cfgcpt``, ``scfgfu``, ``scfgtu``)."""

    counts_per_force: float
    counts_per_torque: float
    force_units: str = "N"
    torque_units: str = "N-m"

    def __post_init__(self) -> None:
        for name in ("counts_per_force", "counts_per_torque"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"{name} = {value!r} must be positive")
        if self.force_units not in FORCE_UNITS:
            raise ValueError(f"force_units {self.force_units!r} not one of {sorted(FORCE_UNITS)}")
        if self.torque_units not in TORQUE_UNITS:
            raise ValueError(f"torque_units {self.torque_units!r} not one of {sorted(TORQUE_UNITS)}")

    def to_si(self, counts: tuple[int, ...]) -> tuple[float, float, float, float, float, float]:
        """(Fx, Fy, Fz) in N and (Tx, Ty, Tz) in N·m from raw counts."""
        f = FORCE_UNITS[self.force_units] / self.counts_per_force
        t = TORQUE_UNITS[self.torque_units] / self.counts_per_torque
        fx, fy, fz, tx, ty, tz = counts
        return (fx * f, fy * f, fz * f, tx * t, ty * t, tz * t)

    def to_counts(self, wrench: tuple[float, ...]) -> tuple[int, int, int, int, int, int]:
        """Inverse of ``to_si``, rounded, as a simulated sensor would report."""
        f = self.counts_per_force / FORCE_UNITS[self.force_units]
        t = self.counts_per_torque / TORQUE_UNITS[self.torque_units]
        fx, fy, fz, tx, ty, tz = wrench
        raw = (round(fx * f), round(fy * f), round(fz * f), round(tx * t), round(ty * t), round(tz * t))
        for value in raw:
            if not -2147483648 <= value < 2147483648:  # int32
                raise ValueError(f"wrench {wrench} exceeds the int32 count range of this calibration")
        return raw  # type: ignore[return-value]


@fast_init
@dataclass(frozen=True, slots=True)
class SequenceVerdict:
    accept: bool
    lost: int  # records skipped before this one (0 when in order)


class SequenceTracker:
    """Lost / out-of-order accounting over ``rdt_sequence`` (pure; one per stream).

    ``rdt_sequence`` restarts at 1 with every start request and wraps after
    2³²−1, so the difference is taken modulo 2³² and read as signed: a step of
    +1 is in order, +k loses k−1 records, and zero or negative steps are
    duplicates or late arrivals that must not overwrite newer data. Call
    ``restart()`` whenever a new start request is sent.
    """

    def __init__(self) -> None:
        self.last: int | None = None
        self.received = 0
        self.lost = 0
        self.out_of_order = 0

    def restart(self) -> None:
        self.last = None

    def update(self, rdt_sequence: int) -> SequenceVerdict:
        if self.last is None:
            self.last = rdt_sequence
            self.received += 1
            return SequenceVerdict(True, 0)
        step = (rdt_sequence - self.last) % _SEQ_MOD
        if step >= 2**31:
            step -= _SEQ_MOD
        if step < 1:
            self.out_of_order += 1
            return SequenceVerdict(False, 0)
        self.last = rdt_sequence
        self.received += 1
        self.lost += step - 1
        return SequenceVerdict(True, step - 1)
