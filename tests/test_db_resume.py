"""The study database: one transaction per step, constraints against double counting, resume
from the stored plan and snapshot, withdrawal, export, and the CLI around them. Real SQLite."""

from __future__ import annotations

import csv
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

import experiment_server.sessions as sessions_mod
from experiment_server.db import DbError, StudyDb
from experiment_server.export import export_tables
from experiment_server.participants import ParticipantError, check_participant_id, new_participant_id, withdraw
from experiment_server.session import Event, GatewaySeen, SessionEnd, TrialEnd
from experiment_server.sessions import SessionError, SessionLock, create_session, open_db, open_session, utc_now
from experiment_server.study import load_study

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "paper.yaml"
S = 1_000_000_000
ANALYSIS_TRIAL_COLUMNS = ["participant_id", "session_id", "set_index", "condition", "counts_for_analysis", "task",
                          "attempt", "status", "go_ns", "completed_ns", "goal_x", "goal_y", "goal_yaw", "start_x",
                          "start_y"]


@pytest.fixture()
def env(tmp_path):
    study = load_study(PAPER).scaled(0.01)
    db = open_db(tmp_path)
    db.bind_study(study.name)
    pid = new_participant_id()
    db.add_participant(pid, study.name, utc_now())
    yield study, db, tmp_path, pid
    db.close()


class Steps:
    """An engine whose every step is committed, as the runner does."""

    def __init__(self, db: StudyDb, opened) -> None:
        self.db, self.opened = db, opened
        self.engine = opened.engine()
        self.now = 100 * S
        self.gateway = None  # what tick() is told of the gateway's state

    def do(self, name: str, **args):
        self.now += 1_000_000
        step = self.engine.handle(Event(name, args), self.now)
        self.commit(step)
        return step

    def commit(self, step) -> None:
        if step.records or step.accepted:
            self.db.commit_step(self.opened.session_id, self.engine.snapshot(), step.records, now_ns=self.now,
                                utc=utc_now())

    def wait(self, seconds: float) -> None:
        self.now += int(seconds * S)
        at_start = self.engine.task_start or (0.0, 0.0, 0.0)  # the participant brings the CMO to each start
        for st in self.engine.tick(self.now, at_start, self.gateway):
            self.commit(st)

    def apply_condition(self, study) -> None:
        """Ack every gateway command of the condition change and let its waits pass."""
        while self.engine.change is not None:
            if self.engine.awaited_purpose is not None:
                assert self.do("gateway_ack", purpose=self.engine.awaited_purpose, ok=True).accepted
            else:
                self.wait(study.pause_s)

    def to_tasks(self, study) -> None:
        self.commit(self.engine.start(self.now))
        self.do("consent")
        self.do("survey_answered", questionnaire="pre", answers={i.id: 3 for i in study.pre.items})
        self.apply_condition(study)
        self.do("end_familiarization")
        self.apply_condition(study)
        self.do("headset_connected")
        self.do("gateway_ready")
        assert self.do("confirm_support_removed").accepted

    def complete_task(self, study) -> None:
        self.wait(study.pause_s + 0.001)
        t = self.engine.trial
        assert t is not None
        assert self.do("task_completed", set_index=t["set_index"], task_index=t["task_index"], attempt=t["attempt"],
                       entered_ns=self.now + 1, confirmed_ns=self.now + 1, path_length_m=1.0).accepted


def count(db: StudyDb, sql: str, *params) -> int:
    return db.query(sql, params)[0][0]


def test_the_database_is_sqlite_in_wal_mode_with_full_sync(env):
    _, db, tmp_path, _ = env
    assert db.query("PRAGMA journal_mode")[0][0] == "wal"
    assert db.query("PRAGMA synchronous")[0][0] == 2  # FULL
    assert db.query("PRAGMA foreign_keys")[0][0] == 1


def test_plan_is_saved_before_the_first_trial_and_never_made_again(env, monkeypatch):
    study, db, tmp_path, pid = env
    opened = create_session(db, tmp_path, study, pid)
    stored = db.session(opened.session_id)
    assert stored.plan == opened.plan.to_dict() and stored.steps == 0
    assert count(db, "SELECT COUNT(*) FROM plans WHERE session_id = ?", opened.session_id) == 16
    assert (opened.folder / "plan.json").exists()
    assert stored.study_text == PAPER.read_text(encoding="utf-8")

    def no_draws(*a, **k):
        raise AssertionError("a resumed session must not draw a plan")

    monkeypatch.setattr(sessions_mod, "make_plan", no_draws)
    again = open_session(db, tmp_path, opened.session_id)
    assert again.plan == opened.plan
    assert again.study.time_scale == study.time_scale


def test_a_step_is_all_or_nothing(env):
    study, db, tmp_path, pid = env
    opened = create_session(db, tmp_path, study, pid)
    st = Steps(db, opened)
    st.to_tasks(study)
    before = db.session(opened.session_id)
    bogus = TrialEnd(set_index=0, task_index=5, attempt=9, status="completed", ended_ns=1)
    with pytest.raises(DbError, match="no running attempt"):
        db.commit_step(opened.session_id, {**st.engine.snapshot(), "state": "ended"},
                       [SessionEnd("completed"), bogus], now_ns=1, utc=utc_now())
    after = db.session(opened.session_id)
    assert (after.status, after.state, after.steps, after.snapshot) == (before.status, before.state, before.steps,
                                                                        before.snapshot)


def test_nothing_can_be_counted_twice(env):
    study, db, tmp_path, pid = env
    opened = create_session(db, tmp_path, study, pid)
    st = Steps(db, opened)
    st.to_tasks(study)
    st.complete_task(study)
    con = sqlite3.connect(db.path)
    row = con.execute("SELECT * FROM trials WHERE status = 'completed'").fetchone()
    cols = [d[0] for d in con.execute("SELECT * FROM trials").description]
    dup = dict(zip(cols, row))
    dup.pop("trial_id")
    dup["attempt"] = 2
    with pytest.raises(sqlite3.IntegrityError):  # a second completed attempt of the same task
        con.execute(f"INSERT INTO trials ({','.join(dup)}) VALUES ({','.join('?' * len(dup))})", list(dup.values()))
    dup["attempt"], dup["status"] = 1, "aborted"
    with pytest.raises(sqlite3.IntegrityError):  # the same attempt twice
        con.execute(f"INSERT INTO trials ({','.join(dup)}) VALUES ({','.join('?' * len(dup))})", list(dup.values()))
    con.close()


def test_resume_from_the_database_restarts_the_running_task_as_a_new_attempt(env):
    study, db, tmp_path, pid = env
    opened = create_session(db, tmp_path, study, pid)
    st = Steps(db, opened)
    st.to_tasks(study)
    st.complete_task(study)
    st.complete_task(study)
    st.wait(study.pause_s + 0.001)
    running = st.engine.trial
    assert running is not None
    # the process dies here; a new one reads everything back from the database
    reopened = open_session(db, tmp_path, opened.session_id)
    st2 = Steps(db, reopened)
    assert st2.engine.state == "task_go"
    assert st2.do("restarted").accepted
    st2.gateway = GatewaySeen(1, "DISARMED")  # the condition is applied again before the session goes on
    st2.apply_condition(study)
    st2.do("headset_connected")
    st2.do("gateway_ready")
    assert st2.do("resume").accepted
    st2.complete_task(study)
    rows = db.query("SELECT task_index, attempt, status, abort_reason FROM trials ORDER BY trial_id")
    assert [tuple(r) for r in rows] == [(0, 1, "completed", None), (1, 1, "completed", None),
                                        (2, 1, "aborted", "server_restart"), (2, 2, "completed", None)]
    assert count(db, "SELECT COUNT(*) FROM trials WHERE status = 'running'") == 0


def test_open_session_refuses_another_study_file_or_time_scale(env, tmp_path):
    study, db, data, pid = env
    opened = create_session(db, data, study, pid)
    other = tmp_path / "other.yaml"
    other.write_text(PAPER.read_text().replace("seed: 20250101", "seed: 7"), encoding="utf-8")
    with pytest.raises(SessionError, match="not the study file"):
        open_session(db, data, opened.session_id, study=load_study(other))
    with pytest.raises(SessionError, match="time scale"):
        open_session(db, data, opened.session_id, time_scale=1.0)
    with pytest.raises(SessionError, match="no session"):
        open_session(db, data, "S-20000101-001")


def test_a_duplicate_participant_is_refused_and_changes_nothing(env):
    study, db, tmp_path, pid = env
    before = db.query("SELECT value FROM meta WHERE key = 'next_enrolment_index'")[0][0]
    with pytest.raises(DbError, match="already exists"):
        db.add_participant(pid, study.name, utc_now())
    assert db.query("SELECT value FROM meta WHERE key = 'next_enrolment_index'")[0][0] == before
    assert count(db, "SELECT COUNT(*) FROM participants") == 1


def test_a_second_session_for_a_participant_must_be_meant(env):
    study, db, tmp_path, pid = env
    first = create_session(db, tmp_path, study, pid)
    with pytest.raises(SessionError, match=f"already has session {first.session_id}.*resume"):
        create_session(db, tmp_path, study, pid)
    assert len(db.sessions(pid)) == 1
    second = create_session(db, tmp_path, study, pid, another=True)
    assert second.plan == first.plan  # the plan follows from (seed, participant): the same draw


def test_one_data_directory_holds_one_study(env):
    _, db, _, _ = env
    with pytest.raises(DbError, match="belongs to study"):
        db.bind_study("another-study")


def test_participant_ids_are_pseudonyms_with_a_check_character():
    ids = {new_participant_id() for _ in range(200)}
    assert len(ids) == 200
    for pid in list(ids)[:20]:
        assert check_participant_id(pid.lower()) == pid
        body = pid[2:]
        wrong = "P-" + ("1" if body[0] != "1" else "2") + body[1:]
        with pytest.raises(ParticipantError):
            check_participant_id(wrong)
    with pytest.raises(ParticipantError, match="not a participant id"):
        check_participant_id("Jane Doe")


def test_no_column_can_hold_a_name():
    con = sqlite3.connect(":memory:")
    from experiment_server.db import SCHEMA

    con.executescript(SCHEMA)
    columns = {c[1] for t in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")
               for c in con.execute(f"PRAGMA table_info({t[0]})")}
    assert not columns & {"name", "first_name", "last_name", "email", "birth_date", "age", "gender", "phone"}


def test_withdraw_removes_every_row_and_file(env):
    study, db, tmp_path, pid = env
    keep = new_participant_id()
    db.add_participant(keep, study.name, utc_now())
    opened = create_session(db, tmp_path, study, pid)
    kept = create_session(db, tmp_path, study, keep)
    for o in (opened, kept):
        st = Steps(db, o)
        st.to_tasks(study)
        st.complete_task(study)
    (opened.folder / "session.mcap").write_bytes(b"x" * 10)
    lock = SessionLock(opened.folder)
    assert lock.acquire()
    with pytest.raises(ParticipantError, match="being run by a server"):
        withdraw(db, tmp_path, pid)
    lock.release()
    result = withdraw(db, tmp_path, pid)
    assert result.rows["trials"] == 1 and result.rows["participants"] == 1 and result.rows["survey_answers"] == 11
    assert result.files == 2 and not opened.folder.exists()
    assert "withdrew" in result.summary() and opened.session_id in result.summary()
    for table in ("trials", "survey_answers", "events", "operator_actions", "plans", "consents", "sessions"):
        assert count(db, f"SELECT COUNT(*) FROM {table} WHERE session_id = ?", opened.session_id) == 0
    assert count(db, "SELECT COUNT(*) FROM participants WHERE participant_id = ?", pid) == 0
    # the other participant is untouched
    assert count(db, "SELECT COUNT(*) FROM trials WHERE session_id = ?", kept.session_id) == 1
    assert kept.folder.exists()
    # the enrolment order is not reused
    assert db.add_participant(new_participant_id(), study.name, utc_now()) == 2
    # secure_delete: the withdrawn answers are not left in the file
    db.query("PRAGMA wal_checkpoint(TRUNCATE)")
    content = (tmp_path / "study.db").read_bytes()
    assert pid.encode() not in content and opened.session_id.encode() not in content
    with pytest.raises(ParticipantError, match="no participant"):
        withdraw(db, tmp_path, pid)


def test_export_writes_the_analysis_columns(env, tmp_path):
    study, db, data, pid = env
    opened = create_session(db, data, study, pid)
    st = Steps(db, opened)
    st.to_tasks(study)
    st.complete_task(study)
    st.wait(study.pause_s + 0.001)
    st.do("abort_task")
    counts = export_tables(db, tmp_path / "out")
    assert counts["trials.csv"] == 2 and counts["survey_answers.csv"] == 11
    with open(tmp_path / "out" / "trials.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0])[:15] == ANALYSIS_TRIAL_COLUMNS
    assert [r["status"] for r in rows] == ["completed", "aborted"]
    assert rows[0]["counts_for_analysis"] in ("true", "false")
    assert rows[1]["completed_ns"] == "" and rows[1]["abort_reason"] == "operator_abort"
    first = opened.plan.sets[0].tasks[0]
    assert float(rows[0]["goal_x"]) == first.goal.x and float(rows[0]["start_x"]) == study.origin_x
    assert float(rows[1]["start_x"]) == first.goal.x  # planned start of task 2 = goal of task 1
    with open(tmp_path / "out" / "survey_answers.csv", newline="") as f:
        s = list(csv.DictReader(f))
    assert {r["questionnaire"] for r in s} == {"pre"}
    assert s[0]["anchor_low"] == "Untrustworthy"
    # the analysis reads these tables
    from analysis.data import parse_survey_row, parse_trial_row

    assert parse_trial_row(rows[0], "trials.csv line 2").status == "completed"
    assert parse_survey_row(s[0], "survey_answers.csv line 2").value == 3


def _cli(*args, cwd=ROOT, input_=None):
    return subprocess.run([sys.executable, "-m", "comanip", *map(str, args)], capture_output=True, text=True,
                          timeout=120, cwd=cwd, input=input_)


def test_cli_participant_and_session_commands(tmp_path):
    data = tmp_path / "data"
    p = _cli("participant", "new", "--study", PAPER, "--data", data)
    assert p.returncode == 0, p.stderr
    pid = p.stdout.split()[0]
    assert check_participant_id(pid) == pid
    p = _cli("session", "new", "--study", PAPER, "--data", data, "--participant", pid, "--time-scale", "0.01")
    assert p.returncode == 0, p.stderr
    sid = p.stdout.strip()
    listing = _cli("session", "list", "--data", data)
    assert sid in listing.stdout and "running" in listing.stdout
    assert pid in _cli("participant", "list", "--data", data).stdout
    # bad inputs: one line on stderr, status 2, nothing changed
    for args in (("session", "new", "--study", PAPER, "--data", data, "--participant", "P-000000"),
                 ("session", "new", "--study", PAPER, "--data", data, "--participant", pid),  # a duplicate
                 ("session", "resume", "S-19990101-001", "--data", data, "--script", ROOT / "experiment_server" /
                  "testing" / "auto_operator.yaml"),
                 ("participant", "withdraw", "nobody", "--data", data, "--yes"),
                 ("export", tmp_path / "out", "--data", data, "--session", "S-19990101-001")):
        p = _cli(*args)
        assert p.returncode == 2, (args, p.stdout, p.stderr)
        assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert len(_cli("session", "list", "--data", data).stdout.strip().splitlines()) == 3
    p = _cli("export", tmp_path / "out", "--data", data)
    assert p.returncode == 0 and (tmp_path / "out" / "trials.csv").exists()
    p = _cli("participant", "withdraw", pid, "--data", data)  # no tty, no --yes
    assert p.returncode == 2 and "--yes" in p.stderr
    p = _cli("participant", "withdraw", pid, "--data", data, "--yes")
    assert p.returncode == 0 and "withdrew" in p.stdout and sid in p.stdout
    assert "0 session(s)" in _cli("session", "list", "--data", data).stdout


def test_every_table_and_column_is_documented():
    from experiment_server.db import SCHEMA

    doc = (ROOT / "docs" / "running-a-study.md").read_text(encoding="utf-8")
    con = sqlite3.connect(":memory:")
    con.executescript(SCHEMA)
    for (table,) in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'"):
        assert f"**`{table}`**" in doc, f"table {table} is not in docs/running-a-study.md"
        for column in con.execute(f"PRAGMA table_info({table})"):
            assert f"`{column[1]}`" in doc, f"column {table}.{column[1]} is not in docs/running-a-study.md"
