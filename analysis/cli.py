"""`comanip analyze SESSIONS... --out DIR`: the paper's metrics, tables and figures from recorded sessions."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from analysis.data import DataError
from analysis.report import START_TOLERANCE_M, AnalysisError, AnalysisOptions, analyze


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sessions", nargs="+", metavar="SESSION",
                        help="session folders, or folders with session folders anywhere below them")  # fmt: skip
    parser.add_argument("--out", required=True, type=Path, help="folder for tables/, figures/, report.md and report.html")
    parser.add_argument("--reference", type=Path, metavar="CSV",
                        help="trials of another study to compare against (columns: task, completion_time_s, "
                             "scaled_path_length)")  # fmt: skip
    parser.add_argument("--reference-label", default="reference", help="name of the reference group (default: reference)")
    parser.add_argument("--label", default="ours", help="name of our sessions in a reference comparison (default: ours)")
    parser.add_argument("--compare", nargs=2, metavar=("CONDITION_A", "CONDITION_B"),
                        help="compare two conditions of the sessions")  # fmt: skip
    parser.add_argument("--all-sets", action="store_true",
                        help="use every set, not only those the study marks for the analysis")  # fmt: skip
    parser.add_argument("--velocity-span", type=float, default=0.0, metavar="S",
                        help="smooth velocities as a symmetric difference over S seconds (default 0: none)")  # fmt: skip
    parser.add_argument("--start-tolerance", type=float, default=START_TOLERANCE_M, metavar="M",
                        help="flag trials whose CMO at go is further than M metres from the planned start "
                             f"(default {START_TOLERANCE_M:g}: the paper study's completion tolerance)")  # fmt: skip
    parser.add_argument("--xdf", type=Path, metavar="FILE",
                        help="an XDF file (LabRecorder) of the same sessions: cut each of its streams per trial "
                             "into tables/xdf_<stream>.csv beside trials.csv (docs/lab-integration.md)")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    if args.velocity_span < 0:
        print("comanip analyze: --velocity-span must be >= 0", file=sys.stderr)
        return 2
    if not args.start_tolerance > 0:
        print("comanip analyze: --start-tolerance must be > 0", file=sys.stderr)
        return 2
    options = AnalysisOptions(
        all_sets=args.all_sets,
        reference=args.reference,
        reference_label=args.reference_label,
        ours_label=args.label,
        compare=tuple(args.compare) if args.compare else None,
        velocity_span_s=args.velocity_span,
        start_tolerance_m=args.start_tolerance,
    )
    try:
        result = analyze(args.sessions, args.out, options)
    except (AnalysisError, DataError) as exc:
        print(f"comanip analyze: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"comanip analyze: cannot write {exc.filename or args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    for line in result.problems:
        print(f"skipped/partial: {line}", file=sys.stderr)
    written = list(result.written)
    if args.xdf is not None:
        from analysis.data import find_sessions
        from analysis.xdf import XdfError, cut_xdf

        try:
            written += cut_xdf(args.xdf, find_sessions(args.sessions)[0], Path(args.out) / "tables")
        except (XdfError, OSError) as exc:
            print(f"comanip analyze: --xdf: {exc}", file=sys.stderr)
            return 2
    for path in written:
        print(f"wrote {path}")
    print(f"analysed {result.sessions_used} session(s); report: {Path(args.out) / 'report.html'}")
    return 0
