"""Meta-optimised bias-variance trade-off of model learning (dissertation §3.5.2-3.5.3).

Two experiments, ``bumarl run meta-weighted`` and ``bumarl run meta-longterm``, train diagonal
Gaussian dynamics models (:mod:`bumarl.dynamics`) on the ``lunar`` or ``tag`` data set
(:mod:`bumarl.dynamics.data`, option ``data``) with the methods of §3.5.1:

- ``IDMO+MO`` / ``SPMO+MO``: loss eq. 3.7 / 3.8 with alpha meta-optimised by the twin
  meta-gradient (eq. 3.9-3.14), in the dissertation's form by default (one alpha sample per
  epoch, ``dL`` as printed); ``lunar.meta.n_alpha_samples`` / ``lunar.meta.normalize_dl`` (and
  the same under ``tag``) switch on the variance reductions of
  :class:`~bumarl.dynamics.meta.MetaConfig`;
- ``Mean`` / ``Worst``: the baselines ``L_mean`` (eq. 3.5) and ``L_worst`` (below eq. 3.7).

``meta-weighted`` (§3.5.2, Fig. 3.6-3.9) meta-optimises the weighted sum of eq. 3.17 for each
``w_wm`` of a grid (0, 0.05, ..., 1 in the paper); ``meta-longterm`` (§3.5.3, Fig. 3.10-3.25)
the long-term NLL of eq. 3.18 for horizons ``H = 1`` and ``H = 10``. A *setting* is one ``w_wm``
or one ``H``; the CSVs label it ``w_wm=0.25`` or ``H=10``, followed by `` agent=NAME`` on the
multi-agent ``tag`` data, where each agent (3 predators, 1 prey) has its own data set and its own
models (§3.5.1.2) and is reported separately, as its own data set.

Batching. For each agent, each method trains ``E = len(settings) * trials`` models as one
batch (:class:`~bumarl.dynamics.trainer.ModelTrainer`; trial ``e`` is setting ``e // trials``,
trial ``e % trials`` of it), so the ``w_wm`` sweep or both horizons advance in one vectorised
pass; the meta-objective gathers each model's own ``w_wm`` or ``H``. Methods differ in their
loss and so run as separate batches, with the same seed (``derive_seed(seed, k)`` for the k-th
agent, ``k = 0`` for lunar): model ``e`` of every method starts from the same weights and sees
the same minibatch order (common random numbers), so that the methods differ in their loss
alone. (The claims compare methods by Welch's two-sample test, as the dissertation's box plots
do, and leave this pairing unused: a paired test would have more power.) The
baselines' training does not depend on the setting, yet they too train one model per setting
and trial, which keeps this pairing in every setting for ~1/6 more compute
in ``meta-longterm``. Agents of ``tag`` differ in their observation size, hence one batch per
agent. Everything runs in float32 on ``device``; ``cuda`` is checked when the run starts (not in
the config, so that ``bumarl report`` of a GPU run works on a machine without one).

Checkpoints (:mod:`.checkpoint`) fall every ``checkpoint_every`` epochs inside an (agent, method)
unit, at Ctrl-C and after each unit: a stopped or killed run resumes from the last one (see
:meth:`_MetaExperiment.run`).

Outputs (SPEC §6): ``epochs.csv`` (one row per model and epoch; besides the contract's columns,
``delta_meta``, the ``dL`` of eq. 3.13) and ``scores.csv`` (one row per model after training):
``alpha`` is the learned ``E[pi]``; ``test_meta`` the setting's meta-objective on the test split
(eq. 3.17, utopia-shifted, or eq. 3.18, the mean NLL at step H); ``test_mean`` / ``test_worst``
and ``train_mean`` / ``train_worst`` the utopia-shifted ``L_mean`` / ``L_worst`` (eq. 3.5-3.6)
over the whole test / training split;
``test_nll_mean`` / ``test_nll_max`` the raw NLL's mean and maximum over the test split. Both
kinds are kept because the utopia point is each model's own best sample, so shifted losses of
different models are not on one scale.

Claims, from the CSVs alone, per method and agent. "Final" values are means over each
method's last ``last_epochs`` epochs (§3.5.2.1: "the values obtained in the final five epochs";
in a partial run's report, the last epochs it has reached, which the statement names). Every
claim needs a one-sided p < 0.05 besides what the dissertation states, so that a difference or
trend that chance gives often does not hold:

- meta-weighted: Spearman's rho between ``w_wm`` and the trial-mean final ``alpha`` > 0.8
  (Fig. 3.6/3.8); the final training ``L_mean`` rises and ``L_worst`` falls with ``w_wm`` on
  the training split, where the dissertation's loss figures are computed (§3.5.3.2): the
  epoch-mean minibatch losses of ``epochs.csv``, the values logged in training that the
  dissertation's figures show; the final models' losses over the whole training split
  (``scores.csv``) are stated beside them. Each
  trend's p is Spearman's one-sided permutation p over the settings, exact for up to 9 (so no
  trend over fewer than 4 settings can hold) and a seeded Monte Carlo estimate beyond (the
  paper's 21). The test split's rho (``scores.csv``) is stated too, of the shifted
  losses and of the raw NLL's mean and maximum. SPEC §5 item 5: Fig. 3.7's caption has the
  opposite directions; the text's are checked.
- meta-longterm, at the largest horizon (10 in the paper): SPMO+MO's ``test_meta`` below
  IDMO+MO's and below Mean's (one-sided Welch over trials; Fig. 3.11 / 3.13, on tag 3.19 /
  3.21), and the final ``E[alpha]`` of SPMO+MO and of IDMO+MO above 0.5, their starting value
  (one-sided one-sample t-test over trials; Fig. 3.10, on tag 3.18: "in both the SPMO+MO and
  IDMO+MO cases, alpha converged to around 1", §3.5.3.1).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from bumarl.analysis import figures_meta as figs
from bumarl.analysis.stats import (
    Alternative,
    Claim,
    one_sample_ttest,
    present,
    spearman,
    spearman_rho,
    welch_ttest,
)
from bumarl.analysis.tables import CsvAppender, RowCheck, Table, read_csv_lines, shortened
from bumarl.config import (
    MAX_THREADS,
    MAX_TRANSITIONS,
    MAX_TRIALS,
    MIN_TRANSITIONS,
    ConfigError,
    check_unique,
    param,
    validate,
)
from bumarl.dynamics.data import (
    LAYOUTS,
    MIN_EPISODES,
    DataFileError,
    Split,
    Transitions,
    dataset,
    split_by_episode,
    windows,
)
from bumarl.dynamics.losses import DIVERGENCE_REMEDY
from bumarl.dynamics.meta import (
    MetaObjective,
    longterm_objective,
    nll_statistics,
    weighted_objective,
)
from bumarl.dynamics.model import GaussianDynamicsModel
from bumarl.dynamics.trainer import (
    OTHER_TRAINING,
    TRAINING_FORMAT,
    EpochLog,
    ModelTrainer,
    TrainerConfig,
    is_this_training,
)
from bumarl.errors import RunError, StopRequested
from bumarl.experiments import checkpoint
from bumarl.rng import derive_seed

METHODS: dict[str, tuple[str, bool]] = {
    "SPMO+MO": ("spmo", True),
    "IDMO+MO": ("idmo", True),
    "Mean": ("mean", False),
    "Worst": ("worst", False),
}
"""Method name -> (``TrainerConfig.loss``, ``meta_optimize``)."""
MO_METHODS = ("IDMO+MO", "SPMO+MO")
DATA_SETS = tuple(LAYOUTS)
"""The data sets of chapter 3 (``lunar``, ``tag``); each has a model-learning section of its own
in the config."""

FIGURES = {
    "lunar": {
        "alpha": "3.6",
        "losses": "3.7",
        "alpha_H10": "3.10",
        "IDMO+MO": "3.11",
        "Mean": "3.13",
    },
    "tag": {
        "alpha": "3.8",
        "losses": "3.9",
        "alpha_H10": "3.18",
        "IDMO+MO": "3.19",
        "Mean": "3.21",
    },
}
"""The dissertation's figure of each claim, per data set: the sweep's alpha and losses, and at
H = 10 alpha and the box plots of SPMO+MO against IDMO+MO and against Mean."""


def _figure(cfg: MetaWeightedConfig | MetaLongtermConfig, key: str) -> str:
    """``"Fig. N"``, the figure of claim ``key`` on the run's data set, for its statement."""
    return f"Fig. {FIGURES[cfg.data][key]}"


EPOCH_COLUMNS = [
    "method",
    "setting",
    "trial",
    "epoch",
    "alpha_mean",
    "alpha_sample",
    "train_mean",
    "train_worst",
    "val_meta",
    "delta_meta",
]
# scores.csv: the final model of each (method, setting, trial) (after eq. 3.14 the surviving
# twin; no selection on validation); alpha is E[pi] after the last meta-step (empty for Mean
# and Worst), train_* over the whole training split, test_* on the test split.
SCORE_COLUMNS = [
    "method",
    "setting",
    "trial",
    "alpha",
    "test_mean",
    "test_worst",
    "test_meta",
    "train_mean",
    "train_worst",
    "test_nll_mean",
    "test_nll_max",
]
CSVS = ("epochs.csv", "scores.csv")
"""The run's CSVs: checkpointed as they grow, read back for the report."""
TEXT_COLUMNS: dict[str, tuple[str, ...] | None] = {"method": None, "setting": None}
"""The label columns of both CSVs; every other column holds numbers (what ``bumarl report``
checks of a CSV, naming the line and column of a bad cell). Their values are checked against
the run's config, with the rest of each row (:meth:`_MetaExperiment.read_tables`)."""
W_WM_PAPER = tuple(round(0.05 * k, 2) for k in range(21))
"""w_wm = 0, 0.05, ..., 1 (§3.5.2)."""


@dataclass(frozen=True)
class MetaExperimentConfig:
    """What both chapter-3 experiments share (§3.5.1; Tables 3.3 and 3.4)."""

    trials: int = param(
        10, "independent trials per method and setting (§3.5.1: 10)", low=1, high=MAX_TRIALS
    )
    epochs: int = param(200, "training epochs per trial (§3.5.1: 200)", low=1)
    seed: int = param(0, "seed of the models' initialisation, minibatch order and alphas", low=0)
    data: str = param("lunar", "data set: lunar (§3.5.1.1) or tag (§3.5.1.2)", choices=DATA_SETS)
    data_seed: int = param(
        0, "seed of the data set and its episode split (one data set for all trials)", low=0
    )
    n_transitions: int | None = param(
        None,
        "transitions per agent (None: the dissertation's 70,394 lunar / 30,000 tag)",
        low=MIN_TRANSITIONS,
        high=MAX_TRANSITIONS,
    )
    last_epochs: int = param(
        5, "final epochs averaged for final alpha and losses (§3.5.2.1: five)", low=1
    )
    checkpoint_every: int = param(
        10, "epochs between checkpoints (and at the end of each method)", low=1
    )
    device: str = param(
        "cpu", "torch device (cuda only where torch finds a GPU)", choices=("cpu", "cuda")
    )
    compile: bool = param(
        False,
        "fuse t-Adam's step with torch.compile (needs a C++ compiler, on cuda Triton; "
        "without, a warning and the eager step; see benchmarks/model_sweep.py --compile)",
    )
    threads: int = param(
        1,
        "torch CPU threads (measured on 2 cores: a second thread gains ~20 % when the machine "
        "is idle and costs up to 20x when another process holds a core)",
        low=1,
        high=MAX_THREADS,
    )
    lunar: TrainerConfig = param(
        TrainerConfig(),
        "model learning on lunar (Table 3.3); loss, alpha and meta_optimize are set per method",
    )
    tag: TrainerConfig = param(
        TrainerConfig(lr=1e-5, batch_size=32),
        "model learning on tag (Table 3.4); loss, alpha and meta_optimize are set per method",
    )

    def check_relations(self, prefix: str) -> None:
        """Each method sets ``loss``, ``alpha`` and ``meta_optimize`` (METHODS): a value given
        in ``lunar`` or ``tag`` would be silently ignored."""
        default = TrainerConfig()
        for section in DATA_SETS:
            for key in ("loss", "alpha", "meta_optimize"):
                if getattr(getattr(self, section), key) != getattr(default, key):
                    raise ConfigError(
                        f"{prefix}{section}.{key} is set by each method ({', '.join(METHODS)}); "
                        f"leave it at {getattr(default, key)!r} and choose with 'methods'"
                    )


@dataclass(frozen=True)
class MetaWeightedConfig(MetaExperimentConfig):
    """``bumarl run meta-weighted``: eq. 3.17 for every ``w_wm`` of a grid (§3.5.2)."""

    methods: tuple[str, ...] = param(MO_METHODS, "methods to run", choices=MO_METHODS)
    w_wm: tuple[float, ...] = param(
        W_WM_PAPER, "priorities of the worst loss in eq. 3.17", low=0.0, high=1.0
    )

    def check_relations(self, prefix: str) -> None:
        super().check_relations(prefix)
        check_unique(self, prefix, "methods", "w_wm")
        # Two values that the results label alike (w_wm_label) would be pooled.
        labels: dict[str, float] = {}
        for w in self.w_wm:
            other = labels.setdefault(w_wm_label(w), w)
            if other != w:
                raise ConfigError(
                    f"{prefix}w_wm values {other!r} and {w!r} are both labelled "
                    f"{w_wm_label(w)} in the results; use values that differ within 6 "
                    "significant digits"
                )

    @property
    def setting_labels(self) -> list[str]:
        """The CSVs' labels of the settings, in the order of the batch (``e // trials``)."""
        return [w_wm_label(w) for w in self.w_wm]


def w_wm_label(w: float) -> str:
    """The CSVs' label of the setting ``w_wm = w``."""
    return f"w_wm={w:g}"


@dataclass(frozen=True)
class MetaLongtermConfig(MetaExperimentConfig):
    """``bumarl run meta-longterm``: eq. 3.18 for every horizon ``H`` (§3.5.3)."""

    methods: tuple[str, ...] = param(tuple(METHODS), "methods to run", choices=tuple(METHODS))
    horizons: tuple[int, ...] = param((1, 10), "horizons H of eq. 3.18", low=1)

    def check_relations(self, prefix: str) -> None:
        super().check_relations(prefix)
        check_unique(self, prefix, "methods", "horizons")

    @property
    def setting_labels(self) -> list[str]:
        """The CSVs' labels of the settings, in the order of the batch (``e // trials``)."""
        return [f"H={h}" for h in self.horizons]


# -- data ----------------------------------------------------------------------------------------
def load_agents(cfg: MetaExperimentConfig) -> dict[str, Split]:
    """Each agent's data set of ``cfg.data``, split 70/21/9 by episode (§3.5.1).

    Raises :class:`RunError` when an agent's data hold fewer episodes than the split needs
    (:data:`~bumarl.dynamics.data.MIN_EPISODES`), and the data module's ``DataFileError`` for a
    broken cached file.
    """
    data = dataset(cfg.data, seed=cfg.data_seed, n_transitions=cfg.n_transitions)
    for agent, part in data.items():
        episodes = len(np.unique(part.episode))
        if episodes < MIN_EPISODES:
            raise RunError(
                f"n_transitions={len(part)} gives {episodes} {cfg.data} episode(s) for "
                f"{agent}; the split by episode needs at least {MIN_EPISODES}: raise "
                "n_transitions"
            )
    return {name: split_by_episode(t, cfg.data_seed) for name, t in data.items()}


class SplitError(ValueError):
    """A data split on which the meta-objective is not defined (no window of a horizon fits)."""


def _windows(part: Transitions, horizon: int, device: torch.device) -> tuple[Tensor, Tensor]:
    obs, act = windows(part, horizon)
    if len(obs) == 0:
        _, lengths = np.unique(part.episode, return_counts=True)
        longest = int(lengths.max()) if lengths.size else 0
        raise SplitError(
            f"no window of H={horizon} fits in its {lengths.size} episode(s) (the longest has "
            f"{longest} transitions): lower the horizons or raise n_transitions"
        )
    return torch.as_tensor(obs, device=device), torch.as_tensor(act, device=device)


def per_setting(objectives: Sequence[MetaObjective], n_trials: int) -> MetaObjective:
    """One objective per setting, combined: trial ``e`` is scored by ``objectives[e // n_trials]``.

    Every objective scores every row (a batched model has no cheaper subset) and each row keeps
    its own setting's value; a loop over settings, not over models.
    """

    def objective(model: GaussianDynamicsModel, rows: Tensor) -> Tensor:
        values = torch.stack([f(model, rows) for f in objectives])  # [S, R]
        return values.gather(0, (rows // n_trials).unsqueeze(0)).squeeze(0)

    return objective


# -- running -------------------------------------------------------------------------------------
def _check_finite_scores(
    method: str, settings: Sequence[str], n_trials: int, **scores: np.ndarray
) -> None:
    """Raise ValueError naming the model whose score is not finite, before its row is written:
    the results contract holds no infinities, and a diverged model (whose open-loop rollout
    of eq. 3.18 overflowed, say, which scores +inf) fails the run loudly instead."""
    for what, values in scores.items():
        bad = np.flatnonzero(~np.isfinite(values.reshape(len(values), -1)).all(axis=1))
        if bad.size:
            e = int(bad[0])
            raise ValueError(
                f"{method}, {settings[e // n_trials]}, trial {e % n_trials}: the {what} is not "
                "finite: its dynamics model diverged (e.g. its open-loop rollout overflowed); "
                f"{DIVERGENCE_REMEDY}"
            )


def _epoch_rows(
    method: str, settings: Sequence[str], n_trials: int, epoch: int, log: EpochLog
) -> list[list[Any]]:
    cols = [
        getattr(log, c).cpu().numpy()
        for c in ("alpha_mean", "alpha_sample", "train_mean", "train_worst", "val_meta")
    ]
    _check_finite_scores(method, settings, n_trials, **{"validation meta-objective": cols[-1]})
    delta = log.delta_meta.cpu().numpy()
    return [
        [method, settings[e // n_trials], e % n_trials, epoch, *(c[e] for c in cols), delta[e]]
        for e in range(len(settings) * n_trials)
    ]


ObjectiveFactory = Callable[[Transitions, torch.device], MetaObjective]
"""``(data split, device) -> meta-objective`` of the ``E = settings x trials`` layout."""
SaveUnit = Callable[[dict[str, Any]], None]
"""Saves a checkpoint of an unfinished unit, ``{"epoch": epochs done, "trainer": state}``."""


def run_method(
    cfg: MetaExperimentConfig,
    method: str,
    split: Split,
    settings: Sequence[str],
    make_objective: ObjectiveFactory,
    seed: int,
    epoch_csv: CsvAppender,
    bar: tqdm | None = None,
    stop: Sequence[bool] = (False,),
    save: SaveUnit | None = None,
    resume: dict[str, Any] | None = None,
) -> list[list[Any]]:
    """Train ``method`` for every setting and trial as one batch; returns its ``scores.csv`` rows.

    Appends one ``epochs.csv`` row per model and epoch while it trains. Every
    ``cfg.checkpoint_every`` epochs (except after the last, which the caller's end-of-unit
    checkpoint covers) it calls ``save`` with the epochs done and the trainer's state; once
    ``stop[0]`` is set (by :func:`~bumarl.experiments.checkpoint.stop_on_interrupt`) it saves
    after the epoch and raises :class:`~bumarl.errors.StopRequested`.
    ``resume``: such a saved state, from which training continues with the next epoch.
    """
    validate(cfg)  # also a config built directly, as the components do
    device = torch.device(cfg.device)
    loss, meta_optimize = METHODS[method]
    base: TrainerConfig = getattr(cfg, cfg.data)
    config = replace(base, loss=loss, meta_optimize=meta_optimize)
    n_models = len(settings) * cfg.trials
    trainer = ModelTrainer(
        split.train.tensors(device),
        make_objective(split.val, device),
        config,
        n_trials=n_models,
        seed=seed,
        device=device,
        compile=cfg.compile,
    )
    if resume is not None:
        trainer.load_state_dict(resume["trainer"])
        if trainer.epochs_done != int(resume["epoch"]):
            raise checkpoint.CheckpointError("the checkpoint's epoch and trainer state disagree")
    for epoch in range(trainer.epochs_done, cfg.epochs):
        log = trainer.run_epoch()
        epoch_csv.extend(_epoch_rows(method, settings, cfg.trials, epoch, log))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(
                method=method,
                alpha=f"{log.alpha_mean.nanmean():.3f}",
                val_meta=f"{log.val_meta.mean():.3g}",
            )
        done = epoch + 1
        due = done % cfg.checkpoint_every == 0 and done < cfg.epochs
        if save is not None and (due or stop[0]):
            save({"epoch": done, "trainer": trainer.state_dict()})
        if stop[0]:
            # The command adds where the checkpoint is and how to continue.
            how = "" if save is not None else ": no checkpoint was saved"
            raise StopRequested(f"stopped in {method} after epoch {done} of {cfg.epochs}{how}")
    if trainer.meta is not None:
        with torch.no_grad():
            alpha = trainer.meta.policy.mean().cpu().numpy()
    else:
        alpha = np.full(n_models, math.nan)
    test = trainer.evaluate(nll_statistics(split.test.tensors(device))).cpu().numpy()
    train = trainer.evaluate(nll_statistics(split.train.tensors(device))).cpu().numpy()
    test_meta = trainer.evaluate(make_objective(split.test, device)).cpu().numpy()
    _check_finite_scores(
        method,
        settings,
        cfg.trials,
        **{"test NLL statistics": test, "training NLL statistics": train, "test score": test_meta},
    )
    return [
        [
            method,
            settings[e // cfg.trials],
            e % cfg.trials,
            alpha[e],
            test[e, 2],
            test[e, 3],
            test_meta[e],
            train[e, 2],
            train[e, 3],
            test[e, 0],
            test[e, 1],
        ]
        for e in range(n_models)
    ]


# -- claims --------------------------------------------------------------------------------------
def _trend(
    table: Table, column: str, method: str, settings: Sequence[str], mask: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """Per setting, the trial mean of the per-trial mean of ``column``; and the w_wm values.
    A setting without rows yet (a partial run's report) gets NaN, which the claims skip."""
    w = np.array([float(figs.parse_setting(s)["w_wm"]) for s in settings])
    per_setting = [figs.per_trial(table, column, method, s, mask) for s in settings]
    means = np.array([_trial_mean(x)[0] for x in per_setting])
    return w, means


def _trial_mean(x: np.ndarray) -> tuple[float, int]:
    """The mean of the trials' values that are not NaN (empty cells, trials not reached) and
    their number: the sample that the statistics test (:func:`~bumarl.analysis.stats.present`)."""
    values = present(x)
    return (float(values.mean()) if values.size else math.nan), int(values.size)


SIGNIFICANCE = 0.05
"""Every trend and comparison claim also needs its one-sided p below this."""
_WEIGHTED_CLAIMS = {
    "alpha_rises_with_w_wm": ("E[alpha] rises with w_wm", 0.8),
    "mean_loss_rises_with_w_wm": ("the mean loss rises with w_wm", SIGNIFICANCE),
    "worst_loss_falls_with_w_wm": ("the worst loss falls with w_wm", SIGNIFICANCE),
}
"""Each ``meta-weighted`` claim's statement in brief (where it is not evaluated) and threshold:
rho for the alpha trend (0.8), the one-sided p for the loss trends."""


def _weighted_not_evaluated(name: str, key: str, method_at: str, reason: str) -> Claim:
    what, threshold = _WEIGHTED_CLAIMS[name]
    return Claim.not_evaluated(f"{name}{key}", f"{method_at}: {what}", reason, threshold)


def _settings_by_agent(settings: Sequence[str], data: str) -> dict[str, list[str]]:
    """Per agent of data set ``data`` (``""`` on single-agent data), the labels of
    ``settings`` that the run writes (:func:`agent_labels`): the claims of every agent are
    stated, also of one that a partial run has not reached yet."""
    agents = list(LAYOUTS[data])
    return {("" if len(agents) == 1 else a): agent_labels(settings, a, agents) for a in agents}


def _too_few_settings(n: int) -> str:
    """Why a trend over ``n < 2`` w_wm settings is not evaluated."""
    if n == 0:
        return "no setting has reached its final epochs yet"
    return "a trend needs at least 2 w_wm settings with values, and there is 1"


def _missing_reason(
    cfg: MetaWeightedConfig | MetaLongtermConfig, method: str, of: str, started: bool = False
) -> str:
    """Why a claim on ``method`` (``of``: for which agent) is not evaluated: the run's methods
    leave it out, or a partial run has not reached it yet, or (``started``: it has epochs but
    no scores yet) not finished it."""
    if method in cfg.methods:
        return f"the run has not {'finished' if started else 'reached'} {method}{of} yet"
    return f"the run has no {method}{of}"


def _epochs_phrase(first: int, last: int) -> str:
    """The final epochs a claim averages, as its statement names them."""
    n = last - first + 1
    return f"the mean of its last {n} epoch{'s' if n > 1 else ''}, {first}-{last}"


def weighted_claims(cfg: MetaWeightedConfig, epochs: Table, scores: Table) -> list[Claim]:
    """Claims of ``meta-weighted`` (module docstring), per method and agent, from the CSVs.

    A trend over the w_wm settings is a Spearman correlation of the settings' trial means with
    its one-sided p (exact for up to 9 settings, :func:`~bumarl.analysis.stats.spearman`), so
    that a rank order that chance would give often (few settings, a flat E[alpha]) does not
    hold: with fewer than 4 settings no trend can reach p < 0.05.
    """
    claims = []
    for agent, settings in _settings_by_agent(cfg.setting_labels, cfg.data).items():
        methods_run = figs.methods(epochs, settings)
        at = f", agent {agent}" if agent else ""
        of = f" for agent {agent}" if agent else ""
        for method in [m for m in MO_METHODS if m not in methods_run]:
            key = f"[{method}{', ' + agent if agent else ''}]"
            reason = _missing_reason(cfg, method, of)
            claims += [
                _weighted_not_evaluated(name, key, f"{method}{at}", reason)
                for name in _WEIGHTED_CLAIMS
            ]
        for method in [m for m in methods_run if m in MO_METHODS]:
            key = f"[{method}{', ' + agent if agent else ''}]"
            final, first, last = figs.final_window(epochs, method, cfg.last_epochs, settings)
            over = _epochs_phrase(first, last)
            w, alpha = _trend(epochs, "alpha_mean", method, settings, final)
            # A partial run's settings without rows yet are NaN: left out, as by spearman.
            w, alpha = w[np.isfinite(alpha)], alpha[np.isfinite(alpha)]
            if len(w) < 2:
                claims.append(
                    _weighted_not_evaluated(
                        "alpha_rises_with_w_wm", key, f"{method}{at}", _too_few_settings(len(w))
                    )
                )
            else:
                threshold = _WEIGHTED_CLAIMS["alpha_rises_with_w_wm"][1]
                rho, p = spearman(w, alpha, alternative="greater")
                lo, hi = np.argmin(w), np.argmax(w)
                claims.append(
                    Claim(
                        f"alpha_rises_with_w_wm{key}",
                        f"{method}{at}: the final E[alpha] ({over}, trial mean) rises with "
                        f"w_wm ({_figure(cfg, 'alpha')}): from {alpha[lo]:.3f} at "
                        f"w_wm={w[lo]:g} to {alpha[hi]:.3f} at w_wm={w[hi]:g}; one-sided "
                        f"Spearman p = {p:.3g}, which must also be < {SIGNIFICANCE:g}",
                        f"Spearman rho(w_wm, final alpha) over {len(w)} settings (holds if "
                        f"rho > {threshold:g} and its one-sided p < {SIGNIFICANCE:g})",
                        rho,
                        threshold,
                        rho > threshold and p < SIGNIFICANCE,
                    )
                )
            trends: tuple[tuple[str, str, str, Alternative], ...] = (
                ("mean", "mean", "rises", "greater"),
                ("worst", "max", "falls", "less"),
            )
            for column, raw, word, side in trends:
                w, train = _trend(epochs, f"train_{column}", method, settings, final)
                _, whole = _trend(scores, f"train_{column}", method, settings, None)
                _, test = _trend(scores, f"test_{column}", method, settings, None)
                _, test_raw = _trend(scores, f"test_nll_{raw}", method, settings, None)
                n_settings = present(train).size  # an inf ranks, as in spearman
                name = f"{column}_loss_{word}_with_w_wm"
                if n_settings < 2:
                    reason = _too_few_settings(n_settings)
                    claims.append(_weighted_not_evaluated(name, key, f"{method}{at}", reason))
                    continue
                rho, p = spearman(w, train, alternative=side)
                claims.append(
                    Claim(
                        f"{name}{key}",
                        f"{method}{at}: the {column} loss {word} with w_wm on the training "
                        f"split ({over}: minibatch L_{column}, {_figure(cfg, 'losses')}, "
                        f"SPEC §5 item 5): rho = {rho:+.3f}; the final models' L_{column} over "
                        f"the whole training split rho = {spearman_rho(w, whole):+.3f}; on the "
                        f"test split (whole split, final models) rho = "
                        f"{spearman_rho(w, test):+.3f} for the shifted L_{column} and "
                        f"{spearman_rho(w, test_raw):+.3f} for the raw NLL's {raw}",
                        f"one-sided Spearman p of rho(w_wm, training L_{column}) over "
                        f"{n_settings} settings",
                        p,
                        SIGNIFICANCE,
                        p < SIGNIFICANCE,
                    )
                )
    return claims


def _below_not_evaluated(horizon: int, agent: str, other: str, reason: str) -> Claim:
    """The claim "SPMO+MO's test meta-objective is below ``other``'s", not evaluated."""
    return Claim.not_evaluated(
        f"H{horizon}_spmo_below_{other.split('+')[0].lower()}{f'[{agent}]' if agent else ''}",
        f"H = {horizon}{f', agent {agent}' if agent else ''}: SPMO+MO's test meta-objective is "
        f"below {other}'s",
        reason,
        SIGNIFICANCE,
    )


def longterm_claims(cfg: MetaLongtermConfig, epochs: Table, scores: Table) -> list[Claim]:
    """Claims of ``meta-longterm`` (module docstring) at the largest horizon, per agent."""
    claims: list[Claim] = []
    for agent, settings in _settings_by_agent(cfg.setting_labels, cfg.data).items():
        methods_run = figs.methods(scores, settings)
        begun = figs.methods(epochs, settings)  # with epochs, perhaps no scores yet
        of = f" for agent {agent}" if agent else ""
        horizon = max(int(figs.parse_setting(s)["H"]) for s in settings)
        (setting,) = (s for s in settings if int(figs.parse_setting(s)["H"]) == horizon)
        at = f", agent {agent}" if agent else ""
        suffix = f"[{agent}]" if agent else ""
        spmo = figs.per_trial(scores, "test_meta", "SPMO+MO", setting)
        for other in ("IDMO+MO", "Mean"):
            missing = next((m for m in ("SPMO+MO", other) if m not in methods_run), None)
            if missing is not None:
                reason = _missing_reason(cfg, missing, of, missing in begun)
                claims.append(_below_not_evaluated(horizon, agent, other, reason))
                continue
            rival = figs.per_trial(scores, "test_meta", other, setting)
            _, p = welch_ttest(spmo, rival, alternative="less")
            (spmo_mean, _), (rival_mean, _) = _trial_mean(spmo), _trial_mean(rival)
            fig = f" ({_figure(cfg, other)})" if horizon == 10 else ""
            claims.append(
                Claim(
                    f"H{horizon}_spmo_below_{other.split('+')[0].lower()}{suffix}",
                    f"H = {horizon}{at}: SPMO+MO's test meta-objective (eq. 3.18, "
                    f"{spmo_mean:.4g}) is below {other}'s ({rival_mean:.4g}){fig}",
                    "one-sided Welch t-test p over trials",
                    p,
                    SIGNIFICANCE,
                    p < SIGNIFICANCE,
                )
            )
        alpha_fig = f" ({_figure(cfg, 'alpha_H10')})" if horizon == 10 else ""
        # SPMO+MO's claim first, and under its id from before IDMO+MO's was added
        for method, prefix in (("SPMO+MO", ""), ("IDMO+MO", "idmo_")):
            name = f"H{horizon}_{prefix}alpha_above_half{suffix}"
            if method not in methods_run:
                claims.append(
                    Claim.not_evaluated(
                        name,
                        f"H = {horizon}{at}: {method}'s final E[alpha] exceeds 0.5",
                        _missing_reason(cfg, method, of, method in begun),
                        SIGNIFICANCE,
                    )
                )
                continue
            final, first, last = figs.final_window(epochs, method, cfg.last_epochs, settings)
            alpha = figs.per_trial(epochs, "alpha_mean", method, setting, final)
            _, p = one_sample_ttest(alpha, 0.5, alternative="greater")
            alpha_mean, n_trials = _trial_mean(alpha)
            claims.append(
                Claim(
                    name,
                    f"H = {horizon}{at}: {method}'s final E[alpha] ({_epochs_phrase(first, last)}; "
                    f"trial mean {alpha_mean:.3f}) exceeds 0.5, its starting value{alpha_fig}",
                    f"one-sided one-sample t-test p over {n_trials} trials of the final E[alpha] "
                    "against 0.5",
                    p,
                    SIGNIFICANCE,
                    p < SIGNIFICANCE,
                )
            )
    return claims


# -- the report's checks of the CSVs -------------------------------------------------------------
_REQUIRED: dict[str, tuple[str, ...]] = {
    "epochs.csv": tuple(EPOCH_COLUMNS[:-1]),  # delta_meta is not in the contract (SPEC §6)
    "scores.csv": tuple(SCORE_COLUMNS[:7]),
}
"""The contract's columns of each CSV (SPEC §6), which the report needs."""


def agent_labels(settings: Sequence[str], agent: str, agents: Sequence[str]) -> list[str]:
    """The CSVs' setting labels of ``agent``'s units: the settings themselves on single-agent
    data, else each followed by `` agent=NAME``."""
    return list(settings) if len(agents) == 1 else [f"{s} agent={agent}" for s in settings]


def _setting_labels(settings: Sequence[str], data: str, field: str) -> tuple[list[str], str]:
    """The setting labels the run writes (:func:`agent_labels` for every agent of the data
    set) and what is allowed, for a message (``field``: the config's list of settings)."""
    by_agent = _settings_by_agent(settings, data)
    labels = [label for group in by_agent.values() for label in group]
    if len(by_agent) == 1:
        return labels, f"{shortened(settings, quote=True)} ({field} in config.yaml)"
    key, values = figs.setting_values(settings)
    return labels, (
        f"'{key}=X agent=A', X in {shortened(values)} ({field} in config.yaml), A in "
        f"{shortened(list(by_agent), limit=4)} ({data}'s agents)"
    )


def _check_rows(cfg: Any, labels: tuple[list[str], str], check: RowCheck, epochs: bool) -> None:
    """``epochs.csv`` (``epochs``) or ``scores.csv``: the run's methods and setting labels,
    trial (and epoch) ids within the config's ranges, alpha in [0, 1] (empty only for Mean and
    Worst, which learn none), one row per (method, setting, trial[, epoch]). Losses are not
    bounded (the raw NLL is any real number)."""
    names, rule = labels
    table = check.table
    check.labels("method", cfg.methods, "methods in config.yaml")
    check.labels("setting", names, rule=rule)
    check.ids("trial", cfg.trials, "trials")
    no_alpha = ~np.isin(table["method"], MO_METHODS)
    for column in ("alpha_mean", "alpha_sample") if epochs else ("alpha",):
        check.numbers(column, 0.0, 1.0, "a weight", no_alpha, "for Mean and Worst")
    key: tuple[str, ...] = ("method", "setting", "trial")
    if epochs:
        check.ids("epoch", cfg.epochs, "epochs")
        key += ("epoch",)
    check.unique(key)  # settings have distinct labels (MetaWeightedConfig.check_relations)


# -- experiments ---------------------------------------------------------------------------------
class _MetaExperiment(ABC):
    """What both experiments share; they differ in their settings, objective, claims, figures."""

    name: ClassVar[str]
    description: ClassVar[str]
    config_class: ClassVar[type[MetaExperimentConfig]]
    presets: ClassVar[dict[str, dict[str, Any]]]
    settings_field: ClassVar[str]
    """The config's list of settings, for messages."""
    needed: ClassVar[dict[str, tuple[str, ...]]] = {}
    """Columns beyond the contract's (:data:`_REQUIRED`) that the claims read, per CSV."""
    # tag trains one model set per agent (4) at half lunar's minibatch size: ~8x the work per
    # transition, so its quick budget has a quarter of the transitions (the README's
    # Performance table gives the measured times).
    data_presets: ClassVar[dict[str, dict[str, dict[str, Any]]]] = {
        "quick": {"tag": {"n_transitions": 2_500}}
    }

    def unused_sections(self, cfg: Any) -> dict[str, str]:
        """The model-learning section of the data set not chosen (``tag`` on lunar, and back),
        with why: its values would be ignored (:func:`bumarl.experiments.base.resolve_config`
        refuses a ``--set`` into it)."""
        return {
            other: f"the {other} section is not used with data={cfg.data}; set {cfg.data}.<key>"
            for other in DATA_SETS
            if other != cfg.data
        }

    @abstractmethod
    def objective(self, cfg: Any, part: Transitions, device: torch.device) -> MetaObjective:
        """The meta-objective of every model of the batch, on the data ``part``."""

    def read_tables(self, out: Path, cfg: Any, unfinished: bool = False) -> tuple[Table, Table]:
        """``epochs.csv`` and ``scores.csv`` of the run in ``out``, every row checked against
        the run's ``config.yaml`` (:func:`_check_rows`): a row this run cannot have written
        raises ValueError naming its file, line, column and what is allowed. A partial run's
        rows (fewer epochs, later units missing) pass; ``unfinished``: see
        :meth:`bumarl.experiments.base.Experiment.read_tables`."""
        labels = _setting_labels(cfg.setting_labels, cfg.data, self.settings_field)
        tables = []
        for name, columns in (("epochs.csv", EPOCH_COLUMNS), ("scores.csv", SCORE_COLUMNS)):
            required = _REQUIRED[name] + self.needed.get(name, ())
            table, lines = read_csv_lines(out / name, TEXT_COLUMNS, required, columns, unfinished)
            rows, per_epoch = RowCheck(out / name, table, lines), name == "epochs.csv"
            _check_rows(cfg, labels, rows, per_epoch)
            if not unfinished:
                rows.complete(
                    len(cfg.methods)
                    * len(labels[0])
                    * cfg.trials
                    * (cfg.epochs if per_epoch else 1),
                    "methods x settings x trials" + (" x epochs" if per_epoch else ""),
                )
            tables.append(table)
        epochs, scores = tables
        return epochs, scores

    def check(self, cfg: Any) -> None:
        """What the config alone cannot know, before the run writes anything: whether this
        machine has the device it names, whether the data set can be read (a cached file must
        be intact, :class:`~bumarl.dynamics.data.DataFileError`) and split by episode (at least
        3 episodes), and whether each agent's splits serve the run: a training split that fills
        a minibatch, and validation and test splits on which the meta-objective is defined
        (for eq. 3.18, an episode long enough for a window of every horizon). A data set not
        yet cached is generated here, once."""
        if cfg.device == "cuda" and not torch.cuda.is_available():
            raise ConfigError("device='cuda' but torch finds no GPU; allowed here: 'cpu'")
        try:
            agents = load_agents(cfg)
        except DataFileError as e:
            raise RunError(str(e)) from None
        batch_size = getattr(cfg, cfg.data).batch_size
        for agent, split in agents.items():
            if len(split.train) < batch_size:
                raise RunError(
                    f"{agent}'s training split holds {len(split.train)} transitions, fewer than "
                    f"one minibatch ({cfg.data}.batch_size={batch_size}): raise n_transitions "
                    f"or lower {cfg.data}.batch_size"
                )
            for name, piece in (("validation", split.val), ("test", split.test)):
                try:
                    self.objective(cfg, piece, torch.device("cpu"))
                except SplitError as e:  # the split's own problem; other errors are not the data's
                    raise RunError(
                        f"{agent}'s {name} split ({len(piece)} transitions): {e}"
                    ) from None

    def check_resume(self, state: dict[str, Any]) -> None:
        """Refuse (CheckpointError) a checkpoint of an earlier version, whose models trained
        their log-variance bounds: continued here, the run's units would follow two dynamics."""
        if not is_this_training(state):
            raise checkpoint.CheckpointError(
                f"the checkpoint was written by {OTHER_TRAINING}, so this version cannot "
                "continue the run; the version that started it can, and `bumarl report` reads it"
            )

    def run(self, cfg: Any, out: Path, progress: bool, resume: bool) -> None:
        """Every (agent, method) in turn; ``resume`` continues from the last checkpoint.

        A checkpoint records how many (agent, method) units are finished, the CSVs' sizes and,
        inside a unit (every ``checkpoint_every`` epochs and at Ctrl-C), the epochs done and the
        trainer's state (:meth:`~bumarl.dynamics.trainer.ModelTrainer.state_dict`). A resumed run
        truncates the CSVs to those sizes, skips the finished units, rebuilds the unfinished
        unit's trainer (its seeds do not depend on the other units), loads its state and trains
        on from the next epoch, so it writes the bytes of an uninterrupted run. Ctrl-C stops at
        the next epoch's end, after saving a checkpoint.
        """
        torch.set_num_threads(cfg.threads)
        saved = checkpoint.start(out, CSVS, resume)
        done = 0 if saved is None else int(saved["units"])
        partial_unit: dict[str, Any] | None = None if saved is None else saved.get("partial")
        agents = load_agents(cfg)
        make = partial(self.objective, cfg)
        units = [(k, agent, m) for k, agent in enumerate(agents) for m in cfg.methods]
        with (
            checkpoint.stop_on_interrupt() as stop,
            CsvAppender(out / "epochs.csv", EPOCH_COLUMNS) as epoch_csv,
            CsvAppender(out / "scores.csv", SCORE_COLUMNS) as score_csv,
            tqdm(
                total=len(units) * cfg.epochs,
                initial=done * cfg.epochs + (0 if partial_unit is None else partial_unit["epoch"]),
                desc=self.name,
                unit="epoch",
                disable=not progress,
            ) as bar,
        ):
            for i, (k, agent, method) in enumerate(units):
                if i < done:
                    continue
                labels = agent_labels(cfg.setting_labels, agent, list(agents))
                seed = derive_seed(cfg.seed, k)

                def save_unit(state: dict[str, Any], units: int = i) -> None:
                    checkpoint.save(
                        out, {**TRAINING_FORMAT, "units": units, "partial": state}, CSVS
                    )

                rows = run_method(
                    cfg,
                    method,
                    agents[agent],
                    labels,
                    make,
                    seed,
                    epoch_csv,
                    bar,
                    stop,
                    save=save_unit,
                    resume=partial_unit if i == done else None,
                )
                score_csv.extend(rows)
                checkpoint.save(out, {**TRAINING_FORMAT, "units": i + 1}, CSVS)


class MetaWeightedExperiment(_MetaExperiment):
    """``meta-weighted``: the experiment object the runner drives (:mod:`.base`)."""

    name = "meta-weighted"
    description = (
        "alpha meta-optimised for eq. 3.17 over a w_wm grid, IDMO+MO / SPMO+MO "
        "(dissertation §3.5.2, Fig. 3.6-3.9)"
    )
    config_class = MetaWeightedConfig
    settings_field = "w_wm"
    # The statements give the final models' losses over the training split and the raw NLL.
    needed: ClassVar[dict[str, tuple[str, ...]]] = {"scores.csv": tuple(SCORE_COLUMNS[7:])}
    presets: ClassVar[dict[str, dict[str, Any]]] = {
        # §3.5.1-3.5.2, Tables 3.3/3.4: 21 w_wm x 10 trials x 200 epochs, full data. t-Adam's
        # step compiled: its eager step is a dozen passes over 420 models' parameters per
        # method (measured, lunar, 1 thread: 117 s per method and epoch against 134 s eager).
        "paper": {"compile": True},
        # Under 10 minutes on 2 cores (times in the README's Performance table); less data,
        # time and trials, 5 w_wm; the hyper-parameters stay those of the tables.
        "quick": {
            "trials": 3,
            "epochs": 80,
            "n_transitions": 10_000,
            "w_wm": (0.0, 0.25, 0.5, 0.75, 1.0),
        },
    }

    def objective(
        self, cfg: MetaWeightedConfig, part: Transitions, device: torch.device
    ) -> MetaObjective:
        w = torch.tensor(cfg.w_wm, dtype=torch.float64).repeat_interleave(cfg.trials)
        return weighted_objective(part.tensors(device), w.to(device))

    def claims(self, cfg: MetaWeightedConfig, tables: tuple[Table, ...]) -> list[Claim]:
        epochs, scores = tables
        return weighted_claims(cfg, epochs, scores)

    def figures(self, cfg: MetaWeightedConfig, tables: tuple[Table, ...], out: Path) -> list[Path]:
        fig_dir = out / "figures"
        epochs, scores = tables
        return [
            figs.alpha_vs_weight(epochs, fig_dir / "alpha_vs_w_wm.png", cfg.last_epochs),
            figs.losses_vs_weight(epochs, scores, fig_dir / "losses_vs_w_wm.png", cfg.last_epochs),
            figs.alpha_curves(epochs, fig_dir / "alpha_curves.png", panel="method"),
        ]


class MetaLongtermExperiment(_MetaExperiment):
    """``meta-longterm``: the experiment object the runner drives (:mod:`.base`)."""

    name = "meta-longterm"
    description = (
        "alpha meta-optimised for the H-step NLL of eq. 3.18, SPMO+MO / IDMO+MO / Mean / Worst "
        "(dissertation §3.5.3, Fig. 3.10-3.25)"
    )
    config_class = MetaLongtermConfig
    settings_field = "horizons"
    presets: ClassVar[dict[str, dict[str, Any]]] = {
        # §3.5.1 and §3.5.3, Tables 3.3/3.4: H = 1, 10 x 10 trials x 200 epochs, full data.
        # Eager: compiling t-Adam's step gained nothing measurable here (lunar, 2 epochs, 1
        # thread: about 14 s per method and epoch either way; 40 or 20 models per method).
        "paper": {},
        # Under 10 minutes on 2 cores (times in the README's Performance table); less data
        # and time; 5 trials for the Welch tests; the tables' hyper-parameters.
        "quick": {"trials": 5, "epochs": 60, "n_transitions": 10_000},
    }

    def objective(
        self, cfg: MetaLongtermConfig, part: Transitions, device: torch.device
    ) -> MetaObjective:
        return per_setting(
            [longterm_objective(_windows(part, h, device), h) for h in cfg.horizons], cfg.trials
        )

    def claims(self, cfg: MetaLongtermConfig, tables: tuple[Table, ...]) -> list[Claim]:
        epochs, scores = tables
        return longterm_claims(cfg, epochs, scores)

    def figures(self, cfg: MetaLongtermConfig, tables: tuple[Table, ...], out: Path) -> list[Path]:
        fig_dir = out / "figures"
        epochs, scores = tables
        return [
            figs.alpha_curves(epochs, fig_dir / "alpha_curves.png", panel="setting"),
            figs.score_boxes(scores, fig_dir / "scores.png"),
        ]


__all__ = [
    "METHODS",
    "MetaExperimentConfig",
    "MetaLongtermConfig",
    "MetaLongtermExperiment",
    "MetaWeightedConfig",
    "MetaWeightedExperiment",
    "load_agents",
    "longterm_claims",
    "nll_statistics",
    "per_setting",
    "run_method",
    "weighted_claims",
]
