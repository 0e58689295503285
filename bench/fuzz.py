"""Fuzz the four listening sockets with ~100k hostile frames and report what they did.

    .venv/bin/python bench/fuzz.py [--per-kind 2500] [--seed 14] [--json]

The headset link's request ROUTER and stream XPUB and the gateway's command ROUTER and state PUB,
bound on loopback by the real classes in this process (comanip/fuzzing.py), each get --per-kind
frames of every kind (random bytes, truncated JSON, huge frames, wrong types, non-finite numbers,
deep nesting, valid envelope with an invalid payload, wrong version, wrong number of parts, unknown
types; and a tenth as many raw TCP connections that never speak ZMTP). Then a legitimate headset
and a legitimate experiment server must still be welcomed and answered and get their streams.

Prints frames sent, crashes (exceptions raised while a socket was served), WARNING+ log lines
written by every comanip logger (the goal: at most 1,000 in all), RSS growth of the process over
the flood, the rejections each ROUTER counted per reason, and whether the legitimate peers were served.
Exit status 0 if there was no crash, both peers were served and the log stayed within 1,000 lines.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from comanip import fuzzing  # noqa: E402

LOG_LINE_GOAL = 1_000


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--per-kind", type=int, default=2_500, help="frames of each kind per socket (default 2500: ~100k)")
    ap.add_argument("--seed", type=int, default=14)
    ap.add_argument("--warmup", type=int, default=300,
                    help="frames of each kind per socket sent first, outside the report (default 300), so the RSS "
                         "growth is what the flood kept")
    ap.add_argument("--json", action="store_true", help="print the report as JSON only")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, stream=open("/dev/null", "w"))  # counted, not shown
    report = fuzzing.run(args.per_kind, seed=args.seed, warmup=args.warmup, progress=None if args.json else print)
    d = report.to_dict()
    if args.json:
        print(json.dumps(d, indent=1))
    else:
        print(f"frames sent: {d['frames']:,} ({', '.join(f'{k} {v:,}' for k, v in d['frames_per_socket'].items())})")
        print(f"crashes: {d['crashes']}" + (f" {d['crash_messages']}" if d["crashes"] else ""))
        print(f"log lines (WARNING and above, all comanip loggers): {d['log_lines']:,} (goal <= {LOG_LINE_GOAL:,})")
        print(f"RSS growth over the flood (after a warm-up of {args.warmup} frames of each kind per socket): "
              f"{d['rss_growth_mb']} MB")
        for sock, reasons in d["rejected"].items():
            print(f"{sock} rejected: {sum(reasons.values()):,} {json.dumps(reasons, sort_keys=True)}")
        print(f"legitimate peers served afterwards: {d['legitimate_peers_served']}")
        print(f"elapsed: {d['elapsed_s']} s")
    ok = not report.crashes and all(report.legitimate.values()) and report.log_lines <= LOG_LINE_GOAL
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
