"""bumarl: bottom-up multi-agent reinforcement learning.

Chapter 2 of the dissertation: each agent shares only scalar rewards, learns a Student-t
predictor of everybody's reward from its own state, estimates its interests in the others and
pools them into a utility that any single-agent learner maximises (:mod:`bumarl.shaping`).
Chapter 3: Gaussian dynamics models trained with bias-variance losses whose trade-off is
meta-optimised during training (:mod:`bumarl.dynamics`).
"""

__version__ = "0.1.0"
