"""Statistics, figures and reports computed from a run's CSVs."""
