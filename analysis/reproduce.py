"""The published numbers (paper-scenario.md) and the table that sets a reproduction beside them."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from .experiments import ColdStartResult, EnsembleResult, SweepResult

__all__ = ["PUBLISHED", "paper_comparison", "spread_table"]

#: Every number the paper publishes for its three experiments (metres, % of runs, epochs).
PUBLISHED: dict[str, float] = {
    "ensemble_epoch0_local_m": 14.78,
    "ensemble_epoch0_refined_m": 10.55,
    "cold_start_cold_baseline_m": 9.37,
    "cold_start_cold_refined_m": 8.86,
    "cold_start_cold_better_pct": 58.0,
    "cold_start_post_baseline_m": 4.54,
    "cold_start_post_refined_m": 4.04,
    "cold_start_post_better_pct": 99.0,
    "cold_start_post_baseline_p10_m": 3.47,
    "cold_start_post_baseline_p90_m": 5.56,
    "cold_start_post_refined_p10_m": 3.14,
    "cold_start_post_refined_p90_m": 4.93,
    "cold_start_recovered_baseline_pct": 87.0,
    "cold_start_recovered_refined_pct": 97.0,
    "cold_start_recovery_median_baseline_epoch": 10.0,
    "cold_start_recovery_median_refined_epoch": 10.0,
    "cold_start_recovery_p90_baseline_epoch": 20.0,
    "cold_start_recovery_p90_refined_epoch": 19.0,
    "sweep_no_trust_0pct_m": 4.44,
    "sweep_no_trust_40pct_m": 6.99,
    "sweep_trust_40pct_m": 5.19,
    "sweep_trust_50pct_p10_m": 3.25,
    "sweep_trust_50pct_p90_m": 6.71,
}


def _sweep_value(sweep: SweepResult, fraction: float, arm: str, column: str) -> float:
    t = sweep.table
    hit = t[(abs(t["fraction"] - fraction) < 1e-9) & (t["arm"] == arm)]
    return float(hit[column].iloc[0]) if len(hit) else float("nan")


def paper_comparison(ens: EnsembleResult, cold: ColdStartResult,
                     sweep: SweepResult) -> pd.DataFrame:
    """quantity, published, reproduced: one row per published number. Recovered runs are given
    as a percentage of runs (the paper's counts are out of 100 runs)."""
    e0 = ens.epochs[ens.epochs["epoch"] == ens.epochs["epoch"].min()].iloc[0]
    s = cold.summary.set_index("metric")
    n_runs = len(cold.runs)
    got = {
        "ensemble_epoch0_local_m": e0["local_mean"],
        "ensemble_epoch0_refined_m": e0["refined_mean"],
        "cold_start_cold_baseline_m": s.loc["cold_mean", "baseline"],
        "cold_start_cold_refined_m": s.loc["cold_mean", "refined"],
        "cold_start_cold_better_pct": s.loc["better_pct_cold", "refined"],
        "cold_start_post_baseline_m": s.loc["post_mean", "baseline"],
        "cold_start_post_refined_m": s.loc["post_mean", "refined"],
        "cold_start_post_better_pct": s.loc["better_pct_post", "refined"],
        "cold_start_post_baseline_p10_m": s.loc["post_p10", "baseline"],
        "cold_start_post_baseline_p90_m": s.loc["post_p90", "baseline"],
        "cold_start_post_refined_p10_m": s.loc["post_p10", "refined"],
        "cold_start_post_refined_p90_m": s.loc["post_p90", "refined"],
        "cold_start_recovered_baseline_pct": 100.0 * s.loc["recovered_runs", "baseline"] / n_runs,
        "cold_start_recovered_refined_pct": 100.0 * s.loc["recovered_runs", "refined"] / n_runs,
        "cold_start_recovery_median_baseline_epoch": s.loc["recovery_median", "baseline"],
        "cold_start_recovery_median_refined_epoch": s.loc["recovery_median", "refined"],
        "cold_start_recovery_p90_baseline_epoch": s.loc["recovery_p90", "baseline"],
        "cold_start_recovery_p90_refined_epoch": s.loc["recovery_p90", "refined"],
        "sweep_no_trust_0pct_m": _sweep_value(sweep, 0.0, "no_trust", "mean"),
        "sweep_no_trust_40pct_m": _sweep_value(sweep, 0.4, "no_trust", "mean"),
        "sweep_trust_40pct_m": _sweep_value(sweep, 0.4, "trust", "mean"),
        "sweep_trust_50pct_p10_m": _sweep_value(sweep, 0.5, "trust", "p10"),
        "sweep_trust_50pct_p90_m": _sweep_value(sweep, 0.5, "trust", "p90"),
    }
    return pd.DataFrame([(q, PUBLISHED[q], float(got[q])) for q in PUBLISHED],
                        columns=["quantity", "published", "reproduced"])


def spread_table(comparisons: Sequence[pd.DataFrame]) -> pd.DataFrame:
    """Set several reproductions (``paper_comparison`` tables of different master seeds) beside
    the published numbers: per quantity the mean, standard deviation (ddof=1), min and max over
    the reproductions, and whether the published value lies within three standard deviations of
    their mean (``within_3sd``)."""
    if len(comparisons) < 2:
        raise ValueError(f"need at least two reproductions, got {len(comparisons)}")
    stacked = pd.concat([c.assign(rep=k) for k, c in enumerate(comparisons)], ignore_index=True)
    out = []
    for quantity, group in stacked.groupby("quantity", sort=False):
        values = group["reproduced"].to_numpy(dtype=float)
        published = float(group["published"].iloc[0])
        mean = float(np.mean(values))
        sd = float(np.std(values, ddof=1))
        out.append((quantity, published, mean, sd, float(values.min()), float(values.max()),
                    abs(published - mean) <= 3.0 * sd))
    return pd.DataFrame(out, columns=["quantity", "published", "mean", "sd", "min", "max",
                                      "within_3sd"])
