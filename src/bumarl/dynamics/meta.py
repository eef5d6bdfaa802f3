"""Meta-optimisation of the bias-variance trade-off alpha (SPEC §2; dissertation §3.4.3).

The hyperparameter ``alpha`` of IDMO / SPMO (eq. 3.7 / 3.8) is drawn from a meta-policy
``pi(alpha; phi)`` whose parameters minimise the expected meta-objective (eq. 3.9-3.10). The
gradient is REINFORCE (eq. 3.11) with a twin model as baseline (eq. 3.12-3.13), and the better
twin seeds the next epoch (eq. 3.14):

- :class:`BetaMetaPolicy`: ``E`` independent Beta meta-policies (SPEC §2 step 1).
- :class:`TwinMetaOptimizer`: one meta-epoch for ``E`` independent (model, meta-policy) pairs at
  once, the twins being rows of one batched
  :class:`~bumarl.dynamics.model.GaussianDynamicsModel` (SPEC §2 steps 2-4).
- :func:`weighted_objective` (eq. 3.17) and :func:`longterm_objective` (eq. 3.18): the black-box
  meta-objectives, evaluated without gradients.

Row layout. A twin model holds ``R = S * E`` rows in ``S = 1 + n_alpha_samples`` slots: row
``s * E + e`` is slot ``s`` of trial ``e``; slot 0 is ``base`` (trained with ``alpha_bar``) and
slots ``1..S-1`` are ``sample`` twins. With the dissertation's single sample, rows ``[0:E]`` are
the base and rows ``[E:2E]`` the sample twins. A meta-objective is a callable
``meta_objective(model, rows) -> [R]`` where ``rows [R]`` (long) is the trial index of each of the
model's rows, so that per-trial validation data or per-trial settings (one ``w_wm`` per trial in a
sweep) can be gathered; it scores every row of the model.

Options beyond the dissertation (defaults give its form, see :class:`MetaConfig`):
``n_alpha_samples`` (several sample twins per epoch, J averaged over them) and ``normalize_dl``
(``dL`` divided by its running RMS).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bumarl.checks import all_finite, check_positive_ints
from bumarl.config import param, validate
from bumarl.dynamics.losses import (
    DIVERGENCE_REMEDY,
    longterm_meta_objective,
    mean_loss,
    utopia_shift,
    weighted_meta_objective,
    worst_loss,
)
from bumarl.dynamics.model import BatchedLinear, GaussianDynamicsModel
from bumarl.optim.tadam import TAdam

MetaObjective = Callable[[GaussianDynamicsModel, Tensor], Tensor]
"""``(model, rows [R]) -> [R]``: the meta-objective of every row (module docstring)."""


@dataclass(frozen=True)
class MetaConfig:
    """Meta-policy and twin meta-optimiser (dissertation §3.4.3, §3.5.1, Tables 3.3/3.4).

    The initialisation and output scaling of the meta-policy are not stated in the dissertation and
    decide whether alpha can move at all (SPEC §2, last paragraph). The defaults start every trial
    at ``E[alpha] = 0.5`` with ``Beta(2, 2)`` (std 0.22: wide enough that a sample twin differs
    measurably from its base twin, narrow enough that samples rarely sit near 0 or 1) and multiply
    the network output by 10. Why 10: once warmed up, t-Adam moves each parameter by about ``lr``
    per step whatever the gradient's size, so the output scale acts as a multiplier of the meta
    learning rate. Its warm-up (the first ~40 of the meta-policy's steps, one per epoch) does depend
    on the size of ``dL``, which scales the policy gradient: gradient entries above about 1e-4 are
    damped at first, smaller ones are not (:mod:`bumarl.optim.tadam`), so early in a run ``alpha``
    moves faster for settings whose ``dL`` is small (and differently with ``normalize_dl``).
    Measured on a toy meta-objective ``|alpha - target|`` with targets 0.05 and 0.95, 200 epochs at
    Table 3.3's ``lr = 1e-4``: ``E[alpha]`` moves by 0.025 at scale 1 (the SPEC's "less than 0.02"),
    0.21 at scale 10 and 0.33 at scale 30, while a ``dL`` of pure noise spreads it by a std of 0.025
    at scale 10 and 0.07 at scale 30. Scale 10 at ``lr = 1e-4`` behaves like scale 1 at
    ``lr = 1e-3`` (pure-noise std 0.034), the setting that the SPEC's sketch saw drift.
    ``tests/dynamics/test_meta.py`` checks the scale-1 vs scale-10 contrast.
    """

    hidden: int = param(100, "hidden units of the meta-policy MLP (§3.5.1)", low=1)
    init_concentration: float = param(
        2.0,
        "both Beta concentrations at initialisation (E[alpha] = 0.5)",
        low=1.0,
        low_open=True,
    )
    output_scale: float = param(
        10.0,
        "MLP output multiplier before softplus: the effective meta learning rate under t-Adam",
        low=0.0,
        low_open=True,
    )
    lr: float = param(
        1e-4,
        "meta-policy learning rate of t-Adam (Tables 3.3 and 3.4; betas (0.9, 0.999) and eps "
        "1e-8, t-Adam's defaults)",
        low=0.0,
    )
    k_dof: float = param(
        1.0,
        "t-Adam degrees of freedom per element of the meta-policy (inf = Adam)",
        low=0.0,
        low_open=True,
        allow_inf=True,
    )
    n_alpha_samples: int = param(
        1,
        "sample twins per epoch; 1 is the dissertation's one-sample estimate of eq. 3.11",
        low=1,
    )
    normalize_dl: bool = param(
        False, "divide dL by its running RMS per trial (False: eq. 3.12 as printed)"
    )
    dl_norm_decay: float = param(
        0.9,
        "EMA decay of the running mean square of dL (normalize_dl only)",
        low=0.0,
        high=1.0,
        high_open=True,
    )


@torch.no_grad()
def uniform_per_trial_(param_: Tensor, bound: float, generators: Sequence[torch.Generator]) -> None:
    """Fill ``param_ [S * E, ...]`` with ``U(-bound, bound)``, trial ``e`` from ``generators[e]``.

    Each trial's draw is copied to its ``S`` slots (rows ``s * E + e``), so twins start identical
    and a trial's initialisation does not depend on how many trials share the batch. Runs once
    at construction, so the loop over trials is not in a hot path. The draws are float32
    whatever ``param_``'s dtype, so that a float64 run starts from the float32 run's weights
    (a rounding reference for it).
    """
    n_trials = len(generators)
    if param_.dim() < 1 or param_.shape[0] % n_trials:
        raise ValueError(
            f"the leading dimension of a {tuple(param_.shape)} tensor is not a multiple of "
            f"{n_trials} trials"
        )
    shape = param_.shape[1:]
    draws = torch.stack(
        [
            torch.empty(shape, dtype=torch.float32).uniform_(-bound, bound, generator=g)
            for g in generators
        ]
    )
    view = param_.view(-1, n_trials, *shape)
    view.copy_(draws.to(param_.device, param_.dtype).expand_as(view))


class BetaMetaPolicy(nn.Module):
    """``E`` independent meta-policies ``pi(alpha; phi_e) = Beta(c1_e, c0_e)`` on (0, 1).

    A 1-hidden-layer ReLU MLP (``hidden`` units, §3.5.1) on the constant input 1 outputs ``o``;
    the concentrations are ``softplus(output_scale * o + offset) + 1`` (SPEC §2 step 1), so both
    exceed 1 and the density is unimodal; output 0 gives ``c1`` (the one that raises alpha),
    output 1 ``c0``. The output layer starts at zero and ``offset`` is fixed to
    ``softplus^-1(init_concentration - 1)``, so every policy starts at
    ``Beta(init_concentration, init_concentration)``, ``E[alpha] = 0.5`` (see :class:`MetaConfig`
    for why). The hidden layer is ``nn.Linear``'s ``U(-1, 1)`` at fan-in 1; ``generators`` (one
    per policy) make each policy's draw independent of ``E``.
    """

    def __init__(
        self,
        n_policies: int,
        hidden: int = 100,
        init_concentration: float = 2.0,
        output_scale: float = 10.0,
        generators: Sequence[torch.Generator] | None = None,
    ) -> None:
        super().__init__()
        check_positive_ints(n_policies=n_policies, hidden=hidden)
        if not init_concentration > 1.0:
            raise ValueError(f"init_concentration must exceed 1, got {init_concentration}")
        if not output_scale > 0.0:
            raise ValueError(f"output_scale must be > 0, got {output_scale}")
        if generators is not None and len(generators) != n_policies:
            raise ValueError(f"need {n_policies} generators, got {len(generators)}")
        self.n_policies, self.output_scale = n_policies, output_scale
        self.hidden_layer = BatchedLinear(n_policies, 1, hidden)
        self.output_layer = BatchedLinear(n_policies, hidden, 2)
        nn.init.zeros_(self.output_layer.weight)
        nn.init.zeros_(self.output_layer.bias)
        if generators is not None:
            uniform_per_trial_(self.hidden_layer.weight, 1.0, generators)
            uniform_per_trial_(self.hidden_layer.bias, 1.0, generators)
        self.offset: Tensor
        # softplus^-1(y) = y + log(-expm1(-y)), stable for every y > 0.
        y = init_concentration - 1.0
        self.register_buffer("offset", torch.tensor(y + math.log(-math.expm1(-y))))

    def concentrations(self) -> tuple[Tensor, Tensor]:
        """The two Beta concentrations ``(c1, c0)``, each ``[E]`` and > 1."""
        ones = torch.ones(self.n_policies, 1, 1, dtype=self.offset.dtype, device=self.offset.device)
        out = self.output_layer(F.relu(self.hidden_layer(ones))).view(self.n_policies, 2)
        conc = F.softplus(self.output_scale * out + self.offset) + 1.0
        return conc[:, 0], conc[:, 1]

    def mean(self) -> Tensor:
        """``E[pi] = c1 / (c1 + c0)``, ``[E]`` (the ``alpha_bar`` of the base twin)."""
        c1, c0 = self.concentrations()
        return c1 / (c1 + c0)

    def log_prob(self, alpha: Tensor) -> Tensor:
        """``ln Beta(alpha | c1, c0)`` for ``alpha [..., E]`` in (0, 1); same shape as ``alpha``."""
        c1, c0 = self.concentrations()
        log_norm = torch.lgamma(c1) + torch.lgamma(c0) - torch.lgamma(c1 + c0)
        return (c1 - 1.0) * torch.log(alpha) + (c0 - 1.0) * torch.log1p(-alpha) - log_norm

    @torch.no_grad()
    def sample(
        self,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
        n_samples: int | None = None,
    ) -> Tensor:
        """Draw ``alpha ~ pi``: ``[E]``, or ``[n_samples, E]`` when ``n_samples`` is given.

        ``alpha = X / (X + Y)``, ``X ~ Gamma(c1)``, ``Y ~ Gamma(c0)``. ``generator`` is one
        generator for all policies, or one per policy (policy ``e`` then draws from its own, so a
        batch of E policies samples as E separate ones; a loop over E, once per epoch). Samples
        are clipped to ``[eps, 1 - eps]`` of the dtype: ``X / (X + Y)`` can round to exactly 0
        or 1, where ``log_prob`` would be ``-inf``.
        """
        if n_samples is not None:
            check_positive_ints(n_samples=n_samples)
        c1, c0 = self.concentrations()
        n = 1 if n_samples is None else n_samples
        # Gamma draws on the CPU, where the generators live; [E, 2, n]. torch._standard_gamma is
        # the sampler behind torch.distributions.Gamma and the only one that takes a generator.
        conc = torch.stack([c1, c0], dim=-1).cpu().unsqueeze(-1).expand(-1, -1, n)
        if isinstance(generator, Sequence):
            if len(generator) != self.n_policies:
                raise ValueError(f"need {self.n_policies} generators, got {len(generator)}")
            gam = torch.stack(
                [
                    torch._standard_gamma(c, generator=g)
                    for c, g in zip(conc, generator, strict=True)
                ]
            )
        else:
            gam = torch._standard_gamma(conc.contiguous(), generator=generator)
        eps = torch.finfo(gam.dtype).eps
        alpha = (gam[:, 0] / gam.sum(dim=1)).clamp(eps, 1.0 - eps).T.to(c1.device)
        return alpha[0] if n_samples is None else alpha


@dataclass(frozen=True)
class MetaEpochResult:
    """What one meta-epoch did, per trial (each ``[E]``).

    ``alpha_mean``: the ``alpha_bar`` of the base twin; ``alpha_sample``: the alpha of the best
    sample twin (the only one when ``n_alpha_samples = 1``); ``delta_meta``: its ``dL`` (eq. 3.13,
    before any normalisation); ``val_meta``: the meta-objective of the twin that survives
    (eq. 3.14); ``winner_rows``: the row index of that twin (long); ``train_stats``: the
    surviving twin's entries of what the epoch's training returned (``[E, ...]``).
    """

    alpha_mean: Tensor
    alpha_sample: Tensor
    delta_meta: Tensor
    val_meta: Tensor
    winner_rows: Tensor
    train_stats: Tensor


class TwinMetaOptimizer:
    """Twin meta-optimisation of alpha (eq. 3.9-3.14; SPEC §2 steps 2-4) for E trials at once.

    Args:
        model: the twin model with ``R = (1 + n_alpha_samples) * E`` rows (module docstring);
            all slots of a trial must start identical (see :func:`uniform_per_trial_`).
        model_optimizer: the optimiser of ``model`` (t-Adam with ``n_batch_dims=1``): its state
            is per row and is copied with the weights.
        policy: ``E`` meta-policies.
        meta_objective: ``(model, rows) -> [R]``, called without gradients.
        config: the meta hyper-parameters.
        generators: one per trial for the alpha draws, or ``None`` for torch's global generator.

    Per :meth:`epoch`: draw ``alpha ~ pi`` per sample twin, give the base twin ``E[pi]``, let the
    caller train all rows for one epoch with these per-row alphas, evaluate the meta-objective of
    every row, take one t-Adam step on ``phi`` minimising
    ``J = sum_e mean_k dL_ke * ln pi(alpha_ke; phi_e)`` (eq. 3.12; summing over trials keeps the
    policies independent), and copy the best twin's weights and optimiser state into the others
    (eq. 3.14, extended to several samples as "the best of base and samples wins"; ties go to the
    sample, as in eq. 3.14's ``dL <= 0``).
    """

    def __init__(
        self,
        model: GaussianDynamicsModel,
        model_optimizer: torch.optim.Optimizer,
        policy: BetaMetaPolicy,
        meta_objective: MetaObjective,
        config: MetaConfig,
        generators: Sequence[torch.Generator] | None = None,
    ) -> None:
        validate(config)
        self.n_trials = policy.n_policies
        self.n_slots = 1 + config.n_alpha_samples
        if model.n_models != self.n_slots * self.n_trials:
            raise ValueError(
                f"the twin model needs (1 + n_alpha_samples) * E = {self.n_slots * self.n_trials} "
                f"rows, got {model.n_models}"
            )
        if generators is not None and len(generators) != self.n_trials:
            raise ValueError(f"need {self.n_trials} generators, got {len(generators)}")
        self.model, self.model_optimizer, self.policy = model, model_optimizer, policy
        self.meta_objective, self.config, self.generators = meta_objective, config, generators
        self.meta_optimizer = TAdam(
            policy.parameters(), lr=config.lr, k_dof=config.k_dof, n_batch_dims=1
        )
        device = policy.offset.device
        self.rows = torch.arange(model.n_models, device=device) % self.n_trials
        # Running mean square of dL per trial and its step count (normalize_dl only).
        self.dl_sq = torch.zeros(self.n_trials, dtype=policy.offset.dtype, device=device)
        self.dl_steps = 0

    def epoch(self, train_epoch: Callable[[Tensor], Tensor]) -> MetaEpochResult:
        """Run one meta-epoch; ``train_epoch(alpha_rows [R]) -> [R, ...]`` trains every row once.

        ``train_epoch`` receives the per-row alpha (slot 0: ``E[pi]``, slot k: the k-th sample)
        in the model's dtype and returns per-row statistics, of which the surviving twins' rows
        are returned as ``train_stats``.
        """
        n_trials, n_samples = self.n_trials, self.n_slots - 1
        with torch.no_grad():
            alpha_bar = self.policy.mean()
        alpha = self.policy.sample(self.generators, n_samples)  # [K, E]
        alpha_rows = torch.cat([alpha_bar.unsqueeze(0), alpha]).reshape(-1)
        train_stats = train_epoch(alpha_rows.to(self.model.output_layer.weight.dtype))

        with torch.no_grad():
            meta = self.meta_objective(self.model, self.rows).view(self.n_slots, n_trials)
        meta = meta.to(alpha.dtype)
        if not all_finite(meta):
            # inf * ln pi would turn every concentration to NaN in the step below.
            raise ValueError(
                "the meta-objective of a twin model is not finite: a dynamics model diverged "
                "(its NLL overflowed, e.g. in the open-loop rollout of eq. 3.18), and the "
                f"meta-gradient of eq. 3.12 is undefined; {DIVERGENCE_REMEDY}"
            )
        delta = meta[1:] - meta[:1]  # eq. 3.13, [K, E]
        self._policy_step(alpha, self._scaled(delta))

        best = delta.argmin(dim=0)  # [E]
        trial = torch.arange(n_trials, device=delta.device)
        best_delta = delta[best, trial]
        # eq. 3.14: the sample wins when dL <= 0.
        winner_slot = torch.where(best_delta <= 0, best + 1, torch.zeros_like(best))
        self.copy_slot_(winner_slot)
        winner_rows = winner_slot * n_trials + trial
        return MetaEpochResult(
            alpha_mean=alpha_bar,
            alpha_sample=alpha[best, trial],
            delta_meta=best_delta,
            val_meta=meta[winner_slot, trial],
            winner_rows=winner_rows,
            train_stats=train_stats[winner_rows.to(train_stats.device)],
        )

    def state_dict(self) -> dict[str, Any]:
        """The meta-policy, its t-Adam state, the alpha generators and the running RMS of dL.

        The model and its optimiser belong to the caller (:class:`ModelTrainer` saves them).
        """
        return {
            "policy": self.policy.state_dict(),
            "meta_optimizer": self.meta_optimizer.state_dict(),
            "generators": None
            if self.generators is None
            else [g.get_state() for g in self.generators],
            "dl_sq": self.dl_sq.clone(),
            "dl_steps": self.dl_steps,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` into an optimiser built with the same arguments."""
        self.policy.load_state_dict(state["policy"])
        self.meta_optimizer.load_state_dict(state["meta_optimizer"])
        states = state["generators"]
        if (states is None) != (self.generators is None):
            raise ValueError("the state's alpha generators do not match this optimiser's")
        if self.generators is not None:
            if len(states) != len(self.generators):
                raise ValueError(f"need {len(self.generators)} generator states, got {len(states)}")
            for g, s in zip(self.generators, states, strict=True):
                g.set_state(s.clone())  # a view of stacked states crashes set_state
        self.dl_sq.copy_(state["dl_sq"])
        self.dl_steps = int(state["dl_steps"])

    def _scaled(self, delta: Tensor) -> Tensor:
        """``dL`` as used in J: unchanged, or divided by its bias-corrected running RMS."""
        if not self.config.normalize_dl:
            return delta
        decay = self.config.dl_norm_decay
        self.dl_sq.mul_(decay).add_((1.0 - decay) * delta.square().mean(dim=0))
        self.dl_steps += 1
        rms = (self.dl_sq / (1.0 - decay**self.dl_steps)).sqrt()
        # dL = 0 in every epoch so far (identical twins) leaves J at 0 instead of 0 / 0.
        return delta / rms.clamp_min(torch.finfo(rms.dtype).tiny)

    def _policy_step(self, alpha: Tensor, delta: Tensor) -> None:
        """One t-Adam step on phi minimising ``J = mean_k dL * ln pi(alpha; phi)`` (eq. 3.12)."""
        j = (delta.detach() * self.policy.log_prob(alpha)).mean(dim=0).sum()
        self.meta_optimizer.zero_grad(set_to_none=True)
        j.backward()
        self.meta_optimizer.step()
        with torch.no_grad():
            concentrations = torch.stack(self.policy.concentrations())
        if not all_finite(concentrations):
            # Caught here, at its cause, not as a NaN alpha at the next epoch's sample.
            raise ValueError(
                "the meta-policy diverged: its Beta concentrations are no longer finite after "
                "the meta step (eq. 3.12); lower meta.lr or meta.output_scale"
            )

    @torch.no_grad()
    def copy_slot_(self, winner_slot: Tensor) -> None:
        """Overwrite every slot of trial ``e`` with slot ``winner_slot[e]`` (eq. 3.14).

        Copies every parameter and buffer of the model and every per-row tensor of its optimiser
        state (leading dimension ``R``; t-Adam's scalar step count is shared by all rows already).
        """
        n_rows = self.model.n_models
        trial = torch.arange(self.n_trials, device=winner_slot.device)
        tensors = [*self.model.parameters(), *self.model.buffers()]
        for p in self.model.parameters():
            state = self.model_optimizer.state.get(p, {})
            tensors.extend(t for t in state.values() if isinstance(t, Tensor) and t.dim() >= 1)
        for t in tensors:
            if t.shape[0] != n_rows:
                raise ValueError(f"a {tuple(t.shape)} tensor has no leading row dimension")
            view = t.view(self.n_slots, self.n_trials, *t.shape[1:])
            # Advanced indexing copies, so the source rows are not overwritten while read.
            view.copy_(view[winner_slot, trial].unsqueeze(0).expand_as(view))


def _per_row_data(
    data: Sequence[Tensor],
    rows: Tensor,
    trailing: int,
    model: GaussianDynamicsModel,
    w_wm: Tensor | None = None,
) -> list[Tensor]:
    """Per-row views of shared (``trailing`` dims) or per-trial (one more leading dim) data,
    cast to the model's dtype and device (a no-op when they already match), for the trials that
    ``rows`` belong to: per-trial data, and a per-trial ``w_wm`` ``[E]`` (if given), must hold
    each of them. The trial count (a read-back) is read once, and only where something is
    per-trial."""
    per_trial_w = w_wm is not None and w_wm.dim() == 1
    per_trial = per_trial_w or any(t.dim() == trailing + 1 for t in data)
    n_trials = int(rows.max()) + 1 if per_trial else 0  # rows run over trials 0..E-1
    if per_trial_w:
        assert w_wm is not None
        _check_per_trial("w_wm", len(w_wm), n_trials)
    weight = model.output_layer.weight
    views = []
    for t in data:
        t = t.to(dtype=weight.dtype, device=weight.device)
        if t.dim() == trailing:
            views.append(t.expand(rows.shape[0], *t.shape))
        elif t.dim() == trailing + 1:
            _check_per_trial("data", t.shape[0], n_trials)
            views.append(t[rows])
        else:
            raise ValueError(
                f"data must have {trailing} (shared) or {trailing + 1} (per trial) dimensions, "
                f"got {tuple(t.shape)}"
            )
    return views


def _check_per_trial(name: str, n_given: int, n_trials: int) -> None:
    """Raise ValueError unless per-trial ``name`` holds one entry for each of the ``n_trials``
    trials: more would be cut silently to the first ones, fewer would leave trials without."""
    if n_given != n_trials:
        raise ValueError(
            f"{name} holds {n_given} trials' entries along its first dimension, but the model "
            f"trains {n_trials} trials: pass one per trial"
        )


def _chunked_nll(fn: Callable[..., Tensor], tensors: Sequence[Tensor], chunk: int) -> Tensor:
    """``fn`` over chunks of dim 1 of ``tensors`` (bounding memory), concatenated to ``[R, n]``."""
    n = tensors[0].shape[1]
    return torch.cat(
        [fn(*(t[:, i : i + chunk] for t in tensors)) for i in range(0, n, chunk)], dim=1
    )


def nll_statistics(data: Sequence[Tensor], chunk_size: int = 4096) -> MetaObjective:
    """Per model row ``[R, 4]``: raw NLL mean and max, utopia-shifted ``L_mean`` and ``L_worst``.

    Over the whole set ``data = (obs, act, next_obs)``, each ``[n, dim]`` (shared) or
    ``[E, n, dim]`` (per trial); the utopia point of eq. 3.6 is the set's minimum NLL of each row
    (as in eq. 3.17). ``chunk_size`` transitions are scored at a time.
    """

    def statistics(model: GaussianDynamicsModel, rows: Tensor) -> Tensor:
        with torch.no_grad():
            per_row = _per_row_data(data, rows, 2, model)
            nll = _chunked_nll(model.nll, per_row, chunk_size)
            lo, mean, hi = nll.amin(dim=1), nll.mean(dim=1), nll.amax(dim=1)
            return torch.stack([mean, hi, mean - lo, hi - lo], dim=1)

    return statistics


def weighted_objective(
    val_data: Sequence[Tensor], w_wm: float | Tensor, chunk_size: int = 4096
) -> MetaObjective:
    """Eq. 3.17: ``(1 - w_wm) * L_mean(D_val) + w_wm * L_worst(D_val)`` per model row.

    ``val_data = (obs, act, next_obs)``, each ``[n, dim]`` (shared by all trials) or
    ``[E, n, dim]`` (per trial). The statistics are over the whole validation set, with the
    utopia point of eq. 3.6 taken over that set. ``w_wm`` is a float in [0, 1] or a tensor
    ``[E]`` (one per trial, for a vectorised ``w_wm`` sweep). ``chunk_size`` transitions are
    scored at a time.
    """
    obs, act, next_obs = val_data
    w = torch.as_tensor(w_wm, dtype=torch.float64)
    if not bool(((w >= 0.0) & (w <= 1.0)).all()) or w.dim() > 1:
        raise ValueError("w_wm must be a float or a 1-d tensor with values in [0, 1]")

    def objective(model: GaussianDynamicsModel, rows: Tensor) -> Tensor:
        batch = _per_row_data((obs, act, next_obs), rows, 2, model, w_wm=w)
        with torch.no_grad():
            l = utopia_shift(_chunked_nll(model.nll, batch, chunk_size))  # noqa: E741
            l_mean, l_worst = mean_loss(l), worst_loss(l)
            w_rows = (w if w.dim() == 0 else w.to(rows.device)[rows]).to(l.dtype)
            out = weighted_meta_objective(l_mean, l_worst, w_rows)
            assert isinstance(out, Tensor)
            return out

    return objective


def longterm_objective(
    val_windows: Sequence[Tensor], horizon: int, chunk_size: int = 4096
) -> MetaObjective:
    """Eq. 3.18: the NLL of ``s_H`` after an ``H - 1``-step open-loop mean rollout, over K windows.

    ``val_windows = (obs [K, L+1, obs_dim], act [K, L, act_dim])`` with ``L >= H`` (the first
    ``H`` steps of each window are used), or with a leading per-trial dimension ``E``. The
    experiments cut windows of exactly ``L = H`` for each horizon
    (:func:`bumarl.dynamics.data.windows`), so that ``H = 1`` scores every transition of the
    split, not only those with ``H_max`` steps after them in their episode. Per row:
    ``(1/K) sum_k NLL_k``, not utopia-shifted
    (:func:`~bumarl.dynamics.losses.longterm_meta_objective` says why); ``H = 1`` is the mean
    one-step NLL. Index reading as in
    :meth:`~bumarl.dynamics.model.GaussianDynamicsModel.rollout_nll`.
    """
    obs, act = val_windows
    check_positive_ints(horizon=horizon)
    if horizon > act.shape[-2]:
        raise ValueError(f"horizon must be at most {act.shape[-2]} (window length), got {horizon}")
    obs_h, act_h = obs[..., : horizon + 1, :], act[..., :horizon, :]

    def objective(model: GaussianDynamicsModel, rows: Tensor) -> Tensor:
        batch = _per_row_data((obs_h, act_h), rows, 3, model)
        with torch.no_grad():
            return longterm_meta_objective(_chunked_nll(model.rollout_nll, batch, chunk_size))

    return objective
