"""`comanip analyze` on a small synthetic study: every table and figure, checked against the inputs."""

from __future__ import annotations

import csv
import math
import shutil
import statistics
from collections import Counter, defaultdict
from pathlib import Path

import pytest

import numpy as np

from analysis import data, report, tables
from analysis.synthetic import SyntheticStudy, write_study
from comanip.cli import main

STUDY = SyntheticStudy(participants=3, sets=4, analysis_sets=2, rate_hz=60.0, seed=11, abort_probability=0.05)

TABLES_IN_REPORT = [
    "trial_counts", "completion_time_s_by_condition", "scaled_path_length_by_condition", "path_length_m_by_condition",
    "velocity_x", "tlx_per_set", "tlx_per_condition", "survey_pre_post", "likert_distribution",
]  # fmt: skip
CSV_ONLY = ["trials", "tlx_administrations"]
FIGURES = ["velocity_x_histogram", "completion_time_s_per_task", "scaled_path_length_per_task", "likert"]


def read(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def by_key(rows: list[dict[str, str]], key: str) -> dict[str, dict[str, str]]:
    return {r[key]: r for r in rows}


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("study")
    write_study(root, STUDY)
    return root


@pytest.fixture(scope="module")
def default_run(study, tmp_path_factory) -> tuple[Path, int, str]:
    out = tmp_path_factory.mktemp("out")
    rc = main(["analyze", str(study), "--out", str(out)])
    return out, rc, ""


def all_rows(study: Path, rel: str) -> list[dict[str, str]]:
    out: list[dict[str, str]] = []
    for folder in sorted(p for p in study.iterdir() if p.is_dir()):
        out += read(folder / rel)
    return out


def test_every_table_and_figure_is_written(default_run, capsys):
    out, rc, _ = default_run
    assert rc == 0
    for name in TABLES_IN_REPORT:
        assert (out / "tables" / f"{name}.csv").stat().st_size > 0, name
        assert (out / "tables" / f"{name}.md").read_text().startswith("### ")
    for name in CSV_ONLY:
        assert (out / "tables" / f"{name}.csv").stat().st_size > 0
    for name in FIGURES:
        png = (out / "figures" / f"{name}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000, name
    md = (out / "report.md").read_text()
    page = (out / "report.html").read_text()
    for name in FIGURES:
        assert f"figures/{name}.png" in md and f'src="figures/{name}.png"' in page
    for name in TABLES_IN_REPORT:
        assert f"tables/{name}.csv" in md and f'href="tables/{name}.csv"' in page
    assert "<table>" in page and page.count("<table>") == len(TABLES_IN_REPORT)


def test_default_uses_only_the_sets_marked_for_analysis(default_run, study):
    out, _, _ = default_run
    trials = read(out / "tables" / "trials.csv")
    assert {r["condition"] for r in trials} == {"B"}
    expected = [r for r in all_rows(study, data.TRIALS_CSV) if r["counts_for_analysis"] == "true"]
    assert len(trials) == len(expected)
    counts = by_key(read(out / "tables" / "trial_counts.csv"), "condition")
    assert int(counts["B"]["completed"]) == sum(r["status"] == "completed" for r in expected)
    assert int(counts["B"]["aborted"]) == sum(r["status"] == "aborted" for r in expected)
    assert int(counts["B"]["sets"]) == STUDY.participants * STUDY.analysis_sets
    assert "left out" in (out / "report.md").read_text()


def test_completion_times_match_the_recorded_events(default_run, study):
    out, _, _ = default_run
    expected: dict[str, list[float]] = defaultdict(list)
    for r in all_rows(study, data.TRIALS_CSV):
        if r["counts_for_analysis"] == "true" and r["status"] == "completed":
            expected[r["task"]].append((int(r["completed_ns"]) - int(r["go_ns"])) / 1e9)
    table = by_key(read(out / "tables" / "completion_time_s_by_condition.csv"), "task")
    for task, values in expected.items():
        assert float(table[task]["B_mean"]) == pytest.approx(statistics.mean(values))
        assert float(table[task]["B_sd"]) == pytest.approx(statistics.stdev(values))
        assert int(table[task]["B_n"]) == len(values)
    pooled = expected["t_xy++"] + expected["t_xy--"]
    assert float(table["t_xy±±"]["B_mean"]) == pytest.approx(statistics.mean(pooled))
    everything = [v for vs in expected.values() for v in vs]
    assert float(table["Overall"]["B_mean"]) == pytest.approx(statistics.mean(everything))
    assert [r["task"] for r in read(out / "tables" / "completion_time_s_by_condition.csv")] == [
        "t_x+", "t_x-", "t_x±", "t_y+", "t_y-", "t_y±", "t_xy++", "t_xy--", "t_xy±±", "t_xy+-", "t_xy-+", "t_xy±∓",
        "Overall",
    ]  # fmt: skip


def test_path_metrics_are_plausible_for_the_generated_paths(default_run):
    out, _, _ = default_run
    for r in read(out / "tables" / "trials.csv"):
        if r["status"] != "completed":
            assert r["note"] == "aborted"
            continue
        direct = float(r["direct_distance_m"])
        expected_direct = math.sqrt(2) if r["task"].startswith("t_xy") else 1.0
        assert direct == pytest.approx(expected_direct, abs=0.1)
        # noise-free paths are never shorter than the straight line; the L-shaped ones reach sqrt(2)
        assert 0.98 < float(r["scaled_path_length"]) < 1.6
        assert float(r["path_length_m"]) == pytest.approx(float(r["scaled_path_length"]) * direct)


def test_velocity_table_and_histogram_cover_the_x_tasks(default_run):
    out, _, _ = default_run
    (row,) = read(out / "tables" / "velocity_x.csv")
    trials = [r for r in read(out / "tables" / "trials.csv") if r["status"] == "completed" and r["task"] in tables.X_TASKS]
    # every recorded sample from go to completion, roughly rate x duration per trial
    approx = sum(float(r["completion_time_s"]) * STUDY.rate_hz for r in trials)
    assert int(row["n_samples"]) == pytest.approx(approx, rel=0.05)
    assert abs(float(row["mean_mps"])) < 0.05 and 0.1 < float(row["sd_mps"]) < 0.6


def test_tlx_tables_recompute_the_scores(default_run, study):
    out, _, _ = default_run
    stored = [r for r in all_rows(study, data.TLX_CSV) if r["condition"] == "B"]
    per_cond = by_key(read(out / "tables" / "tlx_per_condition.csv"), "condition")
    assert set(per_cond) == {"B"}
    assert float(per_cond["B"]["raw_mean"]) == pytest.approx(statistics.mean(float(r["raw_score"]) for r in stored), abs=0.01)
    assert float(per_cond["B"]["weighted_mean"]) == pytest.approx(
        statistics.mean(float(r["weighted_score"]) for r in stored), abs=0.01
    )
    assert float(per_cond["B"]["effort_mean"]) == pytest.approx(statistics.mean(int(r["effort"]) for r in stored))
    assert int(per_cond["B"]["n"]) == len(stored)
    admin = read(out / "tables" / "tlx_administrations.csv")
    assert len(admin) == len(stored) and all(r["counts_for_analysis"] == "true" for r in admin)
    per_set = read(out / "tables" / "tlx_per_set.csv")
    assert sum(int(r["n"]) for r in per_set) == len(stored)


def test_survey_tables_match_the_answers(default_run, study):
    out, _, _ = default_run
    answers = all_rows(study, data.SURVEY_CSV)
    pre = {(r["participant_id"], r["item_id"]): int(r["value"]) for r in answers if r["questionnaire"] == "pre"}
    post = {(r["participant_id"], r["item_id"]): int(r["value"]) for r in answers if r["questionnaire"] == "post"}
    table = by_key(read(out / "tables" / "survey_pre_post.csv"), "item_id")
    assert "safe" in table and "strength" in table and "smooth" not in table  # smooth is asked only after
    changes = [post[k] - pre[k] for k in pre if k[1] == "safe"]
    assert float(table["safe"]["change_mean"]) == pytest.approx(statistics.mean(changes))
    assert float(table["safe"]["change_sd"]) == pytest.approx(statistics.stdev(changes))
    assert float(table["safe"]["pre_mean"]) == pytest.approx(statistics.mean(v for k, v in pre.items() if k[1] == "safe"))
    likert = read(out / "tables" / "likert_distribution.csv")
    counted = Counter((r["item_id"], r["questionnaire"], r["value"]) for r in answers if r["scale"] == "likert_5")
    for r in likert:
        for level in tables.LIKERT_LEVELS:
            assert int(r[f"n_{level}"]) == counted[(r["item_id"], r["questionnaire"], str(level))]
    assert {(r["item_id"], r["questionnaire"]) for r in likert} >= {("strength", "pre"), ("strength", "post"), ("rely", "post")}
    md = (out / "tables" / "survey_pre_post.md").read_text()
    assert "Dangerous (1) - Safe (7)" in md


def test_compare_two_conditions_with_all_sets(study, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["analyze", str(study), "--out", str(out), "--all-sets", "--compare", "A", "C"]) == 0
    rows = read(out / "tables" / "compare_A_C_completion_time_s.csv")
    assert rows[-1]["task"] == "Overall"
    m = sum(1 for r in rows if r["p_raw"])
    for r in rows:
        if r["p_raw"]:
            assert float(r["p_bonferroni"]) == pytest.approx(min(1.0, float(r["p_raw"]) * m))
    md = (out / "tables" / "compare_A_C_completion_time_s.md").read_text()
    assert f"Bonferroni-corrected over the {m} rows" in md
    counts = by_key(read(out / "tables" / "trial_counts.csv"), "condition")
    assert set(counts) == {"A", "B", "C"}
    assert "wrote" in capsys.readouterr().out


def test_reference_comparison_uses_the_common_tasks(study, tmp_path):
    ref = tmp_path / "hh.csv"
    lines = ["task,completion_time_s,scaled_path_length"]
    for i, task in enumerate(["t_x+", "t_x-", "t_y+", "t_y-", "t_xy++", "t_xy--"] * 5):
        lines.append(f"{task},{3.0 + 0.1 * i},{1.05 + 0.01 * (i % 7)}")
    ref.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    assert main(["analyze", str(study), "--out", str(out), "--reference", str(ref), "--reference-label", "HH",
                 "--label", "HSR"]) == 0  # fmt: skip
    rows = by_key(read(out / "tables" / "compare_reference_completion_time_s.csv"), "task")
    assert list(rows) == ["t_x+", "t_x-", "t_x±", "t_y+", "t_y-", "t_y±", "t_xy++", "t_xy--", "t_xy±±", "Overall"]
    assert int(rows["Overall"]["b_n"]) == 30
    ours = read(out / "tables" / "trials.csv")
    common = [r for r in ours if r["status"] == "completed" and not r["task"].startswith(("t_xy+-", "t_xy-+"))]
    assert int(rows["Overall"]["a_n"]) == len(common)
    md = (out / "tables" / "compare_reference_completion_time_s.md").read_text()
    assert "HSR vs HH" in md and "only one group has them: t_xy+-, t_xy-+" in md
    assert "HH" in (out / "report.md").read_text()


def test_damaged_sessions_are_reported_and_the_rest_analysed(study, tmp_path, capsys):
    root = tmp_path / "damaged"
    sessions = sorted(p for p in study.iterdir() if p.is_dir())
    good = shutil.copytree(sessions[0], root / "good")
    cut = shutil.copytree(sessions[1], root / "cut")
    raw = (cut / data.SESSION_MCAP).read_bytes()
    (cut / data.SESSION_MCAP).write_bytes(raw[: len(raw) // 3])
    gone = shutil.copytree(sessions[2], root / "gone")
    for rel in (data.TRIALS_CSV, data.TLX_CSV, data.SURVEY_CSV):
        (gone / rel).unlink()
    out = tmp_path / "out"
    assert main(["analyze", str(root), "--out", str(out), "--all-sets"]) == 0
    err = capsys.readouterr().err
    assert "cut: session.mcap: truncated or corrupt" in err
    assert "cut:" in err and "without path metrics, CMO poses do not cover the trial" in err
    assert "gone: tables/trials.csv: missing, skipped" in err
    assert "gone: nothing readable, session skipped" in err
    trials = read(out / "tables" / "trials.csv")
    cut_rows = [r for r in trials if r["session_id"] in {t["session_id"] for t in read(cut / data.TRIALS_CSV)}]
    assert cut_rows and all(r["completion_time_s"] for r in cut_rows if r["status"] == "completed")
    assert any(r["note"] == "CMO poses do not cover the trial" for r in cut_rows)
    assert {r["session_id"] for r in trials} == {read(good / data.TRIALS_CSV)[0]["session_id"], cut_rows[0]["session_id"]}
    assert "Skipped or partly used" in (out / "report.md").read_text()


def test_histogram_range_is_bounded_by_outliers(tmp_path):
    import numpy as np

    from analysis import figures

    # one absurd velocity (a timing glitch) must not ask for hundreds of thousands of bins
    path = figures.velocity_histograms({"B": np.array([0.1, -0.2, 0.0, 5000.0])}, tmp_path / "h.png")
    assert path.read_bytes()[:4] == b"\x89PNG"


def test_nothing_to_analyse_exits_2(tmp_path, capsys):
    (tmp_path / "s" / "tables").mkdir(parents=True)
    (tmp_path / "s" / "manifest.json").write_text("[]")
    assert main(["analyze", str(tmp_path / "s"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "nothing could be analysed" in err and "Traceback" not in err


def test_bad_arguments_exit_2(study, tmp_path, capsys):
    bad = tmp_path / "ref.csv"
    bad.write_text("task,completion_time_s\nt_x+,slow\n")
    assert main(["analyze", str(study), "--out", str(tmp_path / "o"), "--reference", str(bad)]) == 2
    assert "ref.csv line 2 field completion_time_s" in capsys.readouterr().err
    assert main(["analyze", str(study), "--out", str(tmp_path / "o"), "--compare", "A", "Z"]) == 2
    err = capsys.readouterr().err
    assert "no completed trials for ['A', 'Z']" in err and "--all-sets" in err
    assert main(["analyze", str(study), "--out", str(tmp_path / "o"), "--velocity-span", "-1"]) == 2


def _straight_trial(start_x: float, go_x: float, goal_x: float = 1.0) -> data.TrialRecord:
    """A completed t_x+ attempt whose CMO moved in a straight line from go_x to the goal in 4 s."""
    t = np.arange(0, 41) * 100_000_000
    x = go_x + (goal_x - go_x) * np.arange(41) / 40
    traj = data.Trajectory(t, x, np.zeros(41), np.zeros(41))
    return data.TrialRecord(participant_id="P-AAAAAA", session_id="S-1", set_index=0, condition="B",
                            counts_for_analysis=True, task="t_x+", attempt=1, status="completed", go_ns=0,
                            completed_ns=4_000_000_000, goal_x=goal_x, goal_y=0.0, goal_yaw=0.0,
                            start_x=start_x, start_y=0.0, trajectory=traj)


def test_a_trial_that_started_off_its_planned_start_is_flagged_and_scored_both_ways():
    """A 1 m task begun 0.83 m behind its start: the paper's scaled path length (over the actual
    start-to-end distance) looks normal, the one over the planned distance does not; the trial is flagged."""
    res, _, _ = report.trial_result(_straight_trial(start_x=0.0, go_x=-0.83), 0.0)
    assert res.scaled_path_length == pytest.approx(1.0)
    assert res.nominal_distance_m == pytest.approx(1.0)
    assert res.scaled_path_length_nominal == pytest.approx(1.83)
    assert res.start_offset_m == pytest.approx(0.83)
    assert res.note == report.OFF_START
    ok, _, _ = report.trial_result(_straight_trial(start_x=0.0, go_x=0.03), 0.0)
    assert ok.note == "" and ok.start_offset_m == pytest.approx(0.03)
    assert ok.scaled_path_length_nominal == pytest.approx(0.97)  # it started a little ahead
    strict, _, _ = report.trial_result(_straight_trial(start_x=0.0, go_x=0.03), 0.0, start_tolerance_m=0.02)
    assert strict.note == report.OFF_START


def test_off_start_trials_are_named_in_the_problems_and_the_summary():
    c = report.Collected()
    session = data.SessionData(path=Path("S-1"), session_id="S-1", participant_ids=("P-AAAAAA",),
                               trials=(_straight_trial(0.0, -0.83), _straight_trial(0.0, 0.0)), tlx=(), survey=(),
                               plan=None, manifest=None, pose_count=82, problems=())
    report.collect(session, report.AnalysisOptions(), c)
    assert any("1 trial(s) started away from its planned start" in p and "set 0 t_x+ attempt 1 (0.83 m)" in p
               for p in c.problems), c.problems
    summary = " ".join(report._summary_lines(c, report.AnalysisOptions()))
    assert "1 trial(s) started more than 0.05 m from their planned start" in summary
