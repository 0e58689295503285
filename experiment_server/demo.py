"""`comanip demo`: one simulated participant through the paper's procedure, on real sockets.

Three processes on loopback, started exactly as a lab would start them: the gateway on the
simulated robot (`comanip gateway --sim`, whose simulated participant follows the goals the
server streams), the experiment server (`comanip serve`, driven by the automatic operator
script), and the headset simulator (`comanip headset-sim`, which answers the surveys and the
TLX). The demo watches the server's headset stream like any headset would to show progress,
then analyses the session and says where everything is.

`--speed N` runs all three processes on one simulated clock N times faster than real time
(protocols/timebase.py): every wait, rate, deadman and watchdog scales alike, so
`--sets 16 --speed 10` is the full 16 x 8 paper session through the real gateway in a few minutes.
At `--speed 1` (real time) the procedure runs at its real pace (5 s pauses, ~5-7 s tasks).
Familiarization is ended by the script after a moment.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from importlib import resources
from pathlib import Path
from typing import IO

import yaml
import zmq

from protocols.codec import Inbox
from protocols.timebase import parse_speed

REPO_STUDY = Path(__file__).resolve().parents[1] / "studies" / "paper.yaml"
OPERATOR_SCRIPT = "auto_operator.yaml"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("demo-output"),
                        help="folder for the demo's data directory and analysis (default: ./demo-output)")
    parser.add_argument("--sets", type=int, default=2, help="sets to run (default 2; 16 = the full session)")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="N times faster than real time, every process on one simulated clock (default 1)")
    parser.add_argument("--study", type=Path, default=REPO_STUDY, help="study file (default: studies/paper.yaml)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the simulated participant and its answers")
    parser.add_argument("--live", action="store_true", help="also stream the recording to a rerun viewer")
    parser.add_argument("--lsl", action="store_true", help="the server's Lab Streaming Layer outlets (serve --lsl)")
    parser.add_argument("--foxglove", type=int, nargs="?", const=8765, metavar="PORT",
                        help="the server's live Foxglove WebSocket on 127.0.0.1:PORT (serve --foxglove)")
    parser.add_argument("--realtime", action="store_true",
                        help="run the gateway and the server with --realtime (SCHED_FIFO where the system grants it)")
    parser.add_argument("--keep", action="store_true", help="keep an existing --out folder (default: start afresh)")
    parser.add_argument("--headset", choices=("sim", "external"), default="sim",
                        help="sim: the bundled headset simulator answers; external: print the headset link's two "
                             "addresses and wait for your own headset app to say hello (default: sim)")


def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def demo_study(study: Path, sets: int, dst: Path) -> Path:
    """The study file with `sets` sets (the first ones of its condition order)."""
    doc = yaml.safe_load(study.read_text(encoding="utf-8"))
    total = int(doc["sets_per_participant"])
    if not 1 <= sets <= total:
        raise ValueError(f"--sets must be between 1 and {total}")
    doc["sets_per_participant"] = sets
    order = doc.get("condition_order", {})
    if isinstance(order.get("sets"), list):
        order["sets"] = order["sets"][:sets]
    dst.write_text("# Written by `comanip demo` from " + study.name + f": the first {sets} of its {total} sets.\n"
                   + yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    return dst


def _comanip(*args: str) -> list[str]:
    return [sys.executable, "-m", "comanip", *args]


def _pump(prefix: str, stream: IO[str], sink: list[str], show: bool, keep: IO[str]) -> None:
    for line in stream:
        sink.append(line)
        keep.write(line)
        keep.flush()
        if show:
            print(f"  {prefix} {line.rstrip()}", flush=True)


class Progress:
    """Watches the server's headset stream (session_state, task_goal) and prints each change."""

    def __init__(self, port: int) -> None:
        self.ctx = zmq.Context.instance()
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.LINGER, 0)
        for topic in (b"session_state", b"task_goal", b"clock_offset"):
            self.sub.setsockopt(zmq.SUBSCRIBE, topic)
        self.sub.connect(f"tcp://127.0.0.1:{port}")
        self.inbox = Inbox("demo.progress")
        self.last: tuple | None = None
        self.ended = False
        self.headsets: list[str] = []  # peers whose clock the server synced: headsets it welcomed
        self.t0 = time.monotonic()

    def poll(self, timeout_ms: int = 200) -> None:
        if not self.sub.poll(timeout_ms):
            return
        while True:
            try:
                frames = self.sub.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            msg = self.inbox.accept(frames[-1], "server")
            if msg is not None and msg.type == "clock_offset" and msg.payload["peer"] not in ("gateway", *self.headsets):
                self.headsets.append(msg.payload["peer"])
            if msg is None or msg.type != "session_state":
                continue
            p = msg.payload
            key = (p["state"], p["set_index"], p["task_index"], p["paused"])
            if key != self.last:
                self.last = key
                where = ""
                if p["set_index"] is not None:
                    where = f" set {p['set_index'] + 1}/{p['n_sets']}"
                    if p["task_index"] is not None:
                        where += f" task {p['task_index'] + 1}/{p['n_tasks']}"
                print(f"[{time.monotonic() - self.t0:6.1f} s] {p['state']}{where}{' (paused)' if p['paused'] else ''}",
                      flush=True)
            self.ended = p["state"] == "ended"

    def close(self) -> None:
        self.sub.close(0)


def _stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 15.0) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def run(args: argparse.Namespace) -> int:
    t_start = time.monotonic()
    out: Path = args.out.resolve()
    if out.exists() and not args.keep:
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    data = out / "data"
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    try:
        speed = parse_speed(args.speed)
        study = demo_study(args.study, args.sets, out / "demo-study.yaml")
    except (OSError, ValueError, yaml.YAMLError) as exc:
        print(f"comanip demo: {exc}", file=sys.stderr)
        return 2
    script = resources.files("experiment_server.testing").joinpath(OPERATOR_SCRIPT)
    stream_port, request_port, command_port, state_port = _free_ports(4)
    env = dict(os.environ, TELEMETRY_ENABLED="false", PYTHONUNBUFFERED="1")

    made = subprocess.run(_comanip("participant", "new", "--study", str(study), "--data", str(data)),
                          capture_output=True, text=True, env=env)
    if made.returncode != 0:
        print(made.stderr, file=sys.stderr)
        return 2
    participant = made.stdout.split()[0]
    pace = "real-time pace" if speed == 1.0 else f"{speed:g}x real time on one simulated clock"
    print(f"comanip demo: participant {participant}, {args.sets} set(s) of 8 tasks, {pace}")
    print(f"  gateway (simulated robot)  command :{command_port}  state :{state_port}")
    print(f"  experiment server          headset stream :{stream_port}  requests :{request_port}")

    procs: dict[str, subprocess.Popen] = {}
    captured: dict[str, list[str]] = {}
    threads = []

    def start(name: str, argv: list[str], show: bool = False) -> None:
        log = open(logs / f"{name}.log", "w", encoding="utf-8")
        p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=log, text=True, env=env)
        procs[name] = p
        captured[name] = []
        console = open(logs / f"{name}.stdout.log", "w", encoding="utf-8")  # what its console printed
        t = threading.Thread(target=_pump, args=(name, p.stdout, captured[name], show, console), daemon=True)
        t.start()
        threads.append((t, log, console))

    start("gateway", _comanip("gateway", "--sim", "--command-port", str(command_port), "--state-port", str(state_port),
                              "--goal-from", f"tcp://127.0.0.1:{stream_port}", "--seed", str(args.seed),
                              "--speed", f"{speed:g}", *(["--realtime"] if args.realtime else [])))
    serve_argv = ["serve", "--study", str(study), "--participant", participant, "--data", str(data), "--speed", f"{speed:g}",
                  "--script", str(script), "--headset-stream-port", str(stream_port),
                  "--headset-request-port", str(request_port), "--gateway-command-port", str(command_port),
                  "--gateway-state-port", str(state_port)]
    if args.live:
        serve_argv.append("--live")
    if args.lsl:
        serve_argv.append("--lsl")
    if args.foxglove is not None:
        serve_argv += ["--foxglove", str(args.foxglove)]
    if args.realtime:
        serve_argv.append("--realtime")
    start("server", _comanip(*serve_argv))
    external = args.headset == "external"
    if external:  # an app developer's build joins; the session waits at its first prompt until it answers
        print(f"headset stream: tcp://127.0.0.1:{stream_port}")
        print(f"headset requests: tcp://127.0.0.1:{request_port}", flush=True)
        print("comanip demo: waiting for a headset to say hello (docs/protocol.md, 'Writing a headset client')",
              flush=True)
    else:
        start("headset", _comanip("headset-sim", "--connect", f"127.0.0.1:{stream_port}", "--request-port",
                                  str(request_port), "--seed", str(args.seed), "--until-ended", "--speed", f"{speed:g}"))
    progress = Progress(stream_port)
    code = 0
    greeted = not external
    try:
        while procs["server"].poll() is None:
            progress.poll()
            if not greeted:
                if progress.headsets:
                    greeted = True
                    print(f"comanip demo: {progress.headsets[0]} said hello and answers clock pings; the session runs",
                          flush=True)
            for name in ("gateway", "headset"):
                if name not in procs:
                    continue
                if procs[name].poll() is not None and not progress.ended:
                    print(f"comanip demo: the {name} process stopped early (exit {procs[name].returncode}); "
                          f"see {logs / (name + '.log')}", file=sys.stderr)
                    code = 1
                    raise StopIteration
        code = procs["server"].returncode or code
    except StopIteration:
        pass
    except KeyboardInterrupt:
        code = 130
    finally:
        progress.close()
        _stop(procs["server"])
        if "headset" in procs:
            _stop(procs["headset"])
        _stop(procs["gateway"], signal.SIGINT)
        for t, *files in threads:
            t.join(timeout=5)
            for f in files:
                f.close()
    sessions = sorted(p for p in (data / "sessions").glob("*") if p.is_dir()) if (data / "sessions").is_dir() else []
    if code != 0 or not sessions:
        print(f"comanip demo: the session did not finish (exit {code}); logs in {logs}", file=sys.stderr)
        return code or 1
    folder = sessions[-1]
    analysis_out = out / "analysis"
    analyzed = subprocess.run(_comanip("analyze", str(folder), "--out", str(analysis_out)), capture_output=True,
                              text=True, env=env)
    (logs / "analyze.log").write_text(analyzed.stdout + analyzed.stderr, encoding="utf-8")
    elapsed = time.monotonic() - t_start
    print()
    print(f"comanip demo: done in {elapsed:.0f} s.")
    print(f"  session folder : {folder}")
    for name in ("session.mcap", "session.rrd", "plan.json", "manifest.json", "tables"):
        print(f"                   {name}{'' if (folder / name).exists() else '  (missing!)'}")
    if analyzed.returncode == 0:
        print(f"  analysis       : {analysis_out / 'report.html'} (and report.md, tables/, figures/)")
    else:
        print(f"  analysis failed: see {logs / 'analyze.log'}")
    from experiment_server.recording.replay import shown  # noqa: PLC0415 - only once the session is over

    command = Path(sys.executable).with_name("comanip")
    print(f"  open it        : {shown(command)} replay {shown(folder)}")
    print(f"  or in Foxglove : drop {shown(folder / 'session.mcap')} into the app "
          f"(layout: {shown(Path(__file__).resolve().parents[1] / 'docs' / 'foxglove-layout.json')})")
    return 0
