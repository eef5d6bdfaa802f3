"""Stochastic dynamics models with bias-variance meta-optimisation (dissertation chapter 3)."""
