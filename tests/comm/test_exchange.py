"""Checks of :class:`bumarl.comm.exchange.RewardExchange` (SPEC §1, Alg. 1 lines 8-13).

At step t every receiver gets ``r~_{t-1} = r_{t-1} + eps`` for the others and its own reward
exactly; nothing at t = 0. The noise is isolated by running a noiseless twin on the same
generators, its statistics are compared with N(0, noise^2), and a batch is compared with
single trials stacked (per-trial generators).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats
from tests._reference_exchange import RefExchange

from bumarl.comm.exchange import CommConfig, RewardExchange
from bumarl.rng import TrialRNG

SELF = [2, 0, 3]  # receivers' own indices among the N published rewards
N, T, STREAM = 4, 40, 7


def make(
    batch_size: int = 3,
    noise: float = 0.0,
    drop_prob: float = 0.0,
    seed: int = 0,
    trial_offset: int = 0,
    max_steps: int = T,
    **kwargs: object,
) -> RewardExchange:
    """``kwargs``: the exchange's ``dtype`` and ``device``."""
    rng = TrialRNG(seed, batch_size, STREAM, trial_offset=trial_offset)
    return RewardExchange(
        batch_size, SELF, N, max_steps, CommConfig(noise, drop_prob), rng, **kwargs
    )


def own_mask(batch_size: int) -> torch.Tensor:
    own = torch.zeros(batch_size, len(SELF), N, dtype=torch.bool)
    own[:, torch.arange(len(SELF)), torch.tensor(SELF)] = True
    return own


def rewards(batch_size: int, steps: int, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(batch_size, N, generator=g) for _ in range(steps)]


def run(ex: RewardExchange, published: list[torch.Tensor]) -> list[tuple[torch.Tensor, ...]]:
    """One episode: receive at every step, then publish that step's rewards."""
    ex.reset()
    out = []
    for r in published:
        out.append(ex.receive())
        ex.publish(r)
    return out


def test_first_step_receives_nothing() -> None:
    ex = make(noise=0.5)
    ex.reset()
    r, mask = ex.receive()
    assert torch.equal(r, torch.zeros(3, len(SELF), N))
    assert mask.dtype == torch.bool and not bool(mask.any())
    # Also after an episode start in the middle of a run.
    ex.publish(torch.ones(3, N))
    assert bool(ex.receive()[1].any())
    ex.reset()
    r, mask = ex.receive()
    assert not bool(mask.any()) and not bool(r.any())


def test_noiseless_channel_delivers_the_previous_rewards() -> None:
    published = rewards(3, 6)
    got = run(make(), published)
    for t, (r, mask) in enumerate(got[1:], start=1):
        torch.testing.assert_close(r, published[t - 1][:, None, :].expand(3, len(SELF), N))
        assert bool(mask.all())


def test_others_get_noise_and_self_gets_its_own_reward_exactly() -> None:
    published = rewards(3, T)
    noisy = run(make(noise=0.3), published)
    clean = run(make(noise=0.0), published)
    own = own_mask(3)
    previous_eps = None
    for t in range(1, T):
        (r, mask), (r0, mask0) = noisy[t], clean[t]
        assert torch.equal(mask, mask0)
        expected = published[t - 1][:, None, :].expand_as(r)
        assert torch.equal(r[own], expected[own])  # exact, not merely close
        eps = r - r0
        assert bool((eps[~own] != 0).all())
        assert bool((eps[own] == 0).all())
        torch.testing.assert_close(r0, expected)
        if previous_eps is not None:  # fresh noise each step
            assert not torch.equal(eps, previous_eps)
        previous_eps = eps


def test_noise_is_normal_with_the_configured_scale() -> None:
    sigma, b, episodes = 0.25, 4, 3
    own = own_mask(b)
    ex, twin = make(b, noise=sigma, seed=1), make(b, noise=0.0, seed=1)
    samples, full, first_eps = [], [], []
    for e in range(episodes):
        published = rewards(b, T, seed=10 + e)
        got, ref = run(ex, published), run(twin, published)
        eps = torch.stack([got[t][0] - ref[t][0] for t in range(1, T)])  # [T-1, B, G, N]
        samples.append(eps[:, ~own])
        full.append(eps)
        first_eps.append(eps[0])
    assert not torch.equal(first_eps[0], first_eps[1])  # fresh noise each episode
    z = torch.cat(samples).reshape(-1).double() / sigma
    n = z.numel()  # 3 episodes x 39 steps x 4 trials x 9 others = 4212
    assert abs(float(z.mean())) < 4 / math.sqrt(n)
    assert abs(float(z.std()) - 1) < 0.05
    assert stats.kstest(z.numpy(), "norm").pvalue > 1e-3
    # Independent across receivers: receivers 0 and 2 get sender 1's reward with their own noise.
    pair = torch.cat(full)[..., [0, 2], 1].reshape(-1, 2).double()  # [samples, 2]
    corr = float(torch.corrcoef(pair.T)[0, 1])
    assert abs(corr) < 0.15, corr  # 468 pairs: std of the estimate ~0.05


@pytest.mark.parametrize("drop_prob", [0.0, 0.3, 1.0])
def test_drops_mask_others_but_never_self(drop_prob: float) -> None:
    b = 4
    own = own_mask(b)
    got = run(make(b, noise=0.1, drop_prob=drop_prob, seed=2), rewards(b, T))
    masks = torch.stack([m for _, m in got[1:]])  # [T-1, B, G, N]
    assert bool(masks[:, own].all())
    kept = masks[:, ~own].double().mean()
    if drop_prob == 1.0:
        assert not bool(masks[:, ~own].any())
    elif drop_prob == 0.0:
        assert bool(masks.all())
    else:
        # 39 x 4 x 9 = 1404 messages: binomial std of the fraction ~0.012.
        assert abs(float(kept) - (1 - drop_prob)) < 0.05


def test_noise_level_does_not_change_which_messages_drop() -> None:
    published = rewards(3, T)
    a = run(make(noise=0.0, drop_prob=0.4, seed=3), published)
    b = run(make(noise=2.0, drop_prob=0.4, seed=3), published)
    for (_, ma), (_, mb) in zip(a, b, strict=True):
        assert torch.equal(ma, mb)


def test_batch_equals_single_trials_stacked() -> None:
    b, episodes = 5, 2
    big = make(b, noise=0.5, drop_prob=0.3, seed=4)
    singles = [make(1, noise=0.5, drop_prob=0.3, seed=4, trial_offset=i) for i in range(b)]
    for e in range(episodes):
        published = rewards(b, T, seed=20 + e)
        got = run(big, published)
        refs = [run(s, [r[i : i + 1] for r in published]) for i, s in enumerate(singles)]
        for t in range(T):
            assert torch.equal(got[t][0], torch.cat([ref[t][0] for ref in refs]))
            assert torch.equal(got[t][1], torch.cat([ref[t][1] for ref in refs]))


def test_seed_picks_the_noise() -> None:
    published = rewards(2, 5)
    a = run(make(2, noise=1.0, seed=5), published)
    b = run(make(2, noise=1.0, seed=5), published)
    c = run(make(2, noise=1.0, seed=6), published)
    assert all(torch.equal(x[0], y[0]) for x, y in zip(a, b, strict=True))
    assert not torch.equal(a[2][0], c[2][0])


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_reward_names_trial_and_agent(bad: float) -> None:
    ex = make()
    ex.reset()
    r = torch.zeros(3, N)
    r[2, 1] = bad
    with pytest.raises(ValueError, match=r"trial 2, agent 1"):
        ex.publish(r)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_messages_are_of_the_exchange_dtype_from_the_first_step(dtype: torch.dtype) -> None:
    """The zeros of t = 0 too; rewards of another type are converted, and the noise is the
    same float32 draw whatever the type (so a run's draws do not depend on it)."""
    ex = make(noise=0.5, dtype=dtype)
    ref = RefExchange(3, SELF, N, T, 0.5, 0.0, TrialRNG(0, 3, STREAM))
    ex.reset()
    ref.reset()
    r0, _ = ex.receive()
    assert r0.dtype == dtype and not bool(r0.any())
    published = torch.linspace(-1, 1, 3 * N, dtype=torch.float64).view(3, N)
    ex.publish(published)
    ref.publish(torch.zeros(3, N), torch.ones(3, N, dtype=torch.bool))  # its noise alone
    r1, _ = ex.receive()
    noise, _ = ref.receive()
    assert r1.dtype == dtype
    assert torch.equal(r1, published.to(dtype).unsqueeze(1) + noise.to(dtype))


def test_rewards_that_overflow_the_exchange_dtype_are_refused() -> None:
    ex = make()
    ex.reset()
    r = torch.zeros(3, N, dtype=torch.float64)
    r[1, 2] = 1e300
    with pytest.raises(
        ValueError, match=r"overflow the exchange's torch.float32: trial 1, agent 2"
    ):
        ex.publish(r)


def test_rewards_on_another_device_and_integer_dtypes_are_refused() -> None:
    ex = make(device="meta")
    with pytest.raises(ValueError, match=r"rewards must be on the exchange's device meta, got cpu"):
        ex.publish(torch.zeros(3, N))
    sent = torch.ones(3, N, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"sent must be on the exchange's device meta, got cpu"):
        ex.publish(torch.zeros(3, N, device="meta"), sent)
    with pytest.raises(ValueError, match=r"rewards must be a torch\.Tensor, got ndarray"):
        make().publish(np.zeros((3, N)))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="dtype must be a floating-point"):
        make(dtype=torch.int64)


def test_noise_that_overflows_the_dtype_is_refused_at_reset() -> None:
    """float16 holds up to 65504; a noise of 1e6 would arrive as inf, unmasked."""
    ex = make(noise=1e6, dtype=torch.float16)
    with pytest.raises(ValueError, match=r"comm.noise=1000000.0 overflows .* torch.float16"):
        ex.reset()
    with pytest.raises(RuntimeError, match=r"publish\(\) before the first reset\(\)"):
        ex.publish(torch.zeros(3, N, dtype=torch.float16))  # the failed reset set nothing


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"max_steps": 0}, "max_steps must be an int >= 1, got 0"),
        ({"max_steps": 1.5}, "max_steps must be an int >= 1, got 1.5"),
        ({"n_agents": 0}, "n_agents must be an int >= 1"),
        ({"self_index": []}, "self_index must name at least one receiver"),
        ({"self_index": [1.0]}, r"self_index .* got 1.0"),
        ({"self_index": [0, N]}, rf"self_index .* in \[0, {N}\) .*got {N}"),
        ({"self_index": [0, -1]}, rf"self_index .* in \[0, {N}\) .*got -1"),
    ],
)
def test_sizes_and_receivers_are_checked(kwargs: dict, match: str) -> None:
    args = {"batch_size": 3, "self_index": SELF, "n_agents": N, "max_steps": T, **kwargs}
    with pytest.raises(ValueError, match=match):
        RewardExchange(**args, config=CommConfig(), rng=TrialRNG(0, 3, STREAM))


def test_bad_shapes_are_rejected() -> None:
    ex = make()
    ex.reset()
    with pytest.raises(ValueError, match="rewards must have shape"):
        ex.publish(torch.zeros(3, N + 1))
    with pytest.raises(ValueError, match="rewards must have shape"):
        ex.publish(torch.zeros(N))
    with pytest.raises(ValueError, match="rng must hold 3 generators"):
        RewardExchange(3, SELF, N, T, CommConfig(), TrialRNG(0, 2, STREAM))
    with pytest.raises(RuntimeError, match=r"publish\(\) before the first reset\(\)"):
        make().publish(torch.zeros(3, N))


def test_an_unsent_reward_reaches_every_receiver_masked():
    """``publish(rewards, sent)``: an agent that left the episode sends nothing; its entry is
    masked for every receiver (its own included) and its value, even NaN, is ignored."""
    ex = make(batch_size=2, noise=0.3)
    ex.reset()
    sent = torch.ones(2, N, dtype=torch.bool)
    sent[1, 3] = False
    rewards = torch.arange(2.0 * N).view(2, N)
    rewards[1, 3] = float("nan")
    ex.publish(rewards, sent)
    r, mask = ex.receive()
    assert bool(mask[0].all()) and bool(mask[1, :, :3].all())
    assert not bool(mask[1, :, 3].any())
    assert bool(torch.isfinite(r).all())
    # Sent rewards arrive as before: the own one exactly.
    assert r[1, 1, 0].item() == rewards[1, 0].item()  # receiver 1's own index is 0


def test_sent_must_be_a_bool_tensor_of_the_rewards_shape():
    ex = make(batch_size=2)
    ex.reset()
    with pytest.raises(ValueError, match=r"sent must be a bool tensor of shape \[2, 4\]"):
        ex.publish(torch.zeros(2, N), torch.ones(2, N))
