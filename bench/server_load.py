"""The experiment server under load: a 2-set session through the real gateway while CPU hogs compete.

Run: .venv/bin/python bench/server_load.py [--json FILE] [--speed N] [--sets 2] [--hogs 2] [--realtime]
     [--no-baseline]

It starts `--hogs` CPU-bound processes (a busy loop each, at normal priority), then `comanip demo`
(`comanip gateway --sim`, `comanip serve` with the automatic operator script and the recorder,
`comanip headset-sim`, three processes on loopback, on one clock `--speed` times real time), and
stops the hogs when the session is over. From the session folder and the gateway's log it reports:

- `turn_ms_p50`, `turn_ms_p99`, `turn_ms_max`, `turns_over_50ms`: the server loop's turns
  (manifest.json `server_loop`, on the session's clock: simulated ms under --speed; `wall_*`
  divides by the speed);
- `deadman_trips`: the gateway's supervisor went to ESTOP for the deadman (heartbeat silence);
- `spurious_stops`: every ESTOP in the run but the one when the server says goodbye at the end
  (the operator script never stops the robot, so each is a stop the participant would have felt
  for nothing); `stop_reasons` lists them all;
- `heartbeat_gap_ms_p99`, `heartbeat_gap_ms_max`, `heartbeat_gaps_over_200ms`: the gaps between the
  deadman heartbeats the server sent (their send times in the MCAP), to tell a server that went
  quiet from a gateway that judged it late;
- `completed_trials` of `planned_trials`, and the recorder's hand-off counts (manifest `recording`);
  `finished` is false when the session was stopped at `--timeout-s` (the figures are then of the
  part that ran).

Baseline, in the same run unless `--no-baseline`: the same session first without the hogs; the
figures gain `baseline` and the ratios `ratio_turn_ms_p99` and `ratio_heartbeat_gap_ms_p99`
(loaded over baseline: what the competition cost).

Goal on the 2-core build machine: turn p99 <= 20 ms, max <= 150 ms, 0 deadman trips, 0 spurious
stops, every trial completed (docs/performance.md, Server).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_ESTOP = re.compile(r"supervisor (\w+) -> ESTOP on \w+(?:: (?P<reasons>.*))?$")
HOG = "while True: pass"


def start_hogs(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(n)]


def stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def estops(gateway_log: Path) -> list[str]:
    """The reasons of every transition of the gateway's supervisor to ESTOP, in order."""
    out = []
    for line in gateway_log.read_text(encoding="utf-8", errors="replace").splitlines():
        m = _ESTOP.search(line)
        if m:
            out.append(m["reasons"] or "")
    return out


def _goodbye(reasons: str) -> bool:
    """The stop of a server that said goodbye (the session is over, or it was stopped): not spurious."""
    return reasons.startswith("server_lost:") and "said goodbye" in reasons and ";" not in reasons


def heartbeat_gaps_ms(mcap: Path) -> tuple[float, float, int]:
    """The server's own record of its deadman heartbeats (send times): gap p99, max, and gaps over
    200 ms -- what separates a server that went quiet from a gateway that judged it late."""
    from mcap.reader import make_reader

    with open(mcap, "rb") as f:
        sent = [m.log_time for _, _, m in make_reader(f).iter_messages(topics=["/gateway/out/heartbeat"],
                                                                         log_time_order=True)]
    gaps = sorted((b - a) / 1e6 for a, b in zip(sent, sent[1:]))
    if not gaps:
        return 0.0, 0.0, 0
    return round(gaps[max(0, -(-99 * len(gaps) // 100) - 1)], 1), round(gaps[-1], 1), sum(g > 200 for g in gaps)


def granted(logs: Path) -> list[str]:
    """The `realtime …` lines the gateway and the server wrote: what the kernel granted each."""
    lines = []
    for name in ("gateway.log", "server.stdout.log"):
        path = logs / name
        if path.exists():
            lines += [line.split("realtime", 1)[1].strip() for line in path.read_text(encoding="utf-8").splitlines()
                      if "realtime" in line and "SCHED_FIFO" in line]
    return lines


def measure(args: argparse.Namespace, out: Path, hogs_n: int) -> dict[str, object]:
    env = {**os.environ, "TELEMETRY_ENABLED": "false", "PYTHONUNBUFFERED": "1"}
    hogs = start_hogs(hogs_n)
    t0 = time.monotonic()
    finished = True
    try:
        demo = subprocess.Popen([sys.executable, "-m", "comanip", "demo", "--sets", str(args.sets), "--speed",
                                 f"{args.speed:g}", "--seed", str(args.seed), "--out", str(out),
                                 *(["--realtime"] if args.realtime else [])],
                                cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            demo.wait(timeout=args.timeout_s)
        except subprocess.TimeoutExpired:
            finished = False  # stopped as an operator would (Ctrl-C): the server closes cleanly
            demo.send_signal(signal.SIGINT)
            demo.wait(timeout=120)
    finally:
        stop(hogs)
    wall_s = time.monotonic() - t0
    sessions = sorted((out / "data" / "sessions").glob("S-*"))
    if not sessions:
        raise SystemExit(f"no session was made (demo exit {demo.returncode}); see {out / 'logs'}")
    folder = sessions[-1]
    manifest = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
    loop = manifest["server_loop"]
    beats = heartbeat_gaps_ms(folder / "session.mcap")
    stops = estops(out / "logs" / "gateway.log")
    con = sqlite3.connect(f"file:{out / 'data' / 'study.db'}?mode=ro", uri=True)
    try:
        completed = con.execute("SELECT COUNT(*) FROM trials WHERE status = 'completed'").fetchone()[0]
        planned = con.execute("SELECT plan FROM sessions").fetchone()[0]
    finally:
        con.close()
    planned_trials = sum(len(s["tasks"]) for s in json.loads(planned)["sets"])
    speed = float(args.speed)
    return {
        "finished": finished and demo.returncode == 0, "speed": speed, "sets": args.sets, "hogs": hogs_n,
        "realtime": granted(out / "logs") if args.realtime else "not asked",
        "wall_s": round(wall_s, 1),
        "load_average_end": round(os.getloadavg()[0], 2),
        "turn_ms_p50": loop["turn_ms_p50"], "turn_ms_p99": loop["turn_ms_p99"], "turn_ms_max": loop["turn_ms_max"],
        "turns_over_50ms": loop["turns_over_50ms"], "turns": loop.get("turns"),
        "wall_turn_ms_p99": round(loop["turn_ms_p99"] / speed, 3), "wall_turn_ms_max": round(loop["turn_ms_max"] / speed, 3),
        "deadman_trips": sum(1 for r in stops if "deadman" in r),
        "spurious_stops": sum(1 for r in stops if not _goodbye(r)), "stop_reasons": stops,
        "heartbeat_gap_ms_p99": beats[0], "heartbeat_gap_ms_max": beats[1], "heartbeat_gaps_over_200ms": beats[2],
        "completed_trials": completed, "planned_trials": planned_trials,
        "recording": manifest.get("recording", {}),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the figures here too")
    ap.add_argument("--speed", type=float, default=1.0, help="times real time, on one simulated clock (default 1)")
    ap.add_argument("--sets", type=int, default=2)
    ap.add_argument("--hogs", type=int, default=2, help="CPU-bound processes competing (default 2)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--realtime", action="store_true",
                    help="run the gateway and the server with --realtime (SCHED_FIFO; the hogs stay ordinary)")
    ap.add_argument("--timeout-s", type=float, default=900.0,
                    help="stop the session (as Ctrl-C would) after this long and report what it did (default 900)")
    ap.add_argument("--out", type=Path, help="keep the demo's folders here (default: a temporary folder)")
    ap.add_argument("--no-baseline", action="store_true",
                    help="skip the baseline: the same session first without the hogs (for the ratios)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out.resolve() if args.out is not None else Path(tmp)
        base = None if args.no_baseline or args.hogs == 0 else measure(args, root / "baseline", 0)
        result = measure(args, root / "loaded", args.hogs)
    if base is not None:
        # The loaded run against the same session without the hogs, in this run: what the competition cost.
        result["baseline"] = {k: base[k] for k in ("turn_ms_p50", "turn_ms_p99", "turn_ms_max", "deadman_trips",
                                                   "spurious_stops", "heartbeat_gap_ms_p99", "completed_trials",
                                                   "wall_s", "finished")}
        result["ratio_turn_ms_p99"] = round(result["turn_ms_p99"] / max(base["turn_ms_p99"], 1e-6), 2)
        result["ratio_heartbeat_gap_ms_p99"] = round(result["heartbeat_gap_ms_p99"] /
                                                     max(base["heartbeat_gap_ms_p99"], 1e-6), 2)
    text = json.dumps(result, indent=1)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
