"""Batched diagonal-Gaussian dynamics model ``p_m(s' | s, a; theta)`` (SPEC §2, dissertation 3.5.1).

An MLP (3 hidden layers x 100, ReLU, as in §3.5.1) maps the normalised ``(s, a)`` to the mean
and log-variance of the normalised state difference ``s' - s`` (the output layer's first
``obs_dim`` columns are the mean, the last ``obs_dim`` the raw log-variance). One instance
holds ``E`` independent models: every weight is ``[E, in, out]`` and every layer is one
``torch.baddbmm``, so a whole sweep (or the twin models of eq. 3.14) trains in one vectorised
pass; all tensors are batch-first ``[E, n, dim]``. Summing the per-model losses before
``backward`` keeps the models independent, since each parameter slice only receives its own
model's gradient (use ``TAdam(..., n_batch_dims=1)`` so that t-Adam's weights are per model
too).

Log-variance soft bounds follow PETS (Chua et al. 2018) and mbrl-lib's ``GaussianMLP``: the raw
output is squashed between per-dimension bounds,
``lv = max_lv - softplus(max_lv - raw)``, then ``lv = min_lv + softplus(lv - min_lv)``,
with defaults ``max_lv = 0.5`` and ``min_lv = -10`` (PETS' initial values, also mbrl-lib's),
both in the normalised delta space. The bounds are soft: the result may pass ``max_lv`` by
``softplus(min_lv - max_lv)`` (~3e-5 at the defaults). They are fixed by default, as in
mbrl-lib (``learn_logvar_bounds=False``). Learnt without a penalty they drift wherever the
prediction sits near them, about linearly in the steps: measured on lunar (3,000 transitions,
t-Adam at lr 1e-4, one model), after 10,200 steps the floor of a binary leg-contact dimension
(whose confidence decides the worst loss) had sunk from -10 to -10.89 under the Mean loss and
the ceiling risen from 0.5 to 1.15 under the Worst loss; a paper run takes ~150,000 steps.
``learn_log_var_bounds=True`` makes them parameters, as in PETS, which then adds
:meth:`GaussianDynamicsModel.log_var_bound_penalty` to its loss (weighted by 0.01) to keep them
tight; the caller decides whether to, since the dissertation's losses (eq. 3.5-3.8) do not
contain it.

:meth:`GaussianDynamicsModel.rollout_nll` is the inner part of eq. 3.18. Index reading (SPEC
§2): a window holds ``s_0..s_H`` and ``a_0..a_{H-1}``; the mean prediction is rolled ``H - 1``
steps open-loop from ``s_0`` and the NLL of the true ``s_H`` is scored, so ``H = 1`` is the
one-step NLL (eq. 3.18 as printed would score ``s_{H+1}``).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bumarl.checks import check_finite, check_float_dtype, check_floating, check_positive_ints
from bumarl.dynamics.losses import gaussian_nll, gaussian_nll_unchecked

# Standard deviations below this are treated as constant features and left unscaled (the
# PETS / mbrl-lib normaliser rule): dividing by ~0 would blow up any value unseen in the fit.
_MIN_STD = 1e-6


class BatchedLinear(nn.Module):
    """``E`` independent affine maps ``x [E, n, in] -> [E, n, out]`` in one ``baddbmm``.

    Initialised per model like ``nn.Linear``: weights and biases ~ U(-1/sqrt(in), 1/sqrt(in)).
    """

    def __init__(
        self,
        n_models: int,
        in_features: int,
        out_features: int,
        dtype: torch.dtype | None = None,
        device: str | torch.device | None = None,
    ) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        kw: dict[str, Any] = {"dtype": dtype, "device": device}
        self.weight = nn.Parameter(
            torch.empty(n_models, in_features, out_features, **kw).uniform_(-bound, bound)
        )
        self.bias = nn.Parameter(
            torch.empty(n_models, 1, out_features, **kw).uniform_(-bound, bound)
        )

    def forward(self, x: Tensor) -> Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


def _check_shape(name: str, t: Tensor, shape: tuple[int, ...]) -> None:
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")


def _relu_in_place() -> nn.Module:
    return nn.ReLU(inplace=True)


def _mean_std(data: Tensor) -> tuple[Tensor, Tensor]:
    """Mean and population std over the transitions (dim -2), a std below ``_MIN_STD`` (a
    constant feature) replaced by 1."""
    std = data.std(dim=-2, keepdim=True, correction=0)
    return data.mean(dim=-2, keepdim=True), torch.where(std < _MIN_STD, torch.ones_like(std), std)


class GaussianDynamicsModel(nn.Module):
    """``E`` independent diagonal-Gaussian models of ``s' | s, a`` predicting ``s' - s``.

    Args:
        obs_dim: state dimension (>= 1).
        act_dim: action dimension (>= 1; one-hot for discrete actions).
        n_models: number ``E`` of independent models held in the batch dimension.
        hidden: widths of the hidden layers (default three layers of 100, §3.5.1).
        activation: factory of the hidden activation module (default ``nn.ReLU`` in place:
            it overwrites the fresh output of its ``baddbmm``, which no gradient needs, and so
            saves one ``[E, n, width]`` buffer per layer and step).
        min_log_var, max_log_var: soft bounds of the log-variance in normalised delta units
            (PETS / mbrl-lib defaults -10 and 0.5), one per model and dimension.
        learn_log_var_bounds: train the bounds as parameters (PETS; add
            :meth:`log_var_bound_penalty` to the loss) instead of keeping them fixed (default,
            mbrl-lib's; see the module docstring).
        dtype, device: of the parameters and buffers (``nn.Linear``'s factory arguments;
            None: torch's defaults). The bounds are checked against ``dtype``'s range at
            construction, and again before a conversion (``.to``, ``.double()``) to another.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        n_models: int = 1,
        hidden: Sequence[int] = (100, 100, 100),
        activation: Callable[[], nn.Module] = _relu_in_place,
        min_log_var: float = -10.0,
        max_log_var: float = 0.5,
        learn_log_var_bounds: bool = False,
        dtype: torch.dtype | None = None,
        device: str | torch.device | None = None,
    ) -> None:
        super().__init__()
        check_positive_ints(obs_dim=obs_dim, act_dim=act_dim, n_models=n_models)
        if dtype is not None:
            check_float_dtype(dtype)
        for width in hidden:
            check_positive_ints(**{"hidden width": width})
        if not (math.isfinite(min_log_var) and math.isfinite(max_log_var)):
            raise ValueError(
                f"min_log_var and max_log_var must be finite, got {min_log_var} and {max_log_var}"
            )
        if not min_log_var < max_log_var:
            raise ValueError(
                f"min_log_var must be < max_log_var, got {min_log_var} and {max_log_var}"
            )
        self.obs_dim, self.act_dim, self.n_models = obs_dim, act_dim, n_models
        in_dim = obs_dim + act_dim
        widths = [in_dim, *hidden]
        kw: dict[str, Any] = {"dtype": dtype, "device": device}
        self.hidden_layers = nn.ModuleList(
            BatchedLinear(n_models, a, b, **kw) for a, b in itertools.pairwise(widths)
        )
        self.output_layer = BatchedLinear(n_models, widths[-1], 2 * obs_dim, **kw)
        if isinstance(activation, nn.Module):
            # A module instance is callable too, and would fail only in the forward pass.
            raise ValueError(
                f"activation must be a factory of the module (e.g. nn.Tanh), not an instance "
                f"({activation!r})"
            )
        self.activation = activation()
        if not isinstance(learn_log_var_bounds, bool):
            raise ValueError(f"learn_log_var_bounds must be a bool, got {learn_log_var_bounds!r}")
        self.max_log_var: Tensor
        self.min_log_var: Tensor
        for name, value in (("max_log_var", max_log_var), ("min_log_var", min_log_var)):
            bound = torch.full((n_models, 1, obs_dim), float(value), **kw)
            if learn_log_var_bounds:
                self.register_parameter(name, nn.Parameter(bound))
            else:
                # A buffer: saved and moved with the model, never stepped by an optimiser.
                self.register_buffer(name, bound)
        # Identity normalisation until set_normalizer is called.
        self.input_mean: Tensor
        self.input_std: Tensor
        self.delta_mean: Tensor
        self.delta_std: Tensor
        self.register_buffer("input_mean", torch.zeros(n_models, 1, in_dim, **kw))
        self.register_buffer("input_std", torch.ones(n_models, 1, in_dim, **kw))
        self.register_buffer("delta_mean", torch.zeros(n_models, 1, obs_dim, **kw))
        self.register_buffer("delta_std", torch.ones(n_models, 1, obs_dim, **kw))
        self._check_log_var_range(self.delta_std)  # the identity normalisation's units

    def _apply(self, fn: Callable[[Tensor], Tensor], recurse: bool = True) -> GaussianDynamicsModel:
        """``nn.Module``'s conversion (``.to``, ``.float()``, ...), refused before anything is
        converted where the bounds leave the target dtype's range (see
        :meth:`_check_log_var_range`): a float64 model with bounds below float32's would
        otherwise become one whose every NLL is inf."""
        target = fn(self.input_mean.new_empty(0)).dtype  # what fn makes of the dtype
        if target != self.input_mean.dtype and target.is_floating_point:
            self._check_log_var_range(self.delta_std, target)
        return super()._apply(fn, recurse)

    @torch.no_grad()
    def set_normalizer(self, states: Tensor, actions: Tensor, next_states: Tensor) -> None:
        """Fit the input and delta normalisation from transitions (typically the training set).

        Shapes ``[n, dim]`` (one fit shared by all E models) or ``[E, n, dim]`` (one per model).
        Stores the mean and the population std of ``(s, a)`` and of ``s' - s`` as buffers; a
        std below 1e-6 (a constant feature) is replaced by 1.
        """
        per_model = states.dim() == 3 and states.shape[0] == self.n_models
        if not (states.dim() == 2 or per_model) or states.shape[-1] != self.obs_dim:
            raise ValueError(
                f"states must be [n, obs_dim={self.obs_dim}] or [E={self.n_models}, n, obs_dim], "
                f"got {tuple(states.shape)}"
            )
        _check_shape("actions", actions, (*states.shape[:-1], self.act_dim))
        _check_shape("next_states", next_states, tuple(states.shape))
        if states.shape[-2] == 0:
            raise ValueError("set_normalizer needs at least one transition")
        check_floating(states=states, actions=actions, next_states=next_states)
        check_finite(states=states, actions=actions, next_states=next_states)
        inputs = torch.cat([states, actions], dim=-1)
        deltas = next_states - states
        input_stats, delta_stats = _mean_std(inputs), _mean_std(deltas)
        self._check_log_var_range(delta_stats[1])  # before anything is stored
        buffers = (self.input_mean, self.input_std, self.delta_mean, self.delta_std)
        for buf, value in zip(buffers, (*input_stats, *delta_stats), strict=True):
            buf.copy_(value.expand_as(buf))

    @torch.no_grad()  # a check: learnt bounds (parameters) need no graph for it
    def _check_log_var_range(self, delta_std: Tensor, dtype: torch.dtype | None = None) -> None:
        """Raise ValueError if the log-variance bounds, moved into the data's units by
        ``2 log delta_std``, leave the range whose ``exp`` ``dtype`` (None: the model's) holds
        as a normal number: the NLL's ``exp(-log var)`` would overflow (every NLL inf) or the
        variance be 0.

        The bounds (``min_log_var``, ``max_log_var``) are on the normalised log-variance; a
        small delta std (0.01: ``2 log std = -9.2``) moves them down by that much."""
        dtype = self.input_mean.dtype if dtype is None else dtype
        info = torch.finfo(dtype)
        lowest, highest = math.log(info.tiny), math.log(info.max)
        shift = 2.0 * torch.log(delta_std.to(self.min_log_var.dtype))
        low = float((self.min_log_var + shift).amin())
        high = float((self.max_log_var + shift).amax())
        if low < lowest or high > highest:
            raise ValueError(
                f"the log-variance bounds [{float(self.min_log_var.amin()):g}, "
                f"{float(self.max_log_var.amax()):g}] (normalised) reach [{low:.4g}, {high:.4g}] "
                "in the data's units (plus 2 log of the state change's std, "
                f"{float(delta_std.amin()):.3g} to {float(delta_std.amax()):.3g}), beyond the "
                f"[{lowest:.4g}, {highest:.4g}] whose exp a {dtype} holds: "
                "narrow min_log_var or max_log_var"
            )

    def _check_batch(self, obs: Tensor, act: Tensor) -> None:
        if obs.dim() != 3 or obs.shape[0] != self.n_models or obs.shape[-1] != self.obs_dim:
            raise ValueError(
                f"obs must be [E={self.n_models}, n, obs_dim={self.obs_dim}], "
                f"got {tuple(obs.shape)}"
            )
        _check_shape("act", act, (*obs.shape[:-1], self.act_dim))
        self._check_dtype(obs=obs, act=act)
        check_finite(obs=obs, act=act)

    def _check_dtype(self, **tensors: Tensor) -> None:
        """Raise ValueError naming the first of ``tensors`` not of the model's dtype."""
        dtype = self.input_mean.dtype
        for name, t in tensors.items():
            if t.dtype != dtype:
                raise ValueError(f"{name} must have the model's dtype {dtype}, got {t.dtype}")

    def _predict_delta(self, obs: Tensor, act: Tensor, check: bool = True) -> tuple[Tensor, Tensor]:
        """Mean and log-variance of ``s' - s`` in original units, both ``[E, n, obs_dim]``."""
        if check:
            self._check_batch(obs, act)
        h = (torch.cat([obs, act], dim=-1) - self.input_mean) / self.input_std
        for layer in self.hidden_layers:
            h = self.activation(layer(h))
        mean_n, raw_log_var = self.output_layer(h).split(self.obs_dim, dim=-1)
        log_var_n = self.max_log_var - F.softplus(self.max_log_var - raw_log_var)
        log_var_n = self.min_log_var + F.softplus(log_var_n - self.min_log_var)
        # Undo the delta normalisation: x = mu + std * z, so log var_x = log var_z + 2 log std.
        mean = self.delta_mean + self.delta_std * mean_n
        log_var = log_var_n + 2.0 * torch.log(self.delta_std)
        return mean, log_var

    def forward(self, obs: Tensor, act: Tensor) -> tuple[Tensor, Tensor]:
        """``obs [E, n, obs_dim], act [E, n, act_dim] -> (mean of s', log-variance of s')``."""
        delta_mean, log_var = self._predict_delta(obs, act)
        return obs + delta_mean, log_var

    def predict_mean(self, obs: Tensor, act: Tensor) -> Tensor:
        """``E[p_m(. | s, a)]``, ``[E, n, obs_dim]``: one step of an open-loop mean rollout."""
        return self(obs, act)[0]

    def nll(self, obs: Tensor, act: Tensor, next_obs: Tensor) -> Tensor:
        """Per-sample ``-ln p_m(s' | s, a)`` (eq. 3.1), ``[E, n]``.

        Scored on the delta ``s' - s`` (the same density, since ``s`` is given), which avoids
        cancellation when ``|s|`` is large compared with the predicted change.
        """
        _check_shape("next_obs", next_obs, tuple(obs.shape))
        check_finite(next_obs=next_obs)
        delta_mean, log_var = self._predict_delta(obs, act)
        return gaussian_nll(delta_mean, log_var, next_obs - obs)

    def nll_unchecked(self, obs: Tensor, act: Tensor, next_obs: Tensor) -> Tensor:
        """:meth:`nll` without its shape and NaN checks, for a training loop whose batches
        are valid by construction (the checks read tensors back from the device)."""
        delta_mean, log_var = self._predict_delta(obs, act, check=False)
        return gaussian_nll_unchecked(delta_mean, log_var, next_obs - obs)

    def rollout_nll(self, obs_window: Tensor, act_window: Tensor) -> Tensor:
        """NLL of the true ``s_H`` after an ``H - 1``-step open-loop mean rollout (eq. 3.18).

        ``obs_window [E, K, H+1, obs_dim]`` holds ``s_0..s_H`` and ``act_window
        [E, K, H, act_dim]`` the recorded ``a_0..a_{H-1}`` of K windows; returns ``[E, K]``.
        ``s_bar_0 = s_0``, ``s_bar_{h+1} = E[p_m(. | s_bar_h, a_h)]``, and the result is
        ``-ln p_m(s_H | s_bar_{H-1}, a_{H-1})``; ``H = 1`` gives the one-step :meth:`nll`.

        The windows are checked (shape, dtype, finite); the rolled-out states are the model's
        own and are not: a window whose rollout overflows (a diverged model's mean state grows
        to inf) scores ``+inf``, the worst prediction there is (not the NaN that ``inf - inf``
        in the state would give), so that the caller can name the model that diverged
        instead of failing on a state it never passed.
        """
        if obs_window.dim() != 4 or act_window.dim() != 4:
            raise ValueError(
                "obs_window must be [E, K, H+1, obs_dim] and act_window [E, K, H, act_dim], got "
                f"{tuple(obs_window.shape)} and {tuple(act_window.shape)}"
            )
        horizon = act_window.shape[2]
        if horizon < 1 or obs_window.shape[2] != horizon + 1:
            raise ValueError(
                f"obs_window needs H+1 states for the H={horizon} actions of act_window "
                f"(H >= 1), got {obs_window.shape[2]}"
            )
        if obs_window.shape[:2] != act_window.shape[:2]:
            raise ValueError(
                f"obs_window and act_window disagree on [E, K]: {tuple(obs_window.shape[:2])} "
                f"vs {tuple(act_window.shape[:2])}"
            )
        dims = (obs_window.shape[0], obs_window.shape[-1], act_window.shape[-1])
        if dims != (self.n_models, self.obs_dim, self.act_dim):
            raise ValueError(
                f"obs_window must be [E={self.n_models}, K, H+1, obs_dim={self.obs_dim}] and "
                f"act_window [E, K, H, act_dim={self.act_dim}], got {tuple(obs_window.shape)} "
                f"and {tuple(act_window.shape)}"
            )
        self._check_dtype(obs_window=obs_window, act_window=act_window)
        check_finite(obs_window=obs_window, act_window=act_window)
        state = obs_window[:, :, 0]
        for h in range(horizon - 1):
            state = state + self._predict_delta(state, act_window[:, :, h], check=False)[0]
        nll = self.nll_unchecked(state, act_window[:, :, horizon - 1], obs_window[:, :, horizon])
        return nll.nan_to_num(nan=math.inf, posinf=math.inf)

    def log_var_bound_penalty(self) -> Tensor:
        """PETS' ``sum(max_log_var) - sum(min_log_var)`` per model, ``[E]``: the term that keeps
        learnt bounds (``learn_log_var_bounds=True``) tight (module docstring)."""
        return (self.max_log_var - self.min_log_var).sum(dim=(-2, -1))
