"""The shaping wrapper against an independent reference loop, step by step.

:class:`bumarl.envs.wrappers.RewardShapingWrapper` is compared with :class:`RefShapingLoop`
below, a plain loop around a second copy of the same environment that encodes and scales each
agent's input itself, drives one :class:`bumarl.shaping.shaper.RewardShaper` per agent and
passes the rewards through its own exchange, :class:`RefExchange` (the reference that
``tests/comm/test_exchange_reference.py`` checks against bumarl's exchange, shared from
``tests/_reference_exchange.py``). Both
play the same random actions for two episodes on ``ball_v0``, MPE2's ``simple_tag_v3``
(discrete actions), :class:`EarlyLeaveEnv` (an agent terminates early; observation bounds
finite, unbounded, half-bounded and ``[0, 0]``; Box and Discrete actions) and
:class:`StartEnv` (a ``Discrete`` space with ``start = -2``), without and with a noisy, lossy
channel, state-only, with ``input_scale`` and in float64. Each entry of a Box action lies
outside its bounds half the time (``EarlyLeaveEnv`` rewards agent ``a`` for its action as
given, so that the environment gets the unclipped action is checked too). Observations,
terminations, truncations, utilities, ``env_reward``, ``bonus``, ``interests`` and the
environment's own infos must be equal (exact equality, no tolerance). Besides: PettingZoo's
parallel API test on the wrapper; a bad action raises ``ValueError`` and leaves the
environment and the shapers as they were; a non-finite environment reward.

The reference was written from SPEC §1, Alg. 1 and the conventions documented in
:mod:`bumarl.envs.wrappers` and :mod:`bumarl.comm.exchange`:

* ``x = (flatten(obs), action)``, the action one-hot at index ``a - start`` (``Discrete``) or
  clipped to its space's bounds (``Box``; the environment gets it as given); each entry times
  ``1 / max(|low|, |high|)`` where both bounds are finite and not both 0, else 1 (one-hot
  entries 1); ``input_scale`` replaces the scale;
* the i-th of ``possible_agents`` has shaper seed ``derive_seed(seed, SHAPER_STREAM, i)`` and
  reward entry i;
  the exchange draws from ``TrialRNG(seed, 1, COMM_STREAM)`` for ``max_cycles`` steps;
* each step, every acting agent's utility comes from its shaper at ``x_t`` with the rewards
  ``r~_{t-1}`` received (zeros, all masked, at t = 0); the acting agents' rewards ``r_t`` are
  published, and an agent that has left sends nothing;
* the exchange as in its module: noise ``normal([T, G, N])`` first, then ``uniform`` for the
  drops, entry k for the rewards of step k, own rewards exact.

Where the docstrings are silent the reference assumes: the input is built in float64 and cast
to the shapers' dtype after scaling; an agent terminating at step t still publishes ``r_t``;
the shaper is called in its one-call form ``shape(x_t, r~_{t-1}, mask)`` at every step.

The comparison was shown to catch these deliberate mistakes in the reference: a wrong stream
for the exchange, an unsent last reward from a leaving agent, missing input scaling, shifted
shaper seeds (``derive_seed(seed, SHAPER_STREAM, i + 1)``), a swapped draw order in the
exchange (the uniform draws before the normal ones) and a Box action encoded unclipped.
"""

from __future__ import annotations

import copy
from typing import ClassVar

import numpy as np
import pytest
import torch
from gymnasium import spaces
from mpe2 import simple_tag_v3
from pettingzoo import ParallelEnv
from pettingzoo.test import parallel_api_test
from tests._reference_exchange import RefExchange

from bumarl.agents.reservoir import ReservoirConfig
from bumarl.comm.exchange import COMM_STREAM, CommConfig
from bumarl.envs import RewardShapingWrapper, ball_v0
from bumarl.envs.wrappers import SHAPER_STREAM
from bumarl.rng import TrialRNG, derive_seed
from bumarl.shaping import PredictorConfig
from bumarl.shaping.shaper import RewardShaper, ShaperConfig

pytestmark = pytest.mark.usefixtures("one_thread")

CFG = ShaperConfig(predictor=PredictorConfig(reservoir=ReservoirConfig(n_res=24)))


# ---------------------------------------------------------------- reference
def box_scale(space):
    lo = np.asarray(space.low, dtype=np.float64).ravel()
    hi = np.asarray(space.high, dtype=np.float64).ravel()
    ok = np.isfinite(lo) & np.isfinite(hi) & ~((lo == 0) & (hi == 0))
    m = np.maximum(np.abs(lo), np.abs(hi))
    return np.where(ok, 1.0 / np.where(ok, m, 1.0), 1.0)


def encode_action(space, a):
    if isinstance(space, spaces.Discrete):
        v = np.zeros(space.n)
        v[int(a) - int(space.start)] = 1.0
        return v
    lo = np.asarray(space.low, dtype=np.float64).ravel()
    hi = np.asarray(space.high, dtype=np.float64).ravel()
    return np.clip(np.asarray(a, dtype=np.float64).ravel(), lo, hi)


def action_scale(space):
    return np.ones(space.n) if isinstance(space, spaces.Discrete) else box_scale(space)


class RefShapingLoop:
    def __init__(
        self,
        env,
        config,
        noise=0.0,
        drop_prob=0.0,
        seed=0,
        max_steps=None,
        input_scale=None,
        dtype=torch.float32,
    ):
        self.env, self.cfg, self.dtype = env, config, dtype
        self.agents = list(env.possible_agents)
        N = len(self.agents)
        self.idx = {a: i for i, a in enumerate(self.agents)}
        if max_steps is None:
            max_steps = env.unwrapped.max_cycles
        self.scale, self.shapers = {}, {}
        for i, a in enumerate(self.agents):
            sc = box_scale(env.observation_space(a))
            if config.use_action:
                sc = np.concatenate([sc, action_scale(env.action_space(a))])
            if input_scale is not None and a in input_scale:
                sc = np.broadcast_to(np.asarray(input_scale[a], dtype=np.float64), sc.shape).copy()
            self.scale[a] = sc
            self.shapers[a] = RewardShaper(
                n_inputs=sc.size,
                self_index=[i],
                n_targets=N,
                batch_size=1,
                config=config,
                seed=derive_seed(seed, SHAPER_STREAM, i),
                dtype=dtype,
            )
        self.ex = RefExchange(
            1, list(range(N)), N, max_steps, noise, drop_prob, TrialRNG(seed, 1, COMM_STREAM)
        )

    def x(self, a, obs, act):
        parts = [np.asarray(obs, dtype=np.float64).ravel()]
        if self.cfg.use_action:
            parts.append(encode_action(self.env.action_space(a), act))
        v = np.concatenate(parts) * self.scale[a]
        return torch.as_tensor(v, dtype=self.dtype).reshape(1, 1, -1)

    def reset(self, seed=None, options=None):
        obs, infos = self.env.reset(seed=seed, options=options)
        for s in self.shapers.values():
            s.reset()
        self.ex.reset()
        self.obs = obs
        return obs, infos

    def step(self, actions):
        acting = list(self.env.agents)
        xs = {a: self.x(a, self.obs[a], actions[a]) for a in acting}
        obs, rew, term, trunc, infos = self.env.step(actions)
        r_prev, mask = self.ex.receive()  # r~_{t-1}, [1, N, N]
        util, infos = {}, {a: dict(v) for a, v in infos.items()}
        for a in acting:
            i = self.idx[a]
            out = self.shapers[a].shape(
                xs[a], r_prev[:, i : i + 1].to(self.dtype), mask[:, i : i + 1]
            )
            util[a] = float(out.utility[0, 0])
            infos.setdefault(a, {})
            infos[a]["env_reward"] = float(rew[a])
            infos[a]["bonus"] = float(out.bonus[0, 0])
            infos[a]["interests"] = out.zeta[0, 0].detach().cpu().numpy().copy()
        N = len(self.agents)
        r = torch.zeros(1, N, dtype=torch.float64)
        sent = torch.zeros(1, N, dtype=torch.bool)
        for a in acting:
            r[0, self.idx[a]] = float(rew[a])
            sent[0, self.idx[a]] = True
        self.ex.publish(r, sent)
        self.obs = obs
        return obs, util, term, trunc, infos


# ---------------------------------------------------------------- environments
class EarlyLeaveEnv(ParallelEnv):
    """Three agents; ``b`` terminates at step ``leave_at`` of every episode. The reward of ``a``
    depends on its Box action as given (not clipped)."""

    metadata: ClassVar[dict] = {"name": "early_leave_v0", "render_modes": []}

    def __init__(self, max_cycles=6, leave_at=2, nan_reward_at=None, render_mode=None):
        self.possible_agents = ["a", "b", "c"]
        self.max_cycles, self.leave_at, self.nan_reward_at = max_cycles, leave_at, nan_reward_at
        self.render_mode = None
        inf = np.inf
        self._obs_spaces = {
            # mixed bounds: finite, unbounded, half-bounded, [0, 0]
            "a": spaces.Box(
                np.array([-2.0, -inf, -inf, 0.0], np.float32),
                np.array([3.0, inf, 5.0, 0.0], np.float32),
                dtype=np.float32,
            ),
            "b": spaces.Box(-4.0, 0.5, shape=(2, 2), dtype=np.float32),
            "c": spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32),
        }
        self._act_spaces = {
            "a": spaces.Box(-1.0, 4.0, shape=(2,), dtype=np.float32),
            "b": spaces.Discrete(3),
            "c": spaces.Discrete(4),
        }
        self._rng = np.random.default_rng(0)

    def observation_space(self, agent):
        return self._obs_spaces[agent]

    def action_space(self, agent):
        return self._act_spaces[agent]

    def _obs(self):
        out = {}
        for a in self.agents:
            sp = self._obs_spaces[a]
            lo = np.where(np.isfinite(sp.low), sp.low, -3.0)
            hi = np.where(np.isfinite(sp.high), sp.high, 3.0)
            out[a] = self._rng.uniform(lo, hi).astype(np.float32)
        return out

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self.t = 0
        return self._obs(), {a: {"k": 0} for a in self.agents}

    def step(self, actions):
        acting = list(self.agents)
        self.t += 1
        rew = {}
        for a in acting:
            act = actions[a]
            base = float(np.sum(act)) if a == "a" else float(act)
            rew[a] = 0.3 * base + float(self._rng.normal())
        if self.nan_reward_at is not None and self.t == self.nan_reward_at:
            rew["a"] = float("nan")
        obs = self._obs()
        term = {a: (a == "b" and self.t == self.leave_at) for a in acting}
        trunc = {a: self.t >= self.max_cycles for a in acting}
        infos = {a: {"k": self.t} for a in acting}
        self.agents = [a for a in acting if not (term[a] or trunc[a])]
        return obs, rew, term, trunc, infos


class StartEnv(EarlyLeaveEnv):
    """Agent c acts in ``Discrete(4, start=-2)``."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self._act_spaces["c"] = spaces.Discrete(4, start=-2)

    def step(self, actions):
        actions = dict(actions)
        if "c" in actions:
            actions["c"] = actions["c"] + 2
        return super().step(actions)


def make_env(name):
    if name == "ball":
        return ball_v0(max_steps=10)
    if name == "tag":
        return simple_tag_v3.parallel_env(max_cycles=8, continuous_actions=False)
    if name == "early":
        return EarlyLeaveEnv(max_cycles=6, leave_at=2)
    if name == "start":
        return StartEnv()
    raise KeyError(name)


def random_action(space, rng):
    """Discrete: uniform. Box: uniform over the bounds widened by half their span each side, so
    that every entry lies outside the space half the time."""
    if isinstance(space, spaces.Discrete):
        return int(space.start + rng.integers(space.n))
    half = (space.high - space.low) / 2
    return rng.uniform(space.low - half, space.high + half).astype(space.dtype)


def out_of_bounds(space, action):
    return isinstance(space, spaces.Box) and not space.contains(action)


def compare(
    name, noise=0.0, drop=0.0, seed=3, cfg=CFG, episodes=2, input_scale=None, dtype=torch.float32
):
    """Steps both for ``episodes``; returns (steps, whether an agent left, out-of-bounds
    actions played)."""
    wenv, renv = make_env(name), make_env(name)
    comm = CommConfig(noise=noise, drop_prob=drop)
    w = RewardShapingWrapper(wenv, cfg, comm=comm, seed=seed, input_scale=input_scale, dtype=dtype)
    ref = RefShapingLoop(
        renv, cfg, noise=noise, drop_prob=drop, seed=seed, input_scale=input_scale, dtype=dtype
    )
    rng = np.random.default_rng(100 + seed)
    n_steps, left_seen, n_oob = 0, False, 0
    for ep in range(episodes):
        ow, _ = w.reset(seed=seed + ep)
        orf, _ = ref.reset(seed=seed + ep)
        assert ow.keys() == orf.keys()
        t = 0
        while ref.env.agents:
            assert list(w.agents) == list(ref.env.agents), (ep, t)
            if len(ref.env.agents) < len(ref.agents):
                left_seen = True
            acts = {a: random_action(ref.env.action_space(a), rng) for a in ref.env.agents}
            n_oob += sum(out_of_bounds(ref.env.action_space(a), v) for a, v in acts.items())
            ow, uw, tw, trw, iw = w.step(copy.deepcopy(acts))
            orf, ur, tr, trr, ir = ref.step(copy.deepcopy(acts))
            where = f"{name} ep {ep} t {t}"
            assert uw.keys() == ur.keys(), where
            for a in ur:
                np.testing.assert_array_equal(ow[a], orf[a], err_msg=where)
                assert tw[a] == tr[a] and trw[a] == trr[a], where
                assert iw[a]["env_reward"] == ir[a]["env_reward"], (where, a)
                assert uw[a] == ur[a], (where, a, uw[a], ur[a], uw[a] - ur[a])
                assert iw[a]["bonus"] == ir[a]["bonus"], (where, a, iw[a]["bonus"], ir[a]["bonus"])
                np.testing.assert_array_equal(
                    np.asarray(iw[a]["interests"]),
                    ir[a]["interests"],
                    err_msg=f"{where} {a} interests",
                )
                for k, v in ir[a].items():  # the env's own infos are kept
                    if k not in ("env_reward", "bonus", "interests"):
                        assert iw[a][k] == v, (where, a, k)
            t += 1
            n_steps += 1
    return n_steps, left_seen, n_oob


# ---------------------------------------------------------------- wrapper vs reference
@pytest.mark.parametrize("name", ["ball", "tag", "early"])
def test_wrapper_matches_reference(name):
    n, left, n_oob = compare(name)
    assert n > 4
    if name == "early":
        assert left
    if name != "tag":  # tag's actions are discrete
        assert n_oob > 0


@pytest.mark.parametrize("name", ["ball", "tag", "early"])
def test_wrapper_matches_reference_noisy_channel(name):
    compare(name, noise=0.4, drop=0.3, seed=5)


def test_wrapper_state_only_and_input_scale():
    compare("early", cfg=ShaperConfig(predictor=CFG.predictor, use_action=False), seed=1)
    compare("early", seed=2, input_scale={"a": 0.25, "c": np.array([1.0, 2.0, 0.5, 1, 1, 1, 1])})


def test_wrapper_float64_and_discrete_start():
    compare("early", seed=4, dtype=torch.float64, episodes=1)
    compare("start", seed=6, episodes=1)


def test_ball_out_of_bounds_action_steps_as_its_clipped_one():
    """ball_v0 executes an action clipped, and the shapers see it clipped: both runs agree."""
    A = RewardShapingWrapper(make_env("ball"), CFG, seed=2)
    B = RewardShapingWrapper(make_env("ball"), CFG, seed=2)
    A.reset(seed=1)
    B.reset(seed=1)
    rng = np.random.default_rng(7)
    while B.agents:
        acts = {a: random_action(B.action_space(a), rng) for a in B.agents}
        space = B.action_space(B.agents[0])
        clipped = {a: np.clip(v, space.low, space.high) for a, v in acts.items()}
        oa, ob = A.step(acts), B.step(clipped)
        assert oa[1] == ob[1]
        for a in ob[1]:
            np.testing.assert_array_equal(oa[0][a], ob[0][a])
            assert oa[4][a]["bonus"] == ob[4][a]["bonus"]


# ---------------------------------------------------------------- PettingZoo API
@pytest.mark.parametrize("name", ["ball", "tag", "early"])
def test_parallel_api(name):
    parallel_api_test(RewardShapingWrapper(make_env(name), CFG, seed=0), num_cycles=20)


# ---------------------------------------------------------------- bad input
def _sd_equal(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_sd_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_sd_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, torch.Tensor):
        return a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    return a == b


BAD = {
    "unknown agent": ("ball", lambda a: {**a, "zzz": np.zeros(2, np.float32)}),
    "missing agent": ("ball", lambda a: dict(list(a.items())[1:])),
    "box shape (3,)": ("ball", lambda a: {**a, "agent_1": np.zeros(3, np.float32)}),
    "box shape (1,2)": ("ball", lambda a: {**a, "agent_1": np.zeros((1, 2), np.float32)}),
    "box scalar": ("ball", lambda a: {**a, "agent_1": 0.5}),
    "box nan": ("ball", lambda a: {**a, "agent_3": np.array([np.nan, 0], np.float32)}),
    "box inf": ("ball", lambda a: {**a, "agent_3": np.array([np.inf, 0], np.float32)}),
    "box inf, early": ("early", lambda a: {**a, "a": np.full_like(a["a"], np.inf)}),
    "box str": ("ball", lambda a: {**a, "agent_3": "left"}),
    "discrete n": ("tag", lambda a: {**a, "agent_0": 5}),
    "discrete -1": ("tag", lambda a: {**a, "agent_0": -1}),
    "discrete 1.5": ("tag", lambda a: {**a, "agent_0": 1.5}),
    "discrete one-hot": ("tag", lambda a: {**a, "agent_0": np.eye(5)[2]}),
    "discrete bool": ("tag", lambda a: {**a, "agent_0": True}),
    "agent that left": ("early", lambda a: {**a, "b": 1}),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_action_leaves_everything_as_it_was(case):
    name, mutate = BAD[case]
    at = 3 if name == "early" else 2
    A = RewardShapingWrapper(make_env(name), CFG, seed=1)
    B = RewardShapingWrapper(make_env(name), CFG, seed=1)
    A.reset(seed=0)
    B.reset(seed=0)
    rng = np.random.default_rng(0)
    for t in range(6):
        if not B.agents:
            break
        acts = {a: random_action(B.action_space(a), rng) for a in B.agents}
        if t == at:
            before = {a: copy.deepcopy(s.state_dict()) for a, s in A.shapers.items()}
            with pytest.raises(ValueError):
                A.step(mutate(copy.deepcopy(acts)))
            assert all(_sd_equal(before[a], A.shapers[a].state_dict()) for a in before)
            assert list(A.agents) == list(B.agents)
        oa, ob = A.step(copy.deepcopy(acts)), B.step(copy.deepcopy(acts))
        for k in range(4):
            assert oa[k].keys() == ob[k].keys()
        for a in ob[1]:
            np.testing.assert_array_equal(oa[0][a], ob[0][a])
            assert oa[1][a] == ob[1][a] and oa[4][a]["bonus"] == ob[4][a]["bonus"]


def test_non_finite_env_reward():
    """Beyond the docstrings: a non-finite reward raises ValueError after the env has stepped,
    the shapers are untouched, step() then demands reset(), and after it both agree again."""
    env = EarlyLeaveEnv(nan_reward_at=3)
    w = RewardShapingWrapper(env, CFG, seed=1)
    ref = RefShapingLoop(EarlyLeaveEnv(nan_reward_at=3), CFG, seed=1)
    w.reset(seed=0)
    ref.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(2):
        acts = {a: random_action(ref.env.action_space(a), rng) for a in ref.env.agents}
        w.step(copy.deepcopy(acts))
        ref.step(copy.deepcopy(acts))
    acts = {a: random_action(ref.env.action_space(a), rng) for a in ref.env.agents}
    before = {a: copy.deepcopy(s.state_dict()) for a, s in w.shapers.items()}
    with pytest.raises(ValueError):
        w.step(copy.deepcopy(acts))
    ref.env.step(copy.deepcopy(acts))  # the env did step; the shapers did not
    assert all(_sd_equal(before[a], w.shapers[a].state_dict()) for a in before)
    with pytest.raises(RuntimeError):
        w.step({a: random_action(w.action_space(a), rng) for a in w.agents})
    env.nan_reward_at = ref.env.nan_reward_at = None
    w.reset(seed=9)
    ref.reset(seed=9)
    while ref.env.agents:
        acts = {a: random_action(ref.env.action_space(a), rng) for a in ref.env.agents}
        uw, ur = w.step(copy.deepcopy(acts))[1], ref.step(copy.deepcopy(acts))[1]
        assert uw == ur
