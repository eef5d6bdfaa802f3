"""Statistics over independent trials, and the claims a run declares in ``summary.json``.

The dissertation reports means with 95 % confidence intervals over trials (Fig. 2.6, 2.7) and
t-tests between conditions (§2.5.1: the policy scales with and without interests, p ~ 1e-25).
Every function here ignores NaN, the empty cells of the results contract (SPEC §6), so that a
quantity not defined in some trials does not poison the others. An infinity is a value (a
diverged trial's score, say): dropping it would favour its side, so it makes a t-test
undefined (``(nan, nan)``), and it ranks as the extreme it is in a rank correlation.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats

Alternative = Literal["two-sided", "less", "greater"]
"""Alternative hypothesis on ``a`` against ``b`` ("greater": mean of a > mean of b)."""


def mean_ci(
    x: ArrayLike, axis: int = 0, level: float = 0.95
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Mean and two-sided Student-t confidence interval over ``axis`` (the trials), NaN-safe.

    ``mean ± t_{(1+level)/2, n-1} * s / sqrt(n)`` with ``s`` the sample standard deviation
    (ddof 1) and ``n`` the number of non-NaN entries; the interval is NaN where ``n < 2`` and
    the mean is NaN where ``n = 0``. Returns arrays of ``x``'s shape without ``axis``
    (0-d for a 1-D ``x``; ``float()`` works on them).
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    a = np.asarray(x, dtype=np.float64)
    n = np.sum(~np.isnan(a), axis=axis)
    with warnings.catch_warnings():
        # All-NaN slices and n < 2 are reported as NaN, which is the intended result.
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(a, axis=axis)
        sd = np.nanstd(a, axis=axis, ddof=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        half = stats.t.ppf(0.5 + level / 2.0, np.where(n >= 2, n - 1, np.nan)) * sd / np.sqrt(n)
    return np.asarray(mean), np.asarray(mean - half), np.asarray(mean + half)


def present(x: ArrayLike) -> NDArray[np.float64]:
    """The entries of ``x`` that are not NaN, flattened."""
    a = np.asarray(x, dtype=np.float64).ravel()
    return a[~np.isnan(a)]


def _nearly_constant(x: NDArray[np.float64], scale: NDArray[np.float64] | None = None) -> bool:
    """Whether the spread of ``x`` is rounding error: its standard deviation at most 10
    float64 epsilons of the largest magnitude of ``scale`` (``x`` itself if None) that it was
    computed from. A constant sample is, wherever it sits (0 included)."""
    if not np.isfinite(x).all():
        return False  # an infinity: _t_test's own rule (np.std of it would warn)
    magnitude = np.max(np.abs(x if scale is None else scale))
    return bool(np.std(x) <= 10 * np.finfo(np.float64).eps * magnitude)


def _t_test(test: Any, degenerate: bool, *args: Any, **kwargs: Any) -> tuple[float, float]:
    """``(t, p)`` of a scipy t-test of samples without NaN; ``(nan, nan)`` where a sample holds
    an infinity (module docstring) or where ``degenerate``: the spread that the test's standard
    error comes from is rounding error (:func:`_nearly_constant`), so t would be a difference
    divided by noise, and a claim must not hold on it. The caller decides that on the quantity
    its test uses (both samples of a two-sample test, the differences of a paired one), not
    scipy's per-sample precision warning, which fires for a constant non-zero sample but not
    for a constant zero one: the outcome would depend on where the data sit."""
    if degenerate or any(isinstance(v, np.ndarray) and np.isinf(v).any() for v in args):
        return math.nan, math.nan
    with warnings.catch_warnings():
        # Its precision warning is decided above, on the test's own quantity.
        warnings.simplefilter("ignore", RuntimeWarning)
        res = test(*args, **kwargs)
    return float(res.statistic), float(res.pvalue)


def welch_ttest(
    a: ArrayLike, b: ArrayLike, alternative: Alternative = "two-sided"
) -> tuple[float, float]:
    """Welch's unequal-variance t-test of the means of ``a`` and ``b``; returns ``(t, p)``.

    ``t = (mean_a - mean_b) / sqrt(s_a^2/n_a + s_b^2/n_b)`` with Welch–Satterthwaite degrees of
    freedom; NaN entries are dropped, and a side with fewer than 2 samples gives
    ``(nan, nan)``, as do an infinite entry and nearly identical samples (:func:`_t_test`). Wraps
    ``scipy.stats.ttest_ind(equal_var=False)``.
    """
    return _ttest_ind(a, b, False, alternative)


def student_ttest(
    a: ArrayLike, b: ArrayLike, alternative: Alternative = "two-sided"
) -> tuple[float, float]:
    """Student's pooled-variance t-test of the means of ``a`` and ``b``; returns ``(t, p)``.

    The dissertation's "t-test" of §2.5.1; NaN entries are dropped, and a side with fewer than
    2 samples gives ``(nan, nan)`` (as in :func:`welch_ttest`). Wraps
    ``scipy.stats.ttest_ind(equal_var=True)``.
    """
    return _ttest_ind(a, b, True, alternative)


def _ttest_ind(
    a: ArrayLike, b: ArrayLike, equal_var: bool, alternative: Alternative
) -> tuple[float, float]:
    """``scipy.stats.ttest_ind`` of the entries that are not NaN; ``(nan, nan)`` if a side has
    fewer than 2 (no variance to test against, e.g. in a partial run's report)."""
    x, y = present(a), present(b)
    if min(x.size, y.size) < 2:
        return math.nan, math.nan
    # One constant side is fine: the other supplies the standard error.
    degenerate = _nearly_constant(x) and _nearly_constant(y)
    return _t_test(stats.ttest_ind, degenerate, x, y, equal_var=equal_var, alternative=alternative)


def paired_ttest(
    a: ArrayLike, b: ArrayLike, alternative: Alternative = "two-sided"
) -> tuple[float, float]:
    """Paired t-test of ``mean(a - b)`` for matched samples (same trial, two conditions).

    Pairs with a NaN on either side are dropped; fewer than 2 pairs give ``(nan, nan)``, as do
    an infinite entry and nearly identical samples (:func:`_t_test`). Wraps
    ``scipy.stats.ttest_rel``.
    """
    x, y = paired_present(a, b)
    if x.size < 2:
        return math.nan, math.nan
    degenerate = _nearly_constant(x - y, np.concatenate([x, y]))
    return _t_test(stats.ttest_rel, degenerate, x, y, alternative=alternative)


def paired_present(a: ArrayLike, b: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """The pairs of ``a`` and ``b`` without a NaN on either side: the sample that
    :func:`paired_ttest` tests."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.shape != y.shape:
        raise ValueError(f"paired samples must have equal shapes, got {x.shape} and {y.shape}")
    keep = ~(np.isnan(x) | np.isnan(y))
    return x[keep], y[keep]


def one_sample_ttest(
    x: ArrayLike, popmean: float, alternative: Alternative = "two-sided"
) -> tuple[float, float]:
    """One-sample t-test of ``mean(x)`` against ``popmean``; returns ``(t, p)``.

    NaN entries are dropped; fewer than 2 give ``(nan, nan)``, as do an infinite entry and
    nearly identical samples (:func:`_t_test`). Wraps ``scipy.stats.ttest_1samp``.
    """
    a = present(x)
    if a.size < 2:
        return math.nan, math.nan
    return _t_test(stats.ttest_1samp, _nearly_constant(a), a, popmean, alternative=alternative)


SPEARMAN_EXACT_MAX_N = 9
"""Up to this many pairs :func:`spearman`'s p is exact (all ``n!`` pairings; 9! = 362,880)."""
SPEARMAN_RESAMPLES = 99_999
"""Random pairings of :func:`spearman`'s p beyond :data:`SPEARMAN_EXACT_MAX_N` pairs."""


def _pearson(x: NDArray[np.float64], y: NDArray[np.float64], axis: int = -1) -> Any:
    """Pearson correlation along ``axis`` (of ranks: Spearman's rho), vectorised over the rest.

    Written out rather than ``scipy.stats.pearsonr(..., method=PermutationMethod(...))``,
    whose p miscounts pairings tied at a rho of exactly 0 (5 points: 0.5 instead of the exact
    63/120 for "rho >= 0"); this form gives exact zeros for them."""
    xc = x - x.mean(axis=axis, keepdims=True)
    yc = y - y.mean(axis=axis, keepdims=True)
    num = (xc * yc).sum(axis=axis)
    return num / np.sqrt((xc * xc).sum(axis=axis) * (yc * yc).sum(axis=axis))


def _ranks(x: ArrayLike, y: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """Ranks (average ranks for ties) of the pairs without a NaN; None if fewer than 2 remain
    or a side is constant (no ranks to correlate). An infinity ranks as the largest or
    smallest value it is."""
    xa = np.asarray(x, dtype=np.float64).ravel()
    ya = np.asarray(y, dtype=np.float64).ravel()
    if xa.shape != ya.shape:
        raise ValueError(f"x and y must pair up, got {xa.shape} and {ya.shape}")
    keep = ~(np.isnan(xa) | np.isnan(ya))
    rx, ry = stats.rankdata(xa[keep]), stats.rankdata(ya[keep])
    if rx.size < 2 or np.ptp(rx) == 0 or np.ptp(ry) == 0:
        return None
    return rx, ry


def _rounded(rho: Any) -> float:
    """rho to 12 decimals: over few points it takes exact values such as 0.8, which
    floating-point rounding would otherwise put on either side of a threshold of 0.8."""
    return round(float(rho), 12)


def spearman_rho(x: ArrayLike, y: ArrayLike) -> float:
    """Spearman's rho of :func:`spearman` alone (no p to compute), NaN where it is undefined."""
    ranks = _ranks(x, y)
    return math.nan if ranks is None else _rounded(_pearson(*ranks))


def spearman(
    x: ArrayLike, y: ArrayLike, alternative: Alternative = "two-sided"
) -> tuple[float, float]:
    """Spearman rank correlation of paired ``x`` and ``y``; returns ``(rho, p)``.

    Pairs with a NaN on either side are dropped (e.g. a trend of a metric over w_wm, Fig.
    3.7); fewer than 2 pairs or a constant side give ``(nan, nan)``. The p-value is a
    permutation test's over the pairings of the ranks (average ranks for ties),
    ``scipy.stats.permutation_test``: one-sided, the share of pairings whose rho is at least as
    large ("greater") or as small ("less"); two-sided, twice the smaller of those two (scipy's
    convention, at most 1), which is not the share with ``|rho|`` at least as large where ties
    make the pairings' distribution asymmetric (the claims are all one-sided). Up to
    :data:`SPEARMAN_EXACT_MAX_N` pairs it enumerates all ``n!`` pairings and is exact; scipy's
    t-approximation, which ``spearmanr`` uses, is far off for so few points (5 monotone points:
    1e-24 instead of 2/120) and slightly anti-conservative still at 10 (0.049 against an exact
    0.052). Beyond, :data:`SPEARMAN_RESAMPLES` random pairings from a fixed seed (the same p on
    every report of the same CSVs; its Monte Carlo error is about 0.0007 at p = 0.05). rho is
    rounded to 12 decimals (:func:`spearman_rho`).
    """
    ranks = _ranks(x, y)
    if ranks is None:
        return math.nan, math.nan
    rx, ry = ranks
    exact = rx.size <= SPEARMAN_EXACT_MAX_N
    # One sample (y's ranks) permuted against fixed x ranks: the n! pairings. Passing both
    # samples would make scipy permute both (n!^2 resamples).
    res = stats.permutation_test(
        (ry,),
        lambda y, axis: _pearson(rx, y, axis),
        permutation_type="pairings",
        n_resamples=math.inf if exact else SPEARMAN_RESAMPLES,
        batch=10_000,
        alternative=alternative,
        vectorized=True,
        rng=np.random.default_rng(0),
    )
    return _rounded(res.statistic), float(res.pvalue)


def _as_float(x: float | None) -> float | None:
    return None if x is None else float(x)


@dataclass
class Claim:
    """One checkable statement of a run, an entry of ``summary.json``'s ``claims`` (SPEC §6).

    ``value`` is the measured statistic and ``threshold`` what it is compared with; the caller
    decides ``holds`` (the direction of the comparison belongs to the claim). Types are
    normalised on construction: ``holds`` becomes a Python ``bool`` (not ``numpy.bool_``,
    which ``json`` cannot write), ``value``/``threshold`` Python floats or ``None``.
    """

    id: str
    statement: str
    statistic: str
    value: float | None
    threshold: float | None
    holds: bool

    def __post_init__(self) -> None:
        self.value = _as_float(self.value)
        self.threshold = _as_float(self.threshold)
        self.holds = bool(self.holds)

    def to_dict(self) -> dict[str, Any]:
        """The JSON form; a NaN or infinite value or threshold becomes ``None`` (null)."""

        def clean(x: float | None) -> float | None:
            return x if x is not None and math.isfinite(x) else None

        return {
            "id": self.id,
            "statement": self.statement,
            "statistic": self.statistic,
            "value": clean(self.value),
            "threshold": clean(self.threshold),
            "holds": self.holds,
        }

    @classmethod
    def not_evaluated(cls, id: str, statement: str, reason: str, threshold: float) -> Claim:
        """A claim the run cannot evaluate (it lacks a condition or method the claim compares):
        listed, so that every run states all its claims, with no value and ``holds`` False."""
        return cls(
            id, f"{statement} (not evaluated: {reason})", "not evaluated", None, threshold, False
        )
