"""Small-run statistical checks of the published effects (30 runs; margins hold comfortably)."""

from __future__ import annotations

import analysis as an


def test_refinement_beats_local_during_cold_start():
    res = an.ensemble(runs=30, seed=11)
    cold = res.epochs[res.epochs["epoch"] < 10].set_index("epoch")
    # measured at 100 runs (seed 1): epoch 0 local 17.7 m vs refined 13.1 m; the advantage
    # shrinks over the window (17.9 m vs 16.5 m on average), as the authors' code also shows
    assert cold.loc[0, "local_mean"] - cold.loc[0, "refined_mean"] > 2.0
    assert cold["local_mean"].mean() - cold["refined_mean"].mean() > 0.3


def test_trust_beats_no_trust_at_40_percent_malicious():
    res = an.malicious_sweep(runs=30, seed=11, fractions=[0.4])
    t = res.table.set_index("arm")
    # measured at 100 runs: about 4.8 m with trust, 6.3 m without
    assert t.loc["no_trust", "mean"] - t.loc["trust", "mean"] > 0.6
    # paired: same seeds, trust better in most runs
    runs = res.runs.pivot(index="run", columns="arm", values="final_err")
    assert (runs["trust"] < runs["no_trust"]).mean() > 0.6


def test_cold_start_cohort_post_window_improves():
    res = an.cold_start(runs=30, seed=11)
    s = res.summary.set_index("metric")
    assert s.loc["post_mean", "refined"] < s.loc["post_mean", "baseline"] - 0.2
    assert s.loc["better_pct_post", "refined"] >= 85
