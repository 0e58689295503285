"""The paper's published numbers (its Tables of completion time and scaled path length), to set
simulated or new results beside.

Human-human (HH, Shaw's study) and human-soft-robot (HSR, setting B) means and SDs per task,
as printed in the seed paper's two tables; the groups (t_x±, t_y±, t_xy±±) and Overall pool the
tasks in the table (t_xy+- and t_xy-+ are not in it). Pure data plus one pure comparison.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from analysis import stats
from analysis.tables import GROUPS, OVERALL, TrialResult

__all__ = ["PAPER_GROUPS", "PAPER_HSR", "PAPER_HH", "Row", "compare_with_paper"]

# metric -> row -> (mean, sd)
PAPER_HSR: dict[str, dict[str, tuple[float, float]]] = {
    "completion_time_s": {
        "t_x+": (4.91, 1.84), "t_x-": (5.19, 1.86), "t_x±": (5.05, 1.85),
        "t_y+": (6.07, 2.15), "t_y-": (6.05, 2.12), "t_y±": (6.06, 2.14),
        "t_xy++": (7.18, 2.66), "t_xy--": (6.82, 2.26), "t_xy±±": (7.00, 2.49),
        OVERALL: (6.04, 2.30),
    },
    "scaled_path_length": {
        "t_x+": (1.11, 0.18), "t_x-": (1.13, 0.23), "t_x±": (1.12, 0.21),
        "t_y+": (1.30, 0.37), "t_y-": (1.37, 0.48), "t_y±": (1.33, 0.43),
        "t_xy++": (1.36, 0.33), "t_xy--": (1.25, 0.30), "t_xy±±": (1.31, 0.32),
        OVERALL: (1.26, 0.34),
    },
}
PAPER_HH: dict[str, dict[str, tuple[float, float]]] = {
    "completion_time_s": {
        "t_x+": (4.69, 1.70), "t_x-": (4.10, 1.58), "t_x±": (4.38, 1.67),
        "t_y+": (5.31, 2.40), "t_y-": (5.53, 2.44), "t_y±": (5.43, 2.42),
        "t_xy++": (6.31, 1.92), "t_xy--": (6.03, 1.68), "t_xy±±": (6.17, 1.81),
        OVERALL: (5.32, 2.12),
    },
    "scaled_path_length": {
        "t_x+": (1.14, 0.16), "t_x-": (1.10, 0.13), "t_x±": (1.12, 0.15),
        "t_y+": (1.27, 0.34), "t_y-": (1.25, 0.27), "t_y±": (1.26, 0.31),
        "t_xy++": (1.28, 0.23), "t_xy--": (1.24, 0.24), "t_xy±±": (1.26, 0.24),
        OVERALL: (1.21, 0.25),
    },
}
# The rows of the paper's tables, in its order, and the tasks each pools.
PAPER_GROUPS: dict[str, tuple[str, ...]] = {
    "t_x+": ("t_x+",), "t_x-": ("t_x-",), "t_x±": GROUPS["t_x±"],
    "t_y+": ("t_y+",), "t_y-": ("t_y-",), "t_y±": GROUPS["t_y±"],
    "t_xy++": ("t_xy++",), "t_xy--": ("t_xy--",), "t_xy±±": GROUPS["t_xy±±"],
    OVERALL: ("t_x+", "t_x-", "t_y+", "t_y-", "t_xy++", "t_xy--"),
}


@dataclass(frozen=True)
class Row:
    """One row of the paper's table beside ours: ours mean, SD, n; the paper's mean, SD; the ratios."""

    row: str
    mean: float
    sd: float
    n: int
    paper_mean: float
    paper_sd: float

    @property
    def mean_ratio(self) -> float:
        return self.mean / self.paper_mean

    @property
    def sd_ratio(self) -> float:
        return self.sd / self.paper_sd


def compare_with_paper(results: Sequence[TrialResult], metric: str,
                       reference: Mapping[str, Mapping[str, tuple[float, float]]] = PAPER_HSR) -> list[Row]:
    """Our completed trials (those that count for the analysis) per row of the paper's table."""
    by_task: dict[str, list[float]] = {}
    for r in results:
        v = getattr(r, metric)
        if r.status == "completed" and r.counts_for_analysis and math.isfinite(v):
            by_task.setdefault(r.task, []).append(float(v))
    rows = []
    for name, tasks in PAPER_GROUPS.items():
        values = [v for t in tasks for v in by_task.get(t, [])]
        s = stats.summarize(values)
        pm, psd = reference[metric][name]
        rows.append(Row(name, s.mean, s.sd, s.n, pm, psd))
    return rows
