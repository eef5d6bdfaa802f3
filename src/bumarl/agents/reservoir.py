"""Batched echo-state network: the reservoir features of dissertation §2.5.1 and SPEC §3.

A reservoir is a fixed, sparse, random recurrent layer ``h_t = (1 - a) h_{t-1} + a tanh(W h_{t-1}
+ W_in u_t + b)`` whose spectral radius is scaled below 1 (the echo-state property: the state
forgets its initial condition). Only linear readouts on ``h`` are trained, by the components
that use the features (reward predictor, actor, critic).

Layout. A reservoir serves ``G`` agents (each with its own random weights) across ``B`` trials.
The weights are drawn once from a generator and shared by the ``B`` trials, so one step is ``G``
dense matrix products ``[B, n_res] x [n_res, n_res]`` (compute-bound, near the machine's matmul
rate) instead of ``B * G`` matrix-vector products that would read ``B`` times more weights per
step. Trials therefore differ in everything but the reservoir draw (environment, exploration,
readouts, communication noise); ``seed`` picks the draw.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from bumarl.checks import check_positive_ints
from bumarl.config import param, validate


@dataclass(frozen=True)
class ReservoirConfig:
    """Echo-state network hyper-parameters (Table 2.2 gives only ``n_res``)."""

    n_res: int = param(700, "number of reservoir neurons N_res (Table 2.2)", low=1)
    spectral_radius: float = param(
        0.95, "largest |eigenvalue| of the recurrent weights", low=0.0, high=1.0, high_open=True
    )
    density: float = param(
        0.1, "fraction of non-zero recurrent weights", low=0.0, high=1.0, low_open=True
    )
    input_scale: float = param(1.0, "input weights ~ U(-s, s) on normalised inputs", low=0.0)
    bias_scale: float = param(0.1, "neuron biases ~ U(-s, s)", low=0.0)
    leak: float = param(
        1.0, "leak rate a (1 = plain ESN; smaller: slower memory)", low=0.0, high=1.0, low_open=True
    )


@functools.lru_cache(maxsize=16)
def draw_weights(
    n_inputs: int, n_groups: int, config: ReservoirConfig, seed: int
) -> tuple[Tensor, Tensor, Tensor]:
    """The fixed random weights ``(W^T, W_in, b)`` of ``G`` reservoirs, float64.

    Cached: the eigen-decomposition that scales the spectral radius costs about a second for
    four 700-neuron reservoirs, and every condition of an experiment reuses the same draw.
    Raises ValueError for a draw of spectral radius 0 (its connections form no cycle, which
    small or very sparse reservoirs can draw), which cannot be scaled; an experiment draws its
    reservoirs before it writes anything (``BallExperiment.check``).
    """
    g = torch.Generator().manual_seed(seed)
    n = config.n_res
    w = torch.rand(n_groups, n, n, generator=g, dtype=torch.float64) * 2 - 1
    w = w * (torch.rand(n_groups, n, n, generator=g, dtype=torch.float64) < config.density)
    radius = torch.linalg.eigvals(w).abs().amax(-1)
    if bool((radius < 1e-9).any()):
        raise ValueError(
            f"the sparse recurrent draw has spectral radius 0 (n_res={n}, density="
            f"{config.density}): too few connections for a reservoir; raise n_res or density"
        )
    w = w * (config.spectral_radius / radius)[:, None, None]
    w_in = (torch.rand(n_groups, n_inputs, n, generator=g, dtype=torch.float64) * 2 - 1) * (
        config.input_scale
    )
    bias = (torch.rand(n_groups, 1, n, generator=g, dtype=torch.float64) * 2 - 1) * (
        config.bias_scale
    )
    # Transposed for right-multiplication of row-vector states [G, B, n].
    return w.transpose(1, 2).contiguous(), w_in, bias


class EchoStateNetwork:
    """``G`` fixed random reservoirs advanced for ``B`` trials in lock-step.

    >>> esn = EchoStateNetwork(n_inputs=3, n_groups=2, batch_size=5,
    ...                        config=ReservoirConfig(n_res=16), seed=0)
    >>> esn.step(torch.zeros(5, 2, 3)).shape
    torch.Size([5, 2, 16])
    """

    def __init__(
        self,
        n_inputs: int,
        n_groups: int,
        batch_size: int,
        config: ReservoirConfig,
        seed: int,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
    ) -> None:
        validate(config)
        check_positive_ints(n_inputs=n_inputs, n_groups=n_groups, batch_size=batch_size)
        self.config = config
        self.n_inputs, self.n_groups, self.batch_size = n_inputs, n_groups, batch_size
        w_rec, w_in, bias = draw_weights(n_inputs, n_groups, config, seed)
        # Copies, so that no reservoir can alter the cached draw that others share.
        self.w_rec = w_rec.to(dtype=dtype, device=device, copy=True)
        self.w_in = w_in.to(dtype=dtype, device=device, copy=True)
        self.bias = bias.to(dtype=dtype, device=device, copy=True)
        self._h = torch.zeros(n_groups, batch_size, config.n_res, dtype=dtype, device=device)
        # Each step writes its state into the other of two buffers (the one not read): memory
        # reused every other step is still in cache, while a fresh 1 MB block per step costs
        # the step its cache misses (measured: the step's other work ran ~0.1 ms slower).
        self._buffers = (torch.empty_like(self._h), torch.empty_like(self._h))
        self._next = 0

    @property
    def n_features(self) -> int:
        return self.config.n_res

    @property
    def state(self) -> Tensor:
        """The reservoir state ``[B, G, n_res]``: a view, valid until the step after next
        (the reservoir alternates between two buffers); clone it to keep it longer."""
        return self._h.transpose(0, 1)

    def reset(self) -> None:
        """Zero the state of every trial (episode start)."""
        self._h = torch.zeros_like(self._h)

    def step(self, u: Tensor) -> Tensor:
        """One step with inputs ``u [B, G, n_inputs]``; returns the state ``[B, G, n_res]``
        (see :attr:`state`: it is overwritten by the step after next)."""
        expected = (self.batch_size, self.n_groups, self.n_inputs)
        if tuple(u.shape) != expected:
            raise ValueError(f"u must have shape {list(expected)}, got {list(u.shape)}")
        pre = self._buffers[self._next]  # never self._h, which the product reads
        self._next ^= 1
        # The small input product and the bias first, then the recurrent product accumulates
        # onto them: no concatenation of [h, u] (a copy of the whole state) per step.
        torch.baddbmm(self.bias, u.transpose(0, 1).to(self._h.dtype), self.w_in, out=pre)
        pre.baddbmm_(self._h, self.w_rec)
        a = self.config.leak
        h = pre.tanh_()
        self._h = h if a == 1.0 else (1 - a) * self._h + a * h
        return self.state

    def state_dict(self) -> dict[str, Tensor]:
        return {"h": self._h.clone()}

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        self._h = state["h"].clone()

    def multiply_adds_per_step(self) -> int:
        """Multiply-adds of one :meth:`step` (recurrent plus input products), for benchmarks."""
        n = self.config.n_res
        return self.n_groups * self.batch_size * n * (n + self.n_inputs)


def feature_scale(n_features: int, normalize: bool) -> float:
    """The factor :func:`feature_rows` applies to reservoir states: ``1 / sqrt(n_features)``
    where the readouts' features are normalised (their squared norm then stays about the same
    whatever the reservoir's size), else 1."""
    return 1 / math.sqrt(n_features) if normalize else 1.0


def feature_rows(h: Tensor, scale: float = 1.0, out: Tensor | None = None) -> Tensor:
    """Reservoir states ``h [B, G, n_res]`` as the readouts' feature rows ``[B * G, n_res + 1]``:
    ``scale * h`` and a bias column of ones, written into one tensor (no pad, no second copy;
    the one copy out of the reservoir's ``[G, B]`` layout): ``out`` (contiguous, of that shape)
    or a new one."""
    b, g, n = h.shape
    phi = h.new_empty(b * g, n + 1) if out is None else out
    phi[:, n] = 1.0
    torch.mul(h, scale, out=phi[:, :n].view(b, g, n))
    return phi
