"""Confidence intervals, t-tests and claims against hand computations and scipy references."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import stats as st

from bumarl.analysis.stats import (
    Claim,
    mean_ci,
    paired_ttest,
    spearman,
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


def test_spearman_drops_nan_pairs() -> None:
    x = [1.0, 2.0, 3.0, np.nan, 5.0]
    y = [10.0, 30.0, 20.0, 0.0, 40.0]
    rho, p = spearman(x, y)
    ref = st.spearmanr([1.0, 2.0, 3.0, 5.0], [10.0, 30.0, 20.0, 40.0])
    assert (rho, p) == pytest.approx((ref.statistic, ref.pvalue))
    assert spearman([1, 2, 3, 4], [1, 2, 3, 4], alternative="greater")[0] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="pair up"):
        spearman([1.0, 2.0], [1.0])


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
