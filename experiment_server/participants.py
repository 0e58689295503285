"""Pseudonymous participants: ids made by the server, and withdrawal on request.

An id is `P-` + five random Crockford base-32 characters + one check character (e.g.
P-7K3QHX). It is drawn with `secrets`, so it cannot be derived from anything about the person,
and the check character catches a mistyped id at the console. Nothing else about a participant
is stored: no name, no contact, no demographics; consent is recorded per session as the form
version and the time (the `consents` table). A lab that needs to link an id to a person keeps
that key on paper or in its own protected system, outside the data directory.

Withdrawal deletes every database row of the participant and every file of their sessions (the
session folder: session.mcap, session.rrd, plan, manifest, tables/, alignment), and returns what
was removed so the operator can confirm it to the participant. Tables written outside the session
folders by `comanip export` and `comanip analyze`, and recordings written elsewhere by
`comanip replay -o` or `comanip recover -o`, are not deleted (they are the operator's copies,
possibly shared): the data directory records where they were written (sessions.record_output),
and the withdrawal lists each such folder that still names the person or one of their sessions,
and each such recording file that still exists, so the operator can delete it (or write the
tables again without them).
"""

from __future__ import annotations

import secrets
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from experiment_server.db import StudyDb
from experiment_server.sessions import Output, SessionLock, forget_outputs, outputs_holding, session_dir

__all__ = ["ID_ALPHABET", "ParticipantError", "Withdrawal", "check_participant_id", "held_elsewhere",
           "new_participant_id", "withdraw"]

ID_ALPHABET = "0123456789ABCDEFGHJKMNPQRSTVWXYZ"  # Crockford base 32: no I, L, O, U
_BODY = 5


class ParticipantError(ValueError):
    """A participant id or request that cannot be honoured (the message says why)."""


def _check_char(body: str) -> str:
    total = sum((i + 1) * ID_ALPHABET.index(c) for i, c in enumerate(body))
    return ID_ALPHABET[total % len(ID_ALPHABET)]


def new_participant_id(choice: Callable[[str], str] = secrets.choice) -> str:
    """A fresh pseudonym; `choice` draws one character (a seeded generator's for simulated people)."""
    body = "".join(choice(ID_ALPHABET) for _ in range(_BODY))
    return f"P-{body}{_check_char(body)}"


def check_participant_id(text: str) -> str:
    """The canonical id (upper case), or ParticipantError saying what is wrong with it."""
    t = text.strip().upper()
    if not t.startswith("P-") or len(t) != 2 + _BODY + 1 or any(c not in ID_ALPHABET for c in t[2:]):
        raise ParticipantError(f"{text!r} is not a participant id (P- followed by 6 characters, e.g. P-7K3QHX)")
    if _check_char(t[2:-1]) != t[-1]:
        raise ParticipantError(f"{text!r}: the check character does not match; is the id mistyped?")
    return t


@dataclass(frozen=True)
class Withdrawal:
    participant_id: str
    rows: dict[str, int]
    folders: tuple[str, ...]
    files: int
    elsewhere: tuple[Output, ...] = ()

    def summary(self) -> str:
        rows = ", ".join(f"{n} {t}" for t, n in self.rows.items() if n)
        lines = [f"withdrew {self.participant_id}: removed {rows or 'no rows'} from the study database"]
        if self.folders:
            lines.append(f"deleted {self.files} file(s) in {len(self.folders)} session folder(s): " + ", ".join(self.folders))
        else:
            lines.append("no session folders on disk")
        lines += held_elsewhere(self.elsewhere)
        return "\n".join(lines)


def held_elsewhere(outputs: tuple[Output, ...] | list[Output]) -> list[str]:
    """Lines naming the export and analysis folders that still hold a participant's rows."""
    if not outputs:
        return []
    lines = []
    folders = [o for o in outputs if o.kind != "recording"]
    files = [o for o in outputs if o.kind == "recording"]
    what = {"export": "comanip export", "analysis": "comanip analyze", "recording": "comanip replay/recover -o"}
    if folders:
        lines.append(f"{len(folders)} folder(s) written earlier still hold their rows; delete each, or write it again "
                     "without them (`comanip export` / `comanip analyze`):")
        lines += [f"  {o.path}  ({what.get(o.kind, o.kind)}, {o.utc})" for o in folders]
    if files:
        lines.append(f"{len(files)} recording file(s) written outside the session folders still hold their "
                     "session; delete each:")
        lines += [f"  {o.path}  ({what['recording']} of {', '.join(o.sessions)}, {o.utc})" for o in files]
    return lines


def withdraw(db: StudyDb, data_dir: Path, participant_id: str) -> Withdrawal:
    """Delete everything of one participant. Refused while a server runs one of their sessions."""
    pid = check_participant_id(participant_id)
    if db.participant(pid) is None:
        raise ParticipantError(f"no participant {pid} in {db.path}")
    sessions = [r["session_id"] for r in db.sessions(pid)]
    locks = []
    try:
        for sid in sessions:
            lock = SessionLock(session_dir(data_dir, sid))
            if not lock.acquire():
                raise ParticipantError(f"session {sid} of {pid} is being run by a server (pid {lock.holder()}); "
                                       "stop it first")
            locks.append(lock)
        elsewhere = tuple(outputs_holding(data_dir, pid, sessions))
        rows = db.delete_participant(pid)
        folders, files = [], 0
        for sid in sessions:
            folder = session_dir(data_dir, sid)
            if folder.exists():
                files += sum(1 for p in folder.rglob("*") if p.is_file() and p.name != SessionLock.NAME)
                folders.append(str(folder))
    finally:
        for lock in locks:
            lock.release()
    for folder in folders:
        shutil.rmtree(folder)
    forget_outputs(data_dir, sessions)
    return Withdrawal(pid, rows, tuple(folders), files, elsewhere)
