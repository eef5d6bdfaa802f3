"""The reward exchange's independent reference (SPEC §1, Alg. 1 lines 8-13), shared by
tests/comm/test_exchange_reference.py and tests/envs/test_wrappers_reference.py."""

from __future__ import annotations

import torch


class RefExchange:
    """``r~_{t-1}`` for ``len(self_index)`` receivers of ``N`` rewards in ``B`` trials."""

    def __init__(self, B, self_index, N, T, noise, drop_prob, rng):
        self.B, self.G, self.N, self.T = B, len(self_index), N, T
        self.self_index = list(self_index)
        self.noise, self.drop_prob, self.rng = float(noise), float(drop_prob), rng

    def reset(self):
        # one generator per trial; a whole episode drawn at once, [B, T, G, N]
        self.eps = self.rng.normal([self.T, self.G, self.N])
        u = self.rng.uniform([self.T, self.G, self.N])
        self.dropped = u < self.drop_prob
        for g, i in enumerate(self.self_index):  # own reward exact
            self.eps[:, :, g, i] = 0.0
            self.dropped[:, :, g, i] = False
        self.k = 0  # steps published this episode
        self.last = None  # (rewards [B, N], sent [B, N], step) of the last publish

    def publish(self, rewards, sent):
        self.last = (torch.as_tensor(rewards).clone(), sent.clone(), self.k)
        self.k += 1

    def receive(self):
        if self.last is None:  # t = 0 (also right after reset): zeros, all masked
            shape = (self.B, self.G, self.N)
            return torch.zeros(shape), torch.zeros(shape, dtype=torch.bool)
        r, sent, k = self.last
        val = r[:, None, :] + self.noise * self.eps[:, k]
        mask = sent[:, None, :] & ~self.dropped[:, k]
        return val, mask
