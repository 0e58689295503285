"""`comanip analyze` on a small real study: three simulated participants recorded by `comanip serve`.

The sessions are run end to end with the integration harness (the real `comanip gateway --sim` and
a simulated headset on loopback, on one sped-up clock, recording on), each the paper's procedure
cut to its first two sets (B and soft-centre in the counterbalanced order), so the analysis reads
what a lab's data directory really holds: study.db, the session folders, session.mcap and the
exported tables.
"""

from __future__ import annotations

import csv
import json
from collections import Counter
from pathlib import Path

import pytest

from experiment_server.plan import SessionPlan
from experiment_server.study import load_study
from test_session_integration import (AUTO, PAPER, Peers, ScriptedPolicy, comanip, db_rows, finish, new_session,
                                      start_server)

pytestmark = pytest.mark.timeout(900)  # the module's fixture runs two whole (short) sessions first
PARTICIPANTS = 1
SETS = 2  # the paper's first two sets: B and soft-centre, in the participant's order
COMPARED = ("B", "soft-centre")
GROUPS = {"t_x±": ("t_x+", "t_x-"), "t_y±": ("t_y+", "t_y-"), "t_xy±±": ("t_xy++", "t_xy--"),
          "t_xy±∓": ("t_xy+-", "t_xy-+")}  # fmt: skip
TABLES = ["trial_counts", "completion_time_s_by_condition", "scaled_path_length_by_condition",
          "path_length_m_by_condition", "velocity_x", "tlx_per_set", "tlx_per_condition", "survey_pre_post",
          "likert_distribution"]  # fmt: skip
CSV_ONLY = ["trials", "tlx_administrations"]
FIGURES = ["velocity_x_histogram", "completion_time_s_per_task", "scaled_path_length_per_task", "likert"]
PNG = b"\x89PNG\r\n\x1a\n"


def read(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> tuple[Path, list[SessionPlan]]:
    """One data directory with three completed, recorded sessions; their plans as stored."""
    from experiment_server.demo import demo_study

    root = tmp_path_factory.mktemp("simulated_study")
    data = root / "data"
    study_file = demo_study(PAPER, SETS, root / "paper-2-sets.yaml")
    plans: list[SessionPlan] = []
    for k in range(PARTICIPANTS):
        _, sid = new_session(data, study_file)
        folder = root / f"peers{k}"
        folder.mkdir()
        peers = Peers(folder, ScriptedPolicy(seed=100 + k))
        try:
            log = root / f"serve{k}.log"
            finish(start_server(data, sid, AUTO, peers, log), log)
        finally:
            peers.close()
        assert (data / "sessions" / sid / "session.mcap").stat().st_size > 0
        plan = db_rows(data, "SELECT plan FROM sessions WHERE session_id = ?", sid)[0][0]
        plans.append(SessionPlan.from_dict(json.loads(plan)))
    return data, plans


def analyze(data: Path, out: Path, *extra: str) -> str:
    run = comanip("analyze", data / "sessions", "--out", out, *extra)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    print(run.stdout)
    return run.stdout


def expected_n(plans: list[SessionPlan], condition: str) -> Counter[str]:
    """Completed trials per task, group and Overall of one condition, from the plans (each task completes once)."""
    n: Counter[str] = Counter(t.task for p in plans for s in p.sets if s.condition == condition for t in s.tasks)
    for group, members in GROUPS.items():
        n[group] = sum(n[m] for m in members)
    n["Overall"] = sum(v for k, v in n.items() if k not in GROUPS)
    return n


def check_every_output(out: Path) -> None:
    for name in TABLES:
        assert (out / "tables" / f"{name}.csv").stat().st_size > 0, name
        assert (out / "tables" / f"{name}.md").read_text(encoding="utf-8").startswith("### "), name
    for name in CSV_ONLY:
        assert (out / "tables" / f"{name}.csv").stat().st_size > 0, name
    md = (out / "report.md").read_text(encoding="utf-8")
    page = (out / "report.html").read_text(encoding="utf-8")
    for name in FIGURES:
        png = (out / "figures" / f"{name}.png").read_bytes()
        assert png.startswith(PNG) and len(png) > 5000, name
        assert f"figures/{name}.png" in md and f'src="figures/{name}.png"' in page, name
    for name in TABLES:
        assert f"tables/{name}.csv" in md and f'href="tables/{name}.csv"' in page, name


def test_the_default_analysis_of_a_recorded_study_writes_every_table_and_figure(study, tmp_path):
    data, plans = study
    analysed = load_study(PAPER).analysis_conditions
    assert analysed == {"B"}
    out = tmp_path / "out"
    analyze(data, out)
    check_every_output(out)

    analysed_sets = sum(1 for p in plans for s in p.sets if s.counts_for_analysis)
    tasks_per_set = {len(s.tasks) for p in plans for s in p.sets}
    assert analysed_sets == PARTICIPANTS * 1 and tasks_per_set == {8}  # B once in the first 2 sets, 8 tasks each
    want = expected_n(plans, "B")
    assert want["Overall"] == analysed_sets * 8
    times = {r["task"]: r for r in read(out / "tables" / "completion_time_s_by_condition.csv")}
    for task in [*GROUPS, "Overall", *(t for t in want if t not in GROUPS and t != "Overall")]:
        assert int(times[task]["B_n"]) == want[task], task
        assert float(times[task]["B_mean"]) > 0, task
    assert not any(c.endswith("_n") and c != "B_n" for c in times["Overall"])  # only the analysed condition

    trials = read(out / "tables" / "trials.csv")
    completed = [r for r in trials if r["status"] == "completed"]
    assert len(completed) == want["Overall"] and {r["condition"] for r in trials} == {"B"}
    # path metrics come from the CMO poses in session.mcap (completion inside the goal tolerance
    # can end a path a little short of the start-goal distance, so no lower bound of 1.0)
    assert all(r["note"] == "" and int(r["n_samples"]) > 0 and float(r["scaled_path_length"]) > 0 for r in completed)

    admin = read(out / "tables" / "tlx_administrations.csv")
    keys = [(r["participant_id"], r["set_index"]) for r in admin]
    assert len(keys) == len(set(keys)) == analysed_sets
    assert {r["participant_id"] for r in admin} == {p.participant_plan.participant_id for p in plans}
    per_cond = {r["condition"]: r for r in read(out / "tables" / "tlx_per_condition.csv")}
    assert set(per_cond) == {"B"} and int(per_cond["B"]["n"]) == analysed_sets

    survey = {r["item_id"]: r for r in read(out / "tables" / "survey_pre_post.csv")}
    differential = [i.id for i in load_study(PAPER).pre.items if i.scale == "semantic_differential_7"]
    assert len(differential) == 10 and set(differential) <= set(survey)
    for item in differential:  # every participant answered before and after, so every change is paired
        assert survey[item]["scale"] == "semantic_differential_7"
        assert (survey[item]["pre_n"], survey[item]["post_n"], survey[item]["change_n"]) == (str(PARTICIPANTS),) * 3
    if PARTICIPANTS > 1:  # a spread needs two people
        assert any(float(survey[i]["pre_sd"]) > 0 for i in differential)  # the seeds gave different answers
    assert "Dangerous (1) - Safe (7)" in (out / "tables" / "survey_pre_post.md").read_text(encoding="utf-8")


def test_comparing_two_conditions_of_the_recorded_study(study, tmp_path):
    data, plans = study
    a, b = COMPARED
    out = tmp_path / "out"
    analyze(data, out, "--all-sets", "--compare", a, b)
    check_every_output(out)
    counts = {r["condition"]: r for r in read(out / "tables" / "trial_counts.csv")}
    assert set(counts) == {s.condition for p in plans for s in p.sets}
    times = {r["task"]: r for r in read(out / "tables" / "completion_time_s_by_condition.csv")}
    for cond in COMPARED:
        assert int(times["Overall"][f"{cond}_n"]) == expected_n(plans, cond)["Overall"]
    for metric in ("completion_time_s", "scaled_path_length"):
        rows = read(out / "tables" / f"compare_{a}_{b}_{metric}.csv")
        assert rows and rows[-1]["task"] == "Overall"
        tested = [r for r in rows if r["p_raw"]]
        assert tested, metric
        for r in tested:
            assert float(r["p_bonferroni"]) == pytest.approx(min(1.0, float(r["p_raw"]) * len(tested)))
        md = (out / "tables" / f"compare_{a}_{b}_{metric}.md").read_text(encoding="utf-8")
        assert f"tables/compare_{a}_{b}_{metric}.csv" in (out / "report.md").read_text(encoding="utf-8")
        assert md.startswith("### ")
    admin = read(out / "tables" / "tlx_administrations.csv")
    assert len(admin) == sum(p.n_sets for p in plans)
