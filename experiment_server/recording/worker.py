"""The recorder process: writes a session's MCAP and .rrd so that the server's session loop does not.

Started by `hooks.FolderRecorder` (`python -m experiment_server.recording.worker`), one per
served session. Its stdin carries one JSON line, the configuration, and then stays open: the
server holds the other end, so end-of-file on stdin means the server is gone (even after a
SIGKILL), and the recorder then takes what is still queued, closes the files properly and
exits. Messages come over a ZeroMQ PULL socket (`ipc://`): a loop turn's messages in one frame
(`encode_batch` of `encode_frame`s), or a control frame (`encode_control`).
Its stdout reports, one JSON object a line: `ready` (the new MCAP is open), `flushed` (every
flush, at least once a second), `synced` (an answer to a sync), `closed` (the final counts).

Before the new MCAP is opened, an earlier run's recording in the folder is moved into
`parts/`: a complete file as `session.partN.mcap`; a killed writer's file (no footer) as
`session.partN.killed.mcap`, salvaged into `session.partN.mcap` by a separate process
(`--salvage`) so a long file does not hold up recording. When the recording of a session that
has ended is closed, the parts and the new file are merged back into one `session.mcap` and the
.rrd rebuilt from it (a run stopped before the end keeps its parts for the run that ends it, so
stopping the server is quick).

SIGINT is ignored (a Ctrl-C at the console is the server's to handle, and the server closes
the recorder); SIGTERM is taken as "the server is going": drain, close, exit.
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import struct
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("TELEMETRY_ENABLED", "false")

log = logging.getLogger("comanip.recorder")

PARTS = "parts"
HEADER = struct.Struct("<qqBH")
"""After the kind byte b"M": log time, publish time (ns, server clock), len(type), len(topic)."""
LENGTH = struct.Struct("<I")
MESSAGE, CONTROL, BATCH = b"M"[0], b"C"[0], b"B"[0]
DRAIN_BATCH = 512  # frames taken between two checks of the flush schedule
RECORDER_NICE = 5
"""The recorder yields the CPU to the session loop and the gateway on a busy machine; its
hand-off absorbs the delay (it needs a few % of a core at a session's rate)."""
SALVAGE_NICE = 10
_PART = re.compile(r"^session\.part(\d+)(\.killed)?\.mcap$")


def encode_frame(type_name: str, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int) -> bytes:
    """One message for the recorder process: header, type, topic, then the envelope's bytes unchanged."""
    t, tp = type_name.encode(), topic.encode()
    return b"".join((b"M", HEADER.pack(log_time_ns, publish_time_ns, len(t), len(tp)), t, tp, data))


def encode_batch(frames: list[bytes]) -> bytes:
    """Several message frames as one (a loop turn's worth): b"B", then each frame's length and bytes."""
    return b"".join([b"B", *(LENGTH.pack(len(f)) + f for f in frames)])


def split_batch(batch: bytes) -> list[bytes]:
    out, off = [], 1
    while off < len(batch):
        (n,) = LENGTH.unpack_from(batch, off)
        off += LENGTH.size
        out.append(batch[off:off + n])
        off += n
    return out


def encode_control(op: str, **fields: Any) -> bytes:
    return b"C" + json.dumps({"op": op, **fields}, separators=(",", ":")).encode()


def link_of(topic: str) -> str:
    """The link a topic was recorded from (topics.topic_for, inverted): what the Foxglove copies need."""
    if topic.startswith("/gateway/"):
        return "gateway"
    if topic.startswith("/headset/"):
        return "headset"
    if topic.startswith("/session/"):
        return "session"
    return "stream"


def part_numbers(parts: Path) -> list[int]:
    return sorted({int(m.group(1)) for p in parts.glob("session.part*.mcap") if (m := _PART.match(p.name))})


def unsalvaged(parts: Path) -> list[int]:
    """Parts whose killed file has no salvaged copy yet."""
    return [n for n in part_numbers(parts)
            if (parts / f"session.part{n}.killed.mcap").exists() and not (parts / f"session.part{n}.mcap").exists()]


def complete_mcap(path: Path) -> int | None:
    """Messages recorded in a finished MCAP (summary and footer present; the Foxglove copies not
    counted), None for a killed one."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except (McapError, OSError, ValueError, EOFError, struct.error):
        return None
    if summary is None or summary.statistics is None:
        return None
    return sum(n for cid, n in summary.statistics.channel_message_counts.items()
               if not summary.channels[cid].topic.startswith("/foxglove/"))


def take_over_earlier(folder: Path, *, resumed: bool) -> list[int]:
    """Move an earlier run's session.mcap/.rrd into parts/; returns part numbers to salvage."""
    from experiment_server.recording.recorder import MCAP_NAME, RRD_NAME

    mcap = folder / MCAP_NAME
    if not mcap.exists():
        return unsalvaged(folder / PARTS) if (folder / PARTS).is_dir() else []
    parts = folder / PARTS
    parts.mkdir(exist_ok=True)
    n = max(part_numbers(parts), default=0) + 1
    count = complete_mcap(mcap)
    what = "the previous run" if resumed else "an earlier start of this session (it never began)"
    if count is not None:
        os.replace(mcap, parts / f"session.part{n}.mcap")
        say = log.warning if resumed else log.info
        say("%s: kept %d messages of %s in %s/session.part%d.mcap", "resumed session" if resumed else "new session",
            count, what, PARTS, n)
    else:
        os.replace(mcap, parts / f"session.part{n}.killed.mcap")
        say = log.warning if resumed else log.info
        say("%s: the recording of %s was cut short (writer killed); salvaging it into %s/session.part%d.mcap",
            "resumed session" if resumed else "new session", what, PARTS, n)
    if (folder / RRD_NAME).exists():
        os.replace(folder / RRD_NAME, parts / f"session.part{n}.rrd")
    return unsalvaged(parts)


def salvage(src: Path, dst: Path) -> dict[str, Any]:
    """`recover` into a temporary name, then rename: a part that exists is always complete."""
    from experiment_server.recording.recover import recover

    tmp = dst.with_name(dst.name + ".tmp")
    report = recover(src, tmp)
    os.replace(tmp, dst)
    return {"messages": report.messages, "stopped_at": report.stopped_at}


@dataclass
class Config:
    folder: Path
    session_id: str
    participant_id: str
    endpoint: str
    resumed: bool
    study_path: Path
    hosts: dict[str, str]
    seeds: dict[str, Any]
    manifest: dict[str, Any]
    live: bool
    rerun_rate_hz: float
    flush_interval_s: float
    capacity: int
    session_start_ns: int
    wall_minus_mono_ns: int

    @classmethod
    def from_json(cls, line: bytes) -> Config:
        d = json.loads(line)
        return cls(folder=Path(d["folder"]), session_id=d["session_id"], participant_id=d["participant_id"],
                   endpoint=d["endpoint"], resumed=bool(d["resumed"]), study_path=Path(d["study_path"]),
                   hosts=dict(d["hosts"]), seeds=dict(d["seeds"]), manifest=dict(d["manifest"]),
                   live=bool(d["live"]), rerun_rate_hz=float(d["rerun_rate_hz"]),
                   flush_interval_s=float(d["flush_interval_s"]), capacity=int(d["capacity"]),
                   session_start_ns=int(d["session_start_ns"]), wall_minus_mono_ns=int(d["wall_minus_mono_ns"]))


def _say(**obj: Any) -> None:
    """A line to the server; nobody to tell once the server is gone (killed): the files are what count."""
    try:
        sys.stdout.write(json.dumps(obj, separators=(",", ":")) + "\n")
        sys.stdout.flush()
    except BrokenPipeError:
        try:  # point stdout at nothing, so the flush at exit cannot raise again
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except OSError:
            pass


class Worker:
    """One session's recording: the PULL socket, the SessionRecorder, the manifest, the parts."""

    def __init__(self, cfg: Config) -> None:
        import zmq

        from experiment_server.recording.recorder import SessionRecorder

        self.cfg = cfg
        self.salvaging: dict[int, subprocess.Popen[bytes]] = {}
        for n in take_over_earlier(cfg.folder, resumed=cfg.resumed):
            self._start_salvage(n)
        self.rec = SessionRecorder(cfg.folder, session_id=cfg.session_id, live=cfg.live,
                                   rerun_rate_hz=cfg.rerun_rate_hz, flush_interval_s=None,
                                   session_start_ns=cfg.session_start_ns, wall_minus_mono_ns=cfg.wall_minus_mono_ns)
        self.manifest_fields: dict[str, Any] = {"resumed": cfg.resumed, "status": None, **cfg.manifest}
        self.clock_offsets: dict[str, dict[str, int]] = {}
        self._commit: Any = None
        self.write_manifest()
        plan = cfg.folder / "plan.json"
        if plan.exists():
            self.rec.attach("plan.json", "application/json", plan.read_bytes())
        self.rec.attach(cfg.study_path.name, "application/yaml", cfg.study_path.read_bytes())
        self.ctx = zmq.Context()
        self.pull = self.ctx.socket(zmq.PULL)
        self.pull.setsockopt(zmq.RCVHWM, cfg.capacity)
        self.pull.setsockopt(zmq.LINGER, 0)
        self.pull.bind(cfg.endpoint)
        self._types: dict[bytes, str] = {}
        self.stopping = False

    # --- parts ---------------------------------------------------------------------------------

    def _start_salvage(self, n: int) -> None:
        parts = self.cfg.folder / PARTS
        self.salvaging[n] = subprocess.Popen(
            [sys.executable, "-m", "experiment_server.recording.worker", "--salvage",
             str(parts / f"session.part{n}.killed.mcap"), str(parts / f"session.part{n}.mcap")],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)

    def _wait_salvage(self) -> None:
        for n, proc in self.salvaging.items():
            if proc.wait() != 0:
                log.error("could not salvage %s/session.part%d.killed.mcap (exit %s): it is left out of the merge; "
                          "try `comanip recover` on it", PARTS, n, proc.returncode)
        self.salvaging.clear()

    def merge_parts(self) -> None:
        from experiment_server.recording.merge import merge_mcaps
        from experiment_server.recording.recorder import MCAP_NAME, RRD_NAME
        from experiment_server.recording.replay import mcap_to_rrd

        folder = self.cfg.folder
        parts_dir = folder / PARTS
        if not parts_dir.is_dir():
            return
        self._wait_salvage()
        parts = [parts_dir / f"session.part{n}.mcap" for n in part_numbers(parts_dir)
                 if (parts_dir / f"session.part{n}.mcap").exists()]
        if not parts:
            return
        merged = folder / "session.merged.mcap"
        merge_mcaps([*parts, folder / MCAP_NAME], merged)
        os.replace(folder / MCAP_NAME, parts_dir / "session.last.mcap")
        os.replace(merged, folder / MCAP_NAME)
        mcap_to_rrd(folder / MCAP_NAME, folder / RRD_NAME, rate_hz=self.cfg.rerun_rate_hz)

    # --- manifest ------------------------------------------------------------------------------

    def write_manifest(self) -> None:
        from experiment_server.recording.manifest import build_manifest, write_manifest
        from experiment_server.recording.recorder import MCAP_NAME, RRD_NAME

        extra = {"files": {"mcap": MCAP_NAME, "rrd": RRD_NAME, "plan": "plan.json"}, **self.manifest_fields}
        manifest = build_manifest(session_id=self.cfg.session_id, participant_id=self.cfg.participant_id,
                                  study_path=self.cfg.study_path, seeds=self.cfg.seeds, hosts=self.cfg.hosts,
                                  clock_offsets=self.clock_offsets, extra=extra, commit=self._commit)
        self._commit = manifest["software"]["commit"]  # asked of git once
        write_manifest(self.cfg.folder, manifest)

    # --- messages ------------------------------------------------------------------------------

    def handle(self, frame: bytes) -> dict[str, Any] | None:
        """Record one frame; a control frame's op is returned to the loop."""
        if frame[0] == MESSAGE:
            log_time, pub_time, nt, np_ = HEADER.unpack_from(frame, 1)
            off = 1 + HEADER.size
            tb = frame[off:off + nt]
            type_name = self._types.get(tb)
            if type_name is None:
                type_name = self._types[tb] = tb.decode()
            topic = frame[off + nt:off + nt + np_].decode()
            self.rec.record_encoded(link_of(topic), type_name, topic, frame[off + nt + np_:], log_time_ns=log_time,
                                    publish_time_ns=pub_time)
            return None
        if frame[0] == BATCH:
            for one in split_batch(frame):
                self.handle(one)
            return None
        if frame[0] == CONTROL:
            return json.loads(frame[1:])
        log.error("recorder: a frame of unknown kind %r; ignored", frame[:1])
        return None

    @property
    def ended(self) -> bool:
        """The session ended (completed or ended early): its parts are merged when the recording closes.
        A session that stops before its end (paused, Ctrl-C) keeps them until the run that ends it."""
        return self.manifest_fields.get("status") is not None

    def control(self, op: dict[str, Any]) -> bool:
        """Apply a control op; True when it closes the recording."""
        kind = op.get("op")
        if kind == "manifest":
            self.manifest_fields.update(op.get("fields", {}))
            self.clock_offsets.update(op.get("clock_offsets", {}))
            self.write_manifest()
        elif kind == "sync":
            _say(synced=op["token"], messages=self.rec.records)
        elif kind == "close":
            self.manifest_fields.update(op.get("fields", {}))
            self.clock_offsets.update(op.get("clock_offsets", {}))
            return True
        return False

    def drain(self, limit: int | None = None) -> bool:
        """Take queued frames without waiting (at most `limit`); True when a close was among them."""
        import zmq

        n = 0
        while limit is None or n < limit:
            try:
                frame = self.pull.recv(flags=zmq.NOBLOCK, copy=True)
            except zmq.Again:
                return False
            n += 1
            op = self.handle(frame)
            if op is not None and self.control(op):
                return True
        return False

    def finish(self, *, closed_by: str, merge: bool) -> None:
        self.rec.close()
        self.manifest_fields["recording"] = {**self.manifest_fields.get("recording", {}),
                                             "messages_recorded": self.rec.records, "closed_by": closed_by}
        if merge:
            try:
                self.merge_parts()
            except Exception:  # noqa: BLE001 - the parts stay; the next run (or comanip recover) can merge
                log.exception("merging the parts of this session failed; they are kept in %s/", PARTS)
        self.write_manifest()
        self.pull.close(0)
        self.ctx.term()
        _say(closed={"messages": self.rec.records, "view_errors": self.rec.view_errors, "closed_by": closed_by})

    def run(self) -> None:
        import zmq

        poller = zmq.Poller()
        poller.register(self.pull, zmq.POLLIN)
        stdin = sys.stdin.fileno()
        poller.register(stdin, zmq.POLLIN)
        interval_ns = int(self.cfg.flush_interval_s * 1e9)
        next_flush = time.monotonic_ns() + interval_ns
        while True:
            wait_ms = max(0, (next_flush - time.monotonic_ns()) // 1_000_000)
            ready = dict(poller.poll(max(1, wait_ms)))
            if self.pull in ready and self.drain(DRAIN_BATCH):
                self.finish(closed_by="server", merge=self.ended)
                return
            if stdin in ready and not os.read(stdin, 4096) or self.stopping:
                # The server is gone (its end of our stdin closed) or we are told to stop: what it
                # handed over is queued in this process already; take it all and close the files.
                while self.pull.poll(50, zmq.POLLIN):
                    if self.drain():
                        self.finish(closed_by="server", merge=self.ended)
                        return
                self.finish(closed_by="server gone" if not self.stopping else "SIGTERM", merge=False)
                return
            if time.monotonic_ns() >= next_flush:
                self.rec.flush()
                next_flush = time.monotonic_ns() + interval_ns
                _say(flushed=self.rec.records)


def _ordinary() -> None:
    """Recording is bulk work: under `serve --realtime` this process starts with the server's
    SCHED_FIFO and sets itself back to the ordinary scheduler (always allowed), before it starts
    any thread, so it never competes with the session loop or the gateway."""
    if not hasattr(os, "sched_getscheduler"):
        return
    if os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0) in (os.SCHED_FIFO, os.SCHED_RR):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args[:1] == ["--salvage"]:
        os.nice(SALVAGE_NICE)
        report = salvage(Path(args[1]), Path(args[2]))
        log.warning("salvaged %d messages of %s into %s (%s)", report["messages"], args[1], args[2],
                    report["stopped_at"])
        return 0
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _ordinary()
    os.nice(RECORDER_NICE)
    cfg = Config.from_json(sys.stdin.buffer.readline())
    worker = Worker(cfg)

    def on_term(signum: int, frame: Any) -> None:
        worker.stopping = True

    signal.signal(signal.SIGTERM, on_term)
    _say(ready=True, pid=os.getpid())
    worker.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
