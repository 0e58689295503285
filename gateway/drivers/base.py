"""One small interface per kind of device, with the lifecycle written once.

Lifecycle (the ros2_control split between "connected" and "allowed to move")::

    CLOSED --connect()--> CONNECTED --enable()--> ENABLED
       ^                    |   ^                    |
       +------close()-------+   +-----disable()------+

* ``connect()``: the link is up and state can be read; nothing moves (ODrive
  axes are left IDLE, pressure boards are not given new setpoints).
* ``enable()``: closed loop; the device may move when written to.
* ``disable()``: back to CONNECTED (motors off, pressures held or vented as
  configured).
* ``close()``: disables first, releases the link; safe to call twice, and the
  context manager calls it.

Failures are values. Once connected, ``read()`` and ``write()`` never raise for
something the hardware did: a lost heartbeat, an axis error or a dropped packet
comes back as a ``Fault`` inside the returned record, so a control tick always
completes and the safety supervisor decides what to do. Exceptions are kept for
misuse (``NotConnectedError`` names the missing call) and for bad configuration,
which is caught when a driver is built, never in the middle of a tick.

Every driver takes ``clock`` (monotonic ns) so records carry the gateway's time.
"""

from __future__ import annotations

import enum
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import ClassVar

from gateway.kinematics.frames import Pose
from protocols.records import fast_init

Clock = Callable[[], int]


def clock_reader(clock: Clock) -> Clock:
    """How to read a clock on every stamp: a clock object's own ``now_ns`` (the loop's RealClock or
    SimClock, a Timebase: the same value without the object's ``__call__`` frame), else the callable."""
    now_ns = getattr(clock, "now_ns", None)
    return now_ns if callable(now_ns) else clock


class SimulatedDevice(ABC):
    """What every simulated device shares: run on its own thread (`start()`), or in lockstep with a
    simulated clock (`start(threaded=False)` + the device's `step_to`); `stop()` is safe twice and
    the context manager calls it. Subclasses open their link in `start`, then call `_launch`, and
    close it in `_release`."""

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _launch(self, threaded: bool, name: str) -> None:
        if threaded:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name=name, daemon=True)
            self._thread.start()

    @abstractmethod
    def _run(self) -> None:
        """The device's own loop, until `self._stop` is set."""

    @abstractmethod
    def _release(self) -> None:
        """Close the device's socket or bus."""

    @abstractmethod
    def start(self, *, threaded: bool = True) -> SimulatedDevice: ...

    def stop(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=5.0)
            self._thread = None
        self._release()

    def __enter__(self) -> SimulatedDevice:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class SimulatedPeer:
    """Mixin for a real UDP driver whose device is a simulator in the same process: connecting
    starts the simulator (on its own thread, or in lockstep when `sim_threaded` is False) and points
    the driver at its address; closing stops it. Put it before the driver class in the bases."""

    simulator: SimulatedDevice
    sim_threaded: bool = True

    def _connect(self) -> Status:
        self.simulator.start(threaded=self.sim_threaded)
        self._address = self.simulator.address  # type: ignore[attr-defined]
        status = super()._connect()  # type: ignore[misc]
        if not self._link_open():  # type: ignore[attr-defined]
            self.simulator.stop()
        return status

    def _close(self) -> None:
        try:
            super()._close()  # type: ignore[misc]
        finally:
            self.simulator.stop()


class Lifecycle(str, enum.Enum):
    CLOSED = "closed"
    CONNECTED = "connected"
    ENABLED = "enabled"


_CLOSED = Lifecycle.CLOSED  # checked on every read and write; a member lookup on the class is slow in 3.11


@fast_init
@dataclass(frozen=True, slots=True)
class Fault:
    """Something a device did wrong, with enough to log and to decide on.

    ``code`` is a short stable identifier the supervisor can switch on (e.g.
    ``"axis_error"``, ``"heartbeat_lost"``, ``"link_lost"``, ``"stale"``);
    ``source`` names the part (``"front_left_wheel (node 0)"``, ``"joint_1"``).
    """

    device: str
    source: str
    code: str
    detail: str
    t_ns: int


@fast_init
@dataclass(frozen=True, slots=True)
class Status:
    """Outcome of a lifecycle call: ``ok`` and the faults that explain a refusal."""

    ok: bool
    faults: tuple[Fault, ...] = ()

    @staticmethod
    def success() -> Status:
        return Status(True)

    @staticmethod
    def failed(*faults: Fault) -> Status:
        return Status(False, tuple(faults))


class DriverError(Exception):
    """Misuse of a driver or an unusable configuration (not a hardware fault)."""


class NotConnectedError(DriverError):
    """A call that needs a live link was made before ``connect()`` or after ``close()``."""


class BackendUnavailableError(DriverError):
    """The configured back end needs an optional package that is not installed."""


@dataclass(frozen=True)
class Readable:
    """A driver's descriptor for the control loop's one poller (gateway/loop.py, ``Pacer``).

    While the loop waits for its next deadline, a readable ``fd`` gets ``pump()``: the driver
    takes what arrived (decoded and stamped on arrival), so the tick's own read finds the frames
    done and only drains what came since. ``pump()`` never blocks and never raises for the device."""

    fd: int
    pump: Callable[[], None]

    def fileno(self) -> int:
        return self.fd


class Driver(ABC):
    """Lifecycle shared by every device kind; subclasses fill in the ``_`` hooks.

    The hooks run only on the transitions that need them, so ``connect()`` on a
    connected driver and ``close()`` on a closed one are harmless no-ops.
    """

    kind: ClassVar[str] = "device"

    wait_hook: Callable[[float], None] | None = None
    """Set by whoever runs the control loop: a lifecycle call (connect, enable) that must wait
    ``s`` seconds for its device calls this instead of blocking, so the gateway keeps serving
    its sockets (heartbeats, clock pings) on its one thread meanwhile; the driver then reads
    what arrived without blocking. None = block on the device itself."""

    def __init__(self, *, clock: Clock = time.monotonic_ns) -> None:
        self._clock = clock_reader(clock)
        self._lifecycle = Lifecycle.CLOSED

    @property
    def lifecycle(self) -> Lifecycle:
        return self._lifecycle

    def now(self) -> int:
        return self._clock()

    def pollables(self) -> tuple[Readable, ...]:
        """The descriptors the loop's poller should serve while it waits (none when the link is down,
        or its transport has no descriptor)."""
        return ()

    def fault(self, source: str, code: str, detail: str) -> Fault:
        return Fault(self.kind, source, code, detail, self._clock())

    def connect(self) -> Status:
        """Bring the link up, read-only. A failed link leaves the driver CLOSED."""
        if self._lifecycle is not Lifecycle.CLOSED:
            return Status.success()
        status = self._connect()
        if status.ok or self._link_open():
            self._lifecycle = Lifecycle.CONNECTED
        return status

    def enable(self) -> Status:
        """Closed loop: from now on ``write()`` may move the device."""
        self._require_connected("enable")
        if self._lifecycle is Lifecycle.ENABLED:
            return Status.success()
        status = self._enable()
        if status.ok:
            self._lifecycle = Lifecycle.ENABLED
        return status

    def disable(self) -> Status:
        """Leave closed loop (motors off); the link stays up."""
        if self._lifecycle is not Lifecycle.ENABLED:
            return Status.success()
        try:
            return self._disable()
        finally:
            self._lifecycle = Lifecycle.CONNECTED

    def close(self) -> None:
        """Disable if needed and release the link; safe to call twice."""
        if self._lifecycle is Lifecycle.CLOSED:
            return
        try:
            self.disable()
        finally:
            # Flip last (as python-can's BusABC does) so a failing _close can be retried.
            self._close()
            self._lifecycle = Lifecycle.CLOSED

    def __enter__(self) -> Driver:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _require_connected(self, action: str) -> None:
        if self._lifecycle is _CLOSED:
            raise NotConnectedError(
                f"{type(self).__name__}.{action}() needs a link: call connect() first"
            )

    def _link_open(self) -> bool:
        """Whether ``_connect`` left a usable link even though it reported faults."""
        return False

    @abstractmethod
    def _connect(self) -> Status: ...

    def _enable(self) -> Status:
        return Status.success()

    def _disable(self) -> Status:
        return Status.success()

    @abstractmethod
    def _close(self) -> None: ...


# ------------------------------------------------------------------------------- motors


@fast_init
@dataclass(frozen=True, slots=True)
class AxisSetpoint:
    """What one motor axis is told: ``vel`` [turn/s] for a velocity-mode axis, or
    ``pos`` [turn] with ``vel`` as velocity feed-forward for a position-mode axis.

    A position-mode axis given ``pos=None`` holds its last commanded position.
    """

    vel: float = 0.0
    pos: float | None = None


@fast_init
@dataclass(frozen=True, slots=True)
class AxisFeedback:
    """Latest state of one axis; times are the gateway clock at receipt (0 = never)."""

    name: str
    node_id: int
    state: int | None  # ODrive AxisState value, None before the first heartbeat
    axis_error: int
    pos_estimate: float  # turn
    vel_estimate: float  # turn/s
    heartbeat_t_ns: int
    encoder_t_ns: int
    detail_errors: Mapping[str, int] = field(default_factory=dict)  # e.g. {"motor": 0x8}


@fast_init
@dataclass(frozen=True, slots=True)
class BusStats:
    rx_frames: int = 0
    tx_frames: int = 0
    tx_errors: int = 0
    ignored_frames: int = 0  # extended, unknown node, undecodable


@fast_init
@dataclass(frozen=True, slots=True)
class AxesReading:
    t_ns: int
    lifecycle: Lifecycle
    axes: Mapping[str, AxisFeedback]
    faults: tuple[Fault, ...]
    bus: BusStats

    @property
    def ok(self) -> bool:
        return not self.faults


@fast_init
@dataclass(frozen=True, slots=True)
class AxesWrite:
    """What ``write`` actually did: ``sent`` is False when rate limiting held the
    frames back; ``commanded`` is what the axes are now following (after clamps)."""

    t_ns: int
    sent: bool
    commanded: Mapping[str, AxisSetpoint]
    clamped: tuple[str, ...]
    faults: tuple[Fault, ...]


class MotorAxes(Driver):
    """A set of named motor axes (the base's 4 hub + 4 castor motors)."""

    kind = "motors"

    @property
    @abstractmethod
    def axis_names(self) -> tuple[str, ...]: ...

    @abstractmethod
    def read(self) -> AxesReading:
        """Take in everything that arrived since the last call and report."""

    @abstractmethod
    def write(self, setpoints: Mapping[str, AxisSetpoint]) -> AxesWrite:
        """Send setpoints. Axes left out are stopped (velocity 0, position held);
        ``write({})`` is the stop command. Before ``enable()`` only zeros go out."""

    @abstractmethod
    def estop(self) -> Status:
        """Hardware estop on every axis (latched in the device until errors are cleared)."""

    @abstractmethod
    def clear_errors(self) -> Status:
        """Clear latched device errors (operator action after an estop or fault)."""


# ------------------------------------------------------------------------------ pressure


@fast_init
@dataclass(frozen=True, slots=True)
class JointPressure:
    """One joint's pressure board as last reported (Pa gauge, valve in −400…400)."""

    joint: str
    measured: tuple[float, ...]
    setpoint: tuple[float, ...]
    valve: tuple[int, ...]
    mode: int
    fault_flags: int
    t_ns: int  # gateway clock at receipt, 0 = never


@fast_init
@dataclass(frozen=True, slots=True)
class LinkStats:
    """Counts of a message link: what was taken and every reason something was not."""

    received: int = 0
    sent: int = 0
    unsigned_rejected: int = 0
    bad_signature: int = 0
    replay_rejected: int = 0
    crc_errors: int = 0
    malformed: int = 0
    unknown_messages: int = 0
    seq_gaps: int = 0

    @property
    def rejected(self) -> int:
        return (
            self.unsigned_rejected
            + self.bad_signature
            + self.replay_rejected
            + self.crc_errors
            + self.malformed
        )


@fast_init
@dataclass(frozen=True, slots=True)
class PressureReading:
    t_ns: int
    lifecycle: Lifecycle
    joints: Mapping[str, JointPressure]
    link: LinkStats
    faults: tuple[Fault, ...]

    @property
    def ok(self) -> bool:
        return not self.faults


@fast_init
@dataclass(frozen=True, slots=True)
class PressureWrite:
    t_ns: int
    sent: bool
    commanded: Mapping[str, tuple[float, ...]]  # Pa, after clamping
    clamped: tuple[str, ...]
    faults: tuple[Fault, ...]


class PressureLink(Driver):
    """Chamber pressures of the arm's joints (4 chambers per joint)."""

    kind = "pressure"

    @property
    @abstractmethod
    def joint_names(self) -> tuple[str, ...]: ...

    @abstractmethod
    def read(self) -> PressureReading: ...

    @abstractmethod
    def write(self, pressures: Mapping[str, Sequence[float]]) -> PressureWrite:
        """Chamber pressure setpoints [Pa]; joints left out keep their last setpoint."""


# ---------------------------------------------------------------------------- force/torque


@fast_init
@dataclass(frozen=True, slots=True)
class WrenchReading:
    """Newest wrench of one sensor: (Fx, Fy, Fz) N, (Tx, Ty, Tz) N·m, sensor frame."""

    t_ns: int
    sensor: str
    wrench: tuple[float, float, float, float, float, float] | None
    sample_t_ns: int  # gateway clock when the newest record arrived (0 = none yet)
    status: int  # the sensor's status word (0 = healthy)
    received: int
    lost: int
    out_of_order: int
    faults: tuple[Fault, ...]
    rdt_sequence: int = 0  # of the newest record (0 = none)

    @property
    def ok(self) -> bool:
        return not self.faults


class ForceTorqueSensor(Driver):
    kind = "force_torque"

    @abstractmethod
    def read(self) -> WrenchReading: ...

    @abstractmethod
    def bias(self) -> Status:
        """Zero the sensor at its current load (the sensor's own software bias)."""


# ---------------------------------------------------------------------------------- poses


@fast_init
@dataclass(frozen=True, slots=True)
class TrackedPose:
    """T_world_tracker (z up, x forward, y left; quaternion x, y, z, w) and when it was taken."""

    pose: Pose
    t_ns: int  # gateway clock


@fast_init
@dataclass(frozen=True, slots=True)
class PoseReading:
    t_ns: int
    poses: Mapping[str, TrackedPose]  # last known pose of each tracker seen so far (see its t_ns)
    faults: tuple[Fault, ...]

    @property
    def ok(self) -> bool:
        return not self.faults


class PoseSource(Driver):
    kind = "poses"

    @property
    @abstractmethod
    def tracker_names(self) -> tuple[str, ...]: ...

    @abstractmethod
    def read(self) -> PoseReading: ...
