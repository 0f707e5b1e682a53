"""Simulated pairwise measurements on real ground truth (the semi-real synchronisation benchmark)."""

from mdgd_pyg.sim.measurements import (
    MeasurementParams,
    SimulatedPairs,
    pair_errors,
    simulate_measurements,
    simulate_sigma,
    success_probability,
)

__all__ = [
    "MeasurementParams",
    "SimulatedPairs",
    "simulate_measurements",
    "simulate_sigma",
    "pair_errors",
    "success_probability",
]
