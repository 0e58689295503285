"""A minimal experiment server for the gateway safety tests, run as its own process.

It speaks the real protocol on real sockets: binds a PUB for the headset stream's
``task_goal`` (printed as ``goal tcp://...``), waits for ``connect PORT`` on stdin, then
as the experiment server would: hello, set_condition, zero, arm, heartbeats every
50 ms, and a goal 1 m ahead of the CMO once the gateway runs. It prints ``moving`` when
the gateway's state shows the base commanded to move. Then, on stdin: ``silence`` stops
the heartbeats (the process and socket stay), ``stall`` keeps them coming but says the
session loop is stalled (status ``loop_stalled``), ``close`` closes the command socket, and
SIGKILL from the test is the crash case.
"""

from __future__ import annotations

import select
import sys
import time

import zmq

from protocols.codec import Encoder, Inbox
from protocols.poses import pose_in_frame

CONDITION = {"name": "safety", "stiffness_preset": "medium", "reference_point": "cmo_centre", "k_p": 2.5,
             "deadband_shape": "circular", "deadband_m": 0.05, "v_max_mps": 0.5}


def main() -> int:
    ctx = zmq.Context()
    goal_pub = ctx.socket(zmq.PUB)
    goal_port = goal_pub.bind_to_random_port("tcp://127.0.0.1")
    print(f"goal tcp://127.0.0.1:{goal_port}", flush=True)
    line = sys.stdin.readline().split()
    if len(line) != 3 or line[0] != "connect":
        print(f"expected 'connect COMMAND_PORT STATE_PORT', got {line}", file=sys.stderr)
        return 2
    cmd_port, state_port = int(line[1]), int(line[2])
    dealer = ctx.socket(zmq.DEALER)
    dealer.setsockopt(zmq.LINGER, 0)
    dealer.connect(f"tcp://127.0.0.1:{cmd_port}")
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"gateway_state")
    sub.connect(f"tcp://127.0.0.1:{state_port}")
    enc, inbox = Encoder(), Inbox("peer")
    dealer.send(enc.encode("hello", {"client_id": "safety-peer", "role": "experiment_server",
                                     "min_version": 1, "max_version": 1, "software": "tests/gateway_peer.py"}))
    script = [("set_condition", CONDITION), ("zero", None), ("arm", None)]
    next_id, waiting = 0, None
    heartbeats, goal, moving, status = True, None, False, "ok"
    next_hb = 0.0
    while True:
        now = time.monotonic()
        if heartbeats and dealer is not None and now >= next_hb:
            dealer.send(enc.encode("heartbeat", {"client_id": "safety-peer", "status": status}))
            next_hb = now + 0.05
        if dealer is not None and waiting is None and script:
            name, cond = script.pop(0)
            dealer.send(enc.encode("gateway_command", {"command_id": next_id, "command": name,
                                                       "condition": cond, "reason": "safety test"}))
            waiting = next_id
            next_id += 1
        if goal is not None:
            goal_pub.send_multipart([b"task_goal", enc.encode("task_goal", goal)])
        while dealer is not None and dealer.poll(0):
            msg = inbox.accept(dealer.recv())
            if msg is not None and msg.type == "gateway_ack" and msg.payload["command_id"] == waiting:
                if not msg.payload["ok"]:
                    print(f"refused {msg.payload}", flush=True)
                    return 1
                waiting = None
        while sub.poll(0):
            _, data = sub.recv_multipart()
            msg = inbox.accept(data)
            if msg is None:
                continue
            s = msg.payload
            if goal is None and s["supervisor"] == "RUNNING":
                p = s["cmo_pose"]["pose"]["position"]
                goal = {"goal": pose_in_frame(p["x"] + 1.0, p["y"], p["z"]), "task": "t_x+",
                        "set_index": 0, "task_index": 0, "attempt": 1}
            if not moving and abs(s["base_twist_cmd"]["vx"]) > 0.05:
                moving = True
                print("moving", flush=True)
        if select.select([sys.stdin], [], [], 0.01)[0]:
            word = sys.stdin.readline().strip()
            if word == "silence":
                heartbeats = False
                print("silent", flush=True)
            elif word == "stall":
                status = "loop_stalled"
                print("stalled", flush=True)
            elif word == "close" and dealer is not None:
                dealer.close(0)
                dealer = None
                print("closed", flush=True)
            elif word in ("quit", ""):
                return 0


if __name__ == "__main__":
    sys.exit(main())
