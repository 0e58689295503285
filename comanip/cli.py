"""The `comanip` command.

Each subcommand lives in the room that owns it, as a module exposing
``configure(parser)`` and ``run(args) -> int``. Modules are imported only when
their subcommand runs, so `comanip tasksets count` does not pay for importing
rerun or ZeroMQ (the same lazy table python-can uses for its back ends).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import NoReturn

# name -> (module, one-line help). Keep sorted by the order a lab meets them.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("experiment_server.demo", "run a whole simulated study session (server, simulated gateway, headset simulator)"),
    "tasksets": ("task_sets.cli", "enumerate, count, rank, sample and plan the valid task sets"),
    "keys": ("protocols.keys_cli", "write a CURVE key pair for the server or a headset"),
    "headset-sim": ("unity_bridge.headset_sim", "a simulated headset that connects exactly as the Unity app does"),
    "participant": ("experiment_server.cli", "make, list and withdraw pseudonymous participants"),
    "session": ("experiment_server.cli", "make, resume and list study sessions"),
    "gateway": ("gateway.cli", "run the robot gateway (control loop, supervisor, command port); --sim for the simulated robot"),
    "serve": ("experiment_server.cli", "run a study session: the experiment server with its operator console"),
    "export": ("experiment_server.cli", "write the study database as tidy CSV tables"),
    "replay": ("experiment_server.recording.replay_cli", "show recorded sessions in the rerun viewer (web viewer where none can start), or write one's .rrd"),
    "recover": ("experiment_server.recording.recover_cli", "salvage an MCAP file whose writer was killed"),
    "analyze": ("analysis.cli", "compute the paper's metrics, tables and figures from recorded sessions"),
    "simulate": ("comanip.simulate", "simulated participants through a study file on the co-simulation, as session folders"),
}


def _disable_analytics() -> None:
    """Third-party telemetry is off unless the user turns it on (rerun's viewer analytics are
    disabled by experiment_server.recording.rerun_cli before any viewer starts)."""
    os.environ.setdefault("TELEMETRY_ENABLED", "false")


def _top_help() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: comanip COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "Run `comanip COMMAND --help` for the options of one command."]
    return "\n".join(lines)


class _Parser(argparse.ArgumentParser):
    """argparse, but a bad option is one line on stderr and exit status 2 (no usage dump, never a
    traceback): what an operator reads at a console, and what a script can grep."""

    def error(self, message: str) -> "NoReturn":  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def main(argv: list[str] | None = None) -> int:
    _disable_analytics()
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_top_help())
        return 0
    if argv[0] == "--version":
        from comanip import __version__

        print(__version__)
        return 0
    name = argv[0]
    if name not in COMMANDS:
        print(f"comanip: unknown command {name!r}\n\n{_top_help()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    parser = _Parser(prog=f"comanip {name}", description=COMMANDS[name][1])
    module.configure(parser)
    args = parser.parse_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
