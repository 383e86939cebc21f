"""Own-fix integrity (fg_refine.integrity, the fix-error block of fg_refine.motion, the node's
response) and the own-fix experiment (analysis.ownfix, ``fg-refine own-fix``)."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fg_refine as fr
from analysis.ownfix import SWEEP_COLUMNS, own_fix_measures
from fg_refine import motion
from fg_refine.integrity import FixIntegrity, chi2_cdf, chi2_quantile

FAST = settings(max_examples=60, deadline=None, derandomize=True)


# --- the chi-square the test's limits come from ----------------------------------------------

@pytest.mark.parametrize("x", [0.01, 0.5, 3.0, 11.3, 40.0])
def test_chi2_cdf_closed_forms(x):
    assert chi2_cdf(x, 2) == pytest.approx(1.0 - math.exp(-x / 2.0), rel=1e-12)
    assert chi2_cdf(x, 1) == pytest.approx(math.erf(math.sqrt(x / 2.0)), rel=1e-12)
    three = math.erf(math.sqrt(x / 2)) - math.sqrt(2 * x / math.pi) * math.exp(-x / 2)
    assert chi2_cdf(x, 3) == pytest.approx(three, rel=1e-10)


def test_chi2_quantile_published_values():
    # the tables' chi2_3(0.999) = 16.266 and chi2_10(0.99) = 23.209
    assert chi2_quantile(0.999, 3) == pytest.approx(16.2662362, rel=1e-8)
    assert chi2_quantile(0.99, 10) == pytest.approx(23.2092512, rel=1e-8)


@FAST
@given(st.floats(1e-6, 1 - 1e-9), st.integers(1, 40))
def test_chi2_quantile_inverts_the_cdf(p, dof):
    assert chi2_cdf(chi2_quantile(p, dof), dof) == pytest.approx(p, rel=1e-8, abs=1e-12)


# --- the test on hand-made geometry ------------------------------------------------------------

NEIGHBOURS = np.array([[30.0, 0.0, 5.0], [0.0, 32.0, -8.0], [-25.0, -20.0, 15.0],
                      [5.0, -10.0, -30.0]])
NB_COV = 0.25 * np.eye(3)


def _epoch(test, truth, fix, ranges=None, fix_sigma=1.0, nb=NEIGHBOURS, ids=(1, 2, 3, 4)):
    k = nb.shape[0]
    rng = np.linalg.norm(nb - truth, axis=1) if ranges is None else ranges
    return test.check(np.array([True]), fix[None], fix_sigma**2 * np.eye(3)[None],
                      np.ones((1, k), dtype=bool), np.array([ids], dtype=np.int64), nb[None],
                      rng[None], np.full((1, k), 0.3), np.broadcast_to(NB_COV, (1, k, 3, 3)))


def test_a_jumped_fix_is_suspect_once_its_witnesses_are_checked():
    test = FixIntegrity(1, window_epochs=6, width=6, false_alarm=1e-5, huber_k=1.345)
    truth = np.zeros(3)
    jump = np.array([8.0, -6.0, 0.0])
    first = _epoch(test, truth, truth + jump)
    assert not first[0][0]  # heard once only: no witness has been checked yet
    suspect, stat, bias, bias_cov = _epoch(test, truth, truth + jump)
    assert suspect[0] and stat[0] > chi2_quantile(1 - 1e-5, 3)
    # exact ranges from four directions: the linear fit recovers the jump to second order
    np.testing.assert_allclose(bias[0], jump, atol=1.5)
    assert np.all(np.linalg.eigvalsh(bias_cov[0]) > 0)


def test_an_honest_fix_passes_and_the_window_forgets_a_past_jump():
    test = FixIntegrity(1, window_epochs=3, width=6, false_alarm=1e-5, huber_k=1.345)
    truth = np.zeros(3)
    for _ in range(3):
        assert not _epoch(test, truth, truth + [0.3, -0.2, 0.1])[0][0]
    # the first jumped epoch mixes with honest ones in every window; the second is caught
    _epoch(test, truth, truth + [15.0, 0.0, 0.0])
    assert _epoch(test, truth, truth + [15.0, 0.0, 0.0])[0][0]
    # the fix is honest again: once the jumped epochs have left the window, it passes
    verdicts = [_epoch(test, truth, truth + [0.2, 0.1, 0.0])[0][0] for _ in range(4)]
    assert verdicts[-1] is np.False_ or not verdicts[-1]


def test_a_neighbour_whose_broadcasts_jump_testifies_to_nothing():
    """A spoofer redrawing its claimed position every epoch (with a tiny claimed covariance)
    fails the kinematic check, so an honest fix is not called biased because of it."""
    test = FixIntegrity(1, window_epochs=6, width=6, false_alarm=1e-5, huber_k=1.345)
    rng = np.random.default_rng(4)
    truth = np.zeros(3)
    liar_truth = np.array([[8.0, 3.0, 0.0]])
    for _ in range(8):
        claimed = liar_truth + rng.uniform(-20, 20, (1, 3))
        ranges = np.linalg.norm(liar_truth - truth, axis=1)
        suspect = _epoch(test, truth, truth + rng.normal(0, 0.5, 3), ranges=ranges,
                         nb=claimed, ids=(7,))[0]
        assert not suspect[0]


def test_false_alarms_stay_near_alpha_when_the_model_holds():
    """2,000 honest UAVs, random geometry and noise drawn from the very model the test assumes
    (white fix and range noise, each neighbour's error constant over the window): the share of
    UAV-epochs called suspect stays of the order of alpha times the two windows tried."""
    rows, epochs, k, alpha = 2000, 10, 3, 1e-3
    rng = np.random.default_rng(11)
    test = FixIntegrity(rows, window_epochs=6, width=k, false_alarm=alpha, huber_k=1.345)
    truth = rng.uniform(-5, 5, (rows, 3))
    nb_true = truth[:, None, :] + rng.normal(0, 10.0, (rows, k, 3))
    nb_err = rng.normal(0, 0.5, (rows, k, 3))  # persistent, covariance NB_COV
    fix_sigma = rng.uniform(0.8, 4.0, rows)
    fix_cov = fix_sigma[:, None, None] ** 2 * np.eye(3)
    called = 0
    for _ in range(epochs):
        fix = truth + fix_sigma[:, None] * rng.normal(size=(rows, 3))
        ranges = np.linalg.norm(nb_true - truth[:, None, :], axis=2) + rng.normal(0, 0.3, (rows, k))
        suspect = test.check(np.ones(rows, bool), fix, fix_cov, np.ones((rows, k), bool),
                             np.tile(np.arange(k), (rows, 1)), nb_true + nb_err, ranges,
                             np.full((rows, k), 0.3), np.broadcast_to(NB_COV, (rows, k, 3, 3)))[0]
        called += int(suspect.sum())
    assert called / (rows * epochs) < 10 * alpha


def _filtered_witness_alarms(step_m2, rows=3000, epochs=12, k=3, alpha=1e-3, seed=12):
    """Honest UAVs whose neighbours report filtered estimates: each error an AR(1) process of
    stationary covariance S = 4 I and lag-one correlation S (S + q)^-1 = 4 / 7 (q = 3 m^2,
    the motion of a UAV at 1.73 m/s over a 1 s epoch), the fix and ranges white. The share of
    UAV-epochs the test calls suspect when it is told ``step_m2``."""
    rng = np.random.default_rng(seed)
    test = FixIntegrity(rows, window_epochs=6, width=k, false_alarm=alpha, huber_k=1.345)
    s_m2, rho = 4.0, 4.0 / 7.0
    truth = rng.uniform(-5, 5, (rows, 3))
    nb_true = truth[:, None, :] + rng.normal(0, 10.0, (rows, k, 3))
    nb_err = rng.normal(0, np.sqrt(s_m2), (rows, k, 3))
    fix_cov = np.broadcast_to(np.eye(3), (rows, 3, 3))
    called = 0
    for _ in range(epochs):
        nb_err = rho * nb_err + np.sqrt((1 - rho**2) * s_m2) * rng.normal(size=nb_err.shape)
        fix = truth + rng.normal(size=(rows, 3))
        ranges = np.linalg.norm(nb_true - truth[:, None, :], axis=2) + rng.normal(0, 0.3, (rows, k))
        called += int(test.check(np.ones(rows, bool), fix, fix_cov, np.ones((rows, k), bool),
                                 np.tile(np.arange(k), (rows, 1)), nb_true + nb_err, ranges,
                                 np.full((rows, k), 0.3),
                                 np.broadcast_to(s_m2 * np.eye(3), (rows, k, 3, 3)),
                                 step_m2)[0].sum())
    return called / (rows * epochs)


def test_a_witness_error_decorrelates_by_its_motion():
    """Witnesses whose errors are filtered estimates, corrected every epoch: modelled as
    constant over the window (step_m2 = 0, the test before 2026-12-15's seventh session) the
    test calls 35 times alpha of honest UAV-epochs suspect, with the decorrelation rho =
    tr(S (S + Q)^-1) / 3 about alpha (measured: 3.5 % against 0.11 %, alpha 0.1 %)."""
    assert _filtered_witness_alarms(3.0) < 2e-3
    assert _filtered_witness_alarms(0.0) > 1e-2


def test_the_decorrelation_by_hand():
    """Two epochs of one witness, S = 3 I, Q = 3 I: rho = 1/2 per epoch, so the window's
    covariance between its two ranges along one line of sight is u^T S u rho = 1.5 m^2."""
    test = FixIntegrity(1, window_epochs=2, width=1, false_alarm=1e-3, huber_k=1.345)
    nb = np.array([[[10.0, 0.0, 0.0]]])
    for _ in range(2):
        test.check(np.array([True]), np.zeros((1, 3)), np.eye(3)[None], np.ones((1, 1), bool),
                   np.array([[5]]), nb, np.array([[10.0]]), np.full((1, 1), 0.3),
                   3.0 * np.eye(3)[None, None], 3.0)
    entries = np.nonzero(test.ok)
    _, _, _, cov, _ = test._entries(entries, np.array([0]))
    assert cov[0, 0, 1] == pytest.approx(1.5)
    # on the diagonal: range 0.3^2, fix 1, witness 3, and the second order tr((P S)^2) / (2 d^2)
    # = 2 * 4^2 / 200 of S = 1 + 3 m^2 off the line of sight
    assert cov[0, 0, 0] == pytest.approx(0.09 + 1.0 + 3.0 + 0.16)


def test_packing_rows_in_groups_changes_no_answer(monkeypatch):
    """The rows are packed by their count of ranges for speed; one pack of all gives the same
    verdicts, statistics and estimates."""
    import fg_refine.integrity as integrity

    def run():
        rng = np.random.default_rng(5)
        rows, k = 300, 6
        test = FixIntegrity(rows, window_epochs=6, width=k, false_alarm=1e-3, huber_k=1.345)
        nb = rng.normal(0, 12.0, (rows, k, 3))
        out = []
        for t in range(8):
            valid = rng.random((rows, k)) < 0.5
            fix = rng.normal(0, 2.0, (rows, 3)) + (t >= 4) * np.array([9.0, 0, 0])
            ranges = np.linalg.norm(nb, axis=2) + rng.normal(0, 0.3, (rows, k))
            out.append(test.check(np.ones(rows, bool), fix, np.broadcast_to(4 * np.eye(3),
                                  (rows, 3, 3)), valid, np.tile(np.arange(k), (rows, 1)), nb,
                                  ranges, np.full((rows, k), 0.3),
                                  np.broadcast_to(NB_COV, (rows, k, 3, 3))))
        return out

    grouped = run()
    monkeypatch.setattr(integrity, "PACK_GROUPS", ((2, 1 << 30),))
    single = run()
    assert sum(int(g[0].sum()) for g in grouped) > 0  # the jump is seen somewhere
    for g, o in zip(grouped, single, strict=True):
        np.testing.assert_array_equal(g[0], o[0])
        for a, b in zip(g[1:], o[1:], strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)


# --- the fix-error block of the motion filter ----------------------------------------------------

@FAST
@given(st.integers(0, 10_000))
def test_a_closed_error_block_changes_nothing(seed):
    """With b = 0 and P_bb = 0 the 9-state filter is the 6-state one: predict, the fix update
    and conditioning on a refined position give the same (p, v) and covariance."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(6, 6))
    p6 = a @ a.T + 0.1 * np.eye(6)
    x6 = rng.normal(size=6)
    x9, p9 = np.zeros(9), np.zeros((9, 9))
    x9[:6], p9[:6, :6] = x6, p6
    z, r = rng.normal(size=3), np.diag(rng.uniform(0.5, 3.0, 3))
    six = motion.update(*motion.predict(x6, p6, 0.7, 0.5), z, r, "position")
    nine = motion.update(*motion.predict(x9, p9, 0.7, 0.5, np.array(0.0)), z, r, "fix")
    np.testing.assert_allclose(nine[0][:6], six[0], atol=1e-12)
    np.testing.assert_allclose(nine[1][:6, :6], six[1], atol=1e-12)
    assert np.all(nine[0][6:] == 0) and np.all(nine[1][6:] == 0) and np.all(nine[1][:, 6:] == 0)
    post = (six[0][:3] + 0.1, 0.5 * six[1][:3, :3])
    c6 = motion.condition_on_position(*six, *post)
    c9 = motion.condition_on_position(*nine, *post)
    np.testing.assert_allclose(c9[0][:6], c6[0], atol=1e-10)
    np.testing.assert_allclose(c9[1][:6, :6], c6[1], atol=1e-10)


def test_an_open_block_makes_the_fix_a_measurement_of_p_plus_b():
    """By hand: prior p ~ N(0, I), b ~ N(0, 100 I) independent, fix z = (10, 0, 0) with R = I:
    S = P_pp + P_bb + R = 102 I, so p moves by 10/102 and b by 1000/102."""
    x, p = np.zeros(9), np.zeros((9, 9))
    p[:3, :3], p[3:6, 3:6], p[6:, 6:] = np.eye(3), np.eye(3), 100.0 * np.eye(3)
    xn, pn = motion.update(x, p, np.array([10.0, 0, 0]), np.eye(3), "fix")
    assert xn[0] == pytest.approx(10.0 / 102.0)
    assert xn[6] == pytest.approx(1000.0 / 102.0)
    assert pn[0, 0] == pytest.approx(1.0 - 1.0 / 102.0)
    assert pn[0, 6] == pytest.approx(-100.0 / 102.0)


# --- the node's response ---------------------------------------------------------------------

def _neighbours(truth, rng):
    return [fr.Neighbour(j, pos, float(np.linalg.norm(pos - truth)) + rng.normal(0, 0.3), 0.3,
                         0.8, covariance=NB_COV) for j, pos in enumerate(NEIGHBOURS)]


def test_a_node_does_not_follow_a_jump_of_its_own_fix():
    rng = np.random.default_rng(2)
    truth = np.zeros(3)
    fix_cov = np.diag([4.0, 4.0, 9.0])
    runs = {}
    for name, config in (("integrity", fr.NodeConfig()),
                         ("trusting", fr.NodeConfig(integrity=fr.IntegrityConfig.disabled()))):
        node = fr.UavNode(config, initial=fr.Prior(truth, fix_cov), engine="batch")
        flags, errors = [], []
        for t in range(16):
            jump = np.array([25.0, 0.0, 0.0]) if t >= 8 else np.zeros(3)
            fix = fr.Prior(truth + jump + rng.normal(0, 1.0, 3), fix_cov)
            step = node.step(fix, _neighbours(truth, rng), now=float(t))
            flags.append(step.own_fix_suspect)
            errors.append(float(np.linalg.norm(step.state.position - truth)))
        runs[name] = flags, errors
    flags, errors = runs["integrity"]
    assert not any(flags[:8])
    assert all(flags[9:])  # raised by the epoch after the jump, and held
    trusting = runs["trusting"]
    # follows the jump (not all the way: trust checks the honest ranges against the prior, not
    # the jumped fix, so they still pull a little; against the fix it ends beyond 20 m)
    assert not any(trusting[0]) and min(trusting[1][12:]) > 15.0
    # the suspect node keeps the fix's increments and takes its place from the four ranges
    # (trust forgot the flags it raised against the jumped fix): back within 1.5 m
    assert max(errors[12:]) < 1.5


def test_without_witnesses_only_a_jump_against_the_prediction_is_caught():
    """No neighbour at all: a fix that moves as a UAV can is never suspect; one that jumps
    30 m between two epochs is (the fix against the filter's prediction), and the node then
    keeps its prediction instead of the jumped fix."""
    node = fr.UavNode(fr.NodeConfig(), initial=fr.Prior(np.zeros(3), np.eye(3)))
    for t in range(8):
        step = node.step(fr.Prior([1.0 * t, 0, 0], np.eye(3)), [], now=float(t))
        assert not step.own_fix_suspect
    step = node.step(fr.Prior([38.0, 0, 0], np.eye(3)), [], now=8.0)
    assert step.own_fix_suspect
    assert abs(step.state.position[0] - 8.0) < 3.0  # where the UAV is, not where the fix is


def test_a_fix_of_a_new_accuracy_regime_is_not_a_jump():
    """The cold start ends: the receiver reports a 16x smaller variance and its (correlated)
    error starts afresh, 12 m from where the old one had put the prediction. That is not a
    spoof: the jump test leaves the first fix of a new regime out (REGIME_CHANGE)."""
    node = fr.UavNode(fr.NodeConfig(), initial=fr.Prior(np.zeros(3), 16 * np.eye(3)))
    for t in range(6):
        node.step(fr.Prior([12.0, 0, 0], 16 * np.eye(3)), [], now=float(t))
    step = node.step(fr.Prior([0.0, 0, 0], np.eye(3)), [], now=6.0)
    assert not step.own_fix_suspect
    # the same move at the same accuracy is a jump
    node = fr.UavNode(fr.NodeConfig(), initial=fr.Prior(np.zeros(3), np.eye(3)))
    for t in range(6):
        node.step(fr.Prior([12.0, 0, 0], np.eye(3)), [], now=float(t))
    assert node.step(fr.Prior([0.0, 0, 0], np.eye(3)), [], now=6.0).own_fix_suspect


def test_integrity_config_validation():
    with pytest.raises(fr.FgRefineError, match="false_alarm"):
        fr.IntegrityConfig(false_alarm=0.0)
    with pytest.raises(fr.FgRefineError, match="window_epochs"):
        fr.IntegrityConfig(window_epochs=0)
    with pytest.raises(fr.FgRefineError, match="does nothing"):
        fr.IntegrityConfig(enabled=False, huber_k=2.0)
    # the published node with the test added reads reported covariances for it
    cfg = fr.NodeConfig.paper().replace(integrity=fr.IntegrityConfig())
    assert cfg.reads_reported_covariance and not fr.NodeConfig.paper().reads_reported_covariance


# --- the experiment's measures, by hand ------------------------------------------------------

def test_own_fix_measures_by_hand():
    """One run, 4 epochs (cold start 1), 3 UAVs: UAV 0 is a victim from epoch 2, flagged at 3
    (delay 1); UAV 1 is honest and flagged once after the cold start (1 of its 3 epochs);
    UAV 2 is honest, never flagged."""
    rows = []
    for t in range(4):
        for u in range(3):
            rows.append({"run": 0, "epoch": t, "uav": u, "honest": True,
                         "own_fix_attacked": u == 0 and t >= 2,
                         "own_fix_suspect": (u == 0 and t == 3) or (u == 1 and t == 2),
                         "refined_err": [4.0, 1.0, 3.0][u] + t, "local_err": 10.0 * t})
    measures, per_run = own_fix_measures(pd.DataFrame(rows), 3, 4, 1)
    assert measures["victim_final_m"] == pytest.approx(7.0)
    assert measures["victim_fix_final_m"] == pytest.approx(30.0)
    assert measures["honest_final_m"] == pytest.approx((4.0 + 6.0) / 2)
    assert measures["detected_pct"] == 100.0
    assert measures["detection_delay_median_epochs"] == 1.0
    assert measures["false_alarm_pct"] == pytest.approx(100.0 / 6)
    assert int(per_run["victims"].iloc[0]) == 1


# --- the command ---------------------------------------------------------------------------------

def fg(*args):
    return subprocess.run([sys.executable, "-m", "analysis", *args], capture_output=True,
                          text=True, timeout=600)


def test_own_fix_command_contract(tmp_path):
    res = fg("own-fix", "--attack", "gnss-denied", "--fractions", "0,0.5", "--runs", "3",
             "--seed", "2", "--out", str(tmp_path), "--quiet")
    assert res.returncode == 0, res.stderr
    table = pd.read_csv(tmp_path / "own_fix_sweep.csv")
    assert tuple(table.columns) == SWEEP_COLUMNS
    assert list(table["preset"]) == ["paper", "default", "paper", "default"]
    assert table["victim_final_m"].iloc[:2].isna().all()  # no victims at fraction 0
    assert table["detected_pct"].isna().all()  # jammed: no fix to test
    assert table["victim_fix_final_m"].isna().all()
    assert (table["runs"] == 3).all()
    for name in ("own_fix_runs.csv", "own_fix_epochs.csv", "own_fix.png"):
        assert (tmp_path / name).stat().st_size > 0


@pytest.mark.parametrize("args, needle", [
    (("--fractions", "0,1"), "[0, 1)"),
    (("--fractions", "0.1,0.1"), "repeat"),
    (("--fractions", ","), "[0, 1)"),
    (("--attack", "spoofing"), "invalid choice"),
    (("--presets", "paper,nope"), "unknown preset"),
])
def test_own_fix_bad_input_is_one_line_and_exit_2(tmp_path, args, needle):
    res = fg("own-fix", *args, "--runs", "2", "--out", str(tmp_path), "--quiet")
    assert res.returncode == 2
    assert needle in res.stderr and res.stderr.count("\n") == 1
    assert not (tmp_path / "own_fix_sweep.csv").exists()
