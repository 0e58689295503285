"""`comanip replay`: real sessions recorded by SessionRecorder, shown by real rerun processes on
loopback, and read back from their gRPC servers with rerun's own CLI (`rerun --save`).

Without a display the web viewer is served; the native viewer is tried under Xvfb where Xvfb is
installed. Each check compares what the viewer holds with the session's MCAP.
"""

from __future__ import annotations

import json
import os
import queue
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import sys
import threading
import time
import urllib.request
import warnings
from pathlib import Path

import pytest
import rerun.chunk as rc
from mcap.reader import make_reader

from experiment_server.recording import SessionRecorder
from experiment_server.recording.replay import (mcap_to_rrd, prepare, resolve_source, rrd_problem,
                                                unique_recording_ids)
from experiment_server.recording.rerun_cli import free_port, rerun_binary
from experiment_server.sessions import SessionLock
from protocols.codec import Encoder
from protocols.poses import pose_in_frame
from protocols.schema import message_types

ROOT = Path(__file__).resolve().parents[1]
STATE_NS = 20_000_000  # gateway states 20 ms apart: at the 50 Hz view rate every one is a pose in rerun
LOOPBACK = "127.0.0.1"
READ_BACK_DEADLINE_S = 180.0  # only a bound on a hung rerun: the wait ends as soon as everything arrived


def _example(name: str) -> dict:
    return json.loads(json.dumps(message_types()[name].examples[0]))


def record_folder(folder: Path, session_id: str, participant_id: str, n_states: int) -> Path:
    """A session folder as `comanip serve` leaves it: session.mcap, session.rrd, manifest.json."""
    rec = SessionRecorder(folder, session_id=session_id, strict=True)
    enc = Encoder()
    t0 = rec.session_start_ns
    for i in range(n_states):
        t = t0 + i * STATE_NS
        if i % 50 == 0:
            goal = _example("task_goal")
            goal["task_index"] = i // 50
            rec.record("stream", enc.message("task_goal", goal), log_time_ns=t)
            rec.record("session", enc.message("session_event", _example("session_event")), log_time_ns=t)
        state = _example("gateway_state")
        state["tick"] = i
        state["cmo_pose"] = pose_in_frame(i * 0.002, 0.0, 0.9, t_ns=t)
        rec.record("gateway", enc.message("gateway_state", state), direction="in", log_time_ns=t)
    rec.close()
    (folder / "manifest.json").write_text(json.dumps({"session_id": session_id, "participant_id": participant_id}),
                                          encoding="utf-8")
    return folder


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    data = tmp_path_factory.mktemp("data") / "sessions"
    return [record_folder(data / "S-20260301-001", "S-20260301-001", "P-AAAA11", 120),
            record_folder(data / "S-20260302-001", "S-20260302-001", "P-BBBB22", 90)]


def mcap_poses(folder: Path) -> int:
    """The gateway states (each with the CMO's and the base's pose) in the session's MCAP."""
    with open(folder / "session.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    return sum(n for cid, n in summary.statistics.channel_message_counts.items()
               if summary.channels[cid].topic == "/gateway/in/gateway_state")


def mcap_entities(folder: Path, tmp_path: Path) -> set[str]:
    """The entity paths of the recording the MCAP gives when rebuilt from it."""
    out = tmp_path / f"{folder.name}.from-mcap.rrd"
    mcap_to_rrd(folder / "session.mcap", out)
    return set(rc.RrdReader(str(out)).store().schema().entity_paths())


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["TELEMETRY_ENABLED"] = "false"
    env.update(extra)
    return env


class Replay:
    """`comanip replay ARGS` as a process, its stdout read line by line (by a thread, so that no
    line waits in a buffer), its stderr (and its rerun children's) into a file: a pipe nobody reads
    fills up under load and blocks the writer (the full suite once hung three tests at Ctrl-C)."""

    def __init__(self, args: list[str], env: dict[str, str], cwd: Path = ROOT) -> None:
        self._err = tempfile.TemporaryFile(mode="w+", encoding="utf-8")
        self.proc = subprocess.Popen([sys.executable, "-m", "comanip", "replay", *args], cwd=cwd, env=env,
                                     stdout=subprocess.PIPE, stderr=self._err, text=True, start_new_session=True)
        self.lines: list[str] = []
        self._queue: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self._queue.put(line.rstrip("\n"))
        self._queue.put(None)

    def until(self, pattern: str, timeout: float = 180.0) -> re.Match[str]:
        """Read stdout until a line matches `pattern` (the process ending first is a failure)."""
        deadline = time.monotonic() + timeout
        rx = re.compile(pattern)
        while time.monotonic() < deadline:
            try:
                line = self._queue.get(timeout=0.5)
            except queue.Empty:
                continue
            if line is None:
                break
            self.lines.append(line)
            m = rx.search(line)
            if m:
                return m
        raise AssertionError(f"no line matching {pattern!r}; stdout:\n" + "\n".join(self.lines)
                             + f"\nstderr:\n{self._stderr()}")

    def _stderr(self) -> str:
        self._err.seek(0)
        return self._err.read() + ("" if self.proc.poll() is not None else "\n(still running)")

    def interrupt(self) -> tuple[int, str]:
        """Ctrl-C, as a user would; returns the exit code and the rest of stdout."""
        self.proc.send_signal(signal.SIGINT)
        code = self.proc.wait(timeout=60)
        rest = []
        while (line := self._queue.get(timeout=30)) is not None:
            rest.append(line)
        self.lines += rest
        return code, "\n".join(rest)

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=30)


def _recordings(path: Path) -> dict[str, rc.ChunkStore] | None:
    """The recordings in a .rrd still being written (None while it cannot be read yet)."""
    if not path.exists() or path.stat().st_size == 0:
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # no footer yet: rerun warns, then scans the file
            reader = rc.RrdReader(str(path))
            return {e.recording_id: reader.stream(store=e).collect() for e in reader.recordings()}
    except (RuntimeError, ValueError, OSError):
        return None


def cmo_rows(store: rc.ChunkStore) -> int:
    rows = 0
    for line in store.summary().splitlines():
        m = re.match(r"^/world/cmo rows=(\d+) static=False", line)
        if m:
            rows += int(m[1])
    return rows


def recording_name(store: rc.ChunkStore) -> str | None:
    for chunk in store.stream():
        if chunk.entity_path == "/__properties":
            batch = chunk.to_record_batch()
            if "RecordingInfo:name" in batch.schema.names:
                return batch.column("RecordingInfo:name").to_pylist()[0][0]
    return None


def read_back(url: str, want_rows: dict[str, int], tmp_path: Path) -> dict[str, rc.ChunkStore]:
    """Everything the gRPC server at `url` holds, saved by rerun's CLI until every recording in
    `want_rows` has its number of CMO poses (bounded by READ_BACK_DEADLINE_S against a hang)."""
    out = tmp_path / "served.rrd"
    out.unlink(missing_ok=True)
    err = tempfile.TemporaryFile(mode="w+", encoding="utf-8")  # not a pipe: nobody reads it until the end
    saver = subprocess.Popen([rerun_binary(), "--bind", LOOPBACK, "--port", str(free_port()), "--save", str(out), url],
                             stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err, text=True,
                             env=_env(), start_new_session=True)
    try:
        deadline = time.monotonic() + READ_BACK_DEADLINE_S
        got: dict[str, rc.ChunkStore] = {}
        while True:
            got = _recordings(out) or {}
            if {rid: cmo_rows(s) for rid, s in got.items() if rid in want_rows} == want_rows:
                return got
            assert saver.poll() is None, f"rerun --save ended: {err.seek(0) or err.read()}"
            assert time.monotonic() < deadline, f"served: { {rid: cmo_rows(s) for rid, s in got.items()} }"
            time.sleep(0.5)
    finally:
        if saver.poll() is None:
            saver.send_signal(signal.SIGINT)
            try:
                saver.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(saver.pid, signal.SIGKILL)
                saver.wait(timeout=30)


def check_served(stores: dict[str, rc.ChunkStore], sessions: list[Path], tmp_path: Path) -> None:
    """One recording per session, named by session and participant, with the MCAP's entities and poses."""
    assert sorted(stores) == sorted(f.name for f in sessions)
    for folder in sessions:
        store = stores[folder.name]
        participant = json.loads((folder / "manifest.json").read_text())["participant_id"]
        assert recording_name(store) == f"{folder.name} · {participant}"
        assert set(store.schema().entity_paths()) - {"/__properties"} == mcap_entities(folder, tmp_path)
        assert cmo_rows(store) == mcap_poses(folder)


def _digest(folder: Path) -> tuple[int, bytes]:
    rrd = folder / "session.rrd"
    return rrd.stat().st_mtime_ns, rrd.read_bytes()


def test_without_a_display_the_web_viewer_serves_every_session(sessions: list[Path], tmp_path: Path) -> None:
    before = [_digest(f) for f in sessions]
    replay = Replay([*map(str, sessions), "--web-port", "0", "--grpc-port", "0"], _env())
    try:
        replay.until(r"no native viewer: there is no display here")
        page = replay.until(r"open in a browser: (http://127\.0\.0\.1:(\d+)/\?url=rerun%2Bhttp%3A%2F%2F"
                            r"127\.0\.0\.1%3A(\d+)%2Fproxy\S*)")
        url, web_port, grpc_port = page[1], int(page[2]), int(page[3])
        replay.until(r"press Ctrl-C to stop serving")
        with urllib.request.urlopen(url, timeout=30) as r:
            assert r.status == 200 and b"re_viewer" in r.read()
            csp = r.headers["Content-Security-Policy"]
        # the page may reach only itself and the recordings' server: not rerun's analytics endpoint
        assert csp.startswith(f"connect-src 'self' http://127.0.0.1:{grpc_port};")
        wasm = urllib.request.Request(f"http://127.0.0.1:{web_port}/re_viewer_bg.wasm", method="HEAD")
        with urllib.request.urlopen(wasm, timeout=30) as r:
            assert r.status == 200 and r.headers["Content-Type"] == "application/wasm"
        # the browser's gRPC-web calls from the page are allowed by the recordings' server (CORS)
        preflight = urllib.request.Request(f"http://127.0.0.1:{grpc_port}/", method="OPTIONS", headers={
            "Origin": f"http://127.0.0.1:{web_port}", "Access-Control-Request-Method": "POST"})
        with urllib.request.urlopen(preflight, timeout=30) as r:
            assert r.headers["Access-Control-Allow-Origin"] == f"http://127.0.0.1:{web_port}"
        stores = read_back(f"rerun+http://127.0.0.1:{grpc_port}/proxy",
                           {f.name: mcap_poses(f) for f in sessions}, tmp_path)
        check_served(stores, sessions, tmp_path)
        code, rest = replay.interrupt()
        assert code == 0 and "stopped serving" in rest
    finally:
        replay.kill()
    assert not any("rebuilding" in line for line in replay.lines)  # each session's own session.rrd ...
    assert [_digest(f) for f in sessions] == before  # ... shown as it is
    for port in (web_port, grpc_port):  # nothing left serving
        with pytest.raises(OSError):
            urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5)


def _xvfb() -> tuple[subprocess.Popen, str]:
    """An Xvfb server on a display number no other X server holds, once its socket is there."""
    number = next(n for n in range(90, 200) if not Path(f"/tmp/.X{n}-lock").exists()
                  and not Path(f"/tmp/.X11-unix/X{n}").exists())
    proc = subprocess.Popen(["Xvfb", f":{number}", "-screen", "0", "1280x800x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + 60
    while not Path(f"/tmp/.X11-unix/X{number}").exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"Xvfb :{number} did not start: {proc.communicate(timeout=30)[1]}")
        time.sleep(0.1)
    return proc, f":{number}"


@pytest.mark.skipif(shutil.which("Xvfb") is None, reason="Xvfb is not installed (apt-get install xvfb; .ci/run does)")
def test_the_native_viewer_under_xvfb_holds_one_recording_per_session(sessions: list[Path], tmp_path: Path) -> None:
    xvfb, display = _xvfb()
    runtime = tmp_path / "xdg"
    runtime.mkdir(mode=0o700)
    replay = Replay([*map(str, sessions), "--web-port", "0", "--grpc-port", "0"],
                    _env(DISPLAY=display, XDG_RUNTIME_DIR=str(runtime)))
    try:
        shown = replay.until(r"showing 2 recording\(s\) in the rerun viewer \(pid (\d+), "
                             r"(rerun\+http://127\.0\.0\.1:\d+/proxy)\)")
        viewer_pid, url = int(shown[1]), shown[2]
        stores = read_back(url, {f.name: mcap_poses(f) for f in sessions}, tmp_path)
        check_served(stores, sessions, tmp_path)
        assert os.path.exists(f"/proc/{viewer_pid}")  # the viewer is still up, showing them
        code, rest = replay.interrupt()
        assert code == 0 and "stopping the viewer" in rest
        assert not os.path.exists(f"/proc/{viewer_pid}")
    finally:
        replay.kill()
        xvfb.terminate()
        xvfb.wait(timeout=30)


def test_a_viewer_that_exits_at_once_is_replaced_by_the_web_viewer(sessions: list[Path], tmp_path: Path) -> None:
    replay = Replay([str(sessions[0]), "--web-port", "0", "--grpc-port", "0"],
                    _env(DISPLAY=":65000", XDG_RUNTIME_DIR=str(tmp_path)))  # a display no X server has
    try:
        replay.until(r"no native viewer: the rerun viewer exited at once")
        url = replay.until(r"open in a browser: (http://127\.0\.0\.1:\d+/\S+)")[1]
        with urllib.request.urlopen(url, timeout=30) as r:
            assert r.status == 200
        code, _ = replay.interrupt()
        assert code == 0
    finally:
        replay.kill()


def test_nothing_shown_is_never_exit_0(sessions: list[Path], tmp_path: Path) -> None:
    out = subprocess.run([sys.executable, "-m", "comanip", "replay", str(sessions[0]), "--web-port", "0",
                          "--grpc-port", "0"], env=_env(RERUN_CLI_PATH="/bin/false"), capture_output=True, text=True,
                         timeout=300, cwd=ROOT)
    assert out.returncode == 1
    assert "rerun's gRPC server exited at once (exit code 1)" in out.stderr
    with socket.socket() as busy:  # a port someone else serves on: said, not waited on
        busy.bind((LOOPBACK, 0))
        busy.listen()
        for flag in ("--web-port", "--grpc-port"):
            other = "--grpc-port" if flag == "--web-port" else "--web-port"
            out = subprocess.run([sys.executable, "-m", "comanip", "replay", str(sessions[0]), "--web", flag,
                                  str(busy.getsockname()[1]), other, "0"], env=_env(), capture_output=True,
                                 text=True, timeout=300, cwd=ROOT)
            assert out.returncode == 1 and "Address already in use" in out.stderr, out.stderr
    missing = subprocess.run([sys.executable, "-m", "comanip", "replay", str(tmp_path / "no-such-session")],
                             env=_env(), capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert missing.returncode == 2 and "no session folder, MCAP or .rrd file at" in missing.stderr


def _say(lines: list[str]):
    return lines.append


def test_the_own_rrd_is_used_and_rebuilt_only_when_damaged_or_asked(sessions: list[Path], tmp_path: Path) -> None:
    folder = tmp_path / "S-20260301-001"
    shutil.copytree(sessions[0], folder)
    said: list[str] = []
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    source = resolve_source(folder)
    assert (source.session_id, source.participant_id) == ("S-20260301-001", "P-AAAA11")
    live = _digest(folder)
    assert prepare(source, rebuild=False, rate_hz=50.0, say=_say(said), scratch=lambda: scratch) == folder / "session.rrd"
    assert _digest(folder) == live and said == []  # intact: shown as it is

    whole = (folder / "session.rrd").read_bytes()
    (folder / "session.rrd").write_bytes(whole[: len(whole) // 2])  # a recorder killed mid-write
    assert rrd_problem(folder / "session.rrd", source.session_id) is not None
    assert prepare(source, rebuild=False, rate_hz=50.0, say=_say(said), scratch=lambda: scratch) == folder / "session.rrd"
    assert "rebuilding the recording from session.mcap" in said[0]
    assert rrd_problem(folder / "session.rrd", source.session_id) is None
    assert set(rc.RrdReader(str(folder / "session.rrd")).store().schema().entity_paths()) == \
        mcap_entities(folder, tmp_path)

    rebuilt = _digest(folder)
    said.clear()
    prepare(source, rebuild=True, rate_hz=50.0, say=_say(said), scratch=lambda: scratch)
    assert "asked to rebuild it" in said[0] and _digest(folder)[0] != rebuilt[0]

    lock = SessionLock(folder)  # a server is recording this session now: its folder is not touched
    assert lock.acquire()
    try:
        said.clear()
        before = _digest(folder)
        shown_rrd = prepare(source, rebuild=True, rate_hz=50.0, say=_say(said), scratch=lambda: scratch)
        assert shown_rrd.parent == scratch and _digest(folder) == before
        assert "a server is recording this session now" in said[0]
    finally:
        lock.release()

    other = tmp_path / "other"
    shutil.copytree(sessions[1], other)
    shutil.copy(sessions[0] / "session.rrd", other / "session.rrd")  # the wrong session's recording
    assert "holds recording S-20260301-001, not session S-20260302-001" in \
        rrd_problem(other / "session.rrd", resolve_source(other).session_id)


def test_sessions_with_the_same_id_stay_separate_recordings(sessions: list[Path], tmp_path: Path) -> None:
    twin = tmp_path / "another-pc" / "S-20260301-001"
    shutil.copytree(sessions[0], twin)
    (twin / "manifest.json").write_text(json.dumps({"session_id": "S-20260301-001", "participant_id": "P-CCCC33"}))
    sources = [resolve_source(sessions[0]), resolve_source(twin), resolve_source(sessions[0])]
    unique_recording_ids(sources)
    assert [s.recording_id for s in sources] == ["S-20260301-001", "S-20260301-001-P-CCCC33",
                                                 "S-20260301-001-P-AAAA11"]
    assert sources[1].name == "S-20260301-001 · P-CCCC33"


def test_printed_paths_work_from_the_users_directory(sessions: list[Path], tmp_path: Path) -> None:
    cwd = tmp_path / "somewhere"
    cwd.mkdir()
    source = os.path.relpath(sessions[0], cwd)
    out = subprocess.run([sys.executable, "-m", "comanip", "replay", source, "-o", "copies/a.rrd"], cwd=cwd,
                         env=_env(), capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    m = re.search(r"replayed \d+ messages from (\S+) into (\S+)", out.stdout)
    assert m and (cwd / m[1]).resolve() == (sessions[0] / "session.mcap").resolve() and (cwd / m[2]).is_file()
    command = re.search(r"open it with: (\S+) replay (\S+)", out.stdout)
    assert command and Path(command[1]).is_absolute() and Path(command[1]).exists()
    assert (cwd / command[2]).resolve() == (cwd / "copies" / "a.rrd").resolve()
    assert rrd_problem(cwd / command[2], "S-20260301-001") is None
