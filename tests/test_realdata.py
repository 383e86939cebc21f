"""Real-data loaders and replays: validation errors on crafted files, hand-checked calibration,
the recorded world in the run loop, and the replays of ../shared/data (skipped when absent)."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import fg_refine as fr
import sim
from analysis import replay as rp
from analysis.cli import main
from sim import realdata as rd

# ../shared/data beside the repository (as in CI), or FG_REFINE_DATA
DATA = Path(os.environ.get("FG_REFINE_DATA",
                           Path(__file__).resolve().parents[1].parent / "shared" / "data"))
MURP = DATA / "murp" / "parsed"
PLAZA = DATA / "plaza" / "Plaza1_.mat"
needs_murp = pytest.mark.skipif(not MURP.is_dir(), reason=f"MURP data not found at {MURP}")
needs_plaza = pytest.mark.skipif(not PLAZA.is_file(), reason=f"Plaza data not found at {PLAZA}")


def _pair_file(folder: Path, i: int, j: int, truth: np.ndarray, rng_m: np.ndarray,
               trial: str = "7") -> Path:
    """A minimal MURP pair file: t, poses of i (A) and j (B), and the aggregate range r."""
    frame = pd.DataFrame({"t": np.arange(truth.shape[0], dtype=float)})
    for side, k in (("A", i), ("B", j)):
        for a, c in enumerate("xyz"):
            frame[f"{side}_{c}"] = truth[:, k - 1, a]
    frame["r"] = rng_m
    path = folder / f"{trial}_base-{i}_targ-{j}_win-1_step-1.csv"
    frame.to_csv(path, index=False)
    return path


def _toy_trial(folder: Path, bias: float = 0.0, trial: str = "7", steps: int = 5):
    """Two vehicles 3 m apart along x, moving together along y; ranges true + bias."""
    folder.mkdir(parents=True, exist_ok=True)
    t = np.arange(steps, dtype=float)
    truth = np.zeros((steps, 2, 3))
    truth[:, 0, 1] = truth[:, 1, 1] = t
    truth[:, 1, 0] = 3.0
    for i, j in ((1, 2), (2, 1)):
        _pair_file(folder, i, j, truth, 3.0 + bias + 0.01 * t * (1 if i == 1 else -1), trial)
    return truth


def test_murp_loader_reads_truth_and_ranges(tmp_path):
    truth = _toy_trial(tmp_path / "7", bias=0.2)
    tr = rd.load_murp_trial(tmp_path / "7")
    assert tr.vehicles == (1, 2) and tr.name == "7"
    np.testing.assert_array_equal(tr.truth, truth)
    assert tr.range_m[2, 0, 1] == pytest.approx(3.22) and tr.range_m[2, 1, 0] == pytest.approx(3.18)
    assert np.isnan(tr.range_m[0, 0, 0])
    np.testing.assert_allclose(tr.errors()[:, 0, 1], 0.2 + 0.01 * np.arange(5))
    i, j, r, s = tr.world(sigma_m=0.3).ranges(4)
    assert i.tolist() == [0, 1] and j.tolist() == [1, 0] and s.tolist() == [0.3, 0.3]
    np.testing.assert_allclose(r, [3.24, 3.16])


def test_calibration_by_hand_and_correction(tmp_path):
    _toy_trial(tmp_path / "7", bias=0.2)
    tr = rd.load_murp_trial(tmp_path / "7")
    cal = rd.calibrate_ranges([tr])
    # errors of pair (0, 1): 0.20, 0.21, ..., 0.24 -> mean 0.22, sample sd 0.01 * sqrt(2.5)
    assert cal.bias_m[0, 1] == pytest.approx(0.22) and cal.bias_m[1, 0] == pytest.approx(0.18)
    assert cal.sigma_m[0, 1] == pytest.approx(max(0.01 * math.sqrt(2.5), 0.02))
    world = tr.world(cal)
    _, _, r, s = world.ranges(2)  # the middle epoch: corrected to the truth exactly
    np.testing.assert_allclose(r, [3.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(s, [0.02, 0.02])  # 0.0158 floored at 0.02


@pytest.mark.parametrize("damage, message", [
    (lambda f: f.drop(columns=["B_y"]), "missing column.*B_y"),
    (lambda f: f.assign(r=[3.0, np.nan, 3.0, 3.0, 3.0]), "row 2: column 'r' is not a finite"),
    (lambda f: f.assign(t=[0.0, 1.0, 1.0, 3.0, 4.0]), "row 3: column 't' does not increase"),
    (lambda f: f.assign(r=[3.0, 3.0, -1.0, 3.0, 3.0]), "row 3: column 'r' is a negative range"),
    (lambda f: f.assign(A_x=[0.0, 0.0, 0.0, 0.5, 0.0]), "row 4: column '[AB]_x' disagrees"),
])
def test_murp_loader_errors_name_file_and_row(tmp_path, damage, message):
    _toy_trial(tmp_path / "7")
    path = tmp_path / "7" / "7_base-1_targ-2_win-1_step-1.csv"
    damage(pd.read_csv(path)).to_csv(path, index=False)
    with pytest.raises(rd.RealDataError, match=message) as err:
        rd.load_murp_trial(tmp_path / "7")
    assert "7_base-" in str(err.value)


def test_murp_loader_refuses_strange_folders(tmp_path):
    with pytest.raises(rd.RealDataError, match="not a directory"):
        rd.load_murp_trial(tmp_path / "none")
    (tmp_path / "e").mkdir()
    with pytest.raises(rd.RealDataError, match="no CSV files"):
        rd.load_murp_trial(tmp_path / "e")
    (tmp_path / "e" / "notes.csv").write_text("a,b\n1,2\n")
    with pytest.raises(rd.RealDataError, match="notes.csv: not a MURP pair file"):
        rd.load_murp_trial(tmp_path / "e")
    _toy_trial(tmp_path / "7")
    with pytest.raises(rd.RealDataError, match="no trial folder '9'"):
        rd.load_murp(tmp_path, ["9"])
    with pytest.raises(rd.RealDataError, match="column must be"):
        rd.load_murp_trial(tmp_path / "7", column="r_t")


def test_recorded_world_drives_the_run_loop(tmp_path):
    """Truth columns are the recording; refined errors follow the recorded, exact ranges."""
    truth = _toy_trial(tmp_path / "7", steps=30)
    tr = rd.load_murp_trial(tmp_path / "7")
    s = rp.murp_scenario(30, "default", fix_sigma_m=1.0, n_vehicles=2)
    rows = sim.run_many_lockstep(s, [1, 2], world=tr.world(sigma_m=0.05), backend="gtsam",
                                 cramer_rao=False)
    got = rows[rows.run == 1].sort_values(["epoch", "uav"])
    np.testing.assert_array_equal(got[["truth_x", "truth_y", "truth_z"]].to_numpy(),
                                  truth.reshape(-1, 3))
    assert (rows.n_neighbours == 1).all()
    # the same seed with the batch backend: the same table
    other = sim.run_many_lockstep(s, [1, 2], world=tr.world(sigma_m=0.05), backend="batch",
                                  cramer_rao=False)
    np.testing.assert_allclose(other.refined_err, rows.refined_err, atol=1e-6)
    with pytest.raises(fr.FgRefineError, match="recorded world has truth"):
        sim.run_many_lockstep(rp.murp_scenario(29, "default", n_vehicles=2), [1],
                              world=tr.world())


def _plaza_mat(path: Path, td=None):
    from scipy.io import savemat

    t = np.arange(6.0)
    gt = np.c_[t, t, np.zeros(6), np.zeros(6)]             # 1 m/s along x
    dr = np.c_[t[1:], np.ones(5), np.zeros(5)]
    drp = gt.copy()
    td = np.array([[1.5, 2, 0, 5.0], [3.5, 2, 1, 4.0]]) if td is None else td
    tl = np.array([[0, 0.0, 5.0], [1, 3.0, -4.0]])
    savemat(path, {"GT": gt, "DR": dr, "DRp": drp, "TD": td, "TL": tl})


def test_plaza_loader_sorts_ranges_and_refuses_bad_files(tmp_path):
    path = tmp_path / "p.mat"
    _plaza_mat(path, td=np.array([[3.5, 2, 1, 4.0], [1.5, 2, 0, 5.0]]))
    data = rd.load_plaza(path)
    assert data.td_reordered == 1 and data.td[:, 0].tolist() == [1.5, 3.5]
    assert data.beacons == {0: (0.0, 5.0), 1: (3.0, -4.0)}
    _plaza_mat(path, td=np.array([[1.5, 2, 9, 5.0]]))
    with pytest.raises(rd.RealDataError, match=r"\[TD\]: row 1: column 'beacon' names a beacon"):
        rd.load_plaza(path)
    with pytest.raises(rd.RealDataError, match="no such file"):
        rd.load_plaza(tmp_path / "missing.mat")
    with pytest.raises(rd.RealDataError, match="method must be one of"):
        rd.replay_plaza(data, "best")


def test_plaza_loader_names_the_recording_after_its_file(tmp_path):
    _plaza_mat(tmp_path / "Plaza2_.mat")
    assert rd.load_plaza(tmp_path / "Plaza2_.mat").name == "plaza2"
    assert rd.load_plaza(tmp_path).name == "plaza2"       # the one .mat of the folder
    _plaza_mat(tmp_path / "Other_.mat")
    with pytest.raises(rd.RealDataError, match="expected one Plaza .mat file in the folder"):
        rd.load_plaza(tmp_path)
    # ranges outside the time of the truth and the odometry: the recordings do not overlap
    _plaza_mat(tmp_path / "late.mat", td=np.array([[1.5, 2, 0, 5.0], [1e6, 2, 1, 4.0]]))
    with pytest.raises(rd.RealDataError, match=r"late.mat \[TD\]: row 2: column 'time' lies "
                                               "outside the truth"):
        rd.load_plaza(tmp_path / "late.mat")


def test_plaza_folder_reads_the_txt_tables_and_names_bad_rows(tmp_path):
    _plaza_mat(tmp_path / "Plaza1_.mat")
    (tmp_path / "Plaza1_TD.txt").write_text("1.5 2 0 5.0\n3.5 2 1 4.5\n")
    data = rd.load_plaza(tmp_path)
    assert data.td[:, 3].tolist() == [5.0, 4.5]           # from the text file, not the .mat
    (tmp_path / "Plaza1_TD.txt").write_text("1.5 2 0 5.0\n3.5 2 1\n")
    with pytest.raises(rd.RealDataError, match=r"Plaza1_TD.txt: row 2: 3 columns, expected 4"):
        rd.load_plaza(tmp_path)
    (tmp_path / "Plaza1_DR.txt").write_text("1 1 0\n2 nan 0\n")
    (tmp_path / "Plaza1_TD.txt").unlink()
    with pytest.raises(rd.RealDataError, match=r"Plaza1_DR.txt: row 2: not a finite number"):
        rd.load_plaza(tmp_path)


def test_plaza_replay_on_a_toy_plaza(tmp_path):
    """Ranges exact, odometry exact: the refinement stays on the truth; with a 2 m range bias
    the plain default is pulled off and the bias estimate learns the bias."""
    path = tmp_path / "p.mat"
    t = np.arange(0.5, 5.5, 0.5)
    beacons = {0: (0.0, 5.0), 1: (3.0, -4.0)}
    ids = np.arange(t.size) % 2
    truth = np.c_[t, np.zeros_like(t)]
    rng_true = np.array([math.hypot(truth[k, 0] - beacons[b][0], -beacons[b][1])
                         for k, b in enumerate(ids)])
    _plaza_mat(path, td=np.c_[t, np.full_like(t, 2), ids, rng_true])
    rows = rd.replay_plaza(rd.load_plaza(path), "node", range_sigma_m=0.1)
    np.testing.assert_allclose(rows.truth_x, t)           # interpolated in time
    assert rows.dr_err.max() < 1e-12                       # DRp is the truth here
    assert rows.refined_err.max() < 1e-6 and not rows.flagged.any()
    # a 2 m bias on every range: the refinement is pulled off; the bias estimate learns it
    _plaza_mat(path, td=np.c_[t, np.full_like(t, 2), ids, rng_true + 2.0])
    biased = rd.replay_plaza(rd.load_plaza(path), "paper", range_sigma_m=0.1)
    fixed = rd.replay_plaza(rd.load_plaza(path), "node+bias", range_sigma_m=0.1)
    assert biased.refined_err.mean() > 0.3
    assert fixed.bias_m.iloc[-1] == pytest.approx(2.0, abs=0.2)
    assert fixed.refined_err.iloc[-3:].max() < biased.refined_err.iloc[-3:].min()


def test_replay_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["replay", "murp", "--data", str(tmp_path / "none"), "--out",
                 str(tmp_path / "o")]) == 2
    assert "not a directory" in capsys.readouterr().err
    _toy_trial(tmp_path / "d" / "7")
    assert main(["replay", "murp", "--data", str(tmp_path / "d"), "--presets", "fast",
                 "--out", str(tmp_path / "o")]) == 2
    assert "unknown preset 'fast'" in capsys.readouterr().err
    # a single trial cannot be calibrated on the others
    assert main(["replay", "murp", "--data", str(tmp_path / "d"), "--out",
                 str(tmp_path / "o")]) == 2
    assert "calibrate needs at least two trials" in capsys.readouterr().err
    # a flag of the other dataset is an error, not silently ignored
    assert main(["replay", "plaza", "--data", str(tmp_path / "d"), "--presets", "paper",
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "unrecognized arguments: --presets" in err and len(err.splitlines()) == 1
    assert main(["replay", "murp", "--data", str(tmp_path / "d"), "--methods", "paper",
                 "--out", str(tmp_path / "o")]) == 2
    assert "unrecognized arguments: --methods" in capsys.readouterr().err
    assert main(["replay", "plaza", "--data", str(tmp_path / "d"), "--methods", "fast",
                 "--out", str(tmp_path / "o")]) == 2
    assert "unknown method 'fast'" in capsys.readouterr().err


@needs_murp
def test_murp_replay_targets_and_cli(tmp_path):
    out = tmp_path / "murp"
    assert main(["replay", "murp", "--data", str(MURP), "--trials", "16,17", "--runs", "3",
                 "--out", str(out), "--quiet"]) == 0
    summary = pd.read_csv(out / "replay_summary.csv")
    assert list(summary.columns[:6]) == ["trial", "preset", "attack", "runs", "local_mean",
                                         "refined_mean"]
    assert {"refined_p95", "honest_flag_rate"} <= set(summary.columns)
    assert len(summary) == 4 and (out / "replay_murp_16_error.png").is_file()
    # the synthetic 1 m fix: E|e| of a 3D N(0, I) is 2 sqrt(2 / pi) = 1.596 m
    assert summary.local_mean.between(1.5, 1.7).all()
    d = summary[summary.preset == "default"]
    assert (d.refined_mean < 0.75 * d.local_mean).all()   # the target
    assert (d.honest_flag_rate_max <= 0.01).all()
    # with one spoofer the honest vehicles stay within 1.1x of the attack-free replay
    trials = rd.load_murp(MURP, ["16", "17"])
    clean = rp.murp_summary(rp.replay_murp(trials, ["default"], runs=3, seed=1))
    spoof = rp.murp_summary(rp.replay_murp(trials, ["default"], runs=3, seed=1, spoofer=True))
    assert (spoof.refined_mean.to_numpy() < 1.1 * clean.refined_mean.to_numpy()).all()
    assert (spoof.honest_flag_rate_max <= 0.01).all()


@needs_murp
def test_murp_single_antenna_pair_option(tmp_path):
    out = tmp_path / "one"
    assert main(["replay", "murp", "--data", str(MURP), "--trials", "16,17", "--runs", "1",
                 "--presets", "default", "--column", "1_1", "--out", str(out), "--quiet"]) == 0
    rows = pd.read_csv(out / "replay_murp.csv")
    assert set(rows.preset) == {"default"} and rows.refined_err.notna().all()
    trial = rd.load_murp(MURP, ["16"], column="1_1")["16"]
    agg = rd.load_murp(MURP, ["16"])["16"]
    assert trial.column == "1_1"
    # a single antenna pair is a different, noisier range than the aggregate
    assert np.nanstd(trial.errors()) > 1.5 * np.nanstd(agg.errors())


@needs_plaza
def test_plaza_replay_beats_dead_reckoning():
    data = rd.load_plaza(PLAZA)
    assert data.td_reordered == 2 and len(data.beacons) == 4
    folder = rd.load_plaza(PLAZA.parent)                  # the .txt tables agree with the .mat
    np.testing.assert_array_equal(folder.td, data.td)
    np.testing.assert_array_equal(folder.dr, data.dr)
    rows = rp.replay_plaza_all(data, ["paper", "node+bias", "default"])
    summary = rp.plaza_summary(rows, data.name)
    assert (summary.refined_mean < summary.local_mean).all()
    dr_p95 = rows.groupby("preset").dr_err.quantile(0.95)
    by = summary.set_index("preset")
    assert (by.refined_p95 < dr_p95.reindex(by.index)).all()
    # the online bias estimate finds the ranges' positive bias (the README: 2.8 m on average)
    last_bias = rows[rows.preset == "node+bias"].bias_m.iloc[-1]
    assert 1.5 < last_bias < 4.0
    # the default (odometry, heading and range calibration, smoothed: the targets)
    d = by.loc["default"]
    assert d.refined_mean <= 0.5 and d.refined_p95 <= 1.2 and d.honest_flag_rate < 0.05
    assert summary.trial.unique().tolist() == ["plaza1"]
