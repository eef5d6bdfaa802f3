"""Reward shaping for bottom-up MARL (dissertation chapter 2, Alg. 1 lines 14-19).

The four components and the shaper that composes them; the equations as pure batched
functions are in :mod:`bumarl.shaping.functional`.
"""

from bumarl.shaping.bonus import BonusConfig, ExplorationBonus, bonus_step
from bumarl.shaping.interests import InterestConfig, InterestEstimator, interest_step
from bumarl.shaping.predictor import PredictorConfig, RewardPredictor
from bumarl.shaping.shaper import RewardShaper, ShaperConfig, ShapingOutput

__all__ = [
    "BonusConfig",
    "ExplorationBonus",
    "InterestConfig",
    "InterestEstimator",
    "PredictorConfig",
    "RewardPredictor",
    "RewardShaper",
    "ShaperConfig",
    "ShapingOutput",
    "bonus_step",
    "interest_step",
]
