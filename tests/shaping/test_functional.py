"""Independent checks of :mod:`bumarl.shaping.functional` (SPEC §1 i-iv, §5).

Every function is compared with values worked out by hand in the test and with references
that share no code with the implementation: ``torch.distributions.StudentT`` and the formula
with ``math.lgamma`` for the likelihood, ``scipy.integrate.quad`` for the Student-t KL,
``numpy.cov`` / ``numpy.corrcoef`` and a plain loop for the windowed correlation, and a
plain-float DerSimonian-Laird loop plus ``statsmodels`` for the utility.
"""

from __future__ import annotations

import itertools
import math
import re
from fractions import Fraction

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, stats
from statsmodels.stats.meta_analysis import combine_effects
from tests._reference_student_t import t_logpdf

from bumarl.shaping.functional import (
    StudentTNLLGrad,
    correlation,
    correlation_update,
    exploration_bonus,
    random_effects_tau2,
    random_effects_utility,
    student_t_kl,
    student_t_nll,
    student_t_nll_grad,
)

F64 = torch.float64


def t32(x: object) -> torch.Tensor:
    return torch.tensor(x, dtype=torch.float32)


def t64(x: object) -> torch.Tensor:
    return torch.tensor(x, dtype=F64)


# --------------------------------------------------------------------------------------------
# References (slow, loop-based, independent of the implementation)
# --------------------------------------------------------------------------------------------


def _t_logpdf_factory(mu: float, sigma: float, nu: float):
    """Fast scalar log-density whose normalising constant is scipy.stats.t's own."""
    c = float(stats.t.logpdf(0.0, nu)) - math.log(sigma)
    h = 0.5 * (nu + 1.0)

    def logpdf(x: float) -> float:
        z = (x - mu) / sigma
        return c - h * math.log1p(z * z / nu)

    return logpdf


def _kl_density(lpx: float, lqx: float) -> float:
    """p (log p - log q) + q - p = p (r - 1 - log r), r = q/p, evaluated without cancellation."""
    d = lqx - lpx
    if abs(d) < 0.5:
        return math.exp(lpx) * (math.expm1(d) - d)
    return math.exp(lqx) - math.exp(lpx) * (1.0 + d)


def kl_quad_ref(mp: float, sp: float, nup: float, mq: float, sq: float, nuq: float) -> float:
    """KL(p || q) = int p (log p - log q) dx by scipy.integrate.quad.

    The real line is mapped onto (-pi/2, pi/2) by x = mp + sp sqrt(nup) tan(theta), under which
    p(x) dx is proportional to cos(theta)^(nup - 1) dtheta (smooth and bounded, so the heavy
    tails cost nothing), and the interval is split at mu_p (theta = 0), at mu_p + k sigma_p and
    at mu_q + k sigma_q, so that every feature of the integrand is a break point.

    The integrand is p (log p - log q) + q - p (the added terms integrate to 0): it equals
    p (r - 1 - log r) >= 0 with r = q / p, so no cancellation between the regions where p > q
    and p < q limits the accuracy of tiny KLs (with the bare p (log p - log q) the error of
    int p = 1 times the constant part of log p - log q left ~1e-4 relative error at
    KL ~ 1e-8, nu_p = 1e4 vs nu_q = 1e6).
    """
    lp = _t_logpdf_factory(mp, sp, nup)
    lq = _t_logpdf_factory(mq, sq, nuq)
    a = sp * math.sqrt(nup)

    def f(th: float) -> float:
        x = mp + a * math.tan(th)
        c = math.cos(th)
        return _kl_density(lp(x), lq(x)) * a / (c * c)

    half = math.pi / 2
    pts = {0.0}
    pts.update(math.atan(k * sp / a) for k in (-10, -3, -1, 1, 3, 10))
    pts.update(math.atan((mq + k * sq - mp) / a) for k in (-3, -1, 0, 1, 3))
    brk: list[float] = []
    for p in sorted(pts):  # drop break points that (nearly) coincide
        if -half + 1e-9 < p < half - 1e-9 and (not brk or p - brk[-1] > 1e-9):
            brk.append(p)
    return integrate.quad(f, -half, half, points=brk, epsabs=0.0, epsrel=1e-10, limit=1000)[0]


def kl_quad_ref_x(mp: float, sp: float, nup: float, mq: float, sq: float, nuq: float) -> float:
    """A second, differently built quadrature used only to validate :func:`kl_quad_ref`.

    Integrates over x itself, with infinite end intervals (QUADPACK's own mapping) and break
    points at mu +- 3 sigma of both distributions.
    """
    lp = _t_logpdf_factory(mp, sp, nup)
    lq = _t_logpdf_factory(mq, sq, nuq)

    def f(x: float) -> float:
        return _kl_density(lp(x), lq(x))

    brk = sorted({mp, mq, mp - 3 * sp, mp + 3 * sp, mq - 3 * sq, mq + 3 * sq})
    kw = {"epsabs": 0.0, "epsrel": 1e-10, "limit": 500}
    total = (
        integrate.quad(f, -np.inf, brk[0], **kw)[0] + integrate.quad(f, brk[-1], np.inf, **kw)[0]
    )
    for u, v in itertools.pairwise(brk):
        if v > u:
            total += integrate.quad(f, u, v, **kw)[0]
    return total


def gaussian_kl(mp: float, sp: float, mq: float, sq: float) -> float:
    return math.log(sq / sp) + (sp**2 + (mp - mq) ** 2) / (2 * sq**2) - 0.5


def windowed_cov_ref(xs: np.ndarray, t_max: int) -> tuple[np.ndarray, np.ndarray]:
    """SPEC §1 iii recursion, element by element in plain Python floats. xs: [T, N]."""
    n_out = xs.shape[1]
    m = [0.0] * n_out
    c = [[0.0] * n_out for _ in range(n_out)]
    for t, row in enumerate(xs.tolist(), start=1):
        n = min(t, t_max)
        d_old = [row[j] - m[j] for j in range(n_out)]
        m = [m[j] + d_old[j] / n for j in range(n_out)]
        d_new = [row[j] - m[j] for j in range(n_out)]
        c = [
            [c[j][k] + (d_old[j] * d_new[k] - c[j][k]) / n for k in range(n_out)]
            for j in range(n_out)
        ]
    return np.array(m), np.array(c)


def corr_from_cov_ref(c: np.ndarray) -> np.ndarray:
    n_out = c.shape[0]
    z = np.eye(n_out)
    for j in range(n_out):
        for k in range(n_out):
            if j != k and c[j, j] > 1e-300 and c[k, k] > 1e-300:
                z[j, k] = c[j, k] / math.sqrt(c[j, j] * c[k, k])
    return z


def dl_ref(y: list[float], v: list[float]) -> tuple[float, float]:
    """DerSimonian-Laird random-effects mean (truncated tau2), plain-float loop."""
    n = len(y)
    w = [1.0 / vj for vj in v]
    sw = sum(w)
    y_fe = sum(wj * yj for wj, yj in zip(w, y, strict=True)) / sw
    if n == 1:
        return y[0], 0.0
    q = sum(wj * (yj - y_fe) ** 2 for wj, yj in zip(w, y, strict=True))
    denom = sw - sum(wj * wj for wj in w) / sw
    tau2 = max(0.0, (q - (n - 1)) / denom)
    ws = [1.0 / (vj + tau2) for vj in v]
    return sum(a * b for a, b in zip(ws, y, strict=True)) / sum(ws), tau2


def dl_exact(y: list[Fraction], v: list[Fraction]) -> tuple[Fraction, Fraction]:
    """The same estimator in exact rational arithmetic (the hand computation)."""
    n = len(y)
    w = [1 / vj for vj in v]
    sw = sum(w)
    y_fe = sum(a * b for a, b in zip(w, y, strict=True)) / sw
    q = sum(a * (b - y_fe) ** 2 for a, b in zip(w, y, strict=True))
    tau2 = max(Fraction(0), (q - (n - 1)) / (sw - sum(a * a for a in w) / sw))
    ws = [1 / (vj + tau2) for vj in v]
    return sum(a * b for a, b in zip(ws, y, strict=True)) / sum(ws), tau2


# --------------------------------------------------------------------------------------------
# i) Student-t negative log-likelihood
# --------------------------------------------------------------------------------------------


def test_nll_hand_value_nu3_closed_form() -> None:
    # For nu = 3: t(z) = 2 / (pi sqrt(3)) (1 + z^2/3)^-2, so -log p = -log(2/(pi sqrt 3))
    # + log sigma + 2 log(1 + z^2/3).  r = 1.5, mu = 0.25, sigma = 0.8 -> z = 1.5625.
    z = 1.5625
    expected = -math.log(2 / (math.pi * math.sqrt(3))) + math.log(0.8) + 2 * math.log1p(z**2 / 3)
    out = student_t_nll(t64([[1.5]]), t64([[0.25]]), t64([[0.8]]), t64([3.0]))
    assert out.shape == (1,)
    assert out.dtype == F64
    assert out.item() == pytest.approx(expected, rel=1e-13)


def test_nll_hand_value_lgamma_two_outputs_one_masked() -> None:
    r = [[2.0, -1.0, 123.0]]
    mu = [[0.5, -0.25, 0.0]]
    sigma = [[1.3, 0.2, 1.0]]
    nu = 4.7
    mask = torch.tensor([[True, True, False]])
    expected = -sum(t_logpdf(r[0][j], mu[0][j], sigma[0][j], nu) for j in range(2))
    out = student_t_nll(t64(r), t64(mu), t64(sigma), t64([nu]), mask)
    assert out.item() == pytest.approx(expected, rel=1e-13)


def test_nll_matches_torch_distributions() -> None:
    g = torch.Generator().manual_seed(0)
    b, n = 5, 6
    mu = torch.randn(b, n, generator=g, dtype=F64) * 3
    sigma = torch.rand(b, n, generator=g, dtype=F64) * 2 + 0.05
    nu = 2.05 + torch.rand(b, generator=g, dtype=F64) * 50
    r = mu + sigma * torch.randn(b, n, generator=g, dtype=F64) * 4
    mask = torch.rand(b, n, generator=g) < 0.6
    mask[0] = True
    mask[1] = False
    dist = torch.distributions.StudentT(nu[:, None], mu, sigma)
    expected = -(dist.log_prob(r) * mask).sum(-1)
    out = student_t_nll(r, mu, sigma, nu, mask)
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12)
    assert out[1].item() == 0.0  # nothing observed
    # mask=None means every entry is observed
    full = student_t_nll(r, mu, sigma, nu)
    expected_full = -dist.log_prob(r).sum(-1)
    torch.testing.assert_close(full, expected_full, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(student_t_nll(r, mu, sigma, nu, torch.ones_like(mask)), full)


@pytest.mark.parametrize("masked_value", [1e6, 1e300])
def test_nll_ignores_masked_entries_values_and_gradients(masked_value: float) -> None:
    """Masked rewards may hold any finite value; neither the loss nor its gradient sees them."""
    mu = t64([[0.1, 0.2, 0.3, -0.4]]).requires_grad_(True)
    sigma = t64([[1.0, 0.5, 2.0, 0.001]]).requires_grad_(True)
    nu = t64([3.3]).requires_grad_(True)
    mask = torch.tensor([[True, False, True, False]])
    r_a = t64([[0.5, 0.0, -1.0, 0.0]])
    r_b = t64([[0.5, masked_value, -1.0, -masked_value]])
    out_a = student_t_nll(r_a, mu, sigma, nu, mask)
    out_b = student_t_nll(r_b, mu, sigma, nu, mask)
    assert out_a.item() == out_b.item()
    assert math.isfinite(out_b.item())
    grads_a = torch.autograd.grad(out_a.sum(), (mu, sigma, nu))
    grads_b = torch.autograd.grad(out_b.sum(), (mu, sigma, nu))
    for name, ga, gb in zip(("mu", "sigma", "nu"), grads_a, grads_b, strict=True):
        assert torch.isfinite(gb).all(), f"d nll / d {name} = {gb.tolist()}"
        torch.testing.assert_close(gb, ga, rtol=0.0, atol=0.0)
    assert grads_b[0][0, 1].item() == 0.0
    assert grads_b[1][0, 3].item() == 0.0


@pytest.mark.parametrize("nu_range", [(2.05, 60.0), (900.0, 3000.0)], ids=["small", "series"])
def test_nll_grad_matches_autograd_of_torch_distributions(nu_range: tuple[float, float]) -> None:
    """The closed-form gradient equals autograd of StudentT.log_prob (nu both sides of 1000)."""
    g = torch.Generator().manual_seed(1)
    b, n = 6, 5
    mu = (torch.randn(b, n, generator=g, dtype=F64) * 2).requires_grad_(True)
    sigma = (torch.rand(b, n, generator=g, dtype=F64) * 2 + 0.05).requires_grad_(True)
    lo, hi = nu_range
    nu = (lo + torch.rand(b, generator=g, dtype=F64) * (hi - lo)).requires_grad_(True)
    r = mu.detach() + sigma.detach() * torch.randn(b, n, generator=g, dtype=F64) * 3
    mask = torch.rand(b, n, generator=g) < 0.7
    mask[1] = False
    r = torch.where(mask, r, t64(1e300))  # unobserved entries may hold any finite value
    log_p = torch.distributions.StudentT(nu[:, None], mu, sigma).log_prob(torch.where(mask, r, 0))
    ref = -(log_p * mask).sum(-1)
    d_mu, d_sigma, d_nu = torch.autograd.grad(ref.sum(), (mu, sigma, nu))
    out = student_t_nll_grad(r, mu.detach(), sigma.detach(), nu.detach(), mask)
    torch.testing.assert_close(out.nll, ref.detach(), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out.d_mu, d_mu, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(out.d_sigma, d_sigma, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(out.d_nu, d_nu, rtol=1e-7, atol=1e-12)
    assert out.d_mu[1].abs().sum() == 0 and out.d_nu[1] == 0  # nothing observed


def test_nll_grad_hand_values() -> None:
    """One entry at nu = 3, z = 1: w = 4 / 4 = 1, so d mu = -1 / sigma, d sigma = 0."""
    out = student_t_nll_grad(t64([[1.5]]), t64([[1.0]]), t64([[0.5]]), t64([3.0]))
    assert out.d_mu.item() == pytest.approx(-2.0, rel=1e-14)
    assert out.d_sigma.item() == pytest.approx(0.0, abs=1e-14)
    # d nu = -c'(3) + 0.5 log(4/3) - 0.5 * 1 / 3, c'(nu) = (psi(2) - psi(1.5)) / 2 - 1 / (2 nu)
    c_prime = 0.5 * (float(torch.special.digamma(t64(2.0)) - torch.special.digamma(t64(1.5))))
    expected = -(c_prime - 1 / 6) + 0.5 * math.log(4 / 3) - 1 / 6
    assert out.d_nu.item() == pytest.approx(expected, rel=1e-12)


def _f32_and_reference(
    r: float, mu: float, sigma: float
) -> tuple[list[torch.Tensor], StudentTNLLGrad, StudentTNLLGrad]:
    """Float32 inputs with one extreme entry beside an ordinary one (nu = 5), their closed-form
    NLL and gradient, and the float64 values of the same inputs (the reference)."""
    f32 = [t32(x) for x in ([[r, 0.5]], [[mu, 0.0]], [[sigma, 1.0]], [5.0])]
    return f32, student_t_nll_grad(*f32), student_t_nll_grad(*[t.double() for t in f32])


def test_nll_and_grad_stay_finite_for_a_finite_reward_whose_z_squared_overflows() -> None:
    """float32, z = 1e20: z^2 overflows. The float64 values of the same inputs are the
    reference (there z^2 = 1e40 is finite)."""
    f32, out, ref = _f32_and_reference(1e20, 0.0, 1.0)
    for name in ("nll", "d_mu", "d_sigma", "d_nu"):
        torch.testing.assert_close(
            getattr(out, name).double(), getattr(ref, name), rtol=1e-6, atol=0, msg=name
        )  # relative: d_mu of the huge entry is -6e-20
    torch.testing.assert_close(student_t_nll(*f32).double(), ref.nll, rtol=1e-6, atol=0)
    assert out.d_sigma[0, 0].item() == pytest.approx(-5.0)  # (1 - w z^2) / sigma -> -nu / sigma


@pytest.mark.parametrize(
    ("r", "mu", "sigma"),
    [
        (3e38, -3e38, 1.0),  # r - mu itself overflows float32
        (1e30, 0.0, 1e-10),  # z = 1e40 overflows, r - mu does not
        (-1e30, 2.0, 1e-10),
    ],
)
def test_nll_and_grad_stay_finite_where_z_itself_overflows(r, mu, sigma) -> None:
    """float32 inputs whose z is beyond float32 (inf before: the NLL inf and d_mu NaN); the
    float64 values of the same inputs are the reference."""
    f32, out, ref = _f32_and_reference(r, mu, sigma)
    for name in ("nll", "d_mu", "d_sigma", "d_nu"):  # relative: d_mu is ~1e-38 to 1e-29 here
        got = getattr(out, name)
        assert bool(torch.isfinite(got).all()), name
        torch.testing.assert_close(got.double(), getattr(ref, name), rtol=1e-5, atol=0, msg=name)
    assert out.d_mu[0, 0].item() != 0.0
    x = [t.clone().requires_grad_(True) for t in f32]
    nll = student_t_nll(*x)
    torch.testing.assert_close(nll.double(), ref.nll, rtol=1e-6, atol=0)
    nll.sum().backward()  # autograd through it agrees with the closed form
    for t, name in zip(x[1:], ("d_mu", "d_sigma", "d_nu"), strict=True):
        torch.testing.assert_close(t.grad.double(), getattr(ref, name), rtol=1e-5, atol=0, msg=name)


# --------------------------------------------------------------------------------------------
# ii) Student-t KL and exploration bonus
# --------------------------------------------------------------------------------------------

KL_NU_PAIRS = [(nu, nu) for nu in (2.1, 2.5, 3.0, 5.0, 30.0, 100.0, 1e4, 1e6)] + [
    (2.1, 3.0),
    (3.0, 2.1),
    (2.5, 100.0),
    (100.0, 2.5),
    (1e4, 1e6),
    (2.1, 2.1 * (1 + 1e-3)),
    (2.3, 2.3 + 1e-3),  # near-identical and heavy-tailed: what the bonus sees once learnt
    (5.0, 5.0 * (1 - 1e-3)),
]
KL_SHIFTS = (0.0, 1e-4, 1e-3, -0.5, 2.0, -5.0)  # mu_q - mu_p in units of sigma_p
KL_RATIOS = (1.0, 1 + 1e-3, 1 - 1e-3, 0.1, 0.5, 2.0, 10.0)  # sigma_q / sigma_p


def _kl_grid() -> tuple[np.ndarray, ...]:
    """[B, N] parameter arrays: one row per nu pair, one column per (shift, ratio)."""
    combos = list(itertools.product(KL_SHIFTS, KL_RATIOS))
    n = len(combos)
    # vary the location and scale of p along the row; the KL itself is affine invariant
    mp = np.array([-3.0 + 0.37 * j for j in range(n)])
    sp = np.array([10.0 ** ((j % 5) - 2) for j in range(n)])
    shift = np.array([c[0] for c in combos])
    ratio = np.array([c[1] for c in combos])
    b = len(KL_NU_PAIRS)
    mu_p = np.tile(mp, (b, 1))
    sigma_p = np.tile(sp, (b, 1))
    mu_q = mu_p + shift * sigma_p
    sigma_q = sigma_p * ratio
    nu_p = np.array([p[0] for p in KL_NU_PAIRS])
    nu_q = np.array([p[1] for p in KL_NU_PAIRS])
    return mu_p, sigma_p, nu_p, mu_q, sigma_q, nu_q


@pytest.fixture(scope="module")
def kl_grid() -> dict[str, np.ndarray]:
    mu_p, sigma_p, nu_p, mu_q, sigma_q, nu_q = _kl_grid()
    ref = np.empty_like(mu_p)
    for i, j in np.ndindex(*mu_p.shape):
        ref[i, j] = kl_quad_ref(
            mu_p[i, j], sigma_p[i, j], nu_p[i], mu_q[i, j], sigma_q[i, j], nu_q[i]
        )
    return {
        "mu_p": mu_p,
        "sigma_p": sigma_p,
        "nu_p": nu_p,
        "mu_q": mu_q,
        "sigma_q": sigma_q,
        "nu_q": nu_q,
        "ref": ref,
    }


def test_kl_reference_is_itself_accurate(kl_grid: dict[str, np.ndarray]) -> None:
    """The reference's logpdf is scipy's, and two different quadratures agree to ~1e-8."""
    for nu, x in itertools.product((2.1, 3.0, 1e4, 1e6), (-40.0, -1.0, 0.0, 0.3, 7.0)):
        lp = _t_logpdf_factory(0.2, 1.7, nu)
        assert lp(x) == pytest.approx(float(stats.t.logpdf(x, nu, 0.2, 1.7)), rel=1e-12)
        assert lp(x) == pytest.approx(t_logpdf(x, 0.2, 1.7, nu), rel=1e-9)
    g = kl_grid
    worst = 0.0
    for i, j in itertools.product(range(g["ref"].shape[0]), range(0, g["ref"].shape[1], 3)):
        alt = kl_quad_ref_x(
            g["mu_p"][i, j], g["sigma_p"][i, j], g["nu_p"][i],
            g["mu_q"][i, j], g["sigma_q"][i, j], g["nu_q"][i],
        )  # fmt: skip
        ref = g["ref"][i, j]
        if ref > 1e-12:
            worst = max(worst, abs(alt - ref) / ref)
        else:
            assert abs(alt - ref) < 1e-13
    assert worst < 1e-7, f"reference quadratures disagree by {worst:.2e}"


@pytest.mark.parametrize(
    "args",
    [
        (-3.0, 0.01, 1e4, -3.0, 0.01, 1e6),
        (0.0, 1.0, 2.1, 1e-3, 1.0, 2.1),
        (0.0, 1.0, 2.1, 5.0, 0.1, 2.1),
        (0.0, 1.0, 3.0, -5.0, 10.0, 2.1),
        (0.0, 1.0, 1e6, 0.0, 1.0 + 1e-3, 1e6),
    ],
)
def test_kl_reference_against_mpmath(args: tuple[float, ...]) -> None:
    """Arbiter for the hardest cases: 30-digit tanh-sinh quadrature of the textbook formula."""
    mpm = pytest.importorskip("mpmath")
    with mpm.workdps(30):
        mpp, sp, nup, mq, sq, nuq = (mpm.mpf(a) for a in args)

        def logt(x, m, s, n):
            z = (x - m) / s
            return (
                mpm.loggamma((n + 1) / 2) - mpm.loggamma(n / 2) - mpm.log(n * mpm.pi) / 2
                - mpm.log(s) - (n + 1) / 2 * mpm.log1p(z * z / n)
            )  # fmt: skip

        a = sp * mpm.sqrt(nup)

        def f(th):
            x = mpp + a * mpm.tan(th)
            lpx = logt(x, mpp, sp, nup)
            return mpm.exp(lpx) * a / mpm.cos(th) ** 2 * (lpx - logt(x, mq, sq, nuq))

        pts = {mpm.mpf(0), -mpm.pi / 2, mpm.pi / 2}
        pts.update(mpm.atan(k * sp / a) for k in (-10, -3, -1, 1, 3, 10))
        pts.update(mpm.atan((mq + k * sq - mpp) / a) for k in (-3, -1, 0, 1, 3))
        exact = float(mpm.quad(f, sorted(pts)))
    assert kl_quad_ref(*args) == pytest.approx(exact, rel=1e-9)


def test_kl_whole_grid_in_one_call(kl_grid: dict[str, np.ndarray]) -> None:
    """All rows (nu pairs) and columns in one [B, N] call: shapes, dtype, KL >= 0, indexing."""
    g = kl_grid
    out = student_t_kl(
        t64(g["mu_p"]), t64(g["sigma_p"]), t64(g["nu_p"]),
        t64(g["mu_q"]), t64(g["sigma_q"]), t64(g["nu_q"]),
    )  # fmt: skip
    assert out.shape == g["ref"].shape
    assert out.dtype == F64
    assert (out >= 0).all()
    # rows are independent of each other: the row-by-row calls below must agree with this one
    for i in range(out.shape[0]):
        row = student_t_kl(
            t64(g["mu_p"][i : i + 1]), t64(g["sigma_p"][i : i + 1]), t64(g["nu_p"][i : i + 1]),
            t64(g["mu_q"][i : i + 1]), t64(g["sigma_q"][i : i + 1]), t64(g["nu_q"][i : i + 1]),
        )  # fmt: skip
        torch.testing.assert_close(out[i : i + 1], row, rtol=1e-13, atol=1e-16)


@pytest.mark.parametrize(
    "row", range(len(KL_NU_PAIRS)), ids=[f"nu_p={a:g},nu_q={b:g}" for a, b in KL_NU_PAIRS]
)
def test_kl_against_scipy_quad(kl_grid: dict[str, np.ndarray], row: int) -> None:
    """Relative error <= 1e-3 where KL > 1e-8, absolute <= 1e-10 elsewhere (one nu pair)."""
    g = {k: (v[row : row + 1]) for k, v in kl_grid.items()}
    kl = student_t_kl(
        t64(g["mu_p"]), t64(g["sigma_p"]), t64(g["nu_p"]),
        t64(g["mu_q"]), t64(g["sigma_q"]), t64(g["nu_q"]),
    )[0].numpy()  # fmt: skip
    ref = g["ref"][0]
    big = ref > 1e-8
    rel = np.abs(kl - ref)[big] / ref[big]
    worst = float(rel.max())
    j = int(np.flatnonzero(big)[rel.argmax()])
    where = (
        f"nu_p={g['nu_p'][0]:g}, nu_q={g['nu_q'][0]:g}, "
        f"shift={(g['mu_q'][0, j] - g['mu_p'][0, j]) / g['sigma_p'][0, j]:.3g} sigma_p, "
        f"ratio={g['sigma_q'][0, j] / g['sigma_p'][0, j]:.4g}: kl={kl[j]!r} ref={ref[j]!r}"
    )
    print(f"student_t_kl worst relative error vs scipy quad: {worst:.3e} at {where}")
    assert worst <= 1e-3, f"worst relative error {worst:.3e} at {where}"
    small_err = np.abs(kl - ref)[~big]
    assert small_err.size == 0 or small_err.max() <= 1e-10, f"abs error {small_err.max():.2e}"
    assert (kl >= 0).all()


@pytest.mark.parametrize("nodes", [2, 3, 7, 96])
def test_kl_folded_nodes_equal_the_full_rule(nodes: int) -> None:
    """The kernel sums each node pair +-z as one logarithm; the same Gauss-Legendre rule
    written out here over every angle, with scipy's logpdf, gives the same KL (odd counts
    have a centre node of their own)."""
    theta, w = np.polynomial.legendre.leggauss(nodes)
    theta, w = theta * math.pi / 2, w * math.pi / 2
    cases = [(0.0, 1.0, 3.0, 0.4, 1.7, 9.0), (-2.0, 0.3, 2.2, 1.0, 0.03, 2.5)]
    for mp, sp, nup, mq, sq, nuq in cases:
        x = mp + sp * np.tan(theta)
        lp = stats.t.logpdf(x, nup, mp, sp)
        full = float(
            np.sum(w * sp / np.cos(theta) ** 2 * np.exp(lp) * (lp - stats.t.logpdf(x, nuq, mq, sq)))
        )
        kl = student_t_kl(
            t64([[mp]]), t64([[sp]]), t64([nup]), t64([[mq]]), t64([[sq]]), t64([nuq]), nodes=nodes
        )
        assert kl.item() == pytest.approx(max(full, 0.0), rel=1e-10, abs=1e-14)


def test_kl_takes_a_numpy_integer_node_count_and_refuses_other_types() -> None:
    args = (t64([[0.0]]), t64([[1.0]]), t64([3.0]), t64([[0.4]]), t64([[1.7]]), t64([9.0]))
    assert student_t_kl(*args, nodes=np.int64(7)).item() == student_t_kl(*args, nodes=7).item()
    for bad in (7.0, True, "7", np.float64(7.0), np.int64(1)):
        with pytest.raises(ValueError, match=r"nodes must be an integer >= 2"):
            student_t_kl(*args, nodes=bad)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "case",
    [
        (0.0, 1.0, 3.0, 0.0, 1e-7, 3.0),  # q 1e7 times sharper
        (0.0, 1.0, 1e6, 0.0, 1e-7, 3.0),
        (0.0, 1.0, 3.0, 1e10, 1.0, 3.0),  # a shift of 1e10 scales
        (0.0, 0.1, 2.5, 1e9, 0.1, 2.5),
    ],
)
def test_kl_float32_far_apart_equals_float64(case: tuple[float, ...]) -> None:
    """Distributions so far apart that the folded node pairs overflow float32 (the product of
    the pair's two terms): the float32 result is still the float64 one."""
    mp, sp, nup, mq, sq, nuq = case
    args = ([[mp]], [[sp]], [nup], [[mq]], [[sq]], [nuq])
    kl32 = student_t_kl(*(torch.tensor(a, dtype=torch.float32) for a in args))
    kl64 = student_t_kl(*(t64(a) for a in args))
    assert kl32.dtype == torch.float32
    assert kl32.item() == pytest.approx(kl64.item(), rel=1e-5)


@pytest.mark.parametrize("nu_p", [10.0, 30.0, 100.0, 300.0, 999.0])
def test_kl_float32_of_near_identical_large_nu_is_within_its_documented_error(nu_p) -> None:
    """The float32 normalisers' lgamma values (~1e3 near nu = 1000) cancelled to ~1e-4 in the
    KL's difference of two normalisers; the docstring promises ~7e-6 at most."""
    g = torch.Generator().manual_seed(0)
    n = 64
    nu_q = nu_p * (1 + torch.rand(n, generator=g, dtype=torch.float64) * 1e-3)
    mu, sigma = torch.zeros(n, 1, dtype=torch.float64), torch.ones(n, 1, dtype=torch.float64)
    nu_p_ = torch.full((n,), nu_p, dtype=torch.float64)
    kl64 = student_t_kl(mu, sigma, nu_p_, mu, sigma, nu_q)
    kl32 = student_t_kl(*(x.float() for x in (mu, sigma, nu_p_, mu, sigma, nu_q)))
    assert (kl32.double() - kl64).abs().max().item() < 7e-6


@pytest.mark.parametrize("nu", [2.1, 2.5, 3.0, 7.0, 100.0, 1e4, 1e6])
def test_kl_of_identical_distributions_is_zero(nu: float) -> None:
    mu = t64([[-1e3, -1.0, 0.0, 0.5, 1e3]])
    sigma = t64([[1e-4, 0.3, 1.0, 7.0, 1e4]])
    out = student_t_kl(mu, sigma, t64([nu]), mu, sigma, t64([nu]))
    assert out.shape == (1, 5)
    assert out.abs().max().item() <= 1e-12
    assert (out >= 0).all()


def test_kl_nonnegative_random() -> None:
    g = torch.Generator().manual_seed(3)
    b, n = 6, 40
    mu_p = torch.randn(b, n, generator=g, dtype=F64)
    sigma_p = torch.exp(torch.randn(b, n, generator=g, dtype=F64))
    nu_p = 2 + torch.exp(torch.randn(b, generator=g, dtype=F64) * 3)
    # mixture of near-identical and distinct q's
    eps = torch.where(torch.rand(b, n, generator=g) < 0.5, 1e-6, 1.0).to(F64)
    mu_q = mu_p + eps * torch.randn(b, n, generator=g, dtype=F64)
    sigma_q = sigma_p * torch.exp(eps * torch.randn(b, n, generator=g, dtype=F64))
    nu_q = nu_p * (1 + 1e-3 * torch.rand(b, generator=g, dtype=F64))
    out = student_t_kl(mu_p, sigma_p, nu_p, mu_q, sigma_q, nu_q)
    assert torch.isfinite(out).all()
    assert (out >= 0).all()


def test_kl_gaussian_limit() -> None:
    shifts = (0.0, 1e-3, 0.5, -1.0, 2.0)
    ratios = (1 + 1e-3, 0.5, 0.8, 2.0, 10.0)
    combos = [*itertools.product(shifts, ratios), (0.3, 1.0), (1e-3, 1.0)]
    sp = 0.7
    mu_p = t64([[1.0] * len(combos)])
    sigma_p = t64([[sp] * len(combos)])
    mu_q = t64([[1.0 + s * sp for s, _ in combos]])
    sigma_q = t64([[r * sp for _, r in combos]])
    nu = t64([1e6])
    out = student_t_kl(mu_p, sigma_p, nu, mu_q, sigma_q, nu)[0].tolist()
    for k, (s, r) in enumerate(combos):
        expected = gaussian_kl(1.0, sp, 1.0 + s * sp, r * sp)
        assert out[k] == pytest.approx(expected, rel=1e-3), (s, r)


def test_kl_affine_invariance_and_asymmetry() -> None:
    base = [t64([[0.0]]), t64([[1.0]]), t64([3.0]), t64([[1.5]]), t64([[0.4]]), t64([2.5])]
    ref = student_t_kl(*base).item()
    for loc, scale in ((1e3, 1e-3), (-7.0, 1e3), (0.5, 1.0)):
        moved = [
            loc + scale * base[0], scale * base[1], base[2],
            loc + scale * base[3], scale * base[4], base[5],
        ]  # fmt: skip
        assert student_t_kl(*moved).item() == pytest.approx(ref, rel=1e-6)
    back = student_t_kl(base[3], base[4], base[5], base[0], base[1], base[2]).item()
    exact_fwd = kl_quad_ref(0.0, 1.0, 3.0, 1.5, 0.4, 2.5)
    exact_back = kl_quad_ref(1.5, 0.4, 2.5, 0.0, 1.0, 3.0)
    assert ref == pytest.approx(exact_fwd, rel=1e-3)
    assert back == pytest.approx(exact_back, rel=1e-3)
    assert abs(exact_fwd - exact_back) > 0.1  # KL is not symmetric; arguments are not swapped


def test_exploration_bonus_hand_values_three_steps() -> None:
    # alpha1 = 0.5, alpha2 = 0.9.  Trial 0: rho = 2, 30, 0.5; trial 1: rho = 0, 12, 12.
    #   step 1: beta = (0.2, 0.0)       bonus = (0.5*2/1, 0)             = (1.0, 0.0)
    #   step 2: beta = (3.18, 1.2)      bonus = (0.5*30/3.18, 0.5*12/1.2) = (4.71698..., 5.0)
    #   step 3: beta = (2.912, 2.28)    bonus = (0.25/2.912, 6/2.28)
    rhos = [(2.0, 0.0), (30.0, 12.0), (0.5, 12.0)]
    betas = [(0.2, 0.0), (3.18, 1.2), (2.912, 2.28)]
    bonuses = [(1.0, 0.0), (15 / 3.18, 5.0), (0.25 / 2.912, 6 / 2.28)]
    beta = t64([0.0, 0.0])
    for rho, beta_exp, bonus_exp in zip(rhos, betas, bonuses, strict=True):
        bonus, beta = exploration_bonus(t64(rho), beta, 0.5, 0.9)
        assert bonus.shape == (2,)
        assert beta.shape == (2,)
        assert bonus.dtype == F64
        torch.testing.assert_close(beta, t64(beta_exp), rtol=1e-14, atol=1e-15)
        torch.testing.assert_close(bonus, t64(bonus_exp), rtol=1e-14, atol=1e-15)
    assert bonuses[1][0] == pytest.approx(4.716981132075472, rel=1e-15)


def test_exploration_bonus_limits() -> None:
    rho = t64([0.5, 4.0])
    beta_prev = t64([10.0, 0.0])
    bonus, beta = exploration_bonus(rho, beta_prev, 2.0, 1.0)  # alpha2 = 1: beta frozen
    torch.testing.assert_close(beta, beta_prev)
    torch.testing.assert_close(bonus, t64([2.0 / 10 * 0.5, 2.0 * 4.0]))
    bonus, beta = exploration_bonus(rho, beta_prev, 2.0, 0.0)  # alpha2 = 0: beta = rho
    torch.testing.assert_close(beta, rho)
    torch.testing.assert_close(bonus, t64([1.0, 2.0]))


# --------------------------------------------------------------------------------------------
# iii) windowed online correlation
# --------------------------------------------------------------------------------------------


def _run_recursion(xs: torch.Tensor, t_max: int, per_trial_n: bool = False):
    """xs [T, B, N] -> (m, C) after T steps of correlation_update, starting from 0."""
    _, b, n_out = xs.shape
    m = torch.zeros(b, n_out, dtype=xs.dtype)
    c = torch.zeros(b, n_out, n_out, dtype=xs.dtype)
    for t in range(1, xs.shape[0] + 1):
        n = min(t, t_max)
        n_arg = torch.full((b,), n, dtype=torch.int64) if per_trial_n else n
        m, c = correlation_update(m, c, xs[t - 1], n_arg)
    return m, c


def _correlated_sequence(t_len: int, b: int, n_out: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    mix = torch.randn(b, n_out, n_out, generator=g, dtype=F64)
    z = torch.randn(t_len, b, n_out, generator=g, dtype=F64)
    return torch.einsum("bjk,tbk->tbj", mix, z) + 3.0


@pytest.mark.parametrize("t_len", [2, 3, 17, 100])
@pytest.mark.parametrize("per_trial_n", [False, True])
def test_correlation_matches_numpy_within_window(t_len: int, per_trial_n: bool) -> None:
    t_max = 100
    xs = _correlated_sequence(t_len, 3, 4, seed=t_len)
    m, c = _run_recursion(xs, t_max, per_trial_n)
    zeta = correlation(c)
    assert zeta.shape == (3, 4, 4)
    for b in range(3):
        seq = xs[:, b].numpy()
        np.testing.assert_allclose(m[b].numpy(), seq.mean(0), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(
            c[b].numpy(), np.cov(seq, rowvar=False, bias=True), rtol=1e-10, atol=1e-12
        )
        np.testing.assert_allclose(
            zeta[b].numpy(), np.corrcoef(seq, rowvar=False), rtol=1e-10, atol=1e-12
        )


@pytest.mark.parametrize("t_max", [1, 3, 10])
def test_correlation_beyond_window_matches_loop_reference(t_max: int) -> None:
    xs = _correlated_sequence(60, 2, 3, seed=11)
    xs[30:, :, 1] *= -1  # the relation changes sign: the window must forget
    m, c = _run_recursion(xs, t_max)
    zeta = correlation(c)
    for b in range(2):
        m_ref, c_ref = windowed_cov_ref(xs[:, b].numpy(), t_max)
        np.testing.assert_allclose(m[b].numpy(), m_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(c[b].numpy(), c_ref, rtol=1e-10, atol=1e-12)
        if t_max > 1:
            np.testing.assert_allclose(
                zeta[b].numpy(), corr_from_cov_ref(c_ref), rtol=1e-9, atol=1e-12
            )
    if t_max == 1:  # window of one: m = x, C = 0, zeta = identity
        torch.testing.assert_close(m, xs[-1])
        assert c.abs().max().item() == 0.0
        torch.testing.assert_close(zeta, torch.eye(3, dtype=F64).expand(2, 3, 3))


def test_correlation_hand_values_single_step() -> None:
    # t = 1 then t = 2 with n = t: x1 = (1, 2), x2 = (3, -2).
    # t=1: d_old = (1, 2), m = (1, 2), C = outer((1,2), (0,0)) = 0.
    # t=2: d_old = (2, -4), m = (2, 0), x - m = (1, -2), C = (outer((2,-4),(1,-2)) - 0)/2
    #      = [[1, -2], [-2, 4]]  -> zeta_01 = -2 / sqrt(1*4) = -1.
    m = torch.zeros(1, 2, dtype=F64)
    c = torch.zeros(1, 2, 2, dtype=F64)
    m, c = correlation_update(m, c, t64([[1.0, 2.0]]), 1)
    torch.testing.assert_close(m, t64([[1.0, 2.0]]))
    assert c.abs().max().item() == 0.0
    m, c = correlation_update(m, c, t64([[3.0, -2.0]]), 2)
    torch.testing.assert_close(m, t64([[2.0, 0.0]]))
    torch.testing.assert_close(c, t64([[[1.0, -2.0], [-2.0, 4.0]]]))
    torch.testing.assert_close(correlation(c), t64([[[1.0, -1.0], [-1.0, 1.0]]]))
    # past the window: n = 2 at t = 3 with x3 = (0, 0): d_old = (-2, 0), m = (1, 0),
    # x - m = (-1, 0); C = C + (outer((-2,0),(-1,0)) - C)/2 = [[1.5, -1], [-1, 2]]
    m, c = correlation_update(m, c, t64([[0.0, 0.0]]), 2)
    torch.testing.assert_close(m, t64([[1.0, 0.0]]))
    torch.testing.assert_close(c, t64([[[1.5, -1.0], [-1.0, 2.0]]]))
    zeta = correlation(c)
    assert zeta[0, 0, 1].item() == pytest.approx(-1 / math.sqrt(3.0), rel=1e-14)


def test_correlation_of_float32_variances_whose_product_overflows() -> None:
    """var_i var_j overflowed float32 beyond ~1.8e19: the ratio read 0, not 0.5."""
    C = torch.tensor([[[1e20, 0.5e20], [0.5e20, 1e20]]], dtype=torch.float32)
    torch.testing.assert_close(correlation(C)[0, 0, 1], torch.tensor(0.5))


def test_identical_float32_series_correlate_at_exactly_one() -> None:
    """Teammates' identical predictions: cov = var_i = var_j = v, and v / sqrt(v v) is 1 bit
    for bit (sqrt(v) sqrt(v) rounds away from v for about half the v)."""
    v = torch.rand(1000, generator=torch.Generator().manual_seed(0)) * 10 + 1e-3
    for sign in (1.0, -1.0):  # a teammate, an opponent
        C = torch.stack([torch.stack([v, sign * v], -1), torch.stack([sign * v, v], -1)], -2)
        assert bool((correlation(C)[:, 0, 1] == sign).all())


def test_correlation_of_given_covariances() -> None:
    c = t64(
        [
            [[4.0, -3.0], [-3.0, 9.0]],  # -0.5
            [[4.0, 7.0], [7.0, 9.0]],  # 7/6: not a covariance, clipped to 1
            [[0.0, 0.0], [0.0, 2.0]],  # zero variance: 0 off the diagonal
            [[1e-300, 0.0], [0.0, 0.0]],
        ]
    )
    zeta = correlation(c)
    expected = t64(
        [
            [[1.0, -0.5], [-0.5, 1.0]],
            [[1.0, 1.0], [1.0, 1.0]],
            [[1.0, 0.0], [0.0, 1.0]],
            [[1.0, 0.0], [0.0, 1.0]],
        ]
    )
    torch.testing.assert_close(zeta, expected, rtol=1e-15, atol=0.0)


def test_correlation_constant_and_anticorrelated_targets() -> None:
    g = torch.Generator().manual_seed(5)
    t_len, t_max = 40, 25
    own = torch.randn(t_len, 1, generator=g, dtype=F64)
    xs = torch.cat(
        [
            own,
            torch.full_like(own, 0.1),  # constant target
            -3.0 * own + 2.0,  # anti-correlated
            2.0 * own - 1.0,  # correlated
            own + 0.5 * torch.randn(t_len, 1, generator=g, dtype=F64),
        ],
        dim=1,
    ).unsqueeze(1)
    _, c = _run_recursion(xs, t_max)
    zeta = correlation(c)[0]
    diag = torch.diagonal(zeta)
    assert (diag == 1.0).all()  # exactly 1, the constant target included
    assert (zeta[1, [0, 2, 3, 4]] == 0.0).all()
    assert (zeta[[0, 2, 3, 4], 1] == 0.0).all()
    assert zeta[0, 2].item() == pytest.approx(-1.0, abs=1e-12)
    assert zeta[0, 3].item() == pytest.approx(1.0, abs=1e-12)
    assert zeta[2, 3].item() == pytest.approx(-1.0, abs=1e-12)
    assert 0.5 < zeta[0, 4].item() < 1.0
    assert zeta.abs().max().item() <= 1.0
    torch.testing.assert_close(zeta, zeta.T, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("scale", [1e-2, 1e3])
def test_correlation_is_scale_invariant(scale: float) -> None:
    xs = _correlated_sequence(30, 2, 3, seed=2)
    _, c1 = _run_recursion(xs, 10)
    _, c2 = _run_recursion(xs * scale, 10)
    torch.testing.assert_close(correlation(c2), correlation(c1), rtol=1e-9, atol=1e-11)


def test_correlation_update_mixed_window_counts() -> None:
    """n as a [B] tensor lets trials sit at different lifetimes; equal to per-trial int calls."""
    g = torch.Generator().manual_seed(8)
    m = torch.randn(3, 4, generator=g, dtype=F64)
    c0 = torch.randn(3, 4, 4, generator=g, dtype=F64)
    c = c0 @ c0.transpose(-1, -2)
    x = torch.randn(3, 4, generator=g, dtype=F64)
    ns = [1, 7, 100]
    m_b, c_b = correlation_update(m, c, x, torch.tensor(ns))
    for b, n in enumerate(ns):
        m_1, c_1 = correlation_update(m[b : b + 1], c[b : b + 1], x[b : b + 1], n)
        torch.testing.assert_close(m_b[b : b + 1], m_1, rtol=1e-15, atol=0.0)
        torch.testing.assert_close(c_b[b : b + 1], c_1, rtol=1e-15, atol=0.0)


# --------------------------------------------------------------------------------------------
# iv) random-effects (DerSimonian-Laird) utility
# --------------------------------------------------------------------------------------------


def test_utility_hand_value_heterogeneous() -> None:
    # nu = 4 -> v = 2 sigma^2; sigma^2 = (1/2, 1, 2) -> v = (1, 2, 4), w = (1, 1/2, 1/4).
    # zeta = (1, 1, -1), mu = (0, 3, -10) -> y = (0, 3, 10).
    # y_fe = (0 + 3/2 + 10/4) / (7/4) = 16/7; Q = (16/7)^2 + (1/2)(5/7)^2 + (1/4)(54/7)^2
    #      = (256 + 25/2 + 729)/49 = 1995/98; c = 7/4 - (21/16)/(7/4) = 1; tau2 = Q - 2 = 1799/98.
    y = [Fraction(0), Fraction(3), Fraction(10)]
    v = [Fraction(1), Fraction(2), Fraction(4)]
    u_exact, tau2_exact = dl_exact(y, v)
    assert tau2_exact == Fraction(1799, 98)
    w_star = [1 / (vj + tau2_exact) for vj in v]
    assert u_exact == sum(a * b for a, b in zip(w_star, y, strict=True)) / sum(w_star)
    out = random_effects_utility(
        t64([[0.0, 3.0, -10.0]]),
        t64([[math.sqrt(0.5), 1.0, math.sqrt(2.0)]]),
        t64([4.0]),
        t64([[1.0, 1.0, -1.0]]),
    )
    assert out.shape == (1,)
    assert out.dtype == F64
    assert out.item() == pytest.approx(float(u_exact), rel=1e-13)
    # by hand: w* = 1/(1 + 18.357), 1/(2 + 18.357), 1/(4 + 18.357)
    #          u = (3/20.357 + 10/22.357) / (1/19.357 + 1/20.357 + 1/22.357) = 4.0866
    assert float(u_exact) == pytest.approx(4.0866, abs=1e-4)
    # the fixed-effect mean would be 16/7 = 2.286: pooling with tau2 > 0 moves towards 10
    assert out.item() > 16 / 7 + 1


def _utility_case(seed: int, b: int, n: int, spread: float):
    g = torch.Generator().manual_seed(seed)
    mu = torch.randn(b, n, generator=g, dtype=F64) * spread
    sigma = 0.2 + torch.rand(b, n, generator=g, dtype=F64)
    nu = 2.2 + torch.rand(b, generator=g, dtype=F64) * 10
    zeta = 2 * torch.rand(b, n, generator=g, dtype=F64) - 1
    zeta[:, 0] = 1.0
    return mu, sigma, nu, zeta


@pytest.mark.parametrize(
    ("spread", "heterogeneous"), [(10.0, True), (0.01, False)], ids=["tau2>0", "tau2=0"]
)
def test_utility_against_loop_and_statsmodels(spread: float, heterogeneous: bool) -> None:
    mu, sigma, nu, zeta = _utility_case(seed=int(spread * 100), b=6, n=5, spread=spread)
    out = random_effects_utility(mu, sigma, nu, zeta)
    assert out.shape == (6,)
    for b in range(6):
        nu_b = nu[b].item()
        v = [s * s * nu_b / (nu_b - 2) for s in sigma[b].tolist()]
        y = [z * m for z, m in zip(zeta[b].tolist(), mu[b].tolist(), strict=True)]
        u_ref, tau2_ref = dl_ref(y, v)
        assert (tau2_ref > 0) == heterogeneous
        assert out[b].item() == pytest.approx(u_ref, rel=1e-12, abs=1e-14)
        with np.errstate(invalid="ignore"):  # sqrt of a negative tau2-based variance
            res = combine_effects(np.array(y), np.array(v), method_re="dl")
        if heterogeneous:
            assert res.tau2 == pytest.approx(tau2_ref, rel=1e-12)
            assert out[b].item() == pytest.approx(res.mean_effect_re, rel=1e-12)
        else:
            # statsmodels' "dl" does not truncate tau2 at 0 (combine_effects computes
            # tau2 = (q - df) / c as is); truncated, DL reduces to the fixed-effect mean.
            assert res.tau2 < 0
            assert out[b].item() == pytest.approx(res.mean_effect_fe, rel=1e-12, abs=1e-14)


def test_utility_single_agent_returns_its_prediction() -> None:
    mu = t64([[2.5], [-1e3], [0.0]])
    sigma = t64([[0.1], [10.0], [1.0]])
    nu = t64([2.5, 50.0, 3.0])
    zeta = t64([[1.0], [-0.5], [1.0]])
    out = random_effects_utility(mu, sigma, nu, zeta)
    torch.testing.assert_close(out, t64([2.5, 500.0, 0.0]), rtol=1e-15, atol=0.0)


def test_utility_all_equal_predictions_return_that_value() -> None:
    mu = t64([[1.25] * 4, [-3.0] * 4])
    sigma = t64([[0.5, 1.0, 2.0, 4.0], [1.0] * 4])
    out = random_effects_utility(mu, sigma, t64([3.0, 30.0]), torch.ones(2, 4, dtype=F64))
    torch.testing.assert_close(out, t64([1.25, -3.0]), rtol=1e-15, atol=1e-15)


def test_utility_zero_interest_and_bounds() -> None:
    mu, sigma, nu, zeta = _utility_case(seed=4, b=20, n=6, spread=5.0)
    out = random_effects_utility(mu, sigma, nu, zeta)
    y = zeta * mu
    assert (out >= y.min(-1).values - 1e-12).all()
    assert (out <= y.max(-1).values + 1e-12).all()
    # an agent with zero interest contributes y = 0 wherever its prediction is
    zeta0 = zeta.clone()
    zeta0[:, 1] = 0.0
    mu2 = mu.clone()
    mu2[:, 1] = 1e6
    torch.testing.assert_close(
        random_effects_utility(mu, sigma, nu, zeta0), random_effects_utility(mu2, sigma, nu, zeta0)
    )


# --------------------------------------------------------------------------------------------
# batching: a batch of B = 7 equals seven B = 1 calls stacked
# --------------------------------------------------------------------------------------------


def _batch_inputs(seed: int = 21, b: int = 7, n: int = 4) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    sigma = torch.exp(torch.randn(b, n, generator=g, dtype=F64))
    return {
        "r": torch.randn(b, n, generator=g, dtype=F64) * 2,
        "mu": torch.randn(b, n, generator=g, dtype=F64),
        "sigma": sigma,
        "nu": 2.1 + torch.exp(torch.randn(b, generator=g, dtype=F64) * 2),
        "mask": torch.rand(b, n, generator=g) < 0.7,
        "mu_q": torch.randn(b, n, generator=g, dtype=F64),
        "sigma_q": sigma * torch.exp(0.3 * torch.randn(b, n, generator=g, dtype=F64)),
        "nu_q": 2.1 + torch.exp(torch.randn(b, generator=g, dtype=F64) * 2),
        "zeta": 2 * torch.rand(b, n, generator=g, dtype=F64) - 1,
        "rho": torch.rand(b, generator=g, dtype=F64) * 5,
        "beta_prev": torch.rand(b, generator=g, dtype=F64) * 3,
        "m": torch.randn(b, n, generator=g, dtype=F64),
        "C": (lambda a: a @ a.transpose(-1, -2))(torch.randn(b, n, n, generator=g, dtype=F64)),
        "n": torch.tensor([1, 2, 5, 9, 100, 3, 3]),
    }


BATCH_CALLS = {
    "nll": lambda d: student_t_nll(d["r"], d["mu"], d["sigma"], d["nu"], d["mask"]),
    "nll_grad": lambda d: tuple(
        student_t_nll_grad(d["r"], d["mu"], d["sigma"], d["nu"], d["mask"])
    ),
    "kl": lambda d: student_t_kl(d["mu"], d["sigma"], d["nu"], d["mu_q"], d["sigma_q"], d["nu_q"]),
    "bonus": lambda d: exploration_bonus(d["rho"], d["beta_prev"], 0.5, 0.9),
    "corr_update": lambda d: correlation_update(d["m"], d["C"], d["mu"], d["n"]),
    "correlation": lambda d: correlation(d["C"]),
    "utility": lambda d: random_effects_utility(d["mu"], d["sigma"], d["nu"], d["zeta"]),
}


@pytest.mark.parametrize("name", list(BATCH_CALLS))
def test_batch_equals_stacked_single_trials(name: str) -> None:
    d = _batch_inputs()
    call = BATCH_CALLS[name]
    full = call(d)
    full = full if isinstance(full, tuple) else (full,)
    singles = []
    for b in range(7):
        one = call({k: v[b : b + 1] for k, v in d.items()})
        singles.append(one if isinstance(one, tuple) else (one,))
    for k, part in enumerate(full):
        stacked = torch.cat([s[k] for s in singles])
        assert part.shape == stacked.shape
        assert part.dtype == F64
        torch.testing.assert_close(part, stacked, rtol=1e-13, atol=1e-15)


# --------------------------------------------------------------------------------------------
# bad input: ValueError naming the argument
# --------------------------------------------------------------------------------------------


def _bad_cases() -> list[tuple[str, object, str]]:
    b, n = 2, 3
    r = torch.zeros(b, n, dtype=F64)
    mu = torch.zeros(b, n, dtype=F64)
    sig = torch.ones(b, n, dtype=F64)
    nu = torch.full((b,), 4.0, dtype=F64)
    z = torch.ones(b, n, dtype=F64)
    wide = torch.ones(b, n + 1, dtype=F64)
    cov0 = torch.zeros(b, n, n, dtype=F64)  # a window's co-moment, before any step

    def put(x: torch.Tensor, value: float) -> torch.Tensor:
        y = x.clone()
        y[1, -1] = value
        return y

    nll = student_t_nll
    kl = student_t_kl
    util = random_effects_utility
    cases: list[tuple[str, object, str]] = [
        ("nll sigma wide", lambda: nll(r, mu, wide, nu), r"\b(sigma|mu)\b"),
        ("nll r wide", lambda: nll(wide, mu, sig, nu), r"\b(r|mu)\b"),
        ("nll nu long", lambda: nll(r, mu, sig, torch.full((b + 1,), 4.0)), r"\bnu\b"),
        ("nll mask wide", lambda: nll(r, mu, sig, nu, wide > 0), r"\bmask\b"),
        ("nll nu=2", lambda: nll(r, mu, sig, put(nu[:, None], 2.0)[:, 0]), r"\bnu\b"),
        ("nll nu<2", lambda: nll(r, mu, sig, t64([4.0, 1.5])), r"\bnu\b"),
        ("nll sigma=0", lambda: nll(r, mu, put(sig, 0.0), nu), r"\bsigma\b"),
        ("nll sigma<0", lambda: nll(r, mu, put(sig, -1.0), nu), r"\bsigma\b"),
        ("nll r nan", lambda: nll(put(r, math.nan), mu, sig, nu), r"\br\b"),
        ("nll r inf", lambda: nll(put(r, math.inf), mu, sig, nu), r"\br\b"),
        ("nll mu nan", lambda: nll(r, put(mu, math.nan), sig, nu), r"\bmu\b"),
        ("nll mu -inf", lambda: nll(r, put(mu, -math.inf), sig, nu), r"\bmu\b"),
        ("nll_grad nu<2", lambda: student_t_nll_grad(r, mu, sig, t64([4.0, 1.5])), r"\bnu\b"),
        ("nll_grad r nan", lambda: student_t_nll_grad(put(r, math.nan), mu, sig, nu), r"\br\b"),
        ("kl nodes=1", lambda: kl(mu, sig, nu, mu, sig, nu, nodes=1), r"\bnodes\b"),
        ("kl sigma_p wide", lambda: kl(mu, wide, nu, mu, sig, nu), r"\b(sigma_p|mu_p)\b"),
        ("kl sigma_q wide", lambda: kl(mu, sig, nu, mu, wide, nu), r"\b(sigma_q|mu_q)\b"),
        ("kl mu_q wide", lambda: kl(mu, sig, nu, wide, wide, nu), r"\b(mu_q|mu_p)\b"),
        ("kl nu_q long", lambda: kl(mu, sig, nu, mu, sig, t64([3.0] * 3)), r"\bnu_q\b"),
        ("kl nu_p<=2", lambda: kl(mu, sig, t64([2.0, 3.0]), mu, sig, nu), r"\bnu_p\b"),
        ("kl nu_q<=2", lambda: kl(mu, sig, nu, mu, sig, t64([3.0, 0.5])), r"\bnu_q\b"),
        ("kl sigma_p<=0", lambda: kl(mu, put(sig, 0.0), nu, mu, sig, nu), r"\bsigma_p\b"),
        ("kl sigma_q<=0", lambda: kl(mu, sig, nu, mu, put(sig, -2.0), nu), r"\bsigma_q\b"),
        ("kl mu_p nan", lambda: kl(put(mu, math.nan), sig, nu, mu, sig, nu), r"\bmu_p\b"),
        ("kl mu_q inf", lambda: kl(mu, sig, nu, put(mu, math.inf), sig, nu), r"\bmu_q\b"),
        ("util sigma wide", lambda: util(mu, wide, nu, z), r"\b(sigma|mu)\b"),
        ("util zeta wide", lambda: util(mu, sig, nu, wide), r"\b(zeta|mu)\b"),
        ("util nu<=2", lambda: util(mu, sig, t64([2.0, 2.0]), z), r"\bnu\b"),
        ("util sigma<=0", lambda: util(mu, put(sig, 0.0), nu, z), r"\bsigma\b"),
        ("util mu nan", lambda: util(put(mu, math.nan), sig, nu, z), r"\bmu\b"),
        ("util mu inf", lambda: util(put(mu, math.inf), sig, nu, z), r"\bmu\b"),
        (
            "bonus beta_prev long",
            lambda: exploration_bonus(t64([1.0, 2.0]), t64([0.0] * 3), 0.5, 0.9),
            r"\b(beta_prev|rho)\b",
        ),
        (
            "bonus rho nan",
            lambda: exploration_bonus(t64([1.0, math.nan]), t64([0.0, 0.0]), 0.5, 0.9),
            r"\brho\b",
        ),
        (
            "corr_update C wrong",
            lambda: correlation_update(mu, torch.zeros(b, n, n + 1, dtype=F64), mu, 1),
            r"\bC\b",
        ),
        (
            "corr_update m wide",
            lambda: correlation_update(wide, cov0, mu, 1),
            r"\b(m|x)\b",
        ),
        (
            "corr_update x nan",
            lambda: correlation_update(mu, cov0, put(mu, math.nan), 1),
            r"\bx\b",
        ),
        (
            "corr_update n long",
            lambda: correlation_update(mu, cov0, mu, torch.ones(b + 1)),
            r"\bn\b",
        ),
        (
            "corr_update n=0",
            lambda: correlation_update(mu, cov0, mu, 0),
            r"\bn\b",
        ),
        ("correlation not square", lambda: correlation(torch.zeros(b, n, n + 1)), r"\bC\b"),
        (
            "corr_update m nan",
            lambda: correlation_update(put(mu, math.nan), cov0, mu, 1),
            r"\bm must be finite",
        ),
        (
            "corr_update C inf",
            lambda: correlation_update(mu, torch.full((b, n, n), math.inf, dtype=F64), mu, 1),
            r"\bC must be finite",
        ),
        (
            "bonus alpha1 inf",
            lambda: exploration_bonus(t64([0.0, 1.0]), t64([0.0, 0.0]), math.inf, 0.5),
            r"\balpha1 must be finite",
        ),
        ("util zeta > 1", lambda: util(mu, sig, nu, put(z, 5.0)), r"\bzeta\b.*\[-1, 1\]"),
        ("util zeta < -1", lambda: util(mu, sig, nu, put(z, -1.5)), r"\bzeta\b.*\[-1, 1\]"),
        (
            "nll mask float",
            lambda: nll(r, mu, sig, nu, torch.ones_like(r)),
            r"\bmask must be a bool",
        ),
        ("tau2 v 1-d", lambda: random_effects_tau2(sig[0], mu[0]), r"\bv must have shape \[B, N\]"),
        ("tau2 y wide", lambda: random_effects_tau2(sig, wide), r"\by must have shape"),
        (
            "tau2 v=0",
            lambda: random_effects_tau2(put(sig, 0.0), mu),
            r"\bv \(variances\) must be > 0",
        ),
        (
            "tau2 v<0",
            lambda: random_effects_tau2(put(sig, -1.0), mu),
            r"\bv \(variances\) must be > 0",
        ),
        ("tau2 y nan", lambda: random_effects_tau2(sig, put(mu, math.nan)), r"\by must be finite"),
        ("tau2 v inf", lambda: random_effects_tau2(put(sig, math.inf), mu), r"\bv must be finite"),
        (
            "kl integer mu",
            lambda: kl(mu.long(), sig, nu, mu, sig, nu),
            r"\bmu_p must be a floating-point tensor, got torch.int64",
        ),
        ("nll integer nu", lambda: nll(r, mu, sig, nu.int()), r"\bnu must be a floating-point"),
        (
            "util no agents",
            lambda: util(mu[:, :0], sig[:, :0], nu, z[:, :0]),
            r"\bmu must hold at least one agent's prediction \(N >= 1\)",
        ),
        (
            "corr_update n=inf",
            lambda: correlation_update(mu, cov0, mu, math.inf),
            r"\bn\b.*must be finite and >= 1",
        ),
        # Finite, valid inputs beyond what float32 holds: an error, never a silent NaN or inf.
        (
            "util sigma beyond float32",
            lambda: util(t32([[1.0, 2.0]]), t32([[1e-20, 1.0]]), t32([5.0]), t32([[1.0, 1.0]])),
            r"random_effects_utility overflowed torch.float32.*\bsigma\b",
        ),
        (
            "kl scale ratio beyond float64",
            lambda: kl(
                t64([[0.0]]), t64([[1e300]]), t64([5.0]), t64([[0.0]]), t64([[1e-300]]), t64([5.0])
            ),
            r"student_t_kl overflowed torch.float64.*scale ratio.*rescale them$",
        ),
        (
            "bonus alpha1 beyond float32",
            lambda: exploration_bonus(t32([0.0]), t32([0.0]), 1e39, 0.9),
            r"exploration_bonus overflowed torch.float32.*\balpha1\b",
        ),
        (
            "corr_update beyond float32",
            lambda: correlation_update(
                t32([[-3e38, 0.0]]), torch.zeros(1, 2, 2), t32([[3e38, 1.0]]), 1
            ),
            r"correlation_update overflowed torch.float32",
        ),
        (
            "nll grad sigma denormal",
            lambda: student_t_nll_grad(
                t32([[1.0, 0.0]]), torch.zeros(1, 2), t32([[1e-45, 1.0]]), t32([5.0])
            ),
            r"student_t_nll_grad overflowed torch.float32.*\bsigma\b",
        ),
        # Arguments of the wrong kind, named.
        (
            "nll r a list",
            lambda: nll([[0.0]], mu[:1, :1], sig[:1, :1], nu[:1]),
            r"\br must be a torch.Tensor, got list",
        ),
        (
            "nll devices differ",
            lambda: nll(r.to("meta"), mu, sig, nu),
            r"\bmu must be on r's device meta, got cpu",
        ),
        (
            "bonus alpha1 a string",
            lambda: exploration_bonus(t64([0.1]), t64([0.0]), "a", 0.9),
            r"\balpha1 must be a number",
        ),
        (
            "bonus alpha2 a tensor",
            lambda: exploration_bonus(t64([0.1]), t64([0.0]), 0.5, t64([0.9])),
            r"\balpha2 must be a number",
        ),
        (
            "bonus integer rho",
            lambda: exploration_bonus(torch.tensor([1]), t64([0.0]), 0.5, 0.9),
            r"\brho must be a floating-point",
        ),
        (
            "bonus beta_prev < 0",
            lambda: exploration_bonus(t64([1.0]), t64([-1.0]), 0.5, 0.9),
            r"\bbeta_prev must be >= 0",
        ),
        *(
            (
                f"corr_update n={value!r}",
                lambda value=value: correlation_update(mu, cov0, mu, value),
                r"\bn\b.*an int or \[B\]",
            )
            for value in (1.5, True, "3", 10**400)
        ),
        *(
            (
                f"corr_update n tensor {value}",
                lambda value=value: correlation_update(
                    mu, cov0, mu, torch.full((b,), value, dtype=F64)
                ),
                r"\bn\b.*a whole number up to 2\*\*53",
            )
            for value in (1.5, 2.0**60)
        ),
        (
            "tau2 y beyond float32",
            lambda: random_effects_tau2(t32([[1.0, 1.0]]), t32([[3e38, -3e38]])),
            r"random_effects_tau2 overflowed torch.float32.*y near its largest",
        ),
        (
            "bonus rho beyond float32",
            lambda: exploration_bonus(t32([3e38]), t32([0.0]), 10.0, 1.0),
            r"exploration_bonus overflowed torch.float32.*\brho\b",
        ),
        (
            "corr_update n a bool tensor",
            lambda: correlation_update(mu, cov0, mu, torch.ones(b, dtype=torch.bool)),
            r"\bn\b.*got a bool tensor",
        ),
        (
            "correlation eps < 0",
            lambda: correlation(torch.zeros(b, n, n), eps=-1.0),
            r"\beps must be finite and >= 0",
        ),
        (
            "correlation eps a string",
            lambda: correlation(torch.zeros(b, n, n), eps="x"),
            r"\beps must be a number",
        ),
        (
            "tau2 integer v",
            lambda: random_effects_tau2(torch.ones(b, n, dtype=torch.long), mu),
            r"\bv must be a floating-point",
        ),
    ]
    return cases


BAD_CASES = _bad_cases()


@pytest.mark.parametrize(
    ("call", "pattern"), [c[1:] for c in BAD_CASES], ids=[c[0] for c in BAD_CASES]
)
def test_bad_input_raises_value_error_naming_argument(call, pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern):
        call()


@pytest.mark.parametrize("fn", ["nll", "kl_p", "kl_q", "utility"])
def test_infinite_nu_is_rejected_or_finite(fn: str) -> None:
    """nu = inf: raise a ValueError naming nu, or return a finite value; never a silent NaN."""
    mu, sig, inf, four = t64([[0.0, 1.0]]), t64([[1.0, 2.0]]), t64([math.inf]), t64([4.0])
    calls = {
        "nll": (lambda: student_t_nll(mu, mu + 0.5, sig, inf), r"\bnu\b"),
        "kl_p": (lambda: student_t_kl(mu, sig, inf, mu + 0.5, sig, four), r"\bnu_p\b"),
        "kl_q": (lambda: student_t_kl(mu, sig, four, mu + 0.5, sig, inf), r"\bnu_q\b"),
        "utility": (lambda: random_effects_utility(mu, sig, inf, torch.ones_like(mu)), r"\bnu\b"),
    }
    call, pattern = calls[fn]
    try:
        out = call()
    except ValueError as err:
        assert re.search(pattern, str(err)), str(err)
    else:
        assert torch.isfinite(out).all(), f"{fn} with nu = inf returned {out.tolist()}"


# --------------------------------------------------------------------------------------------
# property tests over extreme but legal inputs
# --------------------------------------------------------------------------------------------

SIGMAS = st.floats(-6.0, 6.0).map(lambda e: 10.0**e)  # sigma in [1e-6, 1e6]
NUS = st.floats(-6.0, math.log10(1e6 - 2)).map(lambda e: 2.0 + 10.0**e)  # nu in [2+1e-6, 1e6]
REWARDS = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False, allow_subnormal=False)
PROPS = settings(max_examples=50, deadline=None)


@st.composite
def predictions(draw, b: int | None = None, n: int | None = None) -> tuple[torch.Tensor, ...]:
    """(mu, sigma, nu) for B = 1..3 trials of N = 1..4 outputs; sometimes all mu equal."""
    b = b if b is not None else draw(st.integers(1, 3))
    n = n if n is not None else draw(st.integers(1, 4))
    if draw(st.booleans()):
        mu = [[draw(REWARDS)] * n for _ in range(b)]
    else:
        mu = [[draw(REWARDS) for _ in range(n)] for _ in range(b)]
    sigma = [[draw(SIGMAS) for _ in range(n)] for _ in range(b)]
    nu = [draw(NUS) for _ in range(b)]
    return t64(mu), t64(sigma), t64(nu)


@PROPS
@given(pred=predictions(), data=st.data())
def test_property_nll_finite(pred, data) -> None:
    mu, sigma, nu = pred
    r = t64([[data.draw(REWARDS) for _ in range(mu.shape[1])] for _ in range(mu.shape[0])])
    mask = torch.tensor(
        [[data.draw(st.booleans()) for _ in range(mu.shape[1])] for _ in range(mu.shape[0])]
    )
    out = student_t_nll(r, mu, sigma, nu, mask)
    assert out.shape == (mu.shape[0],)
    assert torch.isfinite(out).all()
    assert torch.isfinite(student_t_nll(r, mu, sigma, nu)).all()


@PROPS
@given(pred=predictions(), data=st.data())
def test_property_kl_finite_nonnegative(pred, data) -> None:
    mu_p, sigma_p, nu_p = pred
    b, n = mu_p.shape
    mu_q, sigma_q, nu_q = data.draw(predictions(b=b, n=n))
    out = student_t_kl(mu_p, sigma_p, nu_p, mu_q, sigma_q, nu_q)
    assert out.shape == (b, n)
    assert torch.isfinite(out).all()
    assert (out >= 0).all()
    same = student_t_kl(mu_p, sigma_p, nu_p, mu_p, sigma_p, nu_p)
    assert same.abs().max().item() <= 1e-12


@PROPS
@given(
    rhos=st.lists(st.floats(0.0, 1e6), min_size=1, max_size=5),
    alpha1=st.floats(0.0, 10.0),
    alpha2=st.floats(0.0, 1.0),
)
def test_property_bonus_finite_and_bounded(rhos, alpha1, alpha2) -> None:
    beta = torch.zeros(1, dtype=F64)
    for rho in rhos:
        bonus, beta = exploration_bonus(t64([rho]), beta, alpha1, alpha2)
        assert torch.isfinite(bonus).all()
        assert torch.isfinite(beta).all()
        assert 0.0 <= bonus.item() <= alpha1 * rho * (1 + 1e-12)


@PROPS
@given(
    seq=st.integers(1, 4).flatmap(
        lambda n: st.lists(st.lists(REWARDS, min_size=n, max_size=n), min_size=1, max_size=12)
    ),
    t_max=st.integers(1, 6),
    constant=st.booleans(),
)
def test_property_correlation_bounded(seq, t_max, constant) -> None:
    xs = t64(seq)
    if constant:
        xs = xs[:1].expand_as(xs).clone()
    _, c = _run_recursion(xs.unsqueeze(1), t_max)
    assert torch.isfinite(c).all()
    zeta = correlation(c)
    assert torch.isfinite(zeta).all()
    assert zeta.abs().max().item() <= 1.0
    assert (torch.diagonal(zeta, dim1=-2, dim2=-1) == 1.0).all()
    if constant:
        assert (zeta == torch.eye(xs.shape[1], dtype=F64)).all()


@PROPS
@given(pred=predictions(), data=st.data())
def test_property_utility_between_min_and_max(pred, data) -> None:
    mu, sigma, nu = pred
    zeta = t64([[data.draw(st.floats(-1.0, 1.0)) for _ in range(mu.shape[1])] for _ in mu])
    out = random_effects_utility(mu, sigma, nu, zeta)
    assert out.shape == (mu.shape[0],)
    assert torch.isfinite(out).all()
    y = zeta * mu
    lo, hi = y.min(-1).values, y.max(-1).values
    tol = 1e-9 * torch.maximum(lo.abs(), hi.abs()) + 1e-300
    assert (out >= lo - tol).all()
    assert (out <= hi + tol).all()
    if mu.shape[1] == 1:  # atol: w y / w loses digits only where w y underflows
        torch.testing.assert_close(out, y[:, 0], rtol=1e-14, atol=1e-290)
