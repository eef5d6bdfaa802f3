"""Exploration bonus from the predictor's own learning progress (eq. 2.3-2.5).

``rho_t`` is the KL divergence between the predictor after and before its latest update, at
the current input, summed over the N predicted rewards (eq. 2.4). It is large where the
predictor is still changing, which rewards visiting such states.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from bumarl.config import param, validate
from bumarl.shaping.functional import (
    KL_QUADRATURE_NODES,
    _bonus_kernel,
    _kl_kernel,
)
from bumarl.shaping.predictor import Prediction


@dataclass(frozen=True)
class BonusConfig:
    """Exploration-bonus hyper-parameters (Table 2.2)."""

    alpha1: float = param(0.5, "scale of the exploration bonus alpha_1", low=0.0)
    alpha2: float = param(0.9, "moving-average weight alpha_2 of beta", low=0.0, high=1.0)
    kl_nodes: int = param(
        KL_QUADRATURE_NODES, "quadrature nodes of the Student-t KL (eq. 2.4)", low=2, high=4096
    )


class ExplorationBonus:
    """The bonus's state, ``beta`` per (trial, agent), starting at 0 and kept across episodes,
    and its config; :func:`bonus_step` advances it (the shaper calls it inside its fused
    step)."""

    def __init__(self, batch_size: int, n_groups: int, config: BonusConfig, **tensor_kw) -> None:
        validate(config)
        self.config = config
        self.beta = torch.zeros(batch_size, n_groups, **tensor_kw)


def bonus_step(
    current: Prediction,
    old: Prediction,
    beta: Tensor,
    active: Tensor,
    config: BonusConfig,
    quadrature: tuple[Tensor, Tensor],
) -> tuple[Tensor, Tensor]:
    """Eq. 2.3-2.5 for ``[B, G]`` agents as a pure function: ``(bonus, beta after the step)``.

    ``rho`` sums the KL of eq. 2.4 over the N predicted rewards (on the nodes ``quadrature``
    of :func:`~bumarl.shaping.functional.kl_quadrature`); ``beta`` advances only where
    ``active [B]`` is True. Unchecked kernels: the predictor's links guarantee ``sigma > 0``
    and ``nu > 2``, and the shaper checks that the utility these feed is finite.
    """
    n = current.mu.shape[-1]
    flat = [t.reshape(-1, n) for t in (current.mu, current.sigma, old.mu, old.sigma)]
    rho = _kl_kernel(
        flat[0],
        flat[1],
        current.nu.reshape(-1),
        flat[2],
        flat[3],
        old.nu.reshape(-1),
        quadrature,
    ).sum(-1)
    bonus, beta_new = _bonus_kernel(rho, beta.reshape(-1), config.alpha1, config.alpha2)
    beta_new = torch.where(active[:, None], beta_new.reshape(beta.shape), beta)
    return bonus.reshape(beta.shape), beta_new
