"""Pose sources: VIVE trackers (libsurvive or OpenVR, optional) and a simulated source.

Every back end reports T_world_tracker for the trackers named in the config, in
the project's frame (right-handed, z up, x forward, y left, metres, quaternion
x, y, z, w), stamped with the gateway clock when the pose arrived. A reading
holds the last known pose of every tracker seen so far; its ``t_ns`` says how
old it is, and a tracker not seen within ``stale_after_s`` is a ``stale``
fault (``not_seen`` if it never was). The fault's ``source`` is the tracker name.

The VIVE back ends import their package only when chosen, and say how to
install it if it is missing (``BackendUnavailableError`` at construction, never
in a tick):

* ``libsurvive`` — ``pysurvive`` (``pip install 'comanip[vive-libsurvive]'``):
  open-source lighthouse tracking, no SteamVR. A reader thread takes
  ``SimpleContext.NextUpdated()`` poses. Trackers are matched on the object's
  name or serial against the config's ``serial``.
* ``openvr`` — ``openvr`` (``pip install 'comanip[vive-openvr]'``) over SteamVR
  (headless with the null driver, docs/hardware.md). Polled in ``read()``;
  generic trackers are matched on ``Prop_SerialNumber_String``.

Both tracking spaces are mapped into the world with ``world_from_tracking``
(measured at setup). OpenVR's space is y-up with −z forward, so it is first
turned into z-up/x-forward by the fixed rotation ``OPENVR_TO_ZUP``.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from gateway.drivers.base import (
    BackendUnavailableError,
    Clock,
    Fault,
    PoseReading,
    PoseSource,
    Status,
    TrackedPose,
)
from gateway.drivers.config import PoseConfig
from gateway.kinematics.frames import Pose

#: p_zup = OPENVR_TO_ZUP @ p_openvr: x_ours = −z_vr (forward), y_ours = −x_vr (left), z_ours = y_vr (up).
OPENVR_TO_ZUP = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def openvr_matrix_to_pose(m34: Sequence[Sequence[float]]) -> Pose:
    """An OpenVR ``mDeviceToAbsoluteTracking`` (3×4 row-major [R | t]) as a z-up Pose."""
    m = np.asarray(m34, dtype=float).reshape(3, 4)
    c = OPENVR_TO_ZUP
    return Pose.from_matrix(c @ m[:, 3], c @ m[:, :3] @ c.T)


def libsurvive_to_pose(pos: Sequence[float], rot_wxyz: Sequence[float]) -> Pose:
    """A libsurvive ``SurvivePose`` (Pos[3], Rot[4] as w, x, y, z; z-up space) as a Pose."""
    w, x, y, z = (float(v) for v in rot_wxyz)
    return Pose(np.asarray(pos, dtype=float), np.array([x, y, z, w]))


def world_pose(world_from_tracking: Sequence[float]) -> Pose:
    x, y, z, qx, qy, qz, qw = world_from_tracking
    return Pose(np.array([x, y, z]), np.array([qx, qy, qz, qw]))


class _Tracked(PoseSource):
    """Shared bookkeeping: last pose per tracker, staleness faults."""

    def __init__(self, config: PoseConfig, *, clock: Clock = time.monotonic_ns) -> None:
        super().__init__(clock=clock)
        self._cfg = config
        self._names = tuple(t.name for t in config.trackers)
        self._last: dict[str, TrackedPose] = {}
        self._world = world_pose(config.world_from_tracking)

    @property
    def tracker_names(self) -> tuple[str, ...]:
        return self._names

    def _reading(self, extra: list[Fault]) -> PoseReading:
        now = self.now()
        stale_ns = int(self._cfg.stale_after_s * 1e9)
        faults = list(extra)
        for name in self._names:
            last = self._last.get(name)
            if last is None:
                faults.append(self.fault(name, "not_seen", "tracker not seen yet"))
            elif now - last.t_ns > stale_ns:
                faults.append(self.fault(name, "stale", f"last pose {(now - last.t_ns) / 1e9:.3f} s old"))
        return PoseReading(now, dict(self._last), tuple(faults))


class SimulatedPoseSource(_Tracked):
    """The ``sim`` back end: poses from ``pose_source(t_ns) -> {tracker: Pose}`` (the plant).

    Trackers the source leaves out are not seen this tick, as an occluded tracker is not.
    """

    def __init__(self, config: PoseConfig, *, clock: Clock = time.monotonic_ns,
                 pose_source: Callable[[int], Mapping[str, Pose]] | None = None) -> None:
        super().__init__(config, clock=clock)
        self.pose_source = pose_source

    def _connect(self) -> Status:
        return Status.success()

    def _close(self) -> None:
        pass

    def read(self) -> PoseReading:
        self._require_connected("read")
        faults: list[Fault] = []
        if self.pose_source is not None:
            now = self.now()
            try:
                poses = dict(self.pose_source(now))
            except Exception as exc:  # the plant failing is a fault of this tick, not a crash
                faults.append(self.fault("", "source_error", f"{type(exc).__name__}: {exc}"))
                poses = {}
            for name, pose in poses.items():
                if name in self._names:
                    self._last[name] = TrackedPose(pose, now)
        return self._reading(faults)


def _require(module: str, extra: str, backend: str) -> Any:
    try:
        return __import__(module)
    except ImportError as exc:
        raise BackendUnavailableError(
            f"pose back end {backend!r} needs the optional package {module!r}, which is not installed: "
            f"pip install 'comanip[{extra}]' (or choose poses.backend: sim)"
        ) from exc


class LibsurvivePoseSource(_Tracked):
    """The ``libsurvive`` back end (``pysurvive``), read on its own thread."""

    def __init__(self, config: PoseConfig, *, clock: Clock = time.monotonic_ns) -> None:
        super().__init__(config, clock=clock)
        self._survive = _require("pysurvive", "vive-libsurvive", "libsurvive")
        self._by_serial = {t.serial: t.name for t in config.trackers if t.serial}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._context: Any = None
        self._errors: list[Fault] = []

    def _link_open(self) -> bool:
        return self._context is not None

    def _connect(self) -> Status:
        try:
            self._context = self._survive.SimpleContext([sys.argv[0]])
        except Exception as exc:
            return Status.failed(self.fault("", "link_error", f"libsurvive did not start: {exc}"))
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="libsurvive", daemon=True)
        self._thread.start()
        return Status.success()

    def _run(self) -> None:
        ctx = self._context
        while not self._stop.is_set() and ctx.Running():
            obj = ctx.NextUpdated()
            if obj is None:
                continue
            names = {_text(obj.Name())}
            if hasattr(obj, "Serial"):
                names.add(_text(obj.Serial()))
            tracker = next((self._by_serial[n] for n in names if n in self._by_serial), None)
            if tracker is None:
                continue
            pose, _ = obj.Pose()
            tracked = TrackedPose(self._world * libsurvive_to_pose(pose.Pos, pose.Rot), self.now())
            with self._lock:
                self._last[tracker] = tracked
        if not self._stop.is_set():
            with self._lock:
                self._errors.append(self.fault("", "link_lost", "libsurvive stopped running"))

    def read(self) -> PoseReading:
        self._require_connected("read")
        with self._lock:
            errors, self._errors = self._errors, []
            return self._reading(errors)

    def _close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._context = None


class OpenVrPoseSource(_Tracked):
    """The ``openvr`` back end (pyopenvr over SteamVR), polled in ``read()``."""

    def __init__(self, config: PoseConfig, *, clock: Clock = time.monotonic_ns) -> None:
        super().__init__(config, clock=clock)
        self._openvr = _require("openvr", "vive-openvr", "openvr")
        self._serials = {t.serial: t.name for t in config.trackers if t.serial}
        self._vr: Any = None
        self._index: dict[int, str] = {}

    def _link_open(self) -> bool:
        return self._vr is not None

    def _connect(self) -> Status:
        ov = self._openvr
        try:
            self._vr = ov.init(ov.VRApplication_Other)
        except Exception as exc:
            return Status.failed(self.fault("", "link_error", f"OpenVR did not start (is SteamVR running?): {exc}"))
        self._map_devices()
        missing = [n for s, n in self._serials.items() if n not in self._index.values()]
        faults = [self.fault(n, "not_seen", "no generic tracker with this serial is connected") for n in missing]
        return Status(not faults, tuple(faults))

    def _map_devices(self) -> None:
        ov, vr = self._openvr, self._vr
        self._index = {}
        for i in range(ov.k_unMaxTrackedDeviceCount):
            if vr.getTrackedDeviceClass(i) != ov.TrackedDeviceClass_GenericTracker:
                continue
            serial = _text(vr.getStringTrackedDeviceProperty(i, ov.Prop_SerialNumber_String))
            if serial in self._serials:
                self._index[i] = self._serials[serial]

    def read(self) -> PoseReading:
        self._require_connected("read")
        ov = self._openvr
        faults: list[Fault] = []
        try:
            poses = self._vr.getDeviceToAbsoluteTrackingPose(ov.TrackingUniverseStanding, 0, ov.k_unMaxTrackedDeviceCount)
        except Exception as exc:
            faults.append(self.fault("", "link_error", f"OpenVR poll failed: {exc}"))
            return self._reading(faults)
        now = self.now()
        for i, name in self._index.items():
            p = poses[i]
            if p.bDeviceIsConnected and p.bPoseIsValid:
                m = p.mDeviceToAbsoluteTracking
                rows = [[m[r][c] for c in range(4)] for r in range(3)]
                self._last[name] = TrackedPose(self._world * openvr_matrix_to_pose(rows), now)
        if len(self._index) < len(self._serials):
            self._map_devices()  # a tracker switched on late
        return self._reading(faults)

    def _close(self) -> None:
        if self._vr is not None:
            self._openvr.shutdown()
            self._vr = None


def _text(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)
