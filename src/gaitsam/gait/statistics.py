"""The paper's statistics: paired t-test, Pearson χ² normality test, Wilcoxon fallback.

Mallat et al. 2021 (Sec. II.E) compare methods "through a paired t-test with an
alpha level set a priori to 0.05" after "the Pearson Chi-square goodness-of-fit
test was conducted to check for normal distribution".  SciPy has no such
normality test (``scipy.stats.normaltest`` is D'Agostino–Pearson's K², a
different test), so :func:`pearson_chi2_normality` implements it:

1. standardise the sample with its mean and SD (ddof = 1);
2. cut the real line into ``k`` bins equiprobable under N(0, 1), with
   ``k = max(4, round(2 n^(2/5)))`` (Moore's rule for the χ² test, D'Agostino &
   Stephens 1986, "Goodness-of-fit techniques", ch. 3);
3. χ² = Σ (observed − expected)² / expected with expected = n / k;
4. compare with χ²(k − 1 − 2): two degrees of freedom are lost to the estimated
   mean and SD.

The test needs ``n ≥ 8`` (at least 2 expected counts in each of 4 bins).  When
normality of the paired differences is rejected at ``alpha``,
:func:`paired_comparison` uses the Wilcoxon signed-rank test instead of the
t-test, and says so in its result.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Final

import numpy as np
from scipy import stats

MIN_NORMALITY_SAMPLES: Final = 8
"""Below this many samples the χ² normality test has no bins to spare."""


MIN_PAIRS_FOR_P_VALUE: Final = 3
"""Below this many pairs a paired test's p-value is not worth printing (two pairs give a
t-test with one degree of freedom)."""

MIN_PAIRS_FOR_SIGNIFICANCE: Final = MIN_NORMALITY_SAMPLES
"""Below this many pairs a p-value is printed without a significance mark: the normality
of the differences, which the t-test assumes, cannot be checked (χ² test), so "significant"
would rest on an untested assumption."""


def significance_note() -> str:
    """The sentence a table's note gives about its p-values and marks."""
    return (
        f"p-values need at least {MIN_PAIRS_FOR_P_VALUE} pairs (— below); '*' marks p < 0.05 only from "
        f"{MIN_PAIRS_FOR_SIGNIFICANCE} pairs on, the fewest with which the χ² test can check the normality of the "
        "differences that the paired t-test assumes"
    )


class StatisticsError(ValueError):
    """A sample that cannot be tested; the message says why."""


@dataclass(frozen=True)
class NormalityTest:
    """Result of :func:`pearson_chi2_normality`."""

    statistic: float
    p_value: float
    n_bins: int
    dof: int
    n: int


def _clean(sample: np.ndarray, what: str) -> np.ndarray:
    x = np.asarray(sample, dtype=float).ravel()
    if not np.all(np.isfinite(x)):
        raise StatisticsError(f"{what} contains NaN/inf; drop those entries first")
    return x


def pearson_chi2_normality(sample: np.ndarray, n_bins: int | None = None) -> NormalityTest:
    """Pearson χ² goodness-of-fit test of ``sample`` against a normal distribution.

    Parameters
    ----------
    sample : array
        At least :data:`MIN_NORMALITY_SAMPLES` finite values.
    n_bins : int, optional
        Number of equiprobable bins; default ``max(4, round(2 n^0.4))``.

    Returns
    -------
    NormalityTest
        Small ``p_value`` rejects normality.
    """
    x = _clean(sample, "sample")
    n = x.size
    if n < MIN_NORMALITY_SAMPLES:
        raise StatisticsError(f"the χ² normality test needs at least {MIN_NORMALITY_SAMPLES} values, got {n}")
    sd = x.std(ddof=1)
    if sd == 0.0:
        raise StatisticsError("all values are equal; normality cannot be tested")
    k = int(n_bins) if n_bins is not None else max(4, round(2.0 * n**0.4))
    dof = k - 3
    if dof < 1:
        raise StatisticsError(f"n_bins must be at least 4 (two parameters are estimated), got {k}")
    z = (x - x.mean()) / sd
    edges = stats.norm.ppf(np.linspace(0.0, 1.0, k + 1)[1:-1])
    observed = np.bincount(np.searchsorted(edges, z), minlength=k)
    expected = n / k
    chi2 = float(np.sum((observed - expected) ** 2) / expected)
    return NormalityTest(statistic=chi2, p_value=float(stats.chi2.sf(chi2, dof)), n_bins=k, dof=dof, n=n)


@dataclass(frozen=True)
class PairedComparison:
    """Result of :func:`paired_comparison` between two matched samples ``a`` and ``b``.

    ``test`` is ``"paired t"`` or ``"wilcoxon"``; ``normality_p`` is the χ² normality
    p-value of the differences (None when ``n`` is too small to test, in which case the
    t-test is used, as in the paper).
    """

    test: str
    statistic: float
    p_value: float
    n: int
    mean_a: float
    mean_b: float
    mean_difference: float
    sd_difference: float
    normality_p: float | None
    significant: bool
    alpha: float

    def to_dict(self) -> dict:
        return asdict(self)


def paired_t_test(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Two-sided paired t-test; returns ``(t, p)``."""
    a, b = _paired(a, b)
    if np.all(a - b == 0.0):
        return 0.0, 1.0
    res = stats.ttest_rel(a, b)
    return float(res.statistic), float(res.pvalue)


def wilcoxon_signed_rank(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Two-sided Wilcoxon signed-rank test of the paired differences; returns ``(W, p)``."""
    a, b = _paired(a, b)
    if np.all(a - b == 0.0):
        return 0.0, 1.0
    res = stats.wilcoxon(a, b)
    return float(res.statistic), float(res.pvalue)


def _paired(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = _clean(a, "first sample")
    b = _clean(b, "second sample")
    if a.shape != b.shape:
        raise StatisticsError(f"paired samples must have the same length, got {a.size} and {b.size}")
    if a.size < 2:
        raise StatisticsError(f"a paired test needs at least 2 pairs, got {a.size}")
    return a, b


def paired_comparison(a: np.ndarray, b: np.ndarray, *, alpha: float = 0.05) -> PairedComparison:
    """Compare matched samples as the paper does (Sec. II.E).

    The differences ``a − b`` are tested for normality with
    :func:`pearson_chi2_normality`; if normal (or too few to test) a paired t-test is
    used, otherwise the Wilcoxon signed-rank test.
    """
    a, b = _paired(a, b)
    d = a - b
    normality_p: float | None = None
    if d.size >= MIN_NORMALITY_SAMPLES and d.std(ddof=1) > 0.0:
        normality_p = pearson_chi2_normality(d).p_value
    if normality_p is not None and normality_p < alpha:
        test = "wilcoxon"
        statistic, p = wilcoxon_signed_rank(a, b)
    else:
        test = "paired t"
        statistic, p = paired_t_test(a, b)
    return PairedComparison(
        test=test,
        statistic=statistic,
        p_value=p,
        n=int(d.size),
        mean_a=float(a.mean()),
        mean_b=float(b.mean()),
        mean_difference=float(d.mean()),
        sd_difference=float(d.std(ddof=1)),
        normality_p=normality_p,
        significant=bool(p < alpha),
        alpha=alpha,
    )
