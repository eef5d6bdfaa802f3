"""Stochastic dynamics models with bias-variance meta-optimisation (dissertation chapter 3).

The losses are in :mod:`bumarl.dynamics.losses`, the data sets in :mod:`bumarl.dynamics.data`.
"""

from bumarl.dynamics.meta import (
    BetaMetaPolicy,
    MetaConfig,
    TwinMetaOptimizer,
    longterm_objective,
    weighted_objective,
)
from bumarl.dynamics.model import GaussianDynamicsModel
from bumarl.dynamics.trainer import ModelTrainer, TrainerConfig

__all__ = [
    "BetaMetaPolicy",
    "GaussianDynamicsModel",
    "MetaConfig",
    "ModelTrainer",
    "TrainerConfig",
    "TwinMetaOptimizer",
    "longterm_objective",
    "weighted_objective",
]
