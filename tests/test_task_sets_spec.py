"""The YAML spec: what it accepts, and a clear SpecError naming file and field for what it does not."""

from __future__ import annotations

from fractions import Fraction
from importlib import resources
from pathlib import Path

import pytest
import yaml

from task_sets import (
    PAPER_TASKS,
    SpecError,
    Task,
    TaskSpec,
    Workspace,
    count_valid_sets,
    default_spec,
    load_spec,
    load_spec_from_mapping,
    spec_digest,
)

GOOD = """
tasks:
  - t_x+
  - {name: back, dx: -1, dy: 0}
workspace: {half_extent_x: 1, half_extent_y: 1}
"""


def write(tmp_path: Path, text: str, name: str = "spec.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_paper_yaml_is_the_paper_vocabulary_and_region():
    paper = default_spec()
    assert paper.tasks == PAPER_TASKS
    assert paper.task_names == ("t_x+", "t_x-", "t_y+", "t_y-", "t_xy++", "t_xy--", "t_xy+-", "t_xy-+")
    by_name = {t.name: (t.dx, t.dy) for t in paper.tasks}
    assert by_name["t_xy+-"] == (1, -1)  # forward and right: +x forward, +y left
    assert by_name["t_y+"] == (0, 1)
    assert paper.workspace == Workspace(Fraction(1), Fraction(1))
    assert paper.end_at_start


def test_bare_names_and_mappings_mix(tmp_path):
    s = load_spec(write(tmp_path, GOOD))
    assert s.task_names == ("t_x+", "back")
    assert s.tasks[1] == Task("back", Fraction(-1), Fraction(0))
    assert count_valid_sets(s) == 2


def test_floats_are_taken_as_written_decimals():
    s = load_spec_from_mapping({"tasks": [{"name": "a", "dx": 0.1, "dy": 0.3, "dyaw": 22.5}],
                                "workspace": {"half_extent_x": 0.3, "half_extent_y": 1.5}})
    assert s.tasks[0].dx == Fraction(1, 10) and s.tasks[0].dy == Fraction(3, 10)
    assert s.tasks[0].dyaw == Fraction(45, 2)
    assert s.workspace.half_extent_x == Fraction(3, 10)


def test_digest_ignores_the_name_but_not_the_order():
    paper = default_spec()
    renamed = TaskSpec(paper.tasks, paper.workspace, paper.end_at_start, name="other")
    reordered = TaskSpec(paper.tasks[::-1], paper.workspace, paper.end_at_start)
    assert spec_digest(renamed) == spec_digest(paper)
    assert spec_digest(reordered) != spec_digest(paper)
    assert count_valid_sets(reordered) == 5_664


BAD_SPECS = [
    # (what, yaml text, field, message fragment)
    ("unknown task name", "tasks: [t_x+, t_z+]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n",
     "tasks[1]", "unknown task name 't_z+'"),
    ("empty vocabulary", "tasks: []\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n",
     "tasks", "empty"),
    ("task longer than the region", "tasks: [{name: far, dx: 3, dy: 0}]\n"
     "workspace: {half_extent_x: 1, half_extent_y: 1}\n", "tasks[0].dx", "longer than the region"),
    ("yaw longer than the bound", "tasks: [{name: spin, dx: 0, dy: 0, dyaw: 270}]\n"
     "workspace: {half_extent_x: 1, half_extent_y: 1, half_extent_yaw: 90}\n", "tasks[0].dyaw",
     "longer than the region"),
    ("duplicate task", "tasks: [t_x+, t_y+, t_x+]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n",
     "tasks[2].name", "duplicate task 't_x+'"),
    ("same move twice", "tasks: [t_x+, {name: fwd, dx: 1.0, dy: 0}]\n"
     "workspace: {half_extent_x: 1, half_extent_y: 1}\n", "tasks[1]", "moves exactly as 't_x+'"),
    ("zero-size region", "tasks: [t_x+]\nworkspace: {half_extent_x: 0, half_extent_y: 1}\n",
     "workspace.half_extent_x", "zero size"),
    ("negative region", "tasks: [t_x+]\nworkspace: {half_extent_x: 1, half_extent_y: -1}\n",
     "workspace.half_extent_y", "must be > 0"),
    ("zero yaw bound", "tasks: [t_x+]\nworkspace: {half_extent_x: 1, half_extent_y: 1, half_extent_yaw: 0}\n",
     "workspace.half_extent_yaw", "must be > 0"),
    ("not YAML", "tasks: [t_x+\nworkspace: {\n", "", "not valid YAML at line"),
    ("duplicate YAML key", "tasks: [{name: a, dx: 1, dx: 2, dy: 0}]\n"
     "workspace: {half_extent_x: 1, half_extent_y: 1}\n", "", "duplicate key 'dx'"),
    ("top level not a mapping", "- t_x+\n- t_x-\n", "", "must be a mapping"),
    ("empty file", "", "", "is empty"),
    ("dx a string", "tasks: [{name: a, dx: one, dy: 0}]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n",
     "tasks[0].dx", "must be a number"),
    ("dy a bool", "tasks: [{name: a, dx: 1, dy: true}]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n",
     "tasks[0].dy", "must be a number"),
    ("dx infinite", "tasks: [{name: a, dx: .inf, dy: 0}]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n",
     "tasks[0].dx", "finite"),
    ("tasks not a list", "tasks: t_x+\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n",
     "tasks", "must be a list"),
    ("task entry a number", "tasks: [3]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n",
     "tasks[0]", "must be a task name or a mapping"),
    ("name not a string", "tasks: [{name: 5, dx: 1, dy: 0}]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n",
     "tasks[0].name", "must be a string"),
    ("name with a space", "tasks: [{name: go on, dx: 1, dy: 0}]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n",
     "tasks[0].name", "without spaces"),
    ("task does not move", "tasks: [{name: stay, dx: 0, dy: 0}]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n",
     "tasks[0]", "does not move"),
    ("workspace not a mapping", "tasks: [t_x+]\nworkspace: 2\n", "workspace", "must be a mapping"),
    ("missing workspace", "tasks: [t_x+]\n", "workspace", "missing"),
    ("missing dy", "tasks: [{name: a, dx: 1}]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n",
     "tasks[0].dy", "missing"),
    ("unknown task field", "tasks: [{name: a, dx: 1, dy: 0, dz: 1}]\n"
     "workspace: {half_extent_x: 1, half_extent_y: 1}\n", "tasks[0].dz", "unknown field"),
    ("misspelt top-level field", "tasks: [t_x+]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\nend_at_stat: true\n",
     "end_at_stat", "unknown field"),
    ("end_at_start not a bool",
     "tasks: [t_x+, t_x-]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\nend_at_start: 1\n",
     "end_at_start", "true or false"),
    ("cannot end at the start",
     "tasks: [t_x+, t_y+]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\nend_at_start: true\n",
     "end_at_start", "no set ends at the start"),
    ("too many tasks", "tasks: [" + ", ".join(f"{{name: t{i}, dx: 0, dy: 0, dyaw: {i + 1}}}" for i in range(21))
     + "]\nworkspace: {half_extent_x: 1, half_extent_y: 1}\n", "tasks", "at most 20"),
]


@pytest.mark.parametrize("what, text, field, fragment", BAD_SPECS, ids=[b[0] for b in BAD_SPECS])
def test_bad_spec_names_file_and_field(tmp_path, what, text, field, fragment):
    path = write(tmp_path, text)
    with pytest.raises(SpecError) as info:
        load_spec(path)
    err = info.value
    assert err.source == str(path)
    assert err.field == field
    assert fragment in err.message
    assert str(err).startswith(f"{path}: {field + ': ' if field else ''}")
    assert "\n" not in str(err)


def test_missing_file(tmp_path):
    with pytest.raises(SpecError, match="cannot read the spec file: No such file"):
        load_spec(tmp_path / "absent.yaml")


def test_binary_file(tmp_path):
    path = tmp_path / "spec.yaml"
    path.write_bytes(b"\xff\xfe\x00\x01tasks")
    with pytest.raises(SpecError, match="not a YAML file"):
        load_spec(path)


def test_directory_instead_of_file(tmp_path):
    with pytest.raises(SpecError, match="cannot read the spec file"):
        load_spec(tmp_path)


def test_sub_tree_errors_carry_the_study_file_and_prefix():
    study = yaml.safe_load("task_sets:\n  tasks: [t_x+, t_q]\n  workspace: {half_extent_x: 1, half_extent_y: 1}\n")
    with pytest.raises(SpecError) as info:
        load_spec_from_mapping(study["task_sets"], source="studies/pilot.yaml", path_prefix="task_sets.")
    assert (info.value.source, info.value.field) == ("studies/pilot.yaml", "task_sets.tasks[1]")
    assert str(info.value).startswith("studies/pilot.yaml: task_sets.tasks[1]: unknown task name 't_q'")
    with pytest.raises(SpecError) as info:
        load_spec_from_mapping(None, source="studies/pilot.yaml", path_prefix="task_sets.")
    assert info.value.field == "task_sets"


def test_specs_built_in_code_are_checked_too():
    with pytest.raises(SpecError) as info:
        TaskSpec((), Workspace(Fraction(1), Fraction(1)))
    assert (info.value.source, info.value.field) == ("<TaskSpec>", "tasks")
    with pytest.raises(SpecError, match="duplicate"):
        TaskSpec((PAPER_TASKS[0], PAPER_TASKS[0]), Workspace(Fraction(1), Fraction(1)))


def test_rotation_spec_ships_and_loads():
    s = load_spec(resources.files("task_sets") / "paper_plus_rotations.yaml")
    assert len(s.tasks) == 12 and s.has_yaw and s.workspace.half_extent_yaw == 180
    assert s.tasks[:8] == PAPER_TASKS
