"""The whole analysis: sessions in, tables (CSV + Markdown), figures (PNG) and a report out.

Sessions are read one at a time and reduced to per-trial results and x-velocity samples
before the next is read, so memory grows with the number of trials, not with the poses.
Everything a session could not give is collected as one line per problem and printed and
written into the report, never dropped silently.
"""

from __future__ import annotations

import csv
import html
import math
import re
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from analysis import figures, metrics
from analysis.data import (
    SessionData,
    SurveyAnswer,
    TlxRecord,
    TrialRecord,
    find_sessions,
    load_reference,
    load_session,
)
from analysis.tables import (
    METRICS,
    X_TASKS,
    Sample,
    Table,
    TrialResult,
    comparison_table,
    counts_table,
    descriptive_table,
    likert_distribution,
    likert_table,
    metric_sample,
    survey_pre_post_table,
    tlx_tables,
    trial_table,
    velocity_table,
)

COMPARED_METRICS = ("completion_time_s", "scaled_path_length")


OFF_START = "started away from its planned start"
START_TOLERANCE_M = 0.05  # studies/paper.yaml's completion tolerance: a task's start is reached within it


class AnalysisError(ValueError):
    """The analysis as asked cannot run (bad reference file, unknown condition, nothing to analyse)."""


@dataclass(frozen=True)
class AnalysisOptions:
    all_sets: bool = False  # default: only the sets the study marks for the analysis
    reference: Path | None = None
    reference_label: str = "reference"
    ours_label: str = "ours"
    compare: tuple[str, str] | None = None
    velocity_span_s: float = 0.0
    start_tolerance_m: float = START_TOLERANCE_M  # a trial whose CMO at go is further from its planned start is flagged


@dataclass
class Collected:
    """What the sessions gave, reduced: per-trial results, velocity samples, TLX, survey."""

    results: list[TrialResult] = field(default_factory=list)
    vx: dict[str, list[np.ndarray]] = field(default_factory=dict)  # condition -> x-velocity arrays
    tlx: list[TlxRecord] = field(default_factory=list)
    tlx_counts: dict[tuple[str, int], bool] = field(default_factory=dict)
    survey: list[SurveyAnswer] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    no_path: Counter[str] = field(default_factory=Counter)
    sessions_used: int = 0
    excluded_sets: int = 0


@dataclass(frozen=True)
class AnalysisOutput:
    sessions_used: int
    written: tuple[Path, ...]
    problems: tuple[str, ...]


NO_POSES = "CMO poses do not cover the trial"


def trial_result(tr: TrialRecord, velocity_span_s: float,
                 start_tolerance_m: float = START_TOLERANCE_M) -> tuple[TrialResult, np.ndarray | None, str]:
    """Metrics of one attempt, its x-velocity samples, and the full reason when path metrics are missing.

    Completion time needs only the trial's events, so it is kept even when the poses are missing;
    TrialResult.note then says why in a few words that can be counted.
    """
    nan = float("nan")
    base = dict(
        participant_id=tr.participant_id, session_id=tr.session_id, set_index=tr.set_index, condition=tr.condition,
        counts_for_analysis=tr.counts_for_analysis, task=tr.task, attempt=tr.attempt, status=tr.status,
    )  # fmt: skip
    no_path = dict(path_length_m=nan, direct_distance_m=nan, scaled_path_length=nan, n_samples=0, max_gap_s=nan)
    if tr.status != "completed" or tr.go_ns is None or tr.completed_ns is None:
        return TrialResult(**base, completion_time_s=nan, **no_path, note="aborted"), None, ""
    ct = (tr.completed_ns - tr.go_ns) / metrics.NS_PER_S
    traj = tr.trajectory
    if traj is None:
        return TrialResult(**base, completion_time_s=ct, **no_path, note="no session.mcap"), None, "no session.mcap"
    try:
        m = metrics.trial_metrics(traj.t_ns, traj.x, traj.y, tr.go_ns, tr.completed_ns)
        vx = None
        if tr.task in X_TASKS:
            vx = metrics.trial_x_velocities(traj.t_ns, traj.x, traj.y, tr.go_ns, tr.completed_ns, velocity_span_s)
    except metrics.NoCoverage as exc:
        return TrialResult(**base, completion_time_s=ct, **no_path, note=NO_POSES), None, str(exc)
    except metrics.MetricsError as exc:
        return TrialResult(**base, completion_time_s=ct, **no_path, note=str(exc)), None, str(exc)
    note = "" if math.isfinite(m.scaled_path_length) else "start within 5 cm of the goal"
    start = _start_check(tr, m, start_tolerance_m)
    if start["start_offset_m"] > start_tolerance_m and not note:
        note = OFF_START
    res = TrialResult(**base, completion_time_s=ct, path_length_m=m.path_length_m, direct_distance_m=m.direct_distance_m,
                      scaled_path_length=m.scaled_path_length, n_samples=m.n_samples, max_gap_s=m.max_gap_s, note=note,
                      **start)  # fmt: skip
    return res, vx, note


def _start_check(tr: TrialRecord, m: metrics.TrialMetrics, start_tolerance_m: float) -> dict[str, float]:
    """Where the trial began against its planned start (trials.csv start_x/start_y), and the path
    length over the planned distance beside the paper's (over the actual start-to-end distance)."""
    nan = float("nan")
    if tr.start_x is None or tr.start_y is None:
        return dict(start_offset_m=nan, nominal_distance_m=nan, scaled_path_length_nominal=nan)
    nominal = math.hypot(tr.goal_x - tr.start_x, tr.goal_y - tr.start_y)
    return dict(start_offset_m=math.hypot(m.go_x - tr.start_x, m.go_y - tr.start_y), nominal_distance_m=nominal,
                scaled_path_length_nominal=m.path_length_m / nominal if nominal >= metrics.MIN_DIRECT_DISTANCE_M else nan)


def collect(session: SessionData, options: AnalysisOptions, into: Collected) -> None:
    """Reduce one loaded session into `into`."""
    name = session.path.name
    into.problems += [f"{name}: {p}" for p in session.problems]
    if not session.usable:
        into.problems.append(f"{name}: nothing readable, session skipped")
        return
    into.sessions_used += 1
    counts: dict[tuple[str, int], bool] = {}
    for tr in session.trials:
        key = (tr.session_id, tr.set_index)
        counts[key] = counts.get(key, False) or tr.counts_for_analysis
    if not options.all_sets:
        into.excluded_sets += sum(1 for v in counts.values() if not v)
    missing: dict[str, list[str]] = {}  # note -> "set 3 t_x+ (detail)" of each trial without path metrics
    off_start: list[str] = []  # trials whose CMO at go was further than the tolerance from the planned start
    for tr in session.trials:
        if not (options.all_sets or tr.counts_for_analysis):
            continue
        res, vx, detail = trial_result(tr, options.velocity_span_s, options.start_tolerance_m)
        into.results.append(res)
        if res.note == OFF_START:
            off_start.append(f"set {tr.set_index} {tr.task} attempt {tr.attempt} ({res.start_offset_m:.2f} m)")
        if res.status == "completed" and math.isnan(res.scaled_path_length):
            into.no_path[res.note] += 1
            missing.setdefault(res.note, []).append(f"set {tr.set_index} {tr.task} attempt {tr.attempt} ({detail})")
        if vx is not None and len(vx):
            into.vx.setdefault(tr.condition, []).append(vx)
    if off_start:
        more = f" and {len(off_start) - 1} more" if len(off_start) > 1 else ""
        into.problems.append(f"{name}: {len(off_start)} trial(s) {OFF_START} (CMO at go more than "
                             f"{options.start_tolerance_m:g} m from it): first {off_start[0]}{more}")
    for note, which in missing.items():
        more = f" and {len(which) - 1} more" if len(which) > 1 else ""
        into.problems.append(f"{name}: {len(which)} trial(s) without path metrics, {note}: first {which[0]}{more}")
    for rec in session.tlx:
        key = (rec.session_id, rec.set_index)
        if key not in counts:
            into.problems.append(f"{name}: TLX of set {rec.set_index} has no trials, so whether it counts is unknown; "
                                 "used only with --all-sets")  # fmt: skip
        if options.all_sets or counts.get(key, False):
            into.tlx.append(rec)
            into.tlx_counts[key] = counts.get(key, False)
    into.survey += session.survey


def _slug(name: str) -> str:
    """A condition name made safe for a file name."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "_"


def build_tables(
    c: Collected, options: AnalysisOptions, ref: dict[str, dict[str, list[float]]] | None
) -> tuple[list[Table], dict[str, dict[str, Sample]]]:
    """Every table, and the per-metric samples (group -> task -> values) the figures use."""
    conditions = sorted({r.condition for r in c.results})
    by_cond = {m: {cond: metric_sample([r for r in c.results if r.condition == cond], m) for cond in conditions}
               for m in METRICS}  # fmt: skip
    tables: list[Table] = [counts_table(c.results, c.no_path)]
    plotted: dict[str, dict[str, Sample]] = {m: dict(by_cond[m]) for m in COMPARED_METRICS}
    if ref is not None:
        ours = {m: metric_sample(c.results, m) for m in METRICS}
        for m in COMPARED_METRICS:
            if m in ref:
                tables.append(comparison_table(m, options.ours_label, ours[m], options.reference_label, ref[m],
                                               f"compare_reference_{m}"))  # fmt: skip
                plotted[m][options.reference_label] = ref[m]
        unmatched = sorted({t for s in ref.values() for t in s} - {r.task for r in c.results})
        if unmatched:
            c.problems.append(f"{options.reference}: tasks not in the sessions: {unmatched}")
    if options.compare is not None:
        a, b = options.compare
        for m in COMPARED_METRICS:
            tables.append(comparison_table(m, a, by_cond[m].get(a, {}), b, by_cond[m].get(b, {}),
                                           f"compare_{_slug(a)}_{_slug(b)}_{m}"))  # fmt: skip
    for m in METRICS:
        tables.append(descriptive_table(m, by_cond[m], f"{m}_by_condition"))
    vx = {cond: np.concatenate(v) for cond, v in sorted(c.vx.items())}
    if vx:
        tables.append(velocity_table(vx))
    if c.tlx:
        tables += tlx_tables(c.tlx, c.tlx_counts)
    if c.survey:
        tables += [survey_pre_post_table(c.survey), likert_table(c.survey)]
    tables.append(trial_table(c.results))
    return tables, plotted


def _check_compare(c: Collected, options: AnalysisOptions) -> None:
    if options.compare is None:
        return
    have = {r.condition for r in c.results if r.status == "completed"}
    missing = [x for x in options.compare if x not in have]
    if missing:
        hint = "" if options.all_sets else " (only the sets marked for the analysis are used; try --all-sets)"
        raise AnalysisError(f"--compare: no completed trials for {missing}; conditions present: {sorted(have)}{hint}")


# ----------------------------------------------------------------------------------- writing


def _csv_value(v: object) -> object:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return v


def write_csv(table: Table, path: Path) -> Path:
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(table.csv_header)
        w.writerows([_csv_value(v) for v in row] for row in table.csv_rows)
    return path


def markdown(table: Table) -> str:
    """The table as GitHub Markdown with its title and notes."""
    esc = lambda s: s.replace("|", "\\|")  # noqa: E731
    lines = [f"### {table.title}", "", "| " + " | ".join(esc(h) for h in table.header) + " |",
             "|" + "|".join(["---"] + [":---:"] * (len(table.header) - 1)) + "|"]  # fmt: skip
    for row in table.rows:
        lines.append("| " + " | ".join(f"**{esc(c.text)}**" if c.bold else esc(c.text) for c in row) + " |")
    lines += [""] + [f"{n}  " for n in table.notes]
    return "\n".join(lines).rstrip() + "\n"


def html_table(table: Table) -> str:
    e = html.escape
    out = [f"<h3>{e(table.title)}</h3>", "<table>", "<tr>" + "".join(f"<th>{e(h)}</th>" for h in table.header) + "</tr>"]
    for row in table.rows:
        out.append("<tr>" + "".join(f"<td><b>{e(c.text)}</b></td>" if c.bold else f"<td>{e(c.text)}</td>" for c in row) + "</tr>")
    out.append("</table>")
    out += [f'<p class="note">{e(n)}</p>' for n in table.notes]
    return "\n".join(out)


_CSS = """body{font-family:sans-serif;max-width:72em;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:.5em 0}th,td{border:1px solid #ccc;padding:.25em .6em;text-align:center}
th{background:#f0f0f0}td:first-child{text-align:left}.note{font-size:.9em;color:#555;margin:.2em 0}
img{max-width:100%}pre{background:#f7f7f7;padding:.5em;white-space:pre-wrap}"""


def _draw_figures(c: Collected, plotted: dict[str, dict[str, Sample]], fig_dir: Path) -> list[tuple[str, Path]]:
    out: list[tuple[str, Path]] = []
    vx = {cond: np.concatenate(v) for cond, v in sorted(c.vx.items())}
    if vx:
        out.append(("x-velocity histograms", figures.velocity_histograms(vx, fig_dir / "velocity_x_histogram.png")))
    for m in COMPARED_METRICS:
        if any(s for s in plotted[m].values()):
            name, unit = METRICS[m]
            label = f"{name} ({unit})" if unit else name
            out.append((f"{name} per task", figures.task_boxplots(plotted[m], label, f"{name} per task",
                                                                  fig_dir / f"{m}_per_task.png")))  # fmt: skip
    dist = likert_distribution(c.survey)
    if dist:
        anchors = {a.item_id: (a.anchor_low, a.anchor_high) for a in c.survey if a.scale == "likert_5"}
        out.append(("Likert answers", figures.likert_bars(dist, anchors, fig_dir / "likert.png")))
    return out


def _summary_lines(c: Collected, options: AnalysisOptions) -> list[str]:
    sets = "every set" if options.all_sets else "the sets the study marks for the analysis (counts_for_analysis)"
    lines = [
        f"Sessions analysed: {c.sessions_used}; participants: {len({r.participant_id for r in c.results})}; "
        f"trial attempts: {len(c.results)}.",
        f"Sets used: {sets}" + (f"; {c.excluded_sets} set(s) left out." if c.excluded_sets else "."),
        "Velocities: finite differences of the recorded CMO poses, "
        + (f"symmetric over {options.velocity_span_s} s." if options.velocity_span_s else "no smoothing."),
        "Scaled path length: path length over the actual start-to-end distance (the CMO at go and at "
        "completion), as the paper's table defines it; trials.csv also gives it over the planned distance "
        "(scaled_path_length_nominal) and each trial's start_offset_m. "
        + (f"{off} trial(s) started more than {options.start_tolerance_m:g} m from their planned start (note: "
           f"{OFF_START!r})." if (off := sum(r.note == OFF_START for r in c.results)) else
           f"Every trial started within {options.start_tolerance_m:g} m of its planned start."),
    ]
    return lines


def write_report(
    c: Collected, tables: Sequence[Table], figs: Sequence[tuple[str, Path]], options: AnalysisOptions, out: Path
) -> list[Path]:
    summary = _summary_lines(c, options)
    md = ["# Study analysis", "", *[f"{s}  " for s in summary], ""]
    body = ["<h1>Study analysis</h1>", *[f"<p>{html.escape(s)}</p>" for s in summary]]
    fig_by_key = {p.stem: (title, p) for title, p in figs}
    placed: set[str] = set()

    def figure_after(table: Table) -> list[str]:
        keys = {"trial_counts": [], "velocity_x": ["velocity_x_histogram"],
                "completion_time_s_by_condition": ["completion_time_s_per_task"],
                "scaled_path_length_by_condition": ["scaled_path_length_per_task"],
                "likert_distribution": ["likert"]}.get(table.name, [])  # fmt: skip
        return [k for k in keys if k in fig_by_key and k not in placed]

    for t in tables:
        csv_link = f"tables/{t.name}.csv"
        if not t.in_report:
            md.append(f"- {t.title}: [{csv_link}]({csv_link})")
            body.append(f'<p>{html.escape(t.title)}: <a href="{csv_link}">{csv_link}</a></p>')
            continue
        md += [markdown(t), f"[{csv_link}]({csv_link})", ""]
        body += [html_table(t), f'<p class="note"><a href="{csv_link}">{csv_link}</a></p>']
        for k in figure_after(t):
            title, p = fig_by_key[k]
            rel = f"figures/{p.name}"
            md += [f"![{title}]({rel})", ""]
            body.append(f'<figure><img src="{rel}" alt="{html.escape(title)}"><figcaption>{html.escape(title)}</figcaption></figure>')
            placed.add(k)
    for k, (title, p) in fig_by_key.items():
        if k not in placed:
            md += [f"![{title}](figures/{p.name})", ""]
            body.append(f'<figure><img src="figures/{p.name}" alt="{html.escape(title)}"></figure>')
    if c.problems:
        md += ["## Skipped or partly used", "", "```", *c.problems, "```", ""]
        body += ["<h2>Skipped or partly used</h2>", "<pre>" + html.escape("\n".join(c.problems)) + "</pre>"]
    md_path, html_path = out / "report.md", out / "report.html"
    md_path.write_text("\n".join(md), encoding="utf-8")
    page = (f'<!doctype html>\n<html lang="en"><head><meta charset="utf-8"><title>Study analysis</title>'
            f"<style>{_CSS}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n")  # fmt: skip
    html_path.write_text(page, encoding="utf-8")
    return [md_path, html_path]


def analyze(paths: Iterable[str | Path], out_dir: str | Path, options: AnalysisOptions = AnalysisOptions()) -> AnalysisOutput:
    """Find, read and reduce the sessions, then write every table, figure and the report."""
    ref = load_reference(options.reference) if options.reference is not None else None  # fail before the long part
    dirs, notes = find_sessions(paths)
    c = Collected(problems=list(notes))
    wants = None if options.all_sets else (lambda tr: tr.counts_for_analysis)
    for d in dirs:
        collect(load_session(d, wants), options, c)
    if c.sessions_used == 0:
        raise AnalysisError("nothing could be analysed:\n  " + "\n  ".join(c.problems or ["no session folders given"]))
    _check_compare(c, options)
    tables, plotted = build_tables(c, options, ref)
    out = Path(out_dir)
    (out / "tables").mkdir(parents=True, exist_ok=True)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for t in tables:
        written.append(write_csv(t, out / "tables" / f"{t.name}.csv"))
        if t.in_report:
            p = out / "tables" / f"{t.name}.md"
            p.write_text(markdown(t), encoding="utf-8")
            written.append(p)
    figs = _draw_figures(c, plotted, out / "figures")
    written += [p for _, p in figs]
    written += write_report(c, tables, figs, options, out)
    return AnalysisOutput(sessions_used=c.sessions_used, written=tuple(written), problems=tuple(c.problems))
