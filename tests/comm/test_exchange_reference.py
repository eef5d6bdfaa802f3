"""The reward exchange against an independent reference, draw for draw.

:class:`bumarl.comm.exchange.RewardExchange` is compared with :class:`RefExchange` below: both
get a :class:`bumarl.rng.TrialRNG` of the same seed on ``COMM_STREAM`` and the same published
rewards and ``sent`` masks (some agents unsent, as if they had left), over episodes of
``max_steps``, ``max_steps - 2`` and 1 steps, with and without noise and drops, every agent or a
subset as receivers. Each step's received mask must be equal, and so must the values behind a
True mask (exact equality, no tolerance). A batch of B trials is checked against B single
trials with the per-trial offsets, and two edge cases directly: an unsent reward is masked for
every receiver (its sender too), and ``reset`` mid-episode forgets the last rewards.

The reference was written from SPEC §1, Alg. 1 (lines 8-13) and the conventions documented in
:mod:`bumarl.comm.exchange`:

* at step t, ``receive()`` returns the rewards last published (``r~_{t-1}``) and is called
  before ``publish(r_t)``; zeros, all masked, at t = 0 and right after ``reset``;
* at ``reset``, per trial, ``normal([T, G, N])`` first, then ``uniform([T, G, N])``, both drawn
  whatever the noise and the drop probability; entry ``[k, g, j]`` belongs to the message of
  step k from agent j to receiver g, which is dropped where the uniform draw is below
  ``drop_prob``;
* an agent's own reward reaches it exactly (no noise, never dropped);
* the values behind a False mask are not compared.

Of the deliberate mistakes tried on the reference, this comparison catches a swapped draw order
(the uniform draws before the normal ones).
"""

from __future__ import annotations

import pytest
import torch
from tests._reference_exchange import RefExchange

from bumarl.comm.exchange import COMM_STREAM, CommConfig, RewardExchange
from bumarl.rng import TrialRNG

pytestmark = pytest.mark.usefixtures("one_thread")


def _episode_len(ep, T):
    return [T, T - 2, 1][ep % 3]


def _run(B, self_index, N, T, noise, drop, seed, trial_offset=0, episodes=4, gen_seed=0):
    lib = RewardExchange(
        B,
        self_index,
        N,
        T,
        CommConfig(noise=noise, drop_prob=drop),
        TrialRNG(seed, B, COMM_STREAM, trial_offset=trial_offset),
    )
    ref = RefExchange(
        B, self_index, N, T, noise, drop, TrialRNG(seed, B, COMM_STREAM, trial_offset=trial_offset)
    )
    g = torch.Generator().manual_seed(gen_seed)
    n_received = 0
    for ep in range(episodes):
        lib.reset()
        ref.reset()
        for t in range(_episode_len(ep, T)):
            (lv, lm), (rv, rm) = lib.receive(), ref.receive()
            assert lv.shape == (B, len(self_index), N) and lm.dtype == torch.bool
            assert torch.equal(lm, rm), (ep, t, lm, rm)
            assert torch.equal(torch.where(lm, lv, 0.0), torch.where(rm, rv, 0.0)), (ep, t, lv, rv)
            if t == 0:
                assert not lm.any() and torch.equal(lv, torch.zeros_like(lv))
            n_received += int(lm.sum())
            r = torch.randn(B, N, generator=g)
            sent = torch.rand(B, N, generator=g) > 0.25  # some agents "left"
            lib.publish(r, sent)
            ref.publish(r, sent)
    return n_received


@pytest.mark.parametrize("noise,drop", [(0.0, 0.0), (0.5, 0.0), (0.0, 0.4), (0.7, 0.3), (2.0, 1.0)])
def test_exchange_matches_reference(noise, drop):
    n_received = _run(B=3, self_index=[0, 2, 1], N=3, T=6, noise=noise, drop=drop, seed=11)
    assert n_received > 0  # own rewards get through even at drop_prob = 1


def test_exchange_subset_receivers():
    assert _run(B=2, self_index=[3, 1], N=4, T=5, noise=0.3, drop=0.5, seed=4) > 0


def test_exchange_trial_offset():
    _run(B=2, self_index=[1, 0], N=2, T=4, noise=0.6, drop=0.4, seed=9, trial_offset=5)


def test_batch_equals_stacked_singles():
    comm = CommConfig(noise=0.5, drop_prob=0.3)
    lib3 = RewardExchange(3, [0, 1], 2, 5, comm, TrialRNG(7, 3, COMM_STREAM))
    singles = [
        RewardExchange(1, [0, 1], 2, 5, comm, TrialRNG(7, 1, COMM_STREAM, trial_offset=b))
        for b in range(3)
    ]
    g = torch.Generator().manual_seed(1)
    for _ in range(3):
        lib3.reset()
        for s in singles:
            s.reset()
        for _ in range(5):
            v3, m3 = lib3.receive()
            for b, s in enumerate(singles):
                v1, m1 = s.receive()
                assert torch.equal(m3[b : b + 1], m1) and torch.equal(v3[b : b + 1], v1)
            r = torch.randn(3, 2, generator=g)
            sent = torch.rand(3, 2, generator=g) > 0.2
            lib3.publish(r, sent)
            for b, s in enumerate(singles):
                s.publish(r[b : b + 1], sent[b : b + 1])


def test_unsent_entry_masked_for_every_receiver_including_self():
    ex = RewardExchange(1, [0, 1, 2], 3, 4, CommConfig(), TrialRNG(0, 1, COMM_STREAM))
    ex.reset()
    ex.receive()
    ex.publish(torch.tensor([[1.0, 2.0, 3.0]]), torch.tensor([[True, False, True]]))
    _, m = ex.receive()
    assert m[0, :, 1].tolist() == [False, False, False]
    assert m[0, :, 0].all() and m[0, :, 2].all()


def test_reset_mid_episode_forgets_last_rewards():
    ex = RewardExchange(1, [0, 1], 2, 4, CommConfig(noise=0.3), TrialRNG(0, 1, COMM_STREAM))
    ex.reset()
    ex.receive()
    ex.publish(torch.ones(1, 2))
    ex.reset()
    v, m = ex.receive()
    assert not m.any() and torch.equal(v, torch.zeros_like(v))
