"""Reward exchange between agents (only scalar rewards are shared)."""
