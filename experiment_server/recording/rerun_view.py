"""How a session looks in the rerun viewer: one function per message type, one blueprint.

Live recording and replay both feed recorded messages through `RerunView.on_message`,
so the .rrd rebuilt from the MCAP has the same entities as the live one. The 3D
scene and plots are decimated to `rate_hz` (the MCAP keeps the full rate).

The gateway's states (poses and plots, almost all of a session's data) are not logged one
`rr.log` per entity and state: they are collected and sent as columns (`rr.send_columns`, one
call per entity for `BATCH_ROWS` states), which costs a fraction of the row-by-row API. Call
`flush()` to send what is collected (the recorder does every second and at the end).
Appearance that never changes (colours, radii, labels) is logged once, static.
"""

from __future__ import annotations

import logging
import os
from typing import Any

import numpy as np

os.environ.setdefault("TELEMETRY_ENABLED", "false")  # the SDK's performance telemetry stays off
import rerun as rr  # noqa: E402
import rerun.blueprint as rrb  # noqa: E402

from experiment_server.recording.scene import BASE_SIZE, CMO_SIZE  # noqa: E402 - the Foxglove scene draws the same

APP_ID = "comanip"
LIVE_PORT = 9876                # the live viewer (`--live`), on loopback
ARM_MOUNT_Z = 0.35              # chosen: top of the base, where the arm is mounted
BATCH_ROWS = 100                # gateway states per send_columns call at most (2 s at 50 Hz; the recorder flushes every second)
PATH_SAMPLE_NS = 50_000_000     # the CMO path gets a point every 50 ms ...
PATH_LOG_NS = 250_000_000       # ... and is re-logged (the whole strip) every 250 ms


def blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="/world", name="Workspace"),
                rrb.TextLogView(origin="/log", name="Events and operator actions"),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/plots/arm_displacement", name="Arm displacement Δp (m)"),
                rrb.TimeSeriesView(origin="/plots/base_velocity", name="Base velocity: commanded vs measured (m/s)"),
                rrb.TimeSeriesView(origin="/plots/joint_angles", name="Joint angles u, v (rad)"),
                rrb.TimeSeriesView(origin="/plots/chamber_pressures", name="Chamber pressures (kPa)"),
                rrb.TimeSeriesView(origin="/plots/forces", name="Human force (N)"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )


def open_recording(recording_id: str, rrd_path: str | None, *, live: bool = False) -> rr.RecordingStream:
    """A recording stream writing to `rrd_path` and, with `live`, to a spawned local viewer."""
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id, send_properties=False)
    sinks: list[Any] = []
    if rrd_path is not None:
        sinks.append(rr.FileSink(rrd_path))
    if live:
        from experiment_server.recording.rerun_cli import ViewerError, spawn_live_viewer

        try:
            spawn_live_viewer(LIVE_PORT)
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{LIVE_PORT}/proxy"))
        except ViewerError as exc:  # a viewer that cannot start must not stop the session
            logging.getLogger("comanip.recorder").warning(
                "the live rerun viewer did not start (%s); recording to the file only", exc)
    rec.set_sinks(*sinks, default_blueprint=blueprint())
    return rec


def _pos(p: dict[str, Any]) -> list[float]:
    q = p["pose"]["position"]
    return [q["x"], q["y"], q["z"]]


def _quat(p: dict[str, Any]) -> rr.Quaternion:
    return rr.Quaternion(xyzw=_quat_xyzw(p))


def _quat_xyzw(p: dict[str, Any]) -> list[float]:
    o = p["pose"]["orientation"]
    return [o["x"], o["y"], o["z"], o["w"]]


class RerunView:
    """Turns recorded envelopes into rerun entities on two timelines: wall time and session time."""

    def __init__(self, rec: rr.RecordingStream, *, session_start_ns: int, wall_minus_mono_ns: int,
                 rate_hz: float = 50.0) -> None:
        self.rec = rec
        self.session_start_ns = session_start_ns
        self.wall_minus_mono_ns = wall_minus_mono_ns
        self.min_interval_ns = int(1e9 / rate_hz) if rate_hz > 0 else 0
        self._last_state_ns = -(1 << 62)
        self._path: list[list[float]] = []
        self._last_path_ns = -(1 << 62)
        self._path_logged_ns = -(1 << 62)
        self._times: list[int] = []
        self._columns: dict[str, list[Any]] = {}
        self._static()

    def _static(self) -> None:
        log = self.rec.log
        log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        log("/world/cmo/body", rr.Boxes3D(sizes=[CMO_SIZE], colors=[(80, 160, 255)], labels=["CMO"]), static=True)
        log("/world/goal/body", rr.Boxes3D(sizes=[CMO_SIZE], colors=[(255, 170, 0)], labels=["goal"]), static=True)
        log("/world/base/body", rr.Boxes3D(sizes=[BASE_SIZE], centers=[(0, 0, BASE_SIZE[2] / 2)],
                                           colors=[(120, 120, 120)], labels=["base"]), static=True)
        log("/world/ee", rr.Points3D.from_fields(radii=[0.03], colors=[(255, 60, 60)], labels=["end effector"]),
            static=True)
        log("/world/arm", rr.LineStrips3D.from_fields(radii=[0.02], colors=[(200, 80, 80)]), static=True)
        log("/plots/base_velocity", rr.SeriesLines(names=["cmd vx", "cmd vy", "measured vx", "measured vy"]), static=True)
        log("/plots/arm_displacement", rr.SeriesLines(names=["Δp x", "Δp y", "Δp z"]), static=True)
        log("/plots/forces", rr.SeriesLines(names=["Fx", "Fy", "Fz"]), static=True)

    def _time(self, log_time_ns: int) -> None:
        self.rec.set_time("wall", timestamp=np.datetime64(log_time_ns + self.wall_minus_mono_ns, "ns"))
        self.rec.set_time("session_time", duration=np.timedelta64(max(0, log_time_ns - self.session_start_ns), "ns"))

    def on_message(self, topic: str, envelope: dict[str, Any], log_time_ns: int) -> None:
        kind = envelope["type"]
        handler = getattr(self, f"_on_{kind}", None)
        if handler is None:
            return
        if kind == "gateway_state":
            if log_time_ns - self._last_state_ns < self.min_interval_ns:
                return
            self._last_state_ns = log_time_ns
        else:
            self._time(log_time_ns)
        handler(envelope["payload"], topic, log_time_ns)

    def wants(self, kind: str, log_time_ns: int) -> bool:
        """Would `on_message` use a message of this type now? (Lets the recorder skip decoding it.)"""
        if kind == "gateway_state":
            return log_time_ns - self._last_state_ns >= self.min_interval_ns
        return kind in _HANDLED

    # --- the gateway's states, as columns ---------------------------------------------------

    def _column(self, entity: str, value: Any) -> None:
        col = self._columns.get(entity)
        if col is None:
            # An entity first seen after some states (a joint's pressures) starts with gaps: None rows.
            col = self._columns[entity] = [None] * (len(self._times) - 1)
        col.append(value)

    def _on_gateway_state(self, p: dict[str, Any], topic: str, t: int) -> None:
        self._times.append(t)
        add = self._column
        for name, key in (("cmo", "cmo_pose"), ("base", "base_pose")):
            add(f"/world/{name}", (_pos(p[key]), _quat_xyzw(p[key])))
        ee = _pos(p["ee_pose"])
        base = _pos(p["base_pose"])
        add("/world/ee", ee)
        add("/world/arm", [[base[0], base[1], ARM_MOUNT_Z], ee])
        d = p["arm_displacement"]
        add("/plots/arm_displacement", (d["x"], d["y"], d["z"]))
        c, m = p["base_twist_cmd"], p["base_twist_measured"]
        add("/plots/base_velocity", (c["vx"], c["vy"], m["vx"], m["vy"]))
        for j, ang in enumerate(p["joint_angles"]):
            add(f"/plots/joint_angles/joint{j}", (ang["u"], ang["v"]))
        for j, chambers in enumerate(p["chamber_pressures_kpa"]):
            if chambers:
                add(f"/plots/chamber_pressures/joint{j}", tuple(chambers))
        f = p["human_force"]
        add("/plots/forces", (f["x"], f["y"], f["z"]))
        n = len(self._times)
        for col in self._columns.values():  # an entity missing from this state: a gap, not a shift
            if len(col) < n:
                col.append(None)
        if t - self._last_path_ns >= PATH_SAMPLE_NS:
            self._last_path_ns = t
            self._path.append(_pos(p["cmo_pose"]))
            if len(self._path) >= 2 and t - self._path_logged_ns >= PATH_LOG_NS:
                self._path_logged_ns = t
                self._time(t)
                self.rec.log("/world/cmo_path", rr.LineStrips3D([self._path], radii=0.008, colors=[(80, 160, 255)]))
        if n >= BATCH_ROWS:
            self.flush()

    def flush(self) -> None:
        """Send the collected gateway states to rerun, one `send_columns` per entity."""
        if not self._times:
            return
        times = np.asarray(self._times, dtype=np.int64)
        columns, self._times, self._columns = self._columns, [], {}
        for entity, values in columns.items():
            rows = [i for i, v in enumerate(values) if v is not None]
            if not rows:
                continue
            t = times[rows]
            index = [rr.TimeColumn("wall", timestamp=(t + self.wall_minus_mono_ns).astype("datetime64[ns]")),
                     rr.TimeColumn("session_time",
                                   duration=np.maximum(t - self.session_start_ns, 0).astype("timedelta64[ns]"))]
            vals = [values[i] for i in rows]
            if entity in ("/world/cmo", "/world/base"):
                data = rr.Transform3D.columns(translation=np.array([v[0] for v in vals]),
                                              quaternion=np.array([v[1] for v in vals]))
            elif entity == "/world/ee":
                data = rr.Points3D.columns(positions=np.array(vals))
            elif entity == "/world/arm":
                data = rr.LineStrips3D.columns(strips=vals)
            else:
                lengths = [len(v) for v in vals]
                flat = np.fromiter((x for v in vals for x in v), dtype=np.float64, count=sum(lengths))
                data = rr.Scalars.columns(scalars=flat).partition(lengths)
            self.rec.send_columns(entity, indexes=index, columns=data)

    # --- per message type -------------------------------------------------------------------

    def _on_task_goal(self, p: dict[str, Any], topic: str, t: int) -> None:
        self._path = []  # the trajectory shown is the current task's
        self.rec.log("/world/cmo_path", rr.Clear(recursive=False))
        if p["goal"] is not None:
            self.rec.log("/world/goal", rr.Transform3D(translation=_pos(p["goal"]), quaternion=_quat(p["goal"])))
            self.rec.log("/log/events", rr.TextLog(
                f"goal {p['task']} (set {p['set_index']}, task {p['task_index']}, attempt {p['attempt']})",
                level=rr.TextLogLevel.INFO))

    def _on_session_event(self, p: dict[str, Any], topic: str, t: int) -> None:
        detail = ", ".join(f"{k}={v}" for k, v in sorted(p["detail"].items()))
        self.rec.log("/log/events", rr.TextLog(f"[{p['state']}] {p['event']} {detail}".strip(), level=rr.TextLogLevel.INFO))

    def _on_operator_action(self, p: dict[str, Any], topic: str, t: int) -> None:
        status = "ok" if p["ok"] else f"refused: {p['reason']}"
        args = ", ".join(f"{k}={v}" for k, v in sorted(p["args"].items()))
        self.rec.log("/log/operator", rr.TextLog(f"{p['action']} {args} ({status})",
                                                 level=rr.TextLogLevel.INFO if p["ok"] else rr.TextLogLevel.WARN))

    def _on_session_state(self, p: dict[str, Any], topic: str, t: int) -> None:
        self.rec.log("/log/state", rr.TextLog(
            f"state {p['state']} set {p['set_index']}/{p['n_sets']} task {p['task_index']}/{p['n_tasks']}"
            + (" (paused)" if p["paused"] else ""), level=rr.TextLogLevel.DEBUG))

    def _on_gateway_ack(self, p: dict[str, Any], topic: str, t: int) -> None:
        level = rr.TextLogLevel.INFO if p["ok"] else rr.TextLogLevel.WARN
        self.rec.log("/log/gateway", rr.TextLog(f"gateway {p['command']} #{p['command_id']}: "
                                                + ("ok" if p["ok"] else p["reason"]) + f" [{p['supervisor']}]", level=level))

    def _on_clock_offset(self, p: dict[str, Any], topic: str, t: int) -> None:
        self.rec.log(f"/plots/clock_offset/{p['peer']}", rr.Scalars([p["offset_ns"] / 1e6]))


_HANDLED = frozenset(name.removeprefix("_on_") for name in vars(RerunView) if name.startswith("_on_"))
"""The message types the view shows."""
