"""Optimisers (t-Adam)."""

from bumarl.optim.tadam import TAdam

__all__ = [
    "TAdam",
]
