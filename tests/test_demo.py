"""`comanip demo`: three real processes on loopback run one set of the paper's procedure.

This is the same command `make demo` runs (with --sets 1, and at the session tests' --speed with
--realtime, to keep the suite short). Its files are
checked by their readers and by the rerun CLI, and the .rrd replayed from the MCAP has the same
entities as the live one.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import rerun.chunk as rc

from experiment_server.recording.replay import mcap_to_rrd
from experiment_server.recording.rerun_cli import run as rerun_cli
from experiment_server.testing.stack import REALTIME
from test_session_integration import SPEED

ROOT = Path(__file__).resolve().parents[1]


def entities(rrd: Path) -> set[str]:
    return set(rc.RrdReader(str(rrd)).store().schema().entity_paths())


def test_demo_runs_a_set_and_its_recording_checks_out(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "comanip", "demo", "--sets", "1", "--out", str(out),
                           "--speed", f"{SPEED:g}", *(["--realtime"] if REALTIME else [])],
                          capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "session folder" in proc.stdout and "comanip replay" in proc.stdout
    folders = list((out / "data" / "sessions").iterdir())
    assert len(folders) == 1
    folder = folders[0]

    assert rerun_cli("mcap", "check", str(folder / "session.mcap")).returncode == 0
    assert rerun_cli("rrd", "verify", str(folder / "session.rrd")).returncode == 0
    replayed = tmp_path / "replayed.rrd"
    assert mcap_to_rrd(folder / "session.mcap", replayed) > 0
    assert rerun_cli("rrd", "verify", str(replayed)).returncode == 0
    live = entities(folder / "session.rrd")
    assert {"/world/cmo", "/world/goal", "/world/base", "/plots/arm_displacement"} <= live
    assert entities(replayed) == live

    with open(folder / "tables" / "trials.csv", newline="") as f:
        trials = list(csv.DictReader(f))
    completed = {(r["set_index"], r["task_index"]) for r in trials if r["status"] == "completed"}
    assert len(completed) == 8
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["session_id"] == folder.name and len(manifest["study"]["sha256"]) == 64
    assert (out / "analysis" / "report.md").exists()
