"""Reward shaping for bottom-up MARL (dissertation chapter 2, Alg. 1 lines 14-19)."""
