"""The reward shaper against an independent float64 reference (SPEC §1, §3), step by step.

Written from SPEC.md §1/§3 and from bumarl's docstrings / config descriptions only (no
function bodies).  Conventions adopted where SPEC is silent (and where each is documented):

C1  Reservoir (agents/reservoir.py module doc):
    h_t = (1-a) h_{t-1} + a tanh(W h_{t-1} + W_in u_t + b),
    h = 0 at episode start (SPEC §3, EchoStateNetwork.reset).  x_t is fed raw (no input
    normalisation; ReservoirConfig.input_scale says "on normalised inputs" -> the caller's job).
    Weights taken from the shaper (predictor.reservoir.w_rec = W^T [G,F,F], w_in [G,n_in,F],
    bias [G,1,F]; draw_weights doc: "(W^T, W_in, b)"), used as u @ w_in + h @ w_rec + b.
C2  Features (feature_rows doc + PredictorConfig.normalize_features): phi = [h / sqrt(n_res), 1].
C3  Readout: linear, outputs (mu[N], sigma_pre[N], nu_pre[1]); sigma = softplus + sigma_min,
    nu = 2 + nu_eps + softplus (predictor module doc).  INIT (guessed, NOT documented beyond
    "sigma_init: initial scale of every prediction", "nu_init: initial degrees of freedom"):
    all weights 0, mu bias 0, sigma bias = softplus^-1(sigma_init - sigma_min),
    nu bias = softplus^-1(nu_init - 2 - nu_eps).
C4  Learning (SPEC §1 i, RewardPredictor.update doc, shaper module doc): plain SGD, lr from
    config, loss = SUM over observed entries of -log t(r|mu,sigma,nu) at x_{t-1} with the
    current eta; done after the prediction of step t; nothing learned at an episode's first
    step (no x_{t-1}); r_prev at t = 0 is 0 with an all-False mask (comm/exchange.receive).
C5  eta_old (SPEC §1 ii literal): the parameters before the most recent *actual* update; a
    step that learns nothing (episode start) leaves it as it was.  Before any update, eta_old = eta.
C6  Bonus: rho = sum_j KL(p_j(eta) || p_j(eta_old)) by scipy.integrate.quad; beta starts at 0
    (NOT documented), persists across episodes (RewardShaper.reset doc).
C7  Interests: lifetime count t (incremented every step, first step t = 1), n = min(t, t_max),
    update then correlate (SPEC §1 iii order); variance <= 1e-12 -> 0 (functional.correlation
    doc eps); clip [-1,1]; zeta_ii = 1; observer g uses row self_index[g]. Persist across
    episodes.  Initial m, C = 0 (irrelevant: n = 1 at the first step overwrites m, C = 0).
C8  Mask enters only the NLL (SPEC §1 i); utility pools all N predictions.
C9  State-dependent interests (interests module doc, predictor.interest_grad doc): N extra
    readout outputs (INIT guessed: 0 -> zeta(x) = 0), teacher starts 0 (1 for self), EMA of
    the t_max-window static estimate, persists across episodes; the interest outputs at
    x_{t-1} learn 1/2 sum_j (tanh g_j - teacher_{t-1,j})^2 in the same SGD step; the utility
    uses tanh(g(x_t)) with 1 for self.

Each of these wrong conventions in the reference fails the comparison: eta_old reset at the
episode start, beta starting at 1 (caught by "fast_lr", where beta exceeds 1), t reset every
episode, the mask ignored, unscaled features, no reservoir reset, learning across the episode
boundary, the NLL's mean instead of its sum; and, state-dependent, the teacher of step t
instead of t-1, or frozen interest outputs.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from scipy import integrate
from tests._reference_student_t import t_logpdf

N_IN, B, G, N, N_RES = 4, 3, 2, 3, 20
SELF_INDEX = [0, 1]
STEPS = (15, 14)  # two episodes with reset() before each


# ----------------------------------------------------------------------------- math
def softplus(x: float) -> float:
    return math.log1p(math.exp(-abs(x))) + max(x, 0.0)


def inv_softplus(y: float) -> float:
    return y + math.log(-math.expm1(-y))


def t_kl(mp, sp, nup, mq, sq, nuq) -> float:
    """KL(p||q) of univariate Student-t's by adaptive quadrature (x = mp + sp z)."""

    def f(z):
        x = mp + sp * z
        lp = t_logpdf(x, mp, sp, nup)
        return math.exp(lp + math.log(sp)) * (lp - t_logpdf(x, mq, sq, nuq))

    with warnings.catch_warnings():  # roundoff warnings for KL ~ 1e-8 (quad's atol is 1e-16)
        warnings.simplefilter("ignore", integrate.IntegrationWarning)
        val, _ = integrate.quad(f, -np.inf, np.inf, epsabs=1e-16, epsrel=1e-12, limit=500)
    return max(val, 0.0)


def links(out: np.ndarray, sigma_min: float, nu_eps: float):
    mu = out[:N].copy()
    sigma = np.array([softplus(v) + sigma_min for v in out[N : 2 * N]])
    nu = 2.0 + nu_eps + softplus(out[2 * N])
    return mu, sigma, nu


def nll_grad(out: np.ndarray, r, mask, sigma_min, nu_eps) -> np.ndarray:
    """d/d out of sum_{j observed} -log t(r_j | mu_j, sigma_j, nu) (autograd, float64)."""
    y = torch.tensor(out, dtype=torch.float64, requires_grad=True)
    mu, sig = y[:N], torch.nn.functional.softplus(y[N : 2 * N]) + sigma_min
    nu = 2.0 + nu_eps + torch.nn.functional.softplus(y[2 * N])
    loss = torch.zeros((), dtype=torch.float64)
    for j in range(N):
        if mask[j]:
            loss = loss - t_logpdf(float(r[j]), mu[j], sig[j], nu, ops=torch)
    if not loss.requires_grad:
        return np.zeros_like(out)
    loss.backward()
    return y.grad.numpy().copy()


def dl_utility(mu, sigma, nu, zeta) -> float:
    v = sigma**2 * nu / (nu - 2)
    w = 1 / v
    y = zeta * mu
    y_fe = np.sum(w * y) / np.sum(w)
    Q = np.sum(w * (y - y_fe) ** 2)
    tau2 = max(0.0, (Q - (N - 1)) / (np.sum(w) - np.sum(w**2) / np.sum(w)))
    ws = 1 / (v + tau2)
    return float(np.sum(ws * y) / np.sum(ws))


class RefAgent:
    """One (trial, agent) row: reservoir, readout, bonus and interest state."""

    def __init__(self, w_rec, w_in, bias, self_index, cfg):
        p = cfg.predictor
        self.cfg, self.self_index = cfg, self_index
        self.w_rec, self.w_in, self.bias = w_rec, w_in, bias.reshape(-1)
        self.n_res = w_rec.shape[0]
        self.scale = 1 / math.sqrt(self.n_res) if p.normalize_features else 1.0
        self.sd = cfg.interests.state_dependent
        # C9 (state-dependent, guessed init): N interest outputs after the t head, all 0
        self.H = np.zeros((2 * N + 1 + (N if self.sd else 0), self.n_res + 1))
        self.H[N : 2 * N, -1] = inv_softplus(p.sigma_init - p.sigma_min)
        self.H[2 * N, -1] = inv_softplus(p.nu_init - 2 - p.nu_eps)
        self.H_old = self.H.copy()
        self.beta = 0.0
        self.m, self.C, self.t = np.zeros(N), np.zeros((N, N)), 0
        # C9: teacher starts at 0, 1 for the agent itself (interests module doc)
        self.teacher = np.zeros(N)
        self.teacher[self_index] = 1.0
        self.teacher_prev = None
        self.reset()

    def reset(self):
        self.h = np.zeros(self.n_res)
        self.phi_prev = None

    def step(self, x, r_prev, mask):
        cfg, p = self.cfg, self.cfg.predictor
        a = p.reservoir.leak
        pre = self.h @ self.w_rec + x @ self.w_in + self.bias
        self.h = (1 - a) * self.h + a * np.tanh(pre)
        phi = np.append(self.scale * self.h, 1.0)
        # i) prediction under eta and eta_old
        out = self.H @ phi
        mu, sigma, nu = links(out, p.sigma_min, p.nu_eps)
        mu_o, sigma_o, nu_o = links(self.H_old @ phi, p.sigma_min, p.nu_eps)
        # ii) bonus
        rho = sum(t_kl(mu[j], sigma[j], nu, mu_o[j], sigma_o[j], nu_o) for j in range(N))
        a1, a2 = cfg.bonus.alpha1, cfg.bonus.alpha2
        self.beta = a2 * self.beta + (1 - a2) * rho
        bonus = a1 / max(1.0, self.beta) * rho
        # iii) static interests
        self.t += 1
        n = min(self.t, cfg.interests.t_max)
        d_old = mu - self.m
        self.m = self.m + d_old / n
        self.C = self.C + (np.outer(d_old, mu - self.m) - self.C) / n
        if cfg.interests.enabled or self.sd:
            i = self.self_index
            zeta = np.zeros(N)
            for j in range(N):
                if j == i:
                    zeta[j] = 1.0
                elif self.C[i, i] <= 1e-12 or self.C[j, j] <= 1e-12:
                    zeta[j] = 0.0
                else:
                    zeta[j] = min(
                        1.0, max(-1.0, self.C[i, j] / math.sqrt(self.C[i, i] * self.C[j, j]))
                    )
        else:
            zeta = np.ones(N)
        if self.sd:
            # C9: teacher EMA of the short-window estimate; utility uses tanh(g(x_t)), self = 1
            c = cfg.interests.c_zeta
            self.teacher = c * self.teacher + (1 - c) * zeta
            zeta = np.tanh(out[2 * N + 1 :])
            zeta[self.self_index] = 1.0
            if not cfg.interests.enabled:
                zeta = np.ones(N)
        # iv) utility
        util = dl_utility(mu, sigma, nu, zeta) + bonus
        # line 19: learn r~_{t-1} at x_{t-1}
        if self.phi_prev is not None:
            y_prev = self.H @ self.phi_prev
            g = nll_grad(y_prev[: 2 * N + 1], r_prev, mask, p.sigma_min, p.nu_eps)
            if self.sd:  # C9: d/dg of 1/2 sum_j (tanh(g_j) - teacher_{t-1,j})^2, same SGD step
                th = np.tanh(y_prev[2 * N + 1 :])
                gi = (th - self.teacher_prev) * (1 - th**2)
                if not cfg.interests.enabled:
                    gi = np.zeros(N)
                g = np.concatenate([g, gi])
            self.H_old = self.H.copy()
            self.H = self.H - p.lr * np.outer(g, self.phi_prev)
        self.phi_prev = phi
        if self.sd:
            self.teacher_prev = self.teacher.copy()
        return dict(utility=util, bonus=bonus, zeta=zeta, mu=mu, sigma=sigma, nu=nu)


# ----------------------------------------------------------------------------- driver
def make_inputs(seed=0):
    rng = np.random.default_rng(seed)
    eps = []
    for T in STEPS:
        xs = rng.uniform(-1, 1, (T, B, G, N_IN))
        rs = rng.normal(0, 1, (T, B, G, N))
        ms = rng.uniform(size=(T, B, G, N)) > 0.3
        rs[0], ms[0] = 0.0, False  # r~_{-1} = 0, nothing received (comm/exchange.receive)
        eps.append((xs, rs, ms))
    return eps


def make_config(kind: str, n_res=N_RES):
    from bumarl.agents.reservoir import ReservoirConfig
    from bumarl.shaping.interests import InterestConfig
    from bumarl.shaping.predictor import PredictorConfig
    from bumarl.shaping.shaper import ShaperConfig

    pred = PredictorConfig(reservoir=ReservoirConfig(n_res=n_res))
    if kind == "default":
        return ShaperConfig(predictor=pred)
    if kind == "no_interests":
        return ShaperConfig(predictor=pred, interests=InterestConfig(enabled=False))
    if kind == "short_window":  # t_max = 5 so the window saturates within the run
        return ShaperConfig(predictor=pred, interests=InterestConfig(t_max=5))
    if kind == "fast_lr":  # larger steps so bonus / beta > 1 paths are exercised
        from dataclasses import replace

        return ShaperConfig(predictor=replace(pred, lr=0.5))
    if kind == "state_dependent":  # eq. 2.7, t_max 3 (personal-space preset), fast lr
        from dataclasses import replace

        return ShaperConfig(
            predictor=replace(pred, lr=0.5),
            interests=InterestConfig(state_dependent=True, t_max=3, c_zeta=0.9),
        )
    raise ValueError(kind)


FIELDS = ("utility", "bonus", "zeta", "mu", "sigma", "nu")


def run_both(kind: str, seed=3):
    from bumarl.shaping.shaper import RewardShaper

    cfg = make_config(kind)
    sh = RewardShaper(
        n_inputs=N_IN,
        self_index=SELF_INDEX,
        n_targets=N,
        batch_size=B,
        config=cfg,
        seed=seed,
        dtype=torch.float64,
    )
    res = sh.predictor.reservoir
    w_rec, w_in, bias = (
        t.detach().numpy().astype(np.float64) for t in (res.w_rec, res.w_in, res.bias)
    )
    assert (
        abs(max(abs(np.linalg.eigvals(w_rec[0].T))) - cfg.predictor.reservoir.spectral_radius)
        < 1e-9
    )
    ref = [
        [RefAgent(w_rec[g], w_in[g], bias[g], SELF_INDEX[g], cfg) for g in range(G)]
        for b in range(B)
    ]
    rows = []  # (episode, step, field, bumarl array, ref array)
    for e, (xs, rs, ms) in enumerate(make_inputs()):
        sh.reset()
        for b in range(B):
            for g in range(G):
                ref[b][g].reset()
        for t in range(xs.shape[0]):
            out = sh.shape(torch.tensor(xs[t]), torch.tensor(rs[t]), torch.tensor(ms[t]))
            r = [
                [ref[b][g].step(xs[t, b, g], rs[t, b, g], ms[t, b, g]) for g in range(G)]
                for b in range(B)
            ]
            for f in FIELDS:
                mine = np.array([[np.asarray(r[b][g][f]) for g in range(G)] for b in range(B)])
                theirs = getattr(out, f).detach().numpy()
                rows.append((e, t, f, theirs.reshape(mine.shape), mine))
    return rows


def first_mismatch(rows, rtol=1e-8, atol=1e-12, bonus_rtol=1e-6, bonus_atol=1e-14):
    """bonus/utility get the quadrature's tolerance for the bonus term (bumarl: 96 nodes)."""
    for e, t, f, theirs, mine in rows:
        rt, at = (bonus_rtol, bonus_atol) if f == "bonus" else (rtol, atol)
        if f == "utility":  # the bonus's quadrature error enters additively
            at = max(at, bonus_atol)
        if not np.allclose(theirs, mine, rtol=rt, atol=at):
            return e, t, f, theirs, mine
    return None


@pytest.mark.parametrize(
    "kind", ["default", "no_interests", "short_window", "fast_lr", "state_dependent"]
)
def test_shaper_matches_reference(kind):
    mm = first_mismatch(run_both(kind))
    assert mm is None, (
        f"{kind}: first mismatch at episode {mm[0]} step {mm[1]} in {mm[2]}:\n"
        f"bumarl={mm[3]}\nref={mm[4]}"
    )
