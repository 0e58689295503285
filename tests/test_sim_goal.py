"""The simulated participant's goal: the newest task_goal of the server's stream, gone when the stream is.

A real PUB on loopback stands for the server's headset stream; the subscriber is asked on a clock
stepped by hand (simulated time), so no wall-clock timing is judged.
"""

from __future__ import annotations

import time

import zmq

from gateway.sim.backend import GOAL_SILENT_S, GoalSubscriber
from protocols.codec import Encoder
from protocols.schema import message_types

S = 1_000_000_000


def test_the_goal_goes_away_when_the_servers_stream_falls_silent():
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    port = pub.bind_to_random_port("tcp://127.0.0.1")
    goals = GoalSubscriber(f"tcp://127.0.0.1:{port}", ctx=ctx)
    enc = Encoder()
    payload = dict(message_types()["task_goal"].examples[0])
    try:
        now = 10 * S
        deadline = time.monotonic() + 30  # hang guard: the subscription takes a moment to reach the PUB
        while goals(now) is None:
            assert time.monotonic() < deadline, "no task_goal arrived"
            pub.send_multipart([b"task_goal", enc.encode("task_goal", payload)])
            time.sleep(0.01)
        assert goals.task == payload["task"]
        now += int(GOAL_SILENT_S * S)  # silent, but not yet for longer than the bound: the goal stays
        assert goals(now) is not None
        now += 1
        assert goals(now) is None  # the server is gone: the participant sees no goal and holds still
        pub.send_multipart([b"task_goal", enc.encode("task_goal", payload)])  # a server again
        deadline = time.monotonic() + 30
        while goals(now) is None:
            assert time.monotonic() < deadline, "the task_goal did not arrive"
            time.sleep(0.01)
    finally:
        goals.close()
        pub.close(0)
        ctx.term()
