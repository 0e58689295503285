"""How a session looks in the rerun viewer: one function per message type, one blueprint.

Live recording and replay both feed recorded messages through `RerunView.on_message`,
so the .rrd rebuilt from the MCAP has the same entities as the live one. The 3D
scene and plots are decimated to `rate_hz` (the MCAP keeps the full rate).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

os.environ.setdefault("TELEMETRY_ENABLED", "false")  # the SDK's performance telemetry stays off
import rerun as rr  # noqa: E402
import rerun.blueprint as rrb  # noqa: E402

APP_ID = "comanip"
CMO_SIZE = (1.37, 0.55, 0.03)   # the paper's CMO, metres
BASE_SIZE = (0.9, 0.7, 0.35)    # chosen: the paper gives no base footprint
ARM_MOUNT_Z = 0.35              # chosen: top of the base, where the arm is mounted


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
        from experiment_server.recording.rerun_cli import ensure_analytics_disabled

        ensure_analytics_disabled()
        rr.spawn(connect=False, port=9876)
        sinks.append(rr.GrpcSink("rerun+http://127.0.0.1:9876/proxy"))
    rec.set_sinks(*sinks, default_blueprint=blueprint())
    return rec


def _pos(p: dict[str, Any]) -> list[float]:
    q = p["pose"]["position"]
    return [q["x"], q["y"], q["z"]]


def _quat(p: dict[str, Any]) -> rr.Quaternion:
    o = p["pose"]["orientation"]
    return rr.Quaternion(xyzw=[o["x"], o["y"], o["z"], o["w"]])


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
        self._static()

    def _static(self) -> None:
        log = self.rec.log
        log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        log("/world/cmo/body", rr.Boxes3D(sizes=[CMO_SIZE], colors=[(80, 160, 255)], labels=["CMO"]), static=True)
        log("/world/goal/body", rr.Boxes3D(sizes=[CMO_SIZE], colors=[(255, 170, 0)], labels=["goal"]), static=True)
        log("/world/base/body", rr.Boxes3D(sizes=[BASE_SIZE], centers=[(0, 0, BASE_SIZE[2] / 2)],
                                           colors=[(120, 120, 120)], labels=["base"]), static=True)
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
        self._time(log_time_ns)
        handler(envelope["payload"], topic, log_time_ns)

    # --- per message type -------------------------------------------------------------------

    def _on_gateway_state(self, p: dict[str, Any], topic: str, t: int) -> None:
        log = self.rec.log
        for name, key in (("cmo", "cmo_pose"), ("base", "base_pose")):
            log(f"/world/{name}", rr.Transform3D(translation=_pos(p[key]), quaternion=_quat(p[key])))
        ee = _pos(p["ee_pose"])
        base = _pos(p["base_pose"])
        log("/world/ee", rr.Points3D([ee], radii=0.03, colors=[(255, 60, 60)], labels=["end effector"]))
        log("/world/arm", rr.LineStrips3D([[[base[0], base[1], ARM_MOUNT_Z], ee]], radii=0.02, colors=[(200, 80, 80)]))
        cmo = _pos(p["cmo_pose"])
        if t - self._last_path_ns >= 50_000_000:
            self._last_path_ns = t
            self._path.append(cmo)
            if len(self._path) >= 2:
                log("/world/cmo_path", rr.LineStrips3D([self._path], radii=0.008, colors=[(80, 160, 255)]))
        d = p["arm_displacement"]
        log("/plots/arm_displacement", rr.Scalars([d["x"], d["y"], d["z"]]))
        c, m = p["base_twist_cmd"], p["base_twist_measured"]
        log("/plots/base_velocity", rr.Scalars([c["vx"], c["vy"], m["vx"], m["vy"]]))
        for j, ang in enumerate(p["joint_angles"]):
            log(f"/plots/joint_angles/joint{j}", rr.Scalars([ang["u"], ang["v"]]))
        for j, chambers in enumerate(p["chamber_pressures_kpa"]):
            if chambers:
                log(f"/plots/chamber_pressures/joint{j}", rr.Scalars(chambers))
        f = p["human_force"]
        log("/plots/forces", rr.Scalars([f["x"], f["y"], f["z"]]))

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
