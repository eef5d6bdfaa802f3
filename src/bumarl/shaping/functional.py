"""The equations of the reward-shaping algorithm as pure, batched torch functions.

Dissertation §2.4 (Alg. 1 lines 14-19), implemented as fixed by SPEC §1 and §5. Every tensor
carries a leading trial dimension ``B``; ``N`` is the number of agents whose rewards are
predicted. The functions check their inputs (shapes, ranges, finiteness) and raise
``ValueError`` naming the argument; they never return a silent NaN.

>>> import torch
>>> mu = torch.tensor([[1.0, -1.0]]); sigma = torch.ones(1, 2); nu = torch.tensor([5.0])
>>> random_effects_utility(mu, sigma, nu, zeta=torch.tensor([[1.0, -1.0]]))
tensor([1.])
"""

from __future__ import annotations

import math
from functools import cache
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from bumarl.checks import all_finite, check_floating, check_number, check_tensors, is_int

# Gauss-Legendre nodes on the angle of z = tan(theta); see student_t_kl.
KL_QUADRATURE_NODES = 96


def _checked_result(function: str, why: str, *results: Tensor) -> None:
    """Raise ValueError if a result of finite, valid inputs is not finite: the dtype overflowed
    (``why`` names the inputs that can make it), rather than return a silent NaN or inf."""
    for t in results:
        if not all_finite(t):
            remedy = "rescale them" if t.dtype == torch.float64 else "pass float64, or rescale"
            raise ValueError(
                f"{function} overflowed {t.dtype} on these finite inputs ({why}): {remedy}"
            )


def _check_finite(name: str, x: Tensor) -> None:
    if not all_finite(x):
        raise ValueError(f"{name} must be finite; got NaN or inf")


def _check_shape(name: str, x: Tensor, shape: tuple[int, ...]) -> None:
    if tuple(x.shape) != shape:
        raise ValueError(f"{name} must have shape {list(shape)}, got {list(x.shape)}")


def _check_mu_sigma_nu(mu: Tensor, sigma: Tensor, nu: Tensor, suffix: str = "") -> None:
    check_floating(**{"mu" + suffix: mu, "sigma" + suffix: sigma, "nu" + suffix: nu})
    if mu.dim() != 2:
        raise ValueError(f"mu{suffix} must have shape [B, N], got {list(mu.shape)}")
    _check_shape("sigma" + suffix, sigma, tuple(mu.shape))
    _check_shape("nu" + suffix, nu, (mu.shape[0],))
    _check_finite("mu" + suffix, mu)
    _check_finite("sigma" + suffix, sigma)
    if not bool((sigma > 0).all()):
        raise ValueError(f"sigma{suffix} must be > 0 everywhere")
    if not bool(((nu > 2) & torch.isfinite(nu)).all()):
        raise ValueError(f"nu{suffix} must be finite and > 2 (finite Student-t variance)")


def _t_log_normaliser(nu: Tensor) -> Tensor:
    """log Gamma((nu+1)/2) - log Gamma(nu/2) - 0.5 log(nu pi): log density of t(0|0,1,nu).

    For large nu the difference of two large lgamma values cancels, so the asymptotic series
    ``lgamma(x + 1/2) - lgamma(x) = 0.5 log x - 1/(8x) + 1/(192 x^3) + O(x^-5)`` (x = nu/2) is
    used above nu = 1000, where its truncation error is below 1e-17. Computed in float64
    whatever ``nu``'s type (the values are one per row, ``[B]``): in float32 the two lgamma
    values, ~1e3 near nu = 1000, cancel to an absolute error of ~1e-4, which the KL of
    eq. 2.4 (a difference of two normalisers) carried for every nu_p != nu_q beyond ~30.
    """
    nu64 = nu.double()
    x = nu64 / 2
    exact = torch.lgamma(x + 0.5) - torch.lgamma(x)
    series = 0.5 * torch.log(x) - 1 / (8 * x) + 1 / (192 * x**3)
    diff = torch.where(nu64 > 1000, series, exact)
    return (diff - 0.5 * torch.log(nu64 * math.pi)).to(nu.dtype)


def student_t_nll(
    r: Tensor, mu: Tensor, sigma: Tensor, nu: Tensor, mask: Tensor | None = None
) -> Tensor:
    """Negative log-likelihood of rewards under independent Student-t's (eq. 2.1-2.2, SPEC §1 i).

    Eq. 2.1's multivariate t with diagonal scale is read as N independent univariate t's with
    one shared ``nu`` (SPEC §5 item 4), so that missing rewards are marginalised by dropping
    them: the loss sums ``-log t(r_j | mu_j, sigma_j, nu)`` over the entries where ``mask`` is
    True.

    Args:
        r: communicated rewards ``[B, N]`` (unobserved entries may hold any finite value).
        mu, sigma: location and scale ``[B, N]``; ``sigma > 0``.
        nu: degrees of freedom ``[B]``, ``nu > 2``.
        mask: boolean ``[B, N]``, True where the reward was received; None means all.

    Returns:
        ``[B]`` summed NLL over observed entries (0 for a row with none observed).
    """
    _check_nll_inputs(r, mu, sigma, nu, mask)
    nll = _nll_kernel(r, mu, sigma, nu, mask)
    _checked_result("student_t_nll", "a sigma near the dtype's smallest number", nll)
    return nll


def _check_nll_inputs(
    r: Tensor, mu: Tensor, sigma: Tensor, nu: Tensor, mask: Tensor | None
) -> None:
    check_tensors(r=r, mu=mu, sigma=sigma, nu=nu, mask=mask)
    _check_mu_sigma_nu(mu, sigma, nu)
    _check_shape("r", r, tuple(mu.shape))
    _check_finite("r", r)
    if mask is not None:
        _check_shape("mask", mask, tuple(mu.shape))
        if mask.dtype != torch.bool:
            raise ValueError(f"mask must be a bool tensor (True: received), got {mask.dtype}")


def _log1p_z2_over_nu(log_abs_z: Tensor, z2: Tensor, nu: Tensor, huge: Tensor) -> Tensor:
    """``log1p(z^2 / nu)`` for ``z2 = z^2``; where ``z^2`` overflows (``huge = isinf(z2)``:
    ``|z|`` beyond ~1.8e19 in float32, a finite but huge reward) ``2 log|z| - log nu``, equal
    to rounding there, instead of inf. Elsewhere the plain form, so that results do not change
    by a bit. ``log_abs_z`` is ``log|z|`` where ``huge`` (any finite value elsewhere)."""
    return torch.where(huge, 2.0 * log_abs_z - torch.log(nu), torch.log1p(z2 / nu))


def _half_gap(r: Tensor, mu: Tensor, huge: Tensor) -> Tensor:
    """``(r - mu) / 2`` where ``huge`` (1 elsewhere), which does not overflow where ``r - mu``
    of two values near the dtype's largest would; the other rows' 1 keeps ``log 0`` and
    division by 0 out of a gradient through ``torch.where``."""
    return torch.where(huge, 0.5 * r - 0.5 * mu, 1.0)


def _log_abs_z(half_gap: Tensor, log_sigma: Tensor) -> Tensor:
    """``log|z| = log|r - mu| - log sigma`` from :func:`_half_gap`: finite for finite inputs
    even where ``z`` itself overflows (used where ``huge``; any finite value elsewhere)."""
    return torch.log(half_gap.abs()) + math.log(2.0) - log_sigma


def _nll_terms(
    r: Tensor, mu: Tensor, sigma: Tensor, nu_: Tensor, z2: Tensor, huge: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Per entry, the NLL of eq. 2.2 (unmasked), ``log1p(z^2 / nu)`` and :func:`_half_gap`,
    from ``z2 = z^2`` and ``huge`` (where it overflows); ``nu_`` is ``[B, 1]``. Shared by the
    autograd and the closed-form kernels, which differ in how they form ``z2``."""
    half_gap = _half_gap(r, mu, huge)
    log_sigma = torch.log(sigma)
    log1p = _log1p_z2_over_nu(_log_abs_z(half_gap, log_sigma), z2, nu_, huge)
    nll = -_t_log_normaliser(nu_) + log_sigma + 0.5 * (nu_ + 1) * log1p
    return nll, log1p, half_gap


def _nll_kernel(r: Tensor, mu: Tensor, sigma: Tensor, nu: Tensor, mask: Tensor | None) -> Tensor:
    """:func:`student_t_nll` without the input checks (for callers that checked once)."""
    if mask is not None:
        # A huge unobserved value would overflow z^2 and turn the masked gradient into NaN.
        r = torch.where(mask.bool(), r, mu.detach())
    nu_ = nu.unsqueeze(-1)
    gap = r - mu
    huge = torch.isinf((gap / sigma).square())
    # This NLL is differentiated by autograd, through both branches of each torch.where: each
    # branch is computed from inputs that keep it finite where it is not taken (z = 0 where
    # z^2 overflows, a half gap of 1 elsewhere), as a product 0 * inf in its gradient is NaN.
    z2 = (torch.where(huge, 0.0, gap) / sigma).square()
    nll, _, _ = _nll_terms(r, mu, sigma, nu_, z2, huge)
    if mask is not None:
        nll = torch.where(mask.bool(), nll, torch.zeros_like(nll))
    return nll.sum(-1)


def _t_log_normaliser_grad(nu: Tensor) -> Tensor:
    """d/d nu of :func:`_t_log_normaliser`, with the same switch to the series above 1000,
    and in float64 for the same reason (a difference of two digamma values)."""
    nu64 = nu.double()
    x = nu64 / 2
    exact = 0.5 * (torch.digamma(x + 0.5) - torch.digamma(x))
    series = 0.5 * (0.5 / x + 1 / (8 * x**2) - 1 / (64 * x**4))
    return (torch.where(nu64 > 1000, series, exact) - 0.5 / nu64).to(nu.dtype)


class StudentTNLLGrad(NamedTuple):
    """:func:`student_t_nll_grad`: the summed NLL and its derivatives."""

    nll: Tensor  # [B]
    d_mu: Tensor  # [B, N]
    d_sigma: Tensor  # [B, N]
    d_nu: Tensor  # [B]


def student_t_nll_grad(
    r: Tensor, mu: Tensor, sigma: Tensor, nu: Tensor, mask: Tensor | None = None
) -> StudentTNLLGrad:
    """:func:`student_t_nll` and its gradient in ``(mu, sigma, nu)``, in closed form (eq. 2.2).

    With ``z = (r - mu) / sigma`` and ``w = (nu + 1) / (nu + z^2)``, per observed entry::

        d/d mu    = -w z / sigma
        d/d sigma = (1 - w z^2) / sigma
        d/d nu    = -c'(nu) + 0.5 log1p(z^2 / nu) - 0.5 (nu + 1) z^2 / (nu (nu + z^2))

    where ``c`` is the log normaliser of the standard t (``c'`` via digamma). The streaming
    update of the predictor needs one gradient per step; this costs a handful of elementwise
    operations instead of an autograd pass. Checked against autograd in the tests.

    Args:
        as :func:`student_t_nll`.

    Returns:
        :class:`StudentTNLLGrad`; ``d_nu`` sums over the observed entries (``nu`` is shared).
    """
    _check_nll_inputs(r, mu, sigma, nu, mask)
    out = _nll_grad_kernel(r, mu, sigma, nu, mask)
    _checked_result("student_t_nll_grad", "a sigma near the dtype's smallest number", *out)
    return out


def _nll_grad_kernel(
    r: Tensor, mu: Tensor, sigma: Tensor, nu: Tensor, mask: Tensor | None
) -> StudentTNLLGrad:
    """:func:`student_t_nll_grad` without the input checks."""
    observed = torch.ones_like(mu) if mask is None else mask.to(mu.dtype)
    if mask is not None:
        r = torch.where(mask.bool(), r, mu)
    z = (r - mu) / sigma
    z2 = z.square()
    nu_ = nu.unsqueeze(-1)
    huge = torch.isinf(z2)
    nll, log1p, half_gap = _nll_terms(r, mu, sigma, nu_, z2, huge)  # a closed form: no autograd
    nll = nll * observed
    w = (nu_ + 1) / (nu_ + z2)
    # w z^2 -> nu + 1 as z^2 -> inf, where the product would be 0 * inf = NaN; likewise
    # w z / sigma -> (nu + 1) / (r - mu), taken from the half gap where z^2 (or z) overflows.
    w_z2 = torch.where(huge, nu_ + 1, w * z2)
    inv_sigma = observed / sigma
    d_mu = torch.where(huge, -0.5 * (nu_ + 1) / half_gap * observed, -(w * z) * inv_sigma)
    d_sigma = (1 - w_z2) * inv_sigma
    d_nu = (-_t_log_normaliser_grad(nu_) + 0.5 * log1p - 0.5 * w_z2 / nu_) * observed
    return StudentTNLLGrad(nll.sum(-1), d_mu, d_sigma, d_nu.sum(-1))


@cache
def _angle_quadrature(n: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(n)
    return x * (math.pi / 2), w * (math.pi / 2)


@cache
def _quadrature_tensors(n: int, dtype: torch.dtype, device: str) -> tuple[Tensor, Tensor]:
    """The quadrature folded onto ``z >= 0`` (cached): nodes ``z_j = |tan(theta_j)|`` of the
    ``ceil(n / 2)`` non-negative angles and weights ``w_j (1 + z_j^2)``, the centre node's (odd
    ``n``) halved, so that each ``j`` stands for the node pair ``+-z_j`` (see _kl_kernel)."""
    theta, w = _angle_quadrature(n)
    z = np.tan(theta)
    cw = w * (1 + z * z)
    # Gauss-Legendre nodes come in pairs +-theta of equal weight; keep the upper half.
    upper = np.arange(n // 2, n)
    z, cw = np.abs(z[upper]), cw[upper]
    if n % 2:
        cw[0] /= 2  # theta = 0 is its own pair
    return (
        torch.as_tensor(z, dtype=dtype, device=device),
        torch.as_tensor(cw, dtype=dtype, device=device),
    )


def student_t_kl(
    mu_p: Tensor,
    sigma_p: Tensor,
    nu_p: Tensor,
    mu_q: Tensor,
    sigma_q: Tensor,
    nu_q: Tensor,
    nodes: int = KL_QUADRATURE_NODES,
) -> Tensor:
    """KL(p || q) between univariate Student-t's, per output (eq. 2.4, SPEC §1 ii).

    There is no closed form, so the integral is taken by Gauss-Legendre quadrature in
    ``theta`` with ``x = mu_p + sigma_p * tan(theta)``, ``theta in (-pi/2, pi/2)``: the
    substitution maps the heavy tails of ``p`` onto a finite interval on which the integrand
    ``(1 + z^2) p(z) (log p - log q)`` vanishes at both ends for every ``nu > 2``. The integrand
    is evaluated in the inputs' precision (float64 for the accuracy below; float32 inputs, as in
    the shaper's bonus, have an absolute error of up to ~7e-6, measured over near-identical
    pairs, from the rounding of terms that cancel: a KL below ~1e-4 then has few correct
    digits, and one below ~1e-6 is rounding) and the result is clamped
    at 0 (KL >= 0). Only ``log q`` depends on the output index, so the sum is arranged as
    ``KL = sum_k c_k log p_k - (log Z_q + log(sigma_p / sigma_q)) sum_k c_k
    + (nu_q + 1) / 2 sum_k c_k log1p(zq_k^2 / nu_q)``, ``c_k = w_k (1 + z_k^2) p(z_k)``. The
    nodes come in pairs ``+-z`` of equal ``c`` (p is symmetric about ``mu_p``), so each pair's
    two logarithms of q are one: ``log1p(a) + log1p(b) = log1p(a + b + a b)``. That halves the
    logarithms over the ``[B, N, K]`` nodes, the kernel's main cost (170 against 121 us per
    call for B = 400, N = 4, 96 nodes, compiled, 2 threads). The product ``a b`` overflows
    float32 where ``|zq| > ~1e9 sqrt(nu_q)`` (a shift of 1e9 scales, or a scale ratio of 1e6);
    this function then evaluates the pairs in float64 (the shaper's kernel does not: there such
    a KL means a predictor that diverged, and the shaper says so).

    Accuracy against ``scipy.integrate.quad`` (tests/shaping/test_functional.py), with 96
    nodes, measured over 16 (nu_p, nu_q) pairs from 2.1 to 1e6 x sigma_q / sigma_p in
    [0.1, 10] x mean shifts up to 5 sigma_p, near-identical pairs included: worst relative error
    4.2e-4, for a near-identical heavy-tailed pair (nu_p = 2.3 against nu_q = 2.301, equal mu
    and sigma: a KL of 2e-8 off by 8e-12); 1.4e-4 where the KL exceeds 1e-6 (nu = 2.1, a
    5 sigma_p shift, sigma_q / sigma_p = 0.1); below 5e-8 for equal nu >= 30. It grows for
    sharper q (1.3e-3 at sigma_q / sigma_p = 0.01).

    Args:
        mu_p, sigma_p: ``[B, N]``; nu_p: ``[B]`` (the distribution under which we integrate).
        mu_q, sigma_q: ``[B, N]``; nu_q: ``[B]``.
        nodes: Gauss-Legendre nodes, >= 2 (the accuracy above is that of the default 96).

    Returns:
        ``[B, N]`` KL divergences, in the dtype of ``mu_p``.
    """
    check_tensors(mu_p=mu_p, sigma_p=sigma_p, nu_p=nu_p, mu_q=mu_q, sigma_q=sigma_q, nu_q=nu_q)
    _check_mu_sigma_nu(mu_p, sigma_p, nu_p, "_p")
    _check_mu_sigma_nu(mu_q, sigma_q, nu_q, "_q")
    _check_shape("mu_q", mu_q, tuple(mu_p.shape))
    if not is_int(nodes) or nodes < 2:
        raise ValueError(f"nodes must be an integer >= 2, got {nodes!r}")
    dt = torch.float64 if mu_p.dtype == torch.float64 else torch.float32
    quadrature = kl_quadrature(nodes, dt, mu_p.device)
    kl = _kl_kernel(mu_p, sigma_p, nu_p, mu_q, sigma_q, nu_q, quadrature)
    if all_finite(kl):
        return kl
    if dt == torch.float32:  # the folded pairs overflowed float32
        m_p, s_p, n_p, m_q, s_q, n_q = (
            t.double() for t in (mu_p, sigma_p, nu_p, mu_q, sigma_q, nu_q)
        )
        wide = kl_quadrature(nodes, torch.float64, mu_p.device)
        kl = _kl_kernel(m_p, s_p, n_p, m_q, s_q, n_q, wide).to(kl.dtype)
    _checked_result(
        "student_t_kl", "a scale ratio or a mean shift near the dtype's largest number", kl
    )
    return kl


def kl_quadrature(
    nodes: int, dtype: torch.dtype, device: str | torch.device = "cpu"
) -> tuple[Tensor, Tensor]:
    """The nodes ``z_j >= 0`` and weights ``w_j (1 + z_j^2)`` of :func:`student_t_kl` (cached),
    folded: ``ceil(nodes / 2)`` of them, each standing for the pair ``+-z_j``."""
    return _quadrature_tensors(nodes, dtype, str(torch.device(device)))


def _kl_kernel(
    mu_p: Tensor,
    sigma_p: Tensor,
    nu_p: Tensor,
    mu_q: Tensor,
    sigma_q: Tensor,
    nu_q: Tensor,
    quadrature: tuple[Tensor, Tensor],
) -> Tensor:
    """:func:`student_t_kl` without the input checks, on :func:`kl_quadrature`'s nodes (whose
    dtype is the one the integrand is evaluated in)."""
    z, cw = quadrature  # the non-negative half: each node stands for the pair +-z
    dt = z.dtype
    nup = nu_p.to(dt)[:, None]  # [B, 1]
    nuq = nu_q.to(dt)[:, None, None]  # [B, 1, 1]
    log_pz = _t_log_normaliser(nup) - 0.5 * (nup + 1) * torch.log1p(z.square() / nup)  # [B, K/2]
    c = torch.exp(log_pz) * cw  # [B, K/2]; twice its sum is ~1 (p's density integrates to 1)
    ratio = (sigma_p / sigma_q).to(dt)
    shift = ((mu_p - mu_q) / sigma_q).to(dt)
    # q at x = mu_p +- sigma_p z, standardised under q: zq = shift +- ratio z, and the pair's
    # log1p(zq+^2 / nu_q) + log1p(zq-^2 / nu_q) as one log1p, over [B, N, K/2].
    rz = ratio.unsqueeze(-1) * z
    a = (shift.unsqueeze(-1) + rz).square_().div_(nuq)
    b = (shift.unsqueeze(-1) - rz).square_().div_(nuq)
    pair = torch.addcmul(a + b, a, b).log1p_()
    # An elementwise product and a row sum (not a batched matrix product, whose rounding may
    # depend on the batch size): a row's KL must not depend on the other rows.
    tail = pair.mul_(c.unsqueeze(1)).sum(-1)  # [B, N]
    c_sum = 2 * c.sum(-1, keepdim=True)
    kl = (
        2 * (c * log_pz).sum(-1, keepdim=True)
        - (_t_log_normaliser(nuq.squeeze(-1)) + torch.log(ratio)) * c_sum
        + 0.5 * (nuq.squeeze(-1) + 1) * tail
    )
    return kl.clamp_min(0.0).to(mu_p.dtype)


def exploration_bonus(
    rho: Tensor, beta_prev: Tensor, alpha1: float, alpha2: float
) -> tuple[Tensor, Tensor]:
    """Scaled exploration bonus (eq. 2.3-2.5, SPEC §1 ii), from the KL ``rho`` of eq. 2.4.

    ``beta_t = alpha2 * beta_{t-1} + (1 - alpha2) * rho_t`` and
    ``rho_bar_t = alpha1 / max(1, beta_t) * rho_t``: the moving average ``beta`` damps the
    bonus while the predictor is still changing fast.

    Args:
        rho: KL of the predictor's latest update at the current input, ``[B]``, >= 0 (eq. 2.4).
        beta_prev: the previous moving average ``[B]``, >= 0 (an average of KLs; 0 at first).
        alpha1: scale of the bonus (>= 0). alpha2: moving-average weight in [0, 1].

    Returns:
        ``(bonus [B], beta [B])``.
    """
    check_tensors(rho=rho, beta_prev=beta_prev)
    check_floating(rho=rho, beta_prev=beta_prev)
    if rho.dim() != 1:
        raise ValueError(f"rho must have shape [B], got {list(rho.shape)}")
    _check_shape("beta_prev", beta_prev, tuple(rho.shape))
    _check_finite("rho", rho)
    _check_finite("beta_prev", beta_prev)
    if bool((rho < 0).any()):
        raise ValueError("rho must be >= 0 (a KL divergence)")
    if bool((beta_prev < 0).any()):
        raise ValueError("beta_prev must be >= 0 (a moving average of KL divergences)")
    check_number("alpha1", alpha1, 0.0)
    check_number("alpha2", alpha2, 0.0, 1.0)
    bonus, beta = _bonus_kernel(rho, beta_prev, alpha1, alpha2)
    _checked_result(
        "exploration_bonus", "alpha1, rho or beta_prev near the dtype's largest number", bonus, beta
    )
    return bonus, beta


def _bonus_kernel(
    rho: Tensor, beta_prev: Tensor, alpha1: float, alpha2: float
) -> tuple[Tensor, Tensor]:
    """:func:`exploration_bonus` without the input checks."""
    beta = alpha2 * beta_prev + (1 - alpha2) * rho
    bonus = alpha1 / beta.clamp_min(1.0) * rho
    return bonus, beta


def correlation_update(m: Tensor, C: Tensor, x: Tensor, n: int | Tensor) -> tuple[Tensor, Tensor]:
    """One step of the windowed online covariance of the predicted rewards (eq. 2.6, SPEC §1 iii).

    Welford's recursion with the count capped at ``n = min(t, t_max)``, so that old states are
    forgotten at rate ``1/t_max`` once the window is full::

        d_old = x - m;  m += d_old / n;  C += (outer(d_old, x - m) - C) / n

    Eq. 2.6 as printed keeps only variances and divides by a product of variances; this is the
    sign-preserving covariance that the Pearson correlation of :func:`correlation` needs
    (SPEC §5 item 1). While ``t <= t_max`` it is exactly the population covariance of the
    ``x`` seen so far.

    Args:
        m: running mean ``[B, N]``. C: running covariance ``[B, N, N]``.
        x: this step's predicted means ``mu(x_t)`` ``[B, N]``.
        n: the window count ``min(t, t_max) >= 1``, an int or ``[B]``.

    Returns:
        The updated ``(m, C)``.
    """
    check_tensors(m=m, C=C, x=x, n=n if isinstance(n, Tensor) else None)
    check_floating(m=m, C=C, x=x)
    if x.dim() != 2:
        raise ValueError(f"x must have shape [B, N], got {list(x.shape)}")
    b, k = x.shape
    _check_shape("m", m, (b, k))
    _check_shape("C", C, (b, k, k))
    _check_finite("x", x)
    _check_finite("m", m)
    _check_finite("C", C)
    window = (
        "n (the window count min(t, t_max)) must be finite and >= 1, a whole number up to "
        "2**53, an int or [B]"
    )
    if isinstance(n, Tensor):
        kind = "bool" if n.dtype == torch.bool else "complex" if n.is_complex() else None
        if kind is not None:
            raise ValueError(f"{window} tensor, got a {kind} tensor")
        if n.dim() == 1:
            _check_shape("n", n, (b,))
        elif n.dim() != 0:
            raise ValueError(f"n must be an int or have shape [B], got {list(n.shape)}")
        wide = n.double()  # exact for every count below 2**53
        if not bool(((wide >= 1) & (wide <= 2**53) & (wide == wide.round())).all()):
            raise ValueError(window)
        n_t = n.to(dtype=x.dtype)
    elif is_int(n) and 1 <= n <= 2**53:  # beyond 2**53 a float64 count is no longer exact
        n_t = torch.tensor(float(n), dtype=x.dtype, device=x.device)
    else:
        raise ValueError(f"{window}; got {repr(n)[:40]}")
    m_new, C_new = _correlation_update_kernel(m, C, x, n_t)
    _checked_result("correlation_update", "x - m near the dtype's largest number", m_new, C_new)
    return m_new, C_new


def _correlation_update_kernel(m: Tensor, C: Tensor, x: Tensor, n: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`correlation_update` without the input checks; ``n`` a 0-d or ``[B]`` tensor."""
    n_t = n.reshape(-1, 1) if n.dim() == 1 else n
    d_old = x - m
    m_new = m + d_old / n_t
    outer = d_old.unsqueeze(-1) * (x - m_new).unsqueeze(-2)
    C_new = C + (outer - C) / n_t.unsqueeze(-1)
    return m_new, C_new


def correlation(C: Tensor, eps: float = 1e-12) -> Tensor:
    """Pearson correlation ``zeta_jk = C_jk / sqrt(C_jj C_kk)``: the interests of eq. 2.6 (SPEC
    §1 iii, with the covariance of :func:`correlation_update`; SPEC §5 item 1).

    Entries whose variance is ``<= eps`` get 0 (no evidence of a relation); the result is
    clipped to [-1, 1] against rounding and the diagonal is exactly 1.

    Args:
        C: covariance ``[B, N, N]``.

    Returns:
        zeta ``[B, N, N]``; row ``i`` holds agent ``i``'s interests when ``C`` was computed by
        the observer from its own predictions.
    """
    check_tensors(C=C)
    check_floating(C=C)
    if C.dim() != 3 or C.shape[-1] != C.shape[-2]:
        raise ValueError(f"C must have shape [B, N, N], got {list(C.shape)}")
    _check_finite("C", C)
    check_number("eps", eps, 0.0)
    return _correlation_kernel(C, eps)


def _correlation_kernel(C: Tensor, eps: float = 1e-12) -> Tensor:
    """:func:`correlation` without the input checks."""
    var = torch.diagonal(C, dim1=-2, dim2=-1).clamp_min(0.0)
    ok = var > eps
    # The product var_i var_j in float64: in float32 it overflows beyond ~1.8e19, and
    # sqrt(var_i) sqrt(var_j) would round sqrt(v)^2 away from v, so that identical series (an
    # agent and its teammate) no longer correlate at exactly 1; a float32 v's square is exact
    # in float64.
    wide = var.double()
    denom = torch.sqrt(wide.unsqueeze(-1) * wide.unsqueeze(-2)).to(var.dtype)
    valid = ok.unsqueeze(-1) & ok.unsqueeze(-2)
    zeta = torch.where(valid, C / torch.where(valid, denom, torch.ones_like(denom)), 0.0)
    zeta = zeta.clamp(-1.0, 1.0)
    eye = torch.eye(C.shape[-1], dtype=torch.bool, device=C.device)
    return torch.where(eye, torch.ones_like(zeta), zeta)


def random_effects_tau2(v: Tensor, y: Tensor) -> Tensor:
    """DerSimonian-Laird between-agent variance ``tau2 [B]`` of values ``y`` with variances ``v``.

    ``tau2 = max(0, (Q - (N - 1)) / (sum(w) - sum(w^2) / sum(w)))`` with ``w = 1 / v`` and
    ``Q = sum(w (y - y_fe)^2)`` around the fixed-effect mean (eq. 2.8 as corrected in SPEC §5
    item 3). The denominator is formed as ``sum_j w_j sum_{k != j} w_k / sum(w)`` to avoid
    cancellation when one weight dominates; it is 0 for ``N = 1``, where ``tau2 = 0``.

    Args:
        v: variances ``[B, N]``, finite and > 0. y: values ``[B, N]``, finite.
    """
    check_tensors(v=v, y=y)
    check_floating(v=v, y=y)
    if v.dim() != 2:
        raise ValueError(f"v must have shape [B, N], got {list(v.shape)}")
    _check_shape("y", y, tuple(v.shape))
    _check_finite("v", v)
    _check_finite("y", y)
    if not bool((v > 0).all()):
        raise ValueError("v (variances) must be > 0 everywhere")
    tau2 = _tau2_kernel(v, y)
    _checked_result(
        "random_effects_tau2", "v near the dtype's smallest number or y near its largest", tau2
    )
    return tau2


def _tau2_kernel(v: Tensor, y: Tensor) -> Tensor:
    """:func:`random_effects_tau2` without the input checks."""
    n_agents = y.shape[-1]
    w = 1.0 / v
    s1 = w.sum(-1)
    y_fe = (w * y).sum(-1) / s1
    q = (w * (y - y_fe.unsqueeze(-1)).square()).sum(-1)
    off = 1.0 - torch.eye(n_agents, dtype=w.dtype, device=w.device)
    c = (w * (w @ off)).sum(-1) / s1
    safe_c = torch.where(c > 0, c, torch.ones_like(c))
    return torch.where(c > 0, ((q - (n_agents - 1)) / safe_c).clamp_min(0.0), torch.zeros_like(c))


def random_effects_utility(mu: Tensor, sigma: Tensor, nu: Tensor, zeta: Tensor) -> Tensor:
    """Random-effects pooling of the interest-weighted predicted rewards (eq. 2.8, SPEC §1 iv).

    DerSimonian-Laird: with ``v_j = sigma_j^2 nu / (nu - 2)`` (the Student-t variance),
    ``w_j = 1 / v_j`` and ``y_j = zeta_j mu_j``::

        y_fe = sum(w y) / sum(w);  Q = sum(w (y - y_fe)^2)
        tau2 = max(0, (Q - (N - 1)) / (sum(w) - sum(w^2) / sum(w)))
        u    = sum(w* y) / sum(w*),  w* = 1 / (v + tau2)

    The printed eq. 2.8 centres ``Q`` on the unweighted mean and does not truncate; this is the
    standard estimator (SPEC §5 item 3), :func:`random_effects_tau2`. The exploration bonus is
    added by the caller.

    Args:
        mu, sigma: predicted reward locations and scales ``[B, N]``. nu: ``[B]``, > 2.
        zeta: the observer's interests in each agent ``[B, N]``, in [-1, 1].

    Returns:
        The utility without bonus ``[B]``; it lies between ``min(y)`` and ``max(y)``.
    """
    check_tensors(mu=mu, sigma=sigma, nu=nu, zeta=zeta)
    _check_mu_sigma_nu(mu, sigma, nu)
    check_floating(zeta=zeta)
    if mu.shape[1] == 0:
        raise ValueError("mu must hold at least one agent's prediction (N >= 1), got N = 0")
    _check_shape("zeta", zeta, tuple(mu.shape))
    _check_finite("zeta", zeta)
    if bool((zeta.abs() > 1).any()):
        raise ValueError("zeta (interests, correlations) must lie in [-1, 1]")
    utility = _utility_kernel(mu, sigma, nu, zeta)
    _checked_result(
        "random_effects_utility",
        "a sigma near the dtype's smallest or largest number, or a mu near its largest",
        utility,
    )
    return utility


def _utility_kernel(mu: Tensor, sigma: Tensor, nu: Tensor, zeta: Tensor) -> Tensor:
    """:func:`random_effects_utility` without the input checks."""
    v = sigma.square() * (nu / (nu - 2)).unsqueeze(-1)
    y = zeta * mu
    tau2 = _tau2_kernel(v, y)
    w_star = 1.0 / (v + tau2.unsqueeze(-1))
    return (w_star * y).sum(-1) / w_star.sum(-1)
