"""Environments: batched cores (B games stepped at once) and PettingZoo facades."""

from bumarl.envs.ball import BallConfig, BallGame, ball_v0
from bumarl.envs.wrappers import RewardShapingWrapper

__all__ = [
    "BallConfig",
    "BallGame",
    "RewardShapingWrapper",
    "ball_v0",
]
