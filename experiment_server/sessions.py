"""The data directory and its session folders; making and reopening a session.

Layout (documented in docs/running-a-study.md)::

    DATA/study.db                      the study database (db.py), the record of truth
    DATA/outputs.jsonl                 where `comanip export` and `comanip analyze` wrote tables from
                                       which sessions (record_output), so a withdrawal can say which
                                       of those folders still hold the person's rows
    DATA/sessions/<session_id>/
        plan.json                      the saved plan (also in the database)
        manifest.json                  provenance (written by the recorder)
        session.mcap, session.rrd      every message (written by the recorder)
        tables/*.csv                   tidy tables, written when the session ends (export.py)
        .lock                          held (flock) by the server running the session

A session is made once (`create_session`): its plan is drawn from the study seed and the
participant and saved, with the study file's text, before anything runs. Reopening it
(`open_session`) reads both back; nothing is drawn again.
"""

from __future__ import annotations

import fcntl
import json
import os
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from experiment_server.db import DB_NAME, DbError, SessionRow, StudyDb
from experiment_server.plan import SessionPlan, make_plan
from experiment_server.session import Engine
from experiment_server.study import Study, StudyError, load_study_text

__all__ = ["OUTPUTS_NAME", "OpenSession", "Output", "SessionError", "SessionLock", "create_session", "db_path",
           "forget_outputs", "open_session", "outputs_holding", "record_analysis", "record_output", "session_dir",
           "utc_now", "write_json_atomic"]

OUTPUTS_NAME = "outputs.jsonl"
_SCAN_BYTES = 64 * 1024 * 1024  # files larger than this are not searched for ids (no table is that big)


class SessionError(RuntimeError):
    """A session that cannot be made or reopened as asked."""


def db_path(data_dir: Path) -> Path:
    return Path(data_dir) / DB_NAME


def session_dir(data_dir: Path, session_id: str) -> Path:
    return Path(data_dir) / "sessions" / session_id


def utc_now() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def write_json_atomic(path: Path, obj: object) -> None:
    """temp file in the same folder -> fsync -> rename -> fsync the folder."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=2, sort_keys=True)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@dataclass(frozen=True)
class Output:
    """A folder `comanip export` or `comanip analyze` wrote from some sessions, or a recording file
    `comanip replay -o` / `comanip recover -o` wrote outside the session folder."""

    kind: str  # export | analysis | recording
    path: str
    sessions: tuple[str, ...]
    utc: str


def record_output(data_dir: Path, kind: str, out: Path, session_ids: list[str] | tuple[str, ...]) -> None:
    """Append where tables of these sessions were written (one JSON line, appended atomically)."""
    line = json.dumps({"kind": kind, "path": str(Path(out).resolve()), "sessions": sorted(set(session_ids)),
                       "utc": utc_now()}, sort_keys=True) + "\n"
    fd = os.open(Path(data_dir) / OUTPUTS_NAME, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line.encode("utf-8"))
        os.fsync(fd)
    finally:
        os.close(fd)


def record_analysis(out: Path, session_folders: list[Path]) -> None:
    """`comanip analyze` read these session folders (DATA/sessions/ID) into `out`: record it in
    each one's data directory. Folders outside a data directory are not recorded."""
    by_data: dict[Path, list[str]] = {}
    for folder in session_folders:
        folder = Path(folder).resolve()
        data = folder.parent.parent
        if folder.parent.name == "sessions" and (data / DB_NAME).exists():
            by_data.setdefault(data, []).append(folder.name)
    for data, sids in by_data.items():
        record_output(data, "analysis", out, sids)


def record_recording_copy(out: Path, source_mcap: Path) -> None:
    """`comanip replay -o` / `comanip recover -o` wrote a recording of the session whose MCAP is
    `source_mcap` to `out`: record it in that session's data directory (a withdrawal names the file)."""
    folder = Path(source_mcap).resolve().parent
    data = folder.parent.parent
    if folder.parent.name == "sessions" and (data / DB_NAME).exists():
        if Path(out).resolve().parent != folder:  # a file in the session folder goes with it
            record_output(data, "recording", out, [folder.name])


def _outputs(data_dir: Path) -> list[Output]:
    path = Path(data_dir) / OUTPUTS_NAME
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        return []
    out = []
    for line in lines:
        try:
            d = json.loads(line)
            out.append(Output(str(d["kind"]), str(d["path"]), tuple(d["sessions"]), str(d["utc"])))
        except (ValueError, KeyError, TypeError):
            continue  # a line cut by a crash: skip it
    return out


def _mentions(folder: Path, needles: tuple[str, ...]) -> bool:
    for p in folder.rglob("*"):
        try:
            if p.is_file() and p.stat().st_size <= _SCAN_BYTES:
                text = p.read_bytes()
                if any(n.encode() in text for n in needles):
                    return True
        except OSError:
            continue
    return False


def outputs_holding(data_dir: Path, participant_id: str, session_ids: list[str]) -> list[Output]:
    """The recorded export and analysis folders written from these sessions that still exist and
    still name the participant or one of the sessions in a file (newest first, one per folder)."""
    wanted = set(session_ids)
    seen: dict[str, Output] = {}
    for o in _outputs(data_dir):
        if wanted & set(o.sessions):
            seen[o.path] = o
    needles = (participant_id, *session_ids)
    # A recording copy is one session's, compressed (nothing to grep): listed while the file exists.
    return [o for o in sorted(seen.values(), key=lambda o: o.utc, reverse=True)
            if (o.kind == "recording" and Path(o.path).is_file())
            or (Path(o.path).is_dir() and _mentions(Path(o.path), needles))]


def forget_outputs(data_dir: Path, session_ids: list[str]) -> None:
    """Drop these sessions from the record of outputs (a withdrawn participant's)."""
    path = Path(data_dir) / OUTPUTS_NAME
    if not path.exists():
        return
    gone = set(session_ids)
    kept = []
    for o in _outputs(data_dir):
        rest = [s for s in o.sessions if s not in gone]
        if rest:
            kept.append(json.dumps({"kind": o.kind, "path": o.path, "sessions": rest, "utc": o.utc}, sort_keys=True))
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(line + "\n" for line in kept), encoding="utf-8")
    os.replace(tmp, path)


class SessionLock:
    """An advisory lock on a session folder, held by the one server running it. The kernel
    drops it when that process dies (even by SIGKILL), so a crashed session can be resumed."""

    NAME = ".lock"

    def __init__(self, folder: Path) -> None:
        self.path = Path(folder) / self.NAME
        self._fd: int | None = None

    def acquire(self) -> bool:
        if not self.path.parent.exists():
            return True  # nothing on disk to protect
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return False
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self._fd = fd
        return True

    def holder(self) -> str:
        try:
            return self.path.read_text().strip() or "?"
        except OSError:
            return "?"

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


@dataclass
class OpenSession:
    """Everything a runner needs about one session, read back from the database."""

    row: SessionRow
    study: Study
    plan: SessionPlan
    folder: Path

    @property
    def session_id(self) -> str:
        return self.row.session_id

    @property
    def participant_id(self) -> str:
        return self.row.participant_id

    def engine(self) -> Engine:
        snapshot = None if self.row.steps == 0 else self.row.snapshot
        return Engine(self.study, self.plan, session_id=self.session_id, participant_id=self.participant_id,
                      snapshot=snapshot)


def create_session(db: StudyDb, data_dir: Path, study: Study, participant_id: str, *,
                   another: bool = False) -> OpenSession:
    """Make a session: draw and save the plan (and the study text) before the first trial.

    A participant's second session is refused unless `another` says it is meant: the usual
    mistake is starting anew what should be resumed, which would duplicate the participant."""
    db.bind_study(study.name)
    p = db.participant(participant_id)
    if p is None:
        raise SessionError(f"no participant {participant_id}; make one with `comanip participant new`")
    existing = db.sessions(participant_id)
    if existing and not another:
        last = existing[-1]
        raise SessionError(f"participant {participant_id} already has session {last['session_id']} "
                           f"({last['status']}); resume it with `comanip session resume {last['session_id']}`, "
                           "or pass --another-session for a deliberate second session")
    plan = make_plan(study, participant_id, int(p["enrolment_index"]), db.used_ranks())
    date = time.strftime("%Y%m%d", time.gmtime())
    session_id = db.new_session_id(date)
    engine = Engine(study, plan, session_id=session_id, participant_id=participant_id)
    utc = utc_now()
    db.create_session(session_id=session_id, participant_id=participant_id, study_name=study.name,
                      study_version=study.version, study_file=study.source, study_sha256=study.digest,
                      study_text=study.text, time_scale=study.time_scale, plan=plan.to_dict(),
                      plan_seed=str(plan.participant_plan.seed), snapshot=engine.snapshot(), utc=utc)
    folder = session_dir(data_dir, session_id)
    folder.mkdir(parents=True, exist_ok=True)
    write_json_atomic(folder / "plan.json", plan.to_dict())
    return OpenSession(db.session(session_id), study, plan, folder)  # type: ignore[arg-type]


def open_session(db: StudyDb, data_dir: Path, session_id: str, *, study: Study | None = None,
                 time_scale: float | None = None) -> OpenSession:
    """Reopen a session from the database; the study is the copy stored with it.

    A study file given again must be the same file (same SHA-256); a time scale given again must
    be the same one, so a resumed session runs exactly as it began.
    """
    row = db.session(session_id)
    if row is None:
        raise SessionError(f"no session {session_id} in {db.path}")
    if study is not None and study.digest != row.study_sha256:
        raise SessionError(f"{study.source} is not the study file session {session_id} began with "
                           f"(SHA-256 {study.digest[:12]}... vs {row.study_sha256[:12]}...); leave --study out to "
                           "resume with the copy stored in the database")
    if time_scale is not None and abs(time_scale - row.time_scale) > 1e-12:
        raise SessionError(f"session {session_id} runs at time scale {row.time_scale:g}, not {time_scale:g}")
    try:
        stored = load_study_text(row.study_text, f"<study stored with {session_id}>").scaled(row.time_scale)
    except StudyError as exc:
        raise SessionError(f"the study stored with {session_id} no longer loads: {exc}") from None
    try:
        plan = SessionPlan.from_dict(row.plan)
    except (KeyError, TypeError, ValueError) as exc:
        raise SessionError(f"the plan stored with {session_id} is unreadable: {exc!r}") from None
    folder = session_dir(data_dir, session_id)
    folder.mkdir(parents=True, exist_ok=True)
    if not (folder / "plan.json").exists():
        write_json_atomic(folder / "plan.json", row.plan)
    return OpenSession(row, stored, plan, folder)


def open_db(data_dir: Path, *, create: bool = True) -> StudyDb:
    try:
        return StudyDb(db_path(data_dir), create=create)
    except DbError as exc:
        raise SessionError(str(exc)) from None
