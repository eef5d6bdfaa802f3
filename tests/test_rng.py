"""Seed derivation (``bumarl.rng.derive_seed``) and per-trial streams."""

from __future__ import annotations

import numpy as np

from bumarl.comm.exchange import COMM_STREAM
from bumarl.envs.wrappers import SHAPER_STREAM
from bumarl.rng import derive_seed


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
        assert isinstance(seed, int) and 0 <= seed <= 2**63 + 2**31


def test_trailing_zero_keys_are_ignored_so_each_use_takes_its_own_stream() -> None:
    # The trap the docstring names ...
    assert derive_seed(3, COMM_STREAM) == derive_seed(3, COMM_STREAM, 0)
    # ... which the wrapper's shaper seeds avoid by a stream of their own
    # (tests/envs/test_wrappers.py pins them to derive_seed(seed, SHAPER_STREAM, i)).
    assert SHAPER_STREAM != COMM_STREAM
