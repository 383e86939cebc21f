"""Metric functions on hand-made tables."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from analysis import metrics as m


def rows_table():
    # 2 runs x 2 epochs x 3 UAVs; UAV 2 malicious; UAV 1 has no fix in run 0 epoch 1
    recs = []
    for run in (0, 1):
        for epoch in (0, 1):
            for uav in range(3):
                local = float(10 * run + epoch + uav)
                if run == 0 and epoch == 1 and uav == 1:
                    local = math.nan
                recs.append(dict(run=run, epoch=epoch, uav=uav, honest=uav != 2,
                                 cohort=uav == 0, local_err=local,
                                 refined_err=float(run + epoch + uav) / 2,
                                 baseline_err=float(10 + uav)))
    return pd.DataFrame(recs)


def test_honest_epoch_means_by_hand():
    out = m.honest_epoch_means(rows_table()).set_index(["run", "epoch"])
    assert out.loc[(0, 0), "local_err"] == pytest.approx(0.5)   # (0 + 1) / 2
    assert out.loc[(0, 1), "local_err"] == pytest.approx(1.0)   # UAV 1 missing: only UAV 0
    assert out.loc[(1, 1), "local_err"] == pytest.approx(11.5)  # (11 + 12) / 2
    assert out.loc[(1, 0), "refined_err"] == pytest.approx(0.75)  # (0.5 + 1.0) / 2


def test_band_by_hand():
    mean, p10, p90 = m.band([1.0, 2.0, 3.0, 4.0, 5.0, np.nan])
    assert (mean, p10, p90) == pytest.approx((3.0, 1.4, 4.6))
    assert all(math.isnan(x) for x in m.band([np.nan]))


def test_per_epoch_band_columns():
    per_run = pd.DataFrame({"run": [0, 1, 0, 1], "epoch": [0, 0, 1, 1],
                            "a": [1.0, 3.0, 2.0, 6.0]})
    out = m.per_epoch_band(per_run, {"a": "x"})
    assert list(out.columns) == ["epoch", "x_mean", "x_p10", "x_p90"]
    assert out["x_mean"].tolist() == [2.0, 4.0]
    assert out["x_p10"].tolist() == pytest.approx([1.2, 2.4])


def test_cohort_window_and_better_share():
    per_epoch = m.cohort_epoch_means(rows_table())
    assert per_epoch["baseline_err"].tolist() == [10.0] * 4
    w = m.window_means(per_epoch, 0, 0, ["refined_err"])
    assert w["refined_err"].tolist() == [0.0, 0.5]
    assert m.better_share(pd.Series([1.0, 5.0, 2.0]), pd.Series([2.0, 4.0, 3.0])) == \
        pytest.approx(200 / 3)


def test_recovery_epochs_by_hand():
    errs = {0: [9, 9, 9, 9, 9, 9, 9, 9, 9, 9, 6, 4, 4, 6, 4, 4, 4, 9],   # recovers at 14
            1: [1] * 18,                                                 # at 10 (starts at 10)
            2: [9] * 16 + [4, 4]}                                        # never (only 2 left)
    per = pd.DataFrame([dict(run=r, epoch=t, e=v) for r, vals in errs.items()
                        for t, v in enumerate(vals)])
    rec = m.recovery_epochs(per, "e", start=10, threshold_m=5.0, hold=3)
    assert rec[0] == 14 and rec[1] == 10 and math.isnan(rec[2])


def test_final_epoch_errors():
    out = m.final_epoch_errors(rows_table())
    assert out.tolist() == pytest.approx([0.75, 1.25])  # run 0: (0.5 + 1) / 2; run 1: (1 + 1.5) / 2


def test_spread_table_by_hand():
    from analysis.reproduce import spread_table

    reps = [pd.DataFrame({"quantity": ["a", "b"], "published": [1.0, 10.5],
                          "reproduced": [v, 2 * v]}) for v in (1.0, 2.0, 3.0)]
    out = spread_table(reps).set_index("quantity")
    assert out.loc["a", "mean"] == 2.0 and out.loc["a", "sd"] == 1.0
    assert bool(out.loc["a", "within_3sd"])          # |1 - 2| <= 3
    assert out.loc["b", "sd"] == 2.0 and not bool(out.loc["b", "within_3sd"])  # |10.5 - 4| > 6
    assert (out.loc["b", "min"], out.loc["b", "max"]) == (2.0, 6.0)
    with pytest.raises(ValueError, match="at least two"):
        spread_table(reps[:1])


def detection_rows():
    # epoch 0: UAV 0 flags 2 of which 1 malicious, selected 4 (2 malicious); UAV 1 flags none,
    # selected 2 (0 malicious). epoch 1: nobody flags, 1 malicious selected. UAV 2 malicious.
    recs = [
        dict(run=0, epoch=0, uav=0, honest=True, n_flagged=2, n_flagged_malicious=1,
             n_selected=4, n_selected_malicious=2),
        dict(run=0, epoch=0, uav=1, honest=True, n_flagged=0, n_flagged_malicious=0,
             n_selected=2, n_selected_malicious=0),
        dict(run=0, epoch=0, uav=2, honest=False, n_flagged=np.nan, n_flagged_malicious=np.nan,
             n_selected=np.nan, n_selected_malicious=np.nan),
        dict(run=0, epoch=1, uav=0, honest=True, n_flagged=0, n_flagged_malicious=0,
             n_selected=3, n_selected_malicious=1),
        dict(run=1, epoch=0, uav=0, honest=True, n_flagged=0, n_flagged_malicious=0,
             n_selected=1, n_selected_malicious=0),
    ]
    return pd.DataFrame(recs)


def test_detection_by_epoch_by_hand():
    out = m.detection_by_epoch(detection_rows()).set_index("epoch")
    assert out.loc[0, "precision"] == pytest.approx(0.5)       # 1 of 2 flags
    assert out.loc[0, "recall"] == pytest.approx(0.5)          # 1 of 2 malicious selected
    assert out.loc[0, "f1"] == pytest.approx(0.5)
    assert out.loc[0, "false_flag_rate"] == pytest.approx(1 / 5)  # 1 honest flag of 5 honest
    assert math.isnan(out.loc[1, "precision"]) and out.loc[1, "recall"] == 0.0


def test_first_detection_epochs():
    rows = detection_rows()
    out = m.first_detection_epochs(rows)
    assert out[0] == 0.0 and math.isnan(out[1])


def test_anees_band_by_hand():
    from scipy.stats import chi2
    rows = pd.DataFrame({"epoch": [0, 0, 0, 1], "honest": [True, True, False, True],
                         "refined_nees": [2.0, 4.0, 100.0, 3.0]})
    out = m.anees_by_epoch(rows).set_index("epoch")
    assert out.loc[0, "anees"] == 3.0 and out.loc[0, "count"] == 2
    assert out.loc[0, "low"] == pytest.approx(chi2.ppf(0.025, 6) / 2)
    assert out.loc[0, "high"] == pytest.approx(chi2.ppf(0.975, 6) / 2)
    assert out.loc[0, "low"] < 3.0 < out.loc[0, "high"]


def test_efficiency_by_hand():
    rows = pd.DataFrame({"epoch": [0, 0, 0], "honest": [True, True, True],
                         "refined_err": [3.0, 4.0, 100.0],
                         "crlb_trace_m2": [4.0, 16.0, np.inf],
                         "crlb_nbunc_trace_m2": [9.0, 16.0, np.inf],
                         "pcrlb_trace_m2": [1.0, 4.0, np.nan]})
    out = m.efficiency_by_epoch(rows).iloc[0]
    assert out["pcrlb_m"] == pytest.approx(np.sqrt(2.5))     # NaN rows have no bound
    assert out["ratio_pcrlb"] == pytest.approx(np.sqrt(12.5) / np.sqrt(2.5))
    assert out["count"] == 2                                   # the infinite bound is left out
    assert out["rmse_m"] == pytest.approx(np.sqrt(12.5))
    assert out["crlb_m"] == pytest.approx(np.sqrt(10.0))
    assert out["crlb_nbunc_m"] == pytest.approx(np.sqrt(12.5))
    assert out["ratio_nbunc"] == pytest.approx(1.0)
