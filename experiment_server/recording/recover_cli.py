"""`comanip recover FILE.mcap [-o OUT.mcap]`: salvage an MCAP whose writer was killed."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", type=Path, help="the damaged .mcap")
    parser.add_argument("-o", "--output", type=Path, help="where to write the repaired file (default: NAME.recovered.mcap)")


def run(args: argparse.Namespace) -> int:
    from experiment_server.recording.recover import recover

    if not args.source.is_file():
        print(f"comanip recover: no such file {args.source}", file=sys.stderr)
        return 2
    out = args.output or args.source.with_suffix(".recovered.mcap")
    try:
        report = recover(args.source, out)
    except ValueError as exc:
        print(f"comanip recover: {exc}", file=sys.stderr)
        return 2
    print(f"kept {report.messages} messages on {report.channels} channels from {args.source}")
    print(f"scan ended at: {report.stopped_at}")
    print(f"wrote {out}")
    from experiment_server.sessions import record_recording_copy

    record_recording_copy(out, args.source)  # outside the session folder: a withdrawal names this file
    return 0 if report.messages else 1
