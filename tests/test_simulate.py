"""`comanip simulate`: simulated people through a study file, written as session folders the
analysis reads (the real MCAP and CSV readers), reproducible from the seed."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from analysis import data
from experiment_server.demo import demo_study
from experiment_server.participants import check_participant_id
from experiment_server.plan import make_plan
from experiment_server.study import load_study

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "paper.yaml"


def comanip(*args: object, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "comanip", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


@pytest.fixture(scope="module")
def one_set(tmp_path_factory) -> Path:
    """The paper's first set, with 1 s pauses between tasks (the people and the robot are the same)."""
    study = demo_study(PAPER, 1, tmp_path_factory.mktemp("study") / "one-set.yaml")
    text = study.read_text(encoding="utf-8")
    assert "pause_between_tasks_s: 5" in text
    study.write_text(text.replace("pause_between_tasks_s: 5", "pause_between_tasks_s: 1"), encoding="utf-8")
    return study


@pytest.fixture(scope="module")
def run(one_set, tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess[str]]:
    out = tmp_path_factory.mktemp("sim") / "out"
    return out, comanip("simulate", "--study", one_set, "--participants", 2, "--out", out, "--seed", 3, "--jobs", 2)


def test_every_participant_is_a_session_folder_with_the_plan_the_server_would_give(run, one_set) -> None:
    out, proc = run
    assert proc.returncode == 0, proc.stderr
    study = load_study(one_set)
    folders = sorted(p for p in out.iterdir() if p.is_dir())
    assert [f.name for f in folders] == ["S-SIM-001", "S-SIM-002"]
    for index, folder in enumerate(folders):
        manifest = json.loads((folder / "manifest.json").read_text())
        pid = check_participant_id(manifest["participant_id"])  # a pseudonym like any other
        plan = make_plan(study, pid, index)
        assert json.loads((folder / "plan.json").read_text()) == plan.to_dict()
        session = data.load_session(folder)
        assert session.problems == ()
        trials = session.trials
        assert [t.task for t in trials] == [t.task for t in plan.sets[0].tasks]
        assert all(t.status == "completed" and t.completed_ns > t.go_ns for t in trials)
        # each set starts at the workspace centre and each task where the last one ended
        assert (trials[0].start_x, trials[0].start_y) == (study.origin_x, study.origin_y)
        for before, after in zip(trials, trials[1:]):
            assert (after.start_x, after.start_y) == (before.goal_x, before.goal_y)
        traj = session.trials[0].trajectory
        assert traj is not None and abs(traj.x[0] - study.origin_x) < 0.01  # poses from before the first go
        assert session.pose_count > 100 * sum((t.completed_ns - t.go_ns) / 1e9 for t in trials)  # 100 Hz or more
    assert "| Overall |" in (out / "simulation.md").read_text() and "paper HSR" in proc.stdout


def test_the_analysis_reads_the_simulated_sessions(run, tmp_path) -> None:
    out, _ = run
    proc = comanip("analyze", out, "--out", tmp_path / "analysis")
    assert proc.returncode == 0, proc.stderr
    with open(tmp_path / "analysis" / "tables" / "trials.csv", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 16 and all(r["status"] == "completed" and r["note"] == "" for r in rows)
    assert all(1.0 <= float(r["scaled_path_length"]) < 2.5 for r in rows)


def test_the_same_seed_gives_the_same_people_and_trials(run, one_set, tmp_path) -> None:
    out, _ = run
    again = tmp_path / "again"
    proc = comanip("simulate", "--study", one_set, "--participants", 1, "--out", again, "--seed", 3, "--jobs", 1)
    assert proc.returncode == 0, proc.stderr
    first = (out / "S-SIM-001" / "tables" / "trials.csv").read_text()
    assert (again / "S-SIM-001" / "tables" / "trials.csv").read_text() == first


def test_a_bad_study_file_is_named_and_nothing_is_written(tmp_path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("sets_per_participant: lots\n", encoding="utf-8")
    proc = comanip("simulate", "--study", bad, "--participants", 1, "--out", tmp_path / "out")
    assert proc.returncode == 2 and "bad.yaml" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()


def test_the_fit_reads_a_labs_pilot_sessions_like_the_analysis(run) -> None:
    from comanip.calibrate import pilot_targets, targets

    out, _ = run
    got = pilot_targets([out])
    assert set(got) == set(targets())
    assert got["x"] > 1.0 and got["path-1"] >= 0.0 and got["sd"] > 0.0


def test_each_lever_moves_toward_its_target() -> None:
    from comanip.calibrate import LEVERS, step, targets
    from gateway.sim.population import Population

    want = targets()
    pop = Population(bellows_bias=0.1, wobble=0.2)
    # everything too fast / too small: every lever that sets a time or a spread grows, and the reverse
    low = {k: v * 0.8 for k, v in want.items()}
    high = {k: v * 1.25 for k, v in want.items()}
    up, down = step(pop, low, want, dict.fromkeys(LEVERS, 1.0)), step(pop, high, want, dict.fromkeys(LEVERS, 1.0))
    assert up.duration_base_s > pop.duration_base_s > down.duration_base_s  # x too fast -> a slower pace
    assert up.k_y_scale > pop.k_y_scale > down.k_y_scale  # y too fast against x -> a stiffer sideways arm
    assert up.bellows_bias > pop.bellows_bias > down.bellows_bias
    assert up.pace_sd > pop.pace_sd > down.pace_sd and up.wobble > pop.wobble > down.wobble
