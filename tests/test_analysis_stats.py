"""Brunner-Munzel and Bonferroni against the definition, a published example and edge cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import t as student_t

from analysis import stats


def midranks(values: list[float]) -> list[float]:
    """Ranks 1..n with ties given the mean of the ranks they span (written out, no scipy)."""
    order = sorted(range(len(values)), key=lambda i: values[i])
    ranks = [0.0] * len(values)
    i = 0
    while i < len(order):
        j = i
        while j + 1 < len(order) and values[order[j + 1]] == values[order[i]]:
            j += 1
        for k in range(i, j + 1):
            ranks[order[k]] = (i + j) / 2 + 1
        i = j + 1
    return ranks


def brunner_munzel_by_hand(x: list[float], y: list[float]) -> tuple[float, float, float]:
    """Brunner & Munzel (2000): W = n1 n2 (R2 - R1) / ((n1 + n2) sqrt(n1 S1^2 + n2 S2^2)),
    S_i^2 = sum_k (R_ik - R^(i)_ik - R_i + (n_i + 1)/2)^2 / (n_i - 1) with R_ik the rank in the
    pooled sample and R^(i)_ik the rank within group i, Satterthwaite df, two-sided t p-value."""
    n1, n2 = len(x), len(y)
    pooled = midranks(x + y)
    r1, r2 = pooled[:n1], pooled[n1:]
    own1, own2 = midranks(x), midranks(y)
    m1, m2 = sum(r1) / n1, sum(r2) / n2
    s1 = sum((r - o - m1 + (n1 + 1) / 2) ** 2 for r, o in zip(r1, own1, strict=True)) / (n1 - 1)
    s2 = sum((r - o - m2 + (n2 + 1) / 2) ** 2 for r, o in zip(r2, own2, strict=True)) / (n2 - 1)
    w = n1 * n2 * (m2 - m1) / ((n1 + n2) * math.sqrt(n1 * s1 + n2 * s2))
    df = (n1 * s1 + n2 * s2) ** 2 / ((n1 * s1) ** 2 / (n1 - 1) + (n2 * s2) ** 2 / (n2 - 1))
    p = 2 * student_t.sf(abs(w), df)
    p_hat = (m2 - (n2 + 1) / 2) / n1
    return w, p, p_hat


# Completion times (s) of two made-up groups with ties across and within groups.
HH = [4.1, 3.8, 5.2, 4.4, 6.0, 3.9, 4.4, 5.1, 4.8, 3.6]
HSR = [5.3, 4.4, 6.8, 5.9, 4.9, 7.2, 6.1, 5.3, 4.2, 6.6, 5.8, 8.0]


def test_statistic_matches_the_definition_worked_by_hand():
    w, p, p_hat = brunner_munzel_by_hand(HH, HSR)
    res = stats.brunner_munzel(HH, HSR)
    assert res.statistic == pytest.approx(w, rel=1e-12)
    assert res.p == pytest.approx(p, rel=1e-9)
    assert res.p_hat == pytest.approx(p_hat, rel=1e-12)
    assert res.p < 0.05 and res.p_hat > 0.5 and res.note == ""
    # Swapping the groups flips the sign and the effect, not the p-value.
    rev = stats.brunner_munzel(HSR, HH)
    assert rev.statistic == pytest.approx(-w) and rev.p == pytest.approx(p) and rev.p_hat == pytest.approx(1 - p_hat)


def test_published_example():
    # Brunner & Munzel (2000) pain scores, the example of R's lawstat::brunner.munzel.test:
    # statistic 3.1375, df 17.683, p-value 0.005786, P(X<Y) + 0.5 P(X=Y) = 0.788961.
    x = [1, 2, 1, 1, 1, 1, 1, 1, 1, 1, 2, 4, 1, 1]
    y = [3, 3, 4, 3, 1, 2, 3, 1, 1, 5, 4]
    res = stats.brunner_munzel(x, y)
    assert res.statistic == pytest.approx(3.1375, abs=5e-5)
    assert res.p == pytest.approx(0.005786, abs=5e-7)
    assert res.p_hat == pytest.approx(0.788961, abs=5e-7)
    assert brunner_munzel_by_hand(x, y)[0] == pytest.approx(res.statistic)


def test_undefined_cases_say_why():
    assert "needs >= 2" in stats.brunner_munzel([1.0], [2.0, 3.0]).note
    assert math.isnan(stats.brunner_munzel([1.0], [2.0, 3.0]).p)
    same = stats.brunner_munzel([2.0, 2.0, 2.0], [2.0, 2.0])
    assert math.isnan(same.p) and "no variation" in same.note
    sep = stats.brunner_munzel([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    assert math.isnan(sep.p) and "separation" in sep.note and sep.p_hat == 1.0
    # nan entries (undefined metrics) are dropped, not counted.
    assert stats.brunner_munzel(HH + [float("nan")], HSR).p == pytest.approx(stats.brunner_munzel(HH, HSR).p)


def test_bonferroni_multiplies_by_the_tests_made_and_caps_at_one():
    assert stats.bonferroni([0.01, 0.2, 0.5]) == pytest.approx([0.03, 0.6, 1.0])
    out = stats.bonferroni([0.004, float("nan"), 0.3])
    assert out[0] == pytest.approx(0.008) and math.isnan(out[1]) and out[2] == pytest.approx(0.6)
    assert stats.bonferroni([]) == []
    assert stats.bonferroni([1e-6] * 10) == pytest.approx([1e-5] * 10)


def test_p_value_format_follows_the_paper():
    assert stats.format_p(0.38) == "0.380"
    assert stats.format_p(0.0488) == "0.049"
    assert stats.format_p(0.0004) == "0.0004"
    assert stats.format_p(0.00009) == "<0.0001"
    assert stats.format_p(float("nan")) == "n/a"


def test_summary_uses_sample_sd():
    s = stats.summarize([2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0])
    # mean 5, sum of squared deviations 32, sample variance 32 / 7.
    assert (s.n, s.mean) == (8, 5.0) and s.sd == pytest.approx(math.sqrt(32 / 7))
    assert stats.format_mean_sd(s) == "5.00 ± 2.14"
    one = stats.summarize([3.0, float("nan")])
    assert one.n == 1 and math.isnan(one.sd) and stats.format_mean_sd(one) == "3.00"
    assert stats.format_mean_sd(stats.summarize(np.array([]))) == "—"
