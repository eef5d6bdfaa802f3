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
