"""Interests of an agent in the others, as correlations of its predicted rewards (eq. 2.6).

Static interests (SPEC §1 iii): agent ``i`` keeps a windowed online covariance of its own
predicted reward vector ``mu(x_t)`` over the states it visits; its interest in agent ``j`` is
the Pearson correlation of ``mu_i`` and ``mu_j``: about +1 for an ally, 0 for an irrelevant
agent, -1 for an opponent. The window count ``t`` runs over the agent's lifetime (it is not
reset per episode). Each step first adds ``mu(x_t)`` to the window (the first step has
``t = 1``) and then correlates, so the step's zeta already includes its own prediction.
``enabled=False`` is the "no interests" ablation: ``zeta = 1`` for all j.

State-dependent interests (eq. 2.7, SPEC §1 iii; ``state_dependent=True``): the reward
predictor gets N more outputs ``zeta(x) = tanh(g_eta(x))``, trained by a squared error towards
the teacher ``zeta_bar_t = c_zeta zeta_bar_{t-1} + (1 - c_zeta) zeta_t``, where ``zeta_t`` is
the static estimate above run with the window ``t_max`` (short, e.g. 3, so that it follows the
current state); the utility then uses ``zeta(x_t)``. The teacher starts at no interest in the
others (``zeta_bar = 0``, 1 for the agent itself) and, like the window, lives across episodes.
Reading of eq. 2.7 (SPEC §5 item 2): the teacher is this moving average of the short-window
correlation; the printed form averages the network's own output ``zeta(x)``, which would feed
the network's prediction back to itself as its target.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from bumarl.checks import check_input, check_self_index
from bumarl.config import param, validate
from bumarl.shaping.functional import _correlation_kernel, _correlation_update_kernel


@dataclass(frozen=True)
class InterestConfig:
    """Interest-classification hyper-parameters (Table 2.2)."""

    enabled: bool = param(True, "classify interests (False: the no-interests ablation, zeta = 1)")
    t_max: int = param(100, "window t_max of the online correlation (Table 2.2)", low=1)
    state_dependent: bool = param(
        False, "learn zeta(x) = tanh(g(x)) towards the EMA of the windowed estimate (eq. 2.7)"
    )
    c_zeta: float = param(
        0.99,
        "EMA weight c_zeta of the state-dependent interests' teacher (eq. 2.7)",
        low=0.0,
        high=1.0,
    )


class InterestEstimator:
    """The state of the windowed correlations, ``mean [B, G, N]``, ``cov [B, G, N, N]`` and the
    count ``t [B, G]``; :func:`interest_step` advances it (the shaper calls it inside its fused
    step). Row ``self_index[g]`` of observer g's matrix is its view of the others.

    Args:
        self_index: for each of the ``G`` observers, the index of its own reward among the N.
    """

    def __init__(
        self,
        batch_size: int,
        self_index: list[int],
        n_targets: int,
        config: InterestConfig,
        enabled: Tensor | None = None,
        **tensor_kw,
    ) -> None:
        validate(config)
        check_self_index(self_index, n_targets, "observer", "n_targets")
        self.config = config
        device = tensor_kw.get("device")  # the counters and indices live with the statistics
        # Per-trial switch [B] (overrides config.enabled) so both conditions can share a batch.
        if enabled is None:
            self.enabled = torch.full(
                (batch_size,), config.enabled, dtype=torch.bool, device=device
            )
        else:
            # A float switch (0.5, say) would be cast to True silently.
            self.enabled = check_input(
                "interests_enabled", enabled, (batch_size,), boolean=True
            ).to(device)
        g = len(self_index)
        self.self_index = torch.as_tensor(self_index, device=device)
        self.mean = torch.zeros(batch_size, g, n_targets, **tensor_kw)
        self.cov = torch.zeros(batch_size, g, n_targets, n_targets, **tensor_kw)
        self.t = torch.zeros(batch_size, g, dtype=torch.long, device=device)
        # eq. 2.7's teacher zeta_bar [B, G, N] (state-dependent interests only; kept in step).
        self.teacher = torch.zeros(batch_size, g, n_targets, **tensor_kw)
        self.teacher[:, torch.arange(g), self.self_index] = 1.0

    def matrix(self) -> Tensor:
        """Each observer's full correlation matrix ``[B, G, N, N]``."""
        return correlation_matrices(self.cov)

    def state_dict(self) -> dict[str, Tensor]:
        return {
            "mean": self.mean.clone(),
            "cov": self.cov.clone(),
            "t": self.t.clone(),
            "teacher": self.teacher.clone(),
        }

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        self.mean, self.cov, self.t = (state[k].clone() for k in ("mean", "cov", "t"))
        if "teacher" in state:  # absent from checkpoints of earlier versions (static only)
            self.teacher = state["teacher"].clone()


def correlation_matrices(cov: Tensor) -> Tensor:
    """The correlation matrices ``[B, G, N, N]`` of covariances ``[B, G, N, N]``."""
    b, g, n = cov.shape[:3]
    return _correlation_kernel(cov.reshape(b * g, n, n)).reshape(b, g, n, n)


def own_interests(cov: Tensor, self_index: Tensor, enabled: Tensor) -> Tensor:
    """Each observer's row of its correlation matrix, ``[B, G, N]`` (1 where not ``enabled``)."""
    b, g, n = cov.shape[:3]
    zeta = correlation_matrices(cov)
    idx = self_index.view(1, g, 1, 1).expand(b, g, 1, n)
    own = zeta.gather(2, idx).squeeze(2)
    return torch.where(enabled[:, None, None], own, torch.ones_like(own))


def interest_step(
    mean: Tensor,
    cov: Tensor,
    t: Tensor,
    mu: Tensor,
    active: Tensor,
    enabled: Tensor,
    self_index: Tensor,
    config: InterestConfig,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Eq. 2.6 for ``[B, G]`` observers as a pure function: ``(zeta, mean, cov, t)`` after it.

    Unchecked kernels: the shaper checks that the utility computed from these is finite.
    """
    b, g, n = mean.shape
    t_new = torch.where(active[:, None], t + 1, t)
    count = t_new.clamp(1, config.t_max).to(mu.dtype).reshape(-1)
    m, c = _correlation_update_kernel(
        mean.reshape(b * g, n), cov.reshape(b * g, n, n), mu.reshape(b * g, n), count
    )
    keep = active[:, None, None]
    mean = torch.where(keep, m.reshape(b, g, n), mean)
    cov = torch.where(keep[..., None], c.reshape(b, g, n, n), cov)
    return own_interests(cov, self_index, enabled), mean, cov, t_new


def teacher_step(teacher: Tensor, zeta: Tensor, active: Tensor, c_zeta: float) -> Tensor:
    """Eq. 2.7's teacher ``c_zeta zeta_bar + (1 - c_zeta) zeta`` ``[B, G, N]``, advanced where
    ``active [B]``."""
    new = c_zeta * teacher + (1 - c_zeta) * zeta
    return torch.where(active[:, None, None], new, teacher)


def state_dependent_interests(zeta_x: Tensor, self_index: Tensor, enabled: Tensor) -> Tensor:
    """The interests the utility uses in state-dependent mode: the predictor's ``zeta(x_t)``
    ``[B, G, N]`` with 1 for the agent itself, and 1 everywhere where not ``enabled [B]``."""
    _, g, n = zeta_x.shape
    own = torch.arange(n, device=zeta_x.device) == self_index.view(1, g, 1)
    zeta = torch.where(own, torch.ones_like(zeta_x), zeta_x)
    return torch.where(enabled[:, None, None], zeta, torch.ones_like(zeta))
