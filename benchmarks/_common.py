"""Helpers shared by the benchmark scripts."""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TypeVar

import torch

from bumarl.allocator import retain_freed_memory

K = TypeVar("K")
R = TypeVar("R")

MODES = ("eager", "compiled")
"""Execution modes of :mod:`bumarl.fusion` that the step benchmarks compare."""
WARMUP_EPISODES = 2
"""Episodes before the clock starts: the second compiles the first step of a later episode,
a variant of its own (the readout has a step to apply but no previous features)."""


def matmul_rate(batch: int, n_res: int, groups: int, repeats: int = 30) -> float:
    """Multiply-adds per second of a dense batched GEMM of the reservoir's shape ``[G, B, n] x
    [G, n, n]`` (the reference rate; the reservoir's own product is sparse), over ``repeats``
    products."""
    h, w = torch.randn(groups, batch, n_res), torch.randn(groups, n_res, n_res)
    for _ in range(3):
        torch.bmm(h, w)
    start = time.perf_counter()
    for _ in range(repeats):
        torch.bmm(h, w)
    return groups * batch * n_res * n_res * repeats / (time.perf_counter() - start)


class MatmulRate:
    """Samples of :func:`matmul_rate` taken through a run: before it, after it and (passed to
    :func:`fastest_of_rounds` as ``between``) after every round. The rate is the highest sample:
    a slowed moment during one would understate the rate and flatter every fraction of it. The
    spread ``max / min - 1`` says whether the machine changed speed during the run: above
    ``SPREAD_LIMIT`` the fractions are suspect in either direction (``interference_suspected``)."""

    SPREAD_LIMIT = 0.25

    def __init__(self, batch: int, n_res: int, groups: int, repeats: int = 30) -> None:
        self.shape, self.repeats = (batch, n_res, groups), repeats
        self.samples: list[float] = []

    def sample(self) -> None:
        self.samples.append(matmul_rate(*self.shape, repeats=self.repeats))

    @property
    def rate(self) -> float:
        return max(self.samples)

    def report(self) -> dict[str, object]:
        """The JSON's fields: the rate, the samples' spread and whether it is suspect."""
        spread = max(self.samples) / min(self.samples) - 1
        return {
            "matmul_gmacs_per_s": round(self.rate / 1e9, 1),
            "matmul_rate_samples": len(self.samples),
            "matmul_rate_spread": round(spread, 3),
            "interference_suspected": spread > self.SPREAD_LIMIT,
        }


def with_matmul_rate(
    work: Callable[[Callable[[], None]], R],
    batch: int,
    n_res: int,
    groups: int,
    repeats: int = 30,
) -> tuple[R, MatmulRate]:
    """``work(sample)`` with the matmul rate sampled before and after it and wherever ``work``
    calls ``sample`` (after each of its rounds)."""
    rate = MatmulRate(batch, n_res, groups, repeats)
    rate.sample()
    out = work(rate.sample)
    rate.sample()
    return out, rate


def add_allocator_option(p: argparse.ArgumentParser) -> None:
    """``--system-allocator``: measure without :func:`bumarl.allocator.retain_freed_memory`."""
    p.add_argument(
        "--system-allocator",
        action="store_true",
        help="keep glibc's default thresholds (the bumarl command raises them)",
    )


def apply_allocator(args: argparse.Namespace) -> bool:
    """Raise the allocator's thresholds as the ``bumarl`` command does, unless told not to;
    whether they were raised (the JSON's ``retain_freed_memory``)."""
    return False if args.system_allocator else retain_freed_memory()


def add_device_option(p: argparse.ArgumentParser) -> None:
    """``--device cpu|cuda`` of the chapter-3 benchmarks."""
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="torch device")


def check_device(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Exit 2 (argparse's error) for ``--device cuda`` where torch finds no GPU."""
    if args.device == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda but torch finds no GPU; allowed here: cpu")


def add_run_options(p: argparse.ArgumentParser, name: str) -> None:
    """The options every step benchmark takes: threads, modes, rounds and where to save."""
    add_allocator_option(p)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    p.add_argument("--repeats", type=int, default=3, help="rounds; the fastest of each counts")
    add_save_option(p, name)


def add_save_option(p: argparse.ArgumentParser, name: str) -> None:
    """``--save [PATH]``: also write the JSON (:func:`save_result`)."""
    p.add_argument(
        "--save",
        nargs="?",
        const="default",
        metavar="PATH",
        help=f"also write the JSON (default PATH: benchmarks/results/{name}.json)",
    )


def fastest_of_rounds(
    runs: Mapping[K, Callable[[], R]],
    repeats: int,
    cost: Callable[[R], float],
    between: Callable[[], None] | None = None,
) -> dict[K, R]:
    """Call every run ``repeats`` times, alternating between them, and keep for each the
    result of least ``cost``: on a shared machine interference only ever adds time, and
    alternating keeps it from falling on one side of a comparison alone. ``between`` is called
    after every round (a :class:`MatmulRate` sample)."""
    best: dict[K, R] = {}
    for _ in range(repeats):
        for key, run in runs.items():
            result = run()
            if key not in best or cost(result) < cost(best[key]):
                best[key] = result
        if between is not None:
            between()
    return best


def save_result(result: dict[str, object], name: str, out: str | None) -> None:
    """Print ``result`` as JSON and, with ``out`` (a path, or ``"default"`` for
    ``benchmarks/results/NAME.json``), write it there with the time and load it was taken at."""
    print(json.dumps(result, indent=2))
    if out is None:
        return
    path = Path(__file__).parent / "results" / f"{name}.json" if out == "default" else Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    stamped = {**result, "measured_at": time.strftime("%Y-%m-%d %H:%M"), "load": os.getloadavg()}
    path.write_text(json.dumps(stamped, indent=2) + "\n")
