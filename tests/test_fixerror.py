"""The fix-error correlation estimated online (fg_refine.fixerror) and the Gauss-Markov error
state of the constant-velocity filter (fg_refine.motion)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fg_refine as fr
from fg_refine import motion
from fg_refine.fixerror import CHI2_3_MEDIAN, MEDIAN_SE, FixCorrelation, rho_from_g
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


def test_the_median_standard_error_by_simulation():
    """The relative standard error of the median of n chi2_3 samples is MEDIAN_SE / sqrt(n)
    (asymptotically): 20,000 medians of 200 samples agree within 3 %."""
    rng = np.random.default_rng(1)
    medians = np.median(rng.chisquare(3, (20_000, 200)), axis=1)
    assert np.std(medians) / CHI2_3_MEDIAN * np.sqrt(200) == pytest.approx(MEDIAN_SE, rel=0.03)


@FAST
@given(st.floats(0.0, 1.0))
def test_rho_from_g_inverts_the_second_difference_variance(rho):
    g = 6.0 - 8.0 * rho + 2.0 * rho * rho
    assert rho_from_g(g) == pytest.approx(rho, abs=1e-9)


@pytest.mark.parametrize(("rho", "below"), [(0.0, 0.0), (0.5, 0.15), (0.9, 0.04), (0.967, 0.015)])
def test_the_estimate_recovers_the_correlation_of_moving_receivers(rho, below):
    """3,000 receivers on platforms that accelerate at 0.3 m/s^2 per axis, errors of lag-one
    correlation rho, 30 epochs: the estimate is a lower confidence limit (g at its one-sided
    95 % upper limit), so most receivers find at most the true rho and the median lies a little
    below it (measured: 0 / 0.359 / 0.868 / 0.957, 12-18 % above the truth); white errors are
    found white (median 0, 90th percentile 0.04)."""
    rng = np.random.default_rng(5)
    b, t, accel = 3000, 30, 0.3
    v = rng.normal(0.0, 1.0, (b, 3)) + np.cumsum(rng.normal(0.0, accel, (t, b, 3)), axis=0)
    truth = np.cumsum(v, axis=0)
    est = _estimate(truth + _gm_errors(rng, rho, t, b), accel).rho(1.0)
    assert rho - below <= np.median(est) <= rho + 1e-12
    assert np.mean(est > rho) < 0.2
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
