"""Summary statistics and the paper's test: Brunner-Munzel with a Bonferroni correction.

Pure functions, no I/O. Why Brunner-Munzel: completion times and path lengths are skewed and the
two groups (e.g. human-human vs human-robot) need not share a variance; the Brunner-Munzel test
compares P(X < Y) + P(X = Y)/2 with 1/2 without assuming equal shapes (the Mann-Whitney U test
does). Why Bonferroni: a table reports one test per row, and the correction keeps the chance of
any false "significant" row in that table at alpha. The family is the rows of one table that got
a p-value (see docs/analysis.md).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats as _sp

ALPHA = 0.05


@dataclass(frozen=True)
class Summary:
    """n, mean and sample standard deviation (ddof=1; nan below two values)."""

    n: int
    mean: float
    sd: float


def summarize(values: Sequence[float] | np.ndarray) -> Summary:
    """Mean and sample SD of the finite values (nan entries are undefined metrics, not zeros)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    n = int(v.size)
    mean = float(v.mean()) if n else float("nan")
    sd = float(v.std(ddof=1)) if n >= 2 else float("nan")
    return Summary(n=n, mean=mean, sd=sd)


@dataclass(frozen=True)
class BrunnerMunzelResult:
    """The statistic, the two-sided p-value, the effect p_hat = P(X<Y) + P(X=Y)/2, and why p is nan."""

    statistic: float
    p: float
    p_hat: float
    note: str = ""


def brunner_munzel(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> BrunnerMunzelResult:
    """Two-sided Brunner-Munzel test (t approximation, scipy.stats.brunnermunzel) of x against y.

    Cases where the test is undefined give p = nan with a note instead of a warning: fewer than
    two values in a group, no variation at all, or complete separation (every x below every y or
    the reverse, where the variance estimate is zero).
    """
    a = np.asarray(x, dtype=np.float64)
    b = np.asarray(y, dtype=np.float64)
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    nan = float("nan")
    if a.size < 2 or b.size < 2:
        return BrunnerMunzelResult(nan, nan, nan, f"needs >= 2 values per group (got {a.size} and {b.size})")
    ranks = _sp.rankdata(np.concatenate([a, b]))
    p_hat = float((ranks[a.size :].mean() - (b.size + 1) / 2) / a.size)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = _sp.brunnermunzel(a, b, alternative="two-sided", distribution="t")
    stat, p = float(res.statistic), float(res.pvalue)
    if math.isnan(stat):
        return BrunnerMunzelResult(nan, nan, p_hat, "no variation in either group")
    if math.isinf(stat) or math.isnan(p):
        return BrunnerMunzelResult(stat, nan, p_hat, "complete separation: the variance estimate is zero")
    return BrunnerMunzelResult(stat, p, p_hat)


def bonferroni(pvalues: Sequence[float]) -> list[float]:
    """Multiply each p-value by the number of tests actually made (non-nan entries), capped at 1."""
    m = sum(1 for p in pvalues if not math.isnan(p))
    return [p if math.isnan(p) else min(1.0, p * m) for p in pvalues]


def format_p(p: float) -> str:
    """As the paper prints them: three decimals, four between 0.0001 and 0.001, "<0.0001" below."""
    if math.isnan(p):
        return "n/a"
    if p < 1e-4:
        return "<0.0001"
    if p < 1e-3:
        return f"{p:.4f}"
    return f"{p:.3f}"


def format_mean_sd(s: Summary, digits: int = 2) -> str:
    """"4.69 ± 1.70", or "—" without data; a single value has no SD."""
    if s.n == 0:
        return "—"
    if s.n == 1:
        return f"{s.mean:.{digits}f}"
    return f"{s.mean:.{digits}f} ± {s.sd:.{digits}f}"
