"""Learners and their feature extractors (reservoir, actor-critic)."""
