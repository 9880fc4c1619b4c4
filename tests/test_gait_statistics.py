"""The paper's statistics: χ² normality, paired t-test, Wilcoxon fallback."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from gaitsam.gait.statistics import (
    StatisticsError,
    paired_comparison,
    paired_t_test,
    pearson_chi2_normality,
)


def test_chi2_statistic_by_hand() -> None:
    # 8 values → 4 equiprobable bins cut at the N(0,1) quartiles (±0.674, 0).
    x = np.array([-2.0, -1.5, -1.0, -0.5, 0.5, 1.0, 1.5, 2.0])
    res = pearson_chi2_normality(x, n_bins=4)
    z = (x - x.mean()) / x.std(ddof=1)
    observed = np.histogram(z, bins=[-np.inf, -0.6745, 0.0, 0.6745, np.inf])[0]
    expected = 2.0
    assert res.n_bins == 4 and res.dof == 1
    assert res.statistic == pytest.approx(np.sum((observed - expected) ** 2 / expected))
    assert res.p_value == pytest.approx(stats.chi2.sf(res.statistic, 1))


def test_chi2_normality_accepts_normal_rejects_exponential() -> None:
    rng = np.random.default_rng(3)
    p_normal = [pearson_chi2_normality(rng.normal(size=300)).p_value for _ in range(40)]
    p_expo = [pearson_chi2_normality(rng.exponential(size=300)).p_value for _ in range(40)]
    # Under H0 p is uniform: about 5 % fall below 0.05.  Exponential data are rejected.
    assert np.mean(np.array(p_normal) < 0.05) < 0.2
    assert np.mean(np.array(p_expo) < 0.05) > 0.9


def test_paired_t_matches_scipy_and_paper_choice() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(3.5, 1.0, size=30)
    b = a + rng.normal(0.3, 0.5, size=30)
    t, p = paired_t_test(a, b)
    ref = stats.ttest_rel(a, b)
    assert t == pytest.approx(ref.statistic) and p == pytest.approx(ref.pvalue)
    res = paired_comparison(a, b)
    assert res.test == "paired t" and res.significant
    assert res.mean_difference == pytest.approx(np.mean(a - b))


def test_wilcoxon_when_differences_are_not_normal() -> None:
    rng = np.random.default_rng(1)
    a = rng.normal(size=200)
    b = a - rng.exponential(1.0, size=200) ** 3  # heavily skewed differences
    res = paired_comparison(a, b)
    assert res.normality_p is not None and res.normality_p < 0.05
    assert res.test == "wilcoxon"
    assert res.p_value == pytest.approx(stats.wilcoxon(a, b).pvalue)


def test_small_samples_use_t_without_normality() -> None:
    res = paired_comparison([1.0, 2.0, 3.0, 4.0], [1.1, 2.3, 2.9, 4.4])
    assert res.test == "paired t" and res.normality_p is None


def test_bad_samples() -> None:
    with pytest.raises(StatisticsError, match="at least 8"):
        pearson_chi2_normality(np.arange(5.0))
    with pytest.raises(StatisticsError, match="same length"):
        paired_comparison([1.0, 2.0], [1.0, 2.0, 3.0])
    with pytest.raises(StatisticsError, match="NaN"):
        paired_comparison([1.0, np.nan], [1.0, 2.0])
