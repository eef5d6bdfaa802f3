"""Gaussian actor-critic with true online TD(lambda) on reservoir features (SPEC §3).

Dissertation §2.5.1 trains every agent of the ball game (and of §2.5.2, §2.6) with "an
actor-critic algorithm combined with true online TD(λ)" whose parameters are readouts of
reservoir computing (Table 2.2: ``N_res`` 700, ``alpha`` 0.0005, ``gamma`` 0.99). SPEC §3 fixes
the reading implemented here.

Features. Each agent drives its own echo-state network (:mod:`bumarl.agents.reservoir`) with
``obs * obs_scale``, once at :meth:`ActorCritic.reset` and once per environment step; the
actor and the critic share its features ``phi_t = [h_t, 1]`` (``F = n_res + 1``).

Critic. ``V(s) = w . phi``, learned by true online TD(lambda) with dutch traces (van Seijen,
Mahmood, Pilarski, Machado and Sutton, "True online temporal-difference learning", JMLR 17(145),
2016, Algorithm 1), per step, with ``V' = 0`` for a terminal ``s'``::

    V = w . phi ;  V' = w . phi'
    delta = R + gamma V' - V
    e = gamma lam e + phi - alpha gamma lam (e . phi) phi
    w = w + alpha (delta + V - V_old) e - alpha (V - V_old) phi
    V_old = V'

``e = 0`` and ``V_old = 0`` at the start of every episode. See :func:`true_online_td_update`.

Actor. A diagonal Gaussian whose mean and log-scale are linear readouts of the same features,
``z = theta phi`` with ``theta [2 act_dim, F]``::

    mean = c tanh(z_mu),   log scale = clip(z_sigma, log(min_scale c), log(max_scale c)),
    a = mean + scale * eps,  eps ~ N(0, I),   c = action_scale

trained by the policy gradient with an accumulating eligibility trace of ``grad log pi``,
driven by the critic's TD error::

    e_theta = gamma lam e_theta + grad_theta log pi(a_t | s_t)
    theta   = theta + lr_actor delta_t e_theta

The gradient is in closed form (:func:`log_prob_grad`): ``d log pi / d z_mu = eps / scale *
c (1 - tanh^2 z_mu)`` and ``d log pi / d z_sigma = eps^2 - 1`` inside the scale bounds, 0 outside
(the exact gradient of the clip).

Choices the dissertation leaves open, each a config field or stated here:

- *Mean squashed by tanh* rather than unsquashed and clipped. Beyond the environment's velocity
  bound every action is clipped to the same value, so the reward carries no signal about an
  unsquashed mean there and the noisy policy gradient lets it random-walk away, out of reach.
  ``tanh`` keeps the mean inside ``+-c``; its gradient vanishes only as the mean saturates,
  and the initial mean 0 lies in its linear regime.
- *The returned action is clipped* to ``+-c`` (the bound the ball game applies anyway), while
  the score uses the unclipped Gaussian sample, as CleanRL and Stable-Baselines3 do.
- *Scale bounds* ``[min_scale, max_scale] * c`` keep ``1 / scale`` in the mean's gradient and the
  scale itself finite; defaults ``0.01 c`` to ``c``.
- *Initial parameters*: ``w = 0`` and ``theta = 0`` except the log-scale bias, ``log(init_scale
  c)``, so every agent starts from mean 0 and scale ``0.4 c`` (2 on the ball game's +-5, the
  setting of SPEC §4's feasibility sketch), whatever its reservoir.
- ``lam = 0.9`` (the feasibility sketch) for both traces; separate step sizes for actor and
  critic, both Table 2.2's 0.0005 by default.
- *Raw reservoir features* by default (``normalize_features=False``), on which Table 2.2's step
  size acts as printed. The reward predictor scales its features by ``1 / sqrt(n_res)``
  (:mod:`bumarl.shaping.predictor`), so on those features the learner's effective step (step
  size times their ``|phi|^2``) is ``n_res`` times the predictor's (the bias feature, 1 in
  both, adds the same to each); ``normalize_features=True`` scales them as the predictor does
  (the bias feature stays 1). The README reports the ball experiment's claims under both.

Layout. The ``B * G`` (trial, agent) pairs are rows ``R``: the critic is ``[R, F]``, the actor
``[R, 2 act_dim, F]``, and one step is a fixed sequence of batched tensor operations, with no
Python loop over trials, agents or steps. Exploration noise for a whole episode,
``[B, max_steps, G, act_dim]``, is drawn at :meth:`ActorCritic.reset` from a per-trial
:class:`bumarl.rng.TrialRNG`, so a batch of ``B`` makes the draws of ``B`` single runs; it is
kept as ``[max_steps, R, act_dim]``, step t's rows one contiguous slice. A trial passed as
inactive keeps its readouts, traces and features; its reservoir row moves on, unused until the
next reset zeroes it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from bumarl.agents.reservoir import EchoStateNetwork, ReservoirConfig, feature_rows, feature_scale
from bumarl.checks import all_finite, check_float_dtype, check_input, check_positive_ints
from bumarl.config import ConfigError, param, validate
from bumarl.fusion import fused
from bumarl.rng import TrialRNG


@dataclass(frozen=True)
class ActorCriticConfig:
    """Actor-critic hyper-parameters (SPEC §3; Table 2.2 gives ``n_res``, the step size, gamma)."""

    reservoir: ReservoirConfig = param(
        ReservoirConfig(), "echo-state network shared by an agent's actor and critic"
    )
    gamma: float = param(
        0.99, "discount factor of the return (Table 2.2)", low=0.0, high=1.0, high_open=True
    )
    lam: float = param(
        0.9, "trace decay lambda of the critic's and the actor's traces", low=0.0, high=1.0
    )
    lr_critic: float = param(
        5e-4, "step size alpha of true online TD(lambda) (Table 2.2)", low=0.0, low_open=True
    )
    lr_actor: float = param(
        5e-4, "step size of the policy-gradient readouts (Table 2.2)", low=0.0, low_open=True
    )
    init_scale: float = param(
        0.4,
        "initial policy scale as a fraction of action_scale (0.4: scale 2 on +-5, SPEC §4)",
        low=0.0,
        low_open=True,
    )
    min_scale: float = param(
        0.01, "lower bound of the policy scale, fraction of action_scale", low=0.0, low_open=True
    )
    max_scale: float = param(
        1.0, "upper bound of the policy scale, fraction of action_scale", low=0.0, low_open=True
    )
    normalize_features: bool = param(
        False,
        "scale the reservoir features by 1/sqrt(n_res) before the readouts, as the predictor's "
        "(False: the raw state; see the module doc)",
    )

    def check_relations(self, prefix: str) -> None:
        """The scale's bounds are in order, and the initial scale lies within them."""
        if not self.min_scale <= self.max_scale:
            raise ConfigError(
                f"{prefix}min_scale={self.min_scale} must be <= {prefix}max_scale={self.max_scale}"
            )
        if not self.min_scale <= self.init_scale <= self.max_scale:
            raise ConfigError(
                f"{prefix}init_scale={self.init_scale} must lie in [{prefix}min_scale, "
                f"{prefix}max_scale] = [{self.min_scale}, {self.max_scale}]"
            )


class TrueOnlineTD(NamedTuple):
    """The result of one :func:`true_online_td_update` for ``R`` rows."""

    w: Tensor  # [R, F] critic weights after the step
    e: Tensor  # [R, F] dutch trace after the step
    v_old: Tensor  # [R] V(s') with the weights before the step (0 if terminal): the next V_old
    delta: Tensor  # [R] TD error R + gamma V' - V
    v: Tensor  # [R] V(s) with the weights before the step


def true_online_td_update(
    w: Tensor,
    e: Tensor,
    v_old: Tensor,
    phi: Tensor,
    phi_next: Tensor,
    reward: Tensor,
    gamma: float,
    lam: float,
    alpha: float,
    not_terminal: Tensor,
) -> TrueOnlineTD:
    """One step of true online TD(lambda) for rows of linear value functions.

    van Seijen et al. (2016), Algorithm 1, for ``R`` independent rows at once::

        V = w . phi ;  V' = w . phi' * not_terminal
        delta = reward + gamma V' - V
        e = gamma lam e + phi - alpha gamma lam (e . phi) phi
        w = w + alpha (delta + V - V_old) e - alpha (V - V_old) phi

    Args:
        w, e: ``[R, F]`` weights and dutch trace.
        v_old: ``[R]`` ``V(s)`` as estimated at the previous step (0 at an episode's start).
        phi, phi_next: ``[R, F]`` features of ``s`` and ``s'``.
        reward: ``[R]``.
        not_terminal: ``[R]`` bool or 0/1; 0 where ``s'`` is terminal (no bootstrap).

    Returns:
        :class:`TrueOnlineTD` with the new ``w``, ``e``, the next ``V_old``, ``delta`` and ``V``.
    """
    v = torch.linalg.vecdot(w, phi)
    v_next = torch.linalg.vecdot(w, phi_next) * not_terminal
    delta = reward + gamma * v_next - v
    gl = gamma * lam
    e = torch.addcmul(gl * e, 1 - alpha * gl * torch.linalg.vecdot(e, phi)[:, None], phi)
    dv = (v - v_old)[:, None]
    w = torch.addcmul(torch.addcmul(w, (delta[:, None] + dv) * alpha, e), dv, phi, value=-alpha)
    return TrueOnlineTD(w, e, v_next, delta, v)


class GaussianPolicy(NamedTuple):
    """A diagonal Gaussian policy head and the derivatives its score needs, ``[..., act_dim]``."""

    mean: Tensor
    scale: Tensor
    dmean: Tensor  # d mean / d z_mu
    dlog_scale: Tensor  # d log scale / d z_sigma: 1 inside the scale bounds, 0 outside


def gaussian_policy(
    z: Tensor, action_scale: float, log_scale_min: float, log_scale_max: float
) -> GaussianPolicy:
    """The policy at readouts ``z = [z_mu, z_sigma]`` (``[..., 2 act_dim]``).

    ``mean = action_scale * tanh(z_mu)``, ``log scale = clip(z_sigma, log_scale_min,
    log_scale_max)``. The clip's derivative is 1 on the closed interval, as ``torch.clamp``'s.
    """
    n = z.shape[-1] // 2
    t = torch.tanh(z[..., :n])
    zs = z[..., n:]
    inside = (zs >= log_scale_min) & (zs <= log_scale_max)
    return GaussianPolicy(
        action_scale * t,
        zs.clamp(log_scale_min, log_scale_max).exp(),
        action_scale * (1 - t * t),
        inside.to(z.dtype),
    )


def log_prob_grad(policy: GaussianPolicy, eps: Tensor) -> Tensor:
    """``grad_z log pi(a)`` at ``a = mean + scale * eps``, ``[..., 2 act_dim]`` (closed form).

    ``log pi(a) = -sum((a - mean)^2 / (2 scale^2) + log scale) + const``, so
    ``d/d mean = (a - mean) / scale^2 = eps / scale`` and ``d/d log scale = eps^2 - 1``; the
    chain rule through :func:`gaussian_policy` multiplies by ``dmean`` and ``dlog_scale``.
    """
    return torch.cat(
        [eps / policy.scale * policy.dmean, (eps * eps - 1) * policy.dlog_scale], dim=-1
    )


class ActorCritic:
    """Gaussian actor-critic with true online TD(lambda) for ``[B, G]`` agents (SPEC §3).

    Implements :class:`bumarl.agents.base.Learner`.

    Args:
        obs_dim, act_dim: sizes of an agent's observation and action.
        n_groups: G, agents of one kind (one config, separate reservoirs and readouts).
        batch_size: B, trials advanced in lock-step.
        config: hyper-parameters.
        seed: seeds the reservoir draw (shared by the B trials, see :mod:`~.reservoir`).
        rng: B per-trial generators for the exploration noise; the learner should own this
            stream, since :meth:`state_dict` saves its state.
        obs_scale: ``[obs_dim]`` or ``[G, obs_dim]`` factors that normalise the observation
            before it drives the reservoir; None: 1.
        action_scale: c, the bound of the mean and of the returned actions.
        max_steps: the longest episode; the episode's noise is drawn for that many steps.
        compile: fuse each update's elementwise work with ``torch.compile``
            (:mod:`bumarl.fusion`).

    >>> from bumarl.rng import TrialRNG
    >>> ac = ActorCritic(6, 2, n_groups=4, batch_size=3,
    ...                  config=ActorCriticConfig(reservoir=ReservoirConfig(n_res=16)),
    ...                  seed=0, rng=TrialRNG(0, 3, stream=1))
    >>> ac.reset(torch.zeros(3, 4, 6))
    >>> ac.act().shape
    torch.Size([3, 4, 2])
    >>> sorted(ac.update(torch.zeros(3, 4), torch.zeros(3, 4, 6),
    ...                  terminated=torch.zeros(3, dtype=torch.bool),
    ...                  active=torch.ones(3, dtype=torch.bool)))
    ['td_error', 'value']
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        n_groups: int,
        batch_size: int,
        config: ActorCriticConfig,
        seed: int,
        *,
        rng: TrialRNG,
        obs_scale: Tensor | None = None,
        action_scale: float = 5.0,
        max_steps: int = 100,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
        compile: bool = False,
    ) -> None:
        validate(config)
        check_positive_ints(
            obs_dim=obs_dim,
            act_dim=act_dim,
            n_groups=n_groups,
            batch_size=batch_size,
            max_steps=max_steps,
        )
        check_float_dtype(dtype)
        if not (math.isfinite(action_scale) and action_scale > 0):
            raise ValueError(f"action_scale must be positive and finite, got {action_scale!r}")
        if len(rng) != batch_size:
            raise ValueError(f"rng must hold batch_size={batch_size} generators, got {len(rng)}")
        kw: dict[str, Any] = {"dtype": dtype, "device": device}
        if obs_scale is None:
            obs_scale = torch.ones(obs_dim)
        if not isinstance(obs_scale, Tensor) or tuple(obs_scale.shape) not in (
            (obs_dim,),
            (n_groups, obs_dim),
        ):
            raise ValueError(
                f"obs_scale must be a tensor of shape [{obs_dim}] or [{n_groups}, {obs_dim}]"
            )
        if not all_finite(obs_scale):
            raise ValueError("obs_scale must be finite; got NaN or inf")
        self.config = config
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.n_groups, self.batch_size = n_groups, batch_size
        self.action_scale, self.max_steps = float(action_scale), max_steps
        self.rng = rng
        self.reservoir = EchoStateNetwork(
            obs_dim, n_groups, batch_size, config.reservoir, seed, dtype, device
        )
        self._obs_scale = obs_scale.to(**kw).expand(n_groups, obs_dim)
        self._feature_scale = feature_scale(self.reservoir.n_features, config.normalize_features)
        self._log_scale_min = math.log(config.min_scale * action_scale)
        self._log_scale_max = math.log(config.max_scale * action_scale)
        rows, n_feat = batch_size * n_groups, self.reservoir.n_features + 1
        self._w = torch.zeros(rows, n_feat, **kw)
        self._e = torch.zeros(rows, n_feat, **kw)
        self._v_old = torch.zeros(rows, **kw)
        # [R, 2 act_dim, F]: the feature axis innermost, so that the readout, the outer product
        # of the trace and the step all run along contiguous memory (about 3x faster than
        # [R, F, 2 act_dim] at F = 701).
        self._theta = torch.zeros(rows, 2 * act_dim, n_feat, **kw)
        self._theta[:, act_dim:, -1] = math.log(config.init_scale * action_scale)
        self._e_theta = torch.zeros_like(self._theta)
        # Bias feature only until the first reset, so policy_scale() reports the initial scale.
        self._phi = F.pad(torch.zeros(rows, n_feat - 1, **kw), (0, 1), value=1.0)
        self._noise = torch.zeros(max_steps, rows, act_dim, **kw)
        self._t = -1  # steps taken in the current episode; -1 before the first reset
        self._pol = self._policy()
        self._learn = fused(self._learn_step, compile)

    # -- internals -----------------------------------------------------------------------------
    def _features(self, obs: Tensor) -> Tensor:
        """Advance the reservoirs with ``obs [B, G, obs_dim]``; ``[s h, 1]`` rows ``[R, F]``
        (``s`` the feature scale, 1 unless ``normalize_features``)."""
        return feature_rows(self.reservoir.step(obs * self._obs_scale), self._feature_scale)

    def _policy(self) -> GaussianPolicy:
        """The policy at the current features and readouts, rows ``[R, act_dim]``.

        Kept in ``self._pol`` (refreshed whenever the features or readouts change), so that
        each step computes the readout once.
        """
        return self._policy_at(self._theta, self._phi)

    def _policy_at(self, theta: Tensor, phi: Tensor) -> GaussianPolicy:
        z = torch.bmm(theta, phi[:, :, None]).squeeze(-1)  # [R, 2 act_dim]
        return gaussian_policy(z, self.action_scale, self._log_scale_min, self._log_scale_max)

    def _check_step(self, caller: str) -> None:
        if self._t < 0:
            raise RuntimeError(f"call reset(obs) before {caller}()")
        if self._t >= self.max_steps:
            raise RuntimeError(
                f"{caller}() at step {self._t}: the episode is longer than max_steps="
                f"{self.max_steps}, for which its exploration noise was drawn"
            )

    # -- Learner -------------------------------------------------------------------------------
    def reset(self, obs: Tensor) -> None:
        """Episode start: zero the reservoirs and traces, read ``obs``, draw the episode's noise."""
        b, g = self.batch_size, self.n_groups
        check_input("obs", obs, (b, g, self.obs_dim))
        self.reservoir.reset()
        self._phi = self._features(obs)
        self._pol = self._policy()
        self._e = torch.zeros_like(self._e)
        self._e_theta.zero_()
        self._v_old = torch.zeros_like(self._v_old)
        noise = self.rng.normal((self.max_steps, g, self.act_dim), dtype=self._noise.dtype)
        # [B, T, G, A] -> [T, B * G, A]: step t's noise is then one contiguous slice.
        self._noise = noise.transpose(0, 1).reshape(self._noise.shape).to(self._noise.device)
        self._t = 0

    def act(self) -> Tensor:
        """Actions ``[B, G, act_dim]``: the Gaussian sample of this step, clipped to ``+-c``."""
        self._check_step("act")
        a = torch.addcmul(self._pol.mean, self._pol.scale, self._noise[self._t])
        c = self.action_scale
        return a.clamp(-c, c).reshape(self.batch_size, self.n_groups, self.act_dim)

    def update(
        self, reward: Tensor, next_obs: Tensor, terminated: Tensor, active: Tensor
    ) -> dict[str, Tensor]:
        """Learn from the step that :meth:`act`'s action took, then move on to ``next_obs``.

        The critic takes one true online TD(lambda) step, the actor one policy-gradient step
        with the critic's TD error; rows of trials with ``active`` False are left unchanged.

        Returns:
            ``td_error`` (0 on inactive rows) and ``value`` ``V(s_t)``, each ``[B, G]``.
        """
        b, g = self.batch_size, self.n_groups
        check_input("reward", reward, (b, g))
        check_input("next_obs", next_obs, (b, g, self.obs_dim))
        check_input("terminated", terminated, (b,), boolean=True)
        check_input("active", active, (b,), boolean=True)
        self._check_step("update")
        phi_next = self._features(next_obs)
        (
            self._w,
            self._e,
            self._v_old,
            self._phi,
            delta,
            value,
            self._pol,
        ) = self._learn(
            self._w,
            self._e,
            self._v_old,
            self._phi,
            phi_next,
            self._e_theta,
            self._theta,
            self._pol,
            self._noise[self._t],
            reward.reshape(-1),
            (~terminated).repeat_interleave(g),
            active.repeat_interleave(g),
        )
        self._t += 1
        return {"td_error": delta.reshape(b, g), "value": value.reshape(b, g)}

    def _learn_step(
        self,
        w: Tensor,
        e: Tensor,
        v_old: Tensor,
        phi: Tensor,
        phi_next: Tensor,
        e_theta: Tensor,
        theta: Tensor,
        pol: GaussianPolicy,
        eps: Tensor,
        reward: Tensor,
        not_terminal: Tensor,
        rows: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, GaussianPolicy]:
        """Critic and actor step of :meth:`update` for rows ``[R]`` (what ``compile`` fuses).
        Rows with ``rows`` False keep their state. ``e_theta`` and ``theta`` are updated in
        place; the other tensors are left as they are.

        Returns the new ``(w, e, v_old, phi)``, the TD error, ``V(s_t)`` and the
        policy at ``phi_next``.
        """
        cfg = self.config
        score = log_prob_grad(pol, eps)  # [R, 2 act_dim]
        td = true_online_td_update(
            w, e, v_old, phi, phi_next, reward, cfg.gamma, cfg.lam, cfg.lr_critic, not_terminal
        )
        # Episodes of different lengths end at different steps; an ended row keeps its state.
        # Its reservoir row moves on but is unused until the next reset zeroes it.
        keep_row = rows[:, None]
        w_new, e_new = torch.where(keep_row, td.w, w), torch.where(keep_row, td.e, e)
        phi_new = torch.where(keep_row, phi_next, phi)
        v_old_new = torch.where(rows, td.v_old, v_old)
        delta = torch.where(rows, td.delta, torch.zeros_like(td.delta))
        # Actor, in place (its tensors are 2 act_dim times the critic's, and fresh buffers of
        # that size cost page faults every step): ended rows get decay 1, score 0 and delta 0,
        # so they keep their trace and readouts; for the others
        # e_theta = gamma lam e_theta + score (x) phi and theta += lr_actor delta e_theta.
        keep = rows.to(score.dtype)
        decay = keep * (cfg.gamma * cfg.lam) + (1 - keep)
        e_theta.mul_(decay[:, None, None])
        e_theta.addcmul_((score * keep[:, None])[:, :, None], phi[:, None, :])
        theta.addcmul_(e_theta, (cfg.lr_actor * delta)[:, None, None])
        return (
            w_new,
            e_new,
            v_old_new,
            phi_new,
            delta,
            td.v,
            self._policy_at(theta, phi_new),
        )

    def policy(self) -> GaussianPolicy:
        """The policy at the current observation, each field ``[B, G, act_dim]``.

        Its ``mean`` is the greedy action, e.g. for evaluation.
        """
        shape = (self.batch_size, self.n_groups, self.act_dim)
        return GaussianPolicy(*(x.reshape(shape) for x in self._pol))

    def policy_scale(self) -> Tensor:
        """The policy's scale at the current observation, averaged over action dims, [B, G]."""
        return self._pol.scale.mean(-1).reshape(self.batch_size, self.n_groups)

    def state_dict(self) -> dict[str, Tensor]:
        """Readouts, traces, features, the episode's noise (``[max_steps, R, act_dim]``) and
        step, reservoir and RNG states.

        The reservoir's fixed weights are not included: they are a function of ``seed``.
        """
        state = {
            "critic_w": self._w,
            "critic_trace": self._e,
            "v_old": self._v_old,
            "actor_theta": self._theta,
            "actor_trace": self._e_theta,
            "features": self._phi,
            "noise": self._noise,
            "step": torch.tensor(self._t),
            "reservoir_h": self.reservoir.state_dict()["h"],
            "rng": torch.stack(self.rng.get_state()),
        }
        return {k: v.clone() for k, v in state.items()}

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        """Restore a :meth:`state_dict` of a learner of the same shape."""
        own = self.state_dict()
        if set(state) != set(own):
            raise ValueError(f"state must hold the keys {sorted(own)}, got {sorted(state)}")
        for k, v in own.items():
            if tuple(state[k].shape) != tuple(v.shape):
                raise ValueError(
                    f"state[{k!r}] must have shape {list(v.shape)}, got {list(state[k].shape)}"
                )
        s = {k: v.clone() for k, v in state.items()}
        self._w, self._e, self._v_old = s["critic_w"], s["critic_trace"], s["v_old"]
        self._theta, self._e_theta = s["actor_theta"], s["actor_trace"]
        self._phi, self._noise, self._t = s["features"], s["noise"], int(s["step"])
        self._pol = self._policy()
        self.reservoir.load_state_dict({"h": s["reservoir_h"]})
        # One tensor per generator: Generator.set_state on a row view of the stacked states
        # (non-zero storage offset) crashes torch 2.13 with a segmentation fault.
        self.rng.set_state([row.clone() for row in s["rng"]])
