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
    assert machine_label("record") == "janes-laptop"  # only where the study file says privacy.host_name: record
    monkeypatch.setenv("COMANIP_HOST_NAME", "operator-pc-2")
    assert machine_label() == "operator-pc-2"


# ---------------------------------------------------------------------------- free text in a real session

import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

import pytest  # noqa: E402

NOTE = f"{PLANTED} felt dizzy after set one"
ABORT = f"{PLANTED} let go"
PAUSE = f"{PLANTED} asked for water"
DEADLINE_S = 240  # a hang fails the test; nothing here is a timing assertion


def mcap_texts(path: Path) -> str:
    """Every message of the MCAP as mcap's reader returns it (decompressed), as one string to grep."""
    from mcap.reader import make_reader

    with path.open("rb") as f:
        return "\n".join(m.data.decode("utf-8", "replace") for _, _, m in make_reader(f).iter_messages())


def rrd_texts(path: Path) -> str:
    """The .rrd's contents as rerun's own reader prints them (every chunk's data)."""
    from experiment_server.recording.rerun_cli import run as rerun_cli

    assert rerun_cli("rrd", "verify", str(path)).returncode == 0
    out = rerun_cli("rrd", "print", "-vvv", str(path), timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout


class Session:
    """One session on the real runner and links, the real simulated gateway, an in-process headset and the
    real recorder process; the operator script carries it to the first task, aborts it, pauses and ends."""

    def __init__(self, tmp_path: Path, free_text: str) -> None:
        from experiment_server.console import ScriptedOperator, parse_script
        from experiment_server.gateway_link import GatewayLink
        from experiment_server.recording.hooks import FolderRecorder
        from experiment_server.runner import Runner, gateway_tap, headset_tap
        from experiment_server.testing.stack import GatewayProcess
        from unity_bridge.config import HeadsetLinkConfig
        from unity_bridge.headset_sim import HeadsetSim
        from unity_bridge.server import HeadsetLink
        import yaml

        self.study_file = tmp_path / "study.yaml"
        self.study_file.write_text(PAPER.read_text(encoding="utf-8").replace("free_text: redact",
                                                                           f"free_text: {free_text}"))
        study = load_study(self.study_file).scaled(0.004)
        assert study.free_text == free_text
        self.data = tmp_path / "data"
        self.db = open_db(self.data)
        self.db.bind_study(study.name)
        self.pid = new_participant_id()
        self.db.add_participant(self.pid, study.name, utc_now())
        self.opened = create_session(self.db, self.data, study, self.pid)
        self.recorder = FolderRecorder(self.opened, study_path=self.study_file)
        self.link = HeadsetLink(HeadsetLinkConfig(stream_port=0, request_port=0), tap=headset_tap(self.recorder))
        self.gateway = GatewayProcess(self.link.stream_port, tmp_path / "gateway.log")
        gw = GatewayLink("127.0.0.1", self.gateway.command_port, self.gateway.state_port,
                         tap=gateway_tap(self.recorder))
        self.runner = Runner(self.opened, self.db, self.link, gw, recorder=self.recorder)
        rules = yaml.safe_load((ROOT / "experiment_server/testing/auto_operator.yaml").read_text(encoding="utf-8"))
        answers = {i.id: 4 for i in study.pre.items}
        rules = rules + [  # the shipped script (it resumes a session paused by a dropped headset on a busy PC)
            {"when": {"state": "pre_survey"}, "do": "survey", "args": {"answers": answers}},
            {"when": {"state": "task_go"}, "do": "abort_task", "args": {"reason": ABORT}, "once": True},
        ]
        self.said: list[str] = []
        self.operator = ScriptedOperator(parse_script(rules), out=self.said.append)
        self.sim = HeadsetSim("127.0.0.1", self.link.stream_port, self.link.request_port, client_id="headset-1")
        self.sim.connect()

    def turn(self) -> None:
        self.runner.step(2)
        self.sim.step(0)
        for action, args in self.operator.poll(self.runner.view()):
            self.operator.result(action, self.runner.operator(action, args), args)

    def until(self, cond: Callable[[], Any], what: str) -> None:
        end = time.monotonic() + DEADLINE_S
        while not cond():
            assert time.monotonic() < end, f"timed out waiting for {what} (state {self.runner.view().state})"
            self.turn()

    def run(self) -> None:
        self.runner.begin()
        self.operator.report(self.runner.privacy_notice)  # as console.run_session does, once
        assert self.runner.operator("note", {"text": NOTE}).accepted
        self.until(lambda: self.db.query("SELECT 1 FROM trials WHERE status = 'aborted'"), "the aborted attempt")
        assert self.runner.operator("pause", {"reason": PAUSE}).accepted
        refused = self.runner.operator("pause", {})  # refused, quoting the pause reason
        assert not refused.accepted and PAUSE in refused.reason
        raw = __import__("zmq").Context.instance().socket(__import__("zmq").DEALER)
        raw.connect(f"tcp://127.0.0.1:{self.link.request_port}")
        raw.send(b"not json at all")  # a hostile frame: counted in the session's records
        self.until(lambda: self.link.stats().rejected_total >= 1, "the hostile frame counted")
        raw.close(0)
        raw = __import__("zmq").Context.instance().socket(__import__("zmq").DEALER)
        raw.connect(f"tcp://127.0.0.1:{self.gateway.command_port}")
        raw.send(b"not json either")  # counted by the gateway, told to the server in gateway_state
        self.until(lambda: self.runner.gateway.gateway_rejections, "the gateway's count in its state")
        raw.close(0)
        assert self.runner.operator("end_early", {}).accepted
        self.turn()

    def close(self) -> None:
        self.sim.close(goodbye=True)
        try:
            self.runner.close()
        finally:
            self.gateway.stop()


@pytest.fixture(scope="module")
def redacted(tmp_path_factory):  # type: ignore[no-untyped-def]
    s = Session(tmp_path_factory.mktemp("redact"), "redact")
    try:
        s.run()
    finally:
        s.close()
    yield s
    s.db.close()


def test_redact_keeps_the_text_in_study_db_only(redacted):  # type: ignore[no-untyped-def]
    folder = redacted.opened.folder
    db_text = every_text_in(next(redacted.data.glob("*.db")))
    for text in (NOTE, ABORT, PAUSE):
        assert text in db_text  # the operator's working record has it verbatim
    trials = (folder / "tables" / "trials.csv").read_text(encoding="utf-8")
    assert "operator_abort: [redacted]" in trials
    for name in ("trials.csv", "events.csv", "operator_actions.csv"):
        table = (folder / "tables" / name).read_text(encoding="utf-8")
        assert PLANTED not in table, name
    actions = (folder / "tables" / "operator_actions.csv").read_text(encoding="utf-8")
    assert actions.count("[redacted]") >= 4  # note, abort, pause, and the refusal quoting the pause reason
    from experiment_server.export import export_tables
    out = redacted.data.parent / "export"
    export_tables(redacted.db, out)
    for p in out.glob("*.csv"):
        assert PLANTED not in p.read_text(encoding="utf-8"), p.name
    mcap = mcap_texts(folder / "session.mcap")
    assert "[redacted]" in mcap and PLANTED not in mcap
    rrd = rrd_texts(folder / "session.rrd")
    assert "[redacted]" in rrd and PLANTED not in rrd


def test_the_console_says_once_where_notes_are_stored(redacted):  # type: ignore[no-untyped-def]
    notices = [line for line in redacted.said if "privacy:" in line]
    assert len(notices) == 1 and "[redacted]" in notices[0] and "study.db" in notices[0]


def test_the_session_records_count_what_the_links_refused(redacted):  # type: ignore[no-untyped-def]
    manifest = json.loads((redacted.opened.folder / "manifest.json").read_text(encoding="utf-8"))
    assert manifest["link_rejections"]["headset.requests"] == {"127.0.0.1": {"malformed": 1}}
    gateway = {"gateway.commands": {"127.0.0.1": {"malformed": 1}}}  # what the gateway refused, from its state stream
    assert manifest["link_rejections"]["gateway"] == gateway
    assert manifest["hosts"]["experiment_server"].startswith("host-")
    (row,) = redacted.db.query("SELECT detail FROM events WHERE event = 'link_rejections'")
    assert json.loads(row["detail"]) == {"headset.requests": {"127.0.0.1": {"malformed": 1}}, "gateway": gateway}


def test_keep_writes_the_text_everywhere(tmp_path):
    s = Session(tmp_path, "keep")
    try:
        s.run()
    finally:
        s.close()
        s.db.close()
    folder = s.opened.folder
    assert f"operator_abort: {ABORT}" in (folder / "tables" / "trials.csv").read_text(encoding="utf-8")
    assert NOTE in mcap_texts(folder / "session.mcap")
    assert NOTE in rrd_texts(folder / "session.rrd")
    assert [line for line in s.said if "privacy:" in line and "free_text: keep" in line]


def test_withdraw_removes_the_recordings_and_names_a_copy_written_elsewhere(redacted, tmp_path):
    from experiment_server.participants import withdraw
    folder = redacted.opened.folder
    copy = tmp_path / "elsewhere" / "copy.rrd"
    copy.parent.mkdir()
    out = subprocess.run([sys.executable, "-m", "comanip", "replay", str(folder), "-o", str(copy)],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0 and copy.is_file(), out.stderr
    summary = withdraw(redacted.db, redacted.data, redacted.pid).summary()
    assert not folder.exists()  # session.mcap, session.rrd, tables/, manifest.json with it
    assert "recording file(s) written outside the session folders" in summary and str(copy) in summary
    assert redacted.pid not in every_text_in(next(redacted.data.glob("*.db")))


@pytest.mark.parametrize("section, message", [
    ("privacy:\n  free_text: maybe\n  reason: x\n", "privacy.free_text"),
    ("privacy:\n  free_text: keep\n", "privacy: missing required field .reason."),
    ("privacy:\n  free_text: keep\n  reason: x\n  host_name: hostname\n", "privacy.host_name"),
])
def test_the_privacy_section_is_checked_and_its_reason_required(section, message):
    from experiment_server.study import StudyError, load_study_text
    text = PAPER.read_text(encoding="utf-8")
    text = text[:text.index("\nprivacy:")] + "\n" + section
    with pytest.raises(StudyError, match=message):
        load_study_text(text, "x.yaml")


def test_without_a_privacy_section_free_text_is_redacted_and_the_machine_a_label():
    from experiment_server.study import load_study_text
    text = PAPER.read_text(encoding="utf-8")
    study = load_study_text(text[:text.index("\nprivacy:")] + "\n", "x.yaml")
    assert (study.free_text, study.host_name) == ("redact", "label")


def test_a_short_note_is_redacted_where_quoted_not_inside_other_words():
    from experiment_server.privacy import Redactor
    r = Redactor("redact")
    r.learn({"text": "Al", "reason": "  "})
    assert r.text("paused by the operator: Al") == "paused by the operator: [redacted]"
    assert r.text("Alignment stored; all fine") == "Alignment stored; all fine"
    assert r.args({"text": "Al", "command": "arm"}) == {"text": "[redacted]", "command": "arm"}
    assert Redactor("keep", ["Al"]).text("operator_abort: Al") == "operator_abort: Al"
