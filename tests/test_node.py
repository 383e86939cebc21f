"""UavNode: Algorithm 2's modes, trust across epochs, selection, and the published rules."""

from __future__ import annotations

import numpy as np
import pytest

import fg_refine as fr

COV = np.diag([4.0, 4.0, 9.0])


def honest(truth_me, j, pos, sigma=0.3, q=0.8, rng=None, stamp=None):
    d = float(np.linalg.norm(np.asarray(pos) - truth_me))
    if rng is not None:
        d += float(rng.normal(0, sigma))
    return fr.Neighbour(j, pos, abs(d), sigma, q, stamp=stamp)


def test_loss_uses_previous_state_inflated_by_gamma_loss():
    cfg = fr.NodeConfig(motion=fr.Static(gamma_loss=200.0))
    node = fr.UavNode(cfg, initial=fr.Prior([1.0, 2.0, 3.0], COV))
    step = node.step(None, [])
    assert step.mode == "loss"
    np.testing.assert_array_equal(step.prior.position, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(step.prior.covariance, 200.0 * COV)
    # no neighbours, rule "prior": the bootstrapped prior is the state
    np.testing.assert_allclose(node.state.covariance, 200.0 * COV)


def test_published_no_neighbour_rule_keeps_raw_fix_or_previous():
    node = fr.UavNode(fr.NodeConfig.paper(), initial=fr.Prior([1.0, 2.0, 3.0], COV))
    step = node.step(None, [])
    np.testing.assert_allclose(step.state.covariance, COV)  # previous state, not inflated
    fix = fr.Prior([4.0, 5.0, 6.0], 2 * COV, low_confidence=True)
    step = node.step(fix, [])
    assert step.mode == "low_confidence"
    np.testing.assert_allclose(step.prior.covariance, 50.0 * 2 * COV)
    np.testing.assert_allclose(step.state.covariance, 2 * COV)  # the raw fix
    np.testing.assert_array_equal(step.state.position, [4.0, 5.0, 6.0])


def test_low_confidence_by_trace_threshold():
    node = fr.UavNode(fr.NodeConfig(sigma_max_m2=10.0, gamma_boot=7.0))
    weak = node.bootstrap_prior(fr.Prior([0.0, 0.0, 0.0], COV))  # trace 17 > 10
    assert weak[1] == "low_confidence"
    np.testing.assert_allclose(weak[0].covariance, 7.0 * COV)
    good = node.bootstrap_prior(fr.Prior([0.0, 0.0, 0.0], 0.5 * COV))  # trace 8.5
    assert good[1] == "fix" and np.allclose(good[0].covariance, 0.5 * COV)


def test_missing_fix_without_history_is_a_clear_error():
    with pytest.raises(fr.FgRefineError, match="initial"):
        fr.UavNode().step(None, [])


def test_trust_reference_is_previous_state_when_fix_missing():
    truth = np.array([10.0, 10.0, 10.0])
    node = fr.UavNode(fr.NodeConfig.paper(), initial=fr.Prior(truth, COV))
    far_fix = fr.Prior(truth + [30.0, 0, 0], COV)
    nbs = [honest(truth, 1, truth + [5.0, 0, 0])]
    # With a fix 30 m off, the honest neighbour looks inconsistent (reference = the fix).
    with_fix = fr.UavNode(fr.NodeConfig.paper(), initial=fr.Prior(truth, COV)).step(far_fix, nbs)
    assert with_fix.weights[1] < 0.8 * 0.8
    # Without a fix, the reference is the previous refined position (the truth here).
    step = node.step(None, nbs)
    assert step.weights[1] == pytest.approx(0.8 * (0.8 * 0.8 + 0.2 * 1.0))


@pytest.mark.parametrize("reference", ["fix", "prior"])
def test_trust_reference_fix_or_prior(reference):
    """A fix 30 m off a settled state (ten epochs of fixes at the truth; integrity test off, so
    the node believes it): checked against the fix, an honest neighbour 5 m away looks 20 m
    wrong and is flagged at once (eps ~ 10, nbar = 0.9 + 0.1 eps^2 > 2.5); checked against the
    prior (the fix fused with the prediction: half way, 15 m off, with a smaller covariance) it
    looks 5 m wrong, eps^2 ~ 12, nbar ~ 2.1, and keeps weight 1."""
    truth = np.array([10.0, 10.0, 10.0])
    cfg = fr.NodeConfig(trust=fr.TrustConfig(reference=reference),
                        integrity=fr.IntegrityConfig.disabled())
    node = fr.UavNode(cfg, initial=fr.Prior(truth, COV))
    rng = np.random.default_rng(3)
    for _ in range(10):
        node.step(fr.Prior(truth + rng.normal(0, [2.0, 2.0, 3.0]), COV), [])
    step = node.step(fr.Prior(truth + [30.0, 0, 0], COV), [honest(truth, 1, truth + [5.0, 0, 0])])
    assert np.linalg.norm(step.prior.position - truth) < 20.0  # the state holds the prior back
    if reference == "fix":
        assert 1 in step.flagged and step.weights[1] == 0.0
    else:
        assert 1 not in step.flagged and step.weights[1] == 1.0


def test_trust_reference_is_checked():
    with pytest.raises(fr.FgRefineError, match="reference"):
        fr.TrustConfig(reference="truth")
    with pytest.raises(fr.FgRefineError, match="reference"):
        fr.TrustConfig(enabled=False, reference="fix")  # nothing is checked: refused as inert
    assert fr.TrustConfig.paper().reference == "fix" and fr.TrustConfig().reference == "prior"


@pytest.mark.parametrize("flag_rule", ["score", "nis"])
def test_spoofer_is_flagged_and_excluded_and_trust_beats_no_trust(flag_rule):
    rng = np.random.default_rng(5)
    truth = np.array([25.0, 25.0, 25.0])
    offsets = np.array([[8, 0, 0], [-7, 2, 0], [0, 9, 1], [1, -8, 2], [0, 1, 9], [2, 0, -8.0]])
    errors = {}
    for enabled in (True, False):
        # neighbours report no covariance here; the core's RefineConfig takes them as exact
        trust = fr.TrustConfig(flag_rule=flag_rule) if enabled else fr.TrustConfig.disabled()
        cfg = fr.NodeConfig(trust=trust,
                            refine=fr.RefineConfig())
        node = fr.UavNode(cfg, initial=fr.Prior(truth, COV))
        rng = np.random.default_rng(5)
        errs = []
        for _ in range(15):
            fix = fr.Prior(truth + rng.normal(0, [2, 2, 3]), COV)
            nbs = [honest(truth, j, truth + offsets[j], rng=rng) for j in range(1, 6)]
            # neighbour 0 reports a position 12 m away from where it is, ranges are true
            spoof_pos = truth + offsets[0] + [0.0, 12.0, 0.0]
            nbs.append(fr.Neighbour(0, spoof_pos, float(np.linalg.norm(offsets[0])), 0.3, 0.8))
            step = node.step(fix, nbs)
            errs.append(np.linalg.norm(step.state.position - truth))
        errors[enabled] = float(np.mean(errs[-5:]))
        if enabled:
            assert 0 in step.flagged and step.weights[0] == 0.0
            assert 0 not in step.state.used and set(step.state.used) == {1, 2, 3, 4, 5}
            assert not (step.flagged - {0})
    assert errors[True] < 0.5 * errors[False]


def test_stale_messages_are_dropped_and_budget_applies():
    truth = np.zeros(3)
    node = fr.UavNode(fr.NodeConfig(max_neighbours=2, max_age_s=1.5, select_unflagged=False))
    nbs = [
        honest(truth, 1, [5.0, 0, 0], q=0.9, stamp=3.0),  # age 2 s: stale
        honest(truth, 2, [0, 5.0, 0], q=0.5, stamp=4.0),
        honest(truth, 3, [0, 0, 5.0], q=0.7, stamp=4.5),
        honest(truth, 4, [3.0, 3.0, 0], q=0.6, stamp=4.5),
    ]
    step = node.step(fr.Prior(truth, COV), nbs, now=5.0)
    assert step.selected == (3, 4)
    assert set(step.weights) == {3, 4}
    # the trust memory only covers checked neighbours
    assert set(node.trust.memory) == {3, 4}


def test_state_persists_between_steps():
    truth = np.array([1.0, 1.0, 1.0])
    node = fr.UavNode(fr.NodeConfig(motion=fr.Static()), initial=fr.Prior(truth, COV))
    nbs = [honest(truth, j, truth + d) for j, d in enumerate(np.eye(3) * 6)]
    first = node.step(fr.Prior(truth + 1.0, COV), nbs)
    np.testing.assert_array_equal(node.state.position, first.state.position)
    np.testing.assert_array_equal(node.state.covariance, first.state.covariance)
    second = node.step(None, nbs)
    np.testing.assert_array_equal(second.prior.position, first.state.position)
    np.testing.assert_allclose(second.prior.covariance, 200.0 * first.state.covariance)


def test_motion_loss_prior_grows_additively_with_elapsed_time():
    cfg = fr.NodeConfig(motion=fr.RandomWalk(loss_speed_mps=2.0))
    node = fr.UavNode(cfg)  # no state before: the first fix is not fused with anything
    node.step(fr.Prior([1.0, 2.0, 3.0], COV), [], now=10.0)
    step = node.step(None, [], now=12.5)  # 2.5 s without a fix at 2 m/s per axis
    np.testing.assert_allclose(step.prior.covariance, COV + 25.0 * np.eye(3))
    step = node.step(None, [], now=13.5)  # and 1 s more, from that state
    np.testing.assert_allclose(step.prior.covariance, COV + 29.0 * np.eye(3))
    no_clock = fr.UavNode(cfg, initial=fr.Prior([0.0, 0.0, 0.0], COV)).step(None, [])
    np.testing.assert_allclose(no_clock.prior.covariance, COV + 4.0 * np.eye(3))  # 1 s default


def test_select_unflagged_checks_every_fresh_message_and_gives_the_budget_to_unflagged():
    truth = np.zeros(3)
    cfg = fr.NodeConfig(max_neighbours=2, select_unflagged=True, refine=fr.RefineConfig())
    node = fr.UavNode(cfg)
    good = [honest(truth, 2, [0, 5.0, 0], q=0.5), honest(truth, 3, [0, 0, 5.0], q=0.6)]
    # neighbour 1 has the best link and lies by 30 m in range: flagged by its first check
    liar = fr.Neighbour(1, [5.0, 0, 0], 35.0, 0.3, 0.9)
    step = node.step(fr.Prior(truth, 0.01 * np.eye(3)), [liar, *good])
    assert step.checked == (1, 3, 2)          # all three checked, best link first
    assert step.flagged == frozenset({1})
    assert step.selected == (3, 2)            # the budget of 2 goes to the unflagged ones
    assert set(step.weights) == {2, 3} and set(step.state.used) == {2, 3}
    assert set(node.trust.memory) == {1, 2, 3}
    # with the published order the liar takes a slot (at weight 0) and neighbour 2 is dropped
    old = fr.UavNode(cfg.replace(select_unflagged=False)).step(
        fr.Prior(truth, 0.01 * np.eye(3)), [liar, *good])
    assert old.selected == (1, 3) and old.weights[1] == 0.0 and old.checked == (1, 3)


def test_default_and_paper_presets_differ_only_where_documented():
    d, p = fr.NodeConfig(), fr.NodeConfig.paper()
    assert (d.select_unflagged, p.select_unflagged) == (True, False)
    assert (d.neighbour_speed_mps, p.neighbour_speed_mps) == (10.0, 0.0)
    assert d.motion == fr.ConstantVelocity(speed_sigma_mps=2.0, accel_sigma_mps2=0.49)
    assert p.motion == fr.Static(gamma_loss=200.0)
    assert (d.gamma_boot, p.gamma_boot) == (1.0, 50.0)
    assert (d.trust.weight_rule, p.trust.weight_rule) == ("gate", "quality_score")
    assert (d.trust.flag_rule, d.trust.residual_scale) == ("nis", "full")
    assert (p.trust.flag_rule, p.trust.residual_scale) == ("score", "range")
    assert d.refine.neighbour_uncertainty == "inflate" and d.refine.unreported_variance_m2 == 100
    assert p.refine.neighbour_uncertainty == "exact" and p.refine.unreported_variance_m2 == 0
    # the core's refine default inflates by reported covariances only: silence means exact
    assert fr.RefineConfig().unreported_variance_m2 == 0.0


def test_fuse_previous_is_a_kalman_update_by_hand():
    # previous state 0 with covariance I; 1 s at 2 m/s per axis: P = I + 4 I = 5 I.
    # fix at (6, 0, 0) with covariance 5 I: K = 1/2, prior (3, 0, 0), covariance 2.5 I.
    cfg = fr.NodeConfig(motion=fr.RandomWalk(process_speed_mps=2.0), gamma_boot=50.0)
    node = fr.UavNode(cfg, initial=fr.Prior([0.0, 0.0, 0.0], np.eye(3)))
    prior, mode = node.bootstrap_prior(fr.Prior([6.0, 0.0, 0.0], 5.0 * np.eye(3)), dt_s=1.0)
    assert mode == "fix"
    np.testing.assert_allclose(prior.position, [3.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(prior.covariance, 2.5 * np.eye(3), atol=1e-12)
    # information form, a second path: (P^-1 + R^-1)^-1 and the weighted mean
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(2, 3, 3))
    prev_cov, fix_cov = a @ a.T + 0.5 * np.eye(3), b @ b.T + 0.5 * np.eye(3)
    prev, fix = rng.normal(size=3), rng.normal(size=3)
    mean, cov = fr.fuse_with_prediction(prev, prev_cov + 0.3 * np.eye(3), fix, fix_cov)
    p_inv, r_inv = np.linalg.inv(prev_cov + 0.3 * np.eye(3)), np.linalg.inv(fix_cov)
    info_cov = np.linalg.inv(p_inv + r_inv)
    np.testing.assert_allclose(cov, info_cov, atol=1e-10)
    np.testing.assert_allclose(mean, info_cov @ (p_inv @ prev + r_inv @ fix), atol=1e-10)
    # a low-confidence fix is inflated first, then fused: the prediction dominates
    weak, mode = node.bootstrap_prior(fr.Prior([6.0, 0, 0], 5.0 * np.eye(3), True), dt_s=1.0)
    assert mode == "low_confidence" and weak.low_confidence
    np.testing.assert_allclose(weak.position, [6.0 * 5.0 / 255.0, 0, 0], atol=1e-12)


def test_neighbour_speed_grows_reported_covariance_with_message_age():
    truth = np.zeros(3)
    cfg = fr.NodeConfig(neighbour_speed_mps=1.5, refine=fr.RefineConfig(),
                        trust=fr.TrustConfig(enabled=False))
    cov = np.diag([1.0, 2.0, 3.0])
    nb = fr.Neighbour(1, [5.0, 0, 0], 5.0, 0.5, 1.0, covariance=cov, stamp=9.0)
    prior = fr.Prior(truth, np.eye(3))
    got = fr.UavNode(cfg).step(prior, [nb], now=10.0).state
    # 1 s old at 1.5 m/s: + 2.25 m^2 on every axis; the same as reporting that covariance
    want = fr.refine_uav(prior, [fr.Neighbour(1, [5.0, 0, 0], 5.0, 0.5, 1.0,
                                              covariance=cov + 2.25 * np.eye(3))])
    assert not np.allclose(want.covariance, fr.refine_uav(prior, [nb]).covariance)
    np.testing.assert_allclose(got.covariance, want.covariance, atol=1e-12)
    np.testing.assert_allclose(got.position, want.position, atol=1e-12)


def test_velocity_replaces_the_random_walk_by_hand():
    cfg = fr.NodeConfig(motion=fr.RandomWalk(process_speed_mps=2.0))
    node = fr.UavNode(cfg, initial=fr.Prior([0.0, 0.0, 0.0], np.eye(3)))
    vel = fr.Velocity([1.0, -2.0, 0.5], 0.04 * np.eye(3))
    # a lost fix, 2 s: (0 + 2 v, I + 4 * 0.04 I)
    prior, mode = node.bootstrap_prior(None, dt_s=2.0, velocity=vel)
    assert mode == "loss"
    np.testing.assert_allclose(prior.position, [2.0, -4.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(prior.covariance, 1.16 * np.eye(3), atol=1e-12)
    # with a fix: the prediction (v dt, 1.16 I) fused with the fix (R = 1.16 I): the midpoint
    prior, _ = node.bootstrap_prior(fr.Prior([4.0, -4.0, 1.0], 1.16 * np.eye(3)), dt_s=2.0,
                                    velocity=vel)
    np.testing.assert_allclose(prior.position, [3.0, -4.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(prior.covariance, 0.58 * np.eye(3), atol=1e-12)
    # the published rules ignore it
    paper = fr.UavNode(fr.NodeConfig.paper(), initial=fr.Prior([0.0, 0.0, 0.0], np.eye(3)))
    prior, _ = paper.bootstrap_prior(None, dt_s=2.0, velocity=vel)
    np.testing.assert_array_equal(prior.position, [0.0, 0.0, 0.0])
    with pytest.raises(fr.FgRefineError, match="velocity must be a Velocity"):
        node.bootstrap_prior(None, velocity=[1.0, 0.0, 0.0])
    with pytest.raises(fr.FgRefineError, match="Velocity.covariance"):
        fr.Velocity([1.0, 0.0, 0.0], -np.eye(3))


@pytest.mark.parametrize("motion_model", ["random_walk", "constant_velocity"])
def test_swarm_nodes_match_uav_nodes_with_a_velocity_sensor(motion_model):
    rng = np.random.default_rng(8)
    b, c = 25, 5
    cfg = fr.NodeConfig(motion=fr.MOTION_MODELS[motion_model]())
    truth = rng.uniform(0, 40, (b, 3))
    cov0 = np.repeat(np.diag([4.0, 4.0, 9.0])[None], b, axis=0)
    init = truth + rng.normal(0, 2, (b, 3))
    swarm = fr.SwarmNodes(cfg, init, cov0, id_space=100, engine="gtsam")
    nodes = [fr.UavNode(cfg, initial=fr.Prior(init[k], cov0[k])) for k in range(b)]
    for t in range(8):
        v = rng.normal(0, 1, (b, 3))
        truth = truth + v
        vcov = np.repeat(0.01 * np.eye(3)[None], b, axis=0)
        vm = v + rng.normal(0, 0.1, (b, 3))
        avail = rng.random(b) > 0.3
        fpos = truth + rng.normal(0, 2, (b, 3))
        ids = np.tile(np.arange(c), (b, 1))
        pos = truth[:, None, :] + rng.normal(0, 8, (b, c, 3))
        rng_m = np.linalg.norm(pos - truth[:, None, :], axis=2) + rng.normal(0, 0.5, (b, c))
        sig = np.full((b, c), 0.5)
        q = rng.uniform(0.2, 1, (b, c))
        stamp = np.full((b, c), t - 1.0)
        ccov = np.repeat(np.repeat(np.eye(3)[None, None], c, 1), b, 0)
        out = swarm.step(avail, fpos, cov0, np.zeros(b, bool),
                         fr.Candidates(ids, pos, rng_m, sig, q, stamp, ccov), now=float(t),
                         velocity=vm, velocity_cov=vcov)
        for k in range(b):
            nbs = [fr.Neighbour(int(ids[k, m]), pos[k, m], rng_m[k, m], sig[k, m], q[k, m],
                                covariance=ccov[k, m], stamp=stamp[k, m]) for m in range(c)]
            fix = fr.Prior(fpos[k], cov0[k]) if avail[k] else None
            ref = nodes[k].step(fix, nbs, now=float(t), velocity=fr.Velocity(vm[k], vcov[k]))
            np.testing.assert_allclose(out.position[k], ref.state.position, atol=1e-9)
            np.testing.assert_allclose(out.covariance[k], ref.state.covariance, rtol=1e-9,
                                       atol=1e-12)


CV = dict(speed_sigma_mps=1.0, accel_sigma_mps2=0.5)


def test_constant_velocity_prior_by_hand():
    # state 0 with covariance I, velocity unknown (1 m/s per axis); 2 s at sigma_a = 0.5:
    # P_pp = I + 4 * 1 I + 0.25 * 16 / 4 I = 6 I, the fix (4, 0, 0) with 6 I: the midpoint
    cfg = fr.NodeConfig(motion=fr.ConstantVelocity(**CV))
    node = fr.UavNode(cfg, initial=fr.Prior([0.0, 0.0, 0.0], np.eye(3)))
    before = node.velocity  # the prior: at rest, 1 m/s per axis
    np.testing.assert_array_equal(before.velocity, np.zeros(3))
    np.testing.assert_array_equal(before.covariance, np.eye(3))
    prior, mode = node.bootstrap_prior(None, dt_s=2.0)
    assert mode == "loss"
    np.testing.assert_allclose(prior.position, np.zeros(3), atol=1e-12)
    np.testing.assert_allclose(prior.covariance, 6.0 * np.eye(3), atol=1e-12)
    prior, mode = node.bootstrap_prior(fr.Prior([4.0, 0.0, 0.0], 6.0 * np.eye(3)), dt_s=2.0)
    assert mode == "fix"
    np.testing.assert_allclose(prior.position, [2.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(prior.covariance, 3.0 * np.eye(3), atol=1e-12)
    after = node.velocity  # bootstrap_prior changes nothing
    np.testing.assert_array_equal(after.velocity, before.velocity)
    np.testing.assert_array_equal(after.covariance, before.covariance)


def test_constant_velocity_learns_the_velocity():
    # a UAV flying (1, -0.5, 0.2) m/s with 1 m fixes and no neighbours: the estimated velocity
    # converges to the truth, the random walk's position lags behind it
    v = np.array([1.0, -0.5, 0.2])
    rng = np.random.default_rng(11)
    cv = fr.UavNode(fr.NodeConfig(motion=fr.ConstantVelocity(**{**CV, "accel_sigma_mps2": 0.05})),
                    initial=fr.Prior(np.zeros(3), np.eye(3)))
    rw = fr.UavNode(fr.NodeConfig(motion=fr.RandomWalk()),
                    initial=fr.Prior(np.zeros(3), np.eye(3)))
    errs_cv, errs_rw = [], []
    for t in range(1, 61):
        truth = v * t
        fix = fr.Prior(truth + rng.normal(0, 1.0, 3), np.eye(3))
        errs_cv.append(np.linalg.norm(cv.step(fix, [], now=float(t)).state.position - truth))
        errs_rw.append(np.linalg.norm(rw.step(fix, [], now=float(t)).state.position - truth))
    est = cv.velocity
    sd = np.sqrt(np.diag(est.covariance))
    assert np.all(sd < 0.15) and np.all(np.abs(est.velocity - v) < 3.0 * sd)
    assert np.mean(errs_cv[20:]) < np.mean(errs_rw[20:])
    assert rw.velocity is None


def test_conditioning_on_a_position_posterior_is_the_joint_kalman_update():
    # independent second path: a linear position measurement applied to (p, v) at once must
    # equal the 3-D update of the position marginal followed by condition_on_position
    rng = np.random.default_rng(5)
    for _ in range(50):
        a = rng.normal(size=(6, 6))
        p6 = a @ a.T + 0.1 * np.eye(6)
        x = rng.normal(size=6)
        b = rng.normal(size=(3, 3))
        r = b @ b.T + 0.1 * np.eye(3)
        z = rng.normal(size=3)
        want_x, want_p = fr.motion.update(x, p6, z, r, "position")
        pos, cov = fr.fuse_with_prediction(x[:3], p6[:3, :3], z, r)
        got_x, got_p = fr.motion.condition_on_position(x, p6, pos, cov)
        np.testing.assert_allclose(got_x, want_x, atol=1e-9)
        np.testing.assert_allclose(got_p, want_p, atol=1e-9)
    # the prediction by hand, dt = 2 s, sigma_a = 0.5 m/s^2, from x = (1, 2, 3, 1, 0, -1)
    x, p6 = fr.motion.initial_motion([1.0, 2.0, 3.0], np.eye(3), 1.0)
    x[3:] = [1.0, 0.0, -1.0]
    xp, pp = fr.motion.predict(x, p6, 2.0, 0.5)
    np.testing.assert_allclose(xp, [3.0, 2.0, 1.0, 1.0, 0.0, -1.0])
    # P_pp = 1 + 4 + 0.25 * 4, P_pv = 2 + 0.25 * 4, P_vv = 1 + 0.25 * 4
    np.testing.assert_allclose(np.diag(pp), [6.0, 6.0, 6.0, 2.0, 2.0, 2.0])
    np.testing.assert_allclose(np.diag(pp[:3, 3:]), [3.0, 3.0, 3.0])


def test_motion_models_own_their_parameters_and_inert_knobs_are_refused():
    with pytest.raises(fr.FgRefineError, match="fix_or_previous"):
        fr.NodeConfig(no_neighbour_rule="fix_or_previous")  # with ConstantVelocity
    with pytest.raises(fr.FgRefineError, match="NodeConfig.motion must be"):
        fr.NodeConfig(motion="ballistic")
    with pytest.raises(fr.FgRefineError, match="accel_sigma_mps2"):
        fr.ConstantVelocity(accel_sigma_mps2=0.0)
    with pytest.raises(TypeError):
        fr.ConstantVelocity(process_speed_mps=2.0)  # not a parameter of that model
    # a knob that cannot matter is refused, with the setting it would need
    with pytest.raises(fr.FgRefineError, match=r"neighbour_speed_mps = 3.0 does nothing"):
        fr.NodeConfig.paper().replace(neighbour_speed_mps=3.0)
    with pytest.raises(fr.FgRefineError, match=r"TrustConfig.lam = 2.0 does nothing.*sbar"):
        fr.TrustConfig(lam=2.0)  # nis flags and gate weights never read sbar
    with pytest.raises(fr.FgRefineError, match=r"TrustConfig.s_min .* flag_rule='score'"):
        fr.TrustConfig(s_min=0.3)
    with pytest.raises(fr.FgRefineError, match="TrustConfig.nis_limit"):
        fr.TrustConfig.paper().replace(nis_limit=3.0)
    with pytest.raises(fr.FgRefineError, match="trust is disabled"):
        fr.TrustConfig(enabled=False, residual_scale="range")
    with pytest.raises(fr.FgRefineError, match="kernel_param"):
        fr.RefineConfig(kernel_param=2.0)
    with pytest.raises(fr.FgRefineError, match="unreported_variance_m2"):
        fr.RefineConfig(neighbour_uncertainty="exact", unreported_variance_m2=1.0)
    # the same knobs are fine where they act
    assert fr.TrustConfig(weight_rule="quality_score", lam=2.0).lam == 2.0
    assert fr.RefineConfig(kernel="huber", kernel_param=2.0).kernel_threshold == 2.0
