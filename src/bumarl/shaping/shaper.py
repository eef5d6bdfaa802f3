"""The reward shaper of one group of agents: Alg. 1 lines 14-19 for B trials at once.

Each agent's shaper is its own: it sees only its own input ``x_t`` and the scalar rewards the
others communicate, never their states. A :class:`RewardShaper` serves ``G`` agents that share
a configuration (their parameters stay separate: every tensor has a ``[B, G]`` prefix), so that
agents of one kind are advanced together; an agent in its own process is the case ``G = 1``.

Per step, in one call or in two::

    out = shaper.shape(x_t, r_prev, mask)    # lines 14-19
    out = shaper.shape(x_t, active=active)   # lines 14-17: predict, bonus, interests, utility
    shaper.update(r_prev, mask)              # line 19: learn from r~_{t-1} at x_{t-1}

The two-call form is for rewards that arrive after the shaping step (an agent in its own
process, a network exchange); both forms compute the same. The learner then trains on
``out.utility`` (line 18); the environment's reward is only
communicated, never used directly. As in Alg. 1, the reward of an episode's last step is not
learned: the next episode starts from ``r~_{-1} = 0`` (lines 9-10), and a trial whose episode
has ended is inactive, exactly as if it ran alone.

>>> import torch
>>> shaper = RewardShaper(n_inputs=3, self_index=[0, 1], n_targets=2, batch_size=4,
...                       config=ShaperConfig(predictor=PredictorConfig(
...                           reservoir=ReservoirConfig(n_res=32))), seed=0)
>>> shaper.reset()
>>> out = shaper.shape(torch.zeros(4, 2, 3))
>>> out.utility.shape
torch.Size([4, 2])
"""

from __future__ import annotations

import copy
import functools
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
from torch import Tensor

from bumarl.agents.reservoir import ReservoirConfig
from bumarl.checks import (
    all_finite,
    check_float_dtype,
    check_input,
    check_positive_ints,
    check_self_index,
)
from bumarl.config import param, to_dict, validate
from bumarl.fusion import fused
from bumarl.shaping.bonus import BonusConfig, ExplorationBonus, bonus_step
from bumarl.shaping.functional import _utility_kernel, kl_quadrature
from bumarl.shaping.interests import (
    InterestConfig,
    InterestEstimator,
    interest_step,
    state_dependent_interests,
    teacher_step,
)
from bumarl.shaping.predictor import (
    Prediction,
    PredictorConfig,
    RewardPredictor,
    interest_outputs,
    prediction_from_output,
)

__all__ = [
    "BonusConfig",
    "InterestConfig",
    "PredictorConfig",
    "ReservoirConfig",
    "RewardShaper",
    "ShaperConfig",
    "ShapingOutput",
]


@dataclass(frozen=True)
class ShaperConfig:
    """Configuration of the four components (SPEC §1)."""

    predictor: PredictorConfig = param(PredictorConfig(), "i) reward predictor (eq. 2.1-2.2)")
    bonus: BonusConfig = param(BonusConfig(), "ii) exploration bonus (eq. 2.3-2.5)")
    interests: InterestConfig = param(InterestConfig(), "iii) interests (eq. 2.6)")
    use_action: bool = param(True, "predict from (s, a); False: from the state only")


class ShapingOutput(NamedTuple):
    """What :meth:`RewardShaper.shape` computes for ``[B, G]`` agents at step t."""

    utility: Tensor  # u_t [B, G] (eq. 2.8), the learner's reward
    bonus: Tensor  # rho_bar_t [B, G] (eq. 2.3)
    zeta: Tensor  # interests [B, G, N] (eq. 2.6)
    mu: Tensor  # predicted rewards [B, G, N] (eq. 2.1)
    sigma: Tensor  # [B, G, N]
    nu: Tensor  # [B, G]


class RewardShaper:
    """Reward predictor, exploration bonus, interests and utility of ``G`` agents, B trials.

    Args:
        n_inputs: size of the predictor's input x_t (state, plus action if ``use_action``).
        self_index: for each of the G agents, the index of its own reward among the N.
        n_targets: N, the number of agents whose rewards are communicated.
        batch_size: B, trials advanced together.
        seed: seeds the reservoir (or mlp initialisation) of the predictors.
        interests_enabled: ``[B]`` bool, per-trial switch of the interests; False rows are the
            no-interests ablation (``zeta = 1``). None: ``config.interests.enabled`` for all.
        compile: fuse the elementwise work of each step with ``torch.compile``
            (:mod:`bumarl.fusion`): about 3x faster for that part after a one-off compilation.
    """

    def __init__(
        self,
        n_inputs: int,
        self_index: list[int],
        n_targets: int,
        batch_size: int,
        config: ShaperConfig,
        seed: int,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
        interests_enabled: Tensor | None = None,
        compile: bool = False,
    ) -> None:
        validate(config)
        check_positive_ints(n_inputs=n_inputs, n_targets=n_targets, batch_size=batch_size)
        check_self_index(self_index, n_targets, "agent", "n_targets")  # before n_groups is read
        check_float_dtype(
            dtype,
            "in half precision the KL's quadrature overflows and the predictor's SGD steps "
            "round away",
        )
        self.config = config
        self.batch_size, self.n_groups, self.n_targets = batch_size, len(self_index), n_targets
        kw = {"dtype": dtype, "device": device}
        self.predictor = RewardPredictor(
            n_inputs,
            n_targets,
            self.n_groups,
            batch_size,
            config.predictor,
            seed,
            dtype,
            device,
            compile=compile,
            interests=config.interests.state_dependent,
        )
        self.bonus = ExplorationBonus(batch_size, self.n_groups, config.bonus, **kw)
        self.interests = InterestEstimator(
            batch_size, self_index, n_targets, config.interests, interests_enabled, **kw
        )
        self._active = torch.ones(batch_size, dtype=torch.bool, device=device)
        # What decides the shapes of the state and the fixed reservoir (or mlp) draw that the
        # learned readout belongs to: a state saved by another build is refused on loading.
        # Plain ints and strings, so that torch.load(weights_only=True) reads them.
        pred = config.predictor
        self._built_with: dict[str, Any] = {
            "n_inputs": int(n_inputs),
            "self_index": [int(i) for i in self_index],
            "n_targets": int(n_targets),
            "batch_size": int(batch_size),
            "seed": int(seed),
            "dtype": str(dtype),
            "backbone": pred.backbone,
            "reservoir": to_dict(pred.reservoir) if pred.backbone == "reservoir" else None,
            "mlp_hidden": [int(h) for h in pred.mlp_hidden] if pred.backbone == "mlp" else None,
            # The scale of the features that the readout was learned on.
            "normalize_features": pred.normalize_features,
            "state_dependent_interests": config.interests.state_dependent,
        }
        # State-dependent interests: the teacher before the latest step, zeta_bar_{t-1}, the
        # target of the next update at x_{t-1} (eq. 2.7).
        self._teacher_prev: Tensor | None = None
        self._quadrature = kl_quadrature(config.bonus.kl_nodes, dtype, device)
        # The tail alone (compiled), and as the pure function that the predictor compiles
        # together with its readout and update when both happen in one call (learn_step).
        self._shape_tail = functools.partial(shape_tail, batch_size=batch_size, config=config)
        self._tail = fused(self._shape_tail, compile)

    def reset(self) -> None:
        """Episode start (Alg. 1 line 3). Interests and ``beta`` persist across episodes."""
        self.predictor.reset()

    def shape(
        self,
        x: Tensor,
        r_prev: Tensor | None = None,
        mask: Tensor | None = None,
        *,
        active: Tensor | None = None,
    ) -> ShapingOutput:
        """Alg. 1 lines 14-17 at ``x_t [B, G, n_inputs]``; with ``r_prev`` also line 19.

        Args:
            r_prev: the rewards communicated for step t-1, ``[B, G, N]``. Given, the shaper then
                learns from them as :meth:`update` would (Alg. 1 line 19, after lines 14-17);
                None: only lines 14-17, and :meth:`update` is called when they arrive.
            mask: ``[B, G, N]`` bool, True where a reward of ``r_prev`` was received; None: all
                of them. Only with ``r_prev``.
            active: ``[B]`` bool, False for trials whose episode has ended (their interests and
                ``beta`` are left as they are). None: all active.

        Every argument is checked before anything advances, so a bad one leaves the shaper as
        it was.
        """
        if r_prev is not None:
            if mask is None:
                mask = torch.ones(r_prev.shape, dtype=torch.bool, device=r_prev.device)
        elif mask is not None:
            raise ValueError("mask was given without r_prev: pass the rewards it masks")
        if active is None:
            active = torch.ones_like(self._active)
        else:
            check_input("active", active, (self.batch_size,), boolean=True)
        est = self.interests
        tail_args = (
            self.bonus.beta,
            est.mean,
            est.cov,
            est.t,
            est.teacher,
            active,
            est.enabled,
            est.self_index,
            self._quadrature,
        )
        # Lines 14-19 in one compiled call where the predictor's state allows it (it checks
        # every argument before it advances); else predict, the tail, and the update below.
        stepped = None
        if r_prev is not None:
            assert mask is not None
            stepped = self.predictor.learn_step(
                x, r_prev, mask, active, self._shape_tail, tail_args
            )
            if stepped is None:  # the update comes after the prediction: check its rewards now
                self.predictor.check_rewards(r_prev, mask)
        if stepped is None:
            out, out_old = self.predictor.predict_outputs(x)  # checks x before it advances
            results = self._tail(out, out_old, *tail_args)
        else:
            results = stepped[3]
        self._active = active
        self._teacher_prev = est.teacher
        (
            utility,
            bonus,
            zeta,
            current,
            self.bonus.beta,
            est.mean,
            est.cov,
            est.t,
            est.teacher,
        ) = results
        # The components run unchecked kernels (their inputs are valid by construction); one
        # check here catches a predictor that has diverged, whatever it broke downstream (in
        # the fused one-call step its update has run by then; a diverged shaper is not resumed).
        if not all_finite(utility):
            raise ValueError(
                "the utility is not finite: the reward predictor has diverged (its prediction "
                "overflowed); lower shaper.predictor.lr, or make extreme scales moderate (the "
                "predictor's sigma_init, its reservoir's input_scale, the bonus's alpha1)"
            )
        if r_prev is not None and stepped is None:
            assert mask is not None
            self.update(r_prev, mask)
        return ShapingOutput(utility, bonus, zeta, *current)

    def state_dict(self) -> dict[str, Any]:
        """Everything the shaper has learned or accumulated, for checkpoints."""
        return {
            "built_with": copy.deepcopy(self._built_with),
            "predictor": self.predictor.state_dict(),
            "beta": self.bonus.beta.clone(),
            # The trials active at the latest shape(), which the next update() masks by, should
            # the state be taken between the two.
            "active": self._active.clone(),
            "interests": self.interests.state_dict(),
            # The target of the next update (state-dependent interests), should the state be
            # taken between shape() and update().
            "teacher_prev": None if self._teacher_prev is None else self._teacher_prev.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s state. A state saved by a shaper built differently
        (inputs, agents, batch size, seed, dtype, backbone or its sizes: another reservoir draw,
        other shapes) is refused with a ``ValueError`` naming the difference, before anything
        changes. Settings that shape nothing the state holds (learning rates, say) may differ,
        and an entry the saved record lacks (a later version's) is not compared."""
        built = state.get("built_with")  # absent from checkpoints of earlier versions
        if built is not None:
            diff = _differences(built, self._built_with)
            if diff:
                raise ValueError(
                    "this state was saved by a shaper built differently: "
                    + "; ".join(f"{k} was {a!r}, here {b!r}" for k, a, b in diff)
                )
        self.predictor.load_state_dict(state["predictor"])  # first: it checks its shapes
        self.bonus.beta = state["beta"].clone()
        active = state.get("active")  # absent from checkpoints of earlier versions
        self._active = (
            torch.ones_like(self._active) if active is None else active.clone().to(self._active)
        )
        self.interests.load_state_dict(state["interests"])
        prev = state.get("teacher_prev")  # absent from checkpoints of earlier versions
        self._teacher_prev = None if prev is None else prev.clone()

    def update(self, r_prev: Tensor, mask: Tensor) -> Tensor:
        """Alg. 1 line 19: learn from ``r~_{t-1} [B, G, N]`` (observed where ``mask``).

        Rows of inactive trials (see :meth:`shape`) are masked out. Returns the NLL ``[B, G]``.
        With state-dependent interests, the interest outputs at ``x_{t-1}`` learn towards the
        teacher of step t-1 in the same step (eq. 2.7).
        """
        if not self.config.interests.state_dependent:
            return self.predictor.update(r_prev, mask, self._active)
        if self._teacher_prev is None:
            raise RuntimeError("call shape() before update()")
        return self.predictor.update(
            r_prev, mask, self._active, self._teacher_prev, self.interests.enabled
        )


def shape_tail(
    out: Tensor,
    out_old: Tensor,
    beta: Tensor,
    mean: Tensor,
    cov: Tensor,
    t: Tensor,
    teacher: Tensor,
    active: Tensor,
    enabled: Tensor,
    self_index: Tensor,
    quadrature: tuple[Tensor, Tensor],
    *,
    batch_size: int,
    config: ShaperConfig,
) -> tuple[Tensor, Tensor, Tensor, Prediction, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Alg. 1 lines 15-17 after the readout, as one pure function (what ``compile`` fuses).

    From the readout outputs under ``eta`` and ``eta_old`` (``[R, 2N + 1]``, with the N
    interest outputs after them in state-dependent mode) and the state of the bonus (``beta``)
    and interests (``mean``, ``cov``, ``t``, ``teacher``): the utility, bonus, interests and
    prediction, and the state after the step.
    """
    pcfg, n = config.predictor, teacher.shape[-1]
    current = prediction_from_output(out, batch_size, pcfg.sigma_min, pcfg.nu_eps, n)
    old = prediction_from_output(out_old, batch_size, pcfg.sigma_min, pcfg.nu_eps, n)
    bonus, beta = bonus_step(current, old, beta, active, config.bonus, quadrature)
    zeta, mean, cov, t = interest_step(
        mean, cov, t, current.mu, active, enabled, self_index, config.interests
    )
    if config.interests.state_dependent:  # eq. 2.7: the windowed estimate teaches zeta(x)
        teacher = teacher_step(teacher, zeta, active, config.interests.c_zeta)
        zeta_x = interest_outputs(out, n).reshape(current.mu.shape)
        zeta = state_dependent_interests(zeta_x, self_index, enabled)
    pooled = _utility_kernel(
        current.mu.reshape(-1, n),
        current.sigma.reshape(-1, n),
        current.nu.reshape(-1),
        zeta.reshape(-1, n),
    ).reshape(beta.shape)
    return pooled + bonus, bonus, zeta, current, beta, mean, cov, t, teacher


def _differences(a: Any, b: Any, path: str = "") -> list[tuple[str, Any, Any]]:
    """The leaves where two nested dicts (of :func:`~bumarl.config.to_dict` form) differ, as
    ``(dotted path, a's value, b's value)``; keys that only one of them has are skipped."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [
            d
            for k in sorted(set(a) & set(b), key=str)
            for d in _differences(a[k], b[k], f"{path}.{k}" if path else str(k))
        ]
    return [] if a == b else [(path, a, b)]
