"""Experiments of the dissertation and the runner that writes the results contract."""
