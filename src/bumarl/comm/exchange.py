"""In-process reward exchange: what each agent receives of the others' scalar rewards.

Alg. 1 lines 8-13: every agent publishes its reward ``r_{i,t}``; at step ``t`` it receives the
previous step's rewards ``r~_{t-1} = r_{t-1} + eps``, ``eps ~ N(0, comm_noise^2)``, and
zeros at ``t = 0``. A message may be dropped with probability ``drop_prob``; what was not
received shows up as ``False`` in the mask, and the zeros of ``t = 0`` are masked too, so the
reward predictor never learns from a reward that was not sent. An agent knows its own reward
exactly: noise and drops apply to the others' rewards only.

Noise and drops are drawn for a whole episode at :meth:`RewardExchange.reset`, one generator
per trial, so that a batch of B trials equals B single runs stacked: first the noise
``normal([T, G, N])``, then ``uniform([T, G, N])``, whose entries below ``drop_prob`` drop
the message; entry ``k`` belongs to the rewards published at step ``k``.

Call order. :meth:`RewardExchange.receive` returns the rewards last published, so a step
receives before it publishes (Alg. 1 prints line 8, publish, before lines 9-13; received after
it, the delay would vanish). A dropped or unsent entry still carries a value behind its mask
(``r + eps``, or ``eps`` where nothing was sent); only the mask says whether to use it.

The messages are of the exchange's ``dtype`` and on its ``device``, the zeros of ``t = 0``
included: rewards published in another floating-point type are converted (the noise is drawn
in float32 whatever the type, so that a run's draws do not depend on it), and rewards on
another device are refused.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from bumarl.checks import (
    all_finite,
    check_float_dtype,
    check_input,
    check_positive_ints,
    check_self_index,
)
from bumarl.config import param, validate
from bumarl.rng import COMM_STREAM, TrialRNG

__all__ = ["COMM_STREAM", "CommConfig", "RewardExchange"]


@dataclass(frozen=True)
class CommConfig:
    """Communication channel between the agents (dissertation §2.4.2)."""

    # The upper bound keeps the float32 messages finite with room to spare: at 1e19 the noisy
    # rewards' squares overflow inside the predictor's NLL and the run fails midway; a noise a
    # million times the rewards' scale (the ball game's are in [-1, 1]) already carries none.
    noise: float = param(
        0.0, "standard deviation of the communication noise eps", low=0.0, high=1e6
    )
    drop_prob: float = param(
        0.0, "probability that one message (one reward to one agent) is lost", low=0.0, high=1.0
    )


class RewardExchange:
    """Delivers ``r~_{t-1}`` to ``G`` receiving agents for ``B`` trials.

    Args:
        self_index: for each receiver, the index of its own reward among the N.
        n_agents: N, the number of rewards published per step.
        max_steps: the longest episode, to draw an episode's noise in one go.
        dtype, device: of the messages (see the module docstring).
    """

    def __init__(
        self,
        batch_size: int,
        self_index: list[int],
        n_agents: int,
        max_steps: int,
        config: CommConfig,
        rng: TrialRNG,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
    ) -> None:
        validate(config)
        check_float_dtype(dtype)
        check_positive_ints(batch_size=batch_size, n_agents=n_agents, max_steps=max_steps)
        if len(rng) != batch_size:
            raise ValueError(f"rng must hold {batch_size} generators, got {len(rng)}")
        check_self_index(self_index, n_agents)
        self.config, self.rng = config, rng
        self.shape = (batch_size, len(self_index), n_agents)
        self.max_steps = max_steps
        self.dtype, self.device = dtype, torch.device(device)
        own = torch.zeros(len(self_index), n_agents, dtype=torch.bool, device=self.device)
        own[torch.arange(len(self_index)), torch.as_tensor(self_index)] = True
        self._own = own
        self._last: Tensor | None = None
        self._sent: Tensor | None = None
        self._t = 0
        # [B, T, G, N], drawn per episode by reset(); None before the first.
        self._noise: Tensor | None = None
        self._drop: Tensor | None = None

    def reset(self) -> None:
        """Episode start: forget the last rewards and draw this episode's noise and drops."""
        _, g, n = self.shape
        steps = (self.max_steps, g, n)
        # [B, T, G, N] per trial; drawn even when unused so that the streams do not depend on
        # the config (changing the noise level does not change which messages are dropped).
        noise = (self.rng.normal(steps) * self.config.noise).to(self.device, self.dtype)
        drop = (self.rng.uniform(steps) < self.config.drop_prob).to(self.device)
        if not all_finite(noise):
            raise ValueError(
                f"comm.noise={self.config.noise} overflows the exchange's {self.dtype}: lower "
                "it, or exchange the rewards in a wider floating-point type"
            )
        self._noise = torch.where(self._own, 0.0, noise)
        self._drop = drop & ~self._own
        self._last, self._sent, self._t = None, None, 0

    def publish(self, rewards: Tensor, sent: Tensor | None = None) -> None:
        """Rewards of step t ``[B, N]``, as every agent publishes its own (Alg. 1 line 8).

        ``sent [B, N]`` (bool; None: all) marks the rewards that were published: an agent that
        has left the episode sends nothing, and its entry reaches every receiver masked. The
        rewards of unsent entries are ignored (pass any finite value).
        """
        b, _, n = self.shape
        owner = (self.device, "the exchange's")
        # A non-finite reward is named below, entry by entry.
        check_input("rewards", rewards, (b, n), finite=False, device=owner)
        published = rewards
        if sent is not None:
            check_input("sent", sent, (b, n), boolean=True, device=owner)
            rewards = torch.where(sent, rewards, 0.0)  # keeps rewards.dtype
        if self._noise is None:
            raise RuntimeError(
                "publish() before the first reset(): call reset() at each episode start"
            )
        self._check_finite(rewards, "must be finite")
        if rewards.dtype != self.dtype:
            unconverted, rewards = rewards, rewards.to(self.dtype)
            self._check_finite(rewards, f"overflow the exchange's {self.dtype}", unconverted)
        if self._t >= self.max_steps:
            raise ValueError(f"publish called more than max_steps={self.max_steps} times")
        # A copy of the caller's tensor only where where/to have not made one already.
        self._last = rewards.clone() if rewards is published else rewards
        self._sent = None if sent is None else sent.clone()
        self._t += 1

    def _check_finite(self, rewards: Tensor, what: str, published: Tensor | None = None) -> None:
        """Raise ValueError naming the first non-finite entry of ``rewards [B, N]`` and the
        value published there (``published``, before a conversion; None: ``rewards``)."""
        if all_finite(rewards):
            return
        bad = (~torch.isfinite(rewards)).nonzero()[0].tolist()
        value = (rewards if published is None else published)[bad[0], bad[1]].item()
        raise ValueError(
            f"rewards {what}: trial {bad[0]}, agent {bad[1]} published {value} at step {self._t}"
        )

    def receive(self) -> tuple[Tensor, Tensor]:
        """``(r~_{t-1} [B, G, N], mask [B, G, N])`` (Alg. 1 lines 9-13)."""
        if self._last is None:
            zeros = torch.zeros(self.shape, dtype=self.dtype, device=self.device)
            return zeros, torch.zeros(self.shape, dtype=torch.bool, device=self.device)
        k = self._t - 1
        assert self._noise is not None and self._drop is not None  # publish() needs reset()
        r = self._last.unsqueeze(1) + self._noise[:, k]
        received = ~self._drop[:, k]
        if self._sent is not None:
            received = received & self._sent.unsqueeze(1)
        return r, received
