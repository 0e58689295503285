"""Write the shipped list of the paper's valid sets, ``task_sets/paper_valid_sets.csv``.

    python -m task_sets.generate            # rewrite the file from task_sets/paper.yaml
    python -m task_sets.generate --check    # exit 1 if the file differs from what the code makes

The file is generated, never edited by hand; tests regenerate it and compare it
byte for byte. Columns: rank, then task_1 .. task_n in the order performed.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from collections.abc import Iterator
from importlib import resources
from pathlib import Path

from task_sets.spec import TaskSpec, default_spec
from task_sets.valid_sets import enumerate_valid_sets

__all__ = ["PAPER_VALID_SETS", "csv_lines", "json_lines", "render_csv"]

PAPER_VALID_SETS = "paper_valid_sets.csv"


def csv_lines(spec: TaskSpec) -> Iterator[str]:
    """The CSV text line by line ('\\n' endings), header first, sets in rank order."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["rank"] + [f"task_{i + 1}" for i in range(len(spec.tasks))])
    yield buffer.getvalue()
    for r, task_set in enumerate(enumerate_valid_sets(spec)):
        buffer.seek(0)
        buffer.truncate()
        writer.writerow([r, *task_set])
        yield buffer.getvalue()


def json_lines(spec: TaskSpec) -> Iterator[str]:
    """A JSON array, one ``{"rank": r, "tasks": [...]}`` object per line."""
    yield "["
    for r, task_set in enumerate(enumerate_valid_sets(spec)):
        yield ("\n" if r == 0 else ",\n") + json.dumps({"rank": r, "tasks": list(task_set)})
    yield "\n]\n"


def render_csv(spec: TaskSpec) -> str:
    return "".join(csv_lines(spec))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m task_sets.generate", description=__doc__.split("\n")[0])
    parser.add_argument("--output", type=Path, default=None, help="file to write (default: the shipped CSV)")
    parser.add_argument("--check", action="store_true", help="compare instead of writing; exit 1 on a difference")
    args = parser.parse_args(argv)
    target = args.output or Path(str(resources.files("task_sets") / PAPER_VALID_SETS))
    content = render_csv(default_spec()).encode("utf-8")
    if args.check:
        current = target.read_bytes() if target.exists() else b""
        if current != content:
            print(f"{target} is out of date; run `python -m task_sets.generate`", file=sys.stderr)
            return 1
        print(f"{target} is up to date")
        return 0
    target.write_bytes(content)
    n_sets = content.count(b"\n") - 1
    print(f"wrote {target} ({n_sets} sets)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
