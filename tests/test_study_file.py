"""The study file: studies/paper.yaml as the paper describes it, and clear errors for bad files."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from experiment_server.study import StudyError, load_study, load_study_text

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "paper.yaml"
PAPER_TEXT = PAPER.read_text(encoding="utf-8")

SEMANTIC_PAIRS = [("Untrustworthy", "Trustworthy"), ("Dangerous", "Safe"), ("Unreliable", "Reliable"),
                  ("Careless", "Careful"), ("Inexperienced", "Experienced"), ("Unqualified", "Qualified"),
                  ("Unskilled", "Skilled"), ("Incompetent", "Competent"), ("Unintelligent", "Intelligent"),
                  ("Inexpert", "Expert")]
LIKERT_FIGURE = ["I felt I could rely on my partner to do what they were supposed to.",
                 "The interaction with my partner flowed smoothly.",
                 "We each got to move how we wanted.",
                 "My partner went slower than I wanted to."]


def test_paper_study_reproduces_the_procedure():
    s = load_study(PAPER)
    assert s.sets_per_participant == 16
    assert len(s.set_conditions) == 16
    assert s.pause_between_tasks_s == 5
    assert s.familiarization_limit_s == 300
    assert s.task_spec.task_names == ("t_x+", "t_x-", "t_y+", "t_y-", "t_xy++", "t_xy--", "t_xy+-", "t_xy-+")
    # six sets with the consistent parameters count for the analysis
    counted = [c for c in s.set_conditions if s.counts_for_analysis(c)]
    assert len(counted) == 6
    b = s.condition(counted[0])
    assert b.reference_point == "cmo_centre" and b.v_max_mps == 0.5
    others = {s.condition(c).to_payload()["stiffness_preset"] + "/" + s.condition(c).reference_point
              for c in s.set_conditions if not s.counts_for_analysis(c)}
    assert f"{b.stiffness_preset}/cmo_centre" not in others
    assert s.tlx_weighting in ("off", "first_set", "every_set")


def test_paper_questionnaires_hold_the_papers_items():
    s = load_study(PAPER)
    for q in (s.pre, s.post):
        pairs = [(i.anchor_low, i.anchor_high) for i in q.items if i.scale == "semantic_differential_7"]
        assert pairs == SEMANTIC_PAIRS
    post_likert = [i.text for i in s.post.items if i.scale == "likert_5"]
    for text in LIKERT_FIGURE:
        assert text in post_likert
    assert "How responsive was your partner to the motions that you made?" in post_likert
    assert any("strength" in i.text for i in s.pre.items if i.scale == "likert_5")
    assert any("strength" in i.text for i in s.post.items if i.scale == "likert_5")
    # the analysis pairs pre and post by item id
    assert {i.id for i in s.pre.items} <= {i.id for i in s.post.items}


def test_every_chosen_value_is_marked_and_explained():
    # the paper does not give these; the file must say they were chosen
    for key in ("seed:", "form_version:", "k_p", "goal_z:", "position_tolerance_m:", "weighting:",
                "condition_retry_s:", "{wait_s: 2.0}"):
        line = next(i for i, text in enumerate(PAPER_TEXT.splitlines()) if key in text)
        above = "\n".join(PAPER_TEXT.splitlines()[max(0, line - 12):line + 1])
        assert "CHOSEN" in above, f"{key} is not marked as chosen"


def _bad(text_from: str, text_to: str, tmp_path: Path) -> StudyError:
    assert text_from in PAPER_TEXT
    path = tmp_path / "bad.yaml"
    path.write_text(PAPER_TEXT.replace(text_from, text_to, 1), encoding="utf-8")
    with pytest.raises(StudyError) as info:
        load_study(path)
    return info.value


def _line_of(fragment: str, text: str) -> int:
    return next(i + 1 for i, line in enumerate(text.splitlines()) if fragment in line)


@pytest.mark.parametrize("old, new, field, fragment, message", [
    ("k_p: 2.5, deadband_shape: rectangular, deadband_m: 0.05, v_max_mps: 0.5}\n  - {name: soft-centre",
     "k_p: -1, deadband_shape: rectangular, deadband_m: 0.05, v_max_mps: 0.5}\n  - {name: soft-centre",
     "conditions[0].k_p", "name: B,", "must be > 0"),
    ("reference_point: end_effector, k_p: 2.5", "reference_point: elbow, k_p: 2.5",
     "conditions[3].reference_point", "name: medium-ee", "must be one of cmo_centre, end_effector"),
    ("  scheme: counterbalanced", "  scheme: alphabetical", "condition_order.scheme", "scheme:", "must be one of"),
    ("sets_per_participant: 16", "sets_per_participant: 15", "condition_order.sets", "  sets: [B", "lists 16 set(s)"),
    ("  conditions: [B]", "  conditions: [Z]", "analysis.conditions[0]", "  conditions: [Z]", "unknown condition 'Z'"),
    ("pause_between_tasks_s: 5", "pause_between_tasks_s: five", "timing.pause_between_tasks_s",
     "pause_between_tasks_s", "finite number"),
    ("scale: likert_5, anchor_low: Not at all, anchor_high: Very, text: \"How confident are you",
     "scale: likert_7, anchor_low: Not at all, anchor_high: Very, text: \"How confident are you",
     "questionnaires.pre.items[10].scale", "likert_7", "must be one of semantic_differential_7, likert_5"),
    ("- {id: safe,        scale: semantic_differential_7",
     "- {id: trustworthy,        scale: semantic_differential_7",
     "questionnaires.pre.items[1].id", "id: trustworthy,        scale", "duplicate item id"),
    ("    - {name: t_xy-+, dx: -1, dy:  1}", "    - {name: t_xy-+, dx: -1, dy:  5}",
     "task_sets.tasks[7].dy", "t_xy-+", "longer than the region"),
    ("  dwell_s: 0.5", "  dwell_s: 0.5\n  hold_s: 2", "completion.hold_s", "hold_s", "unknown field"),
    ("  - {wait_s: 2.0}", "  - {wait_s: -1}", "condition_change[2].wait_s", "wait_s: -1", "must be >= 0"),
    ("condition_change:\n  - set_condition\n", "condition_change:\n  - zero\n  - set_condition\n",
     "condition_change", "condition_change:", "must start with set_condition"),
    ("  - mrac_freeze\n", "  - mrac_defrost\n", "condition_change[3]", "mrac_defrost", "must be one of"),
])
def test_errors_name_the_file_the_line_and_the_field(tmp_path, old, new, field, fragment, message):
    err = _bad(old, new, tmp_path)
    text = (tmp_path / "bad.yaml").read_text(encoding="utf-8")
    assert err.source == str(tmp_path / "bad.yaml")
    assert err.field == field
    assert message in err.message
    assert err.line == _line_of(fragment, text), str(err)
    assert str(err).startswith(f"{tmp_path / 'bad.yaml'}:{err.line}: {field}: ")


def test_missing_section_points_at_the_top(tmp_path):
    start = PAPER_TEXT.index("familiarization:\n  #")
    end = PAPER_TEXT.index("timing:")
    path = tmp_path / "bad.yaml"
    path.write_text(PAPER_TEXT[:start] + PAPER_TEXT[end:], encoding="utf-8")
    with pytest.raises(StudyError, match="missing required field 'familiarization'"):
        load_study(path)


def test_not_yaml_and_duplicate_keys_are_errors(tmp_path):
    with pytest.raises(StudyError, match=r"bad\.yaml:3: not valid YAML"):
        load_study_text("study:\n  name: x\n\tseed: 1\n", "bad.yaml")
    with pytest.raises(StudyError, match="duplicate key 'seed'"):
        load_study_text("study:\n  name: x\n  seed: 1\n  seed: 2\n", "bad.yaml")
    with pytest.raises(StudyError, match="empty"):
        load_study_text("", "empty.yaml")
    with pytest.raises(StudyError, match="cannot read"):
        load_study(tmp_path / "nope.yaml")
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(StudyError, match="not UTF-8"):
        load_study(tmp_path / "bin.yaml")


def test_time_scale_scales_the_procedure_waits_only():
    s = load_study(PAPER)
    fast = s.scaled(0.01)
    assert fast.pause_s == pytest.approx(0.05)
    assert fast.familiarization_s == pytest.approx(3.0)
    assert fast.dwell_s == pytest.approx(0.005)
    assert fast.retry_s == s.retry_s  # waits on the gateway are not the study's clock
    assert fast.digest == s.digest
    with pytest.raises(ValueError):
        s.scaled(0)


@pytest.mark.parametrize("argv", [
    ["serve", "--study", "{bad}", "--script", "{script}"],
    ["participant", "new", "--study", "{bad}", "--data", "{data}"],
])
def test_cli_exits_2_with_one_line_and_no_traceback(tmp_path, argv):
    bad = tmp_path / "bad.yaml"
    bad.write_text(PAPER_TEXT.replace("  scheme: counterbalanced", "  scheme: nope"), encoding="utf-8")
    script = tmp_path / "script.yaml"
    script.write_text("- {when: {state: consent}, do: consent}\n", encoding="utf-8")
    args = [a.format(bad=bad, script=script, data=tmp_path / "data") for a in argv]
    if args[0] == "serve":
        args += ["--data", str(tmp_path / "data"), "--no-record"]
    p = subprocess.run([sys.executable, "-m", "comanip", *args], capture_output=True, text=True, timeout=60,
                       cwd=ROOT)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    line = _line_of("scheme: nope", bad.read_text())
    assert f"{bad}:{line}: condition_order.scheme: must be one of" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    # nothing was made
    assert not (tmp_path / "data" / "study.db").exists()
