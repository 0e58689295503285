"""Recorder throughput: messages/s into MCAP + .rrd, against a raw `mcap` writer of the same messages.

Run: .venv/bin/python bench/record.py [--messages N] [--repeats R]
Each repeat measures, alternately on the same messages: the raw `mcap` Writer (baseline); the
recorder process's own work (`SessionRecorder.record_encoded` on the envelopes' bytes, as it gets
them), MCAP only and MCAP + .rrd; and the whole path through `FolderRecorder` (the runner's hooks
on the session loop -> ipc hand-off -> recorder process -> files), timed until the recorder has
recorded the last message, with the hooks' cost per message on the loop. Prints median and spread
over repeats, the ratio to the raw writer measured in the same run, and the headroom over a full
session's real message rate.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("TELEMETRY_ENABLED", "false")

from mcap.well_known import MessageEncoding, SchemaEncoding  # noqa: E402
from mcap.writer import CompressionType, Writer  # noqa: E402

from experiment_server.participants import new_participant_id  # noqa: E402
from experiment_server.recording import SessionRecorder  # noqa: E402
from experiment_server.recording.hooks import FolderRecorder  # noqa: E402
from experiment_server.recording.topics import topic_for  # noqa: E402
from experiment_server.sessions import create_session, open_db, utc_now  # noqa: E402
from experiment_server.study import load_study  # noqa: E402
from protocols.codec import Encoder, encode_message  # noqa: E402
from protocols.poses import pose_in_frame  # noqa: E402
from protocols.schema import envelope_schema, message_types  # noqa: E402

# A full session's real rate on the server (messages recorded per second): the gateway state stream
# at the loop's publish rate (200 Hz), each forwarded to the headset as cmo_pose (200 Hz), the deadman
# heartbeats to the gateway (every 50 ms: 20 Hz), the headset's app heartbeats (4 Hz), session_state
# and prompts (~2 Hz). The recorder also writes Foxglove copies (2 per gateway state, 1 per CMO pose),
# not counted here.
SESSION_RATE = 200 + 200 + 20 + 4 + 2
ROOT = Path(__file__).resolve().parents[1]


def workload(n: int) -> list[tuple[str, object, str, bytes]]:
    """(link, message, direction, envelope bytes): gateway states as received, CMO poses as forwarded."""
    enc = Encoder()
    base = json.loads(json.dumps(message_types()["gateway_state"].examples[0]))
    out = []
    for i in range(n // 2):
        t = i * 5_000_000
        state = dict(base, tick=i, cmo_pose=pose_in_frame(i * 1e-4, 0.0, 0.9, t_ns=t))
        m = enc.message("gateway_state", state)
        out.append(("gateway", m, "in", encode_message(m)))
        m = enc.message("cmo_pose", state["cmo_pose"])
        out.append(("stream", m, "out", encode_message(m)))
    return out


def run_recorder(msgs, folder: Path, rrd: bool) -> float:
    """The recorder process's work: envelopes' bytes into MCAP (and .rrd), until the files are closed."""
    rec = SessionRecorder(folder, session_id="bench", rrd=rrd, flush_interval_s=None)
    t0 = time.perf_counter()
    start = rec.session_start_ns
    next_flush = 0
    for i, (link, m, d, data) in enumerate(msgs):
        t = start + i * 2_500_000
        rec.record_encoded(link, m.type, topic_for(link, m.type, d, "gateway" if link == "gateway" else None), data,
                           log_time_ns=t, publish_time_ns=m.stamp_ns)
        if t >= next_flush:  # the recorder process flushes once a second of session time
            rec.flush()
            next_flush = t + 1_000_000_000
    rec.close()
    return time.perf_counter() - t0


def run_process(msgs, data_dir: Path) -> tuple[float, float]:
    """The whole path: hooks -> hand-off -> recorder process. (seconds until all recorded, hook s/message)."""
    study = load_study(ROOT / "studies" / "paper.yaml")
    with open_db(data_dir) as db:
        db.bind_study(study.name)
        pid = new_participant_id()
        db.add_participant(pid, study.name, utc_now())
        session = create_session(db, data_dir, study, pid)
        rec = FolderRecorder(session, study_path=ROOT / "studies" / "paper.yaml")
        try:
            in_hooks = 0.0
            t0 = time.perf_counter()
            for link, m, d, data in msgs:
                h0 = time.perf_counter()
                if link == "gateway":
                    rec.on_message(link, d, m, "gateway", t_ns=time.monotonic_ns(), data=data)
                else:
                    rec.on_message(link, d, m, None)  # the headset link's tap: the hook encodes it
                    rec.on_turn_end()  # a loop turn: a gateway state and the CMO pose forwarded
                in_hooks += time.perf_counter() - h0
            done = rec.sync(timeout_s=600)
            elapsed = time.perf_counter() - t0
            assert done == len(msgs), (done, len(msgs))
        finally:
            rec.close()
    return elapsed, in_hooks / len(msgs)


def run_raw(msgs, path: Path) -> float:
    t0 = time.perf_counter()
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        channels: dict[str, int] = {}
        for i, (link, m, d, _) in enumerate(msgs):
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
    raw, mcap_only, both, process, hook = [], [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            raw.append(run_raw(msgs, Path(tmp) / f"raw{r}.mcap"))
            mcap_only.append(run_recorder(msgs, Path(tmp) / f"m{r}", rrd=False))
            both.append(run_recorder(msgs, Path(tmp) / f"b{r}", rrd=True))
            elapsed, per_message = run_process(msgs, Path(tmp) / f"p{r}")
            process.append(elapsed)
            hook.append(per_message)
    n = len(msgs)
    print(f"{n} messages (gateway_state + cmo_pose), {args.repeats} repeats, load average "
          f"{os.getloadavg()[0]:.1f} at the end")
    r_raw = summarize("raw mcap Writer (baseline)", n, raw)
    r_m = summarize("recorder, MCAP only", n, mcap_only)
    r_b = summarize("recorder, MCAP + .rrd", n, both)
    r_p = summarize("hooks -> recorder process", n, process)
    us = sorted(h * 1e6 for h in hook)
    print(f"hooks on the session loop: median {statistics.median(us):.1f} us/message   "
          f"spread {us[0]:.1f} .. {us[-1]:.1f}")
    print(f"ratio recorder(MCAP+.rrd) / raw writer: {r_b / r_raw:.2f}  (MCAP only: {r_m / r_raw:.2f}; "
          f"through the process: {r_p / r_raw:.2f})")
    print(f"full session real rate ~{SESSION_RATE} msg/s -> headroom x{r_b / SESSION_RATE:.0f} "
          f"(through the process: x{r_p / SESSION_RATE:.0f}); the hooks take "
          f"{statistics.median(us) * SESSION_RATE / 1e4:.2f} % of the loop at that rate")
    return 0


if __name__ == "__main__":
    sys.exit(main())
