"""Tests of :class:`bumarl.envs.wrappers.RewardShapingWrapper` (Alg. 1 around a ParallelEnv).

The wrapper's utilities are compared with shapers driven by hand in Alg. 1's order (shape at
x_t, then learn from the previous step's rewards, nothing at an episode's first step), with
the exchange's delay written out in the test; the interests it finds on the ball game are
checked against the teams; PettingZoo's API test runs on it; agents that leave early and bad
spaces and arguments are covered.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pytest
import torch
from gymnasium.spaces import Box, Dict, Discrete, MultiDiscrete
from mpe2 import simple_spread_v3, simple_tag_v3
from pettingzoo import ParallelEnv
from pettingzoo.test import parallel_api_test

from bumarl.agents.reservoir import ReservoirConfig
from bumarl.comm.exchange import CommConfig
from bumarl.envs.ball import ball_v0
from bumarl.envs.wrappers import SHAPER_STREAM, RewardShapingWrapper
from bumarl.rng import derive_seed
from bumarl.shaping.predictor import PredictorConfig
from bumarl.shaping.shaper import RewardShaper, ShaperConfig

CFG = ShaperConfig(predictor=PredictorConfig(reservoir=ReservoirConfig(n_res=40), lr=0.01))


def random_actions(env: Any, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        a: rng.uniform(-1.0, 1.0, env.action_space(a).shape).astype(np.float32)
        * env.action_space(a).high
        for a in env.agents
    }


def test_utilities_equal_shapers_driven_by_hand_in_alg1_order():
    seed, n = 3, 4
    env = RewardShapingWrapper(ball_v0(max_steps=30), CFG, seed=seed, max_steps=30)
    raw = ball_v0(max_steps=30)
    names = raw.possible_agents
    speed = raw.action_space(names[0]).high
    obs_scale = {
        a: 1 / np.maximum(abs(raw.observation_space(a).low), raw.observation_space(a).high)
        for a in names
    }
    shapers = [
        RewardShaper(8, [i], n, 1, CFG, seed=derive_seed(seed, SHAPER_STREAM, i)) for i in range(n)
    ]
    rng = np.random.default_rng(0)
    for episode in range(2):
        env.reset(seed=episode)
        raw_obs, _ = raw.reset(seed=episode)
        for shaper in shapers:
            shaper.reset()
        r_prev, seen = torch.zeros(1, n), False  # nothing received at an episode's first step
        while env.agents:
            actions = random_actions(env, rng)
            expected = {}
            for i, a in enumerate(names):
                x = np.concatenate([raw_obs[a] * obs_scale[a], actions[a] / speed])
                x_t = torch.as_tensor(x, dtype=torch.float32).view(1, 1, -1)
                expected[a] = float(shapers[i].shape(x_t).utility[0, 0])
                mask = torch.full((1, 1, n), seen)
                shapers[i].update(r_prev.view(1, 1, n), mask)
            _, utilities, *_, infos = env.step(actions)
            raw_obs, rewards, *_ = raw.step(actions)
            assert utilities == expected
            assert {a: infos[a]["env_reward"] for a in names} == rewards
            r_prev = torch.tensor([[rewards[a] for a in names]])
            seen = True
    assert episode == 1


def test_a_box_action_beyond_its_bounds_is_shaped_as_the_clipped_action_it_executes():
    """ball_v0 clips actions to +-max_speed; the shapers see the same clipped action, so an
    action beyond the bounds and the bound itself give the same utilities."""
    runs = []
    for factor in (1.0, 3.0):
        env = RewardShapingWrapper(ball_v0(max_steps=20), CFG, seed=1, max_steps=20)
        env.reset(seed=0)
        rng = np.random.default_rng(2)
        utilities = []
        while env.agents:
            actions = {
                a: np.sign(v) * env.action_space(a).high
                for a, v in random_actions(env, rng).items()
            }
            _, u, *_ = env.step({a: v * factor for a, v in actions.items()})
            utilities.append(u)
        runs.append(utilities)
    assert runs[0] == runs[1]
    assert any(v != 0.0 for u in runs[0] for v in u.values())


def test_the_interests_of_the_ball_game_are_found():
    env = RewardShapingWrapper(ball_v0(), CFG, seed=0, max_steps=100)
    rng = np.random.default_rng(1)
    # The ball rests at x = 0 (reward 0) until an agent hits it: the first 4 episodes of these
    # random actions pay nothing, and the interests form in the first that does.
    for episode in range(8):
        env.reset(seed=episode)
        while env.agents:
            _, _, _, _, infos = env.step(random_actions(env, rng))
    zeta = np.stack([infos[a]["interests"] for a in env.possible_agents])
    team = np.array([0, 0, 1, 1])
    same = team[:, None] == team[None, :]
    assert (zeta[same] > 0.5).all() and (zeta[~same] < -0.5).all(), zeta


def test_parallel_api_test_passes_with_warnings_as_errors():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(RewardShapingWrapper(ball_v0(), CFG, seed=0, max_steps=100), 200)


def test_mpe2_envs_with_discrete_and_continuous_actions():
    for env in (
        simple_tag_v3.parallel_env(max_cycles=10),
        simple_spread_v3.parallel_env(max_cycles=10, continuous_actions=True),
    ):
        wrapped = RewardShapingWrapper(env, CFG, seed=0)  # max_steps from max_cycles
        assert wrapped.max_steps == 10
        wrapped.reset(seed=0)
        steps = 0
        while wrapped.agents:
            actions = {a: wrapped.action_space(a).sample() for a in wrapped.agents}
            _, utilities, _, _, infos = wrapped.step(actions)
            assert set(utilities) == set(actions)
            assert all(np.isfinite(u) for u in utilities.values())
            steps += 1
        assert steps == 10
        n = len(wrapped.possible_agents)
        assert all(infos[a]["interests"].shape == (n,) for a in infos)


class TwoAgents(ParallelEnv[str, np.ndarray, np.ndarray]):
    """``a`` plays 6 steps, ``b`` terminates after 2; rewards 1 (a) and 2 (b)."""

    metadata = {"name": "two_agents_v0"}  # noqa: RUF012

    def __init__(self, obs_space: Any = None, act_space: Any = None) -> None:
        self.possible_agents = ["a", "b"]
        self.agents: list[str] = []
        self._obs_space = obs_space or Box(-1.0, 1.0, (2,), np.float32)
        self._act_space = act_space or Discrete(3)
        self.max_cycles = 6

    def observation_space(self, agent: str) -> Any:
        return self._obs_space

    def action_space(self, agent: str) -> Any:
        return self._act_space

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        self.agents, self.t = ["a", "b"], 0
        return {a: np.zeros(2, np.float32) for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]) -> Any:
        self.t += 1
        names = list(self.agents)
        obs = {a: np.full(2, 0.1 * self.t, np.float32) for a in names}
        rewards = {a: 1.0 if a == "a" else 2.0 for a in names}
        term = {a: (a == "b" and self.t == 2) or self.t == 6 for a in names}
        self.agents = [a for a in names if not term[a]]
        return obs, rewards, term, dict.fromkeys(names, False), {a: {} for a in names}


def test_an_agent_that_left_is_no_longer_shaped_and_its_reward_arrives_masked():
    env = RewardShapingWrapper(TwoAgents(), CFG, seed=0)
    env.reset(seed=0)
    for t in range(6):
        actions = {a: t % 3 for a in env.agents}
        _, utilities, *_ = env.step(actions)
        assert set(utilities) == set(actions)
        _, mask = env.exchange.receive()  # what the next step will learn from
        assert bool(mask[0, :, 1].all()) == (t < 2)  # b's reward, sent only while b acted
        assert bool(mask[0, :, 0].all())
    assert not env.agents


class BothStay(TwoAgents):
    """TwoAgents in which ``b`` stays for all 6 steps (and may skip one: actions are ignored)."""

    def step(self, actions: dict[str, Any]) -> Any:
        obs, rewards, term, trunc, infos = super().step(actions)
        term = dict.fromkeys(term, self.t == 6)
        self.agents = [] if self.t == 6 else ["a", "b"]
        return obs, rewards, term, trunc, infos


def test_an_agent_that_skipped_a_step_learns_nothing_at_its_next():
    """Its predictor's last input is then x_{t-2}: r~_{t-1} must not be learned there."""
    env = RewardShapingWrapper(BothStay(), CFG, seed=0)
    masks: dict[str, list[torch.Tensor]] = {"a": [], "b": []}
    for agent, shaper in env.shapers.items():
        shape = shaper.shape

        def spy(x, r_prev, mask, *, _shape=shape, _agent=agent, **kw):
            masks[_agent].append(mask.clone())
            return _shape(x, r_prev, mask, **kw)

        shaper.shape = spy  # type: ignore[method-assign]
    env.reset(seed=0)
    returned = [
        env.step(actions)[1]
        for actions in ({"a": 0, "b": 0}, {"a": 0}, {"a": 0, "b": 0}, {"a": 0, "b": 0})
    ]
    a, b = masks["a"], masks["b"]
    assert len(a) == 4 and len(b) == 3
    assert bool(a[1].any()) and bool(a[2].any())  # a learns the others' rewards throughout
    assert bool(a[2][0, 0, 0]) and not bool(a[2][0, 0, 1])  # b sent nothing at its skip
    assert not bool(b[1].any())  # b's step after the skip learns nothing
    assert bool(b[2][0, 0, 0])  # and the one after learns again (a's reward, sent)
    assert returned[1]["b"] == 2.0  # the agent that did not act gets its environment reward


@pytest.mark.parametrize(
    ("obs_space", "act_space", "match"),
    [
        (Dict({"x": Box(-1.0, 1.0, (2,))}), None, "observation space must be a gymnasium Box"),
        (None, MultiDiscrete([2, 2]), "action space must be a gymnasium Box or Discrete"),
    ],
)
def test_unsupported_spaces_are_refused(obs_space, act_space, match):
    with pytest.raises(ValueError, match=match):
        RewardShapingWrapper(TwoAgents(obs_space, act_space), CFG)


class Endless(TwoAgents):
    """TwoAgents without ``max_cycles``; its rewards are NaN from the second step on."""

    def __init__(self) -> None:
        super().__init__()
        del self.max_cycles

    def step(self, actions: dict[str, Any]) -> Any:
        obs, rewards, term, trunc, infos = super().step(actions)
        if self.t >= 2:
            rewards["b"] = float("nan")
        return obs, rewards, term, trunc, infos


def test_max_steps_defaults_to_the_envs_max_cycles():
    assert RewardShapingWrapper(ball_v0(max_steps=7), CFG).max_steps == 7
    assert RewardShapingWrapper(TwoAgents(), CFG).max_steps == 6


def test_a_step_after_the_episode_ended_asks_for_reset():
    env = RewardShapingWrapper(TwoAgents(), CFG)
    env.reset()
    for _ in range(6):
        env.step(dict.fromkeys(env.agents, 0))
    assert not env.agents
    with pytest.raises(RuntimeError, match=r"the episode has ended .*call reset\(\)"):
        env.step({})


def test_a_non_finite_env_reward_names_the_agent_and_needs_a_reset():
    env = RewardShapingWrapper(Endless(), CFG, max_steps=6)
    env.reset()
    env.step({"a": 0, "b": 0})
    with pytest.raises(ValueError, match=r"non-finite rewards \{'b': nan\} at step 1"):
        env.step({"a": 0, "b": 0})
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
        env.step({"a": 0})
    env.reset()
    env.step({"a": 0, "b": 0})  # a new episode runs


def test_bad_arguments_and_actions_are_refused():
    with pytest.raises(ValueError, match="max_steps is needed"):
        RewardShapingWrapper(Endless(), CFG)
    with pytest.raises(ValueError, match="max_steps must be an int >= 1"):
        RewardShapingWrapper(ball_v0(), CFG, max_steps=0)
    with pytest.raises(ValueError, match=r"input_scale names agents \['c'\]"):
        RewardShapingWrapper(TwoAgents(), CFG, input_scale={"c": 1.0})
    with pytest.raises(ValueError, match=r"input_scale\['a'\] must be a finite scalar or 5"):
        RewardShapingWrapper(TwoAgents(), CFG, input_scale={"a": np.ones(3)})
    with pytest.raises(ValueError, match=r"noise=-1.0 is out of range"):
        RewardShapingWrapper(TwoAgents(), CFG, comm=CommConfig(noise=-1.0))
    for seed in (-1, 1.5, True, 2**64):
        with pytest.raises(ValueError, match=r"seed must be an int in \[0, 2\*\*64\)"):
            RewardShapingWrapper(TwoAgents(), CFG, seed=seed)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="config must be a ShaperConfig or None, got dict"):
        RewardShapingWrapper(TwoAgents(), {"lr": 1})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="comm must be a CommConfig or None, got float"):
        RewardShapingWrapper(TwoAgents(), CFG, comm=0.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="env must be a PettingZoo ParallelEnv, got object"):
        RewardShapingWrapper(object())  # type: ignore[arg-type]
    env = RewardShapingWrapper(TwoAgents(), CFG)
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
        env.step({"a": 0, "b": 0})
    env.reset()
    with pytest.raises(ValueError, match=r"actions\['a'\]=3 lies outside the Discrete space"):
        env.step({"a": 3, "b": 0})
    with pytest.raises(ValueError, match=r"actions for agents \['z'\]"):
        env.step({"a": 0, "b": 0, "z": 0})


@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan])
def test_a_non_finite_box_action_is_refused_before_the_env_steps(bad):
    """MPE steps with whatever it is given; the wrapper refuses the action first (an infinity
    would otherwise pass as the bound it is clipped to)."""
    env = RewardShapingWrapper(
        simple_spread_v3.parallel_env(max_cycles=10, continuous_actions=True), CFG, seed=0
    )
    env.reset(seed=0)
    actions = {a: np.full(env.action_space(a).shape, 0.5, np.float32) for a in env.agents}
    before = env.unwrapped.steps
    with pytest.raises(ValueError, match=r"actions\['agent_1'\] is not finite"):
        env.step({**actions, "agent_1": np.full_like(actions["agent_1"], bad)})
    assert env.unwrapped.steps == before
    env.step(actions)  # the episode goes on


def test_wrappers_built_alike_without_a_seed_are_independent_and_one_seed_reproduces():
    a, b = RewardShapingWrapper(TwoAgents(), CFG), RewardShapingWrapper(TwoAgents(), CFG)
    c = RewardShapingWrapper(TwoAgents(), CFG, seed=a.seed)
    w_a, w_b, w_c = (w.shapers["a"].predictor.reservoir.w_rec for w in (a, b, c))
    assert a.seed != b.seed and not torch.equal(w_a, w_b)
    assert torch.equal(w_a, w_c)


def test_input_scale_replaces_the_scale_from_the_spaces():
    """``a``'s inputs: 2 observation entries (bounds 1) and a one-hot of 3 actions."""
    plain = RewardShapingWrapper(TwoAgents(), CFG, seed=0)
    scaled = RewardShapingWrapper(TwoAgents(), CFG, seed=0, input_scale={"a": 2.0})
    plain.reset(), scaled.reset()
    plain.step({"a": 1, "b": 2}), scaled.step({"a": 1, "b": 2})
    x_plain = plain._row("a", np.full(2, 0.1, np.float32), 1)
    x_scaled = scaled._row("a", np.full(2, 0.1, np.float32), 1)
    torch.testing.assert_close(x_scaled, 2 * x_plain)
    torch.testing.assert_close(x_plain[0, 0], torch.tensor([0.1, 0.1, 0.0, 1.0, 0.0]))


def test_an_episode_longer_than_max_steps_is_refused_before_the_env_steps():
    env = RewardShapingWrapper(TwoAgents(), CFG, max_steps=2)
    env.reset()
    env.step({"a": 0, "b": 0}), env.step({"a": 0, "b": 0})
    t = env.unwrapped.t
    with pytest.raises(ValueError, match="longer than max_steps=2"):
        env.step({"a": 0})
    assert env.unwrapped.t == t


def test_actions_of_agents_that_left_and_non_integer_discrete_actions_are_refused():
    env = RewardShapingWrapper(TwoAgents(), CFG)
    env.reset()
    env.step({"a": 0, "b": 0}), env.step({"a": 0, "b": 0})  # b terminates at its second step
    t, steps = env.unwrapped.t, env.shapers["b"].interests.t.clone()
    with pytest.raises(ValueError, match=r"actions for agents \['b'\] that are not in the episode"):
        env.step({"a": 0, "b": 1})
    assert env.unwrapped.t == t and torch.equal(env.shapers["b"].interests.t, steps)
    for bad in (1.7, np.float32(2.0), True):
        with pytest.raises(ValueError, match="must be an integer of the Discrete space"):
            env.step({"a": bad})
    env.step({"a": np.int64(2)})
