"""Benchmark: one RewardShaper step plus one ball-game step, B trials x 4 agents.

The shaper step is Alg. 1 lines 14-19 in one call (``shape(x, r_prev, mask)``; compiled, one
fused pass from an episode's third step on), as the ball experiment runs it. Reports
milliseconds per batched step and the fraction of the matmul bound it reaches: the
reservoir's multiply-adds per step divided by this machine's torch matmul rate, both measured in
this run (a dense GEMM ``[B, n_res] x [n_res, n_res]`` per agent). A fraction of 1 would mean
the step costs no more than its reservoir product at that rate. The reservoir's recurrent
product is sparse (:mod:`bumarl.agents.reservoir`: one multiply-add per non-zero weight, a
tenth of the dense product's at the default density), so two bounds are reported:
``matmul_bound_ms`` counts the multiply-adds the reservoir does, ``dense_matmul_bound_ms`` those
of the dense product it replaces (every weight, zero or not), with ``fraction_of_bound`` and
``fraction_of_dense_bound`` per mode. Both execution
modes of :mod:`bumarl.fusion` are measured in the same run (``--modes``), in ``--repeats``
alternating rounds of which the fastest counts; compilation happens in the warm-up steps and is
not timed. The matmul rate is the highest of its samples before, between the rounds and after;
``matmul_rate_spread`` (their max / min - 1) above 0.25 sets ``interference_suspected``: the
machine changed speed during the run, and the fraction may be off either way. Each mode also
reports its milliseconds per part of the step (``shape``, ``env``), and the predictor's
reservoir is timed alone (``reservoir_alone_ms``, its share of ``shape``).

``--in-place`` adds one more compiled run in which the step's functions are timed where they
run, inside the loop, with whatever the rest of the step left in the caches (``in_place_ms``,
per step: the reservoir; its feature rows; the rest of ``shape``, that is the readout with
the deferred SGD step, the tail and the NLL gradient, one compiled pass from an episode's
third step on, with the checks and bookkeeping around it). The wrappers add a little time of
their own; this run is not part of the fraction.

    python benchmarks/shaper_step.py [--trials 100] [--n-res 700] [--steps 200] [--threads 2]
                                     [--modes eager compiled] [--repeats 3] [--in-place]
                                     [--save [PATH]]
"""

from __future__ import annotations

import argparse
import functools
import time
from collections.abc import Callable
from typing import Any

import torch

from _common import (
    WARMUP_EPISODES,
    add_run_options,
    apply_allocator,
    fastest_of_rounds,
    save_result,
    with_matmul_rate,
)
from bumarl.agents.reservoir import EchoStateNetwork, ReservoirConfig
from bumarl.envs.ball import BallGame
from bumarl.shaping.predictor import PredictorConfig
from bumarl.shaping.shaper import RewardShaper, ShaperConfig

PARTS = ("shape", "env")
IN_PLACE_PARTS = ("reservoir", "feature_rows", "rest_of_shape")
WARMUP_STEPS = 10
"""Steps of each warm-up episode (compilation happens in them)."""


def time_steps(
    b: int,
    n_res: int,
    steps: int,
    compile: bool,
    instrument: Callable[[RewardShaper], None] | None = None,
    on_step: Callable[[bool], None] | None = None,
) -> tuple[float, tuple[int, int], dict[str, float]]:
    """Seconds per shaper + ball step (warm-up excluded), the reservoir's multiply-adds (those
    it does, and those of the dense product), and the seconds per step of each part: ``shape``
    (Alg. 1 lines 14-19: reservoir, readout, the shaper's tail and the update, which records
    the SGD step that the next readout applies) and ``env`` (the ball game).

    ``instrument`` is called with the shaper once it is built; ``on_step`` before every step,
    with whether the step is timed (past the warm-up)."""
    n = BallGame.n_agents
    cfg = ShaperConfig(predictor=PredictorConfig(reservoir=ReservoirConfig(n_res=n_res)))
    shaper = RewardShaper(8, list(range(n)), n, b, cfg, seed=0, compile=compile)
    if instrument is not None:
        instrument(shaper)
    env = BallGame(b, compile=compile)
    gen = torch.Generator().manual_seed(0)
    actions = torch.randn(steps, b, n, 2, generator=gen) * 2

    def episode_start() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        shaper.reset()
        obs = env.reset(seeds=list(range(b)))
        r = torch.zeros(b, n, n)
        return obs, r, torch.zeros(b, n, n, dtype=torch.bool)

    parts = dict.fromkeys(PARTS, 0.0)
    # Warm-up: WARMUP_EPISODES short episodes, so that every variant of the step is compiled
    # before the clock starts; then the timed steps, from an episode's start.
    warmup = WARMUP_STEPS * WARMUP_EPISODES
    restarts = set(range(WARMUP_STEPS, warmup + 1, WARMUP_STEPS))
    obs, r_prev, mask = episode_start()
    for k in range(warmup + steps):
        is_timed = k >= warmup
        if k in restarts:
            obs, r_prev, mask = episode_start()
        if on_step is not None:
            on_step(is_timed)
        a = actions[k % steps]
        t0 = time.perf_counter()
        x = torch.cat([obs * 0.5, a / 5], -1)
        shaper.shape(x, r_prev, mask, active=~env.done)
        t1 = time.perf_counter()
        obs, reward, done = env.step(a)
        r_prev = reward[:, None, :].expand(b, n, n)
        mask = torch.ones(b, n, n, dtype=torch.bool)
        t2 = time.perf_counter()
        if is_timed:
            for part, seconds in zip(PARTS, (t1 - t0, t2 - t1), strict=True):
                parts[part] += seconds / steps
        if bool(done.all()):
            obs, r_prev, mask = episode_start()
    reservoir = shaper.predictor.reservoir
    assert reservoir is not None
    macs = (reservoir.multiply_adds_per_step(), reservoir.dense_multiply_adds_per_step())
    return sum(parts.values()), macs, parts


def time_reservoir(b: int, n_res: int, steps: int) -> float:
    """Seconds per step of the predictor's reservoir alone (its share of ``shape``)."""
    n = BallGame.n_agents
    esn = EchoStateNetwork(8, n, b, ReservoirConfig(n_res=n_res), seed=0)
    u = torch.randn(b, n, 8, generator=torch.Generator().manual_seed(0))
    for _ in range(5):
        esn.step(u)
    start = time.perf_counter()
    for _ in range(steps):
        esn.step(u)
    return (time.perf_counter() - start) / steps


def time_in_place(b: int, n_res: int, steps: int) -> dict[str, float]:
    """Seconds per step of each of the step's parts (IN_PLACE_PARTS), timed inside a compiled
    run; each wrapper's time less that of the wrapped parts inside it."""
    totals: dict[str, float] = dict.fromkeys(("reservoir", "features", "shape"), 0.0)
    timing = [False]  # only the timed steps count, not the warm-up

    def timed(name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def call(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            out = fn(*args, **kwargs)
            if timing[0]:
                totals[name] += time.perf_counter() - start
            return out

        return call

    def instrument(shaper: RewardShaper) -> None:
        predictor = shaper.predictor
        assert predictor.reservoir is not None
        reservoir = predictor.reservoir
        reservoir.step = timed("reservoir", reservoir.step)
        predictor._next_features = timed("features", predictor._next_features)
        shaper.shape = timed("shape", shaper.shape)  # type: ignore[method-assign]

    def on_step(is_timed: bool) -> None:
        timing[0] = is_timed

    time_steps(b, n_res, steps, True, instrument, on_step)
    reservoir, features, shape = (totals[k] / steps for k in totals)
    return dict(
        zip(IN_PLACE_PARTS, (reservoir, features - reservoir, shape - features), strict=True)
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--n-res", type=int, default=700)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument(
        "--in-place", action="store_true", help="also time the step's functions inside the loop"
    )
    add_run_options(p, "shaper_step")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    b = args.trials
    result: dict[str, object] = {
        "trials": b,
        "agents": BallGame.n_agents,
        "n_res": args.n_res,
        "threads": args.threads,
        "retain_freed_memory": apply_allocator(args),
    }
    runs = {
        m: functools.partial(time_steps, b, args.n_res, args.steps, m == "compiled")
        for m in args.modes
    }

    def measure(
        sample_rate: Callable[[], None],
    ) -> tuple[dict[str, tuple[float, tuple[int, int], dict[str, float]]], float]:
        timings = fastest_of_rounds(runs, args.repeats, cost=lambda t: t[0], between=sample_rate)
        reservoir_s = min(time_reservoir(b, args.n_res, args.steps) for _ in range(args.repeats))
        return timings, reservoir_s

    (timings, reservoir_s), matmul = with_matmul_rate(
        measure, b, args.n_res, BallGame.n_agents, repeats=50
    )
    macs, dense_macs = next(iter(timings.values()))[1]
    bound_s, dense_bound_s = macs / matmul.rate, dense_macs / matmul.rate
    result.update(
        {
            "reservoir_mmacs_per_step": round(macs / 1e6, 1),
            "dense_reservoir_mmacs_per_step": round(dense_macs / 1e6, 1),
            **matmul.report(),
            "matmul_bound_ms": round(bound_s * 1e3, 3),
            "dense_matmul_bound_ms": round(dense_bound_s * 1e3, 3),
            "reservoir_alone_ms": round(reservoir_s * 1e3, 3),
        }
    )
    for mode, (step_s, _, parts) in timings.items():
        result[mode] = {
            "ms_per_step": round(step_s * 1e3, 3),
            "fraction_of_bound": round(bound_s / step_s, 3),
            "fraction_of_dense_bound": round(dense_bound_s / step_s, 3),
            "ms_per_part": {part: round(sec * 1e3, 3) for part, sec in parts.items()},
        }
    if args.in_place:
        result["in_place_ms"] = {
            part: round(sec * 1e3, 3)
            for part, sec in time_in_place(b, args.n_res, args.steps).items()
        }
    save_result(result, "shaper_step", args.save)


if __name__ == "__main__":
    main()
