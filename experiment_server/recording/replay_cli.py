"""`comanip replay SESSION_OR_MCAP [-o OUT.rrd]`: rebuild the rerun recording from the MCAP."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", type=Path, help="a session folder or its session.mcap")
    parser.add_argument("-o", "--output", type=Path, help="write the .rrd here instead of opening the viewer")
    parser.add_argument("--rate", type=float, default=50.0, help="3D/plot rate in the viewer, Hz (MCAP keeps all)")


def run(args: argparse.Namespace) -> int:
    from experiment_server.recording.replay import mcap_to_rrd, resolve_mcap

    try:
        mcap_path = resolve_mcap(args.source)
    except FileNotFoundError as exc:
        print(f"comanip replay: {exc}", file=sys.stderr)
        return 2
    if args.output is not None:
        n = mcap_to_rrd(mcap_path, args.output, rate_hz=args.rate)
        from experiment_server.sessions import record_recording_copy

        record_recording_copy(args.output, mcap_path)  # a withdrawal of the participant names this file
        print(f"replayed {n} messages from {mcap_path} into {args.output}")
        print(f"open it with: .venv/bin/rerun {args.output}")
        return 0
    n = mcap_to_rrd(mcap_path, None, live=True, rate_hz=args.rate)
    print(f"streamed {n} messages from {mcap_path} to the rerun viewer")
    return 0
