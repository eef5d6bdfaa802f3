"""Meta-optimised model training against an independent float64 reference (SPEC §2, §3).

The reference trains one trial with ordinary torch modules and loops; ModelTrainer
(meta_optimize=True) must agree with it epoch by epoch.

The reference below is written from SPEC §2 / §3 and the dissertation (eq. 3.6-3.14, 3.17) only;
conventions SPEC leaves open are taken from bumarl's docstrings / config descriptions (listed
below). Only the random draws are copied from bumarl: the initial weights (model and
meta-policy), the minibatch order of each epoch (recorded by a forward pre-hook on the first
layer) and the alpha sampled in each epoch (from the EpochLog; checked only to lie in
[eps, 1 - eps]).

Conventions [source]:

 1. inputs (s, a) and delta s' - s normalised by the training set's mean / population std,
    std < 1e-6 -> 1 [GaussianDynamicsModel.set_normalizer].
 2. the model predicts the normalised delta; layer = x @ W[in, out] + b [model module].
 3. log-var soft bounds lv = max - softplus(max - raw), lv = min + softplus(lv - min), in
    normalised delta units, max 0.5, min -10 [model module; TrainerConfig.min/max_log_var].
 4. NLL in original delta units: mean = mu_d + std_d mu_n, logvar = lv + 2 log std_d
    [_predict_delta / nll].
 5. the first half of the 2 obs outputs is the mean (undocumented).
 6. init U(-1/sqrt(in), 1/sqrt(in)) [BatchedLinear]; copied from bumarl.
 7. minibatches: one permutation per epoch shared by the twins, the last n mod bs dropped
    [trainer module]; the generator stream is undocumented -> recorded.
 8. t-Adam betas (0.9, 0.999), eps 1e-8 [TrainerConfig.lr, MetaConfig.lr]; model lr
    TrainerConfig.lr, k_dof TrainerConfig.k_dof; w uses the previous m, v [tadam module];
    one t-Adam per model slice [n_batch_dims].
 9. meta-policy Linear(1, 100)-ReLU-Linear(100, 2) on input 1,
    c = softplus(10 o + softplus^-1(c0 - 1)) + 1, output layer zero at init, hidden U(-1, 1)
    [BetaMetaPolicy, MetaConfig]; output 0 is c1, the alpha concentration (undocumented).
10. meta optimiser t-Adam, lr MetaConfig.lr, k_dof MetaConfig.k_dof; d = numel of the one
    policy's tensor.
11. alpha sample clipped to [eps, 1 - eps] [BetaMetaPolicy.sample]; copied from the log.
12. alpha_bar = E[pi] with phi before the meta step; J = dL ln pi(alpha) [TwinMetaOptimizer].
13. ties dL <= 0 -> the sample wins (eq. 3.14; TwinMetaOptimizer); the loser copies the
    winner's weights and optimiser state (m, v, W; shared step count) [copy_slot_].
14. validation objective eq. 3.17 over the whole validation set, utopia = min NLL of that set
    [weighted_objective]; val_meta = meta-objective of the surviving twin [MetaEpochResult].

Each of these mistakes fails the comparison: t-Adam's weight from the new v instead of the
previous one, the journal form of the W recursion, a utopia point that is not detached, SPMO
without its beta term, and a losing twin that keeps its own optimiser state.
"""

from __future__ import annotations

import copy
import math

import pytest
import torch
import torch.nn.functional as F

from bumarl.dynamics.meta import MetaConfig, weighted_objective
from bumarl.dynamics.trainer import ModelTrainer, TrainerConfig

DT = torch.float64
OBS, ACT = 4, 1

# t-Adam's documented betas and eps (TrainerConfig.lr, MetaConfig.lr help texts), for the model
# and the meta-policy alike
BETAS = (0.9, 0.999)
EPS = 1e-8

pytestmark = pytest.mark.usefixtures("one_thread")


# ----------------------------------------------------------------------------- data
def make_data(n_episodes: int, T: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    obs_l, act_l, nxt_l = [], [], []
    for _ in range(n_episodes):
        s = torch.randn(OBS, generator=g, dtype=DT)
        for _ in range(T):
            a = 2 * torch.rand(ACT, generator=g, dtype=DT) - 1
            s2 = (
                s
                + 0.1 * torch.tanh(s.roll(1))
                + 0.2 * a * torch.tensor([1.0, -0.5, 0.3, 0.0], dtype=DT)
                + 0.05 * (1 + s.abs()) * torch.randn(OBS, generator=g, dtype=DT)
            )
            obs_l.append(s), act_l.append(a), nxt_l.append(s2)
            s = s2
    return torch.stack(obs_l), torch.stack(act_l), torch.stack(nxt_l)


# ----------------------------------------------------------------------------- reference
class TAdamRef:
    """SPEC §3: nu = k*d, w = (d+nu)/(nu + sum((g-m)^2/(v+eps))), m = W/(W+w) m + w/(W+w) g,
    W = (2-1/b1) W + w, W0 = b1/(1-b1), v and step as Adam."""

    def __init__(self, params, lr, k_dof, betas=BETAS, eps=EPS):
        self.params = list(params)
        self.lr, self.k, (self.b1, self.b2), self.eps = lr, k_dof, betas, eps
        self.t = 0
        self.m = [torch.zeros_like(p) for p in self.params]
        self.v = [torch.zeros_like(p) for p in self.params]
        self.W = [self.b1 / (1 - self.b1) for _ in self.params]

    @torch.no_grad()
    def step(self):
        self.t += 1
        for i, p in enumerate(self.params):
            g = p.grad
            d = g.numel()
            nu = self.k * d
            if math.isinf(nu):
                w = 1.0
            else:
                w = (d + nu) / (nu + ((g - self.m[i]) ** 2 / (self.v[i] + self.eps)).sum().item())
            W = self.W[i]
            self.m[i] = W / (W + w) * self.m[i] + w / (W + w) * g
            self.W[i] = (2 - 1 / self.b1) * W + w
            self.v[i] = self.b2 * self.v[i] + (1 - self.b2) * g * g
            mhat = self.m[i] / (1 - self.b1**self.t)
            vhat = self.v[i] / (1 - self.b2**self.t)
            p -= self.lr * mhat / (vhat.sqrt() + self.eps)

    def zero_grad(self):
        for p in self.params:
            p.grad = None


class GaussMLP(torch.nn.Module):
    def __init__(self, weights, norm, min_lv=-10.0, max_lv=0.5):
        super().__init__()
        self.W = torch.nn.ParameterList([torch.nn.Parameter(w.clone()) for w, _ in weights])
        self.b = torch.nn.ParameterList([torch.nn.Parameter(b.clone()) for _, b in weights])
        self.in_mu, self.in_sd, self.d_mu, self.d_sd = norm
        self.min_lv, self.max_lv = min_lv, max_lv

    def nll(self, s, a, s2):
        x = (torch.cat([s, a], -1) - self.in_mu) / self.in_sd
        for i in range(len(self.W) - 1):
            x = torch.relu(x @ self.W[i] + self.b[i])
        out = x @ self.W[-1] + self.b[-1]
        mu_n, raw = out[:, :OBS], out[:, OBS:]
        lv = self.max_lv - F.softplus(self.max_lv - raw)
        lv = self.min_lv + F.softplus(lv - self.min_lv)
        mean = self.d_mu + self.d_sd * mu_n
        logvar = lv + 2 * torch.log(self.d_sd)
        delta = s2 - s
        return (0.5 * (math.log(2 * math.pi) + logvar + (delta - mean) ** 2 / logvar.exp())).sum(-1)


def shifted(nll):
    return nll - nll.min().detach()  # eq. 3.6


def train_loss(kind, losses, alpha, beta):
    lm, lw = losses.mean(), losses.max()
    if kind == "idmo":  # eq. 3.7
        return lm + alpha * lw
    return torch.maximum(lm, alpha * lw) + beta * (lm + alpha * lw)  # eq. 3.8


@torch.no_grad()
def weighted_meta(model, val, w_wm):  # eq. 3.17
    losses = shifted(model.nll(*val))
    return ((1 - w_wm) * losses.mean() + w_wm * losses.max()).item()


class BetaPolicyRef(torch.nn.Module):
    def __init__(self, W1, b1, W2, b2, scale, init_c):
        super().__init__()
        self.W1, self.b1 = torch.nn.Parameter(W1.clone()), torch.nn.Parameter(b1.clone())
        self.W2, self.b2 = torch.nn.Parameter(W2.clone()), torch.nn.Parameter(b2.clone())
        self.scale = scale
        self.offset = math.log(math.expm1(init_c - 1.0))  # softplus^-1(c - 1)

    def conc(self):
        h = torch.relu(torch.ones(1, 1, dtype=DT) @ self.W1 + self.b1)
        o = (h @ self.W2 + self.b2).reshape(2)
        c = F.softplus(self.scale * o + self.offset) + 1
        return c[0], c[1]

    def mean(self):
        c1, c0 = self.conc()
        return c1 / (c1 + c0)

    def log_prob(self, a):
        c1, c0 = self.conc()
        return (
            (c1 - 1) * math.log(a)
            + (c0 - 1) * math.log1p(-a)
            - (torch.lgamma(c1) + torch.lgamma(c0) - torch.lgamma(c1 + c0))
        )


def reference_run(init, train, val, cfg: TrainerConfig, w_wm, perms, alpha_samples):
    """ONE trial. init: dict with model layer weights, normaliser, policy params.

    Returns per-epoch dicts.
    """
    s, a, s2 = train
    n = s.shape[0]
    # normaliser (population std, constant feature -> 1)
    x = torch.cat([s, a], -1)
    d = s2 - s

    def fix(sd):
        return torch.where(sd < 1e-6, torch.ones_like(sd), sd)

    norm = (x.mean(0), fix(x.std(0, unbiased=False)), d.mean(0), fix(d.std(0, unbiased=False)))
    base = GaussMLP(init["layers"], norm, cfg.min_log_var, cfg.max_log_var)
    opt_b = TAdamRef(base.parameters(), cfg.lr, cfg.k_dof, BETAS, EPS)
    sample = copy.deepcopy(base)
    opt_s = copy.deepcopy(opt_b)
    opt_s.params = list(sample.parameters())
    m = cfg.meta
    pol = BetaPolicyRef(*init["policy"], m.output_scale, m.init_concentration)
    opt_pol = TAdamRef(pol.parameters(), m.lr, m.k_dof, BETAS, EPS)
    bs = cfg.batch_size
    logs = []
    for perm, alpha_s in zip(perms, alpha_samples, strict=True):
        with torch.no_grad():
            alpha_bar = pol.mean().item()
        assert len(perm) == n // bs * bs
        for k in range(n // bs):
            idx = perm[k * bs : (k + 1) * bs]
            for mdl, opt, al in ((base, opt_b, alpha_bar), (sample, opt_s, alpha_s)):
                opt.zero_grad()
                loss = train_loss(cfg.loss, shifted(mdl.nll(s[idx], a[idx], s2[idx])), al, cfg.beta)
                loss.backward()
                opt.step()
        L_b, L_s = weighted_meta(base, val, w_wm), weighted_meta(sample, val, w_wm)
        dL = L_s - L_b  # eq. 3.13
        opt_pol.zero_grad()
        J = dL * pol.log_prob(alpha_s)  # eq. 3.12
        J.backward()
        opt_pol.step()
        if dL <= 0:  # eq. 3.14, ties to the sample
            win, lose, owin, olose, val_meta = sample, base, opt_s, opt_b, L_s
        else:
            win, lose, owin, olose, val_meta = base, sample, opt_b, opt_s, L_b
        with torch.no_grad():
            for pw, pl in zip(win.parameters(), lose.parameters(), strict=True):
                pl.copy_(pw)
        olose.m = [t.clone() for t in owin.m]
        olose.v = [t.clone() for t in owin.v]
        olose.W = list(owin.W)
        olose.t = owin.t
        logs.append(
            dict(
                alpha_mean=alpha_bar,
                delta_meta=dL,
                val_meta=val_meta,
                base=[p.detach().clone() for p in base.parameters()],
                policy=[p.detach().clone() for p in pol.parameters()],
            )
        )
    return logs


# ----------------------------------------------------------------------------- bumarl side
def bumarl_run(train, val, cfg, w_wm, n_epochs, seed):
    tr = ModelTrainer(train, weighted_objective(val, w_wm), cfg, 1, seed=seed, dtype=DT)
    P = dict(tr.model.named_parameters())
    n_layers = len(cfg.hidden) + 1
    names = [f"hidden_layers.{i}" for i in range(n_layers - 1)] + ["output_layer"]
    init_layers = [
        (P[f"{nm}.weight"][0].detach().clone(), P[f"{nm}.bias"][0, 0].detach().clone())
        for nm in names
    ]
    pp = dict(tr.meta.policy.named_parameters())
    init_pol = (
        pp["hidden_layer.weight"][0].detach().clone(),
        pp["hidden_layer.bias"][0, 0].detach().clone(),
        pp["output_layer.weight"][0].detach().clone(),
        pp["output_layer.bias"][0, 0].detach().clone(),
    )
    # check the twin rows start identical
    for p in tr.model.parameters():
        assert torch.equal(p[0], p[1])
    # record the normalised inputs of each training forward (to recover the minibatch order)
    rec = []
    h = tr.model.hidden_layers[0].register_forward_pre_hook(
        lambda mod, args: rec.append(args[0].detach().clone()) if torch.is_grad_enabled() else None
    )
    buf = dict(tr.model.named_buffers())
    xin = (torch.cat(train[:2], -1) - buf["input_mean"][0]) / buf["input_std"][0]
    out = []
    for _ in range(n_epochs):
        rec.clear()
        log = tr.run_epoch()
        perm = []
        for xb in rec:
            assert torch.equal(xb[0], xb[1]), "twins see different minibatches"
            dist = torch.cdist(xb[0], xin, compute_mode="donot_use_mm_for_euclid_dist")
            two = dist.topk(2, dim=1, largest=False)
            mn, idx = two.values[:, 0], two.indices[:, 0]
            assert float(mn.max()) < 1e-9 and float(two.values[:, 1].min()) > 1e-3, float(mn.max())
            perm.append(idx)
        perm = torch.cat(perm)
        out.append(
            dict(
                perm=perm,
                alpha_mean=float(log.alpha_mean[0]),
                alpha_sample=float(log.alpha_sample[0]),
                delta_meta=float(log.delta_meta[0]),
                val_meta=float(log.val_meta[0]),
                rows=[
                    [
                        tr.model.get_parameter(f"{nm}.{w}")[r].detach().clone()
                        for nm in names
                        for w in ("weight", "bias")
                    ]
                    for r in (0, 1)
                ],
                policy=[p[0].detach().clone() for p in tr.meta.policy.parameters()],
            )
        )
    h.remove()
    optimizers = dict(model=tr.optimizer.defaults, meta=tr.meta.meta_optimizer.defaults)
    return dict(layers=init_layers, policy=init_pol), out, optimizers, buf


def compare(cfg, w_wm=0.5, n_epochs=4, seed=0, rtol=1e-9):
    train = make_data(10, 30, seed=11)  # 300 transitions
    val = make_data(4, 25, seed=12)
    init, bl, optimizers, buf = bumarl_run(train, val, cfg, w_wm, n_epochs, seed)
    for name, d in optimizers.items():
        assert tuple(d["betas"]) == BETAS and d["eps"] == EPS, (name, d["betas"], d["eps"])
    # the alpha samples are bumarl's own draws (copied into the reference, so not compared):
    # BetaMetaPolicy.sample documents them clipped to [eps, 1 - eps] of the dtype
    tiny = torch.finfo(DT).eps
    for ep, o in enumerate(bl):
        assert tiny <= o["alpha_sample"] <= 1.0 - tiny, (ep, o["alpha_sample"])
    ref = reference_run(
        init, train, val, cfg, w_wm, [o["perm"] for o in bl], [o["alpha_sample"] for o in bl]
    )
    report = []
    first_bad = None
    for ep, (b, r) in enumerate(zip(bl, ref, strict=True)):
        row = {}
        for k in ("alpha_mean", "delta_meta", "val_meta"):
            row[k] = (b[k], r[k], abs(b[k] - r[k]) / max(1e-300, abs(r[k])))
        # twins after the overwrite: both bumarl rows vs the reference's surviving weights
        rw = []
        nL = len(r["base"]) // 2
        for i in range(nL):
            rw += [r["base"][i], r["base"][nL + i]]
        err_w = max(
            float(((bb.reshape(-1) - rr.reshape(-1)).abs().max()) / rr.abs().max())
            for row_b in b["rows"]
            for bb, rr in zip(row_b, rw, strict=True)
        )
        twins_equal = all(torch.equal(x, y) for x, y in zip(*b["rows"], strict=True))
        # W1 [1,100], b1 [100], W2 [100,2], b2 [2]
        pol_r = r["policy"]
        # hidden weight [1,100], hidden bias [1,100], out weight [100,2], out bias [1,2]
        pol_b = b["policy"]
        err_p = max(
            float((pb.reshape(-1) - pr.reshape(-1)).abs().max())
            for pb, pr in zip(pol_b, pol_r, strict=True)
        )
        row["weights_maxrel"] = err_w
        row["twins_identical_bumarl"] = twins_equal
        row["policy_maxabs"] = err_p
        report.append(row)
        bad = [k for k in ("alpha_mean", "val_meta") if row[k][2] > rtol]
        # dL is a difference of two O(val_meta) numbers: compare it on val_meta's scale
        if abs(b["delta_meta"] - r["delta_meta"]) > rtol * abs(r["val_meta"]):
            bad.append("delta_meta")
        if err_w > rtol:
            bad.append("weights")
        if err_p > 1e-12 + rtol * max(float(p.abs().max()) for p in pol_r):
            bad.append("policy")
        if not twins_equal:
            bad.append("twins")
        if bad and first_bad is None:
            first_bad = (ep, bad)
    # normaliser check
    x = torch.cat(train[:2], -1)
    assert torch.allclose(buf["input_std"][0, 0], x.std(0, unbiased=False))
    return first_bad, report


CONFIGS = {
    "idmo-default-meta": TrainerConfig(loss="idmo", meta_optimize=True, batch_size=32, lr=1e-3),
    "spmo-default-meta": TrainerConfig(loss="spmo", meta_optimize=True, batch_size=32, lr=1e-3),
    "idmo-fast-meta": TrainerConfig(
        loss="idmo", meta_optimize=True, batch_size=32, lr=1e-3, meta=MetaConfig(lr=1e-2)
    ),
    "spmo-fast-meta-beta": TrainerConfig(
        loss="spmo", meta_optimize=True, batch_size=32, lr=1e-3, beta=0.1, meta=MetaConfig(lr=1e-2)
    ),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_meta_training_matches_reference(name):
    first_bad, report = compare(CONFIGS[name], w_wm=0.5, n_epochs=4)
    assert first_bad is None, (first_bad, report)
