"""Paired comparison of estimator variants on the same seeds: every measure of the published
experiments plus consistency (ANEES), detection and efficiency (RMSE / CRLB)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

import sim

from . import metrics as m
from .experiments import (
    Progress,
    RunOptions,
    _cold_start_plan,
    _execute,
    _Plan,
    _sweep_plan,
    check_preset,
    run_seeds,
)
from .ownfix import own_fix_measures

__all__ = ["compare", "compare_presets", "gap_by_epoch", "COMPARE_METRICS", "GAP_COLUMNS"]

#: The rows of the comparison table, in order, with what each is.
COMPARE_METRICS = {
    "ensemble_cold_local_m": "ensemble, epochs 0-9: mean honest local error",
    "ensemble_cold_refined_m": "ensemble, epochs 0-9: mean honest refined error",
    "ensemble_post_local_m": "ensemble, epochs 10-last: mean honest local error",
    "ensemble_post_refined_m": "ensemble, epochs 10-last: mean honest refined error",
    "ensemble_post_epochs_better": "ensemble: epochs from 10 whose mean refined < mean local",
    "anees_post": "ANEES of honest refined estimates, mean over epochs from 10",
    "anees_post_in_band": "epochs from 10 whose ANEES lies in its 95 % chi-square band",
    "rmse_over_crlb_post": "refined RMSE / sqrt(mean CRLB trace), mean over epochs from 10",
    "rmse_over_crlb_nbunc_post": "the same against the bound with neighbour uncertainty",
    "rmse_over_pcrlb_post": "refined RMSE / sqrt(mean posterior bound over time: every honest "
                            "fix and range so far, the swarm jointly; sim.bound), mean over "
                            "epochs from 10",
    "precision_final": "ensemble (20 % attackers): flagged malicious / flagged, last epoch",
    "recall_final": "ensemble: flagged malicious / malicious selected, last epoch",
    "f1_final": "ensemble (20 % attackers): F1 of flags against the truly malicious, last epoch",
    "false_flag_rate_final": "ensemble: flagged honest / honest selected, last epoch",
    "first_detection_epoch_median": "ensemble: median over runs of the first epoch in which an "
                                    "honest UAV flags a malicious one (runs without any left out)",
    "cohort_cold_refined_m": "cold-start cohort: cold-window mean refined error",
    "cohort_cold_better_pct": "cold-start cohort: runs whose refined beats the baseline, cold",
    "cohort_post_refined_m": "cold-start cohort: post-window mean refined error",
    "cohort_post_better_pct": "cold-start cohort: runs whose refined beats the baseline, post",
    "attack_0pct_m": "sweep (the attack given): final honest error, no attackers",
    "attack_40pct_m": "the same with 40 % attackers",
    "attack_50pct_m": "the same with 50 % attackers",
    "attack_40pct_ratio": "40 % over 0 %",
    "attack_50pct_ratio": "50 % over 0 %",
    "attack_40pct_unheard_m": "40 % of UAVs that nobody hears ([adversary] unheard: the liars' "
                              "information lost, without their lies)",
    "attack_50pct_unheard_m": "the same at 50 %",
    "attack_40pct_over_unheard": "40 % attackers over 40 % unheard: what the lies add",
    "attack_50pct_over_unheard": "the same at 50 %",
    "own_fix_victim_final_m": "own fix spoofed (gnss-drift, 30 % victims): victims' final error",
    "own_fix_victim_fix_final_m": "the same: the victims' spoofed fix's final error",
    "own_fix_honest_final_m": "the same: the other honest UAVs' final error",
    "own_fix_detected_pct": "the same: victims whose node raised own_fix_suspect",
    "own_fix_false_alarm_pct": "the same: other honest UAV-epochs after cold start flagged",
}

#: The own-fix row block: this attack, at this share of victims.
OWN_FIX_ATTACK, OWN_FIX_FRACTION = "gnss-drift", 0.3


def _variant_plans(scenario: sim.Scenario, runs: int, seed: int, attack: str) -> list[_Plan]:
    """The work behind one column: the ensemble's tidy rows, the cold-start cohort, the sweep
    at 0 / 40 / 50 % of ``attack``, the own-fix block (OWN_FIX_ATTACK at OWN_FIX_FRACTION) and
    the same attackers unheard at 40 / 50 % (the trust arm)."""
    attacked = scenario.with_(adversary={"attack": attack})
    rows = _Plan("rows", [("rows", scenario)], run_seeds(seed, runs), "rows",
                 lambda parts: parts["rows"])
    own = scenario.with_(adversary={"attack": OWN_FIX_ATTACK, "fraction": OWN_FIX_FRACTION})
    w, fx = scenario.world, scenario.fixes
    own_fix = _Plan("own_fix", [("own_fix", own)], run_seeds(seed, runs), "own_fix",
                    lambda parts: own_fix_measures(parts["own_fix"], w.n_uavs, w.epochs,
                                                   fx.cold_epochs)[0])
    unheard = _sweep_plan(attacked.with_(adversary={"unheard": True}), runs, seed, [0.4, 0.5],
                          arms=("trust",))
    return [rows, _cold_start_plan(scenario, runs, seed),
            _sweep_plan(attacked, runs, seed, [0.0, 0.4, 0.5]), own_fix, unheard]


def _variant_measures(rows: pd.DataFrame, cohort, sweep_result, own_fix,
                      unheard_result) -> dict[str, float]:
    per = m.honest_epoch_means(rows).groupby("epoch")[["local_err", "refined_err"]].mean()
    cold, post = per.loc[:9], per.loc[10:]
    anees = m.anees_by_epoch(rows)
    anees_post = anees[anees["epoch"] >= 10]
    eff = m.efficiency_by_epoch(rows)
    eff_post = eff[eff["epoch"] >= 10]
    det = m.detection_by_epoch(rows)
    coh = cohort.summary.set_index("metric")
    sweep = sweep_result.table
    trust = sweep[sweep["arm"] == "trust"].set_index("fraction")["mean"]
    alone = unheard_result.table.set_index("fraction")["mean"]
    return {
        "ensemble_cold_local_m": cold["local_err"].mean(),
        "ensemble_cold_refined_m": cold["refined_err"].mean(),
        "ensemble_post_local_m": post["local_err"].mean(),
        "ensemble_post_refined_m": post["refined_err"].mean(),
        "ensemble_post_epochs_better": float((post["refined_err"] < post["local_err"]).sum()),
        "anees_post": anees_post["anees"].mean(),
        "anees_post_in_band": float(((anees_post["anees"] >= anees_post["low"])
                                     & (anees_post["anees"] <= anees_post["high"])).sum()),
        "rmse_over_crlb_post": eff_post["ratio"].mean(),
        "rmse_over_crlb_nbunc_post": eff_post["ratio_nbunc"].mean(),
        "rmse_over_pcrlb_post": eff_post["ratio_pcrlb"].mean(),
        "precision_final": float(det["precision"].iloc[-1]),
        "recall_final": float(det["recall"].iloc[-1]),
        "f1_final": float(det["f1"].iloc[-1]),
        "false_flag_rate_final": float(det["false_flag_rate"].iloc[-1]),
        "first_detection_epoch_median": float(m.first_detection_epochs(rows).median()),
        "cohort_cold_refined_m": coh.loc["cold_mean", "refined"],
        "cohort_cold_better_pct": coh.loc["better_pct_cold", "refined"],
        "cohort_post_refined_m": coh.loc["post_mean", "refined"],
        "cohort_post_better_pct": coh.loc["better_pct_post", "refined"],
        "attack_0pct_m": trust.loc[0.0],
        "attack_40pct_m": trust.loc[0.4],
        "attack_50pct_m": trust.loc[0.5],
        "attack_40pct_ratio": trust.loc[0.4] / trust.loc[0.0],
        "attack_50pct_ratio": trust.loc[0.5] / trust.loc[0.0],
        "attack_40pct_unheard_m": alone.loc[0.4],
        "attack_50pct_unheard_m": alone.loc[0.5],
        "attack_40pct_over_unheard": trust.loc[0.4] / alone.loc[0.4],
        "attack_50pct_over_unheard": trust.loc[0.5] / alone.loc[0.5],
        **{f"own_fix_{k}": own_fix[k] for k in ("victim_final_m", "victim_fix_final_m",
                                                "honest_final_m", "detected_pct",
                                                "false_alarm_pct")},
    }


def compare(variants: Mapping[str, sim.Scenario], runs: int = 100, seed: int = 0,
            attack: str = "spoofing", options: RunOptions | None = None,
            progress: Progress = None) -> pd.DataFrame:
    """One column per variant (same seeds for all), one row per measure of COMPARE_METRICS."""
    if not variants:
        raise sim.ScenarioError("compare needs at least one variant")
    if attack not in sim.ATTACKS:
        raise sim.ScenarioError(f"attack must be one of {', '.join(sim.ATTACKS)}, got {attack!r}")
    table = pd.DataFrame({"metric": list(COMPARE_METRICS)})
    # every variant's chunks in one go, so a pool stays busy across all of them
    plans = [plan for scenario in variants.values()
             for plan in _variant_plans(scenario, runs, seed, attack)]
    results = _execute(plans, options, progress)
    per = len(results) // len(variants)
    for k, name in enumerate(variants):
        values = _variant_measures(*results[per * k:per * (k + 1)])
        table[name] = [float(values[key]) if np.isfinite(values[key]) else np.nan
                       for key in COMPARE_METRICS]
    return table


def compare_presets(base: sim.Scenario, presets: Sequence[str] = ("paper", "default"),
                    variant_files: Sequence[str | Path] = (), runs: int = 100, seed: int = 0,
                    attack: str = "spoofing", options: RunOptions | None = None,
                    progress: Progress = None) -> pd.DataFrame:
    """:func:`compare` of the named presets on ``base`` and of scenario files (each named by
    its stem), with a ``meaning`` column after ``metric`` (what ``fg-refine compare`` writes)."""
    variants = {}
    for preset in map(check_preset, presets):
        variants[preset] = base.with_(refine={"preset": preset})
    for path in variant_files:
        variants[Path(path).stem] = sim.Scenario.load(path)
    if not variants:
        raise sim.ScenarioError("give at least one preset or variant")
    table = compare(variants, runs, seed, attack, options, progress)
    table.insert(1, "meaning", [COMPARE_METRICS[k] for k in table["metric"]])
    return table


#: The columns of :func:`gap_by_epoch` (metres).
GAP_COLUMNS = {
    "epoch": "epoch index t",
    "preset": "the preset of this row",
    "refined_m": "mean over runs of the honest UAVs' mean refined error",
    "rmse_m": "RMS refined error over every honest UAV and run",
    "local_rmse_m": "RMS error of the honest UAVs' fixes (those that have one)",
    "pcrlb_m": "sqrt of the mean posterior bound trace (sim.bound; NaN above its UAV limit)",
}


def gap_by_epoch(base: sim.Scenario, presets: Sequence[str] = ("default", "centralized"),
                 runs: int = 100, seed: int = 0, options: RunOptions | None = None,
                 progress: Progress = None) -> pd.DataFrame:
    """Each preset's error per epoch on the same seeds, beside the fix's and the swarm's
    posterior bound (``GAP_COLUMNS``; one row per epoch and preset): the table behind the gap
    between the decentralized presets, the centralized reference and the limit."""
    presets = [check_preset(p) for p in presets]
    if not presets:
        raise sim.ScenarioError("give at least one preset")
    plans = [_Plan("rows", [("rows", base.with_(refine={"preset": p}))], run_seeds(seed, runs),
                   "rows", lambda parts: parts["rows"]) for p in presets]
    frames = []
    for preset, rows in zip(presets, _execute(plans, options, progress), strict=True):
        h = rows[rows["honest"]].copy()
        h["sq"], h["local_sq"] = h["refined_err"] ** 2, h["local_err"] ** 2
        per = h.groupby("epoch")[["sq", "local_sq"]].mean()
        means = m.honest_epoch_means(rows).groupby("epoch")["refined_err"].mean()
        frames.append(pd.DataFrame({"epoch": per.index.to_numpy(), "preset": preset,
                                    "refined_m": means.to_numpy(),
                                    "rmse_m": np.sqrt(per["sq"].to_numpy()),
                                    "local_rmse_m": np.sqrt(per["local_sq"].to_numpy()),
                                    "pcrlb_m": m.efficiency_by_epoch(rows)["pcrlb_m"]
                                    .to_numpy()}))
    return pd.concat(frames, ignore_index=True)[list(GAP_COLUMNS)]
