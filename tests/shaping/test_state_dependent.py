"""Checks of the state-dependent interests (eq. 2.7, SPEC §1 iii; ``state_dependent=True``).

The teacher is recomputed by hand from the static estimate of each step (its own windowed
correlation, written out here with numpy) and eq. 2.7's moving average; the interest outputs'
step is compared with autograd of the squared error; the utility is checked to pool with the
learned ``zeta(x)``; batches equal single trials; the ablation and inactive trials leave the
interest outputs alone; and on a stream whose interests flip with the state, ``zeta(x)``
learns the flip.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bumarl.agents.reservoir import ReservoirConfig
from bumarl.shaping.functional import random_effects_utility
from bumarl.shaping.predictor import RewardPredictor, interest_grad
from bumarl.shaping.shaper import (
    InterestConfig,
    PredictorConfig,
    RewardShaper,
    ShaperConfig,
)

F64 = torch.float64
N, K = 3, 2
SELF = [0, 1, 2]


pytestmark = pytest.mark.usefixtures("one_thread")


def config(backbone: str = "reservoir", t_max: int = 3, c_zeta: float = 0.8) -> ShaperConfig:
    return ShaperConfig(
        predictor=PredictorConfig(
            backbone=backbone, reservoir=ReservoirConfig(n_res=20), mlp_hidden=(12,), lr=2e-2
        ),
        interests=InterestConfig(t_max=t_max, state_dependent=True, c_zeta=c_zeta),
    )


def make(batch_size: int, backbone: str = "reservoir", **kw: object) -> RewardShaper:
    return RewardShaper(K, SELF, N, batch_size, config(backbone, **kw), seed=0, dtype=F64)


def stream(batch_size: int, steps: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        x = torch.randn(batch_size, len(SELF), K, generator=g, dtype=F64)
        r = torch.randn(batch_size, 1, N, generator=g, dtype=F64).expand(-1, len(SELF), -1)
        yield x, r.contiguous(), torch.ones(batch_size, len(SELF), N, dtype=torch.bool)


def windowed_correlation(history: list[np.ndarray], t_max: int) -> np.ndarray:
    """SPEC §1 iii's recursion over ``history`` (each ``[N]``), written out: ``zeta [N, N]``."""
    m, c = np.zeros(N), np.zeros((N, N))
    for t, mu in enumerate(history, start=1):
        n = min(t, t_max)
        d_old = mu - m
        m = m + d_old / n
        c = c + (np.outer(d_old, mu - m) - c) / n
    sd = np.sqrt(np.clip(np.diag(c), 0, None))
    ok = sd > np.sqrt(1e-12)
    zeta = np.where(np.outer(ok, ok), c / np.where(np.outer(ok, ok), np.outer(sd, sd), 1), 0)
    zeta = np.clip(zeta, -1, 1)
    np.fill_diagonal(zeta, 1.0)
    return zeta


def test_head_gains_n_interest_outputs_only_in_state_dependent_mode():
    static = RewardShaper(K, SELF, N, 2, ShaperConfig(), seed=0)
    assert static.predictor.head.shape[1] == 2 * N + 1
    assert make(2).predictor.head.shape[1] == 3 * N + 1


def test_teacher_is_the_moving_average_of_the_short_window_estimate():
    c_zeta, t_max = 0.8, 3
    shaper = make(1, t_max=t_max, c_zeta=c_zeta)
    shaper.reset()
    history: list[list[np.ndarray]] = [[] for _ in SELF]
    teacher = np.stack([np.eye(N)[i] for i in SELF])  # no interest in the others at first
    for x, r, mask in stream(1, 12):
        out = shaper.shape(x)
        for g, i in enumerate(SELF):
            history[g].append(out.mu[0, g].numpy())
            zeta_t = windowed_correlation(history[g], t_max)[i]
            teacher[g] = c_zeta * teacher[g] + (1 - c_zeta) * zeta_t
        np.testing.assert_allclose(shaper.interests.teacher[0].numpy(), teacher, atol=1e-10)
        shaper.update(r, mask)


def test_utility_pools_with_the_learned_zeta_of_x():
    shaper = make(2)
    shaper.reset()
    for x, r, mask in stream(2, 6):
        out = shaper.shape(x)
        head = shaper.predictor.head  # the readout this step used
        phi = torch.cat(
            [shaper.predictor.reservoir.state / np.sqrt(20), torch.ones(2, 3, 1, dtype=F64)], -1
        )
        g_x = torch.einsum("bgf,bgof->bgo", phi, head.view(2, 3, *head.shape[1:]))[..., 2 * N + 1 :]
        zeta = torch.tanh(g_x)
        for g, i in enumerate(SELF):
            zeta[:, g, i] = 1.0
        torch.testing.assert_close(out.zeta, zeta, rtol=1e-10, atol=1e-12)
        pooled = random_effects_utility(
            out.mu.reshape(-1, N),
            out.sigma.reshape(-1, N),
            out.nu.reshape(-1),
            zeta.reshape(-1, N),
        ).reshape(2, 3)
        torch.testing.assert_close(out.utility, pooled + out.bonus, rtol=1e-10, atol=1e-12)
        shaper.update(r, mask)


def test_interest_grad_is_autograd_of_the_squared_error():
    g = torch.Generator().manual_seed(0)
    out = torch.randn(5, 3 * N + 1, generator=g, dtype=F64, requires_grad=True)
    target = torch.rand(5, N, generator=g, dtype=F64) * 2 - 1
    rows = torch.tensor([True, True, False, True, True])
    loss = 0.5 * ((torch.tanh(out[:, 2 * N + 1 :]) - target).square() * rows[:, None]).sum()
    (expected,) = torch.autograd.grad(loss, out)
    got = interest_grad(out.detach(), target, rows, N)
    torch.testing.assert_close(got, expected[:, 2 * N + 1 :], rtol=1e-12, atol=0)
    assert bool((expected[:, : 2 * N + 1] == 0).all())


@pytest.mark.parametrize("backbone", ["reservoir", "mlp"])
def test_interest_outputs_take_the_sgd_step_of_the_squared_error(backbone: str):
    """After one update at x_{t-1}, the interest outputs there moved as SGD on the squared
    error towards the target moves them (checked against a copy stepped with autograd)."""
    p = RewardPredictor(K, N, 1, 1, config(backbone).predictor, seed=0, dtype=F64, interests=True)
    p.reset()
    x0, x1 = torch.randn(2, 1, 1, K, dtype=F64, generator=torch.Generator().manual_seed(3))
    p.predict_outputs(x0)
    p.predict_outputs(x1)
    target = torch.tensor([[[0.5, -0.25, 0.75]]], dtype=F64)
    params = [q.clone().requires_grad_(True) for q in p.params]
    mask = torch.zeros(1, 1, N, dtype=torch.bool)  # no reward observed: the interests alone
    if backbone == "reservoir":
        out = torch.bmm(p._phi_prev, params[-1].transpose(1, 2))[:, 0]  # features with bias
    else:
        out = torch.bmm(p._features(p._x_prev, params), params[-1].transpose(1, 2))[:, 0]
    loss = 0.5 * (torch.tanh(out[:, 2 * N + 1 :]) - target[0]).square().sum()
    grads = torch.autograd.grad(loss, params)
    p.update(torch.zeros(1, 1, N, dtype=F64), mask, interest_target=target)
    for got, before, grad in zip(p.params, params, grads, strict=True):
        torch.testing.assert_close(
            got, before.detach() - p.config.lr * grad, rtol=1e-10, atol=1e-14
        )


def test_a_batch_equals_single_trials_stacked():
    steps = list(stream(3, 15, seed=1))
    batch = make(3)
    batch.reset()
    singles = [make(1) for _ in range(3)]
    for s in singles:
        s.reset()
    for x, r, mask in steps:
        out = batch.shape(x, r, mask)
        for b, s in enumerate(singles):
            one = s.shape(x[b : b + 1], r[b : b + 1], mask[b : b + 1])
            torch.testing.assert_close(out.utility[b : b + 1], one.utility, rtol=1e-9, atol=1e-12)
            torch.testing.assert_close(out.zeta[b : b + 1], one.zeta, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("backbone", ["reservoir", "mlp"])
def test_the_ablation_and_inactive_trials_leave_the_interest_outputs_alone(backbone: str):
    """Trial 1 is the ablation: its interest outputs never learn. Trial 2 learns for four steps
    and is then inactive: its interest outputs and the eq. 2.7 teacher stay as they were."""
    enabled = torch.tensor([True, False, True])
    shaper = RewardShaper(
        K, SELF, N, 3, config(backbone), seed=0, dtype=F64, interests_enabled=enabled
    )
    shaper.reset()
    # The reservoir's readout takes its first step at the third step (a deferred update), the
    # mlp's at the second.
    first = 2 if backbone == "reservoir" else 1
    teacher_moved = False
    for k, (x, r, mask) in enumerate(stream(3, 8)):
        active = torch.tensor([True, True, k < 4])
        before = [q.clone() for q in shaper.predictor.params]
        teacher = shaper.interests.teacher.clone()
        out = shaper.shape(x, r, mask, active=active)
        assert bool((out.zeta[1] == 1).all())  # the ablation's zeta
        if k >= first:
            moved = (shaper.predictor.head - before[-1]).abs().amax(-1)  # [R, outputs]
            rows = moved.view(3, 3, -1)[..., 2 * N + 1 :]
            assert bool((rows[0] > 0).any())
            assert bool((rows[1] == 0).all())
            assert bool((rows[2] == 0).all()) == (k >= 4)
        if k >= 4:
            assert torch.equal(shaper.interests.teacher[2], teacher[2])
        else:
            teacher_moved |= not torch.equal(shaper.interests.teacher[2], teacher[2])
    assert teacher_moved  # while trial 2 was active: its standing still after is no default


@pytest.mark.slow
def test_zeta_of_x_learns_interests_that_flip_with_the_state():
    """Agent 1's reward is +x_1 in the blocks where s = +1 and -x_1 where s = -1 (60 steps each),
    agent 0's is x_1; the input is (s, x_1 [s > 0], x_1 [s < 0]), so that both rewards are
    linear in it. The short-window estimate follows the block's sign, and zeta(x) learns to
    give it from the input."""
    cfg = ShaperConfig(
        predictor=PredictorConfig(
            reservoir=ReservoirConfig(n_res=100, spectral_radius=0.5), lr=0.05
        ),
        interests=InterestConfig(t_max=3, state_dependent=True, c_zeta=0.9),
    )
    shaper = RewardShaper(3, [0], 2, 1, cfg, seed=0, dtype=F64)
    gen = torch.Generator().manual_seed(0)

    def x_of(sign: float, x1: float) -> torch.Tensor:
        return torch.tensor([[[sign, x1 * (sign > 0), x1 * (sign < 0)]]], dtype=F64)

    shaper.reset()
    r_prev, mask = torch.zeros(1, 1, 2, dtype=F64), torch.zeros(1, 1, 2, dtype=torch.bool)
    learned = {1.0: [], -1.0: []}
    for block in range(60):
        sign = 1.0 if block % 2 == 0 else -1.0
        for step in range(60):
            x1 = float(torch.randn((), generator=gen, dtype=F64))
            out = shaper.shape(x_of(sign, x1), r_prev, mask)
            r_prev = torch.tensor([[[x1, sign * x1]]], dtype=F64)
            mask = torch.ones(1, 1, 2, dtype=torch.bool)
            if block >= 50 and step >= 30:
                learned[sign].append(float(out.zeta[0, 0, 1]))
    positive, negative = np.mean(learned[1.0]), np.mean(learned[-1.0])
    assert positive > 0.4 and negative < -0.4, (positive, negative)


def test_the_initial_prediction_is_the_static_modes_and_zeta_of_x_starts_at_0():
    static = RewardShaper(K, SELF, N, 2, ShaperConfig(), seed=0, dtype=F64)
    dependent = RewardShaper(
        K,
        SELF,
        N,
        2,
        ShaperConfig(interests=InterestConfig(state_dependent=True)),
        seed=0,
        dtype=F64,
    )
    x = torch.randn(2, 3, K, dtype=F64, generator=torch.Generator().manual_seed(0))
    static.reset(), dependent.reset()
    a, b = static.shape(x), dependent.shape(x)
    for name in ("mu", "sigma", "nu", "utility", "bonus"):
        torch.testing.assert_close(getattr(b, name), getattr(a, name), rtol=0, atol=0)
    own = torch.eye(N, dtype=F64)[SELF].expand(2, -1, -1)
    torch.testing.assert_close(b.zeta, own, rtol=0, atol=0)


def test_a_state_taken_between_shape_and_update_resumes_the_same():
    """The two-call form: the target of the pending update travels with the state."""
    a, b = make(2), make(2)
    a.reset(), b.reset()
    steps = list(stream(2, 6))
    for x, r, mask in steps[:4]:
        a.shape(x, r, mask)
    x, r, mask = steps[4]
    a.shape(x)
    b.load_state_dict(a.state_dict())
    for s in (a, b):
        s.update(r, mask)
    x, r, mask = steps[5]
    torch.testing.assert_close(b.shape(x).utility, a.shape(x).utility, rtol=0, atol=0)
