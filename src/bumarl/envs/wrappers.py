"""Reward shaping for any PettingZoo ``ParallelEnv``: each agent's reward becomes its utility.

:class:`RewardShapingWrapper` runs Alg. 1 around an environment: every agent owns a
:class:`~bumarl.shaping.shaper.RewardShaper` (its own predictor, bonus and interests, fed only
with its own observation and action), the environment's rewards are shared as scalars through a
:class:`~bumarl.comm.exchange.RewardExchange` (one-step delay, optional noise and drops), and
``step`` returns each agent's utility ``u_t`` (eq. 2.8) in place of its reward. Any
single-agent learner per agent then trains on the returned rewards::

    env = RewardShapingWrapper(ball_v0(), ShaperConfig(), seed=0)  # max_steps: its max_cycles
    obs, infos = env.reset(seed=0)
    obs, utilities, terminations, truncations, infos = env.step(actions)
    infos[agent]["env_reward"]   # the environment's own reward (communicated, not learned)

The utility of step t is the shaper's at ``x_t = (s_t, a_t)``: as in Alg. 1 it is computed from
the predictions at that input, and the predictor then learns from the rewards communicated for
step t-1 (the first step of an episode learns nothing; the last reward of an episode is not
learned). An agent that has left the episode stops being shaped and publishes nothing; its
reward reaches the others masked.

Inputs. Observation and action spaces must be ``Box`` (flattened) or, for actions, ``Discrete``
(one-hot, at index ``a - start``); a ``Box`` action enters clipped to its space's bounds, as
an environment executes it (the environment itself gets the action as given). Each bounded
entry is divided by the larger of ``|low|`` and ``|high|`` (the reservoir expects inputs of
order 1); unbounded entries pass as they are, and ``input_scale`` overrides the scale per
agent.

Each agent has its own shaper of batch size 1 (agents may differ in their inputs), so the step
is a Python loop over the agents: it serves one environment; the batched experiments
(:mod:`bumarl.experiments.ball`) advance B trials and G agents of one kind per call instead.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from gymnasium.spaces import Box, Discrete, Space
from pettingzoo import ParallelEnv
from pettingzoo.utils import BaseParallelWrapper

from bumarl.checks import check_positive_ints, check_seed
from bumarl.comm.exchange import CommConfig, RewardExchange
from bumarl.config import validate
from bumarl.rng import COMM_STREAM, WRAPPER_SHAPER_STREAM, TrialRNG, derive_seed
from bumarl.shaping.shaper import RewardShaper, ShaperConfig, ShapingOutput

SHAPER_STREAM = WRAPPER_SHAPER_STREAM  # the name the wrapper's users and tests know it by

AgentID = Any


def _space_scale(space: Box) -> np.ndarray:
    """Per entry ``1 / max(|low|, |high|)`` where both are finite and not both 0, else 1."""
    low, high = space.low.reshape(-1).astype(np.float64), space.high.reshape(-1).astype(np.float64)
    bound = np.maximum(np.abs(low), np.abs(high))
    ok = np.isfinite(low) & np.isfinite(high) & (bound > 0)
    return np.where(ok, 1.0 / np.where(ok, bound, 1.0), 1.0)


class _Encoder:
    """An agent's observation and action as the shaper's input row ``x = (s, a)`` (before
    scaling), and the default scale of each entry (from the spaces' bounds; 1 for one-hot)."""

    def __init__(
        self, agent: AgentID, obs_space: Space[Any], act_space: Space[Any], use_action: bool
    ) -> None:
        if not isinstance(obs_space, Box):
            raise ValueError(
                f"agent {agent!r}: the observation space must be a gymnasium Box, got "
                f"{type(obs_space).__name__} (flatten it first)"
            )
        self.agent, self.use_action = agent, use_action
        self.obs_shape = obs_space.shape
        scales = [_space_scale(obs_space)]
        self.n_actions: int | None = None
        if use_action:
            if isinstance(act_space, Discrete):
                self.n_actions, self.act_start = int(act_space.n), int(act_space.start)
                scales.append(np.ones(self.n_actions))
            elif isinstance(act_space, Box):
                self.act_shape = act_space.shape
                self.act_low = act_space.low.reshape(-1).astype(np.float64)
                self.act_high = act_space.high.reshape(-1).astype(np.float64)
                scales.append(_space_scale(act_space))
            else:
                raise ValueError(
                    f"agent {agent!r}: the action space must be a gymnasium Box or Discrete, "
                    f"got {type(act_space).__name__} (or set use_action=False)"
                )
        self.scale = np.concatenate(scales)
        self.n_inputs = self.scale.shape[0]

    def __call__(self, obs: Any, action: Any) -> np.ndarray:
        s = np.asarray(obs, dtype=np.float64)
        if s.shape != self.obs_shape:
            raise ValueError(
                f"agent {self.agent!r}: observation of shape {s.shape}, expected {self.obs_shape}"
            )
        parts = [s.reshape(-1)]
        if self.use_action:
            if self.n_actions is not None:
                a = np.asarray(action)
                if a.shape != () or a.dtype == np.bool_ or not np.issubdtype(a.dtype, np.integer):
                    raise ValueError(
                        f"actions[{self.agent!r}] must be an integer of the Discrete space, "
                        f"got {action!r}"
                    )
                k = int(action) - self.act_start
                if not 0 <= k < self.n_actions:
                    raise ValueError(
                        f"actions[{self.agent!r}]={action!r} lies outside the Discrete space's "
                        f"{self.n_actions} actions"
                    )
                parts.append(np.eye(self.n_actions)[k])
            else:
                a = np.asarray(action, dtype=np.float64)
                if a.shape != self.act_shape:
                    raise ValueError(
                        f"actions[{self.agent!r}] must have shape {self.act_shape}, got {a.shape}"
                    )
                if not np.isfinite(a).all():  # checked before the clip would make it finite
                    raise ValueError(f"actions[{self.agent!r}] is not finite: {a.tolist()}")
                # What a well-behaved environment executes (SB3 clips likewise), and what the
                # ball experiment's shapers see: the action clipped to its space.
                parts.append(np.clip(a.reshape(-1), self.act_low, self.act_high))
        return np.concatenate(parts)


class RewardShapingWrapper(BaseParallelWrapper):
    """Replaces each agent's reward by its utility (Alg. 1; eq. 2.1-2.8).

    Args:
        env: a PettingZoo ``ParallelEnv`` with ``Box`` observations and ``Box`` or ``Discrete``
            actions.
        config: the shapers' configuration (the same for every agent; each agent's parameters
            are its own).
        comm: noise and drops of the reward exchange.
        seed: seeds each agent's reservoir (or mlp) draw, ``derive_seed(seed,
            SHAPER_STREAM, i)`` for the i-th of ``possible_agents``, and the exchange's noise
            and drops (``TrialRNG(seed, 1, COMM_STREAM)``); an int in ``[0, 2^64)``. None (the
            default) draws one from the operating system's entropy, kept as ``self.seed``, so
            that wrappers built alike are independent unless given a seed. ``reset(seed=...)``
            seeds only the environment: independent runs take different wrapper seeds.
        max_steps: the longest episode; None reads the environment's ``max_cycles`` (MPE's
            and ``ball_v0``'s).
        input_scale: per agent, a factor (scalar or one per input entry) that replaces the
            scale derived from the spaces.
        dtype: the shapers' floating-point type.

    ``shapers`` maps each agent to its :class:`RewardShaper`. ``step`` adds to each agent's
    info ``env_reward`` (the environment's reward), ``bonus`` (rho_bar_t, eq. 2.3) and
    ``interests`` (its row of zeta, in the order of ``possible_agents``, eq. 2.6).
    """

    def __init__(
        self,
        env: ParallelEnv[Any, Any, Any],
        config: ShaperConfig | None = None,
        comm: CommConfig | None = None,
        seed: int | None = None,
        max_steps: int | None = None,
        input_scale: dict[AgentID, float | np.ndarray] | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        # Checked before the base class reads the environment, so that a wrong argument is
        # named rather than failing inside it.
        if not isinstance(env, ParallelEnv):
            raise ValueError(f"env must be a PettingZoo ParallelEnv, got {type(env).__name__}")
        for name, value, kind in (("config", config, ShaperConfig), ("comm", comm, CommConfig)):
            if value is not None and not isinstance(value, kind):
                raise ValueError(
                    f"{name} must be a {kind.__name__} or None, got {type(value).__name__}"
                )
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1, dtype=np.uint64)[0])
        self.seed = check_seed("seed", seed)
        super().__init__(env)
        self.config = config if config is not None else ShaperConfig()
        self.comm = comm if comm is not None else CommConfig()
        validate(self.config)
        validate(self.comm)
        if max_steps is None:
            max_steps = getattr(env.unwrapped, "max_cycles", None)
            if max_steps is None:
                raise ValueError(
                    "max_steps is needed: the environment has no max_cycles attribute "
                    "(pass the longest episode's number of steps)"
                )
        check_positive_ints(max_steps=max_steps)
        self.max_steps = max_steps
        self._names = list(env.possible_agents)
        self._index = {agent: i for i, agent in enumerate(self._names)}  # its reward's entry
        n = len(self._names)
        scales = dict(input_scale or {})
        unknown = set(scales) - set(self._names)
        if unknown:
            raise ValueError(
                f"input_scale names agents {sorted(map(str, unknown))} that are not among "
                f"possible_agents {self._names}"
            )
        self._encoders: dict[AgentID, _Encoder] = {}
        self._scale: dict[AgentID, np.ndarray] = {}
        self.shapers: dict[AgentID, RewardShaper] = {}
        for i, agent in enumerate(self._names):
            enc = _Encoder(
                agent, env.observation_space(agent), env.action_space(agent), self.config.use_action
            )
            self._encoders[agent] = enc
            scale = enc.scale
            if agent in scales:
                given = np.asarray(scales[agent], dtype=np.float64)
                if given.shape not in ((), (enc.n_inputs,)) or not np.isfinite(given).all():
                    raise ValueError(
                        f"input_scale[{agent!r}] must be a finite scalar or {enc.n_inputs} "
                        f"values (observation, then action entries), got shape {given.shape}"
                    )
                scale = np.broadcast_to(given, (enc.n_inputs,))
            self._scale[agent] = scale
            self.shapers[agent] = RewardShaper(
                enc.n_inputs,
                [i],
                n,
                1,
                self.config,
                seed=derive_seed(self.seed, SHAPER_STREAM, i),
                dtype=dtype,
            )
        # float64 messages, as the rewards are published (reward_row in step)
        self.exchange = RewardExchange(
            1,
            list(range(n)),
            n,
            max_steps,
            self.comm,
            TrialRNG(self.seed, 1, COMM_STREAM),
            dtype=torch.float64,
        )
        self._dtype = dtype
        self._obs: dict[AgentID, Any] = {}
        self._t = -1  # steps of the current episode; -1 before the first reset
        # The agents shaped at the previous step: one that was not (it sent no action) holds
        # the features of an older input, at which it must not learn r~_{t-1}.
        self._shaped: set[AgentID] = set()

    def _row(self, agent: AgentID, obs: Any, action: Any) -> torch.Tensor:
        """The input ``x_t [1, 1, n_inputs]`` of ``agent``'s shaper."""
        x = self._encoders[agent](obs, action) * self._scale[agent]
        if not np.isfinite(x).all():
            raise ValueError(f"agent {agent!r}: non-finite observation or action, x = {x}")
        return torch.as_tensor(x, dtype=self._dtype).view(1, 1, -1)

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[AgentID, Any], dict[AgentID, dict[str, Any]]]:
        """Reset the environment, each shaper's episode state and the exchange (Alg. 1 line 3).

        Predictors, interests and the bonus's moving average persist across episodes."""
        obs, infos = self.env.reset(seed=seed, options=options)
        for shaper in self.shapers.values():
            shaper.reset()
        self.exchange.reset()
        self._obs, self._t, self._shaped = dict(obs), 0, set()
        return obs, infos

    def step(
        self, actions: dict[AgentID, Any]
    ) -> tuple[
        dict[AgentID, Any],
        dict[AgentID, float],
        dict[AgentID, bool],
        dict[AgentID, bool],
        dict[AgentID, dict[str, Any]],
    ]:
        """Step the environment; each acting agent's reward is replaced by its utility.

        Every action is checked before the environment steps, so a bad one leaves the
        environment and the shapers as they were."""
        if self._t < 0:
            raise RuntimeError("call reset() before step()")
        if not self.env.agents:
            raise RuntimeError("the episode has ended (no agent is left); call reset()")
        if self._t >= self.max_steps:
            raise ValueError(
                f"the episode is longer than max_steps={self.max_steps}, for which the reward "
                "exchange drew its noise; pass a larger max_steps"
            )
        unknown = set(actions) - set(self.env.agents)
        if unknown:
            raise ValueError(
                f"actions for agents {sorted(map(str, unknown))} that are not in the episode; "
                f"the live agents are {list(self.env.agents)}"
            )
        rows = {agent: self._row(agent, self._obs[agent], a) for agent, a in actions.items()}
        r_prev, mask = self.exchange.receive()  # r~_{t-1} (Alg. 1 lines 9-13)
        obs, rewards, terminations, truncations, infos = self.env.step(actions)
        bad = {agent: r for agent, r in rewards.items() if not math.isfinite(float(r))}
        if bad:
            # The environment has stepped and the shapers have not: the episode cannot go on.
            step, self._t = self._t, -1
            raise ValueError(
                f"the environment returned non-finite rewards {bad} at step {step}; "
                "shaping needs finite rewards; call reset() to start a new episode"
            )
        sent = torch.zeros(1, len(self._names), dtype=torch.bool)
        reward_row = torch.zeros(1, len(self._names), dtype=torch.float64)
        for agent, r in rewards.items():
            sent[0, self._index[agent]] = agent in actions
            reward_row[0, self._index[agent]] = float(r)
        self.exchange.publish(reward_row, sent)  # r_t (line 8)
        utilities: dict[AgentID, float] = {}
        infos = {agent: dict(info) for agent, info in infos.items()}
        for agent, x in rows.items():
            i = self._index[agent]
            # An agent that skipped the previous step learns nothing now: its predictor's last
            # input is older than x_{t-1} (its first step of an episode learns nothing anyway).
            learns = mask[:, i : i + 1] & (agent in self._shaped)
            out: ShapingOutput = self.shapers[agent].shape(
                x, r_prev[:, i : i + 1].to(self._dtype), learns
            )  # lines 14-17 and 19
            utilities[agent] = float(out.utility[0, 0])
            if agent in infos:
                infos[agent].update(
                    env_reward=float(rewards.get(agent, 0.0)),
                    bonus=float(out.bonus[0, 0]),
                    interests=out.zeta[0, 0].numpy().copy(),
                )
        self._obs, self._shaped = dict(obs), set(rows)
        self._t += 1
        # An agent whose reward the environment reports but that did not act gets its reward.
        shaped = {agent: utilities.get(agent, float(r)) for agent, r in rewards.items()}
        return obs, shaped, terminations, truncations, infos
