"""Recorder throughput: messages/s into MCAP + .rrd, against a raw `mcap` writer of the same messages.

Run: .venv/bin/python bench/record.py [--messages N] [--repeats R]
Prints median and spread over repeats, the ratio to the raw writer measured in the same run, and the
headroom over a full session's real message rate.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcap.well_known import MessageEncoding, SchemaEncoding  # noqa: E402
from mcap.writer import CompressionType, Writer  # noqa: E402

from experiment_server.recording import SessionRecorder  # noqa: E402
from protocols.codec import Encoder, encode_message  # noqa: E402
from protocols.poses import pose_in_frame  # noqa: E402
from protocols.schema import envelope_schema, message_types  # noqa: E402

# A full session's real rate on the server (messages recorded per second): the gateway state stream
# at the loop's publish rate (200 Hz), each forwarded to the headset as cmo_pose (200 Hz), deadman
# heartbeats to the gateway and their app heartbeats from the headset (4 Hz each), session_state and
# prompts (~2 Hz). The recorder also writes 3 Foxglove copies per gateway state (counted separately).
SESSION_RATE = 200 + 200 + 4 + 4 + 2


def workload(n: int) -> list[tuple[str, object, str]]:
    enc = Encoder()
    base = json.loads(json.dumps(message_types()["gateway_state"].examples[0]))
    out = []
    for i in range(n // 2):
        t = i * 5_000_000
        state = dict(base, tick=i, cmo_pose=pose_in_frame(i * 1e-4, 0.0, 0.9, t_ns=t))
        out.append(("gateway", enc.message("gateway_state", state), "in"))
        out.append(("stream", enc.message("cmo_pose", state["cmo_pose"]), "out"))
    return out


def run_recorder(msgs, folder: Path, rrd: bool) -> float:
    rec = SessionRecorder(folder, session_id="bench", rrd=rrd)
    t0 = time.perf_counter()
    for i, (link, m, d) in enumerate(msgs):
        rec.record(link, m, direction=d, log_time_ns=rec.session_start_ns + i * 2_500_000)
    rec.close()
    return time.perf_counter() - t0


def run_raw(msgs, path: Path) -> float:
    t0 = time.perf_counter()
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        channels: dict[str, int] = {}
        for i, (link, m, d) in enumerate(msgs):
            cid = channels.get(m.type)
            if cid is None:
                sid = w.register_schema(m.type, SchemaEncoding.JSONSchema, json.dumps(envelope_schema(m.type)).encode())
                cid = channels[m.type] = w.register_channel(m.type, MessageEncoding.JSON, sid)
            w.add_message(channel_id=cid, log_time=i, data=encode_message(m), publish_time=i)
        w.finish()
    return time.perf_counter() - t0


def summarize(name: str, n: int, times: list[float]) -> float:
    rates = [n / t for t in times]
    med = statistics.median(rates)
    print(f"{name:<28} median {med:10.0f} msg/s   spread {min(rates):10.0f} .. {max(rates):10.0f}")
    return med


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--messages", type=int, default=20_000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    msgs = workload(args.messages)
    raw, mcap_only, both = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            raw.append(run_raw(msgs, Path(tmp) / f"raw{r}.mcap"))
            mcap_only.append(run_recorder(msgs, Path(tmp) / f"m{r}", rrd=False))
            both.append(run_recorder(msgs, Path(tmp) / f"b{r}", rrd=True))
    n = len(msgs)
    print(f"{n} messages (gateway_state + cmo_pose), {args.repeats} repeats")
    r_raw = summarize("raw mcap Writer (baseline)", n, raw)
    r_m = summarize("recorder, MCAP only", n, mcap_only)
    r_b = summarize("recorder, MCAP + .rrd", n, both)
    print(f"ratio recorder(MCAP+.rrd) / raw writer: {r_b / r_raw:.2f}  (MCAP only: {r_m / r_raw:.2f})")
    print(f"full session real rate ~{SESSION_RATE} msg/s -> headroom x{r_b / SESSION_RATE:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
