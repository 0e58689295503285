"""Replay recorded sessions: find each session's rerun recording (the `session.rrd` written live,
rebuilt from the MCAP, the source of truth, only when it is missing or damaged or when asked)
and send it to a viewer as one recording per session, named by session and participant."""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from experiment_server.recording.manifest import MANIFEST_NAME
from experiment_server.recording.recorder import MCAP_NAME, RRD_NAME


def resolve_mcap(path: Path) -> Path:
    """A session folder or an .mcap file -> the .mcap file, with a clear error otherwise."""
    p = Path(path)
    if p.is_dir():
        p = p / MCAP_NAME
    if not p.is_file():
        raise FileNotFoundError(f"no MCAP file at {p}")
    return p


def read_envelopes(mcap_path: Path) -> tuple[dict[str, str], Iterator[tuple[str, dict, int]]]:
    """Session metadata and (topic, envelope, log_time_ns) of the comanip channels, in log-time order.

    A file without a summary (writer killed) is read by a linear scan of its records.
    """
    with open(mcap_path, "rb") as f:
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
        except McapError:
            summary = None
        if summary is not None:
            meta = {}
            for m in reader.iter_metadata():
                if m.name == "session":
                    meta = dict(m.metadata)
            rows = [(ch.topic, msg.data, msg.log_time) for _, ch, msg in reader.iter_messages(log_time_order=True)
                    if not ch.topic.startswith("/foxglove/")]
            return meta, ((t, json.loads(d), lt) for t, d, lt in rows)
    return _scan(mcap_path)


def _scan(mcap_path: Path) -> tuple[dict[str, str], Iterator[tuple[str, dict, int]]]:
    meta: dict[str, str] = {}
    channels: dict[int, str] = {}
    rows: list[tuple[int, str, bytes]] = []
    with open(mcap_path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = channels.get(record.channel_id, "")
                    if topic and not topic.startswith("/foxglove/"):
                        rows.append((record.log_time, topic, record.data))
                elif isinstance(record, Metadata) and record.name == "session":
                    meta = dict(record.metadata)
        except (McapError, EOFError):
            pass
    rows.sort(key=lambda r: r[0])
    return meta, ((t, json.loads(d), lt) for lt, t, d in rows)


def session_metadata(mcap_path: Path) -> dict[str, str]:
    """The MCAP's `session` metadata record, from its summary (cheap); {} for a file without one."""
    try:
        with open(mcap_path, "rb") as f:
            reader = make_reader(f)
            if reader.get_summary() is None:
                return {}
            for m in reader.iter_metadata():
                if m.name == "session":
                    return dict(m.metadata)
    except (McapError, OSError, ValueError):
        pass
    return {}


def mcap_to_rrd(mcap_path: Path, rrd_path: Path, *, rate_hz: float = 50.0) -> int:
    """Write the rerun recording of one MCAP to `rrd_path`; returns messages replayed."""
    from experiment_server.recording.rerun_view import RerunView, open_recording

    meta, rows = read_envelopes(mcap_path)
    recording_id = meta.get("session_id", Path(mcap_path).stem)
    rec = open_recording(recording_id, str(rrd_path))
    view = None
    n = 0
    for topic, envelope, log_time in rows:
        if view is None:
            view = RerunView(rec, session_start_ns=int(meta.get("session_start_ns", log_time)),
                             wall_minus_mono_ns=int(meta.get("wall_minus_mono_ns", 0)), rate_hz=rate_hz)
        view.on_message(topic, envelope, log_time)
        n += 1
    if view is None:  # an empty session still gets a valid recording with its blueprint
        RerunView(rec, session_start_ns=0, wall_minus_mono_ns=0, rate_hz=rate_hz)
    else:
        view.flush()  # the gateway states still collected for send_columns
    rec.flush(timeout_sec=30.0)
    rec.disconnect()
    return n


@dataclass
class ReplaySource:
    """One session to replay, from a session folder, its session.mcap, or a .rrd file."""

    given: Path                      # as the user typed it (relative to their current directory)
    session_id: str
    participant_id: str | None
    mcap: Path | None                # the source of truth, when there is one
    rrd: Path                        # the recording to show (session.rrd; may not exist yet)
    start_unix_ns: int | None = None
    recording_id: str = ""           # the session id, made unique among the sources replayed together

    @property
    def name(self) -> str:
        """The recording's name in the viewer."""
        return f"{self.session_id} · {self.participant_id}" if self.participant_id else self.session_id


def resolve_source(path: Path) -> ReplaySource:
    """A session folder, a session.mcap or a .rrd file -> what to replay, or FileNotFoundError saying why."""
    given = Path(path)
    if given.is_dir():
        folder, mcap = given, given / MCAP_NAME
        if not mcap.is_file() and not (given / RRD_NAME).is_file():
            raise FileNotFoundError(f"{given} holds neither {MCAP_NAME} nor {RRD_NAME}: is it a session folder?")
        mcap_or_none: Path | None = mcap if mcap.is_file() else None
        rrd = given / RRD_NAME
    elif given.is_file() and given.suffix == ".rrd":
        folder, mcap_or_none, rrd = given.parent, None, given
    elif given.is_file():
        folder, mcap_or_none = given.parent, given
        rrd = given.with_suffix(".rrd") if given.name != MCAP_NAME else given.parent / RRD_NAME
    else:
        raise FileNotFoundError(f"no session folder, MCAP or .rrd file at {given}")
    manifest = _manifest(folder) if (mcap_or_none is None or mcap_or_none.name == MCAP_NAME) else {}
    meta = session_metadata(mcap_or_none) if mcap_or_none is not None else {}
    session_id = meta.get("session_id") or manifest.get("session_id") or _rrd_recording_id(rrd) or folder.name
    start = None
    if "session_start_ns" in meta and "wall_minus_mono_ns" in meta:
        start = int(meta["session_start_ns"]) + int(meta["wall_minus_mono_ns"])
    participant = manifest.get("participant_id") if manifest.get("session_id", session_id) == session_id else None
    return ReplaySource(given, session_id, participant, mcap_or_none, rrd, start, session_id)


def _manifest(folder: Path) -> dict:
    try:
        data = json.loads((folder / MANIFEST_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _rrd_recording_id(rrd: Path) -> str | None:
    if not rrd.is_file():
        return None
    try:
        import rerun.chunk as rc

        entries = _quiet(lambda: rc.RrdReader(str(rrd)).recordings())
    except (RuntimeError, ValueError, OSError):
        return None
    return entries[0].recording_id if entries else None


def _quiet(fn: Callable):
    """Call `fn` without rerun's warning about a file without a footer (replay says so itself)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn()


def rrd_problem(rrd: Path, session_id: str | None) -> str | None:
    """Why this .rrd cannot be shown as the session's recording, or None if it can: it must be
    complete (rerun writes a footer when the recording is closed; a killed recorder leaves none)
    and hold this session's recording."""
    if not rrd.is_file():
        return f"there is no {rrd.name}"
    import rerun.chunk as rc

    try:
        reader = _quiet(lambda: rc.RrdReader(str(rrd)))
        entries = reader.recordings()
        if not entries:
            return f"{rrd.name} holds no recording"
        reader.store(store=entries[0])  # reads the footer's manifest: fails on a file cut short
    except (RuntimeError, ValueError, OSError) as exc:
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if "footer" in text:
            return f"{rrd.name} was never closed (no footer: its recorder was killed?)"
        return f"{rrd.name} is damaged ({text.replace(f'Failed to read RRD file at {rrd}: ', '')})"
    if session_id is not None and entries[0].recording_id != session_id:
        return f"{rrd.name} holds recording {entries[0].recording_id}, not session {session_id}"
    return None


def session_locked(folder: Path) -> bool:
    """Is a server running this session now (it holds the folder's lock)?"""
    from experiment_server.sessions import SessionLock

    if not (folder / SessionLock.NAME).exists():
        return False
    lock = SessionLock(folder)
    if lock.acquire():
        lock.release()
        return False
    return True


def prepare(source: ReplaySource, *, rebuild: bool, rate_hz: float, say: Callable[[str], None],
            scratch: Callable[[], Path]) -> Path:
    """The .rrd to show for `source`: its own when usable; else (or with `rebuild`) one rebuilt from
    the MCAP, written as the folder's session.rrd (atomically) unless a server is recording the
    session now or the folder is read-only, then into `scratch()` (a temporary folder)."""
    problem = None if rebuild else rrd_problem(source.rrd, source.session_id)
    if problem is None and not rebuild:
        return source.rrd
    if source.mcap is None:
        raise FileNotFoundError(f"{source.given}: {problem or 'asked to rebuild'}, and there is no MCAP to rebuild it from")
    why = "asked to rebuild it" if rebuild else problem
    target = source.rrd
    if session_locked(source.mcap.parent):
        why += "; a server is recording this session now, so its folder is left alone"
        target = scratch() / f"{source.recording_id}.rrd"
    elif not os.access(target.parent, os.W_OK):
        why += f"; {target.parent} is read-only"
        target = scratch() / f"{source.recording_id}.rrd"
    say(f"{source.given}: {why}: rebuilding the recording from {source.mcap.name} ...")
    tmp = target.with_name(f".{target.name}.{os.getpid()}.rebuilding")  # renamed into place when whole
    try:
        n = mcap_to_rrd(source.mcap, tmp, rate_hz=rate_hz)
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
    say(f"  rebuilt {shown(target)} from {n} messages")
    return target


def unique_recording_ids(sources: list[ReplaySource]) -> None:
    """One recording per session: two sources with the same session id (two data directories
    both have an S-…-001) get distinct recording ids, else the viewer would merge them."""
    seen: set[str] = set()
    for s in sources:
        rid = s.session_id
        if rid in seen and s.participant_id:
            rid = f"{s.session_id}-{s.participant_id}"
        k = 2
        base = rid
        while rid in seen:
            rid, k = f"{base}-{k}", k + 1
        s.recording_id = rid
        seen.add(rid)


def send(source: ReplaySource, rrd: Path, url: str, *, failed: Callable[[], str | None],
         say: Callable[[str], None]) -> None:
    """Send one session's recording, with its name and start time and the live blueprint, to the
    viewer or server at `url` (a rerun+http://…/proxy address). `failed()` says why the receiver
    has stopped, if it has: then this raises RuntimeError with that, instead of waiting for it."""
    import rerun as rr
    import rerun.chunk as rc

    from experiment_server.recording.rerun_view import APP_ID, blueprint

    rec = rr.RecordingStream(APP_ID, recording_id=source.recording_id, send_properties=False)
    try:
        rec.set_sinks(rr.GrpcSink(url), default_blueprint=blueprint())
        rec.send_recording_name(source.name)
        if source.start_unix_ns is not None:
            rec.send_recording_start_time_nanos(source.start_unix_ns)
        rec.send_chunks(rc.RrdReader(str(rrd)).store())
        waited = 0
        while True:
            try:
                rec.flush(timeout_sec=2.0)
                break
            except RuntimeError as exc:
                why = failed()
                if why is not None:
                    raise RuntimeError(why) from exc
                waited += 2
                if waited % 10 == 0:
                    say(f"  still sending {source.name} to {url} ({exc}) ...")
    finally:
        if failed() is None:
            rec.disconnect()


def shown(path: Path) -> str:
    """A path as printed: relative to the current directory when inside it, else absolute."""
    absolute = Path(os.path.abspath(path))
    try:
        return str(absolute.relative_to(Path.cwd()))
    except ValueError:
        return str(absolute)
