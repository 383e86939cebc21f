"""Figures of the experiments. ``plot_*`` functions draw on the axes they are given; the
``*_figure`` wrappers make a ``matplotlib.figure.Figure`` (no pyplot, no GUI) to save or show."""

from __future__ import annotations

import numpy as np
import pandas as pd
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from fg_refine import FgRefineError

__all__ = [
    "plot_snapshot",
    "plot_ensemble",
    "plot_sweep",
    "plot_cold_start",
    "plot_recovery",
    "snapshot_figure",
    "ensemble_figure",
    "sweep_figure",
    "cold_start_figure",
    "plot_own_fix",
    "own_fix_figure",
    "plot_gap",
    "gap_figure",
]

LOCAL = "tab:orange"
REFINED = "tab:blue"


def plot_snapshot(axes, rows: pd.DataFrame, epoch: int | None = None) -> int:
    """Paper Fig. 2: XY, XZ and YZ projections of truth, local fix and refined position of every
    UAV at ``epoch`` (default: the last), malicious UAVs marked. ``axes``: three axes."""
    if epoch is None:
        epoch = int(rows["epoch"].max())
    at = rows[rows["epoch"] == epoch]
    if at.empty:
        raise FgRefineError(f"epoch {epoch} is not in these rows (epochs "
                            f"{int(rows['epoch'].min())}-{int(rows['epoch'].max())})")
    bad = ~at["honest"].to_numpy()
    for ax, (a, b) in zip(axes, [("x", "y"), ("x", "z"), ("y", "z")], strict=True):
        ax.scatter(at[f"truth_{a}"], at[f"truth_{b}"], marker="o", facecolors="none",
                   edgecolors="k", s=50, label="truth")
        ax.scatter(at[f"local_{a}"], at[f"local_{b}"], marker="x", color=LOCAL, s=30,
                   label="local fix")
        ax.scatter(at[f"refined_{a}"], at[f"refined_{b}"], marker="+", color=REFINED, s=60,
                   label="refined")
        if bad.any():
            ax.scatter(at[f"truth_{a}"][bad], at[f"truth_{b}"][bad], marker="s",
                       facecolors="none", edgecolors="red", s=120, label="malicious")
        good = at[~bad]
        segments = np.stack([good[[f"truth_{a}", f"truth_{b}"]].to_numpy(),
                             good[[f"refined_{a}", f"refined_{b}"]].to_numpy()], axis=1)
        ax.add_collection(LineCollection(segments, colors=REFINED, linewidths=0.6, alpha=0.6))
        ax.set_xlabel(f"{a} (m)")
        ax.set_ylabel(f"{b} (m)")
        ax.set_aspect("equal", adjustable="datalim")
    axes[0].legend(loc="best", fontsize=7)
    return epoch


def _band(ax, epochs_df: pd.DataFrame, prefix: str, label: str, color: str, x: str = "epoch"):
    ax.plot(epochs_df[x], epochs_df[f"{prefix}_mean"], color=color, marker="o", ms=3, label=label)
    ax.fill_between(epochs_df[x], epochs_df[f"{prefix}_p10"], epochs_df[f"{prefix}_p90"],
                    color=color, alpha=0.2, label=f"{label} P10-P90")


def plot_ensemble(ax, epochs_df: pd.DataFrame) -> None:
    """Paper Fig. 3: mean honest error per epoch with P10-P90 bands, local vs refined."""
    _band(ax, epochs_df, "local", "local", LOCAL)
    _band(ax, epochs_df, "refined", "refined", REFINED)
    ax.set_xlabel("epoch")
    ax.set_ylabel("mean 3D error of honest UAVs (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def plot_sweep(ax, table: pd.DataFrame) -> None:
    """Paper Fig. 4: final-epoch honest error vs malicious fraction, trust vs no trust, bands
    (a centralized preset's sweep has its own arm alone, drawn as ``trust``)."""
    for arm, color, label in (("no_trust", LOCAL, "no trust"), ("trust", REFINED, "trust")):
        part = table[table["arm"] == arm].sort_values("fraction")
        if part.empty:
            continue
        pct = 100 * part["fraction"]
        ax.plot(pct, part["mean"], marker="o", color=color, label=label)
        ax.fill_between(pct, part["p10"], part["p90"], color=color, alpha=0.2)
    ax.set_xlabel("malicious UAVs (%)")
    ax.set_ylabel("final-epoch mean honest error (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def plot_cold_start(ax, epochs_df: pd.DataFrame, cold_epochs: int = 10) -> None:
    """The cohort's mean error per epoch (bands over runs), baseline vs refined."""
    _band(ax, epochs_df, "baseline", "baseline (local only)", LOCAL)
    _band(ax, epochs_df, "refined", "refined", REFINED)
    ax.axvspan(-0.5, cold_epochs - 0.5, color="grey", alpha=0.1, label="cohort without fix")
    ax.set_xlabel("epoch")
    ax.set_ylabel("cohort mean 3D error (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def plot_recovery(ax, runs_df: pd.DataFrame) -> None:
    """Distribution of the recovery epoch over runs (never-recovered runs counted at the right)."""
    cols = (("recovery_baseline", LOCAL, "baseline"), ("recovery_refined", REFINED, "refined"))
    finite = np.concatenate([runs_df[c].dropna().to_numpy() for c, _, _ in cols])
    top = int(finite.max()) + 2 if finite.size else 12
    bins = np.arange(int(finite.min()) if finite.size else 10, top + 1) - 0.5
    for col, color, label in cols:
        values = runs_df[col].to_numpy()
        never = int(np.isnan(values).sum())
        # one filled outline per series, not a patch per bin (the same picture, drawn faster)
        ax.hist(values[np.isfinite(values)], bins=bins, color=color, alpha=0.5,
                histtype="stepfilled", label=f"{label} (never: {never})")
    ax.set_xlabel("recovery epoch")
    ax.set_ylabel("runs")
    ax.legend(fontsize=8)


def snapshot_figure(rows: pd.DataFrame, epoch: int | None = None) -> Figure:
    fig = Figure(figsize=(13, 4.4))
    # fixed margins: a layout engine would draw every figure twice
    fig.subplots_adjust(left=0.05, right=0.99, bottom=0.12, top=0.88, wspace=0.25)
    axes = fig.subplots(1, 3)
    shown = plot_snapshot(axes, rows, epoch)
    seed = int(rows["seed"].iloc[0])
    fig.suptitle(f"Snapshot at epoch {shown} (seed {seed})")
    return fig


def _one_axes_figure(plot, data, title: str) -> Figure:
    fig = Figure(figsize=(7, 4.4))
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.12, top=0.91)
    ax = fig.subplots()
    plot(ax, data)
    ax.set_title(title)
    return fig


def ensemble_figure(epochs_df: pd.DataFrame, title: str = "") -> Figure:
    return _one_axes_figure(plot_ensemble, epochs_df,
                            title or "Ensemble: honest UAVs, mean and P10-P90 over runs")


def sweep_figure(table: pd.DataFrame, title: str = "") -> Figure:
    return _one_axes_figure(plot_sweep, table,
                            title or "Malicious sweep: final epoch, mean and P10-P90 over runs")


def cold_start_figure(epochs_df: pd.DataFrame, runs_df: pd.DataFrame,
                      cold_epochs: int = 10) -> Figure:
    fig = Figure(figsize=(12, 4.4))
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.12, top=0.91, wspace=0.18)
    ax1, ax2 = fig.subplots(1, 2, gridspec_kw={"width_ratios": [2, 1]})
    plot_cold_start(ax1, epochs_df, cold_epochs)
    plot_recovery(ax2, runs_df)
    ax1.set_title("Cold-start cohort")
    ax2.set_title("Recovery epoch")
    return fig


def plot_own_fix(ax, epochs_df: pd.DataFrame, fraction: float) -> None:
    """The own-fix experiment at one victim ``fraction``: per preset the victims' mean refined
    error over epochs (solid) and the other honest UAVs' (dotted); the victims' spoofed fix
    (dashed, black), which is what they would have without cooperation."""
    at = epochs_df[np.isclose(epochs_df["fraction"], fraction)]
    if at.empty:
        raise FgRefineError(f"fraction {fraction} is not in these rows")
    for k, (preset, group) in enumerate(at.groupby("preset", sort=False)):
        color = f"C{k}"
        ax.plot(group["epoch"], group["victim_refined_m"], color=color,
                label=f"{preset}: victims")
        ax.plot(group["epoch"], group["honest_refined_m"], color=color, linestyle=":",
                label=f"{preset}: other honest UAVs")
    first = at[at["preset"] == at["preset"].iloc[0]]
    if first["victim_fix_m"].notna().any():
        ax.plot(first["epoch"], first["victim_fix_m"], color="k", linestyle="--",
                label="victims' own fix")
    ax.set_xlabel("epoch")
    ax.set_ylabel("mean 3D error (m)")
    ax.legend(fontsize=8)


def own_fix_figure(epochs_df: pd.DataFrame, fraction: float | None = None) -> Figure:
    """:func:`plot_own_fix` at ``fraction`` (default: the largest)."""
    if fraction is None:
        fraction = float(epochs_df["fraction"].max())
    attack = str(epochs_df["attack"].iloc[0])
    return _one_axes_figure(lambda ax, df: plot_own_fix(ax, df, fraction), epochs_df,
                            f"{attack}: {fraction:.0%} of the UAVs are victims")


def plot_gap(ax, table: pd.DataFrame) -> None:
    """Per preset the honest UAVs' RMS error over epochs (``analysis.compare.gap_by_epoch``),
    the fix's (dashed) and the swarm's posterior Cramer-Rao bound (black): how far each method
    is from what the swarm's data allow."""
    for k, (preset, group) in enumerate(table.groupby("preset", sort=False)):
        ax.plot(group["epoch"], group["rmse_m"], color=f"C{k}", marker=".", label=preset)
    first = table[table["preset"] == table["preset"].iloc[0]]
    ax.plot(first["epoch"], first["local_rmse_m"], color="grey", linestyle="--", label="fix")
    ax.plot(first["epoch"], first["pcrlb_m"], color="k", linewidth=2,
            label="posterior bound (sim.bound)")
    ax.set_xlabel("epoch")
    ax.set_ylabel("RMS 3D error of honest UAVs (m)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)


def gap_figure(table: pd.DataFrame, title: str = "") -> Figure:
    """:func:`plot_gap` in a figure of its own."""
    return _one_axes_figure(plot_gap, table, title or "each method against the swarm's bound")
