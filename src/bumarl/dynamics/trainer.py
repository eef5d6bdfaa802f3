"""Epoch loop for E stochastic dynamics models trained in one vectorised pass (SPEC §2).

:class:`ModelTrainer` owns the epochs over a dataset of transitions (the ``ModelTrainer`` of
mbrl-lib, STYLE.md): minibatches, the per-sample losses of eq. 3.5-3.8, t-Adam (SPEC §3), the
validation meta-objective and the per-epoch logs. ``E`` independent trials (seeds, or settings
of a sweep) share one :class:`~bumarl.dynamics.model.GaussianDynamicsModel`:

- fixed alpha (``meta_optimize = False``): ``E`` rows trained with ``mean`` (eq. 3.5),
  ``worst`` (below eq. 3.7), ``idmo`` (eq. 3.7) or ``spmo`` (eq. 3.8) at ``config.alpha``;
- meta-optimised alpha (``IDMO+MO`` / ``SPMO+MO``, §3.5.1): ``(1 + n_alpha_samples) * E`` twin
  rows driven by :class:`~bumarl.dynamics.meta.TwinMetaOptimizer` (eq. 3.9-3.14).

Randomness is per trial (:class:`~bumarl.rng.TrialRNG`): trial ``e`` draws its initial weights,
its meta-policy, its minibatch order and its alphas from generators seeded by
``(seed, stream, trial_offset + e)``, so a batch of E trials reproduces E separate runs. The
minibatch order is one permutation per trial and epoch (drawn at the epoch's start); the twins
of a trial share it (common random numbers), so ``dL`` of eq. 3.13 reflects alpha and not the
order of the data. The last ``n mod batch_size`` transitions of each permutation are dropped, so
that every minibatch's worst loss is a maximum over the same number of samples.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from bumarl.checks import all_finite, check_positive_ints
from bumarl.config import ConfigError, param, validate
from bumarl.dynamics.losses import DIVERGENCE_REMEDY, check_alpha, training_loss
from bumarl.dynamics.meta import (
    BetaMetaPolicy,
    MetaConfig,
    MetaObjective,
    TwinMetaOptimizer,
    uniform_per_trial_,
)
from bumarl.dynamics.model import BatchedLinear, GaussianDynamicsModel
from bumarl.optim.tadam import TAdam
from bumarl.rng import ALPHA_STREAM, MODEL_INIT_STREAM, ORDER_STREAM, POLICY_INIT_STREAM, TrialRNG

# TrialRNG streams (bumarl.rng): one purpose each, so that changing one use of randomness
# (e.g. n_alpha_samples) leaves the others' draws unchanged.


TRAINING_FORMAT = {"log_var_bounds": "fixed"}
"""What this version's training is, written into every state that continues it (the trainer's
and a chapter-3 run's checkpoints): earlier versions trained the log-variance bounds, and their
states, which lack the entry, are refused rather than continued under other dynamics."""


OTHER_TRAINING = (
    "another version of bumarl (the earlier ones trained the log-variance bounds, which this "
    "one keeps fixed)"
)
"""Who saved a state that :func:`is_this_training` refuses, for the messages that say so."""


def is_this_training(state: Mapping[str, Any]) -> bool:
    """Whether ``state`` records :data:`TRAINING_FORMAT` (was saved by this version's training)."""
    return all(state.get(key) == value for key, value in TRAINING_FORMAT.items())


@dataclass(frozen=True)
class TrainerConfig:
    """Model learning of chapter 3 (§3.5.1; defaults: Table 3.3, the lunar data set)."""

    loss: str = param(
        "mean",
        "training loss: mean (eq. 3.5), worst, idmo (eq. 3.7) or spmo (eq. 3.8)",
        choices=("mean", "worst", "idmo", "spmo"),
    )
    alpha: float = param(0.5, "fixed alpha of idmo / spmo without meta_optimize", low=0.0, high=1.0)
    meta_optimize: bool = param(
        False, "meta-optimise alpha with twin models (IDMO+MO / SPMO+MO; idmo or spmo only)"
    )
    beta: float = param(1e-4, "beta of SPMO (eq. 3.8; Tables 3.3 and 3.4)", low=0.0)
    lr: float = param(
        1e-4,
        "model learning rate of t-Adam (Table 3.3 lunar 1e-4; Table 3.4 tag 1e-5; its betas "
        "(0.9, 0.999) and eps 1e-8 are t-Adam's defaults, as for the meta-policy)",
        low=0.0,
    )
    batch_size: int = param(64, "minibatch size (Table 3.3 lunar 64; Table 3.4 tag 32)", low=1)
    k_dof: float = param(
        1.0,
        "t-Adam degrees of freedom per element of the model (inf = Adam)",
        low=0.0,
        low_open=True,
        allow_inf=True,
    )
    hidden: tuple[int, ...] = param((100, 100, 100), "hidden widths of the model (§3.5.1)", low=1)
    # exp of either bound must be a normal float32 number, or the variance is 0 or inf (the
    # model also checks the bounds in the data's units when it fits its normalisation).
    min_log_var: float = param(
        -10.0, "soft lower bound of the normalised log-variance (fixed)", low=-87.0, high=88.0
    )
    max_log_var: float = param(
        0.5, "soft upper bound of the normalised log-variance (fixed)", low=-87.0, high=88.0
    )
    meta: MetaConfig = param(MetaConfig(), "meta-policy and twin meta-optimiser")

    def check_relations(self, prefix: str) -> None:
        """The log-variance's soft bounds must be ordered."""
        if not self.min_log_var < self.max_log_var:
            raise ConfigError(
                f"{prefix}min_log_var={self.min_log_var} must be < {prefix}max_log_var="
                f"{self.max_log_var}"
            )


@dataclass(frozen=True)
class EpochLog:
    """One epoch, per trial (each ``[E]``; the columns of ``epochs.csv``, SPEC §6).

    ``alpha_mean`` / ``alpha_sample``: ``E[pi]`` and the drawn alpha (meta, see
    :class:`~bumarl.dynamics.meta.MetaEpochResult`), the fixed alpha twice (fixed idmo / spmo),
    NaN for ``mean`` / ``worst``. ``train_mean`` / ``train_worst``: the epoch's average over
    minibatches of the utopia-shifted ``L_mean`` and ``L_worst`` (eq. 3.5-3.6) of the model that
    continues. ``val_meta``: its meta-objective. ``delta_meta``: ``dL`` of eq. 3.13 (NaN without
    meta-optimisation).
    """

    alpha_mean: Tensor
    alpha_sample: Tensor
    train_mean: Tensor
    train_worst: Tensor
    val_meta: Tensor
    delta_meta: Tensor


class ModelTrainer:
    """Train ``n_trials`` independent dynamics models (or twin pairs) in lock-step.

    Args:
        train_data: ``(obs, act, next_obs)``, each ``[n, dim]`` (shared by the trials) or
            ``[E, n, dim]`` (one training set per trial); also fits the normalisers.
        meta_objective: ``(model, rows) -> [R]`` (:mod:`bumarl.dynamics.meta`); the
            meta-optimiser's objective and the ``val_meta`` log in every mode.
        config: the hyper-parameters.
        n_trials: ``E``.
        seed, trial_offset: trial ``e`` uses the streams of trial ``trial_offset + e`` (module
            docstring), so trials can be split over several batches.
        dtype, device: of the model, the meta-policy and the data.
        n_slots: rows per trial, each starting from the trial's weights and following its
            minibatch order (trained with one alpha per row through :meth:`train_epoch`, e.g.
            a grid of alphas). None: the twins' ``1 + n_alpha_samples`` when meta-optimising,
            else 1; meta-optimising needs exactly that.
        compile: t-Adam's step fused with ``torch.compile`` (``TAdam(fused=True)``,
            :mod:`bumarl.fusion`); equal to the eager step to rounding.
    """

    def __init__(
        self,
        train_data: Sequence[Tensor],
        meta_objective: MetaObjective,
        config: TrainerConfig,
        n_trials: int = 1,
        seed: int = 0,
        trial_offset: int = 0,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
        n_slots: int | None = None,
        compile: bool = False,
    ) -> None:
        validate(config)
        if config.meta_optimize and config.loss not in ("idmo", "spmo"):
            raise ValueError(f"meta_optimize needs loss idmo or spmo, got {config.loss!r}")
        twins = 1 + config.meta.n_alpha_samples if config.meta_optimize else 1
        if n_slots is None:
            n_slots = twins
        check_positive_ints(n_slots=n_slots)  # 2.0 would equal the twins' 2 below
        if config.meta_optimize and n_slots != twins:
            raise ValueError(
                f"meta-optimising trains 1 + n_alpha_samples = {twins} rows per trial; "
                f"got n_slots={n_slots}"
            )
        obs, act, next_obs = (torch.as_tensor(t, dtype=dtype, device=device) for t in train_data)
        per_trial = obs.dim() == 3
        if obs.dim() not in (2, 3) or (per_trial and obs.shape[0] != n_trials):
            raise ValueError(
                f"train_data must be [n, dim] or [E={n_trials}, n, dim], got {tuple(obs.shape)}"
            )
        n = obs.shape[-2]
        if n < config.batch_size:
            raise ValueError(f"{n} transitions do not fill one minibatch of {config.batch_size}")
        self.config, self.meta_objective, self.n_trials = config, meta_objective, n_trials
        self.n_batches = n // config.batch_size
        n_rows = n_slots * n_trials
        self.rows = torch.arange(n_rows, device=device) % n_trials
        self._n = n
        # The data flattened to rows [(E or 1) * n, dim], once: each minibatch is an
        # index_select of them (train_epoch). Per-trial data: row r reads its trial's block,
        # from its offset on; shared data: every row reads the one block (no offsets).
        self._flat = [t.reshape(-1, t.shape[-1]) for t in (obs, act, next_obs)]
        self._row_offsets = self.rows * n if per_trial else None

        def rng(stream: int) -> TrialRNG:
            return TrialRNG(seed, n_trials, stream, trial_offset)

        self.model = GaussianDynamicsModel(
            obs.shape[-1],
            act.shape[-1],
            n_rows,
            config.hidden,
            min_log_var=config.min_log_var,
            max_log_var=config.max_log_var,
            dtype=dtype,
            device=device,
        )
        init_rng = rng(MODEL_INIT_STREAM)
        for layer in self.model.modules():
            if isinstance(layer, BatchedLinear):
                # nn.Linear's bound, as in BatchedLinear, drawn per trial.
                bound = 1.0 / math.sqrt(layer.weight.shape[1])
                uniform_per_trial_(layer.weight, bound, init_rng.generators)
                uniform_per_trial_(layer.bias, bound, init_rng.generators)
        self.model.set_normalizer(*(t[self.rows] if per_trial else t for t in (obs, act, next_obs)))
        self.optimizer = TAdam(
            self.model.parameters(),
            lr=config.lr,
            k_dof=config.k_dof,
            n_batch_dims=1,
            fused=compile,
        )
        self._order_rng = rng(ORDER_STREAM)
        self.epochs_done = 0
        self.meta: TwinMetaOptimizer | None = None
        if config.meta_optimize:
            policy = BetaMetaPolicy(
                n_trials,
                config.meta.hidden,
                config.meta.init_concentration,
                config.meta.output_scale,
                generators=rng(POLICY_INIT_STREAM).generators,
            ).to(dtype=dtype, device=device)
            self.meta = TwinMetaOptimizer(
                self.model,
                self.optimizer,
                policy,
                meta_objective,
                config.meta,
                generators=rng(ALPHA_STREAM).generators,
            )

    def train_epoch(self, alpha_rows: Tensor) -> Tensor:
        """One pass over the training set for every row; ``[R, 2]`` epoch-mean L_mean, L_worst.

        ``alpha_rows [R]`` is each row's alpha (e.g. a grid of alphas in one batch). Unlike
        :meth:`run_epoch` it neither logs nor counts the epoch.

        Rows are independent: the per-row losses are summed before ``backward``, so each row's
        parameters receive only their own gradient, and t-Adam is per row (``n_batch_dims=1``).
        """
        # Before anything advances the trainer's state (its order generators).
        check_alpha(alpha_rows, self.rows.shape[0], "alpha_rows")
        b, n_batches, n = self.config.batch_size, self.n_batches, self._n
        perms = torch.stack(
            [torch.randperm(n, generator=g) for g in self._order_rng.generators]
        ).to(self.rows.device)
        n_rows = self.rows.shape[0]
        stats = torch.zeros(n_rows, 2, dtype=alpha_rows.dtype, device=self.rows.device)
        # Each minibatch as rows of the flattened data, [n_batches, R * b]: index_select of
        # those is several times faster than indexing [R, n, dim] by (row, sample) pairs. The
        # row gather makes the one copy of the epoch's order; offsets are added in place.
        flat = perms[:, : n_batches * b].view(self.n_trials, n_batches, b).transpose(0, 1)
        flat = flat[:, self.rows]
        if self._row_offsets is not None:
            flat += self._row_offsets[None, :, None]
        flat = flat.view(n_batches, -1)
        for j in range(n_batches):
            obs, act, next_obs = (
                t.index_select(0, flat[j]).view(n_rows, b, -1) for t in self._flat
            )
            # Unchecked: the batches are valid by construction, and each check would read a
            # tensor back from the device; the epoch's statistics are checked once below.
            loss, l = training_loss(  # noqa: E741
                self.config.loss,
                self.model.nll_unchecked(obs, act, next_obs),
                alpha_rows,
                self.config.beta,
            )
            self.optimizer.zero_grad(set_to_none=True)
            loss.sum().backward()
            self.optimizer.step()
            with torch.no_grad():
                stats += torch.stack([l.mean(dim=-1), l.amax(dim=-1)], dim=-1)
        if not all_finite(stats):
            raise ValueError(
                "the training loss is not finite: a dynamics model has diverged (its NLL "
                f"overflowed or became NaN); {DIVERGENCE_REMEDY}"
            )
        return stats / n_batches

    def run_epoch(self) -> EpochLog:
        """Train one epoch (with one meta-step when meta-optimising) and return its log."""
        self.epochs_done += 1
        dtype, device = self.model.output_layer.weight.dtype, self.rows.device
        if self.meta is not None:
            result = self.meta.epoch(self.train_epoch)
            return EpochLog(
                alpha_mean=result.alpha_mean,
                alpha_sample=result.alpha_sample,
                train_mean=result.train_stats[:, 0],
                train_worst=result.train_stats[:, 1],
                val_meta=result.val_meta,
                delta_meta=result.delta_meta,
            )
        fixed = self.config.alpha if self.config.loss in ("idmo", "spmo") else math.nan
        alpha = torch.full((self.n_trials,), fixed, dtype=dtype, device=device)
        # mean and worst ignore alpha; the NaN is only the log's "not defined". The log is of
        # each trial's first slot.
        stats = self.train_epoch(alpha.nan_to_num(0.0)[self.rows])[: self.n_trials]
        with torch.no_grad():
            val_meta = self.meta_objective(self.model, self.rows)[: self.n_trials]
        return EpochLog(
            alpha_mean=alpha,
            alpha_sample=alpha.clone(),
            train_mean=stats[:, 0],
            train_worst=stats[:, 1],
            val_meta=val_meta,
            delta_meta=torch.full_like(alpha, math.nan),
        )

    def train(self, n_epochs: int) -> list[EpochLog]:
        """Run ``n_epochs`` epochs; one :class:`EpochLog` per epoch."""
        return [self.run_epoch() for _ in range(n_epochs)]

    def state_dict(self) -> dict[str, Any]:
        """Everything that evolves while training, for a checkpoint between epochs.

        The model's parameters and buffers, t-Adam's state, the minibatch-order generators,
        the epoch counter and, when meta-optimising, the meta-optimiser's state
        (:meth:`~bumarl.dynamics.meta.TwinMetaOptimizer.state_dict`). The data, the
        meta-objective and the configuration are not saved: the trainer is rebuilt from them.
        """
        return {
            "epochs_done": self.epochs_done,
            **TRAINING_FORMAT,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "order_rng": self._order_rng.get_state(),
            "meta": None if self.meta is None else self.meta.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` into a trainer built with the same arguments."""
        if (state["meta"] is None) != (self.meta is None):
            raise ValueError("the state was saved with a different meta_optimize setting")
        if not is_this_training(state):
            # Its model and optimiser would load, and the run would go on under other dynamics.
            raise ValueError(
                f"the state was saved by {OTHER_TRAINING}, so this version cannot continue "
                "that training (the version that saved it can)"
            )
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self._order_rng.set_state(state["order_rng"])
        if self.meta is not None:
            self.meta.load_state_dict(state["meta"])
        self.epochs_done = int(state["epochs_done"])

    def evaluate(self, objective: MetaObjective) -> Tensor:
        """Score each trial's model with ``objective`` (e.g. on test data), ``[E]``.

        Slot 0 is scored: after a meta-optimised epoch the twins of a trial are identical
        (eq. 3.14). With ``n_slots > 1`` rows trained apart (a grid of alphas through
        :meth:`train_epoch`) the rows differ and only the first is scored here; score every
        row with ``objective(trainer.model, trainer.rows)``.
        """
        with torch.no_grad():
            return objective(self.model, self.rows)[: self.n_trials]
