"""Benchmark `comanip analyze` on a synthetic study of the paper's size, and how it grows.

    .venv/bin/python bench/analyze.py [--participants 2,5,10,19] [--repeats 3] [--rate 120] [--data DIR]

Generates 19 participants x 16 sets x 8 tasks with CMO poses at 120 Hz (analysis.synthetic),
then for each participant count analyses the first N session folders in a fresh child process
per repeat, measuring wall time around `analyze()` and the child's peak RSS. The baseline,
measured in the same run on the same files, is reading every record of the N MCAP files with
mcap's StreamReader and nothing else: the floor any MCAP-based analysis pays. Prints median
and spread (min-max) per N and the ratio analysis/baseline.

`--sets all` (default) analyses all 16 sets (the whole workload); `--sets marked` analyses only
the sets the study marks (6 of 16), the paper's default.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def child(mode: str, out: str, sets: str, sessions: list[str]) -> None:
    """Runs in a fresh interpreter: one measurement, printed as JSON."""
    import psutil

    from analysis.report import AnalysisOptions, analyze

    rss0 = psutil.Process().memory_info().rss
    t0 = time.perf_counter()
    if mode == "read":
        from mcap.stream_reader import StreamReader

        n = 0
        for s in sessions:
            for _ in StreamReader(str(Path(s) / "session.mcap")).records:
                n += 1
    else:
        res = analyze(sessions, out, AnalysisOptions(all_sets=sets == "all"))
        n = len(res.written)
    elapsed = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps({"s": elapsed, "peak_rss": peak, "rss_before": rss0, "n": n}))


def measure(mode: str, sessions: list[Path], sets: str, out: Path) -> dict:
    cmd = [sys.executable, __file__, "--child", mode, "--out", str(out), "--sets", sets, *map(str, sessions)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
    return json.loads(done.stdout.strip().splitlines()[-1])


def spread(values: list[float]) -> str:
    return f"{statistics.median(values):7.2f} [{min(values):.2f}-{max(values):.2f}]"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--participants", default="2,5,10,19")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rate", type=float, default=120.0)
    ap.add_argument("--sets", choices=("all", "marked"), default="all")
    ap.add_argument("--data", type=Path, help="reuse (or create) the synthetic study here")
    ap.add_argument("--child", choices=("read", "analyze"), help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    ap.add_argument("sessions", nargs="*", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child, args.out, args.sets, args.sessions)
        return 0

    sys.path.insert(0, str(ROOT))
    from analysis.synthetic import SyntheticStudy, write_study

    counts = sorted({int(n) for n in args.participants.split(",")})
    with tempfile.TemporaryDirectory(prefix="bench-analyze-") as tmp:
        data = args.data or Path(tmp) / "study"
        study = SyntheticStudy(participants=max(counts), sets=16, analysis_sets=6, rate_hz=args.rate, seed=2024)
        sessions = sorted(p for p in data.glob("*") if (p / "session.mcap").exists()) if data.exists() else []
        if len(sessions) < max(counts):
            t0 = time.perf_counter()
            sessions = write_study(data, study)
            print(f"generated {len(sessions)} sessions in {time.perf_counter() - t0:.1f} s")
        size = sum((s / "session.mcap").stat().st_size for s in sessions[: max(counts)])
        print(f"study: {max(counts)} participants x 16 sets x 8 tasks, poses at {args.rate:g} Hz, "
              f"MCAP {size / 1e6:.1f} MB; sets analysed: {args.sets}; repeats: {args.repeats}")  # fmt: skip
        print(f"{'N':>3} {'records':>9} {'read s (median [min-max])':>27} {'analyze s':>22} {'ratio':>6} "
              f"{'peak RSS MB':>11} {'+RSS MB':>8} {'read RSS MB':>11}")  # fmt: skip
        for n in counts:
            chosen = sessions[:n]
            reads, runs = [], []
            for _ in range(args.repeats):
                reads.append(measure("read", chosen, args.sets, Path(tmp) / "out"))
                runs.append(measure("analyze", chosen, args.sets, Path(tmp) / "out"))
            r_s = [r["s"] for r in reads]
            a_s = [r["s"] for r in runs]
            ratio = statistics.median(a_s) / statistics.median(r_s)
            peak = statistics.median(r["peak_rss"] for r in runs) / 1e6
            extra = statistics.median(r["peak_rss"] - r["rss_before"] for r in runs) / 1e6
            read_peak = statistics.median(r["peak_rss"] for r in reads) / 1e6
            print(f"{n:>3} {reads[0]['n']:>9} {spread(r_s):>27} {spread(a_s):>22} {ratio:>6.2f} "
                  f"{peak:>11.0f} {extra:>8.0f} {read_peak:>11.0f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
