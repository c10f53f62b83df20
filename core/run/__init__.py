"""Running an optimisation: the optimizer, the run folder and its artifacts, task metrics."""
