"""Optimisers (t-Adam)."""
