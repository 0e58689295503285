"""The paper's tables, built from per-trial results, TLX records and survey answers.

Pure: values in, `Table` objects out; writing them as CSV, Markdown or HTML is in report.py.
A Table carries two forms of the same content: display cells ("4.69 ± 1.70", a bold p-value)
for the report, and plain numbers (mean, sd, n, p) for the CSV so nobody has to parse
"±" back out.

Row layout (the paper's, extended with the two tasks it left out of the human-human comparison):
t_x+, t_x-, t_x±, t_y+, t_y-, t_y±, t_xy++, t_xy--, t_xy±±, t_xy+-, t_xy-+, t_xy±∓, Overall.
The paper's t_xy±± is t_xy++ with t_xy-- (same signs); t_xy+- with t_xy-+ is reported as t_xy±∓.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from analysis import stats
from analysis.data import SurveyAnswer, TlxRecord
from experiment_server.tlx import LABELS as TLX_LABELS
from experiment_server.tlx import SUBSCALES, raw_tlx, weighted_tlx

TASKS: tuple[str, ...] = ("t_x+", "t_x-", "t_y+", "t_y-", "t_xy++", "t_xy--", "t_xy+-", "t_xy-+")
GROUPS: dict[str, tuple[str, ...]] = {
    "t_x±": ("t_x+", "t_x-"),
    "t_y±": ("t_y+", "t_y-"),
    "t_xy±±": ("t_xy++", "t_xy--"),
    "t_xy±∓": ("t_xy+-", "t_xy-+"),
}
OVERALL = "Overall"
X_TASKS: tuple[str, ...] = GROUPS["t_x±"]

METRICS: dict[str, tuple[str, str]] = {
    # metric -> (display name, unit)
    "completion_time_s": ("Completion time", "s"),
    "scaled_path_length": ("Scaled path length", ""),
    "path_length_m": ("Path length", "m"),
}
LIKERT_LEVELS = (1, 2, 3, 4, 5)


@dataclass(frozen=True)
class TrialResult:
    """One trial attempt with its metrics (nan where a metric could not be computed, with a note)."""

    participant_id: str
    session_id: str
    set_index: int
    condition: str
    counts_for_analysis: bool
    task: str
    attempt: int
    status: str
    completion_time_s: float
    path_length_m: float
    direct_distance_m: float
    scaled_path_length: float
    n_samples: int
    max_gap_s: float
    note: str = ""
    # How far from its planned start the trial began, and the path against the planned distance:
    # a trial that starts off its start moves a different distance than the task names.
    start_offset_m: float = float("nan")  # CMO at go to the planned start
    nominal_distance_m: float = float("nan")  # planned start to goal
    scaled_path_length_nominal: float = float("nan")  # path length / nominal distance


@dataclass(frozen=True)
class Cell:
    text: str
    bold: bool = False


@dataclass(frozen=True)
class Table:
    """One table in display form and in numeric (CSV) form."""

    name: str  # file stem
    title: str
    header: tuple[str, ...]
    rows: tuple[tuple[Cell, ...], ...]
    csv_header: tuple[str, ...]
    csv_rows: tuple[tuple[object, ...], ...]
    notes: tuple[str, ...] = ()
    in_report: bool = True


Sample = Mapping[str, Sequence[float]]  # task -> values of one metric for one group


def row_layout(tasks: Iterable[str]) -> list[tuple[str, tuple[str, ...], bool]]:
    """(label, member tasks, is a group) for every task and group that has a present member, then Overall."""
    present = set(tasks)
    rows: list[tuple[str, tuple[str, ...], bool]] = []
    for label, members in GROUPS.items():
        here = tuple(t for t in members if t in present)
        rows += [(t, (t,), False) for t in here]
        if here:
            rows.append((label, here, True))
    known = {t for m in GROUPS.values() for t in m}
    rows += [(t, (t,), False) for t in sorted(present - known)]
    if present:
        ordered = [t for t in TASKS if t in present] + sorted(present - known)
        rows.append((OVERALL, tuple(ordered), True))
    return rows


def metric_sample(results: Iterable[TrialResult], metric: str) -> dict[str, list[float]]:
    """task -> finite values of `metric` over completed trials."""
    out: dict[str, list[float]] = defaultdict(list)
    for r in results:
        v = getattr(r, metric)
        if r.status == "completed" and math.isfinite(v):
            out[r.task].append(float(v))
    return dict(out)


def _pooled(sample: Sample, members: Sequence[str]) -> list[float]:
    return [v for t in members for v in sample.get(t, ())]


def _metric_title(metric: str) -> str:
    name, unit = METRICS[metric]
    return f"{name} ({unit})" if unit else name


def descriptive_table(metric: str, groups: Mapping[str, Sample], name: str) -> Table:
    """Mean ± SD (n) of one metric per task row, one column per group (condition)."""
    tasks = {t for s in groups.values() for t, v in s.items() if v}
    layout = row_layout(tasks)
    header = ("Task", *(f"{g} (mean ± SD)" for g in groups), *(f"{g} n" for g in groups))
    csv_header = ("task", *(f"{g}_{k}" for g in groups for k in ("mean", "sd", "n")))
    rows, csv_rows = [], []
    for label, members, is_group in layout:
        summaries = [stats.summarize(_pooled(s, members)) for s in groups.values()]
        rows.append((Cell(label, is_group), *(Cell(stats.format_mean_sd(s)) for s in summaries),
                     *(Cell(str(s.n)) for s in summaries)))  # fmt: skip
        csv_rows.append((label, *(x for s in summaries for x in (s.mean, s.sd, s.n))))
    return Table(
        name=name,
        title=f"{_metric_title(metric)} per task, mean ± SD (sample SD)",
        header=header,
        rows=tuple(rows),
        csv_header=csv_header,
        csv_rows=tuple(csv_rows),
    )


def comparison_table(metric: str, label_a: str, a: Sample, label_b: str, b: Sample, name: str) -> Table:
    """The paper's comparison: mean ± SD for both groups and a Bonferroni-corrected Brunner-Munzel p per row.

    Only tasks with data in both groups enter (the paper compared only the tasks common to both
    studies), in their own rows, in the groups and in Overall. The Bonferroni family is every
    row of this table that got a p-value.
    """
    common = {t for t in set(a) & set(b) if a[t] and b[t]}
    only = sorted((set(a) | set(b)) - common)
    layout = row_layout(common)
    tests = [stats.brunner_munzel(_pooled(a, m), _pooled(b, m)) for _, m, _ in layout]
    adjusted = stats.bonferroni([t.p for t in tests])
    m = sum(1 for t in tests if not math.isnan(t.p))
    rows, csv_rows = [], []
    for (label, members, is_group), test, p_adj in zip(layout, tests, adjusted, strict=True):
        sa, sb = stats.summarize(_pooled(a, members)), stats.summarize(_pooled(b, members))
        significant = not math.isnan(p_adj) and p_adj < stats.ALPHA
        rows.append((Cell(label, is_group), Cell(stats.format_mean_sd(sa)), Cell(stats.format_mean_sd(sb)),
                     Cell(stats.format_p(p_adj), significant), Cell(f"{sa.n} / {sb.n}")))  # fmt: skip
        csv_rows.append((label, sa.mean, sa.sd, sa.n, sb.mean, sb.sd, sb.n, test.statistic, test.p_hat, test.p,
                         p_adj, test.note))  # fmt: skip
    notes = [
        f"p: two-sided Brunner-Munzel test of {label_a} against {label_b}, Bonferroni-corrected over the "
        f"{m} rows of this table that have a p-value (p × {m}, capped at 1); bold: corrected p < {stats.ALPHA}.",
    ]
    if only:
        notes.append(f"Tasks left out because only one group has them: {', '.join(only)}.")
    notes += sorted({f"{label}: {t.note}" for (label, _, _), t in zip(layout, tests, strict=True) if t.note})
    return Table(
        name=name,
        title=f"{label_a} vs {label_b}: {_metric_title(metric).lower()}",
        header=("Task", f"{label_a} (mean ± SD)", f"{label_b} (mean ± SD)", "p-value", "n"),
        rows=tuple(rows),
        csv_header=("task", "a_mean", "a_sd", "a_n", "b_mean", "b_sd", "b_n", "bm_statistic", "p_hat",
                    "p_raw", "p_bonferroni", "note"),  # fmt: skip
        csv_rows=tuple(csv_rows),
        notes=tuple(notes),
    )


def velocity_table(samples: Mapping[str, np.ndarray], stationary_mps: float = 0.05) -> Table:
    """World-frame x-velocity of the x-direction tasks per group: mean ± SD and the share of near-zero samples."""
    rows, csv_rows = [], []
    for g, v in samples.items():
        s = stats.summarize(v)
        still = float(np.mean(np.abs(v) < stationary_mps)) if len(v) else float("nan")
        rows.append((Cell(g), Cell(stats.format_mean_sd(s, 3)), Cell(f"{100 * still:.1f} %"), Cell(str(s.n))))
        csv_rows.append((g, s.mean, s.sd, still, s.n))
    return Table(
        name="velocity_x",
        title="World-frame x-velocity in the x-direction tasks (t_x+, t_x-)",
        header=("Group", "v_x (m/s, mean ± SD)", f"|v_x| < {stationary_mps} m/s", "samples"),
        rows=tuple(rows),
        csv_header=("group", "mean_mps", "sd_mps", "share_stationary", "n_samples"),
        csv_rows=tuple(csv_rows),
    )


def trial_table(results: Sequence[TrialResult]) -> Table:
    """Every trial attempt with its metrics (CSV only: too long for the report)."""
    cols = tuple(TrialResult.__dataclass_fields__)
    csv_rows = tuple(tuple(getattr(r, c) for c in cols) for r in results)
    return Table("trials", "Per-trial metrics", cols, (), cols, csv_rows, in_report=False)


def counts_table(results: Sequence[TrialResult], skipped_notes: Mapping[str, int]) -> Table:
    """Per condition: sets, completed trials, aborted attempts, trials with path metrics."""
    by_cond: dict[str, list[TrialResult]] = defaultdict(list)
    for r in results:
        by_cond[r.condition].append(r)
    rows, csv_rows = [], []
    for cond in sorted(by_cond):
        rs = by_cond[cond]
        sets = len({(r.session_id, r.set_index) for r in rs})
        done = sum(r.status == "completed" for r in rs)
        aborted = sum(r.status == "aborted" for r in rs)
        with_path = sum(r.status == "completed" and math.isfinite(r.scaled_path_length) for r in rs)
        parts = len({r.participant_id for r in rs})
        vals = (cond, parts, sets, done, aborted, with_path)
        rows.append(tuple(Cell(str(v)) for v in vals))
        csv_rows.append(vals)
    notes = tuple(f"{n} trial(s) without path metrics: {why}" for why, n in sorted(skipped_notes.items()))
    return Table(
        name="trial_counts",
        title="Trials analysed per condition",
        header=("Condition", "Participants", "Sets", "Completed trials", "Aborted attempts", "With path metrics"),
        rows=tuple(rows),
        csv_header=("condition", "participants", "sets", "completed", "aborted", "with_path_metrics"),
        csv_rows=tuple(csv_rows),
        notes=notes,
    )


# ----------------------------------------------------------------------------------- NASA-TLX


def _tlx_scores(r: TlxRecord) -> tuple[float, float]:
    """Scores recomputed from the stored inputs (never trusted from the file)."""
    raw = raw_tlx(r.ratings)
    weighted = weighted_tlx(r.ratings, r.weights) if r.weights is not None else float("nan")
    return raw, weighted


def tlx_tables(records: Sequence[TlxRecord], counts: Mapping[tuple[str, int], bool]) -> list[Table]:
    """Every administration (CSV), the mean per set index, and the mean per condition with subscales."""
    cols = ("participant_id", "session_id", "set_index", "condition", "counts_for_analysis", *SUBSCALES,
            "raw_tlx", "weighted_tlx")  # fmt: skip
    admin_rows = []
    for r in records:
        raw, weighted = _tlx_scores(r)
        admin_rows.append((r.participant_id, r.session_id, r.set_index, r.condition,
                           counts.get((r.session_id, r.set_index), False), *(r.ratings[s] for s in SUBSCALES),
                           raw, weighted))  # fmt: skip
    admin = Table("tlx_administrations", "NASA-TLX, every administration", cols, (), cols, tuple(admin_rows), in_report=False)

    def grouped(key_of, key_name: str, name: str, title: str, with_subscales: bool) -> Table:
        groups: dict[object, list[TlxRecord]] = defaultdict(list)
        for r in records:
            groups[key_of(r)].append(r)
        header = [key_name, "Raw TLX (mean ± SD)", "Weighted TLX (mean ± SD)", "n"]
        csv_header = [key_name.lower().replace(" ", "_"), "raw_mean", "raw_sd", "weighted_mean", "weighted_sd", "n"]
        if with_subscales:
            header += [TLX_LABELS[s] for s in SUBSCALES]
            csv_header += [f"{s}_mean" for s in SUBSCALES]
        rows, csv_rows = [], []
        for k in sorted(groups):
            rs = groups[k]
            scores = [_tlx_scores(r) for r in rs]
            raw = stats.summarize([s[0] for s in scores])
            wtd = stats.summarize([s[1] for s in scores])
            row = [Cell(str(k)), Cell(stats.format_mean_sd(raw, 1)), Cell(stats.format_mean_sd(wtd, 1)), Cell(str(raw.n))]
            csv_row: list[object] = [k, raw.mean, raw.sd, wtd.mean, wtd.sd, raw.n]
            if with_subscales:
                means = [float(np.mean([r.ratings[s] for r in rs])) for s in SUBSCALES]
                row += [Cell(f"{m:.1f}") for m in means]
                csv_row += means
            rows.append(tuple(row))
            csv_rows.append(tuple(csv_row))
        return Table(name, title, tuple(header), tuple(rows), tuple(csv_header), tuple(csv_rows),
                     notes=("Scores recomputed from the stored ratings and weights (0-100; weighted = "
                            "sum(rating × weight) / 15); n/a where no pairwise weights were collected.",))  # fmt: skip

    per_set = grouped(lambda r: r.set_index, "Set", "tlx_per_set", "NASA-TLX per set (across participants)", False)
    per_cond = grouped(lambda r: r.condition, "Condition", "tlx_per_condition", "NASA-TLX per condition", True)
    return [admin, per_set, per_cond]


# ----------------------------------------------------------------------------------- surveys


def _anchors(answers: Sequence[SurveyAnswer]) -> str:
    a = answers[0]
    top = 7 if a.scale == "semantic_differential_7" else 5
    return f"{a.anchor_low} (1) - {a.anchor_high} ({top})" if a.anchor_low or a.anchor_high else a.item_id


def survey_pre_post_table(answers: Sequence[SurveyAnswer]) -> Table:
    """Per item asked before and after: pre, post and the per-participant change, mean ± SD (like the paper's table)."""
    by_item: dict[str, dict[str, dict[str, int]]] = defaultdict(lambda: {"pre": {}, "post": {}})
    sample: dict[str, list[SurveyAnswer]] = defaultdict(list)
    for a in answers:
        by_item[a.item_id][a.questionnaire][a.participant_id] = a.value
        sample[a.item_id].append(a)
    rows, csv_rows = [], []
    for item in sorted(by_item, key=lambda i: (sample[i][0].scale != "semantic_differential_7", i)):
        pre, post = by_item[item]["pre"], by_item[item]["post"]
        if not pre or not post:
            continue
        paired = sorted(set(pre) & set(post))
        s_pre, s_post = stats.summarize(list(pre.values())), stats.summarize(list(post.values()))
        s_chg = stats.summarize([post[p] - pre[p] for p in paired])
        rows.append((Cell(item), Cell(_anchors(sample[item])), Cell(stats.format_mean_sd(s_pre)),
                     Cell(stats.format_mean_sd(s_post)), Cell(stats.format_mean_sd(s_chg)), Cell(str(s_chg.n))))  # fmt: skip
        csv_rows.append((item, sample[item][0].scale, s_pre.mean, s_pre.sd, s_pre.n, s_post.mean, s_post.sd, s_post.n,
                         s_chg.mean, s_chg.sd, s_chg.n))  # fmt: skip
    return Table(
        name="survey_pre_post",
        title="Survey items asked before and after the study: pre, post and per-participant change",
        header=("Item", "Scale", "Pre-study", "Post-study", "Avg. change", "n paired"),
        rows=tuple(rows),
        csv_header=("item_id", "scale", "pre_mean", "pre_sd", "pre_n", "post_mean", "post_sd", "post_n",
                    "change_mean", "change_sd", "change_n"),  # fmt: skip
        csv_rows=tuple(csv_rows),
        notes=("Change = post - pre per participant who answered both; mean ± SD with sample SD.",),
    )


def likert_distribution(answers: Sequence[SurveyAnswer]) -> dict[tuple[str, str], list[int]]:
    """(item, questionnaire) -> counts at levels 1..5 for the 5-point Likert items."""
    counts: dict[tuple[str, str], Counter[int]] = defaultdict(Counter)
    for a in answers:
        if a.scale == "likert_5":
            counts[(a.item_id, a.questionnaire)][a.value] += 1
    return {k: [c[level] for level in LIKERT_LEVELS] for k, c in sorted(counts.items())}


def likert_table(answers: Sequence[SurveyAnswer]) -> Table:
    """Counts per level of every Likert item, per questionnaire, with mean ± SD."""
    rows, csv_rows = [], []
    for (item, q), c in likert_distribution(answers).items():
        values = [lvl for lvl, n in zip(LIKERT_LEVELS, c, strict=True) for _ in range(n)]
        s = stats.summarize(values)
        rows.append((Cell(item), Cell(q), *(Cell(str(n)) for n in c), Cell(stats.format_mean_sd(s)), Cell(str(s.n))))
        csv_rows.append((item, q, *c, s.mean, s.sd, s.n))
    return Table(
        name="likert_distribution",
        title="5-point Likert items: answers per level",
        header=("Item", "Survey", *(str(lvl) for lvl in LIKERT_LEVELS), "Mean ± SD", "n"),
        rows=tuple(rows),
        csv_header=("item_id", "questionnaire", *(f"n_{lvl}" for lvl in LIKERT_LEVELS), "mean", "sd", "n"),
        csv_rows=tuple(csv_rows),
    )
