"""The fix-error correlation estimated online (fg_refine.fixerror) and the Gauss-Markov error
state of the constant-velocity filter (fg_refine.motion)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fg_refine as fr
from fg_refine import motion
from fg_refine.fixerror import (
    CHI2_3_MEDIAN,
    MEDIAN_LOWER_QUANTILE,
    FixCorrelation,
    rho_from_g,
)
from fg_refine.integrity import chi2_cdf

FAST = settings(max_examples=40, deadline=None)
SIGMA = np.diag([4.0, 4.0, 9.0])


def _gm_errors(rng, rho, epochs, rows):
    """(T, B, 3) first-order Gauss-Markov errors of stationary covariance SIGMA."""
    chol = np.linalg.cholesky(SIGMA)
    white = rng.normal(size=(epochs, rows, 3)) @ chol.T
    e = np.empty_like(white)
    e[0] = white[0]
    for t in range(1, epochs):
        e[t] = rho * e[t - 1] + np.sqrt(1.0 - rho * rho) * white[t]
    return e


def _estimate(fixes, accel, new_regime=None, available=None):
    t, b, _ = fixes.shape
    est = FixCorrelation(b, accel)
    cov = np.broadcast_to(SIGMA, (b, 3, 3))
    for k in range(t):
        est.observe(np.ones(b, bool) if available is None else available[k], fixes[k], cov,
                    np.zeros(b, bool) if new_regime is None else new_regime[k], 1.0)
    return est


def test_the_chi_square_median_is_the_median():
    assert chi2_cdf(CHI2_3_MEDIAN, 3) == pytest.approx(0.5, abs=1e-12)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 7, 16, 31, 32])
def test_the_median_quantile_covers_its_share_of_medians(n):
    """c_n by order statistics: 200,000 medians of n chi2_3 draws fall below it 5 % of the
    time for odd n (exact, within the simulation's +-0.3 %) and 3-5 % for even n (the mean of
    the two middle samples' quantiles errs towards calling receivers white)."""
    rng = np.random.default_rng(n)
    share = np.mean(np.median(rng.chisquare(3, (200_000, n)), axis=1)
                    <= MEDIAN_LOWER_QUANTILE[n - 1])
    if n % 2:
        assert share == pytest.approx(0.05, abs=0.003)
    else:
        assert 0.028 <= share <= 0.05


def test_one_sample_gives_the_chi_square_tail_and_many_the_normal_limit():
    """n = 1: c_1 is the 5 % quantile of chi2_3 itself (0.3518); n = 31: within 2 % of the
    normal approximation m_3 (1 - z s / sqrt(n)) of the median's standard error."""
    assert MEDIAN_LOWER_QUANTILE[0] == pytest.approx(0.351846, abs=1e-5)
    assert chi2_cdf(MEDIAN_LOWER_QUANTILE[0], 3) == pytest.approx(0.05, abs=1e-9)
    density = np.sqrt(CHI2_3_MEDIAN / (2.0 * np.pi)) * np.exp(-CHI2_3_MEDIAN / 2.0)
    relative_se = 1.0 / (2.0 * density * CHI2_3_MEDIAN)  # of a median of chi2_3, times sqrt(n)
    normal = CHI2_3_MEDIAN * (1.0 - 1.6449 * relative_se / np.sqrt(31))
    assert MEDIAN_LOWER_QUANTILE[30] == pytest.approx(normal, rel=0.06)


@FAST
@given(st.floats(0.0, 1.0))
def test_rho_from_g_inverts_the_second_difference_variance(rho):
    g = 6.0 - 8.0 * rho + 2.0 * rho * rho
    assert rho_from_g(g) == pytest.approx(rho, abs=1e-9)


@pytest.mark.parametrize(("rho", "below"), [(0.0, 0.0), (0.5, 0.2), (0.9, 0.05), (0.967, 0.02)])
def test_the_estimate_recovers_the_correlation_of_moving_receivers(rho, below):
    """3,000 receivers on platforms that accelerate at 0.3 m/s^2 per axis, errors of lag-one
    correlation rho, 30 epochs: the estimate is a lower confidence limit (g at its one-sided
    95 % upper limit), so most receivers find at most the true rho and the median lies a little
    below it (measured: 0 / 0.324 / 0.860 / 0.954, 8-13 % above the truth, more than the 5 %
    of the limit alone because the platform's motion share is subtracted as its mean); white
    errors are found white (median 0, 90th percentile 0)."""
    rng = np.random.default_rng(5)
    b, t, accel = 3000, 30, 0.3
    v = rng.normal(0.0, 1.0, (b, 3)) + np.cumsum(rng.normal(0.0, accel, (t, b, 3)), axis=0)
    truth = np.cumsum(v, axis=0)
    est = _estimate(truth + _gm_errors(rng, rho, t, b), accel).rho(1.0)
    assert rho - below <= np.median(est) <= rho + 1e-12
    assert np.mean(est > rho) < 0.15
    if rho == 0.0:
        assert np.percentile(est, 90) < 0.05


def test_a_jump_of_the_fix_spoils_two_samples_not_the_estimate():
    """A 30 m step at epoch 15 makes two second differences huge; the median ignores them."""
    rng = np.random.default_rng(8)
    errors = _gm_errors(rng, 0.9, 30, 500)
    jumped = errors.copy()
    jumped[15:, :, 0] += 30.0
    clean, spoiled = _estimate(errors, 0.1).rho(1.0), _estimate(jumped, 0.1).rho(1.0)
    assert np.mean(np.abs(spoiled - clean)) < 0.03
    # a mean of the same samples would have been dragged to white
    assert np.median(spoiled) > 0.8


def test_no_difference_crosses_a_new_regime_or_a_missing_fix():
    """Identical fixes say rho = 1 after three epochs; a new regime at epoch 2, or no fix at
    epoch 1, leaves too few consecutive fixes and the estimate at 0 (white, as reported)."""
    fixes = np.zeros((4, 1, 3))
    assert _estimate(fixes[:3], 0.1).rho(1.0)[0] > 0.99
    regime = np.zeros((4, 1), bool)
    regime[2] = True
    assert _estimate(fixes, 0.1, new_regime=regime).rho(1.0)[0] == 0.0
    gap = np.ones((4, 1), bool)
    gap[1] = gap[2] = False
    assert _estimate(fixes, 0.1, available=gap).rho(1.0)[0] == 0.0


def test_the_correlation_is_carried_to_another_epoch_length():
    rng = np.random.default_rng(3)
    est = _estimate(_gm_errors(rng, 0.8, 20, 4), 0.1)
    np.testing.assert_allclose(est.rho(2.0), est.rho(1.0) ** 2, rtol=1e-12)
    np.testing.assert_allclose(est.rho(0.5), np.sqrt(est.rho(1.0)), rtol=1e-12)


@FAST
@given(st.integers(0, 10_000))
def test_a_white_error_state_is_the_white_filter(seed):
    """rho = 0: the error state is redrawn each epoch and z = p + b exactly is the 6-state
    filter's fix of covariance Sigma: the same (p, v) and covariance, whatever b held."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(9, 9))
    p9 = a @ a.T + 0.1 * np.eye(9)
    x9 = rng.normal(size=9)
    x6, p6 = x9[:6], p9[:6, :6]
    z, r = rng.normal(size=3), np.diag(rng.uniform(0.5, 3.0, 3))
    six = motion.update(*motion.predict(x6, p6, 0.7, 0.5), z, r, "position")
    fe = motion.FixError(np.array(0.0), r, np.array(False))
    nine = motion.update(*motion.predict(x9, p9, 0.7, 0.5, fix_error=fe), z, np.zeros((3, 3)),
                         "fix")
    np.testing.assert_allclose(nine[0][:6], six[0], atol=1e-10)
    np.testing.assert_allclose(nine[1][:6, :6], six[1], atol=1e-10)


def test_predicting_the_error_state_by_hand():
    """b = (1, 0, 0) with P_bb = I, rho = 0.5, Sigma = 4 I: b -> 0.5 b, P_bb -> 0.25 I +
    (1 - 0.25) 4 I = 3.25 I, its cross-covariance with p halved."""
    x, p = np.zeros(9), np.eye(9)
    x[6] = 1.0
    p[0, 6] = p[6, 0] = 0.5
    xn, pn = motion.predict(x, p, 1.0, 1e-6, fix_error=motion.FixError(
        np.array(0.5), 4.0 * np.eye(3), np.array(False)))
    assert xn[6] == pytest.approx(0.5)
    np.testing.assert_allclose(pn[6:, 6:], 3.25 * np.eye(3), atol=1e-9)
    assert pn[0, 6] == pytest.approx(0.25)


def test_an_unknown_correlation_walks_the_error_by_hand():
    """Before any sample: rho = 1 with the walk 2 Sigma, P_bb = I -> I + 8 I, b and its
    cross-covariances kept."""
    x, p = np.zeros(9), np.eye(9)
    x[6] = 1.0
    p[0, 6] = p[6, 0] = 0.5
    xn, pn = motion.predict(x, p, 1.0, 1e-6, fix_error=motion.FixError(
        np.array(1.0), 4.0 * np.eye(3), np.array(False), None, np.array(True)))
    assert xn[6] == 1.0
    np.testing.assert_allclose(pn[6:, 6:], 9.0 * np.eye(3), atol=1e-9)
    assert pn[0, 6] == pytest.approx(0.5)


def _second_fix_nees(rho_true, unknown, rows=20_000, seed=4):
    """NEES of the position after two fixes (first of a new regime, then one whose correlation
    with it is rho_true), from a vague standing start, the second fused as white (rho = 0) or
    as unknown (the walk)."""
    rng = np.random.default_rng(seed)
    e0 = rng.normal(size=(rows, 3)) @ np.linalg.cholesky(SIGMA).T
    e1 = rho_true * e0 + np.sqrt(1.0 - rho_true**2) * (
        rng.normal(size=(rows, 3)) @ np.linalg.cholesky(SIGMA).T)
    x = np.zeros((rows, 9))
    p = np.zeros((rows, 9, 9))
    p[:, :3, :3], p[:, 3:6, 3:6] = 400.0 * np.eye(3), 4.0 * np.eye(3)
    sig = np.broadcast_to(SIGMA, (rows, 3, 3))
    zero, one = np.zeros(rows, bool), np.ones(rows, bool)
    fe = motion.FixError(np.ones(rows), sig, one)
    x, p = motion.predict(x, p, 1.0, 0.1, fix_error=fe)
    x[:, 6:], p[:, 6:, :], p[:, :, 6:], p[:, 6:, 6:] = 0.0, 0.0, 0.0, SIGMA
    x, p = motion.update(x, p, e0, np.zeros((rows, 3, 3)), "fix")
    fe = motion.FixError(np.full(rows, 1.0 if unknown else 0.0), sig, zero, None,
                         one if unknown else None)
    x, p = motion.update(*motion.predict(x, p, 1.0, 0.1, fix_error=fe), e1,
                         np.zeros((rows, 3, 3)), "fix")
    err = x[:, :3]  # the truth stands at 0 (its 0.1 m/s^2 motion is left out of the draws)
    return float(np.mean(np.einsum("bi,bij,bj->b", err, np.linalg.inv(p[:, :3, :3]), err)))


@pytest.mark.parametrize("rho_true", [0.0, 0.5, 0.9, 1.0])
def test_the_walk_is_consistent_whatever_the_correlation(rho_true):
    """The second fix of a regime, with no sample to say how its error relates to the first:
    the walk's NEES stays below 3 (3 dof) for every true rho, where counting the two as
    independent is overconfident once they share their error (measured, 20,000 rows, rho 0 /
    0.5 / 0.9 / 1: walk 1.15 / 1.53 / 1.83 / 1.90, white 2.51 / 3.57 / 4.44 / 4.66; below 3 at
    rho = 0 because the filter allows for motion the standing truth does not make)."""
    walk, white = (_second_fix_nees(rho_true, unknown=u) for u in (True, False))
    assert walk < 2.5 and walk < white
    if rho_true >= 0.9:
        assert white > 4.0
    if rho_true == 0.0:
        assert white < 3.0


def test_no_sample_is_what_sampled_says():
    fixes = np.zeros((3, 2, 3))
    est = FixCorrelation(2, 0.1)
    cov = np.broadcast_to(SIGMA, (2, 3, 3))
    for k in range(3):
        assert not est.sampled.any()
        est.observe(np.array([True, k != 1]), fixes[k], cov, np.zeros(2, bool), 1.0)
    assert est.sampled.tolist() == [True, False]  # a missing fix breaks the second's chain


def _alone(config, errors):
    """A node with no neighbours fed fixes truth + errors (T, 3) of covariance SIGMA at a
    standing truth: its last covariance and error."""
    node = fr.UavNode(config, initial=fr.Prior(np.zeros(3), SIGMA), engine="batch")
    for t, e in enumerate(errors):
        step = node.step(fr.Prior(e, SIGMA), [], now=float(t))
    return step.state.covariance, step.state.position


def test_a_persistent_fix_error_is_not_averaged_away():
    """Fix errors correlated over 100 epochs, 25 fixes: the white model shrinks its covariance
    as if it had averaged 25 independent errors (and is overconfident), the estimated one keeps
    most of the reported covariance, which is what the error still is (measured: NEES 6.0
    against 4.2 over these 40 runs; 3 is consistent)."""
    rng = np.random.default_rng(11)
    white_cfg = fr.NodeConfig(motion=fr.ConstantVelocity(fix_correlation="white"),
                              integrity=fr.IntegrityConfig.disabled())
    est_cfg = fr.NodeConfig(integrity=fr.IntegrityConfig.disabled())
    nees = {"white": [], "estimated": []}
    for _ in range(40):
        errors = _gm_errors(rng, float(np.exp(-1.0 / 100.0)), 25, 1)[:, 0]
        for name, cfg in (("white", white_cfg), ("estimated", est_cfg)):
            cov, pos = _alone(cfg, errors)
            nees[name].append(pos @ np.linalg.solve(cov, pos))
            if name == "white":
                assert np.trace(cov) < 0.5 * np.trace(SIGMA)
            else:
                assert np.trace(cov) > 0.5 * np.trace(SIGMA)
    assert np.mean(nees["white"]) > 5.0           # 3 is consistent
    assert 1.5 < np.mean(nees["estimated"]) < 4.6


def test_fix_correlation_validation():
    with pytest.raises(fr.FgRefineError, match="fix_correlation"):
        fr.ConstantVelocity(fix_correlation="pink")
    with pytest.raises(fr.FgRefineError, match="accel_sigma_mps2"):
        fr.ConstantVelocity(accel_sigma_mps2=-1.0)


def test_bootstrap_prior_is_the_prior_the_step_fuses():
    """A node's bootstrap_prior counts this fix's own sample of the correlation as step does:
    over correlated fixes, the previewed prior and the one step reports are the same, epoch by
    epoch, and the preview leaves the node as it was."""
    rng = np.random.default_rng(21)
    errors = _gm_errors(rng, 0.95, 8, 1)[:, 0]
    node = fr.UavNode(fr.NodeConfig(integrity=fr.IntegrityConfig.disabled()),
                      initial=fr.Prior(np.zeros(3), SIGMA), engine="batch")
    for t, e in enumerate(errors):
        fix = fr.Prior(e, SIGMA)
        preview, _ = node.bootstrap_prior(fix, dt_s=1.0 if t else None)
        again, _ = node.bootstrap_prior(fix, dt_s=1.0 if t else None)
        step = node.step(fix, [], now=float(t))
        np.testing.assert_array_equal(preview.position, again.position)
        np.testing.assert_allclose(preview.position, step.prior.position, atol=1e-12)
        np.testing.assert_allclose(preview.covariance, step.prior.covariance, atol=1e-12)
