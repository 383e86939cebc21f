"""Replays of real UWB recordings (sim.realdata) and their summary tables and figures.

MURP: the recorded truth and ranges of three quadrotors drive ``sim.run_many_lockstep`` (the
simulator's run loop and tidy table) with synthetic, seeded local fixes; each seed draws its own
fixes and initial states (and, with a spoofer, which vehicle spoofs). Plaza: one robot, four
beacons, ``sim.realdata.replay_plaza``.

Summary columns (``replay_summary.csv``, one row per trial and preset/method):
trial, preset, attack, runs, local_mean (m, mean error of the fix; dead reckoning on Plaza),
refined_mean, refined_p95 (m), honest_flag_rate (share of trust checks of honest neighbours that
flagged them; beacons on Plaza), honest_flag_rate_max (the worst receiving vehicle's rate).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

import fg_refine as fr
import sim
from sim import realdata as rd

from .experiments import run_seeds

__all__ = ["murp_scenario", "replay_murp", "murp_summary", "plaza_summary", "replay_plaza_all",
           "murp_error_figure", "murp_trajectory_figure", "plaza_figure", "SUMMARY_COLUMNS",
           "ReplayResult", "murp_replay", "plaza_replay"]

SUMMARY_COLUMNS = ["trial", "preset", "attack", "runs", "local_mean", "refined_mean",
                   "refined_p95", "honest_flag_rate", "honest_flag_rate_max"]


#: The per-axis speed bound (m/s) assumed for the MURP vehicles: their flight envelope (they stay
#: below 0.5 m/s), a platform parameter as a user would set it for their own vehicles;
#: docs/real-data.md shows the sweep over it (tuned on these trials: 0.5 is its best point with
#: the default preset of 2026-12-15, 1.0 was with the one before).
MURP_SPEED_LIMIT_MPS = 0.5

#: The per-axis speed limit (m/s) of the published world, for which the default's speeds are set.
PUBLISHED_SPEED_LIMIT_MPS = sim.Scenario.paper().motion.speed_clip_mps


def murp_scenario(epochs: int, preset: str, fix_sigma_m: float = 1.0, spoofer: bool = False,
                  spoof_box_m: float = 3.0, n_vehicles: int = 3,
                  speed_limit_mps: float = MURP_SPEED_LIMIT_MPS) -> sim.Scenario:
    """The scenario of a MURP replay: fixes truth + N(0, fix_sigma_m^2) per axis with that
    covariance, no cold start, no loss; with ``spoofer`` one vehicle (drawn per seed) broadcasts
    truth + U(-spoof_box_m, spoof_box_m) per axis (room scale) and runs no estimator.

    The default preset's speeds (message age, and its motion model's: the velocity prior and
    the white acceleration) are set for the published world's 3 m/s per-axis limit
    (PUBLISHED_SPEED_LIMIT_MPS); here each keeps its ratio to ``speed_limit_mps``. The paper
    preset has no such speeds."""
    refine: dict = {"preset": preset}
    if preset == "default":
        base, ratio = fr.NodeConfig(), speed_limit_mps / PUBLISHED_SPEED_LIMIT_MPS
        refine["neighbour_speed_mps"] = base.neighbour_speed_mps * ratio
        for name in ("speed_sigma_mps", "accel_sigma_mps2"):  # the motion model's speeds
            refine[name] = getattr(base.motion, name) * ratio
    return sim.Scenario.paper().with_(
        world={"n_uavs": n_vehicles, "epochs": epochs, "dt_s": 1.0},
        fixes={"scale_min_m": fix_sigma_m, "scale_max_m": fix_sigma_m, "vertical_factor": 1.0,
               "cold_epochs": 0, "loss_probability": 0.0},
        adversary={"fraction": (1.0 / n_vehicles) if spoofer else 0.0, "attack": "spoofing",
                   "spoof_box_m": spoof_box_m},
        refine=refine)


def replay_murp(trials: dict[str, rd.MurpTrial], presets: Sequence[str] = ("paper", "default"),
                runs: int = 10, seed: int = 1, fix_sigma_m: float = 1.0, spoofer: bool = False,
                spoof_box_m: float = 3.0, calibrate: bool = True,
                nominal_sigma_m: float = 0.1,
                speed_limit_mps: float = MURP_SPEED_LIMIT_MPS) -> pd.DataFrame:
    """Tidy rows (sim.COLUMNS plus ``trial``, ``preset``, ``attack``) of every trial x preset.

    ``calibrate``: correct each trial's ranges by the bias and sigma per pair measured on the
    *other* trials given (:func:`sim.realdata.calibrate_ranges`); needs at least two trials.
    False uses the ranges as measured with ``nominal_sigma_m``.
    """
    if calibrate and len(trials) < 2:
        raise rd.RealDataError("calibrate needs at least two trials (each is calibrated on the "
                               "others); pass more trials or calibrate=False")
    seeds = run_seeds(seed, runs)
    frames = []
    for name, trial in trials.items():
        cal = rd.calibrate_ranges([t for k, t in trials.items() if k != name]) \
            if calibrate else None
        world = trial.world(cal, nominal_sigma_m)
        for preset in presets:
            s = murp_scenario(trial.time_s.size, preset, fix_sigma_m, spoofer, spoof_box_m,
                              len(trial.vehicles), speed_limit_mps)
            # the nodes on their GTSAM engine; the centre and the joint node have their own
            backend = "batch" if preset in sim.NODELESS_PRESETS else "gtsam"
            rows = sim.run_many_lockstep(s, seeds, world=world, backend=backend,
                                         cramer_rao=False)
            rows.insert(0, "trial", name)
            rows.insert(1, "preset", preset)
            rows.insert(2, "attack", "spoofing" if spoofer else "none")
            frames.append(rows)
    return pd.concat(frames, ignore_index=True)


def _flag_rates(rows: pd.DataFrame) -> tuple[float, float]:
    h = rows[rows.honest]
    honest_checks = h.n_selected - h.n_selected_malicious
    honest_flags = h.n_flagged - h.n_flagged_malicious
    rate = float(honest_flags.sum() / max(honest_checks.sum(), 1))
    per = h.assign(f=honest_flags, c=honest_checks).groupby("uav")[["f", "c"]].sum()
    worst = float((per.f / per.c.clip(lower=1)).max()) if len(per) else 0.0
    return rate, worst


def murp_summary(rows: pd.DataFrame) -> pd.DataFrame:
    """One SUMMARY_COLUMNS row per (trial, preset, attack) of ``replay_murp`` rows."""
    out = []
    for (trial, preset, attack), g in rows.groupby(["trial", "preset", "attack"], sort=False):
        h = g[g.honest]
        rate, worst = _flag_rates(g)
        out.append({"trial": trial, "preset": preset, "attack": attack,
                    "runs": int(g.run.nunique()), "local_mean": h.local_err.mean(),
                    "refined_mean": h.refined_err.mean(),
                    "refined_p95": h.refined_err.quantile(0.95),
                    "honest_flag_rate": rate, "honest_flag_rate_max": worst})
    return pd.DataFrame(out, columns=SUMMARY_COLUMNS)


def replay_plaza_all(data: rd.PlazaData, methods: Sequence[str] = tuple(rd.PLAZA_METHODS),
                     **options) -> pd.DataFrame:
    """``replay_plaza`` rows of every method, with a ``preset`` column naming the method."""
    frames = []
    for m in methods:
        rows = rd.replay_plaza(data, m, **options)
        rows.insert(0, "preset", m)
        frames.append(rows)
    return pd.concat(frames, ignore_index=True)


def plaza_summary(rows: pd.DataFrame, trial: str = "plaza") -> pd.DataFrame:
    """SUMMARY_COLUMNS rows of ``replay_plaza_all`` rows (local = dead reckoning)."""
    out = []
    for preset, g in rows.groupby("preset", sort=False):
        out.append({"trial": trial, "preset": preset, "attack": "none", "runs": 1,
                    "local_mean": g.dr_err.mean(), "refined_mean": g.refined_err.mean(),
                    "refined_p95": g.refined_err.quantile(0.95),
                    "honest_flag_rate": float(g.flagged.mean()),
                    "honest_flag_rate_max": float(g.groupby("beacon").flagged.mean().max())})
    return pd.DataFrame(out, columns=SUMMARY_COLUMNS)


def murp_error_figure(rows: pd.DataFrame, trial: str) -> Figure:
    """Mean honest error per epoch (m) of one trial: the fix and each preset's refinement."""
    fig = Figure(figsize=(7, 3.5))
    ax = fig.subplots()
    g = rows[(rows.trial == trial) & rows.honest]
    first = True
    for preset, p in g.groupby("preset", sort=False):
        by = p.groupby("epoch")
        if first:
            ax.plot(by.local_err.mean(), color="0.5", lw=1, label="local fix")
            first = False
        ax.plot(by.refined_err.mean(), lw=1.2, label=f"refined ({preset})")
    ax.set_xlabel("epoch (s)")
    ax.set_ylabel("mean 3D error (m)")
    ax.set_title(f"MURP trial {trial}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def murp_trajectory_figure(rows: pd.DataFrame, trial: str, run: int | None = None) -> Figure:
    """Truth and estimates (x-y, m) of every vehicle in one run of one trial."""
    g = rows[rows.trial == trial]
    run = int(g.run.min()) if run is None else run
    g = g[g.run == run]
    presets = list(dict.fromkeys(g.preset))
    fig = Figure(figsize=(4 * len(presets), 4))
    axes = np.atleast_1d(fig.subplots(1, len(presets)))
    for ax, preset in zip(axes, presets, strict=True):
        p = g[g.preset == preset]
        for k, (uav, u) in enumerate(p.groupby("uav")):
            c = f"C{k}"
            ax.plot(u.truth_x, u.truth_y, color=c, lw=1.5, label=f"uav {uav} truth")
            ax.plot(u.local_x, u.local_y, ".", color=c, ms=2, alpha=0.3)
            if u.honest.any():
                ax.plot(u.refined_x, u.refined_y, color=c, lw=0.8, ls="--")
        ax.set_title(f"trial {trial}, {preset} (dots: fixes, dashed: refined)", fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal", adjustable="datalim")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def plaza_figure(rows: pd.DataFrame, beacons: dict[int, tuple[float, float]]) -> Figure:
    """Plaza 1: error over time per method (left) and the trajectories (right), metres."""
    fig = Figure(figsize=(11, 4.5))
    ax_err, ax_xy = fig.subplots(1, 2)
    first = True
    for preset, g in rows.groupby("preset", sort=False):
        t = g.time_s - g.time_s.min()
        if first:
            ax_err.plot(t, g.dr_err, color="0.5", lw=1, label="dead reckoning")
            ax_xy.plot(g.truth_x, g.truth_y, color="k", lw=1.2, label="truth")
            ax_xy.plot(g.dr_x, g.dr_y, color="0.5", lw=0.8, label="dead reckoning")
            first = False
        ax_err.plot(t, g.refined_err, lw=0.8, label=preset)
        ax_xy.plot(g.refined_x, g.refined_y, lw=0.6, label=preset)
    bx = [b[0] for b in beacons.values()]
    by = [b[1] for b in beacons.values()]
    ax_xy.plot(bx, by, "k^", ms=7, label="beacons")
    ax_err.set_xlabel("time (s)")
    ax_err.set_ylabel("planar error (m)")
    ax_xy.set_xlabel("x (m)")
    ax_xy.set_ylabel("y (m)")
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_err.legend(fontsize=8)
    ax_xy.legend(fontsize=7)
    fig.tight_layout()
    return fig


@dataclasses.dataclass
class ReplayResult:
    """A replay: its tidy ``rows``, the ``summary`` (SUMMARY_COLUMNS) and its ``figures`` (file
    stem -> a function that draws it), for ``dataset`` ``murp`` or ``plaza``."""

    dataset: str
    rows: pd.DataFrame
    summary: pd.DataFrame
    figures: dict[str, Callable[[], Figure]]


def murp_replay(data: str | Path, trials: Sequence[str] | None = None,
                presets: Sequence[str] = ("paper", "default"), runs: int = 10, seed: int = 1,
                fix_sigma_m: float = 1.0, spoofer: bool = False, column: str = "r",
                calibrate: bool = True) -> ReplayResult:
    """Load the MURP trials under ``data`` (all, or ``trials``) and replay them with every
    preset (and, with ``spoofer``, again with one vehicle spoofing): ``fg-refine replay murp``."""
    bad = [x for x in presets if x not in sim.PRESETS]
    if bad or not presets:
        raise sim.ScenarioError(f"unknown preset {bad[0] if bad else ''!r}; presets are "
                                f"{', '.join(sim.PRESETS)}")
    if not fix_sigma_m > 0:
        raise sim.ScenarioError(f"fix_sigma_m must be positive, got {fix_sigma_m!r}")
    loaded = rd.load_murp(data, list(trials) if trials else None, column=column)
    rows = replay_murp(loaded, presets, runs, seed, fix_sigma_m, calibrate=calibrate)
    if spoofer:
        rows = pd.concat([rows, replay_murp(loaded, presets, runs, seed, fix_sigma_m,
                                            spoofer=True, calibrate=calibrate)],
                         ignore_index=True)
    clean = rows[rows.attack == "none"]
    figures: dict[str, Callable[[], Figure]] = {}
    for trial in loaded:
        figures[f"replay_murp_{trial}_error"] = lambda t=trial: murp_error_figure(clean, t)
        figures[f"replay_murp_{trial}_xy"] = lambda t=trial: murp_trajectory_figure(clean, t)
    return ReplayResult("murp", rows, murp_summary(rows), figures)


def plaza_replay(data: str | Path, methods: Sequence[str] | None = None) -> ReplayResult:
    """Load a Plaza recording and replay it with every method: ``fg-refine replay plaza``."""
    methods = list(methods) if methods else list(rd.PLAZA_METHODS)
    bad = [x for x in methods if x not in rd.PLAZA_METHODS]
    if bad:
        raise sim.ScenarioError(f"unknown method {bad[0]!r}; methods are "
                                f"{', '.join(rd.PLAZA_METHODS)}")
    loaded = rd.load_plaza(data)
    rows = replay_plaza_all(loaded, methods)
    return ReplayResult("plaza", rows, plaza_summary(rows, loaded.name),
                        {"replay_plaza": lambda: plaza_figure(rows, loaded.beacons)})
