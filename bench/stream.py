"""Benchmark the headset stream: one-way latency of cmo_pose, and the codec's cost per message.

    .venv/bin/python bench/stream.py [--seconds 10] [--rounds 2] [--rate 120] [--headsets 4] [--codec-n 3000]

1. Latency of a cmo_pose at --rate Hz on loopback from just before `HeadsetLink.publish`
   (validate, stamp, encode, cache, XPUB send) to the moment a `HeadsetSim` in its own process
   holds it decoded and validated (SUB drain, decode, validate), with the sim also heartbeating
   and answering clock pings as a headset does; the start time travels in the pose's own
   timestamp. Baseline, in the same run, interleaved over --rounds: raw pyzmq PUB -> SUB of the
   same bytes (json.dumps before, json.loads after, nothing else).
   Both ends read CLOCK_MONOTONIC, which every process on the host shares. Then the same with
   --headsets receivers at once. Prints p50 / p99 / max and the ratio link/raw.
2. Codec cost per message for cmo_pose and gateway_state: Encoder.encode (validate + dumps) +
   decode (loads + validate), against plain json.dumps + json.loads of the same envelope.
   Prints median and min-max of per-message time over repeats, and the ratio.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import zmq  # noqa: E402

from protocols.codec import Encoder, decode, encode_message  # noqa: E402
from protocols.poses import pose_in_frame, stamp_ns  # noqa: E402
from protocols.schema import message_types  # noqa: E402

END_STATE = {"session_id": None, "participant_id": None, "state": "ended", "set_index": None, "n_sets": 16,
             "task_index": None, "n_tasks": 8, "paused": False}


# ---------------------------------------------------------------------------- receivers (child processes)

def sim_receiver(stream_port: int, request_port: int, client_id: str, results) -> None:
    from unity_bridge.headset_sim import HeadsetSim

    lat: list[int] = []

    def on_stream(rec) -> None:  # called once the message is decoded and validated
        if rec.message.type == "cmo_pose":
            lat.append(time.monotonic_ns() - stamp_ns(rec.message.payload["timestamp"]))

    sim = HeadsetSim("127.0.0.1", stream_port, request_port, client_id=client_id, on_stream=on_stream)
    sim.connect()
    while True:
        sim.step(50, eager=True)
        state = sim.latest.get("session_state")
        if state is not None and state.message.payload["state"] == "ended":
            break
    sim.close()
    results.put((client_id, lat))


def raw_receiver(port: int, client_id: str, ready, results) -> None:
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    for topic in (b"cmo_pose", b"probe", b"end"):
        sub.setsockopt(zmq.SUBSCRIBE, topic)
    sub.connect(f"tcp://127.0.0.1:{port}")
    lat: list[int] = []
    announced = False
    while True:
        if not sub.poll(50):
            continue
        topic, data = sub.recv_multipart()
        if topic == b"cmo_pose":
            pose = json.loads(data)["payload"]
            lat.append(time.monotonic_ns() - stamp_ns(pose["timestamp"]))
        elif topic == b"probe" and not announced:
            ready.put(client_id)
            announced = True
        elif topic == b"end":
            break
    sub.close()
    ctx.term()
    results.put((client_id, lat))


# ---------------------------------------------------------------------------- publishers

def pose_payload(i: int, t_ns: int) -> dict:
    return pose_in_frame(0.5 * np.cos(i / 120), 0.5 * np.sin(i / 120), 0.9, yaw=i / 240, t_ns=t_ns)


def run_link(n_headsets: int, seconds: float, rate: float, mpctx) -> tuple[list[int], int]:
    from unity_bridge.config import HeadsetLinkConfig
    from unity_bridge.server import HeadsetConnected, HeadsetLink

    link = HeadsetLink(HeadsetLinkConfig(stream_port=0, request_port=0))
    results = mpctx.Queue()
    procs = [mpctx.Process(target=sim_receiver, args=(link.stream_port, link.request_port, f"headset-{k}", results))
             for k in range(n_headsets)]
    for p in procs:
        p.start()
    connected: set[str] = set()
    deadline = time.monotonic() + 60
    while len(connected) < n_headsets:
        if time.monotonic() > deadline:
            raise SystemExit(f"only {len(connected)} of {n_headsets} headsets connected")
        connected |= {e.client_id for e in link.poll(20) if isinstance(e, HeadsetConnected)}
    link.poll(300)  # let the first clock-sync bursts finish before timing
    n = int(seconds * rate)
    period = 1e9 / rate
    t0 = time.monotonic_ns()
    for i in range(n):
        link.publish("cmo_pose", pose_payload(i, time.monotonic_ns()))
        nxt = t0 + int((i + 1) * period)
        while (left := nxt - time.monotonic_ns()) > 0:
            link.poll(max(0, int(left / 1e6)))
    link.publish("session_state", END_STATE)
    lat = []
    for _ in procs:
        while True:
            link.poll(5)
            try:
                _, got = results.get(timeout=0.01)
                break
            except Exception:  # queue.Empty
                continue
        lat += got
    for p in procs:
        p.join(timeout=10)
    link.close()
    return lat, n * n_headsets


def run_raw(n_subs: int, seconds: float, rate: float, mpctx) -> tuple[list[int], int]:
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    port = pub.bind_to_random_port("tcp://127.0.0.1")
    ready, results = mpctx.Queue(), mpctx.Queue()
    procs = [mpctx.Process(target=raw_receiver, args=(port, f"raw-{k}", ready, results)) for k in range(n_subs)]
    for p in procs:
        p.start()
    seen: set[str] = set()
    deadline = time.monotonic() + 60
    while len(seen) < n_subs:  # slow joiners: probe until every subscriber hears us
        if time.monotonic() > deadline:
            raise SystemExit("raw subscribers did not join")
        pub.send_multipart([b"probe", b"{}"])
        try:
            seen.add(ready.get(timeout=0.01))
        except Exception:
            pass
    # The same bytes the link sends: a stamped, encoded cmo_pose envelope.
    enc = Encoder(validate=False)
    n = int(seconds * rate)
    period = 1e9 / rate
    t0 = time.monotonic_ns()
    for i in range(n):
        pub.send_multipart([b"cmo_pose", enc.encode("cmo_pose", pose_payload(i, time.monotonic_ns()))])
        nxt = t0 + int((i + 1) * period)
        while (left := nxt - time.monotonic_ns()) > 0:
            time.sleep(left / 1e9)
    pub.send_multipart([b"end", b"{}"])
    lat = []
    for _ in procs:
        lat += results.get(timeout=30)[1]
    for p in procs:
        p.join(timeout=10)
    pub.close()
    ctx.term()
    return lat, n * n_subs


# ---------------------------------------------------------------------------- codec cost

def codec_cost(type_name: str, n: int, repeats: int) -> dict[str, list[float]]:
    payload = message_types()[type_name].examples[0]
    enc = Encoder()
    raw_env = {"type": type_name, "version": 1, "seq": 0, "stamp_ns": 0, "payload": payload}
    out: dict[str, list[float]] = {"codec": [], "json": []}
    for _ in range(repeats):
        for kind in ("codec", "json"):  # alternate, so drift in machine load hits both
            t = time.perf_counter_ns()
            if kind == "codec":
                for _ in range(n):
                    decode(enc.encode(type_name, payload))
            else:
                for _ in range(n):
                    json.loads(json.dumps(raw_env, separators=(",", ":")).encode())
            out[kind].append((time.perf_counter_ns() - t) / n / 1000.0)
    return out


# ---------------------------------------------------------------------------- report

def pct(lat_ns: list[int]) -> tuple[float, float, float]:
    a = np.asarray(lat_ns, dtype=float) / 1000.0
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="length of one run")
    ap.add_argument("--rate", type=float, default=120.0)
    ap.add_argument("--headsets", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds per configuration")
    ap.add_argument("--codec-n", type=int, default=3000)
    ap.add_argument("--codec-repeats", type=int, default=9)
    args = ap.parse_args()
    logging.getLogger("comanip").setLevel(logging.ERROR)  # goodbyes at the end of each run are expected
    mpctx = mp.get_context("spawn")
    print(f"host: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; pyzmq {zmq.__version__}, "
          f"libzmq {zmq.zmq_version()}; {args.rate:g} Hz for {args.seconds:g} s per run")
    print()
    print("one-way latency of cmo_pose, publish -> receipt (µs)")
    print(f"{'run':<38} {'received':>13} {'p50':>7} {'p99':>7} {'max':>8}   {'p50/round':>11}")
    runs = (("raw pyzmq PUB/SUB", run_raw), ("HeadsetLink -> HeadsetSim", run_link))
    for n in (1, args.headsets):
        pooled: dict[str, list[int]] = {name: [] for name, _ in runs}
        sent: dict[str, int] = {name: 0 for name, _ in runs}
        round_p50: dict[str, list[float]] = {name: [] for name, _ in runs}
        for _ in range(args.rounds):  # interleaved, so load changes hit both
            for name, fn in runs:
                lat, k = fn(n, args.seconds, args.rate, mpctx)
                pooled[name] += lat
                sent[name] += k
                round_p50[name].append(pct(lat)[0])
        figures = {}
        for name, _ in runs:
            p50, p99, mx = pct(pooled[name])
            figures[name] = (p50, p99)
            label = f"{name}, {n} receiver{'s' if n > 1 else ''}"
            spread = "-".join(f"{v:.0f}" for v in (min(round_p50[name]), max(round_p50[name])))
            print(f"{label:<38} {len(pooled[name]):>6}/{sent[name]:<6} {p50:>7.0f} {p99:>7.0f} {mx:>8.0f}"
                  f"   {spread:>11}")
        raw, link = figures[runs[0][0]], figures[runs[1][0]]
        print(f"{'  overhead link/raw':<38} {'':>13} {link[0] / raw[0]:>6.2f}x {link[1] / raw[1]:>6.2f}x")
    print()
    print("codec cost per message: encode+validate+decode+validate vs json.dumps+json.loads (µs)")
    print(f"{'message':<15} {'bytes':>6} {'codec median':>13} {'min-max':>15} {'json median':>12} "
          f"{'ratio':>6} {'msgs/s (codec)':>15}")
    for type_name in ("cmo_pose", "gateway_state"):
        res = codec_cost(type_name, args.codec_n, args.codec_repeats)
        size = len(encode_message(Encoder().message(type_name, message_types()[type_name].examples[0])))
        c, j = statistics.median(res["codec"]), statistics.median(res["json"])
        spread = f"{min(res['codec']):.1f}-{max(res['codec']):.1f}"
        print(f"{type_name:<15} {size:>6} {c:>13.1f} {spread:>15} {j:>12.1f} {c / j:>5.1f}x {1e6 / c:>15,.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
