"""The fg-refine command as a user runs it: subprocesses, files and their columns, bad input."""

from __future__ import annotations

import io
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

import analysis as an
import sim
from analysis.progress import ProgressBar


def fg(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "analysis", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=600)


def test_run_writes_epochs_and_snapshot(tmp_path):
    out = tmp_path / "new" / "dir"
    res = fg("run", "--seed", "3", "--out", str(out), "--format", "svg")
    assert res.returncode == 0, res.stderr
    rows = pd.read_csv(out / "epochs.csv")
    assert len(rows) == 300 and {"run", "seed", "epoch", "uav", "refined_err"} <= set(rows)
    assert (rows["seed"] == 3).all()
    assert (out / "snapshot.svg").read_text().lstrip().startswith("<?xml")
    assert not list(out.glob(".*.tmp"))


def test_ensemble_contract(tmp_path):
    res = fg("ensemble", "--runs", "3", "--seed", "5", "--out", str(tmp_path), "--quiet")
    assert res.returncode == 0, res.stderr
    assert res.stderr == ""  # --quiet
    ep = pd.read_csv(tmp_path / "ensemble_epochs.csv")
    assert list(ep.columns) == ["epoch", "local_mean", "local_p10", "local_p90",
                                "refined_mean", "refined_p10", "refined_p90"]
    assert ep["epoch"].tolist() == list(range(30))
    runs = pd.read_csv(tmp_path / "ensemble_runs.csv")
    assert list(runs.columns) == ["run", "seed", "epoch", "local_err", "refined_err"]
    assert len(runs) == 90 and runs["run"].nunique() == 3
    # the per-epoch mean is the mean over runs of the per-run honest means
    again = runs.groupby("epoch")["refined_err"].mean().to_numpy()
    pd.testing.assert_series_equal(ep["refined_mean"], pd.Series(again, name="refined_mean"))
    assert (tmp_path / "ensemble.png").stat().st_size > 1000


def test_cold_start_contract(tmp_path):
    res = fg("cold-start", "--runs", "3", "--seed", "1", "--out", str(tmp_path), "--quiet")
    assert res.returncode == 0, res.stderr
    s = pd.read_csv(tmp_path / "cold_start_summary.csv")
    assert list(s.columns) == ["metric", "baseline", "refined"]
    assert s["metric"].tolist() == ["cold_mean", "cold_p10", "cold_p90", "post_mean", "post_p10",
                                    "post_p90", "better_pct_cold", "better_pct_post",
                                    "recovered_runs", "recovery_median", "recovery_p90"]
    better = s[s["metric"].str.startswith("better_pct")]
    assert better["baseline"].isna().all() and better["refined"].between(0, 100).all()
    raw = (tmp_path / "cold_start_summary.csv").read_text().splitlines()
    assert any(line.startswith("better_pct_cold,,") for line in raw)
    assert (tmp_path / "cold_start.png").exists()


def test_malicious_contract(tmp_path):
    res = fg("malicious", "--runs", "2", "--seed", "1", "--fractions", "0,0.3",
             "--out", str(tmp_path), "--quiet")
    assert res.returncode == 0, res.stderr
    t = pd.read_csv(tmp_path / "malicious_sweep.csv")
    assert list(t.columns) == ["fraction", "arm", "mean", "p10", "p90", "runs"]
    assert sorted(zip(t["fraction"], t["arm"], strict=True)) == [
        (0.0, "no_trust"), (0.0, "trust"), (0.3, "no_trust"), (0.3, "trust")]
    assert (t["runs"] == 2).all() and (t["p10"] <= t["mean"]).all()
    assert (tmp_path / "malicious_sweep.png").exists()
    # the same numbers as the library function a notebook calls (a second path)
    want = an.malicious_sweep(sim.Scenario.paper(), 2, 1, [0.0, 0.3]).table
    np.testing.assert_allclose(t[["mean", "p10", "p90"]].to_numpy(),
                               want[["mean", "p10", "p90"]].to_numpy(), rtol=1e-12)


def test_reproduce_writes_everything(tmp_path):
    res = fg("reproduce", "--runs", "2", "--seed", "2", "--out", str(tmp_path), "--quiet")
    assert res.returncode == 0, res.stderr
    for name in ("epochs.csv", "snapshot.png", "ensemble_epochs.csv", "ensemble_runs.csv",
                 "ensemble.png", "cold_start_summary.csv", "cold_start.png",
                 "malicious_sweep.csv", "malicious_sweep.png", "paper_comparison.csv"):
        assert (tmp_path / name).exists(), name
    comp = pd.read_csv(tmp_path / "paper_comparison.csv")
    assert list(comp.columns) == ["quantity", "published", "reproduced"]
    by = comp.set_index("quantity")
    assert by.loc["ensemble_epoch0_refined_m", "published"] == 10.55
    assert len(comp) == 23
    # the reproduced figure is the epoch-0 mean of the ensemble table written beside it
    ens = pd.read_csv(tmp_path / "ensemble_epochs.csv").set_index("epoch")
    assert by.loc["ensemble_epoch0_refined_m", "reproduced"] == pytest.approx(
        ens.loc[0, "refined_mean"], rel=1e-12)


def test_config_and_preset(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text("[world]\nn_uavs = 6\nepochs = 4\n[refine]\npreset = \"default\"\n")
    res = fg("run", "--config", str(cfg), "--out", str(tmp_path), "--quiet")
    assert res.returncode == 0, res.stderr
    assert len(pd.read_csv(tmp_path / "epochs.csv")) == 24


@pytest.mark.parametrize(
    "args, needle",
    [
        (["ensemble", "--runs", "0"], "--runs: expected a positive integer, got '0'"),
        (["malicious", "--fractions", "0,2"], "fractions must lie in [0, 1)"),
        (["malicious", "--fractions", "a,b"], "expected comma-separated fractions"),
        (["run", "--seed", "-4"], "expected a non-negative integer"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
        (["run", "--preset", "best"], "invalid choice: 'best'"),
        (["run", "--config", "does-not-exist.toml"], "cannot read scenario file"),
        (["run", "--preset", "centralized", "--backend", "gtsam"],
         "backend='gtsam' selects the per-UAV node's solver engine"),
    ],
)
def test_bad_arguments_one_line_exit_2(tmp_path, args, needle):
    res = fg(*args, "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], res.stderr
    assert "Traceback" not in res.stderr


def test_bad_config_file_names_key(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[world]\nn_uavs = 10\nspeed = 3\n")
    res = fg("ensemble", "--config", str(cfg), "--runs", "1", "--out", str(tmp_path / "o"))
    assert res.returncode == 2
    assert res.stderr.strip() == (f"fg-refine: error: {cfg}: unknown key world.speed; [world] "
                                  "has box_m, dt_s, epochs, n_uavs")


def test_unwritable_output_directory(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    res = fg("run", "--out", str(blocker / "sub"))
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1
    assert "cannot write to output directory" in res.stderr


class _Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_bar_waits_a_second_then_reports_each_tenth():
    clock, log = _Clock(), io.StringIO()
    bar = ProgressBar("ensemble", stream=log, clock=clock)
    clock.now = 100.5
    bar(3, 30)                      # before the delay: silent
    assert log.getvalue() == ""
    clock.now = 102.0
    bar(6, 30)                      # 2 s in, 20 %: 8 s left at this pace
    bar(7, 30)                      # the same tenth: no new line
    clock.now = 110.0
    bar(30, 30)
    assert log.getvalue().splitlines() == [
        "ensemble: 6/30 runs  20.0%     2.0 s  (about 8 s left)",
        "ensemble: 30/30 runs 100.0%    10.0 s"]
    quick = io.StringIO()
    fast = ProgressBar("x", stream=quick, clock=clock)
    fast(5, 5)                      # finished within the delay: never shown
    assert quick.getvalue() == ""


def test_progress_bar_redraws_in_place_on_a_terminal_at_most_rate_hz():
    clock, tty = _Clock(), _Tty()
    bar = ProgressBar("sweep", stream=tty, clock=clock, rate_hz=10.0)
    clock.now = 101.0
    bar(1, 4)
    clock.now = 101.05              # within 1 / 10 s of the last draw: skipped
    bar(2, 4)
    clock.now = 101.2
    bar(4, 4)
    text = tty.getvalue()
    assert text.count("\r") == 2 and text.endswith("\n")
    assert "[######..................] sweep: 1/4 runs  25.0%" in text
    assert "[########################] sweep: 4/4 runs 100.0%" in text


def test_spread_of_reproductions(tmp_path):
    for k, v in enumerate((4.0, 5.0)):
        d = tmp_path / f"r{k}"
        d.mkdir()
        pd.DataFrame({"quantity": ["x"], "published": [4.4], "reproduced": [v]}).to_csv(
            d / "paper_comparison.csv", index=False)
    res = fg("spread", str(tmp_path / "r0"), str(tmp_path / "r1"), "--out", str(tmp_path),
             "--quiet")
    assert res.returncode == 0, res.stderr
    t = pd.read_csv(tmp_path / "reproduction_spread.csv")
    assert t.loc[0, "mean"] == 4.5 and bool(t.loc[0, "within_3sd"])
    res = fg("spread", str(tmp_path / "r0"), str(tmp_path / "missing"), "--out", str(tmp_path))
    assert res.returncode == 2 and "cannot read" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_compare_writes_one_column_per_variant(tmp_path):
    variant = tmp_path / "motion.toml"
    variant.write_text('[refine]\npreset = "default"\nmotion_model = "random_walk"\n')
    cfg = tmp_path / "short.toml"
    cfg.write_text("[world]\nepochs = 12\n")
    res = fg("compare", "--presets", "paper", "--variants", str(variant), "--config", str(cfg),
             "--runs", "3", "--out", str(tmp_path), "--quiet")
    assert res.returncode == 0, res.stderr
    t = pd.read_csv(tmp_path / "compare.csv")
    assert list(t.columns) == ["metric", "meaning", "paper", "motion"]
    values = t.set_index("metric")
    assert values.loc["ensemble_cold_local_m", "paper"] == values.loc["ensemble_cold_local_m",
                                                                       "motion"]  # paired
    assert 0 <= values.loc["cohort_cold_better_pct", "motion"] <= 100
    res = fg("compare", "--presets", "best", "--out", str(tmp_path))
    assert res.returncode == 2 and "unknown preset 'best'" in res.stderr


def test_compare_takes_the_centralized_presets(tmp_path):
    cfg = tmp_path / "short.toml"
    cfg.write_text("[world]\nepochs = 12\n[adversary]\nfraction = 0.0\n")
    res = fg("compare", "--presets", "default,centralized", "--config", str(cfg), "--runs", "2",
             "--out", str(tmp_path), "--quiet")
    assert res.returncode == 0, res.stderr
    t = pd.read_csv(tmp_path / "compare.csv").set_index("metric")
    assert list(t.columns) == ["meaning", "default", "centralized"]
    # the centre flags nobody: detection has no value, not a zero
    assert np.isnan(t.loc["recall_final", "centralized"])
    assert t.loc["rmse_over_pcrlb_post", "centralized"] > 1.0    # the bound holds
    bad = tmp_path / "bad.toml"
    bad.write_text('[refine]\npreset = "centralized"\nkernel = "huber"\n')
    res = fg("run", "--config", str(bad), "--out", str(tmp_path))
    assert res.returncode == 2 and "refine.kernel is an option of the per-UAV node" in \
        res.stderr and len(res.stderr.strip().splitlines()) == 1


def test_parquet_tables_have_the_csv_columns_and_dtypes(tmp_path):
    """--tables parquet writes the same tables (columns, dtypes, values) that CSV does; spread
    reads either."""
    for fmt in ("csv", "parquet"):
        res = fg("reproduce", "--runs", "2", "--seed", "3", "--out", str(tmp_path / fmt),
                 "--quiet", "--tables", fmt)
        assert res.returncode == 0, res.stderr
    names = sorted(p.stem for p in (tmp_path / "csv").glob("*.csv"))
    assert names == sorted(p.stem for p in (tmp_path / "parquet").glob("*.parquet"))
    assert len(names) == 9
    for name in names:
        a = pd.read_csv(tmp_path / "csv" / f"{name}.csv")
        b = pd.read_parquet(tmp_path / "parquet" / f"{name}.parquet")
        assert list(a.columns) == list(b.columns)
        # CSV reads an empty string as NaN (the mode of a UAV without a node) and an all-empty
        # column as float: compare as the CSV types, with its empty strings back
        for c in a.columns:
            if pd.api.types.is_string_dtype(a[c]) or a[c].dtype == object:
                a[c] = a[c].fillna("")
        pd.testing.assert_frame_equal(a, b.astype(a.dtypes.to_dict()), check_exact=False,
                                      rtol=1e-15)
    rows = pd.read_parquet(tmp_path / "parquet" / "epochs.parquet")
    assert rows["honest"].dtype == bool and rows["epoch"].dtype == np.int64
    res = fg("spread", str(tmp_path / "csv"), str(tmp_path / "parquet"), "--out",
             str(tmp_path / "s"), "--quiet", "--tables", "parquet")
    assert res.returncode == 0, res.stderr
    spread = pd.read_parquet(tmp_path / "s" / "reproduction_spread.parquet")
    assert (spread["sd"].fillna(0) < 1e-9).all()  # the same seed twice: no spread
