"""The own-fix experiment: victims whose own GNSS fix is spoofed, jumped or jammed
(sim OWN_FIX_ATTACKS), per victim fraction and preset, on the same seeds for every column.

Measures (one row per fraction and preset, ``own_fix_sweep.csv``):

- ``victim_final_m``: the victims' mean refined error at the last epoch;
  ``victim_fix_final_m`` their (spoofed) fix's error then, what no cooperation gives (NaN when
  jammed); ``honest_final_m`` the other honest UAVs' (at fraction 0: every honest UAV, the
  attack-free error).
- ``detected_pct``: victims whose node raised ``own_fix_suspect`` at or after their onset;
  ``detection_delay_median_epochs`` the median of (first such epoch - onset) over the detected
  (NaN for ``gnss-denied``: a jammed receiver gives no fix to test).
- ``false_alarm_pct``: the share of the other honest UAVs' epochs after the cold start with the
  flag raised.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

import sim

from .experiments import (
    Progress,
    RunOptions,
    _execute,
    _fractions,
    _Plan,
    check_preset,
    run_seeds,
)

__all__ = ["OwnFixResult", "own_fix_sweep", "own_fix_measures", "SWEEP_COLUMNS"]

#: The columns of own_fix_sweep.csv.
SWEEP_COLUMNS = ("attack", "fraction", "preset", "victim_final_m", "victim_fix_final_m",
                 "honest_final_m", "detected_pct", "detection_delay_median_epochs",
                 "false_alarm_pct", "runs")


@dataclass(frozen=True)
class OwnFixResult:
    """``table`` (SWEEP_COLUMNS, one row per fraction and preset), ``runs`` (per fraction,
    preset and run: victims, detected victims and the three final errors) and ``epochs`` (per
    fraction, preset and epoch: the victims' refined and fix errors, the others' refined)."""

    table: pd.DataFrame
    runs: pd.DataFrame
    epochs: pd.DataFrame


def _arrays(rows: pd.DataFrame, shape: tuple[int, int, int]):
    """The tidy rows of R runs as (R, T, N) arrays of the columns the measures read."""
    rows = rows.sort_values(["run", "epoch", "uav"], kind="stable")
    names = ("honest", "own_fix_attacked", "own_fix_suspect", "refined_err", "local_err")
    return {name: rows[name].to_numpy().reshape(shape) for name in names}


def _per_run(a: dict, cold_epochs: int, denied: bool) -> dict[str, np.ndarray]:
    """Per run (R,): victims and detected victims, the detected victims' delays (a list of one
    array per run, pooled for the median), the three final errors (means over the run's victims
    or other honest UAVs), and the flagged and watched UAV-epochs of the false-alarm share."""
    honest = a["honest"].astype(bool)
    attacked = a["own_fix_attacked"].astype(bool)
    suspect = a["own_fix_suspect"].astype(bool)
    victim = attacked.any(axis=1)  # (R, N)
    onset = np.argmax(attacked, axis=1)
    raised = suspect & attacked
    first = np.where(raised.any(axis=1), np.argmax(raised, axis=1), -1)
    others = honest[:, -1] & ~victim
    after = np.zeros(honest.shape[1], dtype=bool)
    after[cold_epochs:] = True
    watched = honest & ~victim[:, None, :] & after[None, :, None]

    def mean_over(values, mask):
        total = np.where(mask, values, 0.0).sum(axis=1)
        count = mask.sum(axis=1)
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)

    last = (slice(None), -1)
    return {
        "victims": victim.sum(axis=1),
        "detected": np.where(denied, 0, (victim & (first >= 0)).sum(axis=1)),
        "delays": [(first - onset)[r][victim[r] & (first[r] >= 0)] for r in range(victim.shape[0])],
        "victim_final_m": mean_over(a["refined_err"][last], victim),
        "victim_fix_final_m": mean_over(a["local_err"][last], victim & np.isfinite(
            a["local_err"][last])),
        "honest_final_m": mean_over(a["refined_err"][last], others),
        "alarms": (suspect & watched).sum(axis=(1, 2)),
        "watched": watched.sum(axis=(1, 2)),
    }


def own_fix_measures(rows: pd.DataFrame, n_uavs: int, epochs: int, cold_epochs: int,
                     denied: bool = False) -> tuple[dict[str, float], pd.DataFrame]:
    """The measures of one (fraction, preset) block of tidy rows (module docstring), and its
    per-run table."""
    runs = rows["run"].nunique()
    a = _arrays(rows, (runs, epochs, n_uavs))
    p = _per_run(a, cold_epochs, denied)
    pooled = np.concatenate(p["delays"]) if p["delays"] else np.zeros(0)
    victims = int(p["victims"].sum())

    def pooled_mean(key):  # every victim (or other honest UAV) counts once
        weight = p["victims"] if key != "honest_final_m" else np.ones(runs)
        ok = np.isfinite(p[key]) & (weight > 0)
        return float(np.average(p[key][ok], weights=weight[ok])) if ok.any() else np.nan

    measures = {
        "victim_final_m": pooled_mean("victim_final_m"),
        "victim_fix_final_m": pooled_mean("victim_fix_final_m"),
        "honest_final_m": pooled_mean("honest_final_m"),
        "detected_pct": (np.nan if denied or victims == 0
                         else 100.0 * float(p["detected"].sum()) / victims),
        "detection_delay_median_epochs": (float(np.median(pooled)) if pooled.size and not denied
                                          else np.nan),
        "false_alarm_pct": 100.0 * float(p["alarms"].sum()) / max(int(p["watched"].sum()), 1),
        "runs": runs,
    }
    per_run = pd.DataFrame({"run": np.sort(rows["run"].unique()),
                            **{k: p[k] for k in ("victims", "detected", "victim_final_m",
                                                 "victim_fix_final_m", "honest_final_m")}})
    return measures, per_run


def _epoch_means(rows: pd.DataFrame) -> pd.DataFrame:
    """Per epoch: the victims' mean refined and fix errors, the other honest UAVs' refined."""
    victim = rows.groupby(["run", "uav"])["own_fix_attacked"].transform("any")
    honest = rows["honest"].astype(bool)
    out = pd.DataFrame({"epoch": np.sort(rows["epoch"].unique())})
    v, o = rows[victim & honest], rows[~victim & honest]
    out["victim_refined_m"] = out["epoch"].map(v.groupby("epoch")["refined_err"].mean())
    out["victim_fix_m"] = out["epoch"].map(v.groupby("epoch")["local_err"].mean())
    out["honest_refined_m"] = out["epoch"].map(o.groupby("epoch")["refined_err"].mean())
    return out


def _check(attack: str, presets: Sequence[str]) -> list[str]:
    if attack not in sim.scenario.OWN_FIX_ATTACKS:
        raise sim.ScenarioError(f"attack must be one of {', '.join(sim.scenario.OWN_FIX_ATTACKS)}"
                                f" (attacks on the UAVs' own fixes), got {attack!r}")
    presets = list(presets)
    if not presets or len(set(presets)) != len(presets):
        raise sim.ScenarioError(f"presets must be distinct and not empty, got {presets!r}")
    for preset in presets:
        check_preset(preset)
    return presets


def own_fix_plan(base: sim.Scenario, attack: str, fractions: Sequence[float],
                 presets: Sequence[str], runs: int, seed: int) -> _Plan:
    """The work of :func:`own_fix_sweep` (also a row block of ``compare``)."""
    presets = _check(attack, presets)
    fracs = _fractions(fractions)
    seeds = run_seeds(seed, runs)
    parts = [(f"{f!r}/{p}", base.with_(refine={"preset": p},
                                       adversary={"attack": attack, "fraction": f}))
             for f in fracs for p in presets]
    w, fx = base.world, base.fixes

    def assemble(tables: dict[str, pd.DataFrame]) -> OwnFixResult:
        table, per_run, epochs = [], [], []
        for f in fracs:
            for p in presets:
                rows = tables[f"{f!r}/{p}"]
                measures, runs_df = own_fix_measures(rows, w.n_uavs, w.epochs, fx.cold_epochs,
                                                     attack == "gnss-denied")
                table.append({"attack": attack, "fraction": f, "preset": p, **measures})
                per_run.append(runs_df.assign(attack=attack, fraction=f, preset=p))
                epochs.append(_epoch_means(rows).assign(attack=attack, fraction=f, preset=p))
        lead = ["attack", "fraction", "preset"]

        def ordered(frames):
            frame = pd.concat(frames, ignore_index=True)
            return frame[lead + [c for c in frame.columns if c not in lead]]

        return OwnFixResult(pd.DataFrame(table, columns=list(SWEEP_COLUMNS)), ordered(per_run),
                            ordered(epochs))

    return _Plan("own_fix", parts, seeds, "own_fix", assemble)


def own_fix_sweep(base: sim.Scenario | None = None, attack: str = "gnss-drift",
                  fractions: Sequence[float] = (0.0, 0.1, 0.2, 0.3),
                  presets: Sequence[str] = ("paper", "default"), runs: int = 100, seed: int = 0,
                  options: RunOptions | None = None, progress: Progress = None) -> OwnFixResult:
    """Every (fraction, preset) of ``attack`` on ``base`` (default: the published world), the
    same run seeds for each (module docstring)."""
    base = sim.Scenario.paper() if base is None else base
    return _execute([own_fix_plan(base, attack, fractions, presets, runs, seed)], options,
                    progress)[0]
