"""analysis: the paper's experiments, metrics, summary tables, figures and the fg-refine CLI.

The experiment functions below are imported from ``analysis.experiments`` on first use, so that
a process-pool worker, which needs ``analysis.chunks`` alone, does not import pandas.
"""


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


def __getattr__(name: str):
    if name in __all__:
        from . import experiments

        return getattr(experiments, name)
    raise AttributeError(f"module 'analysis' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
