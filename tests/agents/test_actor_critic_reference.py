"""An independent reference of ActorCritic and true_online_td_update (SPEC §3).

Written from the paper and the module's documented conventions only (not from its code), in
float64 NumPy with a Python loop per trial and agent; both must agree to 1e-10 at every step.

Critic: true online TD(lambda) with dutch traces, van Seijen, Mahmood, Pilarski, Machado &
Sutton (JMLR 17(145), 2016), Algorithm 1 (also Sutton & Barto 2nd ed. §12.5):

    V = w.x ; V' = w.x'  (x' = 0, i.e. V' = 0, if S' terminal)
    delta = R + gamma V' - V
    z = gamma lam z + (1 - alpha gamma lam z.x) x          # z on the right: previous trace
    w = w + alpha (delta + V - V_old) z - alpha (V - V_old) x
    V_old = V' ;  z = 0, V_old = 0 at each episode start

Actor: diagonal Gaussian, conventions taken ONLY from actor_critic.py docstrings / config
descriptions (see CONVENTIONS below), written per trial, per agent, in float64 numpy with
Python loops.  Exploration noise is read from the documented ``state_dict()['noise']`` hook and
cross-checked against the noise recovered from the (unclipped) actions bumarl returns.

Each of these wrong variants of the reference fails the comparison at its first step that
matters: bootstrapping on a terminal step, e.x with the decayed trace, an accumulating trace,
V_old from the updated w, no actor trace, no trace reset at episode start; ignoring the scale
clip's zero gradient fails in the "big_lr" and "clip" configurations.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bumarl.agents.actor_critic import ActorCritic, ActorCriticConfig, true_online_td_update
from bumarl.agents.reservoir import ReservoirConfig, draw_weights
from bumarl.rng import TrialRNG

TOL = 1e-10

# CONVENTIONS (source: actor_critic.py module docstring unless stated)
#  C1 phi = [h, 1], F = n_res + 1; reservoir driven by obs * obs_scale at reset and per step.
#  C2 reservoir h_t = (1-a) h_{t-1} + a tanh(W h_{t-1} + W_in u_t + b), h = 0 at reset
#     (reservoir.py module docstring; draw_weights returns W^T, W_in, b).
#  C3 theta [2 act_dim, F], z = theta phi, z = [z_mu, z_sigma] (GaussianPolicy / gaussian_policy).
#  C4 mean = c tanh(z_mu); log scale = clip(z_sigma, log(min_scale c), log(max_scale c)).
#  C5 a = mean + scale * eps; returned action clipped to +-c; score uses the unclipped sample.
#  C6 dlogpi/dz_mu = eps/scale * c (1 - tanh^2 z_mu); dlogpi/dz_sigma = eps^2 - 1 inside the
#     closed interval of the clip, 0 outside (gaussian_policy docstring: "1 on the closed
#     interval").
#  C7 e_theta = gamma lam e_theta + grad_theta log pi ; theta += lr_actor delta e_theta
#     (same lam for both traces: config 'lam'; no gamma^t factor "I" -- stated by the formula).
#  C8 init: w = 0, theta = 0 except log-scale bias = log(init_scale c).
#  C9 traces, V_old zeroed at reset (reset docstring: "zero the reservoirs and traces").
#  C10 terminal: V' = 0; truncation: bootstrap from next_obs (base.py); active=False rows unchanged.
#  C11 rows R = B*G in (trial, agent) order, r = b*G + g (module docstring "Layout").


# ----------------------------------------------------------------------------- reference
class RefAgent:
    """One (trial, agent) row: critic w, dutch trace e, V_old, actor theta and its trace."""

    def __init__(self, n_feat, act_dim, cfg: ActorCriticConfig, c):
        self.cfg, self.c, self.A = cfg, c, act_dim
        self.w = np.zeros(n_feat)
        self.e = np.zeros(n_feat)
        self.v_old = 0.0
        self.theta = np.zeros((2 * act_dim, n_feat))
        for i in range(act_dim):
            self.theta[act_dim + i, n_feat - 1] = math.log(cfg.init_scale * c)
        self.e_th = np.zeros_like(self.theta)
        self.lo = math.log(cfg.min_scale * c)
        self.hi = math.log(cfg.max_scale * c)

    def reset(self):
        self.e[:] = 0.0
        self.v_old = 0.0
        self.e_th[:] = 0.0

    def policy(self, phi):
        A, c = self.A, self.c
        mean, scale, dmean, dls = [], [], [], []
        for i in range(A):
            zm = float(self.theta[i] @ phi)
            zs = float(self.theta[A + i] @ phi)
            t = math.tanh(zm)
            mean.append(c * t)
            dmean.append(c * (1.0 - t * t))
            ls = min(max(zs, self.lo), self.hi)
            scale.append(math.exp(ls))
            dls.append(1.0 if self.lo <= zs <= self.hi else 0.0)
        return mean, scale, dmean, dls

    def act(self, phi, eps):
        mean, scale, _, _ = self.policy(phi)
        return [min(max(mean[i] + scale[i] * eps[i], -self.c), self.c) for i in range(self.A)]

    def learn(self, phi, phi_next, r, terminal, eps):
        g, lam, al = self.cfg.gamma, self.cfg.lam, self.cfg.lr_critic
        # --- critic: van Seijen et al. 2016, Alg. 1 ---
        V = float(self.w @ phi)
        Vn = 0.0 if terminal else float(self.w @ phi_next)
        delta = r + g * Vn - V
        ex = float(self.e @ phi)  # previous trace
        e_new = g * lam * self.e + (1.0 - al * g * lam * ex) * phi
        w_new = self.w + al * (delta + V - self.v_old) * e_new - al * (V - self.v_old) * phi
        # --- actor: Gaussian score at theta_t, phi_t, same delta ---
        _, scale, dmean, dls = self.policy(phi)
        A = self.A
        gz = np.zeros(2 * A)
        for i in range(A):
            gz[i] = eps[i] / scale[i] * dmean[i]
            gz[A + i] = (eps[i] ** 2 - 1.0) * dls[i]
        self.e_th = g * lam * self.e_th + np.outer(gz, phi)
        self.theta = self.theta + self.cfg.lr_actor * delta * self.e_th
        self.w, self.e, self.v_old = w_new, e_new, Vn
        return delta, V


class RefReservoir:
    def __init__(self, obs_dim, G, cfg: ReservoirConfig, seed, obs_scale):
        wt, win, b = draw_weights(obs_dim, G, cfg, seed)
        self.wt, self.win, self.b = wt.numpy(), win.numpy(), b.numpy()[:, 0, :]
        self.a, self.G, self.n = cfg.leak, G, cfg.n_res
        self.s = np.asarray(obs_scale, dtype=np.float64)

    def reset(self, B):
        self.h = np.zeros((B, self.G, self.n))

    def step(self, obs):  # obs [B, G, obs_dim]
        B = obs.shape[0]
        h = np.zeros_like(self.h)
        for bb in range(B):
            for gg in range(self.G):
                u = obs[bb, gg] * self.s
                pre = self.h[bb, gg] @ self.wt[gg] + u @ self.win[gg] + self.b[gg]
                h[bb, gg] = (1 - self.a) * self.h[bb, gg] + self.a * np.tanh(pre)
        self.h = h
        return np.concatenate([h, np.ones((B, self.G, 1))], axis=-1)  # [B, G, F]


# ----------------------------------------------------------------------------- scenario
def run_compare(cfg, *, B=3, G=2, obs_dim=3, act_dim=2, c=1.0, max_steps=5, seed=0):
    rs = np.random.default_rng(123)
    obs_scale = np.array([0.5, 2.0, 1.0])[:obs_dim]
    ac = ActorCritic(
        obs_dim,
        act_dim,
        n_groups=G,
        batch_size=B,
        config=cfg,
        seed=seed,
        rng=TrialRNG(seed, B, stream=1),
        obs_scale=torch.tensor(obs_scale),
        action_scale=c,
        max_steps=max_steps,
        dtype=torch.float64,
    )
    res = RefReservoir(obs_dim, G, cfg.reservoir, seed, obs_scale)
    F = cfg.reservoir.n_res + 1
    ref = [[RefAgent(F, act_dim, cfg, c) for _ in range(G)] for _ in range(B)]

    # episodes: per trial, the step at which it terminates (None: runs to the episode's end,
    # i.e. truncation with bootstrap); episode lengths <= max_steps
    episodes = [
        # trial 0 terminal at t=2, trial 1 at t=5, trial 2 truncated
        dict(length=5, term_at={0: 2, 1: 5}),
        dict(length=3, term_at={2: 1}),  # trial 2 terminal at t=1, trials 0,1 truncated at t=3
        dict(length=4, term_at={}),  # all truncated
    ]
    worst = {}
    first_bad = []

    def cmp(name, mine, theirs, where):
        mine, theirs = np.asarray(mine), np.asarray(theirs)
        # an empty comparison (everything masked out) would pass silently
        assert mine.size > 0 and mine.shape == theirs.shape, (name, where, mine.shape, theirs.shape)
        d = float(np.max(np.abs(mine - theirs)))
        worst[name] = max(worst.get(name, 0.0), d)
        if d > TOL and not first_bad:
            first_bad.append((where, name, d, mine, theirs))

    def bumarl_state():
        return {
            k: v.detach().clone().numpy()
            for k, v in ac.state_dict().items()
            if v.dtype == torch.float64
        }

    for ep_i, ep in enumerate(episodes):
        obs = rs.normal(size=(B, G, obs_dim))
        ac.reset(torch.tensor(obs))
        res.reset(B)
        phi = res.step(obs)
        for bb in range(B):
            for gg in range(G):
                ref[bb][gg].reset()
        state = bumarl_state()
        # [max_steps, R, act_dim] (documented hook: state_dict has the noise)
        noise = state["noise"]
        cmp("features", phi.reshape(B * G, F), state["features"], (ep_i, 0))
        active = np.ones(B, bool)
        for t in range(ep["length"]):
            a_bum = ac.act().numpy()
            # reference action; noise from state_dict, cross-checked by recovery from a_bum
            a_ref = np.zeros((B, G, act_dim))
            for bb in range(B):
                # an ended trial's action is not used (documented: rows unchanged)
                if not active[bb]:
                    a_ref[bb] = a_bum[bb]
                    continue
                for gg in range(G):
                    r_ = bb * G + gg
                    ag = ref[bb][gg]
                    eps = noise[t, r_]
                    a_ref[bb, gg] = ag.act(phi[bb, gg], eps)
                    mean, scale, _, _ = ag.policy(phi[bb, gg])
                    for i in range(act_dim):
                        if abs(a_bum[bb, gg, i]) < c - 1e-9:  # not clipped: recover eps
                            rec = (a_bum[bb, gg, i] - mean[i]) / scale[i]
                            cmp("noise_recovered", rec, eps[i], (ep_i, t, bb, gg))
            cmp("action", a_ref, a_bum, (ep_i, t))
            rew = rs.normal(size=(B, G))
            obs_next = rs.normal(size=(B, G, obs_dim))
            term = np.array([ep["term_at"].get(bb) == t + 1 for bb in range(B)])
            out = ac.update(
                torch.tensor(rew),
                torch.tensor(obs_next),
                terminated=torch.tensor(term),
                active=torch.tensor(active),
            )
            phi_next = res.step(obs_next)
            delta_ref = np.zeros((B, G))
            v_ref = np.full((B, G), np.nan)
            for bb in range(B):
                if not active[bb]:
                    continue
                for gg in range(G):
                    d, v = ref[bb][gg].learn(
                        phi[bb, gg], phi_next[bb, gg], rew[bb, gg], term[bb], noise[t, bb * G + gg]
                    )
                    delta_ref[bb, gg], v_ref[bb, gg] = d, v
            state = bumarl_state()
            where = (ep_i, t)
            cmp("delta", delta_ref, out["td_error"].numpy(), where)
            m = np.isfinite(v_ref)
            cmp("value", v_ref[m], out["value"].numpy()[m], where)
            agents = [ref[b][g] for b in range(B) for g in range(G)]
            critic_w = np.stack([ag.w for ag in agents])
            critic_trace = np.stack([ag.e for ag in agents])
            v_old = np.array([ag.v_old for ag in agents])
            actor_theta = np.stack([ag.theta for ag in agents])
            actor_trace = np.stack([ag.e_th for ag in agents])
            cmp("w", critic_w, state["critic_w"], where)
            cmp("e", critic_trace, state["critic_trace"], where)
            rows_act = np.repeat(active, G)
            # V_old only matters for active rows (reset zeroes it)
            cmp("v_old", v_old[rows_act], state["v_old"][rows_act], where)
            cmp("theta", actor_theta, state["actor_theta"], where)
            cmp("e_theta", actor_trace, state["actor_trace"], where)
            newly_active = active & ~term
            cmp(
                "features",
                phi_next.reshape(B * G, F)[np.repeat(active, G)],
                state["features"][np.repeat(active, G)],
                where,
            )
            phi = phi_next
            active = newly_active
    return worst, first_bad


def check_true_online_td_function():
    """The standalone function against the reference on random rows (non-terminal + terminal)."""
    rs = np.random.default_rng(7)
    R, F = 4, 6
    cfg = ActorCriticConfig(reservoir=ReservoirConfig(n_res=F - 1), lr_critic=0.1)
    ag = [RefAgent(F, 1, cfg, 1.0) for _ in range(R)]
    w = rs.normal(size=(R, F))
    e = rs.normal(size=(R, F))
    vo = rs.normal(size=R)
    for r in range(R):
        ag[r].w, ag[r].e, ag[r].v_old = w[r].copy(), e[r].copy(), vo[r]
    phi, phin, rew = rs.normal(size=(R, F)), rs.normal(size=(R, F)), rs.normal(size=R)
    nt = np.array([1, 0, 1, 0])
    out = true_online_td_update(
        *(torch.tensor(x) for x in (w, e, vo, phi, phin, rew)),
        cfg.gamma,
        cfg.lam,
        cfg.lr_critic,
        torch.tensor(nt),
    )
    dev = 0.0
    for r in range(R):
        d, v = ag[r].learn(phi[r], phin[r], rew[r], not nt[r], np.zeros(1))
        dev = max(
            dev,
            abs(d - out.delta[r].item()),
            abs(v - out.v[r].item()),
            np.abs(ag[r].w - out.w[r].numpy()).max(),
            np.abs(ag[r].e - out.e[r].numpy()).max(),
            abs(ag[r].v_old - out.v_old[r].item()),
        )
    return dev


CONFIGS = {
    # large step sizes so every quantity moves visibly within a few steps
    "big_lr": ActorCriticConfig(reservoir=ReservoirConfig(n_res=16), lr_critic=0.05, lr_actor=0.05),
    # scale near its upper bound + big actor lr: the clip (dlog_scale = 0) and action clip engage
    "clip": ActorCriticConfig(
        reservoir=ReservoirConfig(n_res=16),
        lr_critic=0.05,
        lr_actor=0.3,
        init_scale=0.9,
        max_scale=1.0,
        min_scale=0.05,
    ),
    "default_lr": ActorCriticConfig(reservoir=ReservoirConfig(n_res=16)),
}


def test_true_online_td_function():
    assert check_true_online_td_function() < TOL


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_actor_critic_matches_reference(name):
    worst, bad = run_compare(CONFIGS[name])
    assert not bad, (bad[0][:3], worst)
    assert set(worst) >= {"action", "delta", "w", "e", "theta", "e_theta", "noise_recovered"}
