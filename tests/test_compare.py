"""fg-refine compare: its numbers against the experiments run one by one, and its CLI."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import sim
from analysis import cold_start, malicious_sweep, run_many, run_seeds
from analysis.cli import main
from analysis.compare import COMPARE_METRICS, compare


def test_compare_equals_the_experiments_run_one_by_one():
    paper = sim.Scenario.paper()
    default = paper.with_(refine={"preset": "default"})
    table = compare({"paper": paper, "default": default, "again": paper}, runs=3, seed=4)
    assert list(table["metric"]) == list(COMPARE_METRICS)
    pd.testing.assert_series_equal(table["paper"], table["again"], check_names=False)
    t = table.set_index("metric")
    for name, scenario in (("paper", paper), ("default", default)):
        rows = run_many(scenario, run_seeds(4, 3))
        honest = rows[rows.honest]
        per_run = honest.groupby(["run", "epoch"])[["local_err", "refined_err"]].mean()
        per_epoch = per_run.groupby("epoch").mean()
        assert t.loc["ensemble_cold_refined_m", name] == pytest.approx(
            per_epoch.loc[:9, "refined_err"].mean(), rel=1e-12)
        post = per_epoch.loc[10:]
        assert t.loc["ensemble_post_epochs_better", name] == float(
            (post.refined_err < post.local_err).sum())
        # detection at the last epoch and the first detection, from the counts in the rows
        last = honest[honest.epoch == honest.epoch.max()]
        flagged, bad = last.n_flagged.sum(), last.n_flagged_malicious.sum()
        assert t.loc["precision_final", name] == pytest.approx(bad / flagged)
        assert t.loc["recall_final", name] == pytest.approx(
            bad / last.n_selected_malicious.sum())
        firsts = [g.epoch[g.n_flagged_malicious > 0].min() for _, g in honest.groupby("run")]
        firsts = [f for f in firsts if f == f]
        assert t.loc["first_detection_epoch_median", name] == float(np.median(firsts))
        coh = cold_start(scenario, 3, 4).summary.set_index("metric")
        assert t.loc["cohort_post_refined_m", name] == pytest.approx(
            coh.loc["post_mean", "refined"], rel=1e-12)
        sweep = malicious_sweep(scenario, 3, 4, [0.0, 0.4, 0.5]).table
        trust = sweep[sweep.arm == "trust"].set_index("fraction")["mean"]
        assert t.loc["attack_40pct_ratio", name] == pytest.approx(trust[0.4] / trust[0.0])
        # the unheard yardstick: the same sweep with nobody hearing the attackers
        alone = malicious_sweep(scenario.with_(adversary={"unheard": True}), 3, 4,
                                [0.5]).table
        alone = alone[alone.arm == "trust"].set_index("fraction")["mean"]
        assert t.loc["attack_50pct_unheard_m", name] == pytest.approx(alone[0.5], rel=1e-12)
        assert t.loc["attack_50pct_over_unheard", name] == pytest.approx(trust[0.5] / alone[0.5])
    # the default beats the paper where the issue says it must, even on three runs
    assert t.loc["anees_post", "default"] < t.loc["anees_post", "paper"]


def test_compare_cli_writes_the_table_with_meanings(tmp_path, capsys):
    out = tmp_path / "c"
    assert main(["compare", "--presets", "paper", "--runs", "2", "--seed", "1", "--out",
                 str(out), "--quiet"]) == 0
    table = pd.read_csv(out / "compare.csv")
    assert list(table.columns) == ["metric", "meaning", "paper"]
    assert np.isfinite(table.set_index("metric").loc["ensemble_cold_refined_m", "paper"])
    assert main(["compare", "--presets", "fast", "--out", str(out)]) == 2
    assert "unknown preset 'fast'" in capsys.readouterr().err
