"""The paper's figures as PNG files, drawn with matplotlib's object API on the Agg canvas.

`matplotlib.figure.Figure` is used directly rather than pyplot, so nothing touches the global
backend or keeps figures alive between calls (the CLI and the tests may draw many).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from analysis.tables import LIKERT_LEVELS, TASKS, Sample

DPI = 120
MAX_HISTOGRAM_MPS = 2.0
COLORS = ("#4C72B0", "#DD8452", "#55A868", "#C44E52", "#8172B3", "#937860")


def velocity_histograms(samples: Mapping[str, np.ndarray], path: Path, bin_width: float = 0.02) -> Path:
    """One histogram of world-frame x-velocity per group (the x-direction tasks), shared axes."""
    groups = [g for g, v in samples.items() if len(v)]
    if not groups:
        raise ValueError("no x-velocity samples to plot")
    # the range covers 99.5 % of the samples within [0.6, MAX_HISTOGRAM_MPS]; the rest land in the end bins
    wide = max(np.percentile(np.abs(samples[g]), 99.5) for g in groups)
    limit = min(MAX_HISTOGRAM_MPS, max(0.6, float(np.ceil(wide * 10) / 10)))
    edges = np.arange(-limit, limit + bin_width / 2, bin_width)
    fig = Figure(figsize=(5.0 * len(groups), 3.6), dpi=DPI, layout="constrained")
    axes = fig.subplots(1, len(groups), sharex=True, sharey=True, squeeze=False)[0]
    for ax, g, color in zip(axes, groups, COLORS, strict=False):
        v = samples[g]
        weights = np.full(len(v), 100.0 / len(v))
        ax.hist(np.clip(v, edges[0], edges[-1]), bins=edges, weights=weights, color=color)
        ax.axvline(0.0, color="black", lw=0.6)
        ax.set_title(f"{g}: {np.mean(v):+.3f} ± {np.std(v, ddof=1) if len(v) > 1 else 0:.2f} m/s (n={len(v)})")
        ax.set_xlabel("x-velocity, world frame (m/s)")
    axes[0].set_ylabel("share of samples (%)")
    fig.suptitle("x-velocity in the x-direction tasks (t_x+, t_x-)")
    fig.savefig(path)
    return path


def task_boxplots(samples: Mapping[str, Sample], ylabel: str, title: str, path: Path) -> Path:
    """Box plot per task (whiskers 1.5 IQR) with the mean marked, groups side by side."""
    present = {t for s in samples.values() for t, v in s.items() if v}
    tasks = [t for t in TASKS if t in present] + sorted(present - set(TASKS))
    if not tasks:
        raise ValueError(f"nothing to plot for {title!r}")
    groups = list(samples)
    width = 0.8 / len(groups)
    fig = Figure(figsize=(min(14.0, 2.0 + len(tasks) * (0.5 + 0.35 * len(groups))), 4.0), dpi=DPI, layout="constrained")
    ax = fig.subplots()
    for k, (g, color) in enumerate(zip(groups, COLORS, strict=False)):
        pos = [i + (k - (len(groups) - 1) / 2) * width for i in range(len(tasks))]
        data = [samples[g].get(t, []) for t in tasks]
        keep = [i for i, d in enumerate(data) if len(d)]
        if not keep:
            continue
        bp = ax.boxplot([data[i] for i in keep], positions=[pos[i] for i in keep], widths=width * 0.85,
                        patch_artist=True, showmeans=True, manage_ticks=False)  # fmt: skip
        for box in bp["boxes"]:
            box.set_facecolor(color)
            box.set_alpha(0.6)
        ax.plot([], [], color=color, lw=6, alpha=0.6, label=g)
    ax.set_xticks(range(len(tasks)), tasks)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    if len(groups) > 1:
        ax.legend()
    fig.savefig(path)
    return path


def likert_bars(
    distribution: Mapping[tuple[str, str], Sequence[int]], anchors: Mapping[str, tuple[str, str]], path: Path
) -> Path:
    """One panel per Likert item: answers per level, pre and post side by side; anchors label the axis."""
    items = sorted({item for item, _ in distribution})
    if not items:
        raise ValueError("no Likert answers to plot")
    cols = min(3, len(items))
    rows = -(-len(items) // cols)
    fig = Figure(figsize=(4.2 * cols, 3.0 * rows), dpi=DPI, layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    levels = np.array(LIKERT_LEVELS)
    for ax, item in zip(axes, items, strict=False):
        qs = [q for q in ("pre", "post") if (item, q) in distribution]
        w = 0.8 / len(qs)
        for k, q in enumerate(qs):
            ax.bar(levels + (k - (len(qs) - 1) / 2) * w, distribution[(item, q)], width=w, label=q,
                   color=COLORS[("pre", "post").index(q)])  # fmt: skip
        ax.set_title(item)
        ax.set_xticks(levels)
        low, high = anchors.get(item, ("", ""))
        ax.set_xlabel(f"1 = {low} ... 5 = {high}" if low or high else "answer")
        ax.set_ylabel("participants")
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.legend(fontsize="small")
    for ax in axes[len(items):]:
        ax.set_visible(False)
    fig.savefig(path)
    return path
