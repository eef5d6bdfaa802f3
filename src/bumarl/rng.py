"""Per-trial random streams, so that a batch of B trials makes the draws of B single runs.

Every trial ``b`` owns a ``torch.Generator`` seeded from ``(seed, b)`` through NumPy's
``SeedSequence``. Random numbers are drawn per trial in blocks (a whole episode's noise at its
start), so the Python loop over trials runs once per episode, never per step.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

# The stream numbers of every use of randomness, in one table so that no two share one (see
# derive_seed on why a shared number collides). Values are those the reported runs used.
SHAPER_SEED_STREAM, LEARNER_SEED_STREAM = 1, 2
"""Ball experiment: ``derive_seed(cfg.seed, stream)`` seeds the shapers' and learners' weights."""
ENV_STREAM, EXPLORATION_STREAM, COMM_STREAM = 10, 11, 12
"""Per-trial streams (:class:`TrialRNG`) of the ball's start height, the learners' exploration
noise, and the reward exchange's noise and drops (ball experiment and shaping wrapper)."""
WRAPPER_SHAPER_STREAM = 13
"""Shaping wrapper: ``derive_seed(seed, stream, i)`` seeds agent ``i``'s shaper (a bare agent
index ``i`` would give agent ``COMM_STREAM`` the seed of the exchange's generator)."""
MODEL_INIT_STREAM, POLICY_INIT_STREAM, ORDER_STREAM, ALPHA_STREAM = 30, 31, 32, 33
"""Chapter-3 trainer: per-trial streams of the models' and meta-policies' initial weights, the
minibatch order and the alpha samples."""
_STREAMS = [v for k, v in dict(globals()).items() if k.endswith("_STREAM")]  # every one above
assert len(set(_STREAMS)) == len(_STREAMS), "two uses of randomness share a stream number"


def derive_seed(seed: int, *keys: int) -> int:
    """A seed in ``[0, 2^63 + 2^31]`` derived from ``seed`` and integer ``keys`` (stable across
    platforms; ``torch.Generator.manual_seed`` takes up to ``2^64 - 1``).

    Two 32-bit words ``a, b`` of NumPy's ``SeedSequence([seed, *keys])`` give
    ``a * 2^31 + b`` rounded to float64 (53 significant bits), as every earlier version
    computed it (a NumPy matrix product promoted to float64): kept, so that the runs reported
    keep their seeds. Beware of ``SeedSequence``: it ignores trailing zero keys, so
    ``derive_seed(s, k) == derive_seed(s, k, 0)``. ``TrialRNG(s, n, stream)`` derives
    ``derive_seed(s, stream, b)`` for trial ``b = 0, 1, ...``, so no other use of the same
    ``s`` may take ``stream`` as its only key; each use takes a stream number of its own
    (or a seed of its own, as each batch of the chapter-3 experiments does).
    """
    a, b = np.random.SeedSequence([seed, *keys]).generate_state(2, dtype=np.uint32)
    return int(float(a) * 2.0**31 + float(b))


class TrialRNG:
    """One generator per trial; ``stream`` separates uses (env, policy, comm, ...)."""

    def __init__(
        self,
        seed: int,
        n_trials: int,
        stream: int,
        trial_offset: int = 0,
        trial_ids: Sequence[int] | None = None,
    ) -> None:
        """Generators for trials ``trial_offset + b``, or for the given ``trial_ids``.

        Two rows with the same trial id get identical streams (paired conditions).
        """
        ids = (
            list(trial_ids)
            if trial_ids is not None
            else range(trial_offset, trial_offset + n_trials)
        )
        if len(ids) != n_trials:
            raise ValueError(f"trial_ids must hold n_trials={n_trials} ids, got {len(ids)}")
        self.generators = [torch.Generator().manual_seed(derive_seed(seed, stream, b)) for b in ids]

    def __len__(self) -> int:
        return len(self.generators)

    def normal(self, shape: Sequence[int], dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """Standard normal draws ``[B, *shape]``, trial ``b`` from its own generator."""
        return torch.stack([torch.randn(*shape, generator=g, dtype=dtype) for g in self.generators])

    def uniform(self, shape: Sequence[int], dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """Uniform [0, 1) draws ``[B, *shape]``, trial ``b`` from its own generator."""
        return torch.stack([torch.rand(*shape, generator=g, dtype=dtype) for g in self.generators])

    def get_state(self) -> list[torch.Tensor]:
        return [g.get_state() for g in self.generators]

    def set_state(self, states: Sequence[torch.Tensor]) -> None:
        if len(states) != len(self.generators):
            raise ValueError(f"expected {len(self.generators)} generator states, got {len(states)}")
        for g, s in zip(self.generators, states, strict=True):
            g.set_state(s.clone())  # a view of stacked states crashes set_state
