"""Helpers shared by the benchmark scripts."""

from __future__ import annotations

import time

import torch


def matmul_rate(batch: int, n_res: int, groups: int, repeats: int = 30) -> float:
    """Multiply-adds per second of a reservoir-shaped batched GEMM ``[G, B, n] x [G, n, n]``."""
    h, w = torch.randn(groups, batch, n_res), torch.randn(groups, n_res, n_res)
    for _ in range(3):
        torch.bmm(h, w)
    start = time.perf_counter()
    for _ in range(repeats):
        torch.bmm(h, w)
    return groups * batch * n_res * n_res * repeats / (time.perf_counter() - start)


def save_result(result: dict[str, object], name: str, out: str | None) -> None:
    """Print ``result`` as JSON and, with ``out`` (a path, or ``"default"`` for
    ``benchmarks/results/NAME.json``), write it there with the time and load it was taken at."""
    import json
    import os
    from pathlib import Path

    text = json.dumps(result, indent=2)
    print(text)
    if out is None:
        return
    path = Path(__file__).parent / "results" / f"{name}.json" if out == "default" else Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    stamped = {**result, "measured_at": time.strftime("%Y-%m-%d %H:%M"), "load": os.getloadavg()}
    path.write_text(json.dumps(stamped, indent=2) + "\n")
