"""`comanip tasksets ...`: outputs, exit codes, and one-line errors without tracebacks."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys
from importlib import resources

import pytest

from comanip.cli import main
from task_sets import default_spec, is_valid_set, plan_for_participant, sample_rank, unrank


def run(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(["tasksets", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_count_default_is_5664(capsys):
    assert run(capsys, "count") == (0, "5664\n", "")


def test_count_with_spec(capsys):
    spec = str(resources.files("task_sets") / "paper_plus_rotations.yaml")
    assert run(capsys, "count", "--spec", spec) == (0, "44858880\n", "")


def test_list_csv_is_the_shipped_file(capsys):
    rc, out, _ = run(capsys, "list")
    assert rc == 0
    assert out == (resources.files("task_sets") / "paper_valid_sets.csv").read_text(encoding="utf-8")


def test_list_json_one_set_per_line(capsys):
    rc, out, _ = run(capsys, "list", "--format", "json")
    assert rc == 0
    rows = json.loads(out)
    assert len(rows) == 5_664 and rows[0]["rank"] == 0
    assert [r["rank"] for r in rows] == list(range(5_664))
    assert rows[42]["tasks"] == list(unrank(default_spec(), 42))
    assert len(out.strip().splitlines()) == 5_664 + 2


def test_list_with_small_spec(capsys, tmp_path):
    path = tmp_path / "four.yaml"
    path.write_text("tasks: [t_x+, t_x-, t_xy++, t_xy--]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n")
    rc, out, _ = run(capsys, "list", "--spec", str(path))
    rows = list(csv.reader(io.StringIO(out)))
    assert rc == 0 and rows[0] == ["rank", "task_1", "task_2", "task_3", "task_4"] and len(rows) == 17


def test_show(capsys):
    rc, out, _ = run(capsys, "show", "17")
    lines = out.splitlines()
    assert rc == 0 and lines[0] == "rank 17 of 5664 (paper)"
    assert [line.split()[1] for line in lines[2:]] == list(unrank(default_spec(), 17))
    assert lines[-1].endswith("(0, 0)")
    rc, out, _ = run(capsys, "show", "17", "--format", "json")
    data = json.loads(out)
    assert data["tasks"] == list(unrank(default_spec(), 17)) and len(data["poses"]) == 9


def test_show_out_of_range(capsys):
    rc, out, err = run(capsys, "show", "5664")
    assert rc == 2 and out == ""
    assert err == "comanip tasksets show: error: rank must be an integer in 0..5663 for this spec, got 5664\n"


def test_sample(capsys):
    rc, out, _ = run(capsys, "sample", "--seed", "3", "--format", "json")
    data = json.loads(out)
    assert rc == 0 and data["rank"] == sample_rank(default_spec(), 3)
    assert is_valid_set(default_spec(), data["tasks"])
    assert run(capsys, "sample", "--seed", "3")[1].startswith(f"rank {data['rank']} of 5664")


def test_plan_json_matches_the_api(capsys):
    rc, out, _ = run(capsys, "plan", "--participant", "P07", "--seed", "99", "--format", "json")
    assert rc == 0
    data = json.loads(out)
    assert data == plan_for_participant(default_spec(), 99, "P07").to_dict()
    assert len(data["sets"]) == 16 and data["seed"] == str(int(data["seed"]))


def test_plan_text_with_conditions(capsys):
    rc, out, _ = run(capsys, "plan", "--participant", "P07", "--seed", "99", "--sets", "3",
                     "--conditions", "soft,stiff,base", "--index", "1")
    lines = out.splitlines()
    assert rc == 0 and lines[0].startswith("participant P07, study seed 99: 3 of 5664 valid sets")
    assert len([line for line in lines if line.lstrip().startswith("set ")]) == 3
    assert "latin, participant index 1" in out


@pytest.mark.parametrize("argv, fragment", [
    (["plan", "--participant", "P01", "--seed", "-4"], "study seed must be a non-negative integer"),
    (["plan", "--participant", " P01", "--seed", "4"], "participant id"),
    (["plan", "--participant", "P01", "--seed", "4", "--sets", "0"], "number of sets"),
    (["plan", "--participant", "P01", "--seed", "4", "--sets", "2", "--conditions", "a"], "one per set"),
    (["plan", "--participant", "P01", "--seed", "4", "--sets", "2", "--conditions", "a,b"], "participant index"),
    (["sample", "--seed", "-1"], "non-negative"),
])
def test_bad_arguments_exit_2_with_one_line(capsys, argv, fragment):
    rc, out, err = run(capsys, *argv)
    assert rc == 2 and out == ""
    assert fragment in err and err.count("\n") == 1 and "Traceback" not in err


@pytest.mark.parametrize("text, field", [
    ("tasks: [t_x+, t_nope]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n", "tasks[1]"),
    ("tasks: []\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n", "tasks"),
    ("tasks: [{name: far, dx: 2.5, dy: 0}]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n", "tasks[0].dx"),
    ("tasks: [t_y+, t_y+]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n", "tasks[1].name"),
    ("tasks: [t_x+]\nworkspace: {half_extent_x: 1, half_extent_y: 0}\n", "workspace.half_extent_y"),
    ("tasks: [{name: a, dx: x, dy: 0}]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n", "tasks[0].dx"),
    ("tasks: [t_x+\n  workspace: ]]\n", None),
])
@pytest.mark.parametrize("action", [["count"], ["list"], ["show", "0"], ["sample", "--seed", "1"],
                                    ["plan", "--participant", "P1", "--seed", "1"]])
def test_bad_spec_exit_2_naming_file_and_field(capsys, tmp_path, text, field, action):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    rc, out, err = run(capsys, *action, "--spec", str(path))
    assert rc == 2 and out == ""
    prefix = f"comanip tasksets {action[0]}: error: {path}: "
    assert err.startswith(prefix + (f"{field}: " if field else "not valid YAML"))
    assert err.count("\n") == 1 and "Traceback" not in err


def test_missing_spec_file(capsys, tmp_path):
    rc, _, err = run(capsys, "count", "--spec", str(tmp_path / "none.yaml"))
    assert rc == 2 and f"{tmp_path / 'none.yaml'}: cannot read the spec file" in err


def test_usage_errors_exit_2():
    with pytest.raises(SystemExit) as info:
        main(["tasksets", "sample"])  # --seed is required
    assert info.value.code == 2
    with pytest.raises(SystemExit) as info:
        main(["tasksets", "frobnicate"])
    assert info.value.code == 2


def test_demo(capsys):
    rc, out, _ = run(capsys, "demo")
    assert rc == 0
    assert "40320 orderings, 5664 stay inside the region" in out
    assert "listing them gives 5664" in out
    assert "479001600 orderings, 44858880 valid" in out
    assert "A B D C" in out


def test_installed_command_in_a_real_process(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("tasks: [t_x+, t_x+]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n")
    ok = subprocess.run([sys.executable, "-m", "comanip", "tasksets", "count"],
                        capture_output=True, text=True, timeout=60)
    assert (ok.returncode, ok.stdout) == (0, "5664\n")
    failed = subprocess.run([sys.executable, "-m", "comanip", "tasksets", "count", "--spec", str(bad)],
                            capture_output=True, text=True, timeout=60)
    assert failed.returncode == 2 and failed.stdout == ""
    assert failed.stderr == (f"comanip tasksets count: error: {bad}: tasks[1].name: "
                             "duplicate task 't_x+' (also tasks[0])\n")


def test_list_into_a_closed_pipe_is_quiet(tmp_path):
    proc = subprocess.run(f"{sys.executable} -m comanip tasksets list | head -n 2",
                          shell=True, capture_output=True, text=True, timeout=60)
    assert proc.stdout.splitlines()[1].startswith("0,t_x+")
    assert "Traceback" not in proc.stderr and "Error" not in proc.stderr
