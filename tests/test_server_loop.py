"""The session loop's guards: the gateway link's own I/O thread, truthful heartbeats, loop health.

The gateway is played by a raw ROUTER + PUB on loopback in this test (the real protocol's frames),
so every heartbeat the server's link sends can be read with its status. Waits are for events,
with a deadline; no assertion is on a duration.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import pytest
import zmq

from experiment_server.console import OffLoopOutput
from experiment_server.gateway_link import (HEARTBEAT_LOOP_STALLED, HEARTBEAT_OK, GatewayAcked, GatewayLink,
                                            GatewayState)
from experiment_server.runner import LoopHealth
from protocols.codec import Encoder, Inbox, Message, encode_message
from protocols.poses import pose_in_frame
from protocols.schema import message_types
from protocols.timebase import Timebase

DEADLINE_S = 30


class FakeGateway:
    """The gateway's two sockets, answered by hand: welcome, acks, states; every frame it got is kept."""

    def __init__(self) -> None:
        self.ctx = zmq.Context()
        self.router = self.ctx.socket(zmq.ROUTER)
        self.router.setsockopt(zmq.LINGER, 0)
        self.command_port = self.router.bind_to_random_port("tcp://127.0.0.1")
        self.pub = self.ctx.socket(zmq.PUB)
        self.pub.setsockopt(zmq.LINGER, 0)
        self.state_port = self.pub.bind_to_random_port("tcp://127.0.0.1")
        self.enc = Encoder()
        self.inbox = Inbox("fake-gateway")
        self.received: list[Message] = []
        self.sent: list[bytes] = []
        self.identity: bytes | None = None

    def serve(self, until: Callable[[], bool], *, state_every: int = 0) -> None:
        """Answer the server until `until()` (hello -> welcome, command -> ack ok), publishing states."""
        end = time.monotonic() + DEADLINE_S
        n = 0
        while not until():
            assert time.monotonic() < end, f"timed out; got {[m.type for m in self.received][-20:]}"
            if self.router.poll(5):
                identity, data = self.router.recv_multipart()
                msg = self.inbox.accept(data)
                assert msg is not None
                self.received.append(msg)
                if msg.type == "hello":
                    self.identity = identity
                    self.reply("welcome", {"accepted": True, "version": 1, "server_id": "fake-gateway",
                                           "session_id": None, "heartbeat_interval_ms": 50, "reason": ""})
                elif msg.type == "gateway_command":
                    self.reply("gateway_ack", {"command_id": msg.payload["command_id"],
                                               "command": msg.payload["command"], "ok": True, "reason": "",
                                               "supervisor": "DISARMED"})
            n += 1
            if state_every and n % state_every == 0:
                state = _example("gateway_state")
                state["cmo_pose"] = pose_in_frame(0.01 * n, 0.0, 0.9)
                data = self.enc.encode("gateway_state", state)
                self.sent.append(data)
                self.pub.send_multipart([b"gateway_state", data])

    def reply(self, type_name: str, payload: dict[str, Any]) -> None:
        data = self.enc.encode(type_name, payload)
        self.sent.append(data)
        self.router.send_multipart([self.identity, data])

    def heartbeats(self) -> list[str]:
        return [m.payload["status"] for m in self.received if m.type == "heartbeat"]

    def close(self) -> None:
        self.router.close(0)
        self.pub.close(0)
        self.ctx.term()


def _example(name: str) -> dict[str, Any]:
    import json

    return json.loads(json.dumps(message_types()[name].examples[0]))


@pytest.fixture()
def gateway():
    g = FakeGateway()
    yield g
    g.close()


@pytest.mark.parametrize("clock", [None, Timebase(10)], ids=["real time", "speed 10"])
def test_heartbeats_go_on_while_the_loop_is_blocked_and_say_when_it_stalls(gateway, clock):
    kwargs = {} if clock is None else {"clock_ns": clock}
    link = GatewayLink("127.0.0.1", gateway.command_port, gateway.state_port, loop_stall_s=1.0, **kwargs)
    try:
        link.poll()  # the loop turns once: the I/O thread starts, says hello and heartbeats
        gateway.serve(lambda: HEARTBEAT_OK in gateway.heartbeats())
        # The loop now blocks (this test never calls poll): heartbeats keep coming from the I/O
        # thread, first "ok", then, past the stall bound, "loop_stalled" -- never silence.
        gateway.serve(lambda: HEARTBEAT_LOOP_STALLED in gateway.heartbeats())
        statuses = gateway.heartbeats()
        first_stalled = statuses.index(HEARTBEAT_LOOP_STALLED)
        assert first_stalled >= 2 and set(statuses[:first_stalled]) == {HEARTBEAT_OK}
        link.poll()  # the loop turns again
        seen = len(statuses)
        gateway.serve(lambda: HEARTBEAT_OK in gateway.heartbeats()[seen:])
    finally:
        link.close("test over")
    gateway.serve(lambda: gateway.received[-1].type == "goodbye")


def test_commands_states_and_the_tap_go_through_the_io_thread(gateway):
    tapped: list[tuple[str, str, int, bytes]] = []
    link = GatewayLink("127.0.0.1", gateway.command_port, gateway.state_port,
                       tap=lambda d, m, t, data: tapped.append((d, m.type, t, data)))
    events: list[Any] = []
    try:
        events += link.poll()
        gateway.serve(lambda: any(m.type == "heartbeat" for m in gateway.received))
        cid = link.send_command("arm", None, "test", purpose="operator")
        gateway.serve(lambda: any(m.type == "gateway_command" for m in gateway.received), state_every=3)

        def acked() -> bool:
            events.extend(link.poll())
            return any(isinstance(e, GatewayAcked) for e in events) and any(isinstance(e, GatewayState)
                                                                            for e in events)
        gateway.serve(acked, state_every=3)
    finally:
        link.close("test over")
    gateway.serve(lambda: gateway.received[-1].type == "goodbye")
    ack = next(e for e in events if isinstance(e, GatewayAcked))
    assert (ack.command_id, ack.command, ack.purpose, ack.ok) == (cid, "arm", "operator", True)
    assert link.latest is not None and link.latest_cmo() is not None
    # the tap saw every message both ways, with its bytes exactly as they crossed the socket
    sent_by_server = {encode_message(m) for m in gateway.received}
    outgoing = [(t, data) for d, _, t, data in tapped if d == "out"]
    assert {data for _, data in outgoing} == sent_by_server
    incoming = [data for d, _, _, data in tapped if d == "in"]
    assert incoming and set(incoming) <= set(gateway.sent)
    assert [m for d, m, _, _ in tapped if d == "out"][-1] == "goodbye"  # close recorded the goodbye
    assert all(t > 0 for t, _ in outgoing)


def test_loop_health_summary_and_warning_rate():
    health = LoopHealth(warn_every_ns=10_000_000_000)
    ms = 1_000_000
    for i, turn in enumerate([2, 3, 1, 4, 60, 2, 80, 2, 2, 120]):
        health.add(turn * ms, now_ns=i * 1_000 * ms)  # one turn a second of the (given) clock
    s = health.summary()
    assert s == {"turn_ms_p50": 2.0, "turn_ms_p99": 120.0, "turn_ms_max": 120.0, "turns_over_50ms": 3, "turns": 10}
    # the first slow turn (t = 4 s) warned; the next two (6 s, 9 s) fall within 10 s of it: no new warning
    assert health.warning.startswith("slow server loop: a turn took 60 ms")
    health.add(70 * ms, now_ns=14_000 * ms)
    assert health.warning.startswith("slow server loop: a turn took 70 ms (3 over 50 ms since the last warning)")
    assert LoopHealth().summary()["turn_ms_p50"] is None


def test_console_output_is_written_in_order_off_the_caller_thread():
    lines: list[tuple[str, str]] = []
    gate = threading.Event()

    def slow_terminal(text: str) -> None:
        gate.wait(DEADLINE_S)  # a terminal that does not take output until the gate opens
        lines.append((text, threading.current_thread().name))

    out = OffLoopOutput(slow_terminal)
    for i in range(100):
        out(f"line {i}")  # returns at once although the terminal is stuck
    assert lines == []
    gate.set()
    out.flush()
    assert [t for t, _ in lines] == [f"line {i}" for i in range(100)]
    assert {name for _, name in lines} == {"console-output"}
