"""Tidy CSV tables from the study database, in the columns of docs/analysis.md.

`trials.csv` has one row per finished attempt (completed or aborted; an attempt still running
is not exported), `tlx.csv` one per administration, `survey_answers.csv` one per answered item,
`events.csv` and `operator_actions.csv` the journal. The first columns of the first three are
exactly the analysis contract; extra columns follow them. Files are written to a temporary
name and renamed, so a reader never sees half a table.

Free text typed by the operator (notes, abort and pause reasons, wherever quoted: `abort_reason`,
`detail`, `args`, `reason`) is written as `[redacted]` when the session's study file says
`privacy.free_text: redact` (experiment_server/privacy.py); study.db keeps it.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from experiment_server.db import StudyDb
from experiment_server.privacy import session_redactors

__all__ = ["TABLES", "export_tables"]

TRIAL_COLUMNS = ("participant_id", "session_id", "set_index", "condition", "counts_for_analysis", "task", "attempt",
                 "status", "go_ns", "completed_ns", "goal_x", "goal_y", "goal_yaw", "start_x", "start_y")
TRIAL_EXTRA = ("task_index", "abort_reason", "confirmed_ns", "ended_ns", "go_cmo_x", "go_cmo_y", "go_cmo_yaw",
               "path_length_m", "go_utc")
TLX_COLUMNS = ("participant_id", "session_id", "set_index", "condition", "mental", "physical", "temporal",
               "performance", "effort", "frustration", "weighted", "weights", "raw_score", "weighted_score")
TLX_EXTRA = ("pairs_shown", "choices", "scoring_version", "source", "answered_utc")
SURVEY_COLUMNS = ("participant_id", "session_id", "questionnaire", "item_id", "scale", "value", "anchor_low",
                  "anchor_high")
SURVEY_EXTRA = ("source", "answered_utc")
EVENT_COLUMNS = ("participant_id", "session_id", "event_id", "t_ns", "utc", "event", "state", "detail")
ACTION_COLUMNS = ("participant_id", "session_id", "action_id", "t_ns", "utc", "action", "args", "ok", "reason")

TABLES = ("trials.csv", "tlx.csv", "survey_answers.csv", "events.csv", "operator_actions.csv")


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _write(path: Path, columns: Sequence[str], rows: Iterable[Sequence[Any]]) -> int:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    n = 0
    for row in rows:
        w.writerow([_cell(v) for v in row])
        n += 1
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8", newline="") as f:
        f.write(buf.getvalue())
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return n


def export_tables(db: StudyDb, out_dir: Path, session_ids: Sequence[str] | None = None) -> dict[str, int]:
    """Write the five tables for the given sessions (all when None); returns rows per file."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if session_ids is None:
        session_ids = [r["session_id"] for r in db.sessions()]
    marks = ",".join("?" * len(session_ids)) or "NULL"
    ids = list(session_ids)
    q = lambda sql: db.query(sql.replace("{ids}", marks), ids)  # noqa: E731
    counts: dict[str, int] = {}
    redactors = session_redactors(db, ids)
    text = lambda r, v: redactors[r["session_id"]].text(v) if isinstance(v, str) else v  # noqa: E731
    json_text = lambda r, v: redactors[r["session_id"]].json_text(v)  # noqa: E731

    trials = q("""SELECT s.participant_id, t.* FROM trials t JOIN sessions s USING (session_id)
                  WHERE t.session_id IN ({ids}) AND t.status IN ('completed', 'aborted')
                  ORDER BY t.session_id, t.set_index, t.task_index, t.attempt""")
    counts["trials.csv"] = _write(out_dir / "trials.csv", TRIAL_COLUMNS + TRIAL_EXTRA, (
        [r["participant_id"], r["session_id"], r["set_index"], r["condition"], bool(r["counts_for_analysis"]),
         r["task"], r["attempt"], r["status"], r["go_ns"], r["completed_ns"], r["goal_x"], r["goal_y"],
         r["goal_yaw"], r["start_x"], r["start_y"], r["task_index"], text(r, r["abort_reason"]), r["confirmed_ns"],
         r["ended_ns"], r["go_cmo_x"], r["go_cmo_y"], r["go_cmo_yaw"], r["path_length_m"], r["go_utc"]]
        for r in trials))

    tlx = q("""SELECT s.participant_id, x.* FROM tlx x JOIN sessions s USING (session_id)
               WHERE x.session_id IN ({ids}) ORDER BY x.session_id, x.set_index""")
    counts["tlx.csv"] = _write(out_dir / "tlx.csv", TLX_COLUMNS + TLX_EXTRA, (
        [r["participant_id"], r["session_id"], r["set_index"], r["condition"], r["mental"], r["physical"],
         r["temporal"], r["performance"], r["effort"], r["frustration"], bool(r["weighted"]), r["weights"] or "",
         r["raw_score"], r["weighted_score"], r["pairs_shown"], r["choices"], r["scoring_version"], r["source"],
         r["answered_utc"]] for r in tlx))

    survey = q("""SELECT s.participant_id, a.* FROM survey_answers a JOIN sessions s USING (session_id)
                  WHERE a.session_id IN ({ids}) ORDER BY a.session_id, a.questionnaire DESC, a.rowid""")
    counts["survey_answers.csv"] = _write(out_dir / "survey_answers.csv", SURVEY_COLUMNS + SURVEY_EXTRA, (
        [r["participant_id"], r["session_id"], r["questionnaire"], r["item_id"], r["scale"], r["value"],
         r["anchor_low"], r["anchor_high"], r["source"], r["answered_utc"]] for r in survey))

    events = q("""SELECT s.participant_id, e.* FROM events e JOIN sessions s USING (session_id)
                  WHERE e.session_id IN ({ids}) ORDER BY e.event_id""")
    counts["events.csv"] = _write(out_dir / "events.csv", EVENT_COLUMNS, (
        [r["participant_id"], r["session_id"], r["event_id"], r["t_ns"], r["utc"], r["event"], r["state"],
         json_text(r, r["detail"])] for r in events))

    actions = q("""SELECT s.participant_id, a.* FROM operator_actions a JOIN sessions s USING (session_id)
                   WHERE a.session_id IN ({ids}) ORDER BY a.action_id""")
    counts["operator_actions.csv"] = _write(out_dir / "operator_actions.csv", ACTION_COLUMNS, (
        [r["participant_id"], r["session_id"], r["action_id"], r["t_ns"], r["utc"], r["action"],
         redactors[r["session_id"]].json_text(r["args"], action_args=True), bool(r["ok"]), text(r, r["reason"])] for r in actions))
    return counts
