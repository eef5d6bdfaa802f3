"""Reward exchange between agents (only scalar rewards are shared)."""

from bumarl.comm.exchange import CommConfig, RewardExchange

__all__ = [
    "CommConfig",
    "RewardExchange",
]
