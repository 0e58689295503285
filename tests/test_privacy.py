"""Personal data kept out of the record: what the study database stores about where a study file was."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

from experiment_server.participants import new_participant_id
from experiment_server.sessions import create_session, open_db, utc_now
from experiment_server.study import load_study

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "paper.yaml"
PLANTED = "Jane-Q-Doe"  # a name an operator's home folder could carry


def every_text_in(db_file: Path) -> str:
    """Every value of every table, as one string to grep."""
    con = sqlite3.connect(db_file)
    try:
        out = []
        for (table,) in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'"):
            for row in con.execute(f'SELECT * FROM "{table}"'):
                out += [str(v) for v in row]
        return "\n".join(out)
    finally:
        con.close()


def test_the_study_file_is_stored_by_name_not_by_its_path(tmp_path):
    home = tmp_path / "home" / PLANTED / "studies"
    home.mkdir(parents=True)
    shutil.copy(PAPER, home / "paper.yaml")
    study = load_study(home / "paper.yaml").scaled(0.01)
    data = tmp_path / "data"
    db = open_db(data)
    try:
        db.bind_study(study.name)
        pid = new_participant_id()
        db.add_participant(pid, study.name, utc_now())
        opened = create_session(db, data, study, pid)
        assert db.session(opened.session_id).study_file == "paper.yaml"
        db.create_session(session_id="S-20990101-001", participant_id=pid, study_name=study.name,
                          study_version=study.version, study_file=rf"C:\Users\{PLANTED}\paper.yaml",
                          study_sha256=study.digest, study_text="", time_scale=1.0,
                          plan=db.session(opened.session_id).plan, plan_seed="x",
                          snapshot=db.session(opened.session_id).snapshot, utc=utc_now())
        assert db.session("S-20990101-001").study_file == "paper.yaml"
    finally:
        db.close()
    assert PLANTED not in every_text_in(next(data.glob("*.db")))


def test_the_machine_is_a_label_in_the_record_never_its_host_name(monkeypatch):
    """A host name may name a person ("janes-laptop"): the manifest gets a digest, or the lab's chosen device name."""
    import socket

    from experiment_server.recording.manifest import machine_label

    monkeypatch.delenv("COMANIP_HOST_NAME", raising=False)
    monkeypatch.setattr(socket, "gethostname", lambda: "janes-laptop")
    label = machine_label()
    assert label.startswith("host-") and "jane" not in label
    assert machine_label() == label  # the same machine, the same label across sessions
    monkeypatch.setenv("COMANIP_HOST_NAME", "operator-pc-2")
    assert machine_label() == "operator-pc-2"
