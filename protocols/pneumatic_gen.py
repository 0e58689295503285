"""Generate ``protocols/pneumatic_mavlink.py`` from ``protocols/pneumatic.xml`` with pymavlink's mavgen.

Run ``python -m protocols.pneumatic_gen`` after changing the XML and commit both
files; ``tests/test_pneumatic_link.py`` regenerates into a temporary folder and
fails if the committed module differs (also after a pymavlink upgrade that changes
the generator's output). Kept apart from ``protocols.pneumatic`` so it runs even
when the generated module is missing or broken.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import tempfile
from pathlib import Path

DIALECT_XML = Path(__file__).with_name("pneumatic.xml")
GENERATED = Path(__file__).with_name("pneumatic_mavlink.py")
HEADER = (
    "# Generated from protocols/pneumatic.xml by `python -m protocols.pneumatic_gen`\n"
    "# (pymavlink mavgen, Python3, MAVLink 2). Generated - do not edit: change the XML and regenerate.\n"
)


def render(xml: Path = DIALECT_XML) -> str:
    """The module text mavgen produces for ``xml`` (schema-validated), with our header."""
    from pymavlink.generator import mavgen, mavparse

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / GENERATED.name
        opts = mavgen.Opts(output=str(out), wire_protocol=mavparse.PROTOCOL_2_0, language="Python3", validate=True)
        with contextlib.redirect_stdout(io.StringIO()) as log, contextlib.redirect_stderr(log):
            ok = mavgen.mavgen(opts, [str(xml)])
        if ok is False or not out.exists():
            raise RuntimeError(f"mavgen failed on {xml}:\n{log.getvalue()}")
        return HEADER + out.read_text(encoding="utf-8")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m protocols.pneumatic_gen", description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=GENERATED)
    args = parser.parse_args(argv)
    args.output.write_text(render(), encoding="utf-8")
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
