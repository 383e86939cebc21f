"""The joint node (fg_refine.joint): its prediction and fix updates held to dense textbook
matrices written here, its range update to GTSAM's Gauss-Newton on the same graph, its slots,
gate and messages, its preset in the simulator, and its errors."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fg_refine as fr
import sim
from fg_refine.joint import BLOCK, EPS, fix_update, predict, range_update
from fg_refine.node import Candidates


def _random_cov(rng, d):
    a = rng.normal(size=(d, d))
    return a @ a.T + d * np.eye(d)


def _dense_transition(dt, rho):
    """F of every block (p, v, e, o): p' = p + dt v, v' = v, e' = rho e, o' = o, as one dense
    matrix."""
    m = rho.size
    f = np.zeros((BLOCK * m, BLOCK * m))
    for j in range(m):
        lo = BLOCK * j
        f[lo:lo + 6, lo:lo + 6] = np.block([[np.eye(3), dt * np.eye(3)],
                                            [np.zeros((3, 3)), np.eye(3)]])
        f[lo + 6:lo + 9, lo + 6:lo + 9] = rho[j] * np.eye(3)
        f[lo + 9, lo + 9] = 1.0
    return f


def test_prediction_is_the_dense_transition():
    """predict's block arithmetic equals F P F^T + Q with F and Q written out densely: constant
    velocity with white acceleration on (p, v), Gauss-Markov on e, for several blocks at once."""
    rng = np.random.default_rng(3)
    m, dt, sa = 3, 0.7, 0.4
    x = rng.normal(size=(2, BLOCK * m))
    p = np.stack([_random_cov(rng, BLOCK * m) for _ in range(2)])
    rho = rng.uniform(0, 1, size=(2, m))
    sigma = np.stack([[_random_cov(rng, 3) for _ in range(m)] for _ in range(2)])
    xp, pp = predict(x, p, dt, sa, rho, sigma)
    for r in range(2):
        f = _dense_transition(dt, rho[r])
        q = np.zeros_like(f)
        for j in range(m):
            lo = BLOCK * j
            for a in range(3):
                q[lo + a, lo + a] = sa**2 * dt**4 / 4
                q[lo + a, lo + 3 + a] = q[lo + 3 + a, lo + a] = sa**2 * dt**3 / 2
                q[lo + 3 + a, lo + 3 + a] = sa**2 * dt**2
            q[lo + 6:lo + 9, lo + 6:lo + 9] = (1 - rho[r, j] ** 2) * sigma[r, j]
        np.testing.assert_allclose(xp[r], f @ x[r], atol=1e-12)
        np.testing.assert_allclose(pp[r], f @ p[r] @ f.T + q, atol=1e-10)


def test_fix_update_is_the_kalman_update_of_position_plus_error():
    """fix_update of one block equals the textbook Kalman update with H = [I 0 I] on that
    block and R = EPS Sigma; rows not asked stay as they were; a gated row is left alone."""
    rng = np.random.default_rng(5)
    m = 3
    x = rng.normal(size=(3, BLOCK * m))
    p = np.stack([_random_cov(rng, BLOCK * m) for _ in range(3)])
    z = rng.normal(size=(3, 3))
    sigma = np.stack([_random_cov(rng, 3) for _ in range(3)])
    block = np.array([2, 1, 0])
    rows = np.array([True, False, True])
    xu, pu, bad = fix_update(x, p, block, z, sigma, rows)
    assert not bad.any()
    for r in (0, 2):
        h = np.zeros((3, BLOCK * m))
        lo = BLOCK * block[r]
        h[:, lo:lo + 3] = h[:, lo + 6:lo + 9] = np.eye(3)
        s = h @ p[r] @ h.T + EPS * sigma[r]
        k = p[r] @ h.T @ np.linalg.inv(s)
        np.testing.assert_allclose(xu[r], x[r] + k @ (z[r] - h @ x[r]), atol=1e-10)
        np.testing.assert_allclose(pu[r], p[r] - k @ h @ p[r], atol=1e-9)
    np.testing.assert_array_equal(xu[1], x[1])
    np.testing.assert_array_equal(pu[1], p[1])
    far = z + 1e4
    xg, pg, bad = fix_update(x, p, block, far, sigma, rows, gate=16.0)
    np.testing.assert_array_equal(bad, rows)
    np.testing.assert_array_equal(xg, x)


def _curvature(p, a_cols, b_cols, diff):
    """0.5 tr(A P_rel A P_rel), A = (I - u u^T) / d: the range's second-order variance."""
    p_rel = (p[np.ix_(a_cols, a_cols)] + p[np.ix_(b_cols, b_cols)] - p[np.ix_(a_cols, b_cols)]
             - p[np.ix_(b_cols, a_cols)])
    d = np.linalg.norm(diff)
    u = diff / d
    a = (np.eye(3) - np.outer(u, u)) / d
    return 0.5 * np.trace(a @ p_rel @ a @ p_rel)


def test_range_update_is_gtsams_gauss_newton_on_the_same_graph():
    """Converged, the iterated EKF is the MAP of its epoch: a prior N(x0, P0) on the whole state
    and one range factor per range, ||p_a - p_b|| + o_b (the offset of the link, in block b),
    with variance sigma^2 + the second-order term (which the filter takes at its last iterate:
    here at its answer),
    solved by GTSAM's Gauss-Newton on one vector variable, with GTSAM's marginal covariance."""
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(11)
    m = 3
    d = BLOCK * m
    x0 = np.zeros(d)
    x0[BLOCK:BLOCK + 3] = [12.0, 1.0, -2.0]
    x0[2 * BLOCK:2 * BLOCK + 3] = [-3.0, 9.0, 4.0]
    p0 = _random_cov(rng, d) * 0.05
    truth = x0 + rng.multivariate_normal(np.zeros(d), p0)
    pairs = [(0, 1), (0, 2), (1, 2)]
    sig = np.array([0.5, 0.6, 0.4])
    rng_m = np.array([np.linalg.norm(truth[BLOCK * a:BLOCK * a + 3]
                                     - truth[BLOCK * b:BLOCK * b + 3]) for a, b in pairs])
    use = np.ones((1, 3), dtype=bool)
    blk_a, blk_b = np.array([[a for a, _ in pairs]]), np.array([[b for _, b in pairs]])
    x, p, w = range_update(x0[None], p0[None], use, blk_a, blk_b, rng_m[None], sig[None], 40,
                           1e9)
    np.testing.assert_array_equal(w, 1.0)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    key = 0
    values.insert(key, x0)
    graph.add(gtsam.PriorFactorVector(key, x0, gtsam.noiseModel.Gaussian.Covariance(p0)))
    for (a, b), dist, s in zip(pairs, rng_m, sig, strict=True):
        ca, cb = np.arange(3) + BLOCK * a, np.arange(3) + BLOCK * b
        var = s**2 + _curvature(p0, ca, cb, x[0, ca] - x[0, cb])

        def error(factor, v, jac, ca=ca, cb=cb, dist=dist):
            xv = v.atVector(factor.keys()[0])
            diff = xv[ca] - xv[cb]
            h = np.linalg.norm(diff)
            if jac is not None:
                j = np.zeros((1, d))
                j[0, ca], j[0, cb], j[0, cb[0] + 9] = diff / h, -diff / h, 1.0
                jac[0] = j
            return np.array([h + xv[cb[0] + 9] - dist])

        graph.add(gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, np.sqrt(var)), [key],
                                     error))
    params = gtsam.GaussNewtonParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    params.setMaxIterations(100)
    solved = gtsam.GaussNewtonOptimizer(graph, values, params).optimize()
    np.testing.assert_allclose(x[0], solved.atVector(key), atol=1e-7)
    np.testing.assert_allclose(p[0], gtsam.Marginals(graph, solved).marginalCovariance(key),
                               atol=1e-7)


def test_range_update_weighs_an_outlier_by_huber():
    """A range 30 sigma off gets the Huber weight k / e at the prediction, the others 1."""
    d = BLOCK * 2
    x0 = np.zeros((1, d))
    x0[0, BLOCK:BLOCK + 3] = [10.0, 0.0, 0.0]
    p0 = np.eye(d)[None] * 0.01
    spread = np.sqrt(3 * 0.01 + 0.25)  # both positions and the offset, no curvature along x
    _, _, w = range_update(x0, p0, np.array([[True, True]]), np.zeros((1, 2), int),
                           np.ones((1, 2), int), np.array([[10.0, 10.0 + 30 * spread]]),
                           np.array([[0.5, 0.5]]), 1, 1.345)
    assert w[0, 0] == 1.0
    assert w[0, 1] == pytest.approx(1.345 / 30, rel=1e-3)


def _cand(ids, pos, cov, rng, quality=None):
    ids = np.atleast_2d(ids)
    b, c = ids.shape
    q = np.full((b, c), 0.5) if quality is None else np.atleast_2d(quality)
    return Candidates(ids, np.asarray(pos, float).reshape(b, c, 3), np.asarray(rng, float)
                      .reshape(b, c), np.full((b, c), 0.5), q, np.zeros((b, c)),
                      np.asarray(cov, float).reshape(b, c, 3, 3))


def _white_filter(p0, cov0, speed, sa, dt, fixes, fix_cov):
    """A textbook constant-velocity Kalman filter on (p, v) whose fixes measure p with
    covariance (1 + EPS) Sigma: the joint node's own block with white fixes and no one heard."""
    f = np.block([[np.eye(3), dt * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
    q = sa**2 * np.block([[dt**4 / 4 * np.eye(3), dt**3 / 2 * np.eye(3)],
                          [dt**3 / 2 * np.eye(3), dt**2 * np.eye(3)]])
    x = np.concatenate([p0, np.zeros(3)])
    p = np.zeros((6, 6))
    p[:3, :3], p[3:, 3:] = cov0, speed**2 * np.eye(3)
    h = np.hstack([np.eye(3), np.zeros((3, 3))])
    for z in fixes:
        x, p = f @ x, f @ p @ f.T + q
        k = p @ h.T @ np.linalg.inv(h @ p @ h.T + (1 + EPS) * fix_cov)
        x, p = x + k @ (z - h @ x), (np.eye(6) - k @ h) @ p
    return x[:3], p[:3, :3]


def test_alone_with_white_fixes_it_is_the_constant_velocity_kalman_filter():
    rng = np.random.default_rng(2)
    cfg = fr.JointConfig(accel_sigma_mps2=0.3, speed_sigma_mps=1.2, slots=2,
                         fix_correlation="white")
    cov0, fix_cov = np.diag([4.0, 4.0, 9.0]), np.diag([2.0, 3.0, 5.0])
    node = fr.JointSwarm(cfg, np.zeros((1, 3)), cov0[None], id_space=4)
    fixes = [rng.normal(size=3) * 2 + [0.5 * t, 0, 0] for t in range(6)]
    empty = _cand([[-1]], np.zeros(3), np.eye(3), [0.0])
    for t, z in enumerate(fixes):
        step = node.step([True], z[None], fix_cov[None], empty, now=float(t))
    want_x, want_p = _white_filter(np.zeros(3), cov0, 1.2, 0.3, 1.0, fixes, fix_cov)
    np.testing.assert_allclose(step.position[0], want_x, atol=1e-9)
    np.testing.assert_allclose(step.covariance[0], want_p, atol=1e-9)


def test_fix_track_is_the_constant_velocity_kalman_filter_of_its_own_fixes():
    """fg_refine.FixTrack, what a UAV without a fix sends: the same textbook filter, a fix
    missing now and then (prediction only)."""
    rng = np.random.default_rng(5)
    cov0, fix_cov = np.diag([1.0, 1.0, 2.25]), np.diag([2.0, 3.0, 5.0])
    track = fr.FixTrack(np.zeros((1, 3)), cov0[None], 0.4, 1.2)
    fixes, have = [], []
    for t in range(6):
        z, on = rng.normal(size=3), t != 3
        track.predict(1.0)
        track.update([on], z[None], fix_cov[None])
        fixes.append(z)
        have.append(on)
    # the textbook filter, with the missing fix as a prediction-only step
    f = np.block([[np.eye(3), np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
    q = 0.4**2 * np.block([[np.eye(3) / 4, np.eye(3) / 2], [np.eye(3) / 2, np.eye(3)]])
    x, p = np.zeros(6), np.zeros((6, 6))
    p[:3, :3], p[3:, 3:] = cov0, 1.2**2 * np.eye(3)
    h = np.hstack([np.eye(3), np.zeros((3, 3))])
    for z, on in zip(fixes, have, strict=True):
        x, p = f @ x, f @ p @ f.T + q
        if on:
            k = p @ h.T @ np.linalg.inv(h @ p @ h.T + (1 + EPS) * fix_cov)
            x, p = x + k @ (z - h @ x), (np.eye(6) - k @ h) @ p
    np.testing.assert_allclose(track.position[0], x[:3], atol=1e-9)
    np.testing.assert_allclose(track.covariance[0], p[:3, :3], atol=1e-9)


def _two_uavs(cfg=None, epochs=6, jump_at=None, range_bias=0.0, steps=None, patch=None):
    """Row 0 hears row 1 (id 1) of the same swarm each epoch; row 1 hears nobody. Returns the
    nodes and the last step (every step appended to ``steps`` if given; ``patch`` applied to
    the new node)."""
    cfg = cfg or fr.JointConfig(slots=2)
    truth = np.array([[0.0, 0.0, 10.0], [8.0, 3.0, 10.0]])
    rng = np.random.default_rng(7)
    cov = np.eye(3) * 4.0
    node = fr.JointSwarm(cfg, truth + rng.normal(size=(2, 3)), np.stack([cov, cov]), 2)
    if patch is not None:
        patch(node)
    step = None
    for t in range(epochs):
        fixes = truth + rng.normal(size=(2, 3)) * 2.0
        report = fixes[1].copy()  # row 1's message: its raw fix of this epoch
        if jump_at is not None and t == jump_at:
            report = report + [100.0, 0.0, 0.0]
        cand = Candidates(np.array([[1], [-1]]), np.array([[report], [[0.0, 0.0, 0.0]]]),
                          np.array([[np.linalg.norm(truth[0] - truth[1]) + range_bias
                                     + rng.normal() * 0.5], [0.0]]),
                          np.array([[0.5], [1.0]]), np.array([[0.6], [0.0]]),
                          np.zeros((2, 1)), np.array([[cov], [np.eye(3)]]))
        step = node.step([True, True], fixes, np.stack([cov, cov]), cand, now=float(t))
        if steps is not None:
            steps.append(step)
    return node, step


def test_a_neighbour_heard_is_a_slot_correlated_with_us_and_the_broadcast_is_the_raw_fix():
    node, step = _two_uavs()
    assert node.slot_id[0, 0] == 1 and (node.slot_id[0, 1:] == -1).all()
    cross = node.p[0, :3, BLOCK:BLOCK + 3]
    assert np.abs(cross).max() > 1e-3          # the ranges correlate us with the neighbour
    assert step.used[0, 0] and step.n_used[0] == 1 and step.n_used[1] == 0
    # alone, row 1 is the filter of its own fixes; with one range row 0 is more certain
    assert np.trace(step.covariance[0]) < np.trace(step.covariance[1])


def test_a_links_constant_range_offset_is_learned():
    """A range 1.5 m long on every epoch: the slot's offset state finds it from the fixes."""
    node, _ = _two_uavs(epochs=60, range_bias=1.5)
    lo = BLOCK
    offset, sd = node.x[0, lo + 9], np.sqrt(node.p[0, lo + 9, lo + 9])
    assert abs(offset - 1.5) < 3 * sd and sd < 0.5 * fr.JointConfig().offset_prior_m
    unbiased, _ = _two_uavs(epochs=60)
    assert abs(unbiased.x[0, lo + 9]) < 3 * sd


def test_a_report_that_jumps_restarts_the_slot_instead_of_dragging_us():
    _, calm = _two_uavs(epochs=6)
    node, jumped = _two_uavs(epochs=6, jump_at=5)
    lo = BLOCK
    assert node.x[0, lo] > 50.0                        # the slot restarted at the new report
    assert np.abs(node.p[0, :3, lo:lo + 3]).max() < np.abs(node.p[0, :3, :3]).max()
    assert np.linalg.norm(jumped.position[0] - calm.position[0]) < 1.0


def test_with_trust_a_report_that_jumps_is_flagged_and_kept_out():
    """JointConfig(trust=True): a report 100 m off is flagged at once and gets no slot, so it
    moves us no more than the gate does without trust; a link whose ranges read 1.5 m long
    (learnt by its offset state) is never flagged in 60 epochs."""
    cfg = fr.JointConfig(slots=2, trust=True)
    _, calm = _two_uavs(cfg, epochs=6)
    steps = []
    node, jumped = _two_uavs(cfg, epochs=6, jump_at=5, steps=steps)
    assert not any(s.checked_flagged.any() for s in steps[:5])
    assert jumped.checked[0, 0] == 1 and jumped.checked_flagged[0, 0]
    assert (node.slot_id[0] == -1).all() and not jumped.used[0].any()
    assert np.linalg.norm(jumped.position[0] - calm.position[0]) < 1.0
    steps = []
    _two_uavs(cfg, epochs=60, range_bias=1.5, steps=steps)
    assert all(s.checked[0, 0] == 1 and not s.checked_flagged.any() for s in steps)
    # without the offset removed the same link fails the mean test: the state is what saves it
    steps = []
    _two_uavs(cfg, epochs=60, range_bias=1.5, steps=steps,
              patch=lambda n: setattr(n, "_offsets", lambda ids: (np.zeros(ids.shape),) * 2))
    assert any(s.checked_flagged[0, 0] for s in steps)


def test_a_neighbour_no_longer_heard_is_marginalised_and_its_slot_reused():
    cfg = fr.JointConfig(slots=1, fix_correlation="white")
    cov = np.eye(3)
    node = fr.JointSwarm(cfg, np.zeros((3, 3)), np.stack([cov] * 3), 3)
    for t, heard in enumerate((1, 1, 2)):
        pos = np.array([[[5.0, 0, 0]], [[0.0, 0, 0]], [[0.0, 0, 0]]])
        ids = np.array([[heard], [-1], [-1]])
        cand = Candidates(ids, pos, np.array([[5.0], [0.0], [0.0]]), np.full((3, 1), 0.5),
                          np.full((3, 1), 0.5), np.zeros((3, 1)), np.stack([[cov]] * 3))
        node.step([True] * 3, np.zeros((3, 3)), np.stack([cov] * 3), cand, now=float(t))
    assert node.slot_id[0, 0] == 2
    np.testing.assert_allclose(node.x[0, BLOCK:BLOCK + 3], [5.0, 0, 0], atol=5.0)


def _chain(cfg, epochs, direct_from=None, bias_12=0.0):
    """Rows 0, 1, 2 of one swarm in a line: 0 and 2 hear 1, 1 hears both (and, from epoch
    ``direct_from``, 0 hears 2 as well). Row 1's range to 2 reads ``bias_12`` long. Returns the
    nodes and their last step."""
    truth = np.array([[0.0, 0.0, 10.0], [9.0, 2.0, 10.0], [17.0, -3.0, 11.0]])
    rng = np.random.default_rng(3)
    cov = np.eye(3) * 4.0
    node = fr.JointSwarm(cfg, truth + rng.normal(size=(3, 3)), np.stack([cov] * 3), 3)
    step = None
    for t in range(epochs):
        fixes = truth + rng.normal(size=(3, 3)) * 2.0
        hears = [[1], [0, 2], [1]]
        if direct_from is not None and t >= direct_from:
            hears[0] = [1, 2]
        ids = np.full((3, 2), -1)
        pos, rngs = np.zeros((3, 2, 3)), np.zeros((3, 2))
        for i, heard in enumerate(hears):
            for c, j in enumerate(heard):
                ids[i, c], pos[i, c] = j, fixes[j]
                rngs[i, c] = np.linalg.norm(truth[i] - truth[j]) + rng.normal() * 0.5 \
                    + (bias_12 if (i, j) == (1, 2) else 0.0)
        cand = Candidates(ids, pos, rngs, np.full((3, 2), 0.5), np.full((3, 2), 0.6),
                          np.zeros((3, 2)), np.broadcast_to(cov, (3, 2, 3, 3)).copy())
        step = node.step([True] * 3, fixes, np.stack([cov] * 3), cand, now=float(t))
    return node, step


def test_relays_bring_a_uav_two_hops_away_into_a_free_slot_tied_by_the_relays_range():
    """JointConfig(relays=True): row 0 hears only 1, which relays 2's fix and its range to 2;
    2 takes row 0's free slot, the relayed range is ||p_1 - p_2|| + o_2 (a relay whose range
    reads 1.5 m long is learnt in 2's offset), row 0 ends more certain than without relays, and
    once row 0 hears 2 itself the slot is kept and its offset starts again."""
    cfg = fr.JointConfig(slots=2, relays=True)
    plain, plain_step = _chain(fr.JointConfig(slots=2), 40)
    node, step = _chain(cfg, 40, bias_12=1.5)
    slot = {int(j): s for s, j in enumerate(node.slot_id[0])}
    assert set(slot) == {1, 2}
    assert node.slot_via[0, slot[2]] == 1 and node.slot_via[0, slot[1]] == -1
    assert step.used[0].sum() == 2 and plain_step.used[0].sum() == 1
    col = BLOCK * (slot[2] + 1) + 9
    offset, sd = node.x[0, col], np.sqrt(node.p[0, col, col])
    assert abs(offset - 1.5) < 3 * sd and sd < 0.5 * cfg.offset_prior_m
    assert (plain.slot_id[0] == [1, -1]).all()
    _, calm = _chain(cfg, 40)
    assert np.trace(calm.covariance[0]) < np.trace(plain_step.covariance[0])
    switched, _ = _chain(cfg, 41, direct_from=40, bias_12=1.5)
    s2 = int(np.flatnonzero(switched.slot_id[0] == 2)[0])
    col = BLOCK * (s2 + 1) + 9
    assert switched.slot_via[0, s2] == -1 and switched.p[0, col, col] > 4 * sd**2
    assert abs(switched.x[0, col]) < abs(offset)


def test_relays_change_nothing_when_nobody_is_two_hops_away():
    _, plain = _two_uavs(fr.JointConfig(slots=2), epochs=8)
    _, relayed = _two_uavs(fr.JointConfig(slots=2, relays=True), epochs=8)
    np.testing.assert_array_equal(relayed.position, plain.position)
    np.testing.assert_array_equal(relayed.covariance, plain.covariance)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 4), st.booleans())
def test_the_joint_covariance_stays_symmetric_positive_definite(seed, slots, relays):
    """Every UAV hears every other (or, with relays, a random half of them, so that some are two
    hops away)."""
    rng = np.random.default_rng(seed)
    n = 5
    cfg = fr.JointConfig(slots=slots, relays=relays)
    truth = rng.uniform(0, 20, size=(n, 3))
    node = fr.JointSwarm(cfg, truth + rng.normal(size=(n, 3)), np.tile(np.eye(3) * 9, (n, 1, 1)),
                         n)
    for t in range(4):
        have = rng.uniform(size=n) < 0.8
        fixes = truth + rng.normal(size=(n, 3)) * 2
        sent = np.where(have[:, None], fixes, np.nan)  # each message: the sender's fix now
        ids = np.array([[j for j in range(n) if j != i] for i in range(n)])
        if relays:
            ids = np.where(rng.uniform(size=ids.shape) < 0.5, ids, -1)
        dist = np.linalg.norm(truth[:, None] - truth[ids], axis=-1)
        cov = np.tile(np.eye(3) * 4, (n, n - 1, 1, 1))
        cand = Candidates(ids, sent[ids], dist + rng.normal(size=dist.shape) * 0.5,
                          np.full(dist.shape, 0.5), rng.uniform(size=dist.shape),
                          np.zeros(dist.shape), cov)
        node.step(have, fixes, np.tile(np.eye(3) * 4, (n, 1, 1)), cand, now=float(t))
    np.testing.assert_allclose(node.p, np.swapaxes(node.p, 1, 2), atol=1e-9)
    assert np.linalg.eigvalsh(node.p).min() > 0.0


def _jumped_own_fix(cfg, jump=(30.0, 0.0, 0.0), start=8, end=15, epochs=22):
    """Row 0 ranges row 1 (static, 8.5 m apart) each epoch; row 0's fixes are offset by
    ``jump`` from epoch ``start`` to ``end`` - 1. Returns every step."""
    truth = np.array([[0.0, 0.0, 10.0], [8.0, 3.0, 10.0]])
    rng = np.random.default_rng(11)
    cov = np.eye(3) * 4.0
    node = fr.JointSwarm(cfg, truth + rng.normal(size=(2, 3)), np.stack([cov, cov]), 2)
    steps = []
    for t in range(epochs):
        fixes = truth + rng.normal(size=(2, 3)) * 2.0
        if start <= t < end:
            fixes[0] += jump
        cand = Candidates(np.array([[1], [-1]]), np.array([[fixes[1]], [[0.0, 0.0, 0.0]]]),
                          np.array([[np.linalg.norm(truth[0] - truth[1])
                                     + rng.normal() * 0.1], [0.0]]),
                          np.array([[0.1], [1.0]]), np.array([[0.6], [0.0]]),
                          np.zeros((2, 1)), np.array([[cov], [np.eye(3)]]))
        steps.append(node.step([True, True], fixes, np.stack([cov, cov]), cand, now=float(t)))
    return truth, steps


def test_a_jumped_own_fix_is_suspect_its_offset_taken_up_and_the_suspicion_closes():
    """A 30 m jump of the own fix opens suspicion at once; while the fix stays offset, the
    offset state carries it and the node stays near the truth (a node whose test cannot fire,
    a platform faster than any jump, follows the fix); the honest fix closes it again. The
    neighbour is never suspect."""
    truth, steps = _jumped_own_fix(fr.JointConfig(slots=2))
    suspect = np.array([s.own_fix_suspect for s in steps])
    err = np.array([np.linalg.norm(s.position[0] - truth[0]) for s in steps])
    assert not suspect[:8, 0].any() and suspect[8:15, 0].all()
    assert not suspect[18:, 0].any()  # closed within three epochs of the honest fix's return
    assert not suspect[:, 1].any()
    assert err[8:15].max() < 6.0
    _, blind = _jumped_own_fix(fr.JointConfig(slots=2, platform_speed_mps=1e3))
    assert not any(s.own_fix_suspect.any() for s in blind)
    assert np.linalg.norm(blind[14].position[0] - truth[0]) > 15.0


def test_a_manoeuvre_the_platform_can_make_raises_no_alarm():
    """Accurate fixes of a UAV that reverses its 1.5 m/s along x: the innovation at the
    reversal (3 m, against a prediction good to centimetres) is a manoeuvre of a platform of
    1.73 m/s RMS speed, not a spoofer; a platform that cannot move calls it one."""
    fix_cov = np.eye(3) * 0.01
    for speed, alarm in ((3.0 / np.sqrt(3.0), False), (0.0, True)):
        cfg = fr.JointConfig(slots=1, fix_correlation="white", platform_speed_mps=speed)
        node = fr.JointSwarm(cfg, np.zeros((1, 3)), fix_cov[None], id_space=1)
        empty = _cand([[-1]], np.zeros(3), np.eye(3), [0.0])
        x, v, raised = np.zeros(3), np.array([1.5, 0.0, 0.0]), []
        for t in range(14):
            if t == 10:
                v = -v
            x = x + v
            step = node.step([True], x[None], fix_cov[None], empty, now=float(t))
            raised.append(bool(step.own_fix_suspect[0]))
        assert not any(raised[:10])
        assert raised[10] is alarm


def test_joint_preset_beats_the_fix_consistently_in_the_published_world():
    s = sim.Scenario().with_(refine={"preset": "joint"}, adversary={"fraction": 0.0})
    out = sim.run_many_arrays(s, list(range(6)), columns=["refined_err", "local_err",
                                                          "refined_nees"], cramer_rao=False)
    post = slice(10, None)
    assert np.nanmean(out["refined_err"][:, post]) < 0.75 * np.nanmean(out["local_err"][:, post])
    assert 2.0 < np.nanmean(out["refined_nees"][:, post]) < 4.5
    # the own-fix test's false alarms on honest fixes (measured: 0.02 % of UAV-epochs)
    rows = sim.run_many_arrays(s, list(range(6)), columns=["own_fix_suspect"],
                               cramer_rao=False)
    assert rows["own_fix_suspect"].mean() < 5e-3


def test_joint_bad_input():
    with pytest.raises(fr.FgRefineError, match="slots"):
        fr.JointConfig(slots=0)
    with pytest.raises(fr.FgRefineError, match="fix_correlation"):
        fr.JointConfig(fix_correlation="pink")
    with pytest.raises(fr.FgRefineError, match="gate_false_alarm"):
        fr.JointConfig(gate_false_alarm=1.0)
    with pytest.raises(fr.FgRefineError, match="finite"):
        fr.JointSwarm(None, np.full((1, 3), np.nan), np.eye(3)[None], 2)
    with pytest.raises(fr.FgRefineError, match="relays needs every UAV"):
        fr.JointSwarm(fr.JointConfig(relays=True), np.zeros((1, 3)), np.eye(3)[None], 2)
    with pytest.raises(fr.FgRefineError, match="relays"):
        fr.JointConfig(relays=1)
    with pytest.raises(fr.FgRefineError, match="platform_speed_mps"):
        fr.JointConfig(platform_speed_mps=-1.0)
    node = fr.JointSwarm(None, np.zeros((1, 3)), np.eye(3)[None], 2)
    empty = _cand([[-1]], np.zeros(3), np.eye(3), [0.0])
    node.step([False], np.zeros((1, 3)), np.eye(3)[None], empty, now=5.0)
    with pytest.raises(fr.FgRefineError, match="backwards"):
        node.step([False], np.zeros((1, 3)), np.eye(3)[None], empty, now=4.0)
    with pytest.raises(fr.FgRefineError, match=r"fix_position \(B, 3\)"):
        node.step([False], np.zeros(3), np.eye(3)[None], empty, now=6.0)
    with pytest.raises(sim.ScenarioError, match="trust"):
        sim.Scenario().with_(refine={"preset": "joint", "trust": False})
    with pytest.raises(sim.ScenarioError, match="backend"):
        sim.run_many_arrays(sim.Scenario().with_(refine={"preset": "joint"}), [0],
                            backend="gtsam")
    with pytest.raises(sim.ScenarioError, match="velocity_sigma_mps"):
        sim.run_many_arrays(sim.Scenario().with_(refine={"preset": "joint"},
                                                 fixes={"velocity_sigma_mps": 0.1}), [0])


def test_the_footprint_counts_the_joint_covariances():
    """The joint node holds a (10 (k + 1))^2 covariance per UAV: the estimate counts it, so a
    swarm too big for the machine is refused before it starts."""
    from sim.run import JOINT_BYTES_PER_UAV, _memory_bytes, check_footprint, footprint
    base = sim.Scenario().with_(world={"n_uavs": 1000, "box_m": 232.0})
    joint = base.with_(refine={"preset": "joint"})
    assert footprint(joint)[0] - footprint(base)[0] == pytest.approx(1000 * JOINT_BYTES_PER_UAV)
    assert JOINT_BYTES_PER_UAV > 8 * (BLOCK * (fr.JointConfig().slots + 1)) ** 2
    world = {"n_uavs": 150_000, "box_m": 1233.0}  # the published density
    check_footprint(base.with_(world=world))   # the default's node fits in 24 GiB and more
    if _memory_bytes() >= footprint(joint.with_(world=world))[0]:
        pytest.skip("this machine holds even the joint node's 150,000 covariances")
    with pytest.raises(fr.FgRefineError, match="GiB"):
        check_footprint(joint.with_(world=world))
