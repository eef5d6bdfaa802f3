"""Exploration bonus from the predictor's own learning progress (eq. 2.3-2.5).

``rho_t`` is the KL divergence between the predictor after and before its latest update, at
the current input, summed over the N predicted rewards (eq. 2.4). It is large where the
predictor is still changing, which rewards visiting such states.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from bumarl.config import param
from bumarl.shaping.functional import exploration_bonus, student_t_kl
from bumarl.shaping.predictor import Prediction


@dataclass(frozen=True)
class BonusConfig:
    """Exploration-bonus hyper-parameters (Table 2.2)."""

    alpha1: float = param(0.5, "scale of the exploration bonus alpha_1", low=0.0)
    alpha2: float = param(0.9, "moving-average weight alpha_2 of beta", low=0.0, high=1.0)


class ExplorationBonus:
    """Holds ``beta`` per (trial, agent) and turns predictor updates into bonuses."""

    def __init__(self, batch_size: int, n_groups: int, config: BonusConfig, **tensor_kw) -> None:
        self.config = config
        self.beta = torch.zeros(batch_size, n_groups, **tensor_kw)

    def __call__(self, current: Prediction, old: Prediction, active: Tensor) -> Tensor:
        """Bonus ``rho_bar_t [B, G]``; ``beta`` advances only where ``active [B]`` is True."""
        n = current.mu.shape[-1]
        flat = [t.reshape(-1, n) for t in (current.mu, current.sigma, old.mu, old.sigma)]
        rho = student_t_kl(
            flat[0], flat[1], current.nu.reshape(-1), flat[2], flat[3], old.nu.reshape(-1)
        ).sum(-1)
        bonus, beta = exploration_bonus(
            rho, self.beta.reshape(-1), self.config.alpha1, self.config.alpha2
        )
        self.beta = torch.where(active[:, None], beta.reshape(self.beta.shape), self.beta)
        return bonus.reshape(self.beta.shape)
