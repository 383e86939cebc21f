"""Metrics of the published experiments on tidy run tables (paper-scenario.md, "Metrics").

All errors are 3D Euclidean errors in metres. Percentiles are numpy's linear-interpolation
percentiles over runs.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

__all__ = [
    "honest_epoch_means",
    "band",
    "per_epoch_band",
    "cohort_epoch_means",
    "window_means",
    "better_share",
    "recovery_epochs",
    "final_epoch_errors",
    "detection_by_epoch",
    "first_detection_epochs",
    "anees_by_epoch",
    "efficiency_by_epoch",
]


def honest_epoch_means(rows: pd.DataFrame) -> pd.DataFrame:
    """Per (run, epoch): mean local error of honest UAVs with a fix (``local_err``) and mean
    refined error of all honest UAVs (``refined_err``)."""
    honest = rows[rows["honest"]]
    grouped = honest.groupby(["run", "epoch"], sort=True)
    return pd.DataFrame({
        "local_err": grouped["local_err"].mean(),  # NaN (missing fixes) are skipped
        "refined_err": grouped["refined_err"].mean(),
    }).reset_index()


def band(values: pd.Series | np.ndarray) -> tuple[float, float, float]:
    """(mean, P10, P90) of finite values; NaNs are left out, all-NaN gives NaNs."""
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return (float("nan"),) * 3
    p10, p90 = np.percentile(x, [10, 90])
    return float(x.mean()), float(p10), float(p90)


def per_epoch_band(per_run: pd.DataFrame, columns: dict[str, str]) -> pd.DataFrame:
    """Per epoch, mean / P10 / P90 over runs of each column: ``columns`` maps a column of
    ``per_run`` to the prefix of its three output columns (``<prefix>_mean`` ...)."""
    out = []
    for epoch, group in per_run.groupby("epoch", sort=True):
        row: dict[str, float] = {"epoch": int(epoch)}
        for col, prefix in columns.items():
            row[f"{prefix}_mean"], row[f"{prefix}_p10"], row[f"{prefix}_p90"] = band(group[col])
        out.append(row)
    return pd.DataFrame(out)


def cohort_epoch_means(rows: pd.DataFrame) -> pd.DataFrame:
    """Per (run, epoch): the cohort's mean baseline error and mean refined error."""
    members = rows[rows["cohort"]]
    grouped = members.groupby(["run", "epoch"], sort=True)
    return pd.DataFrame({
        "baseline_err": grouped["baseline_err"].mean(),
        "refined_err": grouped["refined_err"].mean(),
    }).reset_index()


def window_means(per_run_epoch: pd.DataFrame, first: int, last: int, columns) -> pd.DataFrame:
    """Per run, the mean of each column over epochs first..last (inclusive)."""
    inside = per_run_epoch[(per_run_epoch["epoch"] >= first) & (per_run_epoch["epoch"] <= last)]
    return inside.groupby("run", sort=True)[list(columns)].mean().reset_index()


def better_share(candidate: pd.Series, reference: pd.Series) -> float:
    """Percentage of runs in which ``candidate`` < ``reference`` (aligned by position)."""
    c = np.asarray(candidate, dtype=float)
    r = np.asarray(reference, dtype=float)
    if c.size == 0:
        return float("nan")
    return float(100.0 * np.mean(c < r))


def recovery_epochs(per_run_epoch: pd.DataFrame, column: str, start: int = 10,
                    threshold_m: float = 5.0, hold: int = 3) -> pd.Series:
    """Per run, the first epoch t >= start with error <= threshold_m at t, t+1, ..., t+hold-1
    (``column`` of ``per_run_epoch``); NaN for runs that never recover."""
    out = {}
    for run_id, group in per_run_epoch.groupby("run", sort=True):
        series = group.sort_values("epoch")
        epochs = series["epoch"].to_numpy()
        ok = series[column].to_numpy() <= threshold_m
        found = float("nan")
        for k in range(len(epochs) - hold + 1):
            if epochs[k] >= start and ok[k:k + hold].all():
                found = float(epochs[k])
                break
        out[run_id] = found
    return pd.Series(out, name=f"{column}_recovery", dtype=float)


def final_epoch_errors(rows: pd.DataFrame) -> pd.Series:
    """Per run, the mean refined error of honest UAVs at the last epoch."""
    last = rows["epoch"].max()
    final = rows[(rows["epoch"] == last) & rows["honest"]]
    return final.groupby("run", sort=True)["refined_err"].mean()


def detection_by_epoch(rows: pd.DataFrame) -> pd.DataFrame:
    """Per epoch, over all honest UAVs and runs: how the flagged set compares with the truly
    malicious neighbours that selection kept.

    precision = flagged malicious / flagged, recall = flagged malicious / malicious selected,
    f1 = 2 P R / (P + R), false_flag_rate = flagged honest / honest selected (NaN where the
    denominator is 0).
    """
    h = rows[rows["honest"]]
    g = h.groupby("epoch", sort=True)[["n_flagged", "n_flagged_malicious", "n_selected",
                                       "n_selected_malicious"]].sum()
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = g["n_flagged_malicious"] / g["n_flagged"]
        recall = g["n_flagged_malicious"] / g["n_selected_malicious"]
        f1 = 2 * precision * recall / (precision + recall)
        honest_sel = g["n_selected"] - g["n_selected_malicious"]
        false_flags = (g["n_flagged"] - g["n_flagged_malicious"]) / honest_sel
    out = pd.DataFrame({"precision": precision, "recall": recall, "f1": f1,
                        "false_flag_rate": false_flags})
    return out.replace([np.inf, -np.inf], np.nan).reset_index()


def first_detection_epochs(rows: pd.DataFrame) -> pd.Series:
    """Per run, the first epoch in which some honest UAV flags a truly malicious neighbour
    (NaN if none ever does)."""
    h = rows[rows["honest"]]
    hits = h[h["n_flagged_malicious"] > 0].groupby("run")["epoch"].min()
    return hits.reindex(sorted(rows["run"].unique())).astype(float)


def anees_by_epoch(rows: pd.DataFrame, confidence: float = 0.95) -> pd.DataFrame:
    """Per epoch, the average NEES of the honest refined estimates and its two-sided chi-square
    band: if the M estimates are consistent, M * ANEES ~ chi2(3 M), so ANEES lies in
    [chi2.ppf(a/2, 3M) / M, chi2.ppf(1 - a/2, 3M) / M] with probability ``confidence``."""
    from scipy.stats import chi2

    h = rows[rows["honest"] & np.isfinite(rows["refined_nees"])]
    g = h.groupby("epoch", sort=True)["refined_nees"]
    count = g.count()
    alpha = 1.0 - confidence
    return pd.DataFrame({
        "anees": g.mean(),
        "low": chi2.ppf(alpha / 2, 3 * count) / count,
        "high": chi2.ppf(1 - alpha / 2, 3 * count) / count,
        "count": count,
    }).reset_index()


def efficiency_by_epoch(rows: pd.DataFrame) -> pd.DataFrame:
    """Per epoch, the honest refined RMSE against the Cramer-Rao bound of the same problems
    (rows whose bound is finite): rmse_m, crlb_m = sqrt(mean CRLB trace), their ratio, and the
    same with neighbour position uncertainty (``*_nbunc``); and against the swarm's posterior
    bound over time (sim.bound), over all honest rows where it exists: pcrlb_m,
    ratio_pcrlb."""
    h = rows[rows["honest"]]
    out = []
    for epoch, part in h.groupby("epoch", sort=True):
        fin = np.isfinite(part["crlb_trace_m2"]) & np.isfinite(part["crlb_nbunc_trace_m2"])
        p = part[fin]
        rmse = float(np.sqrt(np.mean(p["refined_err"] ** 2))) if len(p) else float("nan")
        crlb = float(np.sqrt(p["crlb_trace_m2"].mean())) if len(p) else float("nan")
        unc = float(np.sqrt(p["crlb_nbunc_trace_m2"].mean())) if len(p) else float("nan")
        q = part[np.isfinite(part["pcrlb_trace_m2"])]
        q_rmse = float(np.sqrt(np.mean(q["refined_err"] ** 2))) if len(q) else float("nan")
        pcrlb = float(np.sqrt(q["pcrlb_trace_m2"].mean())) if len(q) else float("nan")
        out.append((int(epoch), rmse, crlb, rmse / crlb, unc, rmse / unc, int(fin.sum()),
                    pcrlb, q_rmse / pcrlb))
    return pd.DataFrame(out, columns=["epoch", "rmse_m", "crlb_m", "ratio", "crlb_nbunc_m",
                                      "ratio_nbunc", "count", "pcrlb_m", "ratio_pcrlb"])
