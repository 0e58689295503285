"""The Unity package's protocol layer carries a whole session against the real server.

A headless C# headset (unity_bridge/unity/Tests/Headless~: HeadsetLink, HeadsetView, the codec and
AlignmentCollector of Runtime/Protocol on the package's transport interface, implemented over
Debian's libzmq5 through a small P/Invoke wrapper) is built with mono and run as its own process
against `comanip serve` (automatic operator script) and `comanip gateway --sim`, for a 1-set session
of the paper's procedure. The server is SIGKILLed in the middle of the set and started again; the
headset must notice, say hello again and carry on. The session's own records must show what the
headset did: both surveys and the TLX answered from the headset, the alignment it sent, its
clock-offset estimates, and a connection to each of the two server processes.

Skipped, saying why, where mono (mcs) or libzmq.so.5 is missing (.ci/run installs both).
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from experiment_server.demo import demo_study
from experiment_server.testing.stack import GatewayProcess, free_port

ROOT = Path(__file__).resolve().parents[1]
HEADLESS = ROOT / "unity_bridge" / "unity" / "Tests" / "Headless~"
PAPER = ROOT / "studies" / "paper.yaml"
AUTO = ROOT / "experiment_server" / "testing" / "auto_operator.yaml"
SPEED = float(os.environ.get("COMANIP_TEST_SPEED", "2"))  # as the other end-to-end sessions
DEADLINE_S = 900.0  # generous: a shared machine; nothing here is a timing assertion
CLIENT_ID = "headset-unity"


def _missing() -> str | None:
    for tool in ("mcs", "mono"):
        if shutil.which(tool) is None:
            return f"{tool} is not installed (apt-get install mono-mcs libnewtonsoft-json-cil-dev; .ci/run does)"
    try:
        ctypes.CDLL("libzmq.so.5")
    except OSError:
        return "libzmq.so.5 is not installed (apt-get install libzmq5; .ci/run does)"
    return None


pytestmark = pytest.mark.skipif(_missing() is not None, reason=f"C# headless headset SKIPPED: {_missing()}")


def comanip(*args: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "comanip", *map(str, args)], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)


def db_rows(data: Path, sql: str, *params: object) -> list[tuple]:
    con = sqlite3.connect(f"file:{data / 'study.db'}?mode=ro", uri=True, timeout=10)
    try:
        return con.execute(sql, params).fetchall()
    finally:
        con.close()


def wait_for(cond: Callable[[], bool], what: str, *alive: subprocess.Popen) -> None:
    end = time.monotonic() + DEADLINE_S
    while time.monotonic() < end:
        for proc in alive:
            if proc.poll() is not None:
                raise AssertionError(f"{proc.args[:4]} exited ({proc.returncode}) before {what}")
        try:
            if cond():
                return
        except sqlite3.OperationalError:
            pass  # the database is busy or not made yet
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture()
def started():
    procs: list[subprocess.Popen] = []
    yield procs
    for proc in reversed(procs):
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)


@pytest.mark.timeout(2 * DEADLINE_S + 300)
def test_the_csharp_headset_runs_a_whole_session_through_a_server_restart(tmp_path: Path, started) -> None:
    build = tmp_path / "build"
    made = subprocess.run([str(HEADLESS / "build.sh"), str(build)], capture_output=True, text=True, timeout=600)
    assert made.returncode == 0, made.stdout + made.stderr

    data = tmp_path / "data"
    study = demo_study(PAPER, 1, tmp_path / "one-set.yaml")
    p = comanip("participant", "new", "--study", study, "--data", data)
    assert p.returncode == 0, p.stderr
    pid = p.stdout.split()[0]
    p = comanip("session", "new", "--study", study, "--data", data, "--participant", pid, "--time-scale", "0.2")
    assert p.returncode == 0, p.stderr
    sid = p.stdout.strip()

    stream_port, request_port = free_port(), free_port()
    gateway = GatewayProcess(stream_port, tmp_path / "gateway.log", speed=SPEED)
    try:
        headset_log = open(tmp_path / "headset.log", "w", encoding="utf-8")  # noqa: SIM115 - closed below
        headset = subprocess.Popen(["mono", str(build / "HeadlessHeadset.exe"), "--stream-port", str(stream_port),
                                    "--request-port", str(request_port), "--client-id", CLIENT_ID,
                                    "--speed", f"{SPEED:g}", "--timeout-s", str(DEADLINE_S)],
                                   stdout=headset_log, stderr=subprocess.STDOUT, cwd=build)
        started.append(headset)
        serve_log = tmp_path / "serve.log"

        def serve() -> subprocess.Popen:
            out = open(serve_log, "a", encoding="utf-8")  # noqa: SIM115 - closed with the process
            proc = subprocess.Popen([sys.executable, "-m", "comanip", "serve", "--session", sid, "--data", str(data),
                                     "--script", str(AUTO), "--headset-stream-port", str(stream_port),
                                     "--headset-request-port", str(request_port), *gateway.serve_args()],
                                    stdout=out, stderr=subprocess.STDOUT, cwd=ROOT,
                                    env={**os.environ, "PYTHONUNBUFFERED": "1", "TELEMETRY_ENABLED": "false"})
            started.append(proc)
            return proc

        first = serve()

        def tasks_done() -> int:
            return db_rows(data, "SELECT COUNT(*) FROM trials WHERE session_id = ? AND status = 'completed'", sid)[0][0]

        wait_for(lambda: tasks_done() >= 3, "three tasks done with the C# headset", first, headset)
        first.send_signal(signal.SIGKILL)  # a crash, mid-set: no goodbye to anyone
        first.wait(timeout=30)
        second = serve()
        try:
            code = second.wait(timeout=DEADLINE_S)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"the restarted server did not finish: {serve_log.read_text()[-3000:]}") from None
        assert code == 0, serve_log.read_text()[-3000:]
        headset_code = headset.wait(timeout=120)
        headset_log.close()
        said = (tmp_path / "headset.log").read_text(encoding="utf-8")
        assert headset_code == 0, said[-4000:]
    finally:
        gateway.stop()

    # What the headset printed: it was welcomed by both server processes, kept its own clock
    # estimate and saw the server's, answered three prompts, aligned, and left with an acked goodbye.
    lines = [ln.removeprefix("headless: ") for ln in said.splitlines()]
    assert sum(ln.startswith("connected: ") for ln in lines) >= 2, said[-4000:]
    assert any(ln.startswith("disconnected: ") for ln in lines)  # it noticed the crash
    assert any(ln.startswith("clock: server - headset = ") for ln in lines)
    assert any(ln.startswith("server's estimate: ") for ln in lines)
    assert any(ln.startswith("alignment accepted") for ln in lines)
    done = next(ln for ln in lines if ln.startswith("done: "))
    assert done.startswith("done: goodbye acked") and "answers refused 0" in done and "rejected 0" in done, done

    # What the session recorded.
    status, state = db_rows(data, "SELECT status, state FROM sessions WHERE session_id = ?", sid)[0]
    assert (status, state) == ("completed", "ended")
    assert tasks_done() == 8
    sources = dict(db_rows(data, "SELECT questionnaire, MIN(source) FROM survey_answers WHERE session_id = ? "
                                 "GROUP BY questionnaire", sid))
    assert sources == {"pre": "headset", "post": "headset"}
    assert db_rows(data, "SELECT COUNT(*) FROM tlx WHERE session_id = ?", sid)[0][0] == 1
    events = [e for (e,) in db_rows(data, "SELECT event FROM events WHERE session_id = ?", sid)]
    assert events.count("headset_connected") >= 2 and "restarted" in events
    assert (data / "sessions" / sid / "alignment.json").exists()
    assert CLIENT_ID in _recorded_clock_peers(data / "sessions" / sid)  # the server's estimates of its clock


def _recorded_clock_peers(folder: Path) -> set[str]:
    """Peers of the clock_offset messages in the session's recordings (one per server process)."""
    from mcap.reader import make_reader

    peers: set[str] = set()
    for path in sorted(folder.glob("*.mcap")):
        with path.open("rb") as f:
            try:
                for _, _, message in make_reader(f).iter_messages(topics=["/clock_offset"]):
                    peers.add(json.loads(message.data)["payload"]["peer"])
            except Exception:  # noqa: BLE001 - the killed process's file ends mid-chunk; what was read counts
                continue
    return peers
