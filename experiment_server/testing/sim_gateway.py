"""A small simulated gateway for testing the experiment server before and beside the real one.

It speaks the gateway protocol on real sockets (ROUTER command port, PUB state stream; see
docs/protocol.md) and keeps the rules the server relies on: `hello` -> `welcome` (only the
experiment_server role commands), the server's `heartbeat` is the deadman (silence beyond
`deadman_s` while ARMED/RUNNING latches ESTOP, as the real supervisor does), every
`gateway_command` gets a `gateway_ack` with its command_id (a repeated id gets the same ack),
`set_condition` and `zero` are refused while the base moves, `clear_estop` goes to DISARMED and
`arm` to RUNNING.

The robot and the participant are reduced to one point: a simulated participant watches the
server's headset stream (as the participant watches the goal in VR) and, a reaction time after
a new goal, walks the CMO straight to it at `speed_mps` — which can be far faster than a person,
so a whole session runs in seconds. It is not the physics simulation (`comanip gateway --sim`
runs the paper's controllers on a plant model); it is the protocol, kept small.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import zmq

from protocols.codec import Encoder, Inbox, encode_message, negotiate_version
from protocols.poses import planar, pose_in_frame
from protocols.transport import REQUEST_OPTIONS, STREAM_OPTIONS, bind, connect_url, make_socket, send_routed

__all__ = ["SimGateway"]


@dataclass
class _Owner:
    identity: bytes
    client_id: str
    last_heartbeat_ns: int


@dataclass
class SimGateway:
    """Run with `start()` (a thread) and `stop()`; ports are bound at construction (0 = free)."""

    host: str = "127.0.0.1"
    command_port: int = 0
    state_port: int = 0
    headset_stream_port: int | None = None  # the server's headset stream, to see the goals
    speed_mps: float = 2.0
    reaction_s: float = 0.02
    rate_hz: float = 100.0
    deadman_s: float = 0.2
    takeover_s: float = 0.5
    commands: list[tuple[str, bool, str]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._ctx = zmq.Context()
        self._router = make_socket(self._ctx, zmq.ROUTER, REQUEST_OPTIONS)
        self._pub = make_socket(self._ctx, zmq.PUB, STREAM_OPTIONS)
        self.command_port = bind(self._router, self.host, self.command_port)
        self.state_port = bind(self._pub, self.host, self.state_port)
        self._goal_sub: zmq.Socket | None = None
        if self.headset_stream_port is not None:
            self._goal_sub = make_socket(self._ctx, zmq.SUB, STREAM_OPTIONS)
            self._goal_sub.setsockopt(zmq.SUBSCRIBE, b"task_goal")
            self._goal_sub.connect(connect_url(self.host, self.headset_stream_port))
        self._inbox = Inbox("sim-gateway.commands")
        self._goal_inbox = Inbox("sim-gateway.goals")
        self._enc = Encoder()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.supervisor = "DISARMED"
        self.stop_reasons: list[str] = []
        self.condition: str | None = None
        self.x = self.y = self.yaw = 0.0
        self.speed = 0.0
        self.pretend_moving = False  # tests: refuse set_condition as if the base moved
        self.hold = False  # tests: the participant stands still wherever the CMO is
        self._goal: tuple[float, float, float] | None = None
        self._goal_seen_ns = 0
        self._owner: _Owner | None = None
        self._acks: dict[tuple[bytes, int], bytes] = {}
        self.tick = 0
        self.heartbeats = 0

    # -- control from tests -----------------------------------------------------------------

    def start(self) -> SimGateway:
        self._thread = threading.Thread(target=self._run, name="sim-gateway", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for s in (self._router, self._pub, self._goal_sub):
            if s is not None:
                s.close(0)
        self._ctx.term()

    def estop(self, reason: str = "operator pressed the e-stop") -> None:
        with self._lock:
            self._latch(reason)

    # -- the loop -----------------------------------------------------------------------------

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        last_ns = time.monotonic_ns()
        while not self._stop.is_set():
            now_ns = time.monotonic_ns()
            with self._lock:
                self._service(now_ns)
                self._read_goals(now_ns)
                self._supervise(now_ns)
                self._move(now_ns, (now_ns - last_ns) / 1e9)
                self._publish(now_ns)
            last_ns = now_ns
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._router.poll(int(delay * 1000) or 1)
            else:
                next_t = time.monotonic()

    def _service(self, now_ns: int) -> None:
        while True:
            try:
                frames = self._router.recv_multipart(flags=zmq.NOBLOCK)
            except zmq.Again:
                return
            if len(frames) != 2:
                continue
            identity, data = frames
            msg = self._inbox.accept(data, identity.hex())
            if msg is None:
                continue
            p = msg.payload
            owner = self._owner is not None and self._owner.identity == identity
            if msg.type == "hello":
                self._hello(identity, p, now_ns)
            elif not owner:
                if msg.type == "gateway_command":
                    self._reply(identity, "gateway_ack", {
                        "command_id": p["command_id"], "command": p["command"], "ok": False,
                        "reason": "refused: not the commanding experiment server (send hello first)",
                        "supervisor": self.supervisor})
            elif msg.type == "heartbeat":
                self._owner.last_heartbeat_ns = now_ns  # type: ignore[union-attr]
                self.heartbeats += 1
            elif msg.type == "clock_ping":
                self._reply(identity, "clock_pong", {"ping_id": p["ping_id"], "t1_ns": p["t1_ns"], "t2_ns": now_ns,
                                                     "t3_ns": time.monotonic_ns()})
            elif msg.type == "goodbye":
                self._owner = None
            elif msg.type == "gateway_command":
                self._owner.last_heartbeat_ns = now_ns  # type: ignore[union-attr]
                key = (identity, p["command_id"])
                if key in self._acks:
                    send_routed(self._router, identity, [self._acks[key]])
                    continue
                ok, reason = self._command(p["command"], p["condition"])
                self.commands.append((p["command"], ok, reason))
                data = self._enc.encode("gateway_ack", {"command_id": p["command_id"], "command": p["command"],
                                                        "ok": ok, "reason": reason, "supervisor": self.supervisor})
                self._acks[key] = data
                send_routed(self._router, identity, [data])

    def _hello(self, identity: bytes, p: dict[str, Any], now_ns: int) -> None:
        version = negotiate_version(p["min_version"], p["max_version"])
        reason = ""
        if p["role"] != "experiment_server":
            reason = f"role {p['role']!r} may not command the robot"
        elif version is None:
            reason = "no common protocol version"
        elif (self._owner is not None and self._owner.identity != identity
              and now_ns - self._owner.last_heartbeat_ns <= self.takeover_s * 1e9):
            reason = f"the gateway is commanded by {self._owner.client_id}"
        self._reply(identity, "welcome", {"accepted": not reason, "version": None if reason else version,
                                          "reason": reason, "server_id": "sim-gateway", "session_id": None,
                                          "heartbeat_interval_ms": 50})
        if not reason:
            if self._owner is None or self._owner.identity != identity:
                self._acks.clear()
            self._owner = _Owner(identity, p["client_id"], now_ns)

    def _reply(self, identity: bytes, type_name: str, payload: dict[str, Any]) -> None:
        send_routed(self._router, identity, [self._enc.encode(type_name, payload)])

    def _moving(self) -> bool:
        return self.pretend_moving or self.speed > 0.02

    def _command(self, command: str, condition: dict[str, Any] | None) -> tuple[bool, str]:
        s = self.supervisor
        if command == "estop":
            self._latch("operator estop")
            return True, ""
        if command == "clear_estop":
            if s != "ESTOP":
                return False, f"refused: not in ESTOP ({s})"
            if self._moving():
                return False, f"refused: base is moving ({self.speed:.2f} m/s)"
            self.supervisor, self.stop_reasons = "DISARMED", []
            return True, ""
        if command == "arm":
            if s == "ESTOP":
                return False, "refused: in ESTOP; clear_estop first"
            self.supervisor = "RUNNING"
            return True, ""
        if command == "disarm":
            if s != "ESTOP":
                self.supervisor = "DISARMED"
            return True, ""
        if command in ("set_condition", "zero"):
            if self._moving():
                return False, f"refused: base is moving ({max(self.speed, 0.05):.2f} m/s)"
            if command == "set_condition":
                self.condition = None if condition is None else condition["name"]
            return True, ""
        if command in ("mrac_settle", "mrac_freeze"):
            return True, ""
        return False, f"refused: unknown command {command!r}"

    def _latch(self, reason: str) -> None:
        self.supervisor = "ESTOP"
        self.stop_reasons = [reason]
        self.speed = 0.0

    def _supervise(self, now_ns: int) -> None:
        if self.supervisor in ("ARMED", "RUNNING"):
            silent = self._owner is None or now_ns - self._owner.last_heartbeat_ns > self.deadman_s * 1e9
            if silent:
                self._latch("deadman: no heartbeat from the experiment server")

    def _read_goals(self, now_ns: int) -> None:
        if self._goal_sub is None:
            return
        while True:
            try:
                frames = self._goal_sub.recv_multipart(flags=zmq.NOBLOCK)
            except zmq.Again:
                return
            msg = self._goal_inbox.accept(frames[-1], "server")
            if msg is None:
                continue
            g = msg.payload["goal"]
            goal = None if g is None else planar(g)
            if goal != self._goal:
                self._goal = goal
                self._goal_seen_ns = now_ns

    def _move(self, now_ns: int, dt: float) -> None:
        self.speed = 0.0
        if self.supervisor != "RUNNING" or self._goal is None or dt <= 0 or self.hold:
            return
        if now_ns - self._goal_seen_ns < self.reaction_s * 1e9:
            return
        gx, gy, gyaw = self._goal
        dx, dy = gx - self.x, gy - self.y
        dist = math.hypot(dx, dy)
        if dist < 1e-6:
            self.x, self.y, self.yaw = gx, gy, gyaw
            return
        step = min(dist, self.speed_mps * dt)
        self.x += dx / dist * step
        self.y += dy / dist * step
        self.yaw = gyaw
        self.speed = step / dt

    def _publish(self, now_ns: int) -> None:
        self.tick += 1
        cmo = pose_in_frame(self.x, self.y, 0.9, yaw=self.yaw, t_ns=now_ns)
        base = pose_in_frame(self.x - 0.9, self.y, 0.0, yaw=self.yaw, t_ns=now_ns)
        ee = pose_in_frame(self.x - 0.5, self.y, 0.9, yaw=self.yaw, t_ns=now_ns)
        zero3 = {"x": 0.0, "y": 0.0, "z": 0.0}
        payload = {
            "tick": self.tick, "supervisor": self.supervisor, "stop_reasons": list(self.stop_reasons),
            "condition": self.condition, "mrac_mode": "frozen", "cmo_pose": cmo, "base_pose": base, "ee_pose": ee,
            "base_twist_cmd": {"vx": 0.0, "vy": 0.0, "wz": 0.0}, "base_twist_measured": {"vx": 0.0, "vy": 0.0, "wz": 0.0},
            "arm_displacement": zero3, "joint_angles": [], "chamber_pressures_kpa": [], "pressure_cmd_kpa": [],
            "human_force": zero3, "robot_force": zero3, "wheel_speed_cmd": [], "steer_angle": [], "faults": [],
        }
        data = encode_message(self._enc.message("gateway_state", payload))
        try:
            self._pub.send_multipart([b"gateway_state", data], flags=zmq.NOBLOCK)
        except zmq.Again:
            pass
