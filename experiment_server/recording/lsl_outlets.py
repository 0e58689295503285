"""Lab Streaming Layer outlets: the session's markers, the CMO pose and the robot state for LabRecorder.

Three streams (docs/lab-integration.md has the channels):

- `comanip.markers` (type `Markers`, irregular rate, one string channel): a JSON object per
  session event that matters for lining data up -- state changes (familiarization, TLX and
  surveys start and end with them), `go` (the goal shown: set, task, attempt), the attempt
  completed or aborted, set begin/end, conditions applied, pauses, operator actions (a note's
  time, never its text unless the study keeps free text).
- `comanip.cmo_pose` and `comanip.robot_state` (type `Mocap` / `State`, regular rate
  `lsl.rate_hz`, doubles): the gateway's state, decimated to that rate, with channel labels,
  units and types in the stream description.

Every stream's description holds the session, the participant's pseudonym, the study's name and
sha256, and the clock rule; its source id is `comanip/<session>/<participant>/<stream>`, the same
when the same session is served again, so LabRecorder picks the streams up again after a restart
(the pseudonym is in it because session ids repeat across data directories: S-<date>-001 of two
studies on one day would otherwise be taken for each other).

**Clock.** A sample's LSL timestamp is its time on the session clock moved onto LSL's
`local_clock()` by one offset, measured when the outlets open (`offset_ns` = LSL clock - server
clock, the minimum-delay reading of a burst) and recorded in the MCAP as a `clock_offset` with
peer `lsl` on `/clock_offset`. A marker's timestamp is the MCAP log time of the message it
reports (its JSON names that message: `topic`, `seq`); a pose's is the gateway's stamp moved onto
the server clock (the MCAP publish time). So `lsl_time - offset_ns/1e9` is a log time in the MCAP.

**Network.** liblsl discovers streams by multicast and broadcast. The default (`network:
machine`) keeps it on this PC: liblsl is configured (before its first use in the process) with
`ResolveScope = machine`, its discovery addressed to 127.0.0.1 only, IPv6 off -- LabRecorder on
the same PC sees the streams, nothing is sent to another address. `network: lab` leaves liblsl's
own configuration in force (`LSLAPICFG` or an `lsl_api.cfg`, multicast on the lab network), for a
LabRecorder on another PC.
"""

from __future__ import annotations

import json
import logging
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from experiment_server.recording.live import LiveSink
from experiment_server.session import SetBegin, SetEnd, TrialEnd, TrialStart
from experiment_server.sessions import OpenSession
from protocols.codec import Encoder, Message

log = logging.getLogger("comanip.lsl")

NETWORKS = ("machine", "lab")
DEFAULT_RATE_HZ = 50.0
LOOPBACK_CONFIG = """\
; comanip: LSL on this machine only (docs/lab-integration.md)
[ports]
IPv6 = disable
[multicast]
ResolveScope = machine
MachineAddresses = {127.0.0.1}
Interfaces = {127.0.0.1}
ListenAddress = 127.0.0.1
[lab]
KnownPeers = {127.0.0.1}
[log]
level = -2
"""
"""liblsl's configuration under `network: machine`: discovery queries go to 127.0.0.1 alone (no
multicast group, no broadcast), on the loopback interface, IPv4 only."""

MARKER_STREAM = "comanip.markers"
CMO_STREAM = "comanip.cmo_pose"
STATE_STREAM = "comanip.robot_state"

CMO_CHANNELS: tuple[tuple[str, str, str], ...] = (
    ("cmo_x", "metres", "PositionX"), ("cmo_y", "metres", "PositionY"), ("cmo_z", "metres", "PositionZ"),
    ("cmo_yaw", "radians", "OrientationYaw"),
    ("cmo_qx", "normalized", "OrientationX"), ("cmo_qy", "normalized", "OrientationY"),
    ("cmo_qz", "normalized", "OrientationZ"), ("cmo_qw", "normalized", "OrientationW"),
)
"""(label, unit, type): the CMO's pose in the world frame (z up, x forward, y left)."""

SUPERVISOR_CODES = {"DISARMED": 0, "ARMED": 1, "RUNNING": 2, "ESTOP": 3}
STATE_CHANNELS: tuple[tuple[str, str, str], ...] = (
    ("base_x", "metres", "PositionX"), ("base_y", "metres", "PositionY"), ("base_yaw", "radians", "OrientationYaw"),
    ("ee_x", "metres", "PositionX"), ("ee_y", "metres", "PositionY"), ("ee_z", "metres", "PositionZ"),
    ("arm_dp_x", "metres", "Displacement"), ("arm_dp_y", "metres", "Displacement"),
    ("arm_dp_z", "metres", "Displacement"),
    ("base_vx_cmd", "m/s", "Velocity"), ("base_vy_cmd", "m/s", "Velocity"), ("base_wz_cmd", "rad/s", "AngularVelocity"),
    ("base_vx", "m/s", "Velocity"), ("base_vy", "m/s", "Velocity"), ("base_wz", "rad/s", "AngularVelocity"),
    ("human_fx", "newtons", "Force"), ("human_fy", "newtons", "Force"), ("human_fz", "newtons", "Force"),
    ("supervisor", "code", "State"),
)
"""(label, unit, type): base pose, end effector, arm displacement (Eq. 1, base frame), commanded and
measured base twist, the participant's force (world frame), supervisor (0 DISARMED, 1 ARMED,
2 RUNNING, 3 ESTOP)."""

# Session events that are markers as they are (state changes are markers too, named below).
_EVENT_MARKERS = frozenset({"session_started", "restarted", "paused", "resumed", "condition_reapplied",
                            "condition_refused", "headset_connected", "headset_dropped", "gateway_ready",
                            "gateway_stopped", "gateway_reset", "alignment_stored"})
_STATE_MARKERS = {"familiarization": "familiarization", "tlx": "tlx", "pre_survey": "survey", "post_survey": "survey"}


@dataclass(frozen=True)
class LslSettings:
    """The study file's `lsl:` section (or `serve --lsl`)."""

    enabled: bool = False
    network: str = "machine"
    rate_hz: float = DEFAULT_RATE_HZ
    wait_for_recorder_s: float = 0.0
    """Wait this long (wall time) at the open for a consumer of the markers (LabRecorder), so it has the first."""


_configured: str | None = None
_config_lock = threading.Lock()


def configure_lsl(network: str = "machine") -> None:
    """Set liblsl's network configuration for this process, before its first use (once: liblsl
    reads it once). `machine`: this PC only (LOOPBACK_CONFIG); `lab`: liblsl's own files."""
    global _configured
    if network not in NETWORKS:
        raise ValueError(f"lsl network must be one of {NETWORKS}, got {network!r}")
    with _config_lock:
        if _configured is not None:
            if _configured != network:
                raise RuntimeError(f"liblsl is already configured for network {_configured!r} in this process")
            return
        import pylsl

        if network == "machine":
            pylsl.set_config_content(LOOPBACK_CONFIG)
        _configured = network


def measure_offset_ns(server_clock_ns: Callable[[], int], samples: int = 16) -> tuple[int, int]:
    """(LSL local_clock - server clock, read delay) in ns: the reading with the shortest delay of a burst."""
    import pylsl

    best: tuple[int, int] | None = None
    for _ in range(samples):
        t1 = server_clock_ns()
        lsl_ns = round(pylsl.local_clock() * 1e9)
        t2 = server_clock_ns()
        delay = t2 - t1
        if best is None or delay < best[1]:
            best = (lsl_ns - (t1 + t2) // 2, delay)
    assert best is not None
    return best


def _yaw(q: dict[str, float]) -> float:
    return math.atan2(2.0 * (q["w"] * q["z"] + q["x"] * q["y"]), 1.0 - 2.0 * (q["y"] ** 2 + q["z"] ** 2))


def cmo_sample(state: dict[str, Any]) -> list[float]:
    p = state["cmo_pose"]["pose"]
    pos, q = p["position"], p["orientation"]
    return [pos["x"], pos["y"], pos["z"], _yaw(q), q["x"], q["y"], q["z"], q["w"]]


def state_sample(state: dict[str, Any]) -> list[float]:
    b = state["base_pose"]["pose"]
    e = state["ee_pose"]["pose"]["position"]
    d, c, m, f = state["arm_displacement"], state["base_twist_cmd"], state["base_twist_measured"], state["human_force"]
    return [b["position"]["x"], b["position"]["y"], _yaw(b["orientation"]), e["x"], e["y"], e["z"],
            d["x"], d["y"], d["z"], c["vx"], c["vy"], c["wz"], m["vx"], m["vy"], m["wz"], f["x"], f["y"], f["z"],
            float(SUPERVISOR_CODES.get(state["supervisor"], -1))]


class MarkerBuilder:
    """Session messages and records -> markers (pure: dicts in, dicts out), with the privacy rule.

    Each marker names the MCAP message whose log time it carries (`topic`, `seq`). Records that
    have no message of their own take the time of their step's state change: `go`, `set_begin`
    and `set_end` follow theirs (the preceding `state_changed`), an attempt's end and the session's
    end precede theirs (the next session message), so `pending()` holds them until it comes.
    """

    def __init__(self, *, keep_free_text: bool) -> None:
        self.keep_free_text = keep_free_text
        self._last_state: dict[str, tuple[int, str, int]] = {}  # target state -> (t_ns, topic, seq)
        self._pending: list[dict[str, Any]] = []
        self._goals: set[tuple[int, int, int]] = set()
        self.set_index: int | None = None

    def message(self, t_ns: int, link: str, message: Message) -> list[tuple[int, dict[str, Any]]]:
        """Markers for one message: the pending ones (stamped with it) first, then its own."""
        out: list[tuple[int, dict[str, Any]]] = []
        p = message.payload
        if link == "session":
            topic = f"/session/{message.type}"
            ref = {"topic": topic, "seq": message.seq}
            out += [(t_ns, {**m, **ref}) for m in self._pending]
            self._pending.clear()
            if message.type == "session_event":
                out += [(t_ns, {**m, **ref}) for m in self._event(p)]
                if p["event"] == "state_changed":
                    self._last_state[p["detail"].get("to", p["state"])] = (t_ns, topic, message.seq)
            elif message.type == "operator_action" and p.get("ok"):
                out.append((t_ns, {**self._operator(p), **ref}))
        elif link == "stream" and message.type == "task_goal":
            key = (p.get("set_index"), p.get("task_index"), p.get("attempt"))
            if p.get("goal") is not None and key not in self._goals and None not in key:
                self._goals.add(key)  # the goal is sent again every second: the first one is the "go" shown
                pos = p["goal"]["pose"]["position"]
                out.append((t_ns, {"event": "goal_shown", "set_index": p["set_index"], "task_index": p["task_index"],
                                   "task": p["task"], "attempt": p["attempt"], "goal_x": pos["x"], "goal_y": pos["y"],
                                   "topic": "/task_goal", "seq": message.seq}))
        return out

    def _event(self, p: dict[str, Any]) -> list[dict[str, Any]]:
        name, detail = p["event"], p.get("detail") or {}
        if name == "state_changed":
            src, dst = detail.get("from"), detail.get("to", p["state"])
            out = [{"event": "state", "from": src, "to": dst}]
            if src in _STATE_MARKERS:
                out.append({"event": f"{_STATE_MARKERS[src]}_end", **self._where(src)})
            if dst in _STATE_MARKERS:
                out.append({"event": f"{_STATE_MARKERS[dst]}_start", **self._where(dst)})
            return out
        if name not in _EVENT_MARKERS:
            return []
        marker: dict[str, Any] = {"event": name}
        if name == "paused" and isinstance(detail.get("reason"), str):
            marker["reason"] = detail["reason"]  # already redacted by the runner unless the study keeps free text
        elif name in ("condition_reapplied", "condition_refused"):
            marker.update({k: detail[k] for k in ("condition", "target", "cause") if k in detail})
        elif name == "session_started":
            marker["n_sets"] = detail.get("n_sets")
        return [marker]

    def _where(self, state: str) -> dict[str, Any]:
        if state in ("pre_survey", "post_survey"):
            return {"questionnaire": state.removesuffix("_survey")}
        if state == "tlx":
            return {"set_index": self.set_index}
        return {}

    def _operator(self, p: dict[str, Any]) -> dict[str, Any]:
        args = dict(p.get("args") or {})
        if not self.keep_free_text:
            for k in ("text", "reason"):
                args.pop(k, None)
        marker: dict[str, Any] = {"event": "operator", "action": p["action"]}
        if p["action"] == "note":
            marker["event"] = "note"
        if args:
            marker["args"] = args
        return marker

    def record(self, t_ns: int, kind: str, record: Any) -> list[tuple[int, dict[str, Any]]]:
        """Markers for a record; those that precede their step's message are held (`pending`)."""
        if kind == "trial_begin":
            assert isinstance(record, TrialStart)
            return [self._after("task_go", t_ns, {
                "event": "go", "set_index": record.set_index, "task_index": record.task_index, "task": record.task,
                "attempt": record.attempt, "condition": record.condition})]
        if kind == "set_begin":
            assert isinstance(record, SetBegin)
            self.set_index = record.set_index
            return [self._after("applying_condition", t_ns, {"event": "set_begin", "set_index": record.set_index,
                                                              "condition": record.condition})]
        if kind == "set_end":
            assert isinstance(record, SetEnd)
            return [self._after("support_return", t_ns, {"event": "set_end", "set_index": record.set_index})]
        if kind == "trial_end":
            assert isinstance(record, TrialEnd)
            marker = {"event": f"task_{record.status}", "set_index": record.set_index,
                      "task_index": record.task_index, "attempt": record.attempt}
            if record.status == "aborted":
                # The reason's category (operator_abort, paused, ...); what the operator typed only if kept.
                marker["reason"] = record.reason if self.keep_free_text else record.reason.split(":")[0]
            self._pending.append(marker)
        elif kind == "session_end":
            self._pending.append({"event": "session_ended", "status": str(record)})
        return []

    def _after(self, state: str, t_ns: int, marker: dict[str, Any]) -> tuple[int, dict[str, Any]]:
        seen = self._last_state.get(state)
        if seen is None:
            return t_ns, marker
        t, topic, seq = seen
        return t, {**marker, "topic": topic, "seq": seq}

    def take_pending(self, t_ns: int) -> list[tuple[int, dict[str, Any]]]:
        """The held markers, stamped `t_ns` (no session message followed them)."""
        out = [(t_ns, m) for m in self._pending]
        self._pending.clear()
        return out


class LslOutlets(LiveSink):
    """The three LSL outlets of a session, fed off the session loop (see LiveSink)."""

    name = "LSL outlets"
    links = frozenset({"stream", "gateway", "session"})
    idle_s = 0.05

    def __init__(self, session: OpenSession, settings: LslSettings, *, clock_ns: Callable[[], int],
                 version: str = "") -> None:
        super().__init__()
        configure_lsl(settings.network)
        self.session = session
        self.settings = settings
        self.clock_ns = clock_ns
        self.version = version
        self.offset_ns, self.offset_delay_ns = measure_offset_ns(clock_ns)
        self.markers = MarkerBuilder(keep_free_text=session.study.free_text == "keep")
        self._period_ns = round(1e9 / settings.rate_hz)
        self._next_state_ns: int | None = None
        self._gateway_offset_ns = 0
        self.pushed = {MARKER_STREAM: 0, CMO_STREAM: 0, STATE_STREAM: 0}
        self._outlets: dict[str, Any] = {}
        self.recorder_connected: bool | None = None

    def open(self, ready_timeout_s: float = 30.0) -> None:
        """Open the outlets on the sink's thread; then wait for LabRecorder if the study asks to."""
        super().open(ready_timeout_s)
        wait = self.settings.wait_for_recorder_s
        if wait > 0:
            self.recorder_connected = bool(self._outlets[MARKER_STREAM].wait_for_consumers(wait))

    def describe(self) -> str:
        where = "this PC only" if self.settings.network == "machine" else "liblsl's network configuration"
        line = (f"LSL: {MARKER_STREAM}, {CMO_STREAM}, {STATE_STREAM} at {self.settings.rate_hz:g} Hz ({where}); "
                f"LSL clock - server clock {self.offset_ns / 1e6:.3f} ms")
        if self.recorder_connected is not None:
            line += ("; a recorder is connected" if self.recorder_connected else
                     f"; no recorder connected within {self.settings.wait_for_recorder_s:g} s, going on")
        return line

    def source_id(self, stream: str) -> str:
        return f"comanip/{self.session.session_id}/{self.session.participant_id}/{stream}"

    def mcap_messages(self, encoder: Encoder) -> list[Message]:
        return [self.clock_offset_message(encoder)]

    def clock_offset_message(self, encoder: Encoder) -> Message:
        """What the MCAP records of the LSL clock: on /clock_offset, peer `lsl`."""
        return encoder.message("clock_offset", {"peer": "lsl", "offset_ns": self.offset_ns,
                                                "delay_ns": max(0, self.offset_delay_ns), "samples": 16})

    def lsl_time(self, server_ns: int) -> float:
        return (server_ns + self.offset_ns) / 1e9

    # --- the sink's thread ---------------------------------------------------------------------

    def start(self) -> None:
        import pylsl

        self._outlets[MARKER_STREAM] = self._outlet(pylsl, MARKER_STREAM, "Markers", (), 0.0, pylsl.cf_string)
        self._outlets[CMO_STREAM] = self._outlet(pylsl, CMO_STREAM, "Mocap", CMO_CHANNELS, self.settings.rate_hz,
                                                 pylsl.cf_double64)
        self._outlets[STATE_STREAM] = self._outlet(pylsl, STATE_STREAM, "State", STATE_CHANNELS, self.settings.rate_hz,
                                                   pylsl.cf_double64)

    def _outlet(self, pylsl: Any, name: str, kind: str, channels: Sequence[tuple[str, str, str]], rate: float,
                fmt: int) -> Any:
        info = pylsl.StreamInfo(name, kind, max(1, len(channels)), rate, fmt, self.source_id(name))
        desc = info.desc()
        s = self.session
        meta = desc.append_child("comanip")
        for key, value in (("session_id", s.session_id), ("participant_id", s.participant_id),
                           ("study_name", s.study.name), ("study_sha256", s.row.study_sha256 or s.study.digest),
                           ("software_version", self.version), ("network", self.settings.network),
                           ("lsl_minus_server_clock_ns", str(self.offset_ns)),
                           ("clock", "timestamp = server clock (MCAP log time) + lsl_minus_server_clock_ns; "
                                     "markers: the log time of the MCAP message named by topic and seq")):
            meta.append_child_value(key, str(value))
        chans = desc.append_child("channels")
        for label, unit, ctype in channels or (("marker", "json", "Marker"),):
            ch = chans.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("unit", unit)
            ch.append_child_value("type", ctype)
        if channels:
            ref = desc.append_child("reference")
            ref.append_child_value("frame", "world: right-handed, z up, x forward, y left")
        return pylsl.StreamOutlet(info, 0, 360)

    def handle(self, kind: str, t_ns: int, item: Any) -> None:
        if kind == "message":
            link, direction, message, peer = item
            if link == "gateway":
                if message.type == "gateway_state" and direction == "in":
                    self._state(message)
                return
            self._markers(self.markers.message(t_ns, link, message))
        elif kind == "clock_offset":
            peer, offset = item
            if peer == "gateway":
                self._gateway_offset_ns = int(offset)
        else:
            self._markers(self.markers.record(t_ns, kind, item))

    def idle(self) -> None:
        # Held markers (an attempt's end) whose step sent no session message after them.
        self._markers(self.markers.take_pending(self.clock_ns()))

    def _markers(self, markers: list[tuple[int, dict[str, Any]]]) -> None:
        outlet = self._outlets[MARKER_STREAM]
        for t_ns, marker in markers:
            outlet.push_sample([json.dumps(marker, separators=(",", ":"))], self.lsl_time(t_ns))
            self.pushed[MARKER_STREAM] += 1

    def _state(self, message: Message) -> None:
        t = message.stamp_ns - self._gateway_offset_ns  # the gateway's stamp on the server clock
        if self._next_state_ns is not None and t < self._next_state_ns:
            return
        # The next sample one period on; after a gap (or a clock step) the grid starts again here.
        nxt = (t if self._next_state_ns is None else self._next_state_ns) + self._period_ns
        self._next_state_ns = nxt if nxt > t else t + self._period_ns
        p = message.payload
        ts = self.lsl_time(t)
        self._outlets[CMO_STREAM].push_sample(cmo_sample(p), ts)
        self._outlets[STATE_STREAM].push_sample(state_sample(p), ts)
        self.pushed[CMO_STREAM] += 1
        self.pushed[STATE_STREAM] += 1

    def stop(self) -> None:
        self._outlets.clear()  # pylsl closes an outlet when it is released
        log.info("LSL: %s", ", ".join(f"{k} {n} samples" for k, n in self.pushed.items()))

