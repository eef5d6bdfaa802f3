"""Student-t predictor of every agent's reward from the agent's own input (eq. 2.1-2.2).

The predictor of one agent maps its input ``x = (s, a)`` to ``mu in R^N``, ``sigma in R^N_+``
and one ``nu > 2`` (SPEC §1 i): ``sigma = softplus(.) + sigma_min``,
``nu = 2 + nu_eps + softplus(.)``. It learns from the stream of communicated rewards, one SGD
step per time step on the latest pair ``(x_{t-1}, r~_{t-1})`` (Alg. 1 line 19), and keeps the
parameters before that step (``eta_old``) for the exploration bonus of eq. 2.4.

Backbones: ``reservoir`` (default; a fixed echo-state network, only the linear readout is
trained) or ``mlp`` (a feed-forward network trained end to end).

Step size. One SGD step moves ``mu_j`` towards a reward by about
``lr * |phi|^2 * (nu + 1) / (nu sigma_j^2)`` of the error. With raw tanh features
``|phi|^2 ~ 0.3 n_res`` (about 200 at Table 2.2's N_res = 700), so at lr 0.0005 the step exceeds
the whole error as soon as ``sigma < 0.35``: the predictor oscillates from reward to reward, its
KL between consecutive parameters stays large and the exploration bonus sits at its ceiling
``alpha_1`` for the whole run. ``normalize_features`` (default) divides the reservoir features
by ``sqrt(n_res)`` so ``|phi|^2 ~ 1`` at any reservoir size and the streaming step is stable
down to ``sigma ~ 0.03``; Table 2.2 gives the learning rate but not the feature scale.

Initial state. The readout starts at zero except for the biases of the scale and of ``nu``,
which are set so that every prediction starts at ``mu = 0``, ``sigma = sigma_init`` and
``nu = nu_init`` whatever the input (the state-dependent interests' outputs, when present, start
at 0); before the first update ``eta_old`` equals ``eta``. At an episode's first step nothing is
learned, so ``eta_old`` stays the parameters before the previous episode's last update.

Parameters are held per (trial, agent) row, ``R = B * G`` rows in all, and every operation is
a batched matrix product over those rows.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from bumarl.agents.reservoir import EchoStateNetwork, ReservoirConfig, feature_rows, feature_scale
from bumarl.checks import all_finite, check_float_dtype, check_input, check_positive_ints
from bumarl.config import ConfigError, param, validate
from bumarl.fusion import fused
from bumarl.shaping.functional import _nll_grad_kernel, _nll_kernel


@dataclass(frozen=True)
class PredictorConfig:
    """Reward-predictor hyper-parameters (SPEC §1 i; Table 2.2)."""

    backbone: str = param("reservoir", "feature extractor", choices=("reservoir", "mlp"))
    reservoir: ReservoirConfig = param(ReservoirConfig(), "reservoir of the reservoir backbone")
    mlp_hidden: tuple[int, ...] = param((100, 100), "hidden widths of the mlp backbone", low=1)
    lr: float = param(
        5e-4, "SGD learning rate of the predictor (Table 2.2)", low=0.0, low_open=True
    )
    sigma_min: float = param(
        0.1,
        "lower bound of the scale (bounds the NLL's gradient in mu by ~1/sigma_min)",
        low=0.0,
        low_open=True,
    )
    sigma_init: float = param(1.0, "initial scale of every prediction", low=0.0, low_open=True)
    nu_init: float = param(10.0, "initial degrees of freedom", low=2.0, low_open=True)
    normalize_features: bool = param(
        True, "scale reservoir features by 1/sqrt(n_res) before the readout (see module doc)"
    )
    # 2 + nu_eps must exceed 2 in float32, whose numbers near 2 are 2.4e-7 apart: nu = 2 is a
    # Student-t of infinite variance.
    nu_eps: float = param(1e-3, "nu = 2 + nu_eps + softplus(.)", low=2.4e-7)

    def check_relations(self, prefix: str) -> None:
        """The initial values must lie inside the links' ranges (SPEC §1 i)."""
        if not self.nu_init > 2 + self.nu_eps:
            raise ConfigError(
                f"{prefix}nu_init={self.nu_init} must be > 2 + {prefix}nu_eps = "
                f"{2 + self.nu_eps} (nu = 2 + nu_eps + softplus(.))"
            )
        if not self.sigma_init > self.sigma_min:
            raise ConfigError(
                f"{prefix}sigma_init={self.sigma_init} must be > {prefix}sigma_min="
                f"{self.sigma_min} (sigma = sigma_min + softplus(.))"
            )


class Prediction(NamedTuple):
    """A Student-t prediction for ``[B, G]`` observers of ``N`` rewards."""

    mu: Tensor  # [B, G, N]
    sigma: Tensor  # [B, G, N]
    nu: Tensor  # [B, G]


def _readout(phi: Tensor, head: Tensor) -> Tensor:
    """Linear readout of feature rows ``phi [R, k, F]`` by ``head [R, O, F]``: ``[R, k, O]``.

    Computed as ``phi @ head^T`` (outputs as the columns of the product): the kernel then
    treats every output column alike, so two agents with identical rewards (teammates) keep
    bit-identical predictions. As ``head @ phi^T`` float32 products round identical rows
    differently, the streaming SGD amplifies that, and the teammates' correlation (eq. 2.6)
    decays wherever predictions vary little (tests/shaping/test_predictor.py checks this).
    """
    return torch.bmm(phi, head.transpose(1, 2))


def readout_step(
    phi: Tensor,
    head: Tensor,
    phi_u: Tensor,
    grad_u: Tensor,
    phi_prev: Tensor | None,
    *,
    lr: float,
) -> tuple[Tensor, Tensor, Tensor | None]:
    """The pending SGD step of eq. 2.2 applied to ``head`` (in place), then the readout at
    feature rows ``phi [R, 1, F]``; compiled (``compile``), both in one pass over the readout.

    The step ``head -= lr dL/dy_u phi_u^T`` (``grad_u [R, O]``, ``phi_u [R, F]``) is the one
    :meth:`RewardPredictor.update` deferred, so that the readout is read and written once per
    time step instead of read twice and written once: it dominates the step's memory traffic
    (``R (2N + 1) (n_res + 1)`` entries, 10 MB at Table 2.2's sizes). Returns the readout
    ``[R, O]`` and the dot products ``phi . phi_u`` and ``phi . phi_prev`` ``[R]`` (None
    without ``phi_prev``), which carry the step over to ``eta_old``'s prediction and to the
    output kept for the next update.

    Traced by ``torch.compile``, the readout is a row sum of ``head * phi``, which inductor
    fuses with the step into one loop over the readout; run eagerly (also when compiling
    failed) it is :func:`_readout`'s product, since eagerly ``head * phi`` would be a 10 MB
    temporary. Both treat every output alike, so identical rows stay bit-identical.
    """
    _sgd_step(head, phi_u, grad_u, lr)
    out, dot_u, dot_prev = readout_and_dots(phi, head, phi_u, phi_prev)
    assert dot_u is not None
    return out, dot_u, dot_prev


READOUT_STEP_OPTIONS = {"realize_reads_threshold": 1}
"""Inductor's setting for :func:`readout_step`. The stepped readout is read twice, by the store
back into ``head`` and by the readout's dot products. By default inductor inlines the step into
both, which puts a second loop over every row after the dot product's, to compute the step again
and store it; realized, the step is stored and read in one loop, with the same results bit for
bit (0.48-0.50 ms against 0.58-0.59 ms per call at Table 2.2's sizes, standalone, 2 threads)."""


def _sgd_step(head: Tensor, phi_u: Tensor, grad_u: Tensor, lr: float) -> None:
    """The rank-1 step ``head -= lr dL/dy_u phi_u^T`` of eq. 2.2, in place."""
    head.addcmul_(grad_u.unsqueeze(-1), phi_u.unsqueeze(1), value=-lr)


def readout_and_dots(
    phi: Tensor, head: Tensor, phi_u: Tensor | None, phi_prev: Tensor | None
) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """The readout ``[R, O]`` of ``head`` at feature rows ``phi [R, 1, F]`` and the feature dot
    products ``phi . phi_u`` and ``phi . phi_prev`` ``[R]`` (None for a None argument)."""
    if torch.compiler.is_compiling():
        out = (head * phi).sum(-1)
    else:
        out = _readout(phi, head)[:, 0]
    rows = phi[:, 0]

    def dot(other: Tensor | None) -> Tensor | None:
        return None if other is None else torch.linalg.vecdot(rows, other)

    return out, dot(phi_u), dot(phi_prev)


def readout_learn_step(
    phi: Tensor,
    head: Tensor,
    phi_u: Tensor,
    grad_u: Tensor,
    phi_prev: Tensor,
    grad_old: Tensor,
    y_prev: Tensor,
    r: Tensor,
    mask: Tensor,
    *then_args: Any,
    lr: float,
    sigma_min: float,
    nu_eps: float,
    then: Callable[..., Any],
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Any]:
    """One time step of the reservoir predictor as one pure function, for ``compile`` to fuse
    into one call: :meth:`RewardPredictor.predict_outputs` at feature rows ``phi`` (x_t), then
    ``then(out, out_old, *then_args)`` (the shaper's Alg. 1 lines 15-17), then
    :meth:`RewardPredictor.update` from rewards ``r [B, G, N]`` (``mask`` already restricted to
    the active trials) at ``y_prev``, the output at x_{t-1} (eq. 2.2, line 19).

    Returns ``out``, ``out_old`` (``[R, O]`` under eta and eta_old at x_t), the NLL ``[R]`` and
    its gradient ``[R, O]`` at x_{t-1}, the output at x_t under the stepped eta (what the next
    update starts from), ``phi . phi_prev`` ``[R]`` and ``then``'s result.
    """
    out, dot_u, dot_prev = readout_step(phi, head, phi_u, grad_u, phi_prev, lr=lr)
    assert dot_prev is not None
    # eta_old = eta + lr phi_u dL/dy_u^T (as in predict_outputs)
    out_old = torch.addcmul(out, dot_u[:, None], grad_old, value=lr)
    result = then(out, out_old, *then_args)
    nll, grad = readout_nll_grad(y_prev, r, mask, sigma_min=sigma_min, nu_eps=nu_eps)
    y_next = torch.addcmul(out, dot_prev[:, None], grad, value=-lr)
    return out, out_old, nll, grad, y_next, dot_prev, result


def prediction_from_output(
    out: Tensor, batch_size: int, sigma_min: float, nu_eps: float, n_targets: int | None = None
) -> Prediction:
    """Readout outputs ``[R, 2N + 1 (+ N)]`` (rows ``R = B * G``) to ``(mu, sigma, nu)``
    ``[B, G, .]``; ``n_targets`` (N) is needed when the interest outputs follow.

    ``sigma = softplus(.) + sigma_min``, ``nu = 2 + nu_eps + softplus(.)`` (SPEC §1 i).
    """
    mu, sigma, nu = _links(out, sigma_min, nu_eps, n_targets)
    shape = (batch_size, out.shape[0] // batch_size)
    return Prediction(mu.reshape(*shape, -1), sigma.reshape(*shape, -1), nu.reshape(shape))


def _links(
    out: Tensor, sigma_min: float, nu_eps: float, n_targets: int | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Rows ``[R, 2N + 1 (+ N)]`` to ``mu [R, N]``, ``sigma [R, N]`` and ``nu [R]`` (SPEC §1 i).
    ``n_targets`` None: the rows hold the Student-t head alone."""
    n = (out.shape[-1] - 1) // 2 if n_targets is None else n_targets
    sigma = F.softplus(out[:, n : 2 * n]) + sigma_min
    return out[:, :n], sigma, 2 + nu_eps + F.softplus(out[:, 2 * n])


def readout_nll_grad(
    out: Tensor, r: Tensor, mask: Tensor, *, sigma_min: float, nu_eps: float
) -> tuple[Tensor, Tensor]:
    """Per-row NLL (eq. 2.2) of readout outputs ``out [R, 2N + 1]`` and its gradient in them.

    ``r`` and ``mask`` are ``[B, G, N]`` with ``B * G = R``. Closed form
    (:func:`~bumarl.shaping.functional.student_t_nll_grad`) through the softplus links of
    :func:`prediction_from_output`, whose derivative is the logistic function.
    """
    n = r.shape[-1]
    pre_sigma, pre_nu = out[:, n : 2 * n], out[:, 2 * n]
    mu, sigma, nu = _links(out, sigma_min, nu_eps, n)
    g = _nll_grad_kernel(r.reshape(-1, n), mu, sigma, nu, mask.reshape(-1, n))
    grad = torch.cat(
        [
            g.d_mu,
            g.d_sigma * torch.sigmoid(pre_sigma),
            (g.d_nu * torch.sigmoid(pre_nu)).unsqueeze(-1),
        ],
        -1,
    )
    return g.nll, grad


def interest_outputs(out: Tensor, n_targets: int) -> Tensor:
    """The state-dependent interests ``zeta(x) = tanh(g_eta(x))`` ``[R, N]`` (eq. 2.7, SPEC §1
    iii): the N readout outputs after the Student-t head."""
    return torch.tanh(out[:, 2 * n_targets + 1 :])


def interest_grad(out: Tensor, target: Tensor, rows: Tensor, n_targets: int) -> Tensor:
    """Gradient in the interest outputs ``g`` ``[R, N]`` of the squared error
    ``1/2 sum_j (tanh(g_j) - zeta_bar_j)^2`` towards the teacher ``target [R, N]`` (eq. 2.7),
    on the ``rows [R]`` (bool) that learn; zero on the others."""
    zeta = interest_outputs(out, n_targets)
    return (zeta - target) * (1 - zeta.square()) * rows[:, None]


def _copy(x: Any) -> Any:
    """A copy of a tensor, a tuple of tensors or None (the streaming state's optional parts)."""
    if x is None:
        return None
    return tuple(t.clone() for t in x) if isinstance(x, tuple) else x.clone()


def _inverse_softplus(y: float) -> float:
    return y + math.log(-math.expm1(-y))


class RewardPredictor:
    """Per-(trial, agent) Student-t reward predictors with streaming SGD (eq. 2.1-2.2).

    Call :meth:`predict` once per step (it advances a reservoir backbone), then :meth:`update`
    with the rewards communicated for the *previous* step.
    """

    def __init__(
        self,
        n_inputs: int,
        n_targets: int,
        n_groups: int,
        batch_size: int,
        config: PredictorConfig,
        seed: int,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
        compile: bool = False,
        interests: bool = False,
    ) -> None:
        validate(config)  # with the initial values inside the links' ranges
        check_float_dtype(dtype, "in half precision its SGD steps round away")
        check_positive_ints(
            n_inputs=n_inputs, n_targets=n_targets, n_groups=n_groups, batch_size=batch_size
        )
        self.config = config
        self.n_inputs = n_inputs
        self.n_targets, self.n_groups, self.batch_size = n_targets, n_groups, batch_size
        rows = batch_size * n_groups
        gen = torch.Generator().manual_seed(seed)
        self.reservoir: EchoStateNetwork | None = None
        self.hidden: list[Tensor] = []
        if config.backbone == "reservoir":
            self.reservoir = EchoStateNetwork(
                n_inputs, n_groups, batch_size, config.reservoir, seed, dtype, device
            )
            n_feat = self.reservoir.n_features
        else:
            widths = (n_inputs, *config.mlp_hidden)
            for fan_in, fan_out in itertools.pairwise(widths):
                bound = 1 / math.sqrt(fan_in + 1)
                w = torch.rand(fan_in + 1, fan_out, generator=gen, dtype=torch.float64)
                w = (2 * w - 1) * bound
                self.hidden.append(w.to(dtype=dtype, device=device).expand(rows, -1, -1).clone())
            n_feat = widths[-1]
        # Readout [R, 2N + 1, features + bias] (outputs mu, pre-sigma, pre-nu): features last so
        # that the rank-1 update runs along contiguous memory. Starting from zeros with biases at
        # the initial scale and nu makes every agent start from the same prediction.
        # With ``interests``, N more outputs g_eta(x) of the state-dependent interests (eq. 2.7),
        # starting at 0: no interest in anybody until the teacher says otherwise.
        self.interests = interests
        n_out = 2 * n_targets + 1 + (n_targets if interests else 0)
        head = torch.zeros(rows, n_out, n_feat + 1, dtype=dtype, device=device)
        head[:, n_targets : 2 * n_targets, -1] = _inverse_softplus(
            config.sigma_init - config.sigma_min
        )
        head[:, 2 * n_targets, -1] = _inverse_softplus(config.nu_init - 2 - config.nu_eps)
        self._feature_scale = feature_scale(n_feat, config.normalize_features)
        # Reservoir only: buffers of the feature rows, reused, so that they stay in cache. At
        # most three are read at a time (those of x_t, x_{t-1} and the latest update's).
        self._row_buffers = (
            [torch.empty(rows, n_feat + 1, dtype=dtype, device=device) for _ in range(4)]
            if self.reservoir is not None
            else []
        )
        self._params: list[Tensor] = [*self.hidden, head]
        self._nll_grad = fused(
            functools.partial(readout_nll_grad, sigma_min=config.sigma_min, nu_eps=config.nu_eps),
            compile,
        )
        self._readout_step = fused(
            functools.partial(readout_step, lr=config.lr), compile, READOUT_STEP_OPTIONS
        )
        self._compile = compile
        # learn_step's compiled calls, one per ``then`` (the shaper hands over one).
        self._learn_steps: dict[Callable[..., Any], Callable[..., Any]] = {}
        # mlp only: the parameters before the latest update, eta_old (the reservoir backbone
        # derives eta_old's prediction from the rank-1 factors below instead).
        self.params_old: list[Tensor] = list(self._params) if self.reservoir is None else []
        # Inputs (mlp) or features (reservoir) of the current and the previous step, as rows
        # [R, 1, .]: the update of step t learns at x_{t-1} (Alg. 1 line 19).
        self._x: Tensor | None = None
        self._x_prev: Tensor | None = None
        self._phi: Tensor | None = None
        self._phi_prev: Tensor | None = None
        # Reservoir only: the readout output at the latest input under the current eta (kept
        # current across updates, so the next update needs no second readout), and the rank-1
        # factors (phi, dL/dy) of the latest update, which give eta_old's prediction without
        # keeping a second copy of the readout. The update only records its step (``_pending``):
        # the next readout applies it in the same pass over the readout (readout_step).
        self._y: Tensor | None = None
        self._y_prev: Tensor | None = None
        self._last_step: tuple[Tensor, Tensor] | None = None
        # dL/dy of the latest update that each row took part in: eta_old's step. It differs
        # from the recorded step's only on rows of trials that were inactive at that update.
        self._grad_old: Tensor | None = None
        self._pending = False
        # Whether _y_prev misses the recorded step (an update since the last prediction): the
        # next update applies it first (kept apart from _pending, which reading the readout
        # clears; and computed only then, not in every update).
        self._y_prev_behind = False
        self._dot_prev: Tensor | None = None  # phi_t . phi_{t-1}, for the update of step t

    # -- forward -------------------------------------------------------------------------------
    def _features(self, x_rows: Tensor, params: list[Tensor]) -> Tensor:
        """Backbone features with a bias column, ``[R, 1, F + 1]``, for the mlp backbone."""
        h = x_rows
        for w in params[:-1]:
            h = torch.relu(torch.baddbmm(w[:, -1:, :], h, w[:, :-1, :]))
        return F.pad(h, (0, 1), value=1.0)

    @property
    def params(self) -> list[Tensor]:
        """The trained parameters ``eta`` (hidden layers of the mlp backbone, then the readout),
        with every update applied."""
        self._apply_pending()
        return self._params

    @property
    def head(self) -> Tensor:
        """The readout ``[R, 2N + 1, F + 1]``, with every update applied.

        A step still recorded is applied here, eagerly: in compiled mode that rounds it
        differently from the fused pass that would have applied it (equal to rounding).
        """
        return self.params[-1]

    def _apply_pending(self) -> None:
        """Apply the recorded step to the readout now (the eager half of readout_step)."""
        if self._pending:
            assert self._last_step is not None
            _sgd_step(self._params[-1], *self._last_step, self.config.lr)
            self._pending = False

    @property
    def dtype(self) -> torch.dtype:
        """The predictor's floating-point type (that of its readout)."""
        return self._params[-1].dtype

    def _distribution(self, out: Tensor) -> Prediction:
        """Readout output ``[R, 2N + 1 (+ N)]`` to ``(mu, sigma, nu)`` with the ``[B, G]``
        prefix."""
        return prediction_from_output(
            out, self.batch_size, self.config.sigma_min, self.config.nu_eps, self.n_targets
        )

    def predict(self, x: Tensor) -> tuple[Prediction, Prediction]:
        """Predict at ``x [B, G, n_inputs]`` with ``eta`` and with ``eta_old`` (eq. 2.1, 2.4).

        Advances the reservoir by one step. Returns ``(current, old)``.
        """
        out, out_old = self.predict_outputs(x)
        return self._distribution(out), self._distribution(out_old)

    def predict_outputs(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """:meth:`predict` before the links: the readout outputs ``[R, 2N + 1]`` under ``eta``
        and ``eta_old`` (:func:`prediction_from_output` turns them into predictions)."""
        self._check_input(x)
        if self.reservoir is None:
            x_rows = x.reshape(-1, 1, x.shape[-1]).to(self.dtype)
            self._x_prev, self._x = self._x, x_rows
            out = _readout(self._features(x_rows, self._params), self._params[-1])[:, 0]
            out_old = _readout(self._features(x_rows, self.params_old), self.params_old[-1])
            return out, out_old[:, 0]
        phi = self._next_features(x)
        phi_prev = None if self._phi is None else self._phi[:, 0]
        # The output at x_{t-1} under the current eta, as the last update left it.
        self._y_prev, self._y_prev_behind = self._y, False
        dot_u: Tensor | None  # phi_t . phi_u, phi_u the features of the latest update
        if self._pending:
            assert self._last_step is not None
            phi_u, grad_u = self._last_step
            self._y, dot_u, self._dot_prev = self._readout_step(
                phi, self._params[-1], phi_u, grad_u, phi_prev
            )
            self._pending = False
        else:  # no step recorded since the last prediction: the second step of every episode
            # (the first learns nothing), a run's first steps, or the readout was read since
            last_phi = None if self._last_step is None else self._last_step[0]
            self._y, dot_u, self._dot_prev = readout_and_dots(
                phi, self._params[-1], last_phi, phi_prev
            )
        self._phi_prev, self._phi = self._phi, phi
        if self._last_step is None or dot_u is None:
            return self._y, self._y
        # eta_old = eta + lr phi_u dL/dy_u^T, hence
        # phi_t eta_old = phi_t eta + lr (phi_t . phi_u) dL/dy_u.
        assert self._grad_old is not None
        return self._y, torch.addcmul(self._y, dot_u[:, None], self._grad_old, value=self.config.lr)

    def _check_input(self, x: Tensor) -> None:
        expected = (self.batch_size, self.n_groups, self.n_inputs)
        if not isinstance(x, Tensor):
            raise ValueError(
                f"x must be a torch.Tensor [B, G, n_inputs] = {list(expected)}, got "
                f"{type(x).__name__} (torch.as_tensor converts an array)"
            )
        if tuple(x.shape) != expected:
            raise ValueError(
                f"x must have shape [B, G, n_inputs] = {list(expected)}, got {list(x.shape)}"
            )
        if not all_finite(x):
            raise ValueError("x (the predictor's input) must be finite; got NaN or inf")

    def _next_features(self, x: Tensor) -> Tensor:
        """Advance the reservoir at ``x`` and return its feature rows ``[R, 1, F + 1]``."""
        assert self.reservoir is not None
        h = self.reservoir.step(x)  # [B, G, n_res], a view of the reservoir's columns
        # Eager even when compiling: traced into readout_step's loop, the bias column costs
        # inductor a masked load per vector, and the fused step ran slower than the two apart
        # (measured at Table 2.2's sizes).
        return feature_rows(h, self._feature_scale, self._free_row_buffer()).unsqueeze(1)

    def _free_row_buffer(self) -> Tensor:
        """A feature-row buffer that none of the rows still read lies in."""
        kept = (self._phi, self._phi_prev, None if self._last_step is None else self._last_step[0])
        busy = {t.data_ptr() for t in kept if t is not None}
        return next(b for b in self._row_buffers if b.data_ptr() not in busy)

    # -- learning ------------------------------------------------------------------------------
    def _nll(self, out: Tensor, r_prev: Tensor, mask: Tensor) -> Tensor:
        """Per-row NLL (eq. 2.2) of readout outputs ``[R, 2N + 1]``."""
        n = self.n_targets
        mu, sigma, nu = _links(out, self.config.sigma_min, self.config.nu_eps, n)
        r = r_prev.reshape(-1, n).to(out.dtype)
        return _nll_kernel(r, mu, sigma, nu, mask.reshape(-1, n))

    def check_rewards(self, r_prev: Tensor, mask: Tensor) -> None:
        """Raise ValueError unless ``r_prev`` is finite ``[B, G, N]`` and ``mask`` bool of that
        shape (what :meth:`update` accepts)."""
        shape = [self.batch_size, self.n_groups, self.n_targets]
        if list(r_prev.shape) != shape:
            raise ValueError(f"r_prev must have shape {shape}, got {list(r_prev.shape)}")
        check_input("mask", mask, shape, boolean=True)
        if not all_finite(r_prev):
            raise ValueError("r_prev (communicated rewards) must be finite; got NaN or inf")

    def _learning_rows(self, active: Tensor | None) -> Tensor:
        """``[R]`` bool: the rows of the ``active [B]`` trials (all rows for None)."""
        if active is None:
            rows = self.batch_size * self.n_groups
            return torch.ones(rows, dtype=torch.bool, device=self._params[-1].device)
        return active.repeat_interleave(self.n_groups)

    def _interest_grad(self, out: Tensor, target: Tensor, active: Tensor | None) -> Tensor:
        """:func:`interest_grad` at readout outputs ``out [R, .]`` towards ``target [B, G, N]``."""
        n = self.n_targets
        rows = self._learning_rows(active)
        return interest_grad(out, target.reshape(-1, n).to(out.dtype), rows, n)

    def _observed(self, r_prev: Tensor, mask: Tensor, active: Tensor | None) -> Tensor:
        """Check the rewards and ``active``; the mask of what is learned (``mask`` on the
        ``active`` trials)."""
        self.check_rewards(r_prev, mask)
        if active is None:
            return mask
        check_input("active", active, (self.batch_size,), boolean=True)
        return mask & active[:, None, None]

    def _idle_rows(self, active: Tensor | None) -> Tensor | None:
        """Rows ``[R]`` of the trials that are not ``active`` ``[B]``; None if every one is."""
        if active is None or bool(active.all()):
            return None
        return ~self._learning_rows(active)

    def update(
        self,
        r_prev: Tensor,
        mask: Tensor,
        active: Tensor | None = None,
        interest_target: Tensor | None = None,
        interest_mask: Tensor | None = None,
    ) -> Tensor:
        """One SGD step on the NLL of ``r~_{t-1}`` at ``x_{t-1}`` (eq. 2.2, Alg. 1 line 19).

        Call after :meth:`predict` of step t. At the first step of an episode there is no
        ``x_{t-1}`` and nothing is learned. With the reservoir backbone the step is recorded
        and the next prediction applies it to the readout (:func:`readout_step`); ``head`` and
        ``params`` apply it first when read.

        Args:
            r_prev: communicated rewards of the previous step ``[B, G, N]``.
            mask: ``[B, G, N]`` True where a reward was received (and the row is active).
            active: ``[B]`` bool, False for trials whose episode has ended. Such a trial learns
                nothing (its rows of ``mask`` are ignored), and its ``eta_old`` stays the
                parameters before its latest update, as if it had not been called (a trial
                that ran alone); None: every trial is active.
            interest_target: with ``interests``, the teacher ``zeta_bar_{t-1}`` ``[B, G, N]``
                of eq. 2.7, towards which the interest outputs at ``x_{t-1}`` learn by a
                squared error in the same SGD step (active trials only).
            interest_mask: ``[B]`` bool, the trials whose interest outputs learn (None: all;
                the shaper passes its no-interests switch, so that the ablation's predictor
                learns the rewards alone).

        Returns:
            The per-row NLL before the step ``[B, G]`` (0 where nothing was observed).
        """
        mask = self._observed(r_prev, mask, active)
        if self.interests:
            target = check_input(
                "interest_target",
                interest_target,
                (self.batch_size, self.n_groups, self.n_targets),
            )
            learns = active
            if interest_mask is not None:
                check_input("interest_mask", interest_mask, (self.batch_size,), boolean=True)
                learns = interest_mask if active is None else active & interest_mask
        elif interest_target is not None or interest_mask is not None:
            raise ValueError(
                "interest_target / interest_mask were given to a predictor without interest "
                "outputs (interests=False)"
            )
        shape = (self.batch_size, self.n_groups, self.n_targets)
        if (self._x_prev if self.reservoir is None else self._phi_prev) is None:
            return torch.zeros(shape[:2], dtype=r_prev.dtype, device=r_prev.device)
        lr = self.config.lr
        if self.reservoir is not None:
            # Linear readout on fixed features: dL/dW = phi^T dL/dy, a rank-1 step, recorded
            # here and applied to the readout by the next readout (readout_step).
            assert self._y_prev is not None and self._phi_prev is not None
            assert self._y is not None and self._dot_prev is not None
            if self._y_prev_behind:
                # A second update before the next prediction: the output at x_{t-1} is that
                # of eta before the step just recorded, phi_{t-1} eta_new = phi_{t-1} eta -
                # lr (phi_{t-1} . phi_u) g, and this update's gradient starts from it.
                assert self._last_step is not None
                phi_u, grad_u = self._last_step
                dot = torch.linalg.vecdot(self._phi_prev.squeeze(1), phi_u)
                self._y_prev = torch.addcmul(self._y_prev, dot[:, None], grad_u, value=-lr)
            nll, grad_y = self._nll_grad(self._y_prev, r_prev.to(self.dtype), mask)
            if self.interests:
                grad_y = torch.cat([grad_y, self._interest_grad(self._y_prev, target, learns)], -1)
            self._apply_pending()  # an update without a prediction in between
            self._record_step(grad_y, active)
            # Keep the output at x_t current: phi_t eta_new = phi_t eta - lr (phi_t . phi_u) g.
            self._y = torch.addcmul(self._y, self._dot_prev[:, None], grad_y, value=-lr)
            return nll.reshape(shape[:2])
        assert self._x_prev is not None
        with torch.enable_grad():
            params = [p.detach().requires_grad_(True) for p in self._params]
            phi_prev = self._features(self._x_prev, params)
            out = _readout(phi_prev, params[-1])[:, 0]
            nll = self._nll(out, r_prev, mask)
            loss = nll.sum()
            if self.interests:
                # The squared error of eq. 2.7 through autograd: its gradient is interest_grad.
                rows = self._learning_rows(learns)
                err = interest_outputs(out, self.n_targets) - target.reshape(-1, self.n_targets)
                loss = loss + 0.5 * (err.square() * rows[:, None]).sum()
            grads = torch.autograd.grad(loss, params)
        idle = self._idle_rows(active)
        if idle is None:
            self.params_old = self._params
        else:  # an idle row keeps eta_old: the parameters before its latest real update
            self.params_old = [
                torch.where(idle.view(-1, *(1,) * (p.dim() - 1)), old, p)
                for p, old in zip(self._params, self.params_old, strict=True)
            ]
        self._params = [p.detach() - lr * g for p, g in zip(params, grads, strict=True)]
        self.hidden = self._params[:-1]
        return nll.detach().reshape(shape[:2])

    def _record_step(self, grad_y: Tensor, active: Tensor | None) -> None:
        """Record the step ``dL/dy = grad_y`` at the features of x_{t-1} for the next readout
        to apply (reservoir backbone)."""
        assert self._phi_prev is not None
        # grad_old is a tensor of its own even where it equals grad_y: a compiled step that
        # reads both would otherwise be compiled twice, once for each aliasing.
        phi_u, grad_old = self._phi_prev.squeeze(1), grad_y.clone()
        idle = self._idle_rows(active)
        if idle is not None and self._last_step is not None:
            # An idle row's step is zero (nothing observed), so any phi_u applies it; its
            # previous factors keep eta_old's prediction that of its latest real update.
            # Copied in place, row by row: an idle row's features of x_{t-1} are not read
            # again (its next episode starts afresh), and a torch.where over the whole
            # [R, F] would cost about as much as the rest of the update.
            assert self._grad_old is not None
            rows = idle.nonzero().squeeze(1)
            phi_u.index_copy_(0, rows, self._last_step[0].index_select(0, rows))
            grad_old.index_copy_(0, rows, self._grad_old.index_select(0, rows))
        self._last_step, self._grad_old = (phi_u, grad_y), grad_old
        self._pending = self._y_prev_behind = True

    def learn_step(
        self,
        x: Tensor,
        r_prev: Tensor,
        mask: Tensor,
        active: Tensor | None,
        then: Callable[..., Any],
        then_args: tuple[Any, ...],
    ) -> tuple[Tensor, Tensor, Tensor, Any] | None:
        """:meth:`predict_outputs` at ``x``, ``then(out, out_old, *then_args)`` and
        :meth:`update` from ``r_prev`` and ``mask`` (with ``active``) as one compiled call
        (:func:`readout_learn_step`); ``then`` must be a pure tensor function, as
        :func:`~bumarl.fusion.fused` requires. Returns ``(out, out_old, nll [B, G], then's
        result)``, or None, with nothing advanced, where the step cannot be fused: not
        compiling, the mlp backbone, interest outputs, or a step without a recorded update
        before it (the first two steps of an episode); the caller then makes the three calls.
        The results equal the three calls' up to rounding.
        """
        if not (
            self._compile
            and self.reservoir is not None
            and not self.interests
            and self._pending
            and self._phi is not None
            and self._y is not None
        ):
            return None
        self._check_input(x)  # every argument before anything advances
        mask = self._observed(r_prev, mask, active)
        if then not in self._learn_steps:
            cfg = self.config
            step = functools.partial(
                readout_learn_step,
                lr=cfg.lr,
                sigma_min=cfg.sigma_min,
                nu_eps=cfg.nu_eps,
                then=then,
            )
            self._learn_steps[then] = fused(step, True, READOUT_STEP_OPTIONS)
        assert self._last_step is not None and self._grad_old is not None
        phi = self._next_features(x)
        phi_u, grad_u = self._last_step
        out, out_old, nll, grad, y_next, dot_prev, result = self._learn_steps[then](
            phi,
            self._params[-1],
            phi_u,
            grad_u,
            self._phi[:, 0],
            self._grad_old,
            self._y,
            r_prev.to(self.dtype),
            mask,
            *then_args,
        )
        # The state predict_outputs and update leave.
        self._pending = False
        self._y_prev = self._y
        self._phi_prev, self._phi = self._phi, phi
        self._dot_prev = dot_prev
        self._record_step(grad, active)
        self._y = y_next
        return out, out_old, nll.reshape(self.batch_size, self.n_groups), result

    def state_dict(self) -> dict[str, object]:
        """Learned parameters and streaming state, for checkpoints."""
        return {
            # As they stand: a step still pending is saved as such (applying it here would
            # round it differently from the fused readout that applies it otherwise).
            "params": [p.clone() for p in self._params],
            "params_old": [p.clone() for p in self.params_old],
            # Copies: the feature rows live in buffers that later steps overwrite.
            "last_step": _copy(self._last_step),
            "grad_old": self._grad_old,
            "pending": self._pending,
            "y_prev_behind": self._y_prev_behind,
            "dot_prev": self._dot_prev,
            "reservoir": self.reservoir.state_dict() if self.reservoir is not None else None,
            "x": self._x,
            "x_prev": self._x_prev,
            "phi": _copy(self._phi),
            "phi_prev": _copy(self._phi_prev),
            "y": self._y,
            "y_prev": self._y_prev,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s state; one whose parameters have other shapes (saved by
        a predictor of other inputs, agents, batch size or backbone) is refused with a
        ``ValueError`` before anything changes."""
        theirs = [tuple(p.shape) for p in state["params"]]
        ours = [tuple(p.shape) for p in self._params]
        if theirs != ours:
            raise ValueError(
                f"this state's predictor parameters have shapes {theirs}, this shaper's {ours}: "
                "it was saved by a shaper of other inputs, agents, batch size or backbone"
            )
        self._params = [p.clone() for p in state["params"]]
        # Checkpoints of earlier versions held a copy of the readout for the reservoir backbone.
        self.params_old = [p.clone() for p in state["params_old"]] if self.reservoir is None else []
        self.hidden = self._params[:-1]
        self._last_step = _copy(state["last_step"])
        # Absent from checkpoints of earlier versions, whose eta_old was the recorded step's.
        self._grad_old = state.get(
            "grad_old", None if self._last_step is None else self._last_step[1]
        )
        # Absent from checkpoints of earlier versions, which applied every step at once and
        # computed phi_t . phi_{t-1} in the update.
        self._pending, self._dot_prev = state.get("pending", False), state.get("dot_prev")
        self._y_prev_behind = state.get("y_prev_behind", False)  # as earlier versions left it
        if self.reservoir is not None:
            self.reservoir.load_state_dict(state["reservoir"])
        self._x, self._x_prev = state["x"], state["x_prev"]
        # Copies, as state_dict's: the update writes into the rows of idle trials.
        self._phi, self._phi_prev = _copy(state["phi"]), _copy(state["phi_prev"])
        # "y" is absent from checkpoints of earlier versions, all taken at episode boundaries,
        # where the next reset() clears it anyway.
        self._y, self._y_prev = state.get("y"), state["y_prev"]
        if self._dot_prev is None and self._phi is not None and self._phi_prev is not None:
            self._dot_prev = torch.linalg.vecdot(self._phi[:, 0], self._phi_prev[:, 0])

    def reset(self) -> None:
        """Episode start: zero the reservoir and forget the previous input."""
        if self.reservoir is not None:
            self.reservoir.reset()
        self._x = self._x_prev = self._phi = self._phi_prev = self._y = self._y_prev = None
        self._dot_prev, self._y_prev_behind = None, False
