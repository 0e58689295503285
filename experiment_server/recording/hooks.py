"""The runner's `Recorder` hooks, backed by a recorder process: what lands in a session folder.

A session folder gets `session.mcap`, `session.rrd` and `manifest.json` beside the server's
`plan.json` and tables. The writing (MCAP chunks, zstd, rerun, the manifest) happens in a
separate process (`worker.py`), so it never holds up the session loop nor competes with it for
the interpreter. The hooks only collect: each message becomes a few bytes (its envelope's bytes
as they crossed the wire, with the topic and times), and at the end of a loop turn
(`on_turn_end`) at most every `BATCH_EVERY_S` (20 ms), or after `BATCH_MAX` messages, what was
collected goes as one frame on a ZeroMQ PUSH socket over `ipc://` -- a socket send every few
turns, not per message, which matters on a busy machine where each send costs a wake-up of
ZeroMQ's I/O thread (and a chance for the scheduler to run something else). The hand-off holds
`capacity` frames on each side.

Back-pressure, never a silent drop: when the hand-off is full (the recorder is behind), the
loop waits for room, counts it (`backpressure_waits`, `backpressure_wait_s`) and says so in the
log at most once every 10 s; the counts go into manifest.json (`recording`). Only a recorder
process that has died loses messages, and those are counted as `lost` and reported too.

Crash safety: the recorder closes an MCAP chunk at least once a second; if the server is killed
(even SIGKILL), the recorder sees its stdin close, takes everything already handed over and
closes the files properly. A resumed session's earlier files become parts that are merged back
into one `session.mcap` when the session closes (worker.py).
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import IO, Any

import zmq

from experiment_server.recording.manifest import machine_label
from experiment_server.recording.topics import topic_for
from experiment_server.recording.worker import encode_batch, encode_control, encode_frame
from experiment_server.runner import NullRecorder
from experiment_server.sessions import OpenSession
from protocols.codec import Message, encode_message

log = logging.getLogger("comanip.recorder")

PARTS = "parts"
HANDOFF_CAPACITY = 5_000
"""Frames the hand-off holds on each side (the server's and the recorder's), each a turn's messages:
at least 5,000 messages and, at a session's 100-200 turns a second, half a minute or more before
the loop has to wait for the recorder."""
BATCH_MAX = 256  # messages in one frame at most (a turn that produces more sends more frames)
BATCH_EVERY_S = 0.02
"""A frame goes at most this often (the turns in between add to it): a socket send costs most on a
busy machine, and what a SIGKILL of the server can cost is this much, not a second."""
WARN_EVERY_S = 10.0
READY_TIMEOUT_S = 120.0   # the recorder imports rerun and opens its files; a loaded PC is slow
CLOSE_TIMEOUT_S = 900.0   # closing a resumed session merges its parts and rebuilds the .rrd


class RecorderError(OSError):
    """The recorder process could not be started (the session is not run without its recording)."""


class FolderRecorder(NullRecorder):
    """Records one session into its folder through a recorder process, started (and its MCAP open)
    before this returns: before the links open, so no early message is missed. `study_path`,
    `hosts` and `manifest_extra` go into the manifest."""

    def __init__(self, session: OpenSession, *, study_path: Path, hosts: dict[str, str] | None = None,
                 live: bool = False, rerun_rate_hz: float = 50.0, manifest_extra: dict[str, object] | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns, capacity: int = HANDOFF_CAPACITY,
                 flush_interval_s: float = 1.0, ready_timeout_s: float = READY_TIMEOUT_S) -> None:
        self.session = session
        self._clock_ns = clock_ns
        self.capacity = capacity
        self.clock_offsets: dict[str, dict[str, int]] = {}
        self._offsets: dict[str, int] = {}
        self.handed_off = 0
        self.backpressure_waits = 0
        self.backpressure_wait_s = 0.0
        self.lost = 0
        self.flushed = 0          # messages in the MCAP at the recorder's last flush
        self.closed_stats: dict[str, Any] | None = None
        self._warned_at = -WARN_EVERY_S
        self._sync_token = 0
        self._synced = 0
        self._synced_messages = 0
        self._study_path = Path(study_path).resolve()
        self._cv = threading.Condition()
        self._ready: dict[str, Any] | None = None
        self._batch: list[bytes] = []
        self._sent_at = 0.0
        self._gone = False
        self._closed = False
        resumed = session.row.steps > 0
        self.endpoint = f"ipc://@comanip-recorder-{os.getpid()}-{id(self):x}-{time.monotonic_ns()}"
        start_ns = clock_ns()
        config = {
            "folder": str(session.folder), "session_id": session.session_id,
            "participant_id": session.participant_id, "endpoint": self.endpoint, "resumed": resumed,
            "study_path": str(self._study_path),
            "hosts": hosts or {"experiment_server": machine_label(session.study.host_name)},
            "seeds": {"study_seed": session.study.seed, "plan_seed": getattr(session.row, "plan_seed", None)},
            "manifest": dict(manifest_extra or {}), "live": live, "rerun_rate_hz": rerun_rate_hz,
            "flush_interval_s": flush_interval_s, "capacity": capacity,
            "session_start_ns": start_ns, "wall_minus_mono_ns": time.time_ns() - start_ns,
        }
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "TELEMETRY_ENABLED": os.environ.get("TELEMETRY_ENABLED", "false")}
        self._proc = subprocess.Popen([sys.executable, "-m", "experiment_server.recording.worker"],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._stdin: IO[bytes] = self._proc.stdin
        self._stdin.write(json.dumps(config).encode() + b"\n")
        self._stdin.flush()  # and kept open: its end-of-file tells the recorder the server is gone
        self._reader = threading.Thread(target=self._read_reports, args=(self._proc.stdout,),
                                        name="recorder-reports", daemon=True)
        self._reader.start()
        with self._cv:
            if not self._cv.wait_for(lambda: self._ready is not None or self._gone, timeout=ready_timeout_s):
                self._proc.kill()
        if self._ready is None:
            self._proc.wait()
            raise RecorderError(f"the recorder process did not start (exit status {self._proc.returncode}); "
                                "see the lines above")
        self.pid = int(self._ready["pid"])
        self._ctx = zmq.Context()
        self._push = self._ctx.socket(zmq.PUSH)
        self._push.setsockopt(zmq.SNDHWM, capacity)
        self._push.setsockopt(zmq.LINGER, 0)
        self._push.connect(self.endpoint)

    # --- hooks ---------------------------------------------------------------------------------

    def on_session_open(self, session: OpenSession, resumed: bool) -> None:
        self._control(encode_control("manifest", fields={"resumed": resumed}))

    def on_message(self, link: str, direction: str, message: Message, peer: str | None, *,
                   t_ns: int | None = None, data: bytes | None = None) -> None:
        log_time = self._clock_ns() if t_ns is None else t_ns
        offset = self._offsets.get(peer or "", 0) if direction == "in" else 0
        topic = topic_for(link, message.type, direction, peer)  # type: ignore[arg-type]
        self._batch.append(encode_frame(message.type, topic, encode_message(message) if data is None else data,
                                        log_time, message.stamp_ns - offset))
        if len(self._batch) >= BATCH_MAX:
            self._hand_over()

    def on_turn_end(self) -> None:
        """Hand over the messages collected (one frame), unless the last frame went under BATCH_EVERY_S ago."""
        if self._batch and time.monotonic() - self._sent_at >= BATCH_EVERY_S:
            self._hand_over()

    def _hand_over(self) -> None:
        if self._batch:
            batch, self._batch = self._batch, []
            self._sent_at = time.monotonic()
            self._send(encode_batch(batch), messages=len(batch))

    def on_clock_offset(self, peer: str, offset_ns: int) -> None:
        self._offsets[peer] = offset_ns
        self.clock_offsets[peer] = {"offset_ns": int(offset_ns)}

    def on_session_end(self, status: str) -> None:
        self._control(encode_control("manifest", fields={"status": status}, clock_offsets=self.clock_offsets))

    def on_loop_health(self, summary: Mapping[str, Any]) -> None:
        self._control(encode_control("manifest", fields={"server_loop": dict(summary)}))

    def on_link_rejections(self, counts: Mapping[str, Any]) -> None:
        self._control(encode_control("manifest", fields={"link_rejections": dict(counts)}))

    @property
    def recorder_alive(self) -> bool:
        """False once the recorder process has ended (its report pipe closed)."""
        return not self._gone and self._proc.poll() is None

    def stats(self) -> dict[str, Any]:
        """manifest.json `recording`: what the hand-off did."""
        return {"messages_handed_off": self.handed_off, "backpressure_waits": self.backpressure_waits,
                "backpressure_wait_s": round(self.backpressure_wait_s, 3), "lost": self.lost,
                "handoff_capacity": self.capacity}

    def sync(self, timeout_s: float = 60.0) -> int | None:
        """Wait until the recorder has recorded everything handed over so far; its message count (None if not)."""
        self._sync_token += 1
        token = self._sync_token
        self._control(encode_control("sync", token=token))
        with self._cv:
            if not self._cv.wait_for(lambda: self._synced >= token or self._gone, timeout=timeout_s):
                return None
            return self._synced_messages if self._synced >= token else None

    def close(self) -> None:
        """Hand over the last counts, let the recorder drain, close, merge the parts; wait for it."""
        if self._closed:
            return
        self._hand_over()
        self._closed = True
        self._control(encode_control("close", fields={"recording": self.stats()}, clock_offsets=self.clock_offsets))
        try:
            code = self._proc.wait(timeout=CLOSE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            log.error("the recorder did not finish within %.0f s; stopping it (its MCAP is salvaged on the next "
                      "run, or with `comanip recover`)", CLOSE_TIMEOUT_S)
            self._proc.kill()
            code = self._proc.wait()
        self._push.close(0)
        self._ctx.term()
        self._stdin.close()
        self._reader.join(timeout=5)
        if code != 0 or self.closed_stats is None:
            log.error("the recorder process ended with status %s; %s", code,
                      f"{self.lost} messages were not recorded" if self.lost else "see the lines above")
            self._write_fallback_manifest(code)
        elif self.lost or self.backpressure_waits:
            log.warning("recording: %d messages, %d waits for the recorder (%.1f s in all), %d lost",
                        self.handed_off, self.backpressure_waits, self.backpressure_wait_s, self.lost)

    # --- the hand-off --------------------------------------------------------------------------

    def _control(self, frame: bytes) -> None:
        self._hand_over()  # the messages before it go first: the recorder sees them in order
        self._send(frame, messages=0)

    def _send(self, frame: bytes, messages: int) -> None:
        """Put one frame (`messages` messages in it, 0 for a control frame) on the hand-off."""
        if self._closed and messages:
            return
        if self._gone:  # the recorder has ended: what ZeroMQ would still queue is for nobody
            if messages:
                self._lose(messages)
            return
        try:
            self._push.send(frame, flags=zmq.NOBLOCK, copy=True)
            self.handed_off += messages
            return
        except zmq.Again:
            pass
        if not self.recorder_alive:
            self._lose(messages)
            return
        # Back-pressure: the recorder is `capacity` frames behind. Wait for room (never drop).
        # Counted for messages (the session's waits); a control frame (the close) waits uncounted.
        self.backpressure_waits += messages > 0
        t0 = time.monotonic()
        try:
            while True:
                if self._push.poll(100, zmq.POLLOUT):
                    try:
                        self._push.send(frame, flags=zmq.NOBLOCK, copy=True)
                        self.handed_off += messages
                        return
                    except zmq.Again:
                        continue
                if not self.recorder_alive:
                    self._lose(messages)
                    return
        finally:
            waited = time.monotonic() - t0
            if not messages:
                return
            self.backpressure_wait_s += waited
            self._warn(f"the recorder is behind: the session loop waited {waited * 1000:.0f} ms for it "
                       f"({self.backpressure_waits} waits, {self.backpressure_wait_s:.1f} s in all; nothing is dropped)")

    def _lose(self, messages: int) -> None:
        self.lost += messages
        self._warn(f"the recorder process has stopped (status {self._proc.poll()}): {self.lost} messages not "
                   "recorded so far; the session goes on. Its MCAP is salvaged when the session is resumed, or "
                   "with `comanip recover`")

    def _warn(self, text: str) -> None:
        now = time.monotonic()
        if now - self._warned_at >= WARN_EVERY_S:
            self._warned_at = now
            log.warning("recording: %s", text)

    def _read_reports(self, stdout: IO[bytes]) -> None:
        for line in stdout:
            try:
                report = json.loads(line)
            except ValueError:
                continue
            with self._cv:
                if "ready" in report:
                    self._ready = report
                elif "flushed" in report:
                    self.flushed = int(report["flushed"])
                elif "synced" in report:
                    self._synced, self._synced_messages = int(report["synced"]), int(report["messages"])
                elif "closed" in report:
                    self.closed_stats = report["closed"]
                self._cv.notify_all()
        with self._cv:
            self._gone = True
            self._cv.notify_all()

    def _write_fallback_manifest(self, code: int | None) -> None:
        """The recorder died before writing its last manifest: write what the server knows."""
        from experiment_server.recording.manifest import build_manifest, write_manifest
        from experiment_server.recording.recorder import MCAP_NAME, RRD_NAME

        s = self.session
        try:
            manifest = build_manifest(
                session_id=s.session_id, participant_id=s.participant_id, study_path=self._study_path,
                seeds={"study_seed": s.study.seed, "plan_seed": getattr(s.row, "plan_seed", None)},
                hosts={"experiment_server": machine_label(s.study.host_name)}, clock_offsets=self.clock_offsets,
                extra={"files": {"mcap": MCAP_NAME, "rrd": RRD_NAME, "plan": "plan.json"},
                       "recording": {**self.stats(), "messages_flushed_before_stop": self.flushed,
                                     "recorder_exit_status": code}})
            write_manifest(s.folder, manifest)
        except OSError as exc:
            log.error("could not write manifest.json: %s", exc)
