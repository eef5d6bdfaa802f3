"""Learners and their feature extractors (reservoir, actor-critic)."""

from bumarl.agents.actor_critic import ActorCritic, ActorCriticConfig
from bumarl.agents.base import Learner
from bumarl.agents.reservoir import EchoStateNetwork, ReservoirConfig

__all__ = [
    "ActorCritic",
    "ActorCriticConfig",
    "EchoStateNetwork",
    "Learner",
    "ReservoirConfig",
]
