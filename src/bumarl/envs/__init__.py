"""Environments: batched cores (B games stepped at once) and PettingZoo facades."""
