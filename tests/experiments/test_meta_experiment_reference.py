"""meta-weighted and meta-longterm against an independent reference loop, one model at a time.

The reference below re-implements the orchestration of :mod:`bumarl.experiments.meta` -- which
trainer runs for each (method, setting, trial), which data split serves what, what
``epochs.csv`` and ``scores.csv`` hold -- as a plain loop over methods, settings and trials,
written from the documentation rather than from ``run_method``: the module docstring of
:mod:`bumarl.experiments.meta` (methods -> loss and meta-optimisation, the batch layout
``e = setting * trials + trial``, the trainer's seed ``derive_seed(cfg.seed, k)`` for the k-th
agent, the CSVs' columns) and the comment above its ``SCORE_COLUMNS`` (the final model, ``alpha``
= ``E[pi]`` after the last meta-step, empty for Mean and Worst); the docstrings of
``ModelTrainer`` (trial ``e`` of a batch uses the streams of trial ``trial_offset + e``), of
``weighted_objective`` (eq. 3.17) and ``longterm_objective`` (eq. 3.18; windows cut per horizon
with exactly ``L = H``), of ``nll_statistics`` and of ``split_by_episode`` / ``windows`` in
:mod:`bumarl.dynamics.data`.

Each (method, setting, trial) gets its own ``ModelTrainer`` with ``n_trials=1`` and
``trial_offset = e``, the documented equivalent of model ``e`` of the method's batch, trained on
the training split with the setting's meta-objective on the validation split. That validation
objective, which drives the meta-steps, is the library's ``weighted_objective`` /
``longterm_objective``, called on the reference's own windows: the training trajectory then
performs the batch's float32 operations and ``epochs.csv`` is compared to 1e-6 relative
(bit-identical on a CPU; the margin is for a BLAS kernel that rounds a batch of one
differently). Everything in ``scores.csv`` is scored here independently, in float64 from the
model's ``forward``: the per-sample NLL, the utopia shift by each model's own best sample
(eq. 3.5-3.6), eq. 3.17 on the test split, and for eq. 3.18 the reference's own H-step windows
and open-loop mean rollout; nothing of :mod:`bumarl.experiments`, ``data.windows`` or
``nll_statistics`` is used. The run reduces in float32, so the scores are compared to 1e-5
relative, a utopia-shifted loss (a difference of NLLs) measured on ``|value| +
|test_nll_mean|``; a wrong split, window set or model is off by 1e-2 or more. Labels (method,
setting, trial, epoch) and the rows' order are compared exactly.

The experiments run through ``bumarl.cli.main`` on the same tiny config (lunar, 2,000
transitions generated into a temporary cache, 2 trials, 2 epochs, 3 ``w_wm`` / 2 horizons).
Each of these mistakes, made deliberately in the reference, fails the comparison: the trainer
seeded with ``cfg.seed`` itself instead of ``derive_seed(cfg.seed, 0)``; one set of windows of
length ``max(H)`` for every horizon; ``alpha = 0.5`` (the trainer's fixed alpha) instead of an
empty cell for the baselines.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from tests.conftest import read_csv_rows
from torch import Tensor

from bumarl.cli import main
from bumarl.dynamics.data import Split, Transitions, dataset, split_by_episode
from bumarl.dynamics.meta import longterm_objective, weighted_objective
from bumarl.dynamics.model import GaussianDynamicsModel
from bumarl.dynamics.trainer import ModelTrainer, TrainerConfig
from bumarl.experiments.meta import EPOCH_COLUMNS, SCORE_COLUMNS
from bumarl.rng import derive_seed

pytestmark = pytest.mark.usefixtures("one_thread")

# The tiny config shared by the run and the reference.
SEED = 0
DATA_SEED = 0
N_TRANSITIONS = 2000
TRIALS = 2
EPOCHS = 2
W_WM = (0.0, 0.25, 1.0)
HORIZONS = (1, 10)
WEIGHTED_METHODS = ("IDMO+MO", "SPMO+MO")  # meta-weighted's default methods
LONGTERM_METHODS = ("SPMO+MO", "IDMO+MO", "Mean", "Worst")  # meta-longterm's default methods
METHOD_LOSS = {
    "SPMO+MO": ("spmo", True),
    "IDMO+MO": ("idmo", True),
    "Mean": ("mean", False),
    "Worst": ("worst", False),
}
"""Method -> (``TrainerConfig.loss``, ``meta_optimize``), as the module docstring lists them."""

RTOL_EPOCHS = 1e-6
"""epochs.csv and scores' alpha: the same float32 operations as the batch (see the docstring);
delta_meta, a difference of two val_meta values, is measured on val_meta's magnitude."""
RTOL_SCORES = 1e-5
"""scores' losses: float64 here against the run's float32 reductions over 175-1,300 samples."""

# The contract's value columns (after method, setting, trial[, epoch]), as the library names
# them: what is compared, not how it is computed.
EPOCH_KEYS = tuple(EPOCH_COLUMNS[4:])
SCORE_KEYS = tuple(SCORE_COLUMNS[3:])
SHIFTED = ("test_mean", "test_worst", "train_mean", "train_worst")
"""The utopia-shifted score columns; meta-weighted's test_meta (eq. 3.17) is one too."""
LOG2PI = math.log(2.0 * math.pi)

Data = tuple[Tensor, Tensor, Tensor]
Objective = Callable[[GaussianDynamicsModel, Any], Tensor]


@pytest.fixture(scope="module")
def split(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Split]:
    """The lunar data set, generated into a temporary cache that the runs read too, split
    70/21/9 by episode."""
    with pytest.MonkeyPatch.context() as m:
        m.setenv("BUMARL_CACHE", str(tmp_path_factory.mktemp("cache")))
        data = dataset("lunar", seed=DATA_SEED, n_transitions=N_TRANSITIONS)["lander"]
        yield split_by_episode(data, seed=DATA_SEED)


# -- plain NLL and objectives, in float64 ---------------------------------------------------------
def model_rows(model: GaussianDynamicsModel) -> int:
    return next(iter(model.parameters())).shape[0]


def nll_rows(model: GaussianDynamicsModel, obs: Tensor, act: Tensor, nxt: Tensor) -> Tensor:
    """[R, n]: per-sample ``-ln N(s' | mean, exp(lv))`` summed over the dimensions."""
    r = model_rows(model)
    o = obs.expand(r, *obs.shape[-2:])
    a = act.expand(r, *act.shape[-2:])
    with torch.no_grad():
        mean, lv = model(o, a)
    mean, lv = mean.double(), lv.double()
    # Scored on the step s' - s, as the model's nll is, to avoid cancellation.
    d_true = (nxt.double() - obs.double()).expand_as(mean)
    d_pred = mean - obs.double().expand_as(mean)
    return 0.5 * (LOG2PI + lv + (d_true - d_pred) ** 2 / lv.exp()).sum(-1)


def shifted_stats(model: GaussianDynamicsModel, data: Data) -> Tensor:
    """[R, 4]: raw NLL mean, raw NLL max, shifted L_mean, shifted L_worst (utopia: own min)."""
    nll = nll_rows(model, *data)
    shifted = nll - nll.min(-1, keepdim=True).values
    return torch.stack(
        [nll.mean(-1), nll.max(-1).values, shifted.mean(-1), shifted.max(-1).values], -1
    )


def weighted_obj(data: Data, w: float) -> Objective:
    """Eq. 3.17 on ``data``."""

    def objective(model: GaussianDynamicsModel, rows: Any) -> Tensor:
        s = shifted_stats(model, data)
        return (1 - w) * s[:, 2] + w * s[:, 3]

    return objective


def make_windows(part: Transitions, length: int) -> tuple[Tensor, Tensor]:
    """obs [K, length + 1, d], act [K, length, a]: every run of ``length`` consecutive steps
    of one episode."""
    ep, st = part.episode, part.step
    obs_w, act_w = [], []
    for i in range(len(ep) - length + 1):
        if all(ep[i + j] == ep[i] and st[i + j] == st[i] + j for j in range(length)):
            last = part.next_obs[i + length - 1][None]
            obs_w.append(np.concatenate([part.obs[i : i + length], last]))
            act_w.append(part.act[i : i + length])
    return torch.as_tensor(np.stack(obs_w)), torch.as_tensor(np.stack(act_w))


def longterm_obj(obs_w: Tensor, act_w: Tensor, horizon: int) -> Objective:
    """Eq. 3.18: the mean over windows of the NLL of s_H after H - 1 open-loop mean steps."""

    def objective(model: GaussianDynamicsModel, rows: Any) -> Tensor:
        r, k = model_rows(model), obs_w.shape[0]
        s = obs_w[:, 0].expand(r, k, -1).contiguous()
        with torch.no_grad():
            for h in range(horizon - 1):
                s, _ = model(s, act_w[:, h].expand(r, k, -1))
        a = act_w[:, horizon - 1].expand(r, k, -1)
        return nll_rows(model, s, a, obs_w[:, horizon].expand(r, k, -1)).mean(-1)

    return objective


# -- the reference loop ---------------------------------------------------------------------------
def reference(kind: str, split: Split) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The rows of epochs.csv and scores.csv, one ModelTrainer per (method, setting, trial)."""
    train, test = split.train.tensors(), split.test.tensors()
    if kind == "weighted":
        methods = WEIGHTED_METHODS
        settings = [f"w_wm={w:g}" for w in W_WM]
        val_obj = [weighted_objective(split.val.tensors(), w) for w in W_WM]
        test_obj = [weighted_obj(test, w) for w in W_WM]
    else:
        methods = LONGTERM_METHODS
        settings = [f"H={h}" for h in HORIZONS]
        val_obj = [longterm_objective(make_windows(split.val, h), h) for h in HORIZONS]
        test_obj = [longterm_obj(*make_windows(split.test, h), h) for h in HORIZONS]
    seed = derive_seed(SEED, 0)  # lunar's one agent is agent 0

    epoch_rows, score_rows = [], []
    for method in methods:
        loss, meta_optimize = METHOD_LOSS[method]
        config = replace(TrainerConfig(), loss=loss, meta_optimize=meta_optimize)
        for s_idx, label in enumerate(settings):
            for trial in range(TRIALS):
                e = s_idx * TRIALS + trial
                trainer = ModelTrainer(
                    train, val_obj[s_idx], config, n_trials=1, seed=seed, trial_offset=e
                )
                for epoch in range(EPOCHS):
                    log = trainer.run_epoch()
                    logged = {k: float(getattr(log, k)[0]) for k in EPOCH_KEYS}
                    epoch_rows.append(
                        {"method": method, "setting": label, "trial": trial, "epoch": epoch}
                        | logged
                    )
                # The final model, row 0 (after eq. 3.14 the twins are equal).
                model = trainer.model
                if trainer.meta is not None:
                    with torch.no_grad():
                        alpha = float(trainer.meta.policy.mean()[0])
                else:
                    alpha = math.nan
                st_test = shifted_stats(model, test)[0]
                st_train = shifted_stats(model, train)[0]
                score_rows.append(
                    {
                        "method": method,
                        "setting": label,
                        "trial": trial,
                        "alpha": alpha,
                        "test_mean": float(st_test[2]),
                        "test_worst": float(st_test[3]),
                        "test_meta": float(test_obj[s_idx](model, None)[0]),
                        "train_mean": float(st_train[2]),
                        "train_worst": float(st_train[3]),
                        "test_nll_mean": float(st_test[0]),
                        "test_nll_max": float(st_test[1]),
                    }
                )
    # epochs.csv grows by one epoch of a method's whole batch at a time.
    m_order = {m: i for i, m in enumerate(methods)}
    s_order = {s: i for i, s in enumerate(settings)}
    epoch_rows.sort(
        key=lambda r: (m_order[r["method"]], r["epoch"], s_order[r["setting"]], r["trial"])
    )
    return epoch_rows, score_rows


# -- the run --------------------------------------------------------------------------------------
def run_bumarl(kind: str, out: Path) -> tuple[list[dict[str, str]], list[dict[str, str]]]:
    """The run's epochs.csv and scores.csv rows (an empty cell, SPEC §6, read as NaN)."""
    experiment = f"meta-{kind}"
    sets = [
        f"trials={TRIALS}",
        f"epochs={EPOCHS}",
        f"n_transitions={N_TRANSITIONS}",
        f"seed={SEED}",
        f"data_seed={DATA_SEED}",
    ]
    if kind == "weighted":
        sets.append("w_wm=[" + ",".join(str(w) for w in W_WM) + "]")
    else:
        sets.append("horizons=[" + ",".join(str(h) for h in HORIZONS) + "]")
    argv = ["run", experiment, "--data", "lunar", "--no-progress", "--out", str(out)]
    assert main([*argv, "--set", *sets]) == 0

    def read(name: str) -> list[dict[str, str]]:
        return [{k: v or "nan" for k, v in row.items()} for row in read_csv_rows(out / name)]

    return read("epochs.csv"), read("scores.csv")


def _close(a: float, b: float, rtol: float, offset: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return abs(a - b) <= rtol * (max(abs(a), abs(b)) + abs(offset))


def compare(
    ref_rows: list[dict[str, Any]],
    got_rows: list[dict[str, str]],
    keys: tuple[str, ...],
    rtol: Callable[[str], float],
    offsets: dict[str, str],
) -> list[tuple[Any, ...]]:
    """Differences as (row index, column, reference, run); labels compared exactly. Column
    ``k`` is compared to ``rtol(k)`` of its magnitude plus that of column ``offsets[k]``."""
    diffs: list[tuple[Any, ...]] = []
    if len(ref_rows) != len(got_rows):
        diffs.append((-1, "n_rows", len(ref_rows), len(got_rows)))
    for i, (r, g) in enumerate(zip(ref_rows, got_rows, strict=False)):
        for k in ("method", "setting", "trial", "epoch"):
            if k in r and str(r[k]) != g[k]:
                diffs.append((i, k, r[k], g[k]))
        for k in keys:
            a, b = float(r[k]), float(g[k])
            offset = float(r[offsets[k]]) if k in offsets else 0.0
            if not _close(a, b, rtol(k), offset):
                diffs.append((i, k, a, b))
    return diffs


@pytest.mark.parametrize("kind", ["weighted", "longterm"])
def test_meta_experiment_matches_reference(kind: str, split: Split, tmp_path: Path) -> None:
    ref_epochs, ref_scores = reference(kind, split)
    got_epochs, got_scores = run_bumarl(kind, tmp_path / kind)
    epoch_diffs = compare(
        ref_epochs, got_epochs, EPOCH_KEYS, lambda k: RTOL_EPOCHS, {"delta_meta": "val_meta"}
    )
    shifted = (*SHIFTED, "test_meta") if kind == "weighted" else SHIFTED
    score_diffs = compare(
        ref_scores,
        got_scores,
        SCORE_KEYS,
        lambda k: RTOL_EPOCHS if k == "alpha" else RTOL_SCORES,
        dict.fromkeys(shifted, "test_nll_mean"),
    )
    assert not epoch_diffs[:5]
    assert not score_diffs[:5]
