"""Benchmark: agent-steps per second of the full ball-game learning loop at B = 1 and B = 100.

The loop is the experiment's own (:class:`bumarl.experiments.ball.BallTrials`): environment,
reward exchange, four reward shapers and four actor-critic learners per trial. Reports
agent-steps per second at each batch size, their ratio (target >= 20x), and the fraction of
this machine's matmul rate that the loop's reservoir products reach (two reservoirs per agent:
the shaper's and the learner's; their sparse products' multiply-adds, one per non-zero weight,
:mod:`bumarl.agents.reservoir`; ``fraction_of_matmul_rate_dense`` counts those of the dense
products they replace), both measured in this run. ``--modes eager compiled`` (the
default) measures both execution modes of :mod:`bumarl.fusion` in the same run; compilation
happens in the warm-up episodes and is not timed. ``--repeats`` rounds alternate the batch sizes
and the fastest round of each batch size counts (interference on a shared machine only adds
time); the matmul rate is the highest of its samples before, between the rounds and after
(``matmul_rate_spread`` above 0.25 sets ``interference_suspected``).

    python benchmarks/ball_throughput.py [--batches 1 100] [--episodes 3] [--n-res 700]
                                         [--modes eager compiled] [--repeats 3] [--save [PATH]]
"""

from __future__ import annotations

import argparse
import functools
import time
from collections.abc import Callable

import torch

from _common import (
    WARMUP_EPISODES,
    add_run_options,
    apply_allocator,
    fastest_of_rounds,
    save_result,
    with_matmul_rate,
)
from bumarl.config import from_dict
from bumarl.experiments.ball import BallExperimentConfig, BallTrials


def build(batch: int, n_res: int, compile: bool) -> BallTrials:
    cfg = from_dict(
        BallExperimentConfig,
        {
            "trials": batch,
            "compile": compile,
            "shaper": {"predictor": {"reservoir": {"n_res": n_res}}},
            "learner": {"reservoir": {"n_res": n_res}},
        },
    )
    trials = BallTrials(cfg, ("interests",))
    for _ in range(WARMUP_EPISODES):  # allocations, first-touch, compilation
        trials.episode()
    return trials


def measure(trials: BallTrials, episodes: int) -> dict[str, float]:
    steps, start = 0.0, time.perf_counter()
    for _ in range(episodes):
        steps += float(trials.episode()["steps"].sum())
    wall = time.perf_counter() - start
    agent_steps = steps * 4
    # Two reservoirs per agent, the shaper's and the learner's; their counts are for all B.
    reservoirs = (trials.shaper.predictor.reservoir, trials.learner.reservoir)
    macs = sum(r.multiply_adds_per_step() for r in reservoirs) / trials.batch_size * steps
    dense = sum(r.dense_multiply_adds_per_step() for r in reservoirs) / trials.batch_size * steps
    return {
        "agent_steps_per_s": agent_steps / wall,
        "reservoir_macs_per_s": macs / wall,
        "dense_reservoir_macs_per_s": dense / wall,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 100])
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--n-res", type=int, default=700)
    add_run_options(p, "ball_throughput")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    retained = apply_allocator(args)
    lo, hi = min(args.batches), max(args.batches)

    def measure_modes(sample_rate: Callable[[], None]) -> dict[str, dict[int, dict[str, float]]]:
        measured = {}
        for mode in args.modes:
            built = {b: build(b, args.n_res, mode == "compiled") for b in args.batches}
            runs = {
                b: functools.partial(measure, trials, args.episodes) for b, trials in built.items()
            }
            measured[mode] = fastest_of_rounds(
                runs, args.repeats, cost=lambda r: -r["agent_steps_per_s"], between=sample_rate
            )
        return measured

    measured, matmul = with_matmul_rate(measure_modes, hi, args.n_res, 4)
    rate = matmul.rate
    out: dict[str, object] = {
        "n_res": args.n_res,
        "threads": args.threads,
        "retain_freed_memory": retained,
        **matmul.report(),
    }
    for mode, results in measured.items():
        out[mode] = {
            "agent_steps_per_s": {
                str(b): round(r["agent_steps_per_s"], 1) for b, r in results.items()
            },
            f"ratio_B{hi}_over_B{lo}": round(
                results[hi]["agent_steps_per_s"] / results[lo]["agent_steps_per_s"], 1
            ),
            "fraction_of_matmul_rate": {
                str(b): round(r["reservoir_macs_per_s"] / rate, 3) for b, r in results.items()
            },
            "fraction_of_matmul_rate_dense": {
                str(b): round(r["dense_reservoir_macs_per_s"] / rate, 3) for b, r in results.items()
            },
        }
    save_result(out, "ball_throughput", args.save)


if __name__ == "__main__":
    main()
