"""The real simulated robot for end-to-end tests and benchmarks: `comanip gateway --sim` as a process.

`GatewayProcess` starts the gateway exactly as a lab does (its own process, free loopback ports,
its simulated participant following the goals of the server's headset stream), optionally
``--speed N`` faster on the run's one simulated clock, and reads back what it did from its own
log: every operator command it judged (`commands`, in order) and every supervisor line. Nothing
here re-implements a rule of the gateway; the supervisor that judges is gateway/supervisor.py.

Like a lab whose PC runs other programs (docs/running-a-study.md), the gateway and the server
of a run are started with `--realtime` (`realtime=False`, or COMANIP_TEST_REALTIME=0, does not):
a test machine is busy too. Where the system refuses SCHED_FIFO both say so and run as before.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = ["GatewayCommand", "GatewayProcess", "free_port"]

ROOT = Path(__file__).resolve().parents[2]
REALTIME = os.environ.get("COMANIP_TEST_REALTIME", "1") != "0"
_COMMAND = re.compile(r" comanip\.gateway\.loop INFO command (?P<name>\w+)(?: \((?P<why>.*?)\))?: "
                      r"(?P<verdict>ok|refused)(?: - (?P<reason>.*))?$")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class GatewayCommand:
    """One operator command as the gateway logged its verdict."""

    name: str
    ok: bool
    reason: str


class GatewayProcess:
    """`comanip gateway --sim [--speed N]` on free loopback ports, following `goal_port`'s task_goal."""

    def __init__(self, goal_port: int, log: Path, *, speed: float = 1.0, seed: int = 0,
                 extra: tuple[str, ...] = (), start_timeout_s: float = 120.0, realtime: bool = REALTIME) -> None:
        self.log = log
        self.speed = speed
        self.realtime = realtime
        self._argv = [sys.executable, "-m", "comanip", "gateway", "--sim", "--command-port", "0", "--state-port",
                      "0", "--goal-from", f"tcp://127.0.0.1:{goal_port}", "--speed", f"{speed:g}", "--seed", str(seed),
                      "--log-level", "INFO", *(["--realtime"] if realtime else []), *extra]
        self._start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen[str] | None = None
        self.command_port = self.state_port = 0
        self.start()

    def start(self) -> None:
        """Start (or restart) the process; returns once it has printed its ports."""
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "TELEMETRY_ENABLED": "false"}
        with self.log.open("a", encoding="utf-8") as err:
            self.proc = subprocess.Popen(self._argv, cwd=ROOT, env=env, text=True, stdout=subprocess.PIPE, stderr=err)
        assert self.proc.stdout is not None
        end = time.monotonic() + self._start_timeout_s
        line = ""
        while time.monotonic() < end and not line.startswith("gateway: command"):
            line = self.proc.stdout.readline()
            if not line and self.proc.poll() is not None:
                raise RuntimeError(f"the gateway exited ({self.proc.returncode}) at start: {self.tail()}")
        ports = [int(w.rsplit(":", 1)[1]) for w in line.split() if w.startswith("tcp://")]
        if len(ports) != 2:
            raise RuntimeError(f"the gateway did not say its ports: {line!r}; {self.tail()}")
        self.command_port, self.state_port = ports

    def serve_args(self) -> list[str]:
        """What `comanip serve` needs to run beside this gateway: its ports, the clock, --realtime."""
        return ["--gateway-command-port", str(self.command_port), "--gateway-state-port", str(self.state_port),
                "--speed", f"{self.speed:g}", *(["--realtime"] if self.realtime else [])]

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def kill(self) -> None:
        """SIGKILL, as a crash: no goodbye, the base stops by the ODrive watchdogs (simulated)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=30)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc is not None and self.proc.stdout is not None:
            self.proc.stdout.close()

    def lines(self) -> list[str]:
        return self.log.read_text(encoding="utf-8", errors="replace").splitlines() if self.log.exists() else []

    @property
    def commands(self) -> list[GatewayCommand]:
        """Every operator command the gateway judged, in order, from its log."""
        out = []
        for line in self.lines():
            m = _COMMAND.search(line)
            if m:
                out.append(GatewayCommand(m["name"], m["verdict"] == "ok", m["reason"] or ""))
        return out

    def stops(self) -> list[str]:
        """The supervisor's ESTOP lines (transitions and changed reasons), in order."""
        return [line for line in self.lines() if " supervisor " in line and "ESTOP" in line and " WARNING " in line]

    def tail(self, n: int = 3000) -> str:
        return "\n".join(self.lines())[-n:]
