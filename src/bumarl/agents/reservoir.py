"""Batched echo-state network: the reservoir features of dissertation §2.5.1 and SPEC §3.

A reservoir is a fixed, sparse, random recurrent layer ``h_t = (1 - a) h_{t-1} + a tanh(W h_{t-1}
+ W_in u_t + b)`` whose spectral radius is scaled below 1 (the echo-state property: the state
forgets its initial condition). Only linear readouts on ``h`` are trained, by the components
that use the features (reward predictor, actor, critic).

Layout. A reservoir serves ``G`` agents (each with its own random weights) across ``B`` trials.
The weights are drawn once from a generator and shared by the ``B`` trials, so one step is one
product of the ``G`` recurrent matrices with all ``B`` states at once, instead of ``B * G``
matrix-vector products that would read ``B`` times more weights per step. Trials therefore
differ in everything but the reservoir draw (environment, exploration, readouts, communication
noise); ``seed`` picks the draw.

The recurrent matrices are sparse (``density`` of them non-zero, 0.1 by default), so the product
is a sparse one: the ``G`` matrices form one block-diagonal CSR matrix ``[G n_res, G n_res]``
that multiplies the states held as columns, ``[G n_res, B]``. It does ``density`` times the
multiply-adds of ``G`` dense products ``[B, n_res] x [n_res, n_res]``, and at Table 2.2's sizes
(``B = 100``, 4 agents, ``n_res = 700``) takes about half their time on 2 cores (0.6-0.7
against 1.4 ms, standalone, measured; MKL's sparse kernel runs at about a fifth of the dense
rate). With MKL a batch of trials then rounds as the trials would alone (measured: 7 trials'
float32 states bit-identical to 7 single ones' over 20 steps). The rounding differs from a
dense product's (the sums run in another order), so runs are not bit-identical to those made
with one. Near ``density`` 1 a dense product would be faster (about 5x at density 1, where CSR
stores every weight); the sparse one serves every density, so that one code path rounds alike.
"""

from __future__ import annotations

import copy
import functools
import math
import warnings
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from bumarl.checks import check_float_dtype, check_positive_ints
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
    # Transposed, for right-multiplication of row-vector states (the convention of w_rec and
    # of the readouts' rows; the step itself multiplies columns by W).
    return w.transpose(1, 2).contiguous(), w_in, bias


def block_diagonal_csr(w: Tensor) -> Tensor:
    """The non-zeros of ``G`` matrices ``w [G, n, m]`` as one block-diagonal sparse CSR matrix
    ``[G n, G m]`` (``torch.block_diag`` would build it dense first: ``G^2`` times the size)."""
    g, n, m = w.shape
    group, row, col = w.nonzero(as_tuple=True)  # in row-major order, as CSR lists them
    crow = torch.zeros(g * n + 1, dtype=torch.int64, device=w.device)
    torch.cumsum(torch.bincount(group * n + row, minlength=g * n), 0, out=crow[1:])
    # 32-bit indices where they fit: MKL's kernel takes them as they are (int64 ones it
    # converts on every product), and they are half the bytes to read.
    index = torch.int32 if w.numel() < 2**31 else torch.int64
    with warnings.catch_warnings():
        # torch's notice that its CSR support is in beta: its product is all that is used.
        warnings.filterwarnings("ignore", "Sparse CSR tensor support is in beta")
        return torch.sparse_csr_tensor(
            crow.to(index),
            (group * m + col).to(index),
            w[group, row, col],
            (g * n, g * m),
            check_invariants=True,
        )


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
        check_float_dtype(dtype, "the sparse recurrent product has no kernel for narrower ones")
        self.config = config
        self.n_inputs, self.n_groups, self.batch_size = n_inputs, n_groups, batch_size
        w_rec, w_in, bias = draw_weights(n_inputs, n_groups, config, seed)
        # Copies, so that no reservoir can alter the cached draw that others share.
        self.w_in = w_in.to(dtype=dtype, device=device, copy=True)
        self.bias = bias.to(dtype=dtype, device=device, copy=True)
        # W (column form, the transpose of the draw's W^T) of every group, block-diagonal.
        # Built where the draw is (the CPU): the non-zeros' pattern is read there once.
        self._w_rec = block_diagonal_csr(w_rec.transpose(1, 2).to(dtype)).to(device)
        # The states as columns, [G, n_res, B]: the sparse product's layout (see the module).
        self._h = torch.zeros(n_groups, config.n_res, batch_size, dtype=dtype, device=device)

    def __deepcopy__(self, memo: dict[int, Any]) -> EchoStateNetwork:
        # torch deep-copies no sparse CSR tensor (it has no storage); clone() copies one.
        new = copy.copy(self)
        memo[id(self)] = new
        for name, value in vars(self).items():
            copied = value.clone() if name == "_w_rec" else copy.deepcopy(value, memo)
            setattr(new, name, copied)
        return new

    @property
    def w_rec(self) -> Tensor:
        """The recurrent weights ``W^T [G, n_res, n_res]`` (for right-multiplication of row
        states, as :func:`draw_weights` returns them), dense: a copy made from the sparse form
        that the step uses."""
        g, n = self.n_groups, self.config.n_res
        w, crow = self._w_rec, self._w_rec.crow_indices()
        # output_size: known, so that no count is read back (and the meta device works).
        row = torch.arange(g * n, device=crow.device).repeat_interleave(
            crow.diff(), output_size=w.values().numel()
        )
        w_t = w.values().new_zeros(g, n, n)
        w_t[row // n, w.col_indices() % n, row % n] = w.values()
        return w_t

    @property
    def n_features(self) -> int:
        return self.config.n_res

    @property
    def state(self) -> Tensor:
        """The reservoir state ``[B, G, n_res]``: a view of the columns the next step reads
        (each step makes new ones); clone it to change it."""
        return self._h.permute(2, 0, 1)

    def reset(self) -> None:
        """Zero the state of every trial (episode start)."""
        self._h = torch.zeros_like(self._h)

    def step(self, u: Tensor) -> Tensor:
        """One step with inputs ``u [B, G, n_inputs]``; returns the state ``[B, G, n_res]``
        (see :attr:`state`)."""
        expected = (self.batch_size, self.n_groups, self.n_inputs)
        if tuple(u.shape) != expected:
            raise ValueError(f"u must have shape {list(expected)}, got {list(u.shape)}")
        g, n, b = self._h.shape
        # W h for every group and trial in one sparse product, then W_in u and b added onto
        # it in place: the columns' layout needs no copy of the state on the way.
        pre = torch.sparse.mm(self._w_rec, self._h.view(g * n, b)).view(g, n, b)
        pre.baddbmm_(self.w_in.transpose(1, 2), u.permute(1, 2, 0).to(pre.dtype))
        h = pre.add_(self.bias.transpose(1, 2)).tanh_()
        a = self.config.leak
        self._h = h if a == 1.0 else (1 - a) * self._h + a * h
        return self.state

    def state_dict(self) -> dict[str, Tensor]:
        """The state as ``h [G, B, n_res]`` (the layout of the versions before, whose
        checkpoints :meth:`load_state_dict` reads)."""
        return {"h": self._h.transpose(1, 2).clone(memory_format=torch.contiguous_format)}

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        """Restore a :meth:`state_dict`'s ``h [G, B, n_res]``, copied (the state held afterwards
        shares no memory with ``state``) to the reservoir's dtype and device."""
        h = state["h"]
        expected = (self.n_groups, self.batch_size, self.config.n_res)
        if tuple(h.shape) != expected:
            raise ValueError(
                f"h must have shape [G, B, n_res] = {list(expected)}, got {list(h.shape)}"
            )
        # copy=True: where h already lies in the columns' order, its transpose is contiguous
        # and would otherwise be that very tensor.
        self._h = h.transpose(1, 2).to(self._h, memory_format=torch.contiguous_format, copy=True)

    def multiply_adds_per_step(self) -> int:
        """Multiply-adds of one :meth:`step` (the sparse recurrent product's, one per non-zero
        weight and trial, plus the dense input product's), for benchmarks."""
        return self.batch_size * (self._w_rec.values().numel() + self._dense_input_macs())

    def dense_multiply_adds_per_step(self) -> int:
        """Multiply-adds of one step computed with dense recurrent matrices (every weight,
        zero or not), for benchmarks that compare with a dense product."""
        n = self.config.n_res
        return self.batch_size * (self.n_groups * n * n + self._dense_input_macs())

    def _dense_input_macs(self) -> int:
        return self.n_groups * self.config.n_res * self.n_inputs


def feature_scale(n_features: int, normalize: bool) -> float:
    """The factor :func:`feature_rows` applies to reservoir states: ``1 / sqrt(n_features)``
    where the readouts' features are normalised (their squared norm then stays about the same
    whatever the reservoir's size), else 1."""
    return 1 / math.sqrt(n_features) if normalize else 1.0


def feature_rows(h: Tensor, scale: float = 1.0, out: Tensor | None = None) -> Tensor:
    """Reservoir states ``h [B, G, n_res]`` as the readouts' feature rows ``[B * G, n_res + 1]``:
    ``scale * h`` and a bias column of ones, written into one tensor (no pad, no second copy;
    the one copy out of the reservoir's columns ``[G, n_res, B]``): ``out`` (contiguous, of
    that shape) or a new one."""
    b, g, n = h.shape
    phi = h.new_empty(b * g, n + 1) if out is None else out
    phi[:, n] = 1.0
    torch.mul(h, scale, out=phi[:, :n].view(b, g, n))
    return phi
