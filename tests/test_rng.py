"""Seed derivation (``bumarl.rng.derive_seed``) and per-trial streams."""

from __future__ import annotations

import numpy as np
import torch

from bumarl.comm.exchange import COMM_STREAM
from bumarl.envs.wrappers import SHAPER_STREAM
from bumarl.rng import TrialRNG, derive_seed


def test_derive_seed_keeps_the_seeds_of_the_runs_reported() -> None:
    # Values of the form every earlier version computed (a float64 matrix product); a change
    # here changes every run's random draws.
    assert derive_seed(0) == 6375474604893067264
    assert derive_seed(0, 12) == 8583650314736861184
    assert derive_seed(7, 30, 3) == 3733205434210535936
    a, b = np.random.SeedSequence([5, 1, 2]).generate_state(2, dtype=np.uint32)
    assert derive_seed(5, 1, 2) == int(np.float64(int(a) * 2**31 + int(b)))
    for keys in [(), (1,), (2**40, 3)]:
        seed = derive_seed(123, *keys)
        assert isinstance(seed, int) and 0 <= seed < 2**63


def test_trailing_zero_keys_are_ignored_so_each_use_takes_its_own_stream() -> None:
    # The trap the docstring names ...
    assert derive_seed(3, COMM_STREAM) == derive_seed(3, COMM_STREAM, 0)
    # ... which the wrapper's shaper seeds avoid: none equals the exchange's generator seed,
    # whatever the number of agents.
    exchange = derive_seed(3, COMM_STREAM, 0)
    assert exchange not in {derive_seed(3, SHAPER_STREAM, i) for i in range(64)}


def test_trial_rng_draws_each_trial_from_its_own_generator() -> None:
    batched = TrialRNG(9, 3, stream=4).normal((5,))
    singles = [TrialRNG(9, 1, stream=4, trial_offset=b).normal((5,)) for b in range(3)]
    torch.testing.assert_close(batched, torch.cat(singles))
