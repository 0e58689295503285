"""The study database: SQLite in WAL mode, one file per data directory (`DATA/study.db`).

Why SQLite: it is embedded (nothing to install or run), a commit is atomic and durable
(`synchronous=FULL` fsyncs the WAL at every commit), and a reader (export, `participant
list`) never blocks the running server. The schema is documented in docs/running-a-study.md;
`SCHEMA_VERSION` is stored in `meta` and checked on open.

Crash safety rests on one rule kept by the runner: every step of the session engine (its
records and its new snapshot) is committed here in ONE transaction (`commit_step`) before any
of the step's actions is performed. A crash before the commit loses a step whose effects never
happened; a crash after it finds the step on disk. Constraints make "counted twice" impossible
rather than unlikely: one row per (session, set, task, attempt), at most one *completed* attempt
per (session, set, task), one TLX per (session, set), one answer per (session, questionnaire,
item).

Privacy: there is no column for a name or any personal data; participants are pseudonyms
(see participants.py). `secure_delete` makes SQLite overwrite deleted rows, so a withdrawn
participant's answers do not linger in free pages.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path, PureWindowsPath
from typing import Any

from experiment_server.session import (
    ConsentRecord,
    EventRecord,
    OperatorRecord,
    SessionEnd,
    SetBegin,
    SetEnd,
    SurveyRecord,
    TlxRecord,
    TrialEnd,
    TrialStart,
)

__all__ = ["DB_NAME", "SCHEMA", "SCHEMA_VERSION", "DbError", "SessionRow", "StudyDb"]

DB_NAME = "study.db"
SCHEMA_VERSION = 1

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS participants (
    participant_id  TEXT PRIMARY KEY,               -- pseudonym made by the server (P-XXXXXX)
    enrolment_index INTEGER NOT NULL UNIQUE,        -- 0, 1, ... in enrolment order (Latin square row)
    study_name      TEXT NOT NULL,
    created_utc     TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS consents (
    participant_id TEXT NOT NULL REFERENCES participants ON DELETE CASCADE,
    session_id     TEXT NOT NULL REFERENCES sessions ON DELETE CASCADE,
    form_version   TEXT NOT NULL,
    given_utc      TEXT NOT NULL,
    given_ns       INTEGER NOT NULL,                -- server monotonic clock
    PRIMARY KEY (participant_id, session_id)
);
CREATE TABLE IF NOT EXISTS sessions (
    session_id     TEXT PRIMARY KEY,                -- S-YYYYMMDD-NNN
    participant_id TEXT NOT NULL REFERENCES participants ON DELETE CASCADE,
    study_name     TEXT NOT NULL,
    study_version  INTEGER NOT NULL,
    study_file     TEXT NOT NULL,                   -- the study file's name only (a path may hold a user name)
    study_sha256   TEXT NOT NULL,
    study_text     TEXT NOT NULL,                   -- the study file itself: resume uses this copy
    time_scale     REAL NOT NULL,
    plan           TEXT NOT NULL,                   -- SessionPlan JSON, saved before the first trial
    plan_seed      TEXT NOT NULL,                   -- the participant's 128-bit plan seed (decimal)
    status         TEXT NOT NULL CHECK (status IN ('running', 'completed', 'ended_early')),
    state          TEXT NOT NULL,                   -- engine state, for listing
    snapshot       TEXT NOT NULL,                   -- engine context JSON (the resume point)
    steps          INTEGER NOT NULL DEFAULT 0,      -- engine steps committed
    created_utc    TEXT NOT NULL,
    updated_utc    TEXT NOT NULL,
    ended_utc      TEXT
);
CREATE TABLE IF NOT EXISTS plans (
    session_id          TEXT NOT NULL REFERENCES sessions ON DELETE CASCADE,
    set_index           INTEGER NOT NULL,           -- 0-based
    condition           TEXT NOT NULL,
    counts_for_analysis INTEGER NOT NULL,
    rank                INTEGER NOT NULL,           -- rank of the task order among the valid sets
    tasks               TEXT NOT NULL,              -- JSON list of task names in order
    goals               TEXT NOT NULL,              -- JSON list of [x, y, yaw] world goals
    PRIMARY KEY (session_id, set_index)
);
CREATE TABLE IF NOT EXISTS trials (
    trial_id            INTEGER PRIMARY KEY,
    session_id          TEXT NOT NULL REFERENCES sessions ON DELETE CASCADE,
    set_index           INTEGER NOT NULL,
    task_index          INTEGER NOT NULL,
    task                TEXT NOT NULL,
    attempt             INTEGER NOT NULL,           -- 1, 2, ... per (set, task)
    condition           TEXT NOT NULL,
    counts_for_analysis INTEGER NOT NULL,
    status              TEXT NOT NULL CHECK (status IN ('running', 'completed', 'aborted')),
    abort_reason        TEXT,                       -- operator_abort, paused, headset_dropped, ...
    go_ns               INTEGER NOT NULL,
    go_utc              TEXT NOT NULL,
    completed_ns        INTEGER,                    -- CMO entered the tolerance (completion time = this - go_ns)
    confirmed_ns        INTEGER,                    -- the dwell was met
    ended_ns            INTEGER,
    ended_utc           TEXT,
    goal_x REAL NOT NULL, goal_y REAL NOT NULL, goal_yaw REAL NOT NULL,
    start_x REAL NOT NULL, start_y REAL NOT NULL,   -- planned start: the previous goal (the centre first)
    go_cmo_x REAL, go_cmo_y REAL, go_cmo_yaw REAL,  -- measured CMO at go (NULL if no pose had arrived)
    path_length_m       REAL,
    UNIQUE (session_id, set_index, task_index, attempt)
);
CREATE UNIQUE INDEX IF NOT EXISTS one_completion_per_task
    ON trials (session_id, set_index, task_index) WHERE status = 'completed';
CREATE TABLE IF NOT EXISTS tlx (
    session_id      TEXT NOT NULL REFERENCES sessions ON DELETE CASCADE,
    set_index       INTEGER NOT NULL,
    condition       TEXT NOT NULL,
    mental INTEGER NOT NULL, physical INTEGER NOT NULL, temporal INTEGER NOT NULL,
    performance INTEGER NOT NULL, effort INTEGER NOT NULL, frustration INTEGER NOT NULL,
    weighted        INTEGER NOT NULL,               -- 1 when weights (from the pairs) score this set
    pairs_shown     TEXT NOT NULL,                  -- JSON [[left, right], ...] as shown (empty if not asked)
    choices         TEXT NOT NULL,                  -- JSON [pick, ...], one per pair shown
    weights         TEXT,                           -- JSON {subscale: 0..5}
    raw_score       REAL NOT NULL,
    weighted_score  REAL,
    scoring_version INTEGER NOT NULL,
    source          TEXT NOT NULL,                  -- headset | console
    answered_ns     INTEGER NOT NULL,
    answered_utc    TEXT NOT NULL,
    PRIMARY KEY (session_id, set_index)
);
CREATE TABLE IF NOT EXISTS survey_answers (
    session_id    TEXT NOT NULL REFERENCES sessions ON DELETE CASCADE,
    questionnaire TEXT NOT NULL,                    -- pre | post
    item_id       TEXT NOT NULL,
    scale         TEXT NOT NULL,
    value         INTEGER NOT NULL,
    anchor_low    TEXT NOT NULL,
    anchor_high   TEXT NOT NULL,
    source        TEXT NOT NULL,
    answered_ns   INTEGER NOT NULL,
    answered_utc  TEXT NOT NULL,
    PRIMARY KEY (session_id, questionnaire, item_id)
);
CREATE TABLE IF NOT EXISTS events (
    event_id   INTEGER PRIMARY KEY,
    session_id TEXT NOT NULL REFERENCES sessions ON DELETE CASCADE,
    t_ns       INTEGER NOT NULL,
    utc        TEXT NOT NULL,
    event      TEXT NOT NULL,
    state      TEXT NOT NULL,
    detail     TEXT NOT NULL                        -- JSON
);
CREATE TABLE IF NOT EXISTS operator_actions (
    action_id  INTEGER PRIMARY KEY,
    session_id TEXT NOT NULL REFERENCES sessions ON DELETE CASCADE,
    t_ns       INTEGER NOT NULL,
    utc        TEXT NOT NULL,
    action     TEXT NOT NULL,
    args       TEXT NOT NULL,                       -- JSON
    ok         INTEGER NOT NULL,
    reason     TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS events_by_session ON events (session_id, event_id);
CREATE INDEX IF NOT EXISTS actions_by_session ON operator_actions (session_id, action_id);
"""

# Tables that hold one participant's data, child tables first (what withdraw deletes and counts).
PARTICIPANT_TABLES: tuple[str, ...] = ("trials", "tlx", "survey_answers", "events", "operator_actions",
                                       "plans", "consents", "sessions", "participants")


class DbError(RuntimeError):
    """The database cannot be used as asked (the message says what to do)."""


@dataclass(frozen=True)
class SessionRow:
    session_id: str
    participant_id: str
    study_name: str
    study_version: int
    study_file: str
    study_sha256: str
    study_text: str
    time_scale: float
    plan: dict[str, Any]
    plan_seed: str
    status: str
    state: str
    snapshot: dict[str, Any]
    steps: int
    created_utc: str
    updated_utc: str
    ended_utc: str | None


def _json(value: Any) -> str:
    return json.dumps(value, separators=(",", ":"), sort_keys=True, allow_nan=False)


class StudyDb:
    """One connection to the study database of a data directory."""

    def __init__(self, path: str | Path, *, create: bool = True) -> None:
        self.path = Path(path)
        if not create and not self.path.exists():
            raise DbError(f"no study database at {self.path}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._db = sqlite3.connect(str(self.path), timeout=10.0, isolation_level=None)
            self._db.row_factory = sqlite3.Row
            for pragma in ("journal_mode=WAL", "synchronous=FULL", "foreign_keys=ON", "secure_delete=ON",
                           "busy_timeout=10000"):
                self._db.execute(f"PRAGMA {pragma}")
            self._init_schema()
        except sqlite3.DatabaseError as exc:
            raise DbError(f"{self.path}: not a usable study database ({exc})") from None

    def _init_schema(self) -> None:
        # executescript() issues its own COMMIT, so the schema is created outside transaction().
        self._db.executescript(SCHEMA)
        row = self._db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        if row is None:
            with self.transaction() as tx:
                tx.execute("INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
                tx.execute("INSERT OR IGNORE INTO meta VALUES ('next_enrolment_index', '0')")
        elif int(row["value"]) != SCHEMA_VERSION:
            raise DbError(f"{self.path}: schema version {row['value']}, this comanip reads {SCHEMA_VERSION}")

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> StudyDb:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """BEGIN IMMEDIATE ... COMMIT (or ROLLBACK on any exception)."""
        self._db.execute("BEGIN IMMEDIATE")
        try:
            yield self._db
        except BaseException:
            self._db.execute("ROLLBACK")
            raise
        self._db.execute("COMMIT")

    def query(self, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]:
        return self._db.execute(sql, params).fetchall()

    # -- study binding and participants ----------------------------------------------------

    def bind_study(self, study_name: str) -> None:
        """A data directory holds one study; refuse to mix two (the enrolment order is per study)."""
        with self.transaction() as tx:
            row = tx.execute("SELECT value FROM meta WHERE key = 'study_name'").fetchone()
            if row is None:
                tx.execute("INSERT INTO meta VALUES ('study_name', ?)", (study_name,))
            elif row["value"] != study_name:
                raise DbError(f"{self.path} belongs to study {row['value']!r}, not {study_name!r}; "
                              "use another --data directory for another study")

    def study_name(self) -> str | None:
        row = self._db.execute("SELECT value FROM meta WHERE key = 'study_name'").fetchone()
        return None if row is None else row["value"]

    def add_participant(self, participant_id: str, study_name: str, utc: str) -> int:
        """Register a pseudonym; returns its enrolment index (never reused, even after withdrawal)."""
        with self.transaction() as tx:
            if tx.execute("SELECT 1 FROM participants WHERE participant_id = ?", (participant_id,)).fetchone():
                raise DbError(f"participant {participant_id} already exists")
            index = int(tx.execute("SELECT value FROM meta WHERE key = 'next_enrolment_index'").fetchone()["value"])
            tx.execute("INSERT INTO participants VALUES (?, ?, ?, ?)", (participant_id, index, study_name, utc))
            tx.execute("UPDATE meta SET value = ? WHERE key = 'next_enrolment_index'", (str(index + 1),))
        return index

    def participant(self, participant_id: str) -> sqlite3.Row | None:
        return self._db.execute("SELECT * FROM participants WHERE participant_id = ?", (participant_id,)).fetchone()

    def participants(self) -> list[sqlite3.Row]:
        return self.query("""
            SELECT p.participant_id, p.enrolment_index, p.created_utc,
                   (SELECT COUNT(*) FROM sessions s WHERE s.participant_id = p.participant_id) AS sessions,
                   (SELECT form_version || ' at ' || given_utc FROM consents c
                     WHERE c.participant_id = p.participant_id ORDER BY given_ns DESC LIMIT 1) AS consent
              FROM participants p ORDER BY p.enrolment_index""")

    def used_ranks(self) -> list[int]:
        """Ranks of every set planned so far in this database (for no reuse across participants)."""
        return [int(r["rank"]) for r in self.query("SELECT rank FROM plans")]

    def delete_participant(self, participant_id: str) -> dict[str, int]:
        """Remove every row of one participant; returns rows removed per table."""
        removed: dict[str, int] = {}
        with self.transaction() as tx:
            sessions = [r["session_id"] for r in tx.execute(
                "SELECT session_id FROM sessions WHERE participant_id = ?", (participant_id,))]
            marks = ",".join("?" * len(sessions))
            for table in PARTICIPANT_TABLES:
                if table == "participants":
                    cur = tx.execute("DELETE FROM participants WHERE participant_id = ?", (participant_id,))
                elif table in ("consents", "sessions"):
                    cur = tx.execute(f"DELETE FROM {table} WHERE participant_id = ?", (participant_id,))  # noqa: S608
                elif sessions:
                    cur = tx.execute(f"DELETE FROM {table} WHERE session_id IN ({marks})", sessions)  # noqa: S608
                else:
                    removed[table] = 0
                    continue
                removed[table] = cur.rowcount
        # Old page images may sit in the WAL: checkpoint it into the (secure_delete) main file.
        self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        return removed

    # -- sessions --------------------------------------------------------------------------

    def new_session_id(self, date: str) -> str:
        """S-YYYYMMDD-NNN, numbered per day (no personal data in an id)."""
        prefix = f"S-{date}-"
        rows = self.query("SELECT session_id FROM sessions WHERE session_id LIKE ?", (prefix + "%",))
        used = {int(r["session_id"][len(prefix):]) for r in rows if r["session_id"][len(prefix):].isdigit()}
        return f"{prefix}{max(used, default=0) + 1:03d}"

    def create_session(self, *, session_id: str, participant_id: str, study_name: str, study_version: int,
                       study_file: str, study_sha256: str, study_text: str, time_scale: float,
                       plan: dict[str, Any], plan_seed: str, snapshot: dict[str, Any], utc: str) -> None:
        """The session and its whole plan, in one transaction, before anything runs. Of the study
        file only its name is kept (with its SHA-256 and text): its path may name the operator."""
        study_file = PureWindowsPath(study_file).name  # splits on / and on backslash alike
        with self.transaction() as tx:
            tx.execute(
                "INSERT INTO sessions (session_id, participant_id, study_name, study_version, study_file, "
                "study_sha256, study_text, time_scale, plan, plan_seed, status, state, snapshot, steps, "
                "created_utc, updated_utc) VALUES (?,?,?,?,?,?,?,?,?,?,'running',?,?,0,?,?)",
                (session_id, participant_id, study_name, study_version, study_file, study_sha256, study_text,
                 time_scale, _json(plan), plan_seed, snapshot["state"], _json(snapshot), utc, utc))
            for s in plan["sets"]:
                tx.execute("INSERT INTO plans VALUES (?,?,?,?,?,?,?)", (
                    session_id, s["set_index"], s["condition"], int(s["counts_for_analysis"]), s["rank"],
                    _json([t["task"] for t in s["tasks"]]),
                    _json([[t["goal"]["x"], t["goal"]["y"], t["goal"]["yaw"]] for t in s["tasks"]])))

    def session(self, session_id: str) -> SessionRow | None:
        r = self._db.execute("SELECT * FROM sessions WHERE session_id = ?", (session_id,)).fetchone()
        if r is None:
            return None
        return SessionRow(
            session_id=r["session_id"], participant_id=r["participant_id"], study_name=r["study_name"],
            study_version=r["study_version"], study_file=r["study_file"], study_sha256=r["study_sha256"],
            study_text=r["study_text"], time_scale=r["time_scale"], plan=json.loads(r["plan"]),
            plan_seed=r["plan_seed"], status=r["status"], state=r["state"], snapshot=json.loads(r["snapshot"]),
            steps=r["steps"], created_utc=r["created_utc"], updated_utc=r["updated_utc"], ended_utc=r["ended_utc"])

    def sessions(self, participant_id: str | None = None) -> list[sqlite3.Row]:
        sql = """SELECT s.session_id, s.participant_id, s.status, s.state, s.created_utc, s.updated_utc,
                        s.time_scale,
                        (SELECT COUNT(*) FROM trials t WHERE t.session_id = s.session_id AND t.status = 'completed')
                            AS completed_trials,
                        (SELECT COUNT(*) FROM tlx x WHERE x.session_id = s.session_id) AS tlx
                   FROM sessions s"""
        if participant_id is None:
            return self.query(sql + " ORDER BY s.created_utc, s.session_id")
        return self.query(sql + " WHERE s.participant_id = ? ORDER BY s.created_utc", (participant_id,))

    def commit_step(self, session_id: str, snapshot: dict[str, Any], records: Iterable[Any], *,
                    now_ns: int, utc: str) -> None:
        """One engine step: its records and the new snapshot, atomically."""
        with self.transaction() as tx:
            sess = tx.execute("SELECT participant_id FROM sessions WHERE session_id = ?", (session_id,)).fetchone()
            if sess is None:
                raise DbError(f"session {session_id} no longer exists (was the participant withdrawn?)")
            for rec in records:
                self._write(tx, session_id, sess["participant_id"], rec, now_ns, utc)
            tx.execute("UPDATE sessions SET snapshot = ?, state = ?, steps = steps + 1, updated_utc = ? "
                       "WHERE session_id = ?", (_json(snapshot), snapshot["state"], utc, session_id))

    def _write(self, tx: sqlite3.Connection, sid: str, pid: str, rec: Any, now_ns: int, utc: str) -> None:
        if isinstance(rec, EventRecord):
            tx.execute("INSERT INTO events (session_id, t_ns, utc, event, state, detail) VALUES (?,?,?,?,?,?)",
                       (sid, now_ns, utc, rec.event, rec.state, _json(rec.detail)))
        elif isinstance(rec, OperatorRecord):
            tx.execute("INSERT INTO operator_actions (session_id, t_ns, utc, action, args, ok, reason) "
                       "VALUES (?,?,?,?,?,?,?)", (sid, now_ns, utc, rec.action, _json(rec.args), int(rec.ok), rec.reason))
        elif isinstance(rec, ConsentRecord):
            tx.execute("INSERT INTO consents VALUES (?,?,?,?,?)", (pid, sid, rec.form_version, utc, rec.t_ns))
        elif isinstance(rec, TrialStart):
            plan = tx.execute("SELECT counts_for_analysis FROM plans WHERE session_id = ? AND set_index = ?",
                              (sid, rec.set_index)).fetchone()
            cmo = rec.cmo_at_go or (None, None, None)
            tx.execute(
                "INSERT INTO trials (session_id, set_index, task_index, task, attempt, condition, "
                "counts_for_analysis, status, go_ns, go_utc, goal_x, goal_y, goal_yaw, start_x, start_y, "
                "go_cmo_x, go_cmo_y, go_cmo_yaw) VALUES (?,?,?,?,?,?,?,'running',?,?,?,?,?,?,?,?,?,?)",
                (sid, rec.set_index, rec.task_index, rec.task, rec.attempt, rec.condition,
                 int(plan["counts_for_analysis"]), rec.go_ns, utc, *rec.goal, *rec.planned_start, *cmo))
        elif isinstance(rec, TrialEnd):
            cur = tx.execute(
                "UPDATE trials SET status = ?, abort_reason = ?, completed_ns = ?, confirmed_ns = ?, ended_ns = ?, "
                "ended_utc = ?, path_length_m = ? WHERE session_id = ? AND set_index = ? AND task_index = ? "
                "AND attempt = ? AND status = 'running'",
                (rec.status, rec.reason or None, rec.completed_ns, rec.confirmed_ns, rec.ended_ns, utc,
                 rec.path_length_m, sid, rec.set_index, rec.task_index, rec.attempt))
            if cur.rowcount != 1:
                raise DbError(f"no running attempt {rec.attempt} of set {rec.set_index} task {rec.task_index} "
                              f"in session {sid}")
        elif isinstance(rec, TlxRecord):
            cond = tx.execute("SELECT condition FROM plans WHERE session_id = ? AND set_index = ?",
                              (sid, rec.set_index)).fetchone()["condition"]
            r = rec.ratings
            tx.execute("INSERT INTO tlx VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)", (
                sid, rec.set_index, cond, r["mental"], r["physical"], r["temporal"], r["performance"], r["effort"],
                r["frustration"], int(rec.weights is not None), _json(rec.pairs_shown), _json(rec.choices),
                None if rec.weights is None else _json(rec.weights), rec.raw_score, rec.weighted_score,
                rec.scoring_version, rec.source, rec.t_ns, utc))
        elif isinstance(rec, SurveyRecord):
            for item_id, scale, value, lo, hi in rec.answers:
                tx.execute("INSERT INTO survey_answers VALUES (?,?,?,?,?,?,?,?,?,?)",
                           (sid, rec.questionnaire, item_id, scale, value, lo, hi, rec.source, rec.t_ns, utc))
        elif isinstance(rec, SetBegin):
            tx.execute("INSERT INTO events (session_id, t_ns, utc, event, state, detail) VALUES (?,?,?,?,?,?)",
                       (sid, now_ns, utc, "set_begin", "applying_condition",
                        _json({"set_index": rec.set_index, "condition": rec.condition})))
        elif isinstance(rec, SetEnd):
            tx.execute("INSERT INTO events (session_id, t_ns, utc, event, state, detail) VALUES (?,?,?,?,?,?)",
                       (sid, now_ns, utc, "set_end", "support_return", _json({"set_index": rec.set_index})))
        elif isinstance(rec, SessionEnd):
            tx.execute("UPDATE sessions SET status = ?, ended_utc = ? WHERE session_id = ?", (rec.status, utc, sid))
        else:
            raise TypeError(f"unknown record {rec!r}")
