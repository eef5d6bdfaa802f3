"""Bias-variance losses and meta-objectives of dissertation chapter 3 (SPEC §2).

Pure functions on per-sample losses ``l`` of shape ``[..., n]``: the last dimension is the
batch of samples, every leading dimension is kept (e.g. ``[E, n]`` for a sweep of E models
trained in one vectorised pass). ``alpha`` may be a float or a tensor broadcastable to the
leading shape, so that each model of a sweep has its own trade-off.

- :func:`gaussian_nll`: ``-ln p_m(s' | s, a)`` of a diagonal Gaussian (the term of eq. 3.1).
- :func:`utopia_shift`: ``l_i = NLL_i - u`` with ``u = min_i NLL_i`` detached (eq. 3.6).
- :func:`mean_loss` (eq. 3.5) and :func:`worst_loss` (``L_worst = max_i l_i``, below eq. 3.7).
- :func:`idmo_loss`: ``L_mean + alpha * L_worst`` (eq. 3.7).
- :func:`spmo_loss`: ``max(L_mean, alpha * L_worst) + beta * (L_mean + alpha * L_worst)``
  (eq. 3.8).
- :func:`weighted_meta_objective` (eq. 3.17, on the utopia-shifted statistics) and
  :func:`longterm_meta_objective` (eq. 3.18, the average NLL over validation windows, unshifted;
  the windows' NLLs come from :meth:`bumarl.dynamics.model.GaussianDynamicsModel.rollout_nll`).

``alpha`` is restricted to [0, 1] as in §3.4.3 (from ``alpha = 1`` on, ``alpha * L_worst >=
L_mean`` always, so SPMO's max is always its worst-loss side). Bad inputs raise ``ValueError``
naming the argument, so that a diverged model fails loudly instead of silently training on
NaN: NaN anywhere; an infinity in the NLL's inputs (states, means, log-variances); and ``-inf``
in a loss or meta-objective, which no NLL can be. A loss of ``+inf`` passes: it is an NLL that
overflowed, the worst score a model can have, which the trainer's own checks report with the
settings to change.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from bumarl.checks import check_finite

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)

DIVERGENCE_REMEDY = (
    "lower the learning rate (lr), or make extreme settings (SPMO's beta, k_dof, the "
    "log-variance bounds) moderate"
)
"""What the messages of a diverged dynamics model advise (trainer, twins, experiments)."""


def _reject_nan_or_minus_inf(**tensors: Tensor) -> None:
    """Raise ValueError naming the first argument with a NaN or a ``-inf`` (module docstring)."""
    for name, t in tensors.items():
        if bool((torch.isnan(t) | (t == -math.inf)).any()):
            raise ValueError(f"{name} contains NaN or -inf")


def _check_losses(l: Tensor) -> None:  # noqa: E741 (l: the dissertation's symbol)
    if l.dim() < 1 or l.shape[-1] == 0:
        raise ValueError(
            f"l must have a non-empty last (sample) dimension, got shape {tuple(l.shape)}"
        )
    _reject_nan_or_minus_inf(l=l)


def _check_alpha(alpha: float | Tensor, lead: torch.Size, name: str = "alpha") -> None:
    if isinstance(alpha, Tensor):
        # NaN fails both comparisons, so it is rejected here too.
        if not bool(((alpha >= 0.0) & (alpha <= 1.0)).all()):
            raise ValueError(f"{name} must lie in [0, 1] (no NaN)")
        try:
            shape = torch.broadcast_shapes(alpha.shape, lead)
        except RuntimeError as err:
            raise ValueError(
                f"alpha of shape {tuple(alpha.shape)} does not broadcast to the leading "
                f"shape {tuple(lead)} of l"
            ) from err
        if shape != lead:
            raise ValueError(
                f"alpha of shape {tuple(alpha.shape)} would enlarge the leading shape "
                f"{tuple(lead)} of l"
            )
    elif not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], got {alpha}")


def gaussian_nll(mean: Tensor, log_var: Tensor, target: Tensor) -> Tensor:
    """Per-sample NLL of a diagonal Gaussian, summed over the last (state) dimension.

    ``sum_j 0.5 * (log(2 pi) + log_var_j + (target_j - mean_j)^2 / exp(log_var_j))``, the
    ``-ln p_m(s_{i+1} | s_i, a_i; theta)`` of eq. 3.1 / 3.6. All three inputs have shape
    ``[..., dim]``; the result has shape ``[...]``.
    """
    if not (mean.shape == log_var.shape == target.shape):
        raise ValueError(
            "mean, log_var and target must have the same shape, got "
            f"{tuple(mean.shape)}, {tuple(log_var.shape)}, {tuple(target.shape)}"
        )
    check_finite(mean=mean, log_var=log_var, target=target)
    return gaussian_nll_unchecked(mean, log_var, target)


def gaussian_nll_unchecked(mean: Tensor, log_var: Tensor, target: Tensor) -> Tensor:
    """:func:`gaussian_nll` without its shape and NaN checks (inputs valid by construction)."""
    sq = (target - mean).square() * torch.exp(-log_var)
    return (0.5 * (log_var + sq) + _HALF_LOG_2PI).sum(dim=-1)


def utopia_shift(nll: Tensor) -> Tensor:
    """``l_i = NLL_i - u`` with the utopia point ``u = min_i NLL_i`` over the last dim (eq. 3.6).

    ``u`` is detached: it is a reference point of the scalarisation, not an objective, so no
    gradient flows through the minimising sample's second appearance. ``l >= 0``. A row whose
    every NLL is ``+inf`` (a diverged model) stays ``+inf``, not ``inf - inf = NaN``.
    """
    _check_losses(nll)
    return _utopia_shift_kernel(nll)


def _utopia_shift_kernel(nll: Tensor) -> Tensor:
    """:func:`utopia_shift` without its checks."""
    # A utopia point capped at the largest finite number: an all-inf row stays inf
    # (inf - max), not inf - inf = NaN; a finite one is unchanged.
    utopia = nll.detach().amin(dim=-1, keepdim=True).clamp_max(torch.finfo(nll.dtype).max)
    return nll - utopia


def mean_loss(l: Tensor) -> Tensor:  # noqa: E741
    """``L_mean = (1/N) sum_i l_i`` over the last dimension (eq. 3.5)."""
    _check_losses(l)
    return l.mean(dim=-1)


def worst_loss(l: Tensor) -> Tensor:  # noqa: E741
    """``L_worst = max_i l_i`` over the last dimension (defined below eq. 3.7)."""
    _check_losses(l)
    return l.amax(dim=-1)


def idmo_loss(l: Tensor, alpha: float | Tensor) -> Tensor:  # noqa: E741
    """Inter-data MOO loss ``L_mean + alpha * L_worst`` (eq. 3.7), alpha in [0, 1]."""
    _check_losses(l)
    _check_alpha(alpha, l.shape[:-1])
    return _idmo_kernel(l, alpha)


def _idmo_kernel(l: Tensor, alpha: float | Tensor) -> Tensor:  # noqa: E741
    return l.mean(dim=-1) + alpha * l.amax(dim=-1)


def spmo_loss(l: Tensor, alpha: float | Tensor, beta: float) -> Tensor:  # noqa: E741
    """Statistics-perspective MOO loss (eq. 3.8), alpha in [0, 1], beta >= 0.

    ``max(L_mean, alpha * L_worst) + beta * (L_mean + alpha * L_worst)``: the max picks, per
    batch, whichever of the two statistics is currently dominant, so its gradient flows through
    one of them only; the ``beta`` term is the augmentation of the Tchebycheff scalarisation.
    """
    _check_losses(l)
    _check_alpha(alpha, l.shape[:-1])
    if isinstance(beta, bool) or not isinstance(beta, int | float) or not 0.0 <= beta < math.inf:
        raise ValueError(f"beta must be a finite number >= 0, got {beta!r}")
    return _spmo_kernel(l, alpha, beta)


def _spmo_kernel(l: Tensor, alpha: float | Tensor, beta: float) -> Tensor:  # noqa: E741
    l_mean = l.mean(dim=-1)
    weighted_worst = alpha * l.amax(dim=-1)
    return torch.maximum(l_mean, weighted_worst) + beta * (l_mean + weighted_worst)


def training_loss(
    loss: str, nll: Tensor, alpha: float | Tensor, beta: float
) -> tuple[Tensor, Tensor]:
    """The per-sample NLLs ``[..., n]`` of a minibatch to ``(loss [...], l [..., n])`` without
    checks, for a training loop whose inputs are valid by construction.

    ``loss`` is ``mean``, ``worst``, ``idmo`` or ``spmo`` (alpha, beta as in their functions,
    validated by the caller once); ``l`` is the utopia-shifted ``nll`` (eq. 3.6). The checks of
    the public functions read every tensor back from the device (a synchronisation on a GPU)
    several times a step; the loop checks its epoch statistics for NaN instead.
    """
    l = _utopia_shift_kernel(nll)  # noqa: E741
    if loss == "mean":
        return l.mean(dim=-1), l
    if loss == "worst":
        return l.amax(dim=-1), l
    if loss == "idmo":
        return _idmo_kernel(l, alpha), l
    if loss == "spmo":
        return _spmo_kernel(l, alpha, beta), l
    raise ValueError(f"loss must be mean, worst, idmo or spmo, got {loss!r}")


def check_alpha(alpha: Tensor, rows: int, name: str = "alpha") -> None:
    """Raise ValueError naming ``name`` unless ``alpha`` has shape ``[rows]`` and lies in
    [0, 1] (no NaN)."""
    if tuple(alpha.shape) != (rows,):
        raise ValueError(
            f"{name} must have shape [{rows}] (one alpha per row), got {list(alpha.shape)}"
        )
    _check_alpha(alpha, torch.Size([rows]), name)


def weighted_meta_objective(
    l_mean: float | Tensor, l_worst: float | Tensor, w_wm: float | Tensor
) -> float | Tensor:
    """``(1 - w_wm) * L_mean(D_val) + w_wm * L_worst(D_val)`` (eq. 3.17), w_wm in [0, 1].

    ``l_mean`` and ``l_worst`` are the statistics over the whole validation set (SPEC §2);
    ``w_wm`` may be a tensor broadcasting against them (one weight per model of a sweep).
    """
    in_range = (
        bool(((w_wm >= 0.0) & (w_wm <= 1.0)).all())
        if isinstance(w_wm, Tensor)
        else 0.0 <= w_wm <= 1.0
    )
    if not in_range:
        raise ValueError(f"w_wm must lie in [0, 1], got {w_wm}")
    for name, value in (("l_mean", l_mean), ("l_worst", l_worst)):
        if isinstance(value, Tensor):
            _reject_nan_or_minus_inf(**{name: value})
        elif math.isnan(value) or value == -math.inf:
            raise ValueError(f"{name} is NaN or -inf")
    return _weighted(1.0 - w_wm, l_mean) + _weighted(w_wm, l_worst)


def _weighted(weight: float | Tensor, value: float | Tensor) -> float | Tensor:
    """``weight * value``, 0 where ``weight`` is 0: a statistic that eq. 3.17 weights by 0
    adds nothing even where it is +inf (a diverged model), where ``0 * inf`` would be NaN."""
    if isinstance(weight, Tensor):
        return torch.where(weight == 0.0, 0.0, weight * value)
    if weight == 0.0:
        return torch.zeros_like(value) if isinstance(value, Tensor) else 0.0
    return weight * value


def longterm_meta_objective(window_nll: Tensor) -> Tensor:
    """``(1/K) sum_k NLL^{(H,k)}`` over the last dimension of K window NLLs (eq. 3.18, SPEC §2).

    The mean NLL of the true state at step H: the long-term prediction accuracy that §3.5.3
    names as the meta-objective. Eq. 3.18 prints ``l^{(H,k)} = NLL^{(H,k)} - u``; ``u`` is not
    subtracted here, as in SPEC §2 ("score the NLL of the true state at step H; average"). A
    ``u`` common to the compared models would only shift the objective and cancel in the
    meta-gradient's ``dL``; read as the utopia point of eq. 3.6 (each model's own minimum over
    the K windows) it would turn the objective into the windows' spread, ``mean - min``, which
    ranks a model that is worse on every window above a better one whose NLLs vary more (NLLs
    (10, 10.5, 11) score 0.5, (0, 1, 2) score 1), and so rewards inflated variances instead of
    accuracy.
    """
    if window_nll.dim() < 1 or window_nll.shape[-1] == 0:
        raise ValueError(
            "window_nll must have a non-empty last (window) dimension, got shape "
            f"{tuple(window_nll.shape)}"
        )
    _reject_nan_or_minus_inf(window_nll=window_nll)
    return window_nll.mean(dim=-1)
