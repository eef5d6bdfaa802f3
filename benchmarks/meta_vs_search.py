"""Benchmark: meta-optimised alpha (SPMO+MO, IDMO+MO) against grid search and Optuna TPE.

Chapter 3 (§3.5) tunes the bias-variance trade-off ``alpha`` of the IDMO / SPMO loss (eq. 3.7 /
3.8) for a meta-objective (eq. 3.17 or 3.18) in ONE training run with twin models. A practitioner
without the meta-gradient would search ``alpha`` instead. For each setting (``H=10``: eq. 3.18,
the objective of ``meta-longterm``; ``w_wm=0.5``: eq. 3.17, that of ``meta-weighted``) this
script runs, on the same data, split and seeds as those experiments
(:mod:`bumarl.experiments.meta`):

- ``SPMO+MO`` / ``IDMO+MO``: one meta-optimised run each
  (:func:`~bumarl.experiments.meta.run_method`); cost ``2 x epochs`` model-epochs (the twins);
- grid search: fixed-alpha training of the ``--loss`` family at ``alpha = 0, 0.1, ..., 1``, the
  11 models (times ``--trials``) trained in one batched pass; cost ``11 x epochs``;
- Optuna TPE (``TPESampler(seed=...)``, its defaults otherwise): 11 sequential fixed-alpha
  trainings with ``alpha`` in [0, 1] proposed from the earlier trials' validation scores; cost
  ``11 x epochs``. With Optuna's default ``n_startup_trials = 10``, the first 10 of the 11 are
  uniform random draws and only the 11th is a TPE proposal. The studies of the ``--trials``
  seeds advance in lock-step, one batched training of one model per seed for each TPE step.

Grid and TPE pick ``alpha`` by the VALIDATION meta-objective after training (the practitioner's
choice) and report that model's TEST meta-objective; ``Grid (oracle)`` is the best test value
over the grid (not attainable without the test split). The meta-optimised runs are scored on the
test split after training, as in ``scores.csv`` of the experiments.

Common random numbers: every model of seed ``t`` (both twins of SPMO+MO and IDMO+MO, the 11
grid models, each TPE trial) starts from seed ``t``'s weights and sees seed ``t``'s minibatch
order, so the methods differ in ``alpha`` only and the per-seed relative gaps are paired.

Costs count trained model-epochs per seed; they leave out the validation scoring of the
meta-optimised runs (each epoch, for both twins) and the final scoring of every model. Wall
seconds are those of each method's training and scoring, over all seeds together, on one torch
thread (for the meta-optimised runs also :func:`run_method`'s end-of-run statistics on the
training and test splits).

    python benchmarks/meta_vs_search.py [--data lunar] [--setting H=10 | w_wm=0.5 ...]
        [--trials 3] [--epochs 60] [--n-transitions 10000] [--loss spmo|idmo] [--device cpu|cuda]
        [--out benchmarks/results/meta_vs_search.json]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import torch
from numpy.typing import ArrayLike
from torch import Tensor

from _common import add_device_option, check_device
from bumarl.allocator import retain_freed_memory
from bumarl.analysis.stats import mean_ci
from bumarl.config import from_dict
from bumarl.dynamics.data import DataFileError, Split, check_cached
from bumarl.dynamics.meta import MetaObjective
from bumarl.dynamics.trainer import ModelTrainer, TrainerConfig
from bumarl.experiments.meta import (
    EPOCH_COLUMNS,
    MO_METHODS,
    SCORE_COLUMNS,
    MetaExperimentConfig,
    MetaLongtermConfig,
    MetaLongtermExperiment,
    MetaWeightedConfig,
    MetaWeightedExperiment,
    ObjectiveFactory,
    load_agents,
    run_method,
)
from bumarl.rng import derive_seed

GRID = tuple(round(0.1 * k, 1) for k in range(11))
"""alpha = 0, 0.1, ..., 1."""
DEFAULT_OUT = Path("benchmarks/results/meta_vs_search.json")
MO_ORDER = ("SPMO+MO", "IDMO+MO")
TARGET_GAP = 0.02
"""The target: SPMO+MO within 2 % of the grid's validation-selected best."""


# -- settings ------------------------------------------------------------------------------------
def experiment_config(
    label: str, args: argparse.Namespace
) -> tuple[MetaLongtermExperiment | MetaWeightedExperiment, MetaExperimentConfig]:
    """The experiment and its config for one setting label, ``H=10`` or ``w_wm=0.5``."""
    key, sep, value = label.partition("=")
    common: dict[str, Any] = {
        "trials": args.trials,
        "epochs": args.epochs,
        "seed": args.seed,
        "data": args.data,
        "data_seed": args.data_seed,
        "n_transitions": args.n_transitions,
        "methods": MO_METHODS,
        "device": args.device,
    }
    # from_dict coerces the value and checks it against the field's range (ConfigError, a
    # ValueError, naming both).
    if sep and key == "H":
        cfg = from_dict(MetaLongtermConfig, {**common, "horizons": (value,)})
        return MetaLongtermExperiment(), cfg
    if sep and key == "w_wm":
        return MetaWeightedExperiment(), from_dict(MetaWeightedConfig, {**common, "w_wm": (value,)})
    raise ValueError(f"setting {label!r} is neither H=<int> nor w_wm=<float>")


# -- fixed-alpha batches -------------------------------------------------------------------------
class FixedAlphaTrainer(ModelTrainer):
    """``S`` fixed alphas for each of ``T`` seeds, ``S * T`` models in one batched pass.

    ``alphas [S, T]``: row ``s * T + t`` of the batched model trains the configured loss (idmo
    or spmo) at ``alphas[s, t]``. The rows are the trainer's ``S`` slots per trial
    (``ModelTrainer(n_slots=S)``), so that every slot of seed ``t`` starts from seed ``t``'s
    weights and follows seed ``t``'s minibatch order, exactly as trial ``t`` of an unbatched
    fixed-alpha :class:`ModelTrainer` (``tests/test_meta_vs_search.py`` checks this). Training is
    :meth:`ModelTrainer.train_epoch` with one alpha per row (the fixed-alpha mode's
    ``config.alpha`` is one float for all rows).
    """

    def __init__(
        self,
        train_data: Sequence[Tensor],
        meta_objective: MetaObjective,
        config: TrainerConfig,
        alphas: Tensor,
        seed: int,
        device: torch.device,
    ) -> None:
        if alphas.dim() != 2 or config.loss not in ("idmo", "spmo"):
            raise ValueError("alphas must be [S, T] and the loss idmo or spmo")
        n_slots, n_trials = alphas.shape
        config = replace(config, meta_optimize=False)
        super().__init__(
            train_data, meta_objective, config, n_trials, seed=seed, device=device, n_slots=n_slots
        )
        self.n_slots = n_slots
        dtype = self.model.output_layer.weight.dtype
        self.alpha_rows = alphas.reshape(-1).to(dtype=dtype, device=device)

    def fit(self, n_epochs: int) -> None:
        """Train every row for ``n_epochs`` epochs (no per-epoch validation: only the end's)."""
        for _ in range(n_epochs):
            self.train_epoch(self.alpha_rows)

    def scores(self, objective: MetaObjective) -> Tensor:
        """``objective`` of every row after training, ``[S, T]``."""
        with torch.no_grad():
            return objective(self.model, self.rows).view(self.n_slots, self.n_trials).cpu()


def fit_and_score(
    train: Sequence[Tensor],
    objectives: tuple[MetaObjective, MetaObjective],
    config: TrainerConfig,
    alphas: Tensor,
    seed: int,
    epochs: int,
) -> tuple[Tensor, Tensor]:
    """Train every ``alphas[s, t]`` row for ``epochs`` and score it: ``(val, test)`` ``[S, T]``."""
    val_objective, test_objective = objectives
    trainer = FixedAlphaTrainer(train, val_objective, config, alphas, seed, train[0].device)
    trainer.fit(epochs)
    return trainer.scores(val_objective), trainer.scores(test_objective)


# -- methods -------------------------------------------------------------------------------------
def run_mo(
    cfg: MetaExperimentConfig,
    method: str,
    split: Split,
    label: str,
    make: ObjectiveFactory,
    seed: int,
) -> dict[str, Any]:
    """One meta-optimised run of ``method`` for every seed (one batch, as in the experiments)."""
    start = time.perf_counter()
    epoch_rows: list[list[Any]] = []  # in place of run_method's epochs.csv
    rows = run_method(cfg, method, split, [label], make, seed, epoch_rows)
    wall = time.perf_counter() - start
    col = {c: SCORE_COLUMNS.index(c) for c in ("alpha", "test_meta")}
    epoch, val_meta = EPOCH_COLUMNS.index("epoch"), EPOCH_COLUMNS.index("val_meta")
    final_val = [r[val_meta] for r in epoch_rows if r[epoch] == cfg.epochs - 1]
    return {
        "test": [float(r[col["test_meta"]]) for r in rows],
        "val": [float(v) for v in final_val],
        "alpha": [float(r[col["alpha"]]) for r in rows],
        # The twins: 1 + n_alpha_samples rows per seed (2 in the dissertation's form).
        "cost": (1 + getattr(cfg, cfg.data).meta.n_alpha_samples) * cfg.epochs,
        "wall_s": wall,
    }


def run_grid(
    cfg: MetaExperimentConfig,
    config: TrainerConfig,
    split: Split,
    make: ObjectiveFactory,
    seed: int,
    device: torch.device,
) -> dict[str, Any]:
    """Grid search: the 11 alphas x ``trials`` seeds in one batched pass."""
    start = time.perf_counter()
    alphas = torch.tensor(GRID, dtype=torch.float64).unsqueeze(1).expand(-1, cfg.trials)
    objectives = make(split.val, device), make(split.test, device)
    scores = fit_and_score(
        split.train.tensors(device), objectives, config, alphas, seed, cfg.epochs
    )
    val, test = (x.numpy() for x in scores)
    wall = time.perf_counter() - start
    pick = val.argmin(axis=0)
    best = test.argmin(axis=0)
    seeds = np.arange(cfg.trials)
    return {
        "alphas": list(GRID),
        "val": val.tolist(),
        "test": test.tolist(),
        "selected": {
            "test": test[pick, seeds].tolist(),
            "val": val[pick, seeds].tolist(),
            "alpha": [GRID[i] for i in pick],
        },
        "oracle": {"test": test[best, seeds].tolist(), "alpha": [GRID[i] for i in best]},
        "cost": len(GRID) * cfg.epochs,
        "wall_s": wall,
    }


def run_tpe(
    cfg: MetaExperimentConfig,
    config: TrainerConfig,
    split: Split,
    make: ObjectiveFactory,
    seed: int,
    n_steps: int,
    sampler_seed: int,
    device: torch.device,
) -> dict[str, Any]:
    """Optuna TPE, ``n_steps`` sequential fixed-alpha trainings per seed (seeds in lock-step)."""
    start = time.perf_counter()
    studies = [
        optuna.create_study(
            direction="minimize",
            sampler=optuna.samplers.TPESampler(seed=derive_seed(sampler_seed, t) % 2**32),
        )
        for t in range(cfg.trials)
    ]
    objectives = make(split.val, device), make(split.test, device)
    train = split.train.tensors(device)
    history: list[list[dict[str, float]]] = [[] for _ in range(cfg.trials)]
    for _ in range(n_steps):
        asked = [study.ask() for study in studies]
        alpha = [trial.suggest_float("alpha", 0.0, 1.0) for trial in asked]
        alphas = torch.tensor(alpha, dtype=torch.float64).unsqueeze(0)
        scores = fit_and_score(train, objectives, config, alphas, seed, cfg.epochs)
        val, test = (x[0].tolist() for x in scores)
        for t, (study, trial) in enumerate(zip(studies, asked, strict=True)):
            study.tell(trial, val[t])
            history[t].append({"alpha": alpha[t], "val": val[t], "test": test[t]})
    wall = time.perf_counter() - start
    picked = [min(h, key=lambda r: r["val"]) for h in history]
    return {
        "trials": history,
        "selected": {
            "test": [p["test"] for p in picked],
            "val": [p["val"] for p in picked],
            "alpha": [p["alpha"] for p in picked],
        },
        "cost": n_steps * cfg.epochs,
        "wall_s": wall,
    }


# -- table ---------------------------------------------------------------------------------------
def _ci(x: ArrayLike) -> tuple[float, float]:
    """Mean and half-width of the 95 % Student-t interval (NaN with one value)."""
    mean, low, _ = mean_ci(np.asarray(x, dtype=np.float64))
    return float(mean), float(mean - low)


def _pm(mean: float, half: float, fmt: str) -> str:
    text = format(mean, fmt)
    return text if math.isnan(half) else f"{text} ± {format(half, fmt.lstrip('+'))}"


def summary_rows(result: dict[str, Any], loss: str) -> list[dict[str, Any]]:
    """One row per method: test meta-objective, paired relative gap to the grid, cost, wall."""
    grid, tpe = result["grid"], result["tpe"]
    reference = np.asarray(grid["selected"]["test"])
    family = loss.upper()
    entries = [
        *((name, result["mo"][name], result["mo"][name]) for name in MO_ORDER),
        (f"Grid {family} (val-selected)", grid["selected"], grid),
        (f"Grid {family} (oracle, test-selected)", grid["oracle"], grid),
        (f"TPE {family} (val-selected)", tpe["selected"], tpe),
    ]
    rows = []
    for name, values, run in entries:
        test = np.asarray(values["test"])
        # Relative to the grid's magnitude: eq. 3.18's mean NLL may be negative, and a positive
        # gap must mean worse (higher) either way.
        gap = (test - reference) / np.abs(reference)
        rows.append(
            {
                "method": name,
                "test": _ci(test),
                "gap": _ci(gap),
                "alpha": float(np.mean(values["alpha"])),
                "cost": run["cost"],
                "wall_s": run["wall_s"],
            }
        )
    return rows


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """The Markdown table of :func:`summary_rows`."""
    lines = [
        "| method | test meta-objective (mean ± 95 % CI) | gap to grid (val-selected) "
        "| alpha (mean) | cost (model-epochs) | wall (s) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        test = _pm(r["test"][0], r["test"][1], ".4g")
        gap = _pm(100 * r["gap"][0], 100 * r["gap"][1], "+.2f") + " %"
        lines.append(
            f"| {r['method']} | {test} | {gap} | {r['alpha']:.2f} | {r['cost']} "
            f"| {r['wall_s']:.1f} |"
        )
    return "\n".join(lines)


def target_line(rows: Sequence[dict[str, Any]]) -> str:
    """Whether SPMO+MO is within 2 % of the grid's validation-selected best at ~2/11 the cost."""
    spmo, grid = rows[0], rows[2]
    gap = spmo["gap"][0]
    met = "met" if gap <= TARGET_GAP else "not met"
    return (
        f"Target (SPMO+MO within {100 * TARGET_GAP:g} % of the grid's val-selected best at "
        f"~2/11 of its cost): mean paired gap {100 * gap:+.2f} %, cost "
        f"{spmo['cost']}/{grid['cost']} = {spmo['cost'] / grid['cost']:.3f}, wall "
        f"{spmo['wall_s']:.0f}/{grid['wall_s']:.0f} s: {met}."
    )


# -- main ----------------------------------------------------------------------------------------
def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="lunar", choices=("lunar", "tag"))
    p.add_argument(
        "--setting",
        action="extend",
        nargs="+",
        help="settings H=<int> (eq. 3.18) or w_wm=<float> (eq. 3.17); default H=10",
    )
    p.add_argument("--trials", type=int, default=3, help="seeds per method")
    p.add_argument("--epochs", type=int, default=60, help="epochs of every training")
    p.add_argument("--n-transitions", type=int, default=10_000)
    p.add_argument("--loss", default="spmo", choices=("spmo", "idmo"), help="grid / TPE family")
    p.add_argument("--tpe-trials", type=int, default=len(GRID), help="sequential TPE trials")
    p.add_argument("--seed", type=int, default=0, help="seed of models, orders and samplers")
    p.add_argument("--data-seed", type=int, default=0, help="seed of the data and its split")
    add_device_option(p)
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = p.parse_args(argv)
    check_device(p, args)
    if args.setting is None:
        args.setting = ["H=10"]
    if min(args.trials, args.epochs, args.n_transitions, args.tpe_trials) < 1:
        p.error("--trials, --epochs, --n-transitions and --tpe-trials must be >= 1")
    for label in args.setting:
        try:
            experiment_config(label, args)
        except ValueError as e:  # a ConfigError names the field and its allowed range
            p.error(f"--setting {label}: {e}")
    try:  # a broken cached data file: its message, not a traceback from inside the run
        check_cached(args.data, seed=args.data_seed, n_transitions=args.n_transitions)
    except DataFileError as e:
        p.error(str(e))
    return args


def _log(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; print the tables; write them and the raw numbers to ``--out``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    torch.set_num_threads(1)
    retain_freed_memory()  # as the bumarl command does
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    device = torch.device(args.device)
    settings = [experiment_config(label, args) for label in args.setting]
    started = time.perf_counter()
    agents = load_agents(settings[0][1])  # data and split depend on data / data_seed / n only
    results: list[dict[str, Any]] = []
    tables: dict[str, str] = {}
    for experiment, cfg in settings:
        (label,) = cfg.setting_labels  # the experiments' own label: H=10, w_wm=0.5
        make = partial(experiment.objective, cfg)
        config = replace(getattr(cfg, cfg.data), loss=args.loss, meta_optimize=False)
        for k, (agent, split) in enumerate(agents.items()):
            seed = derive_seed(cfg.seed, k)  # the experiments' seed of agent k
            where = f"{args.data} {label}" + (f" agent={agent}" if len(agents) > 1 else "")
            result: dict[str, Any] = {"data": args.data, "setting": label, "agent": agent}
            result["mo"] = {}
            for method in MO_ORDER:
                result["mo"][method] = run_mo(cfg, method, split, label, make, seed)
                _log(f"{where}: {method} done ({result['mo'][method]['wall_s']:.0f} s)")
            result["grid"] = run_grid(cfg, config, split, make, seed, device)
            _log(f"{where}: grid done ({result['grid']['wall_s']:.0f} s)")
            sampler_seed = derive_seed(args.seed, 7, k)
            result["tpe"] = run_tpe(
                cfg, config, split, make, seed, args.tpe_trials, sampler_seed, device
            )
            _log(f"{where}: TPE done ({result['tpe']['wall_s']:.0f} s)")
            rows = summary_rows(result, args.loss)
            result["rows"] = rows
            title = (
                f"{where}: {cfg.trials} trials, {cfg.epochs} epochs, "
                f"{sum(len(p) for p in (split.train, split.val, split.test))} transitions "
                f"(train {len(split.train)}, val {len(split.val)}, test {len(split.test)}); "
                f"grid / TPE train {args.loss.upper()}"
            )
            table = f"{title}\n\n{markdown_table(rows)}\n\n{target_line(rows)}"
            tables[where] = table
            results.append(result)
            print(f"{table}\n", flush=True)
    wall = time.perf_counter() - started
    print(f"Total wall time: {wall:.0f} s ({wall / 60:.1f} min)", flush=True)
    out = {
        "command": " ".join(["python", "benchmarks/meta_vs_search.py", *argv]),
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "grid": list(GRID),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "optuna": optuna.__version__,
        "machine": platform.platform(),
        "wall_s": wall,
        "tables": tables,
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main()
