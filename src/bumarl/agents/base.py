"""The interface every learner implements (actor-critic now; PPO and DQN later), SPEC §3.

A learner serves ``G`` agents of one kind (one config, separate parameters) across ``B`` trials
advanced in lock-step, so every tensor is batch-first ``[B, G, ...]``. One episode reads::

    learner.reset(obs)                      # episode start: features, traces, exploration noise
    while not done:
        actions = learner.act()             # [B, G, act_dim] for the current observation
        next_obs, reward, done = env.step(actions)
        learner.update(reward, next_obs, terminated, active)

``terminated`` (no bootstrap) and ``active`` (False once a trial's episode has ended: that row
is left unchanged) are per trial, ``[B]``; a truncated episode bootstraps from ``next_obs``.
All randomness comes from a :class:`bumarl.rng.TrialRNG` drawn per trial at :meth:`reset`, so
that a batch of ``B`` trials makes the draws of ``B`` single runs.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from torch import Tensor


@runtime_checkable
class Learner(Protocol):
    """A batch of ``[B, G]`` learners stepped once per environment step."""

    batch_size: int
    n_groups: int

    def reset(self, obs: Tensor) -> None:
        """Start an episode at ``obs [B, G, obs_dim]``; draws the episode's exploration noise."""
        ...

    def act(self) -> Tensor:
        """Actions ``[B, G, act_dim]`` for the current observation (no state is changed)."""
        ...

    def update(
        self, reward: Tensor, next_obs: Tensor, terminated: Tensor, active: Tensor
    ) -> dict[str, Tensor]:
        """Learn from the transition just taken and move on to ``next_obs``.

        Args:
            reward: ``[B, G]`` reward of the transition (the utility, in bottom-up MARL).
            next_obs: ``[B, G, obs_dim]`` observation after the transition.
            terminated: ``[B]`` bool, True where ``next_obs`` is terminal (no bootstrap).
            active: ``[B]`` bool, False where the trial's episode had already ended; such rows
                are left unchanged.

        Returns:
            Per-step diagnostics, each ``[B, G]``, keyed by name.
        """
        ...

    def policy_scale(self) -> Tensor:
        """The current policy's scale ``[B, G]`` (for logging, Fig. 2.7)."""
        ...

    def state_dict(self) -> dict[str, Tensor]:
        """Every tensor of the learner's state, random generator states included."""
        ...

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        """Restore a :meth:`state_dict`; the learner then continues exactly as the saved one."""
        ...
