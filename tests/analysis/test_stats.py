"""Confidence intervals, t-tests and claims against hand computations and scipy references."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
from scipy import stats as st

from bumarl.analysis.stats import (
    SPEARMAN_RESAMPLES,
    Claim,
    mean_ci,
    one_sample_ttest,
    paired_ttest,
    spearman,
    spearman_rho,
    student_ttest,
    welch_ttest,
)


def test_mean_ci_matches_a_hand_computation() -> None:
    x = [1.0, 2.0, 3.0, 4.0]
    # mean 2.5, s^2 = (2.25 + 0.25 + 0.25 + 2.25) / 3 = 5/3, t_{0.975, 3} = 3.182446305284263
    half = 3.182446305284263 * math.sqrt(5.0 / 3.0) / 2.0
    mean, lo, hi = mean_ci(x)
    assert float(mean) == pytest.approx(2.5)
    assert float(lo) == pytest.approx(2.5 - half, rel=1e-12)
    assert float(hi) == pytest.approx(2.5 + half, rel=1e-12)


@pytest.mark.parametrize("level", [0.9, 0.95, 0.99])
def test_mean_ci_matches_scipy_t_interval_per_column(level: float) -> None:
    x = np.random.default_rng(0).normal(1.0, 2.0, size=(7, 3))
    mean, lo, hi = mean_ci(x, axis=0, level=level)
    for k in range(3):
        col = x[:, k]
        ref = st.t.interval(level, col.size - 1, loc=col.mean(), scale=st.sem(col))
        np.testing.assert_allclose([mean[k], lo[k], hi[k]], [col.mean(), *ref], rtol=1e-12)


def test_mean_ci_ignores_nan_and_reports_undefined_intervals() -> None:
    x = np.array([[1.0, 5.0, np.nan], [3.0, np.nan, np.nan], [np.nan, np.nan, np.nan]])
    with np.errstate(all="raise"):  # NaN handling must not warn or raise
        mean, lo, hi = mean_ci(x, axis=0)
    ref_lo, ref_hi = st.t.interval(0.95, 1, loc=2.0, scale=st.sem([1.0, 3.0]))
    np.testing.assert_allclose([mean[0], lo[0], hi[0]], [2.0, ref_lo, ref_hi])
    assert mean[1] == 5.0 and np.isnan(lo[1]) and np.isnan(hi[1])  # one trial: no interval
    assert np.isnan(mean[2]) and np.isnan(lo[2])


def test_mean_ci_over_another_axis() -> None:
    x = np.arange(12.0).reshape(3, 4)
    mean, lo, hi = mean_ci(x, axis=1)
    assert mean.shape == lo.shape == hi.shape == (3,)
    np.testing.assert_allclose(mean, x.mean(axis=1))


def test_welch_matches_hand_computed_statistic_and_satterthwaite_df() -> None:
    a = np.array([5.1, 4.9, 6.2, 5.8, 6.0, 5.5])
    b = np.array([4.0, 4.4, 3.1, 5.2, 3.9, 4.6, 2.8, 4.9])
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    t_hand = (a.mean() - b.mean()) / math.sqrt(va + vb)
    df_hand = (va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1))
    t, p_greater = welch_ttest(a, b, alternative="greater")
    assert t == pytest.approx(t_hand, rel=1e-12)
    # The p-value pins the degrees of freedom: it is the t(df) tail at t.
    assert p_greater == pytest.approx(st.t.sf(t_hand, df_hand), rel=1e-10)
    _, p_two = welch_ttest(a, b)
    assert p_two == pytest.approx(2 * st.t.sf(abs(t_hand), df_hand), rel=1e-10)
    _, p_less = welch_ttest(a, b, alternative="less")
    assert p_less == pytest.approx(1 - p_greater, rel=1e-10)
    # NaN entries are dropped, not propagated.
    assert welch_ttest(np.append(a, np.nan), b, "greater") == pytest.approx((t, p_greater))


def test_student_ttest_uses_the_pooled_variance() -> None:
    a = np.array([5.1, 4.9, 6.2, 5.8, 6.0, 5.5])
    b = np.array([4.0, 4.4, 3.1, 5.2, 3.9, 4.6, 2.8, 4.9])
    na, nb = a.size, b.size
    sp2 = ((na - 1) * a.var(ddof=1) + (nb - 1) * b.var(ddof=1)) / (na + nb - 2)
    t_hand = (a.mean() - b.mean()) / math.sqrt(sp2 * (1 / na + 1 / nb))
    t, p = student_ttest(a, b, alternative="greater")
    assert t == pytest.approx(t_hand, rel=1e-12)
    assert p == pytest.approx(st.t.sf(t_hand, na + nb - 2), rel=1e-10)


def _enumerated_spearman_p(x: list[float], y: list[float], alternative: str) -> float:
    """The exact permutation p by brute force: scipy's rho of every pairing of y with x."""
    rho = st.spearmanr(x, y).statistic
    null = np.array([st.spearmanr(x, perm).statistic for perm in itertools.permutations(y)])
    tol = 1e-12
    if alternative == "greater":
        return float(np.mean(null >= rho - tol))
    if alternative == "less":
        return float(np.mean(null <= rho + tol))
    return float(np.mean(np.abs(null) >= abs(rho) - tol))


def test_spearman_drops_nan_pairs_and_ranks_infinities() -> None:
    x = [1.0, 2.0, 3.0, np.nan, 5.0, 6.0]
    y = [10.0, 30.0, 20.0, 0.0, 40.0, np.inf]
    rho, p = spearman(x, y)
    ref = [1, 2, 3, 5, 6], [10, 30, 20, 40, 1e300]  # inf ranks as the largest value
    assert rho == pytest.approx(st.spearmanr(*ref).statistic)
    assert p == pytest.approx(_enumerated_spearman_p(*ref, "two-sided"))
    with pytest.raises(ValueError, match="pair up"):
        spearman([1.0, 2.0], [1.0])


def test_spearman_p_is_exact_for_few_settings() -> None:
    # Five monotone points: 1 of the 120 pairings has rho = 1 (scipy's t-approximation: 1e-24).
    assert spearman(range(5), [1, 2, 3, 4, 5], alternative="greater") == pytest.approx(
        (1.0, 1 / 120)
    )
    assert spearman(range(5), [1, 2, 3, 4, 5])[1] == pytest.approx(2 / 120)
    # rho = 0.9 (one swapped neighbour pair): 5 pairings reach 0.9 or more (the identity and
    # the four swaps of neighbours), of 120.
    assert spearman(range(5), [1, 3, 2, 4, 5], alternative="greater")[1] == pytest.approx(5 / 120)
    # Two points always rank +-1, and half the pairings do.
    assert spearman([0.0, 1.0], [3.0, 4.0], alternative="greater") == pytest.approx((1.0, 0.5))
    # rho is exactly 0.8 for these orders (sum d^2 = 4), which scipy computes as
    # 0.7999999999999999: the rounded rho is the threshold itself, not either side of it.
    for order in ([0, 2, 1, 4, 3], [1, 0, 2, 4, 3], [1, 0, 3, 2, 4]):
        assert spearman(range(5), order)[0] == 0.8
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=12), rng.normal(size=12)
    assert spearman(x, y)[0] == spearman_rho(x, y) == round(st.spearmanr(x, y).statistic, 12)
    # Three: no ordering can reach p < 0.05 (best 1/6).
    assert spearman([0.0, 0.5, 1.0], [3.0, 2.0, 1.0], alternative="less")[1] == pytest.approx(1 / 6)


@pytest.mark.parametrize("alternative", ["greater", "less", "two-sided"])
def test_spearman_p_matches_brute_force_enumeration_with_ties(alternative: str) -> None:
    rng = np.random.default_rng(3)
    for n in (4, 6, 7):
        x = list(range(n))
        y = list(rng.integers(0, 4, n).astype(float))  # ties
        if len(set(y)) < 2:
            continue
        _, p = spearman(x, y, alternative=alternative)
        assert p == pytest.approx(_enumerated_spearman_p(x, y, alternative), abs=1e-12)


def test_spearman_p_from_ten_pairs_is_a_seeded_monte_carlo_estimate() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=12)
    y = x + rng.normal(size=12) * 1.5
    rho, p = spearman(x, y, alternative="greater")
    assert rho == round(st.spearmanr(x, y).statistic, 12)
    # The same p on every call (a fixed seed), near the t-approximation's at n = 12.
    assert spearman(x, y, alternative="greater")[1] == p
    assert p == pytest.approx(st.spearmanr(x, y, alternative="greater").pvalue, abs=0.01)
    # A perfect order: p is the Monte Carlo floor 1 / (resamples + 1), not 0.
    assert spearman(range(12), range(12), alternative="greater")[1] == pytest.approx(
        1 / (SPEARMAN_RESAMPLES + 1)
    )


def test_one_sample_ttest_matches_a_hand_computation() -> None:
    # mean 0.53, s = sqrt(((0.01)^2 * 2 + 0.02^2 * 2 + 0) / 4) over [0.51, 0.52, 0.53, 0.54, 0.55]
    x = [0.51, 0.52, 0.53, 0.54, 0.55, np.nan]
    s = math.sqrt((0.02**2 + 0.01**2 + 0.0 + 0.01**2 + 0.02**2) / 4)
    t_hand = (0.53 - 0.5) / (s / math.sqrt(5))
    t, p = one_sample_ttest(x, 0.5, alternative="greater")
    assert t == pytest.approx(t_hand, rel=1e-9)
    assert p == pytest.approx(st.t.sf(t_hand, 4), rel=1e-9)
    assert all(math.isnan(v) for v in one_sample_ttest([0.6, np.inf], 0.5))


@pytest.mark.filterwarnings("error")
def test_spearman_of_a_constant_side_is_nan_without_a_warning() -> None:
    rho, p = spearman([0.0, 0.5, 1.0], [0.3, 0.3, 0.3])
    assert math.isnan(rho) and math.isnan(p)


def test_claim_normalises_types_for_json() -> None:
    p = np.float64(3e-25)
    claim = Claim("scales", "scales fall with interests", "welch p", p, 0.05, p < 0.05)
    assert type(claim.holds) is bool and type(claim.value) is float
    d = claim.to_dict()
    assert list(d) == ["id", "statement", "statistic", "value", "threshold", "holds"]
    assert d["holds"] is True
    undefined = Claim("x", "s", "mean", float("nan"), None, np.bool_(False)).to_dict()
    assert undefined["value"] is None and undefined["threshold"] is None
    assert undefined["holds"] is False
    json.dumps([d, undefined], allow_nan=False)


def test_t_tests_of_fewer_than_two_samples_give_nan_without_a_warning():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for test in (welch_ttest, student_ttest):
            assert all(np.isnan(test([1.0], [2.0, 3.0])))
        assert all(np.isnan(paired_ttest([1.0, np.nan], [2.0, 3.0])))


def test_an_infinite_entry_makes_a_t_test_undefined() -> None:
    """A diverged trial's inf is a value: dropping it would favour its side."""
    assert all(math.isnan(v) for v in welch_ttest([1.0, 2.0, np.inf], [3.0, 4.0, 5.0], "less"))
    assert all(math.isnan(v) for v in paired_ttest([1.0, 2.0, 3.0], [2.0, 3.5, -np.inf]))
    assert all(math.isnan(v) for v in one_sample_ttest([0.6, 0.7, np.inf], 0.5))
    # NaN entries are dropped, as ever.
    ref = st.ttest_ind([1.0, 2.0, 3.0], [2.0, 3.5, 4.0], equal_var=False)
    assert welch_ttest([1.0, 2.0, 3.0, np.nan], [2.0, 3.5, 4.0]) == pytest.approx(
        (ref.statistic, ref.pvalue)
    )


@pytest.mark.filterwarnings("error")
def test_t_tests_of_samples_identical_to_rounding_are_nan_without_a_warning() -> None:
    """A spread that is rounding error makes t noise over noise: no claim may hold on it."""
    alpha = np.float32(0.49999997) * np.ones(5, dtype=np.float64)
    assert all(math.isnan(v) for v in one_sample_ttest(alpha, 0.5, alternative="greater"))
    assert all(math.isnan(v) for v in paired_ttest([2.0, 2.0, 2.0], [1.0, 1.0, 1.0]))
    assert all(math.isnan(v) for v in welch_ttest([1.0, 1.0, 1.0], [1.0 + 1e-15, 1.0, 1.0]))


@pytest.mark.filterwarnings("error")
def test_whether_a_t_test_is_defined_does_not_depend_on_where_the_samples_sit() -> None:
    """scipy's precision warning fired for a constant non-zero sample but not for a constant
    zero one, so shifting both samples by 1 decided between a p and none, and a constant zero
    sample gave a one-sample p of 0 (a claim holding on no spread at all)."""
    a, b = np.array([0.0, 0.0, 0.0, 0.0]), np.array([1.0, 3.0, 1.0, 2.0, 5.0])
    ref = st.ttest_ind(a, b, equal_var=False, alternative="less")
    for shift in (0.0, 1.0, 1e6):
        # One constant side: Welch's standard error comes from the other.
        t, p = welch_ttest(a + shift, b + shift, "less")
        assert (t, p) == pytest.approx((ref.statistic, ref.pvalue), rel=1e-6)
        for x in (a + shift, np.full(4, 0.99)):  # constant: no spread to test against
            assert all(math.isnan(v) for v in one_sample_ttest(x, shift - 0.5, "greater"))
        # Paired: a constant difference is degenerate wherever the pairs sit.
        assert all(math.isnan(v) for v in paired_ttest(b + shift, b + shift - 1.0, "greater"))
    # A real spread at a large offset is not rounding error.
    t, p = one_sample_ttest(1e6 + np.array([0.1, 0.2, 0.3]), 1e6, "greater")
    ref1 = st.ttest_1samp(1e6 + np.array([0.1, 0.2, 0.3]), 1e6, alternative="greater")
    assert (t, p) == pytest.approx((ref1.statistic, ref1.pvalue))
