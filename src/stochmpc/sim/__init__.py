"""Simulation and Monte Carlo (executor-agnostic, seeded from SeedSequence children)."""

from .closed_loop import RunRecord, Scenario, noise_sequence, noise_sequences, simulate
from .montecarlo import MonteCarloResult, monte_carlo, run_batch
from .stats import clopper_pearson

__all__ = ["Scenario", "RunRecord", "simulate", "noise_sequence", "noise_sequences", "monte_carlo", "MonteCarloResult",
           "run_batch", "clopper_pearson"]
