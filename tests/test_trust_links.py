"""Algorithm 3 (trust) and eq. 3 (link quality) by hand; neighbour selection."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import fg_refine as fr


def nb(id_, pos, rng_m, sigma=0.5, weight=1.0, stamp=None):
    return fr.Neighbour(id_, pos, rng_m, sigma, weight, stamp=stamp)


def test_trust_single_update_by_hand():
    tracker = fr.TrustTracker(fr.TrustConfig.paper())
    # ||(0,0,0) - (3,4,0)|| = 5; range 5.5, sigma 0.5 -> eps = 1, s = exp(-1 / 8)
    out = tracker.update([0.0, 0.0, 0.0], [nb(7, [3.0, 4.0, 0.0], 5.5, weight=0.5)])
    s = math.exp(-1.0 / 8.0)
    assert out.residuals[7] == pytest.approx(1.0, rel=1e-12)
    assert out.scores[7] == pytest.approx(s, rel=1e-12)
    sbar = 0.8 * 0.8 + 0.2 * s
    assert out.smoothed[7] == pytest.approx(sbar, rel=1e-12)
    assert out.weights[7] == pytest.approx(0.5 * sbar, rel=1e-12)
    assert out.flagged == frozenset()
    assert tracker.smoothed(7) == pytest.approx(sbar)
    assert tracker.smoothed("never-seen") == 0.8


def test_liar_is_flagged_after_seven_epochs_and_recovers():
    # eps = 10 -> s = exp(-12.5) ~ 3.7e-6: sbar ~ 0.8^(k+1), below 0.2 first at k = 7.
    tracker = fr.TrustTracker(fr.TrustConfig.paper())
    liar = nb("x", [10.0, 0.0, 0.0], 15.0)
    s = math.exp(-12.5)
    expected = 0.8
    for k in range(1, 8):
        out = tracker.update([0.0, 0.0, 0.0], [liar])
        expected = 0.8 * expected + 0.2 * s
        assert out.smoothed["x"] == pytest.approx(expected, rel=1e-12)
        assert ("x" in out.flagged) == (k == 7)
        assert out.weights["x"] == (0.0 if k == 7 else pytest.approx(expected))
    # It becomes honest: eps = 0, s = 1 -> sbar = 0.8 * 0.1678 + 0.2 = 0.334 > s_min: unflagged
    out = tracker.update([0.0, 0.0, 0.0], [nb("x", [10.0, 0.0, 0.0], 10.0)])
    assert out.smoothed["x"] == pytest.approx(0.8 * expected + 0.2, rel=1e-12)
    assert out.flagged == frozenset()


def test_trust_memory_persists_for_absent_neighbours_and_can_be_forgotten():
    tracker = fr.TrustTracker(fr.TrustConfig.paper())
    tracker.update([0.0, 0.0, 0.0], [nb(1, [10.0, 0.0, 0.0], 20.0)])
    low = tracker.smoothed(1)
    tracker.update([0.0, 0.0, 0.0], [nb(2, [0.0, 10.0, 0.0], 10.0)])
    assert tracker.smoothed(1) == low
    assert set(tracker.memory) == {1, 2}
    tracker.forget(1)
    assert tracker.smoothed(1) == 0.8 and set(tracker.memory) == {2}


def test_no_trust_arm_weights_are_link_quality():
    tracker = fr.TrustTracker(fr.TrustConfig(enabled=False, weight_rule="quality_score"))
    for _ in range(20):
        out = tracker.update([0.0, 0.0, 0.0], [nb(1, [10.0, 0.0, 0.0], 30.0, weight=0.3)])
    assert out.weights[1] == 0.3 and out.flagged == frozenset() and out.smoothed[1] == 1.0
    assert out.residuals[1] == pytest.approx(40.0)


@given(eps=st.floats(0, 50), lam=st.floats(0.1, 10))
def test_score_is_gaussian_of_normalised_residual(eps, lam):
    tracker = fr.TrustTracker(fr.TrustConfig(lam=lam, eta=0.0, weight_rule="quality_score"))
    out = tracker.update([0.0, 0.0, 0.0], [nb(1, [10.0, 0.0, 0.0], 10.0 + 0.5 * eps)])
    assert out.scores[1] == pytest.approx(math.exp(-(eps**2) / (2 * lam**2)), rel=1e-9, abs=1e-300)
    assert out.smoothed[1] == out.scores[1]  # eta = 0: no memory


def test_rssi_quality_and_link_quality_by_hand():
    assert fr.rssi_quality(-70.0) == pytest.approx(0.5)  # halfway between -95 and -45 dBm
    assert fr.rssi_quality(-120.0) == 0.0 and fr.rssi_quality(-30.0) == 1.0
    assert fr.rssi_quality(-60.0, floor_dbm=-80.0, ceiling_dbm=-40.0) == pytest.approx(0.5)
    assert fr.link_quality(0.5, 0.8, 0.5) == pytest.approx(math.sqrt(0.4))
    assert fr.link_quality(0.25, 0.9, 1.0) == pytest.approx(0.25)
    assert fr.link_quality(0.25, 0.9, 0.0) == pytest.approx(0.9)
    assert fr.link_quality(0.0, 0.9, 0.0) == pytest.approx(0.9)  # 0^0 = 1
    assert fr.distance_quality(5.0, 20.0) == pytest.approx(0.75)
    assert fr.distance_quality(25.0, 20.0) == 0.0


def test_prr_window():
    prr = fr.PrrWindow(window=3)
    assert prr.prr == 1.0  # nothing expected yet: the initial value
    for expected, received in [(2, 2), (2, 1), (2, 0), (2, 2)]:
        prr.record(expected, received)
    assert prr.prr == pytest.approx(3 / 6)  # the last three epochs
    with pytest.raises(fr.FgRefineError, match="received"):
        prr.record(1, 2)


def test_selection_budget_quality_floor_and_age():
    nbs = [
        nb("a", [1.0, 0, 0], 1.0, weight=0.9, stamp=9.0),
        nb("b", [2.0, 0, 0], 2.0, weight=0.2, stamp=9.0),
        nb("c", [3.0, 0, 0], 3.0, weight=0.7, stamp=5.0),  # stale at now = 10
        nb("d", [4.0, 0, 0], 4.0, weight=0.5, stamp=9.5),
        nb("e", [5.0, 0, 0], 5.0, weight=0.6),  # no stamp: never stale
    ]
    chosen = fr.select_neighbours(nbs, max_neighbours=2, min_quality=0.3, now=10.0, max_age_s=1.5)
    assert [n.id for n in chosen] == ["a", "e"]
    chosen = fr.select_neighbours(nbs, max_neighbours=10, min_quality=0.3, now=10.0, max_age_s=1.5)
    assert [n.id for n in chosen] == ["a", "e", "d"]
    chosen = fr.select_neighbours(nbs, max_neighbours=10)  # no clock: nothing is stale
    assert [n.id for n in chosen] == ["a", "c", "e", "d", "b"]


@given(st.permutations(list(range(8))))
def test_selection_ignores_input_order(order):
    rng = np.random.default_rng(3)
    q = np.round(rng.uniform(0, 1, 8), 1)  # rounded: ties happen
    nbs = [nb(k, [float(k), 0, 0], 1.0, weight=float(q[k])) for k in range(8)]
    a = fr.select_neighbours(nbs, 4, 0.1)
    b = fr.select_neighbours([nbs[k] for k in order], 4, 0.1)
    assert [n.id for n in a] == [n.id for n in b]


def test_full_residual_scale_counts_both_uncertainties():
    tracker = fr.TrustTracker(fr.TrustConfig(residual_scale="full"))
    nb_cov = np.diag([3.0, 5.0, 5.0])   # along the line of sight (x): 3 m^2
    ref_cov = np.diag([2.0, 7.0, 7.0])  # 2 m^2 along x
    nb = fr.Neighbour(1, [10.0, 0.0, 0.0], 13.0, 1.0, covariance=nb_cov)
    out = tracker.update([0.0, 0.0, 0.0], [nb], reference_covariance=ref_cov)
    # eps = |10 - 13| / sqrt(1 + 3 + 2) = 3 / sqrt(6)
    assert out.residuals[1] == pytest.approx(3.0 / math.sqrt(6.0), rel=1e-12)
    published = fr.TrustTracker(fr.TrustConfig.paper()).update([0.0, 0.0, 0.0], [nb],
                                                             reference_covariance=ref_cov)
    assert published.residuals[1] == pytest.approx(3.0)  # range scale: the covariances ignored


def test_nis_rule_by_hand_and_recovery():
    cfg = fr.TrustConfig(flag_rule="nis", nis_eta=0.5, nis_limit=3.0, residual_scale="range",
                         weight_rule="quality_score")
    tracker = fr.TrustTracker(cfg)
    # range sigma 1 m, reference at the origin, neighbour at 10 m: eps = |10 - r|
    out = tracker.update([0.0, 0.0, 0.0], [nb(1, [10.0, 0.0, 0.0], 13.0, sigma=1.0)])
    # nbar = 0.5 * 1 + 0.5 * 9 = 5 > 3: flagged at once
    assert out.nis[1] == pytest.approx(5.0) and out.flagged == frozenset({1})
    assert out.weights[1] == 0.0
    out = tracker.update([0.0, 0.0, 0.0], [nb(1, [10.0, 0.0, 0.0], 10.0, sigma=1.0)])
    assert out.nis[1] == pytest.approx(2.5) and out.flagged == frozenset()  # honest again
    # sbar follows the published EMA alongside: 0.6 * (0.6 * 0.5 + 0.4 e^-4.5) + 0.4 * 1
    s1 = 0.6 * 0.5 + 0.4 * math.exp(-9.0 / 2.0)
    assert out.smoothed[1] == pytest.approx(0.6 * s1 + 0.4)
    assert out.weights[1] == pytest.approx(0.6 * s1 + 0.4)
    # an honest neighbour with a 2-sigma residual every epoch stays below a limit of 5
    calm = fr.TrustTracker(cfg.replace(nis_limit=5.0))
    for _ in range(30):
        out = calm.update([0.0, 0.0, 0.0], [nb(2, [10.0, 0.0, 0.0], 12.0, sigma=1.0)])
    assert out.nis[2] == pytest.approx(4.0, rel=1e-6) and not out.flagged


def test_mean_test_by_hand_catches_a_steady_range_bias():
    # reference at the origin with 2 I, neighbour at (10, 0, 0) with 2 I, range sigma 1 m:
    # scale^2 = 1 + 2 + 2 = 5; b = (12 - 4) / (2 * 10) = 0.4 m
    cfg = fr.TrustConfig(nis_eta=0.5, nis_limit=3.0, mean_limit=1.0, mean_floor_m=0.0)
    tracker = fr.TrustTracker(cfg)
    nb_cov, ref_cov = 2.0 * np.eye(3), 2.0 * np.eye(3)
    link = fr.Neighbour(1, [10.0, 0.0, 0.0], 12.0, 1.0, covariance=nb_cov)
    out = tracker.update([0.0, 0.0, 0.0], [link], reference_covariance=ref_cov)
    e = (12.0 - 10.0 + 0.4) / math.sqrt(5.0)
    assert out.mean[1] == pytest.approx(0.5 * e, rel=1e-12)
    # eps^2 = 0.8: nbar = 0.9 stays far below its limit, but mbar = (1 - 0.5^k) e after k
    # checks passes 1 at k = 4 (e = 1.073: 0.9375 e = 1.006)
    assert out.nis[1] == pytest.approx(0.5 + 0.5 * 0.8, rel=1e-12)
    flags = [bool(out.flagged)]
    for _ in range(4):
        out = tracker.update([0.0, 0.0, 0.0], [link], reference_covariance=ref_cov)
        flags.append(bool(out.flagged))
    assert flags == [False, False, False, True, True]
    assert out.mean[1] == pytest.approx((1 - 0.5**5) * e, rel=1e-12) and out.nis[1] < 1.0
    # the same range without the test: never flagged
    calm = fr.TrustTracker(cfg.replace(mean_limit=math.inf, mean_floor_m=2.0))
    for _ in range(10):
        out = calm.update([0.0, 0.0, 0.0], [link], reference_covariance=ref_cov)
    assert not out.flagged and out.mean == {}
    # the default has the test on, with its 2 m floor; the published rule has neither
    assert (fr.TrustConfig().mean_limit, fr.TrustConfig().mean_floor_m) == (0.8, 2.0)
    assert fr.TrustConfig.paper().flag_rule == "score"  # no nbar, no mean test
    # an unbiased neighbour's mean stays at 0 once b is counted: the expected distance between
    # two noisy points 10 m apart, by simulation, exceeds 10 by b (second path to b)
    rng = np.random.default_rng(2)
    d = np.linalg.norm(np.array([10.0, 0, 0]) + rng.normal(0, 2.0, (200_000, 3)), axis=1)
    assert d.mean() - 10.0 == pytest.approx(0.4, abs=0.03)
    with pytest.raises(fr.FgRefineError, match="mean_limit"):
        fr.TrustConfig(mean_limit=0.0)
    # the floor: the same steady mismatch is 2.4 m (e sigmas x scale sqrt(5)), so a 2 m floor
    # keeps the flag and a 3 m floor drops it; nbar never passes its limit either way
    for floor, want in ((2.0, True), (3.0, False)):
        t = fr.TrustTracker(cfg.replace(mean_floor_m=floor))
        for _ in range(30):
            out = t.update([0.0, 0.0, 0.0], [link], reference_covariance=ref_cov)
        assert out.mean[1] * math.sqrt(5.0) == pytest.approx(2.4, rel=1e-6)
        assert bool(out.flagged) is want
    with pytest.raises(fr.FgRefineError, match="mean_floor_m"):
        fr.TrustConfig(mean_floor_m=-1.0)
    # on the range scale: b = 0 and e = (12 - 10) / 1 = 2, so mbar = 1 after one check
    plain = fr.TrustTracker(cfg.replace(residual_scale="range"))
    out = plain.update([0.0, 0.0, 0.0], [link], reference_covariance=ref_cov)
    assert out.mean[1] == pytest.approx(1.0, rel=1e-12)


def test_score_rule_reports_no_nis():
    out = fr.TrustTracker(fr.TrustConfig.paper()).update(
        [0.0, 0.0, 0.0], [nb(1, [10.0, 0.0, 0.0], 13.0)])
    assert out.nis == {}


def test_statistical_limits_by_hand_and_by_simulation():
    """nu = (1 + eta) / (1 - eta) = 19 at eta = 0.9; the limits are the chi2_19 and two-sided
    normal quantiles at alpha = 1e-3 (tables: 43.820 / 19 and 3.2905 / sqrt(19)); an honest
    link's smoothed statistics exceed them about alpha of the time."""
    from fg_refine.trust import statistical_limits

    nis_limit, mean_limit = statistical_limits(1e-3, 0.9)
    assert nis_limit == pytest.approx(43.820 / 19.0, rel=1e-4)
    assert mean_limit == pytest.approx(3.2905 / math.sqrt(19.0), rel=1e-4)
    rng = np.random.default_rng(3)
    e = rng.normal(size=(400, 2000))
    nbar, mbar = np.ones(400), np.zeros(400)
    over_nis = over_mean = 0
    for t in range(e.shape[1]):
        nbar = 0.9 * nbar + 0.1 * e[:, t] ** 2
        mbar = 0.9 * mbar + 0.1 * e[:, t]
        if t >= 50:
            over_nis += int((nbar > nis_limit).sum())
            over_mean += int((np.abs(mbar) > mean_limit).sum())
    n = 400 * (e.shape[1] - 50)
    assert 0.3e-3 < over_nis / n < 3e-3        # the two-moment chi-square approximation
    assert 0.6e-3 < over_mean / n < 1.6e-3     # exact: mbar is normal
    with pytest.raises(fr.FgRefineError):
        statistical_limits(0.0, 0.9)
    with pytest.raises(fr.FgRefineError):
        statistical_limits(1e-3, 1.0)
