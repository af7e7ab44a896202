"""Hydra launcher for `python -m pipeline run -m ...`: the jobs run concurrently (pipeline/sweep/)."""
