"""analysis: the paper's experiments, metrics, summary tables, figures and the fg-refine CLI."""

from .experiments import (
    DEFAULT_FRACTIONS,
    ColdStartResult,
    EnsembleResult,
    RunOptions,
    SweepResult,
    cold_start,
    cold_start_scenario,
    ensemble,
    malicious_sweep,
    reproduce,
    run_many,
    run_seeds,
)

__all__ = [
    "DEFAULT_FRACTIONS",
    "ColdStartResult",
    "RunOptions",
    "EnsembleResult",
    "SweepResult",
    "cold_start",
    "cold_start_scenario",
    "ensemble",
    "malicious_sweep",
    "reproduce",
    "run_many",
    "run_seeds",
]
