"""Benchmark: a sweep of M dynamics models trained batched vs the same M trained one after another.

Chapter 3 trains diagonal-Gaussian MLP dynamics models (3 x 100 ReLU, §3.5.1) for a whole sweep
in one vectorised pass: :class:`~bumarl.dynamics.trainer.ModelTrainer` holds ``E`` independent
models in one :class:`~bumarl.dynamics.model.GaussianDynamicsModel` (every layer one
``baddbmm``) and t-Adam with per-model state. ``M = 42`` is the size of the ``meta-weighted``
sweep (21 ``w_wm`` values x 2 methods, :mod:`bumarl.experiments.meta`). This script times the
library's own training path both ways, on the same data, epochs and hyper-parameters (Table 3.3,
the defaults of :class:`~bumarl.dynamics.trainer.TrainerConfig`):

- batched: ONE ``ModelTrainer(n_trials=M)`` trained for ``--epochs`` epochs;
- sequential: M trainers ``ModelTrainer(n_trials=1, trial_offset=m)``, trained one after
  another for the same epochs.

Every model trains the fixed-alpha ``--loss`` (SPMO, eq. 3.8, or IDMO, eq. 3.7) with its own
alpha, ``alpha_m = m / (M - 1)`` (the sweep's models differ in alpha too; there the alphas are
meta-learned), through :meth:`ModelTrainer.train_epoch`, the epoch loop that every mode of the
trainer runs (minibatches, per-sample NLL, utopia shift, loss, t-Adam step). The per-epoch
validation scoring and the twins' meta-step of the meta-optimised methods are not timed. The
trainers carry the sweep's eq. 3.17 objective on the validation split (``w_wm_m = m / (M - 1)``)
but ``train_epoch`` does not call it.

Trial ``m`` of the batch and the sequential trainer ``m`` draw the same initial weights and the
same minibatch order (per-trial random streams, :class:`bumarl.rng.TrialRNG`), so both ways train
the same M models; ``max_abs_weight_diff`` (the largest difference of any parameter after
training) checks it.

Data: the ``lunar`` data set when it is in the cache (``bumarl data lunar``; ``$BUMARL_CACHE``
or ``~/.cache/bumarl``): the file of exactly ``--n-transitions`` rows, else the smallest larger
cached one cut to its first ``--n-transitions`` rows. Otherwise synthetic transitions of the same
dimensions (8-dim states, 2-dim actions, 200-step episodes of a random stable nonlinear system)
generated here. Either way it is split by episode as in the experiments (70/21/9, seed
``--data-seed``) and the models train on the training split. The JSON's ``data`` says which.

Timing: before the clock starts, a throwaway trainer of each shape (M models, 1 model) trains one
epoch on the first ``--warmup-batches`` minibatches (allocations, first-touch, thread pools);
building the timed trainers (initialisation, normalisers) is reported apart as ``setup_*``. The
``--epochs`` epochs are timed ``--repeats`` times, batched then sequential in each round (the
trainers train on between rounds), and the fastest round of each is reported (the machine is
shared: interference only ever adds time). ``ratio_per_round`` gives each round's own ratio;
when the slowest round of either way exceeds its fastest by more than 25 %,
``interference_suspected`` is true: another process held a core during the run. With two torch
threads on two cores that slows either way by up to ~60x (measured), by different factors, so
the ratio may be off in either direction and the run is best repeated on an idle machine
(``load_average_before`` / ``_after`` show the load). With ``--sequential-models K < M``, only
the first K sequential trainers are timed and the sequential seconds are extrapolated linearly
to M (``sequential_extrapolated`` in the JSON); the default times all M.

Like the ``bumarl`` command, the script first raises glibc's allocator thresholds
(:func:`bumarl.allocator.retain_freed_memory`, ``retain_freed_memory`` in the JSON), so that
the step's large temporaries are reused instead of page-faulted back in every step;
``--system-allocator`` measures with glibc's defaults. ``--compile`` runs both ways with
t-Adam's step fused (``ModelTrainer(compile=True)``, :class:`~bumarl.optim.tadam.TAdam`
``fused=True``). Each optimiser compiles its own step (:mod:`bumarl.optim.tadam`), so the
warm-up's throwaway trainers cannot compile it for the timed ones: with ``--compile`` one more
epoch of every timed trainer runs first, untimed, in which it compiles its step (in a first
timed round, the 42 one-model trainers' compilations took about 10 s, as long as their two
epochs).

After the timing, one more epoch of the batched trainer and of the first one-model trainer
runs under the torch profiler: ``optimizer_share_batched`` / ``_single`` is the fraction of
that epoch spent in t-Adam's step. ``page_faults_per_step_batched`` counts the process's minor
page faults per minibatch step of the batched rounds (``getrusage``). Both describe the host's
work, so on ``cuda`` (whose kernels run asynchronously, and whose memory is not the process's
pages) they are null.

Output: the JSON below on stdout; it is written to ``--out`` (default
``benchmarks/results/model_sweep.json``) when every option is at its default (the reference run
``python benchmarks/model_sweep.py``) or with ``--save``; other runs only print.

    python benchmarks/model_sweep.py [--models 42] [--epochs 2] [--threads 2]
        [--n-transitions 10000] [--device cpu|cuda] [--loss spmo|idmo] [--repeats 3]
        [--sequential-models K] [--warmup-batches 10] [--seed 0] [--data-seed 0]
        [--system-allocator] [--compile] [--save] [--out benchmarks/results/model_sweep.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from _common import add_allocator_option, add_device_option, apply_allocator, check_device
from bumarl.dynamics.data import (
    LUNAR_N,
    Episode,
    Split,
    Transitions,
    cache_dir,
    cached_sizes,
    load_cached,
    split_by_episode,
)
from bumarl.dynamics.meta import weighted_objective
from bumarl.dynamics.trainer import ModelTrainer, TrainerConfig

DEFAULT_OUT = Path("benchmarks/results/model_sweep.json")
TARGET_RATIO = 10.0
"""The requirement: batched at least 10x faster than sequential at M = 42 on 2 cores."""
INTERFERENCE_SPREAD = 0.25
"""Rounds whose slowest exceeds the fastest by more than this flag ``interference_suspected``."""
LUNAR_OBS_DIM, LUNAR_ACT_DIM = 8, 2
SYNTHETIC_EPISODE = 200


# -- data ----------------------------------------------------------------------------------------
def cached_lunar(n: int, seed: int) -> tuple[Transitions, Path] | None:
    """The cached lunar data set of ``n`` rows, or a larger cached one cut to ``n``; else None."""
    sizes = {size: path for size, path in cached_sizes("lunar", seed=seed).items() if size >= n}
    if not sizes:
        return None
    size = min(sizes)
    data = load_cached("lunar", sizes[size], size)["lander"]
    return (data if size == n else data.select(slice(0, n))), sizes[size]


def synthetic(n: int, seed: int) -> Transitions:
    """Episodes of ``s' = s + 0.05 * tanh(A s + B a) + noise`` with lunar's dimensions."""
    rng = np.random.default_rng(seed)
    a_mat = rng.normal(0.0, 1.0 / np.sqrt(LUNAR_OBS_DIM), (LUNAR_OBS_DIM, LUNAR_OBS_DIM))
    b_mat = rng.normal(0.0, 1.0, (LUNAR_ACT_DIM, LUNAR_OBS_DIM))
    episodes: list[Episode] = []
    total = 0
    while total < n:
        steps = min(SYNTHETIC_EPISODE, n - total)
        states = np.empty((steps + 1, LUNAR_OBS_DIM))
        states[0] = rng.normal(0.0, 1.0, LUNAR_OBS_DIM)
        actions = np.clip(rng.normal(0.0, 0.5, (steps, LUNAR_ACT_DIM)), -1.0, 1.0)
        noise = rng.normal(0.0, 0.01, (steps, LUNAR_OBS_DIM))
        for t in range(steps):
            drift = np.tanh(states[t] @ a_mat + actions[t] @ b_mat)
            states[t + 1] = 0.98 * states[t] + 0.05 * drift + noise[t]
        episodes.append((states[:-1], actions, states[1:]))
        total += steps
    return Transitions.from_episodes(episodes)


def load_split(n: int, seed: int) -> tuple[Split, dict[str, Any]]:
    """The split of lunar (cached) or synthetic data, and a description of what was used."""
    found = cached_lunar(n, seed)
    if found is not None:
        data, path = found
        info: dict[str, Any] = {"source": "lunar (cache)", "file": str(path)}
    else:
        data = synthetic(n, seed)
        info = {
            "source": "synthetic (no lunar file in the cache)",
            "file": None,
            "cache_dir": str(cache_dir()),
        }
    split = split_by_episode(data, seed)
    info.update(
        seed=seed,
        n_transitions=len(data),
        n_train=len(split.train),
        n_val=len(split.val),
        obs_dim=int(data.obs.shape[1]),
        act_dim=int(data.act.shape[1]),
    )
    return split, info


# -- timing --------------------------------------------------------------------------------------
def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def train_timed(trainer: ModelTrainer, alphas: Tensor, epochs: int, device: torch.device) -> float:
    """Seconds for ``epochs`` epochs of ``trainer`` (every row at its own alpha)."""
    sync(device)
    start = time.perf_counter()
    for _ in range(epochs):
        trainer.train_epoch(alphas)
    sync(device)
    return time.perf_counter() - start


def optimizer_share(trainer: ModelTrainer, alphas: Tensor) -> float:
    """Fraction of one epoch's time that t-Adam's step takes (torch profiler; one more epoch)."""
    with torch.profiler.profile() as prof:
        trainer.train_epoch(alphas)
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    step = sum(e.cpu_time_total for e in events if e.key.startswith("Optimizer.step#"))
    return step / total


def warm_up(
    train: Sequence[Tensor],
    val: Sequence[Tensor],
    config: TrainerConfig,
    n_models: int,
    n_batches: int,
    device: torch.device,
    compile: bool,
) -> None:
    """One epoch of throwaway trainers of M and of 1 model(s) on ``n_batches`` minibatches
    (allocations, first touch, thread pools; with ``compile``, inductor's caches)."""
    rows = min(n_batches * config.batch_size, train[0].shape[0])
    head = [t[:rows] for t in train]
    for m in sorted({n_models, 1}):
        w = torch.linspace(0.0, 1.0, m, dtype=torch.float64)
        trainer = ModelTrainer(
            head,
            weighted_objective(val, w.to(device)),
            config,
            m,
            seed=1,
            device=device,
            compile=compile,
        )
        train_timed(trainer, w.to(device=device, dtype=torch.float32), 1, device)


@torch.no_grad()
def max_weight_diff(batched: ModelTrainer, singles: Sequence[ModelTrainer]) -> float:
    """Largest ``|theta_batched[m] - theta_m|`` over every parameter of the timed models."""
    worst = 0.0
    for m, single in enumerate(singles):
        for p_b, p_s in zip(batched.model.parameters(), single.model.parameters(), strict=True):
            worst = max(worst, float((p_b[m] - p_s[0]).abs().max()))
    return worst


# -- main ----------------------------------------------------------------------------------------
def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", type=int, default=42, help="M, models of the sweep")
    p.add_argument("--epochs", type=int, default=2, help="timed epochs per round")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--n-transitions", type=int, default=10_000, help="rows before the split")
    add_device_option(p)
    p.add_argument("--loss", default="spmo", choices=("spmo", "idmo"), help="fixed-alpha loss")
    p.add_argument("--repeats", type=int, default=3, help="timed rounds; the fastest counts")
    p.add_argument(
        "--sequential-models",
        type=int,
        default=None,
        help="time only the first K sequential models and extrapolate to M (default: all M)",
    )
    p.add_argument("--warmup-batches", type=int, default=10, help="minibatches of the warm-up")
    p.add_argument("--seed", type=int, default=0, help="seed of the models and minibatch order")
    p.add_argument("--data-seed", type=int, default=0, help="seed of the data and its split")
    add_allocator_option(p)
    p.add_argument(
        "--compile", action="store_true", help="both ways with t-Adam fused (TAdam(fused=True))"
    )
    p.add_argument("--save", action="store_true", help="write --out even with non-default args")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    return p


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = parser()
    args = p.parse_args(argv)
    if min(args.models, args.epochs, args.threads, args.n_transitions, args.repeats) < 1:
        p.error("--models, --epochs, --threads, --n-transitions and --repeats must be >= 1")
    if args.warmup_batches < 1:
        p.error("--warmup-batches must be >= 1")
    if args.sequential_models is None:
        args.sequential_models = args.models
    if not 1 <= args.sequential_models <= args.models:
        p.error("--sequential-models must lie in [1, --models]")
    check_device(p, args)
    if args.n_transitions > LUNAR_N:
        p.error(f"--n-transitions must be <= {LUNAR_N} (the lunar data set's size)")
    return args


def is_default(args: argparse.Namespace) -> bool:
    """Whether every option (but --save / --out) is at its default: the reference run."""
    defaults = parse_args([])
    return all(
        getattr(args, k) == getattr(defaults, k) for k in vars(args) if k not in ("save", "out")
    )


def _log(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the benchmark, print its JSON and write it where the module docstring says."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    retained = apply_allocator(args)
    device = torch.device(args.device)
    m_total, m_seq, epochs = args.models, args.sequential_models, args.epochs
    load_before = os.getloadavg()
    started = time.perf_counter()

    split, data_info = load_split(args.n_transitions, args.data_seed)
    train, val = split.train.tensors(device), split.val.tensors(device)
    config = replace(TrainerConfig(), loss=args.loss, meta_optimize=False)
    grid = torch.linspace(0.0, 1.0, m_total, dtype=torch.float64)  # alpha_m = w_wm_m = m/(M-1)
    alphas = grid.to(device=device, dtype=torch.float32)
    w_wm = grid.to(device)

    warm_up(train, val, config, m_total, args.warmup_batches, device, args.compile)
    _log(f"warm-up done; {data_info['source']}, {data_info['n_train']} training transitions")

    sync(device)
    t0 = time.perf_counter()
    batched = ModelTrainer(
        train,
        weighted_objective(val, w_wm),
        config,
        m_total,
        seed=args.seed,
        device=device,
        compile=args.compile,
    )
    sync(device)
    setup_batched = time.perf_counter() - t0
    t0 = time.perf_counter()
    singles = [
        ModelTrainer(
            train,
            weighted_objective(val, w_wm[m : m + 1]),
            config,
            1,
            seed=args.seed,
            trial_offset=m,
            device=device,
            compile=args.compile,
        )
        for m in range(m_seq)
    ]
    sync(device)
    setup_sequential = (time.perf_counter() - t0) * m_total / m_seq

    rounds_batched: list[float] = []
    rounds_sequential: list[float] = []  # the timed K models, not extrapolated
    faults_batched = 0  # minor page faults during the batched rounds

    def sequential(n_epochs: int) -> float:
        return sum(
            train_timed(single, alphas[m : m + 1], n_epochs, device)
            for m, single in enumerate(singles)
        )

    if args.compile:  # every trainer compiles its own step: in an epoch of its own, untimed
        train_timed(batched, alphas, 1, device)
        sequential(1)
        _log("compiling epoch done (untimed)")
    for r in range(args.repeats):
        faults_before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        rounds_batched.append(train_timed(batched, alphas, epochs, device))
        faults_batched += resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults_before
        rounds_sequential.append(sequential(epochs))
        _log(
            f"round {r + 1}/{args.repeats}: batched {rounds_batched[-1]:.2f} s, sequential "
            f"{rounds_sequential[-1]:.2f} s ({m_seq} of {m_total} models)"
        )
    scale = m_total / m_seq
    seconds_batched = min(rounds_batched)
    seconds_sequential = min(rounds_sequential) * scale
    ratio = seconds_sequential / seconds_batched
    round_ratios = [scale * s / b for b, s in zip(rounds_batched, rounds_sequential, strict=True)]
    # Interference shows as rounds that disagree; quiet rounds agree to within a few %.
    spread = max(max(rounds) / min(rounds) - 1.0 for rounds in (rounds_batched, rounds_sequential))
    model_epochs = m_total * epochs
    weight_diff = max_weight_diff(batched, singles)
    on_host = device.type == "cpu"
    share_batched = round(optimizer_share(batched, alphas), 3) if on_host else None
    share_single = round(optimizer_share(singles[0], alphas[:1]), 3) if on_host else None
    wall = time.perf_counter() - started

    result: dict[str, Any] = {
        "models": m_total,
        "epochs": epochs,
        "threads": args.threads,
        "retain_freed_memory": retained,
        "compiled_tadam": args.compile,
        "device": args.device,
        "seconds_batched": round(seconds_batched, 4),
        "seconds_sequential": round(seconds_sequential, 4),
        "ratio": round(ratio, 2),
        "seconds_per_model_epoch_batched": round(seconds_batched / model_epochs, 6),
        "seconds_per_model_epoch_sequential": round(seconds_sequential / model_epochs, 6),
        "target_ratio": TARGET_RATIO,
        "target_met": bool(ratio >= TARGET_RATIO),
        "sequential_models_timed": m_seq,
        "sequential_extrapolated": m_seq < m_total,
        "timing": (
            f"fastest of {args.repeats} rounds of {epochs} epochs each, warm-up excluded"
            + (
                ", after an untimed epoch in which each trainer compiles its step; "
                if args.compile
                else "; "
            )
            + (
                f"sequential: the first {m_seq} of {m_total} models timed, seconds scaled by "
                f"{m_total}/{m_seq} (linear extrapolation)"
                if m_seq < m_total
                else f"sequential: all {m_total} models timed"
            )
        ),
        "rounds_batched_s": [round(t, 4) for t in rounds_batched],
        "rounds_sequential_s": [round(t * scale, 4) for t in rounds_sequential],
        "ratio_per_round": [round(x, 2) for x in round_ratios],
        "rounds_spread": round(spread, 3),
        "interference_suspected": bool(spread > INTERFERENCE_SPREAD),
        "setup_batched_s": round(setup_batched, 4),
        "setup_sequential_s": round(setup_sequential, 4),
        "max_abs_weight_diff": weight_diff,
        # Measured after the timing, on one more epoch of each (profiling slows it down).
        # Memory handed back to the system and touched again shows as minor page faults.
        "page_faults_per_step_batched": (
            round(faults_batched / (args.repeats * epochs * batched.n_batches), 1)
            if on_host
            else None
        ),
        "optimizer_share_batched": share_batched,
        "optimizer_share_single": share_single,
        "loss": args.loss,
        "alphas": f"linspace(0, 1, {m_total}), one per model",
        "minibatches_per_epoch": batched.n_batches,
        "trainer": {
            k: v for k, v in asdict(config).items() if k not in ("alpha", "meta_optimize", "meta")
        },
        "data": data_info,
        "command": " ".join(["python", "benchmarks/model_sweep.py", *argv]),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "load_average_before": [round(x, 2) for x in load_before],
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
        "machine": platform.platform(),
        "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
        "wall_s": round(wall, 1),
    }
    print(json.dumps(result, indent=2), flush=True)
    if args.save or is_default(args):
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
        _log(f"written to {args.out}")
    return result


if __name__ == "__main__":
    main()
