"""Checks of the actor-critic with true online TD(lambda) (bumarl.agents.actor_critic, SPEC §3).

The critic's update is compared with a 3-step example worked out by hand from the published
equations (van Seijen et al. 2016, Algorithm 1), with a plain-float loop over rows, and with
the online lambda-return algorithm whose weights true online TD(lambda) reproduces exactly
(the paper's defining property). The actor's closed-form score is compared with autograd, the
learner's wiring with an autograd reference over a short episode, and the policy-gradient sign
on one-state bandits. A batch of B trials must equal B single runs stacked, and a state_dict
round trip must continue identically.
"""

from __future__ import annotations

import math
import random

import pytest
import torch

from bumarl.agents.actor_critic import (
    ActorCritic,
    ActorCriticConfig,
    gaussian_policy,
    log_prob_grad,
    true_online_td_update,
)
from bumarl.agents.base import Learner
from bumarl.agents.reservoir import ReservoirConfig
from bumarl.config import ConfigError
from bumarl.rng import TrialRNG

F64 = torch.float64
SEED, STREAM = 7, 3
SMALL = ActorCriticConfig(reservoir=ReservoirConfig(n_res=24))


def t64(x: object) -> torch.Tensor:
    return torch.tensor(x, dtype=F64)


def make(
    batch_size: int = 2,
    n_groups: int = 3,
    obs_dim: int = 4,
    act_dim: int = 2,
    config: ActorCriticConfig = SMALL,
    trial_offset: int = 0,
    **kwargs: object,
) -> ActorCritic:
    rng = TrialRNG(SEED, batch_size, STREAM, trial_offset=trial_offset)
    return ActorCritic(
        obs_dim, act_dim, n_groups, batch_size, config, seed=1, rng=rng, dtype=F64, **kwargs
    )


# --------------------------------------------------------------------------------------------
# (a) true online TD(lambda): a hand-worked example and plain-float references
# --------------------------------------------------------------------------------------------


def test_true_online_td_three_steps_by_hand() -> None:
    # alpha = gamma = lam = 0.5, so gamma lam = 0.25, alpha gamma lam = 0.125, and every number
    # below is a short binary fraction (exact in float64).
    phis = [[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [0.0, 0.0]]
    rewards = [1.0, 0.0, 2.0]
    not_terminal = [1.0, 1.0, 0.0]  # the third transition ends the episode
    # Step 1: V = 0, V' = 0, delta = 1; e = phi_0 = [1, 0]; w = 0.5 * 1 * e = [0.5, 0].
    # Step 2: V = w.[0,1] = 0, V' = w.[1,1] = 0.5, delta = 0 + 0.5 * 0.5 - 0 = 0.25;
    #   e.phi = 0, e = 0.25 [1, 0] + [0, 1] = [0.25, 1]; V - V_old = 0;
    #   w = [0.5, 0] + 0.5 * 0.25 * [0.25, 1] = [0.53125, 0.125]; V_old = 0.5.
    # Step 3: V = 0.65625, V' = 0 (terminal), delta = 2 - 0.65625 = 1.34375; e.phi = 1.25,
    #   e = 0.25 [0.25, 1] + [1, 1] - 0.125 * 1.25 [1, 1] = [0.90625, 1.09375];
    #   V - V_old = 0.15625; w += 0.5 (1.34375 + 0.15625) e - 0.5 * 0.15625 [1, 1]
    #   = [0.53125 + 0.6796875 - 0.078125, 0.125 + 0.8203125 - 0.078125].
    expected = [
        ([0.5, 0.0], [1.0, 0.0], 0.0, 1.0),
        ([0.53125, 0.125], [0.25, 1.0], 0.5, 0.25),
        ([1.1328125, 0.8671875], [0.90625, 1.09375], 0.0, 1.34375),
    ]
    w, e, v_old = torch.zeros(1, 2, dtype=F64), torch.zeros(1, 2, dtype=F64), t64([0.0])
    for t, (w_x, e_x, v_old_x, delta_x) in enumerate(expected):
        w, e, v_old, delta, _ = true_online_td_update(
            w,
            e,
            v_old,
            t64([phis[t]]),
            t64([phis[t + 1]]),
            t64([rewards[t]]),
            gamma=0.5,
            lam=0.5,
            alpha=0.5,
            not_terminal=t64([not_terminal[t]]),
        )
        assert w.tolist() == [w_x] and e.tolist() == [e_x]
        assert v_old.tolist() == [v_old_x] and delta.tolist() == [delta_x]


def _dot(a: list[float], b: list[float]) -> float:
    return sum(x * y for x, y in zip(a, b, strict=True))


def _reference_row(
    phis: list[list[float]],
    rewards: list[float],
    not_terminal: list[bool],
    gamma: float,
    lam: float,
    alpha: float,
    w: list[float],
) -> tuple[list[float], list[float], float]:
    """True online TD(lambda) for one row in plain floats, straight from Algorithm 1."""
    e = [0.0] * len(w)
    v_old = 0.0
    for t, r in enumerate(rewards):
        phi, phi_next = phis[t], phis[t + 1]
        v = _dot(w, phi)
        v_next = _dot(w, phi_next) if not_terminal[t] else 0.0
        delta = r + gamma * v_next - v
        e_phi = _dot(e, phi)
        e = [
            gamma * lam * ei + pi - alpha * gamma * lam * e_phi * pi
            for ei, pi in zip(e, phi, strict=True)
        ]
        w = [
            wi + alpha * (delta + v - v_old) * ei - alpha * (v - v_old) * pi
            for wi, ei, pi in zip(w, e, phi, strict=True)
        ]
        v_old = v_next
    return w, e, v_old


def test_true_online_td_matches_plain_loop_over_rows() -> None:
    rng = random.Random(3)
    rows, n_feat, steps = 6, 5, 20
    gamma, lam, alpha = 0.95, 0.8, 0.05
    phis = [
        [[rng.uniform(-1, 1) for _ in range(n_feat)] for _ in range(steps + 1)] for _ in range(rows)
    ]
    rewards = [[rng.gauss(0, 1) for _ in range(steps)] for _ in range(rows)]
    not_term = [[rng.random() > 0.2 for _ in range(steps)] for _ in range(rows)]
    w0 = [[rng.gauss(0, 0.5) for _ in range(n_feat)] for _ in range(rows)]

    w, e, v_old = t64(w0), torch.zeros(rows, n_feat, dtype=F64), torch.zeros(rows, dtype=F64)
    phi_t = t64(phis)
    for t in range(steps):
        w, e, v_old, _, _ = true_online_td_update(
            w,
            e,
            v_old,
            phi_t[:, t],
            phi_t[:, t + 1],
            t64([r[t] for r in rewards]),
            gamma,
            lam,
            alpha,
            torch.tensor([n[t] for n in not_term]),
        )
    for i in range(rows):
        w_ref, e_ref, v_old_ref = _reference_row(
            phis[i], rewards[i], not_term[i], gamma, lam, alpha, w0[i]
        )
        torch.testing.assert_close(w[i], t64(w_ref), rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(e[i], t64(e_ref), rtol=1e-12, atol=1e-12)
        assert v_old[i].item() == pytest.approx(v_old_ref, rel=1e-12, abs=1e-12)


def _online_lambda_return(
    phis: list[list[float]],
    rewards: list[float],
    terminal: bool,
    gamma: float,
    lam: float,
    alpha: float,
    w_init: list[float],
) -> list[float]:
    """The online lambda-return algorithm (van Seijen et al. 2016, §3), in plain floats.

    For every horizon h, the weights are recomputed from ``w_init`` with the interim
    lambda-returns ``G^{lambda|h}_k`` that bootstrap with the diagonal weights ``W[j-1]``.
    """
    n_steps = len(rewards)
    diag = [w_init]

    def value(j: int) -> float:  # V(s_j) with the weights of horizon j - 1
        if terminal and j == n_steps:
            return 0.0
        return _dot(diag[j - 1], phis[j])

    def n_step(k: int, n: int) -> float:
        ret = sum(gamma**i * rewards[k + i] for i in range(n))
        return ret + gamma**n * value(k + n)

    for h in range(1, n_steps + 1):
        u = list(w_init)
        for k in range(h):
            g = (1 - lam) * sum(lam ** (n - 1) * n_step(k, n) for n in range(1, h - k))
            g += lam ** (h - k - 1) * n_step(k, h - k)
            err = g - _dot(u, phis[k])
            u = [ui + alpha * err * pi for ui, pi in zip(u, phis[k], strict=True)]
        diag.append(u)
    return diag[-1]


@pytest.mark.parametrize(("lam", "terminal"), [(0.7, True), (1.0, True), (0.9, False)])
def test_true_online_td_equals_online_lambda_return(lam: float, terminal: bool) -> None:
    rng = random.Random(11)
    steps, n_feat, gamma, alpha = 8, 3, 0.9, 0.1
    phis = [[rng.uniform(-1, 1) for _ in range(n_feat)] for _ in range(steps + 1)]
    rewards = [rng.gauss(0, 1) for _ in range(steps)]
    w_init = [rng.gauss(0, 1) for _ in range(n_feat)]
    w, e, v_old = t64([w_init]), torch.zeros(1, n_feat, dtype=F64), t64([0.0])
    for t in range(steps):
        nt = not (terminal and t == steps - 1)
        w, e, v_old, _, _ = true_online_td_update(
            w,
            e,
            v_old,
            t64([phis[t]]),
            t64([phis[t + 1]]),
            t64([rewards[t]]),
            gamma,
            lam,
            alpha,
            torch.tensor([nt]),
        )
    expected = _online_lambda_return(phis, rewards, terminal, gamma, lam, alpha, w_init)
    torch.testing.assert_close(w[0], t64(expected), rtol=1e-11, atol=1e-12)


# --------------------------------------------------------------------------------------------
# the actor: closed-form score against autograd, and the learner's wiring
# --------------------------------------------------------------------------------------------


def test_log_prob_grad_matches_autograd() -> None:
    g = torch.Generator().manual_seed(0)
    c, lo, hi = 5.0, math.log(0.05), math.log(5.0)
    z = torch.randn(50, 6, generator=g, dtype=F64) * 2
    z[:5, 3:] = -4.0  # below the scale bound: the clip's gradient is 0
    z[5:10, 3:] = 2.5  # above it
    eps = torch.randn(50, 3, generator=g, dtype=F64)
    pol = gaussian_policy(z, c, lo, hi)
    a = (pol.mean + pol.scale * eps).detach()  # the action taken, fixed

    zg = z.clone().requires_grad_(True)
    mean = c * torch.tanh(zg[:, :3])
    scale = zg[:, 3:].clamp(lo, hi).exp()
    logp = torch.distributions.Normal(mean, scale).log_prob(a).sum()
    (expected,) = torch.autograd.grad(logp, zg)
    torch.testing.assert_close(log_prob_grad(pol, eps), expected, rtol=1e-12, atol=1e-12)
    assert bool((log_prob_grad(pol, eps)[:10, 3:] == 0).all())


def toy_step(obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A deterministic toy world: actions push the observation, the reward prefers the origin."""
    mix = torch.arange(action.shape[-1] * obs.shape[-1], dtype=obs.dtype).reshape(
        action.shape[-1], obs.shape[-1]
    )
    nxt = 0.9 * obs + 0.1 * torch.tanh(action @ torch.cos(mix))
    return nxt, -(nxt**2).sum(-1) + 0.1 * action.sum(-1)


def test_learner_matches_autograd_reference() -> None:
    """Critic from the pure update, actor from autograd scores: the learner's bookkeeping."""
    cfg = ActorCriticConfig(reservoir=ReservoirConfig(n_res=12), lr_actor=0.05, lr_critic=0.01)
    ac = make(batch_size=2, n_groups=2, obs_dim=3, act_dim=2, config=cfg, max_steps=6)
    obs = torch.randn(2, 2, 3, generator=torch.Generator().manual_seed(5), dtype=F64)
    ac.reset(obs)
    s0 = ac.state_dict()
    theta, e_theta = s0["actor_theta"], torch.zeros_like(s0["actor_theta"])
    w, e, v_old = s0["critic_w"], s0["critic_trace"], s0["v_old"]
    gl = cfg.gamma * cfg.lam
    lo, hi = math.log(cfg.min_scale * 5.0), math.log(cfg.max_scale * 5.0)
    for t in range(6):
        phi, eps = ac.state_dict()["features"], ac.state_dict()["noise"][t]
        a = ac.act()
        theta_g = theta.clone().requires_grad_(True)
        z = torch.einsum("rf,rkf->rk", phi, theta_g)
        dist = torch.distributions.Normal(5.0 * torch.tanh(z[:, :2]), z[:, 2:].clamp(lo, hi).exp())
        x = (dist.mean + dist.stddev * eps).detach()
        torch.testing.assert_close(a.reshape(-1, 2), x.clamp(-5, 5))
        (score,) = torch.autograd.grad(dist.log_prob(x).sum(), theta_g)
        obs, reward = toy_step(obs, a)
        terminated = torch.tensor([False, t == 5])  # trial 1 terminates, trial 0 is truncated
        out = ac.update(reward, obs, terminated, torch.ones(2, dtype=torch.bool))
        phi_next = ac.state_dict()["features"]
        w, e, v_old, delta, _ = true_online_td_update(
            w,
            e,
            v_old,
            phi,
            phi_next,
            reward.reshape(-1),
            cfg.gamma,
            cfg.lam,
            cfg.lr_critic,
            (~terminated).repeat_interleave(2),
        )
        e_theta = gl * e_theta + score
        theta = theta + cfg.lr_actor * delta[:, None, None] * e_theta
        torch.testing.assert_close(out["td_error"].reshape(-1), delta)
    s = ac.state_dict()
    torch.testing.assert_close(s["critic_w"], w, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(s["actor_trace"], e_theta, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(s["actor_theta"], theta, rtol=1e-12, atol=1e-14)
    assert float((s["actor_theta"] - s0["actor_theta"]).abs().max()) > 1e-3  # it did learn


def test_normalized_features_are_the_raw_state_scaled_and_a_bias_of_one() -> None:
    """``normalize_features`` scales the reservoir state by 1/sqrt(n_res), as the predictor
    does, and leaves the bias feature 1; the readouts then learn on those features."""
    n_res = 16
    raw_cfg = ActorCriticConfig(reservoir=ReservoirConfig(n_res=n_res))
    scaled_cfg = ActorCriticConfig(reservoir=ReservoirConfig(n_res=n_res), normalize_features=True)
    raw, scaled = make(config=raw_cfg), make(config=scaled_cfg)
    obs = torch.randn(2, 3, 4, generator=torch.Generator().manual_seed(2), dtype=F64)
    for ac in (raw, scaled):
        ac.reset(obs)
    phi_raw, phi = raw.state_dict()["features"], scaled.state_dict()["features"]
    assert float(phi_raw[:, :-1].abs().max()) > 0.1  # a state worth scaling
    torch.testing.assert_close(phi[:, :-1], phi_raw[:, :-1] / 4.0, rtol=1e-15, atol=0.0)
    assert bool((phi[:, -1] == 1.0).all())
    # The critic learns on the scaled features: its first step from w = 0, alpha delta phi
    # (delta = r, both values 0), is the raw learner's scaled alike, with the same bias weight.
    reward = torch.ones(2, 3, dtype=F64)
    for ac in (raw, scaled):
        ac.update(reward, obs, torch.zeros(2, dtype=torch.bool), torch.ones(2, dtype=torch.bool))
    w_raw, w = raw.state_dict()["critic_w"], scaled.state_dict()["critic_w"]
    torch.testing.assert_close(w[:, :-1], w_raw[:, :-1] / 4.0, rtol=1e-15, atol=0.0)
    torch.testing.assert_close(w[:, -1], w_raw[:, -1], rtol=0.0, atol=0.0)
    assert float(w[:, -1].abs().min()) > 0.0


# --------------------------------------------------------------------------------------------
# (c) policy-gradient sign on one-state bandits
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("what", ["mean", "scale"])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_policy_gradient_sign_on_one_state_bandit(what: str, sign: float) -> None:
    """Reward above the mean (or far from it): the mean (or the scale) moves with the reward.

    Every episode is one terminal step from the same observation, so the reservoir features
    are the same each time: a one-state bandit. The rewards are centred on the policy so that
    the critic's value stays near 0 and the TD error is the centred reward itself.
    """
    b = 16
    # Scales up to c / 2 only: the returned action is clipped to +-c, and a clipped sample of a
    # scale near c lands closer to the mean than the scale, which would flip the scale reward.
    cfg = ActorCriticConfig(reservoir=ReservoirConfig(n_res=16), lr_actor=0.01, max_scale=0.5)
    ac = make(batch_size=b, n_groups=1, obs_dim=2, act_dim=1, config=cfg, max_steps=1)
    obs = torch.ones(b, 1, 2, dtype=F64)
    done = torch.ones(b, dtype=torch.bool)
    start: torch.Tensor | None = None
    for episode in range(30):
        ac.reset(obs)
        pol = ac.policy()
        if start is None:
            start = getattr(pol, what).clone()
        a = ac.act()
        if what == "mean":
            reward = sign * (a - pol.mean)
        else:
            reward = sign * ((a - pol.mean) ** 2 - pol.scale**2)
        ac.update(reward[..., 0], obs, done, done)
        if episode == 0:  # with V = 0 the first step's direction is certain for every trial
            ac.reset(obs)
            moved = getattr(ac.policy(), what) - start
            assert bool((sign * moved > 0).all()), moved
    ac.reset(obs)
    assert start is not None
    moved = getattr(ac.policy(), what) - start
    assert bool((sign * moved > 0).all()), moved
    # the mean stays at 0 when the scale is trained, and vice versa, only up to noise
    assert float((sign * moved).mean()) > 0.05


# --------------------------------------------------------------------------------------------
# (d) a batch of B equals B single runs; (e) state_dict round trip
# --------------------------------------------------------------------------------------------

LENGTHS = [6, 3, 6, 5, 1]  # steps of each trial's episode; max_steps = 6 (so 0 and 2 truncate)
MAX_STEPS = 6


def _initial_obs(trial: int, episode: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(100 * episode + trial)
    return torch.randn(3, 4, generator=g, dtype=F64)


def _run(ac: ActorCritic, trials: list[int], episodes: int = 2) -> list[dict[str, torch.Tensor]]:
    """Play ``episodes`` toy episodes; the trials of a batch end at their own LENGTHS."""
    lengths = [LENGTHS[b] for b in trials]
    log = []
    for episode in range(episodes):
        obs = torch.stack([_initial_obs(b, episode) for b in trials])
        ac.reset(obs)
        for t in range(max(lengths)):
            active = torch.tensor([t < n for n in lengths])
            terminated = torch.tensor([t == n - 1 and n < MAX_STEPS for n in lengths])
            a = ac.act()
            obs, reward = toy_step(obs, a)
            out = ac.update(reward, obs, terminated, active)
            log.append({"action": a, "active": active, **out})
        log.append({"policy_scale": ac.policy_scale(), **ac.state_dict()})
    return log


def _rows(x: torch.Tensor, b: int, n_groups: int = 3) -> torch.Tensor:
    """Trial b's slice of a ``[B, ...]`` or ``[B * G, ...]`` (or ``[T, B * G, ...]``) tensor."""
    return x[b * n_groups : (b + 1) * n_groups]


def test_batch_equals_single_runs_stacked() -> None:
    trials = list(range(len(LENGTHS)))
    cfg = ActorCriticConfig(reservoir=ReservoirConfig(n_res=24), lr_actor=0.02)
    batch = _run(make(len(trials), config=cfg, max_steps=MAX_STEPS), trials)
    close = {"rtol": 1e-12, "atol": 1e-12}
    for b in trials:
        single = _run(make(1, config=cfg, max_steps=MAX_STEPS, trial_offset=b), [b])
        # Walk the batch log, keeping the steps where trial b was active.
        mine = [rec for rec in batch if "active" not in rec or bool(rec["active"][b])]
        assert len(mine) == len(single)
        for rec, ref in zip(mine, single, strict=True):
            if "action" in rec:
                for k in ("action", "td_error", "value"):
                    torch.testing.assert_close(rec[k][b : b + 1], ref[k], **close)
                continue
            torch.testing.assert_close(rec["policy_scale"][b : b + 1], ref["policy_scale"], **close)
            for k in ("critic_w", "critic_trace", "v_old", "actor_theta", "actor_trace"):
                torch.testing.assert_close(_rows(rec[k], b), ref[k], **close)
            torch.testing.assert_close(rec["noise"][:, 3 * b : 3 * b + 3], ref["noise"], **close)


def test_state_dict_round_trip_continues_identically() -> None:
    ac = make(3, max_steps=MAX_STEPS)
    obs = torch.stack([_initial_obs(b, 0) for b in range(3)])
    alive = torch.ones(3, dtype=torch.bool)
    ac.reset(obs)
    for _ in range(2):
        obs, reward = toy_step(obs, ac.act())
        ac.update(reward, obs, ~alive, alive)
    saved = ac.state_dict()

    def finish(learner: ActorCritic, obs: torch.Tensor) -> list[torch.Tensor]:
        """The rest of this episode, then a new one (whose noise comes from the saved RNG)."""
        out = []
        for _ in range(MAX_STEPS - 2):
            a = learner.act()
            obs, reward = toy_step(obs, a)
            learner.update(reward, obs, ~alive, alive)
            out += [a, learner.policy_scale()]
        learner.reset(obs)
        return [*out, learner.act()]

    expected = finish(ac, obs)
    other = make(3, max_steps=MAX_STEPS)
    other.rng = TrialRNG(SEED + 1, 3, STREAM)  # a different stream, overwritten by the load
    other.load_state_dict(saved)
    got = finish(other, obs)
    assert all(torch.equal(x, y) for x, y in zip(expected, got, strict=True))
    assert set(saved) == set(other.state_dict())


# --------------------------------------------------------------------------------------------
# (f) bad input: ValueError naming the argument; the Learner protocol
# --------------------------------------------------------------------------------------------


def test_is_a_learner() -> None:
    assert isinstance(make(), Learner)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"act_dim": 0}, "act_dim"),
        ({"batch_size": 0}, "batch_size"),
        ({"max_steps": 0}, "max_steps"),
        ({"action_scale": -1.0}, "action_scale"),
        ({"obs_scale": torch.ones(5)}, "obs_scale"),
        ({"obs_scale": torch.tensor([1.0, math.nan, 1.0, 1.0])}, "obs_scale"),
        ({"config": ActorCriticConfig(lam=1.5)}, "lam"),
        ({"config": ActorCriticConfig(init_scale=2.0)}, "init_scale"),
    ],
)
def test_bad_construction_names_the_argument(kwargs: dict[str, object], name: str) -> None:
    with pytest.raises(ValueError, match=name):
        make(**kwargs)


def test_config_error_is_a_value_error() -> None:
    with pytest.raises(ConfigError, match="lr_actor"):
        make(config=ActorCriticConfig(lr_actor=0.0))


def test_rng_of_the_wrong_size() -> None:
    with pytest.raises(ValueError, match="rng"):
        ActorCritic(4, 2, 3, 2, SMALL, seed=1, rng=TrialRNG(0, 3, STREAM))


def test_bad_step_inputs_name_the_argument() -> None:
    ac = make()  # B = 2, G = 3, obs_dim 4
    with pytest.raises(RuntimeError, match="reset"):
        ac.act()
    with pytest.raises(ValueError, match="obs"):
        ac.reset(torch.zeros(2, 3, 5, dtype=F64))
    ac.reset(torch.zeros(2, 3, 4, dtype=F64))
    ok = {
        "reward": torch.zeros(2, 3, dtype=F64),
        "next_obs": torch.zeros(2, 3, 4, dtype=F64),
        "terminated": torch.zeros(2, dtype=torch.bool),
        "active": torch.ones(2, dtype=torch.bool),
    }
    bad = [
        ("reward", torch.zeros(2, dtype=F64)),
        ("reward", torch.full((2, 3), math.inf, dtype=F64)),
        ("next_obs", torch.zeros(2, 3, 3, dtype=F64)),
        ("next_obs", torch.full((2, 3, 4), math.nan, dtype=F64)),
        ("terminated", torch.zeros(2)),
        ("active", torch.ones(3, dtype=torch.bool)),
        ("active", [True, True]),
    ]
    for name, value in bad:
        with pytest.raises(ValueError, match=name):
            ac.update(**{**ok, name: value})
    for _ in range(100):  # max_steps = 100 by default
        ac.act()
        ac.update(**ok)
    with pytest.raises(RuntimeError, match="max_steps"):
        ac.act()
