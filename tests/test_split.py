"""Split covariance intersection (RefineConfig.fusion = "split_intersection", fg_refine.ci) and
the bookkeeping of its parts in the constant-velocity filter (fg_refine.motion), and predicted
broadcasts (NodeConfig.broadcast)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fg_refine as fr
from fg_refine import ci, motion
from fg_refine.solver import BatchProblems, refine_problems

FAST = settings(max_examples=30, deadline=None)
SPLIT = fr.RefineConfig(fusion="split_intersection", unreported_variance_m2=100.0)
INDEPENDENT = fr.RefineConfig(unreported_variance_m2=100.0)


def _spd(rng, n=3, scale=1.0):
    a = rng.normal(size=(n, n))
    return scale * (a @ a.T + 0.2 * np.eye(n))


def test_the_split_weight_is_the_minimum_of_the_posterior_trace():
    """Isotropic parts and three neighbours on the axes: tr Sigma(omega) = 3 / (1 / (a + d /
    omega) + 1 / (r_a + r_d / (1 - omega))); the search finds the brute-force minimum."""
    a, d, ra, rd = 2.0, 5.0, 1.0, 3.0
    positions = np.array([[[10.0, 0, 0], [0, 10.0, 0], [0, 0, 10.0]]])
    omega = ci.split_weight(a * np.eye(3)[None], d * np.eye(3)[None], np.zeros((1, 3)),
                            positions, np.full((1, 3), ra), np.full((1, 3), rd), np.ones((1, 3)))
    grid = np.linspace(1e-4, 1 - 1e-4, 200_001)
    trace = 3.0 / (1.0 / (a + d / grid) + 1.0 / (ra + rd / (1.0 - grid)))
    assert omega[0] == pytest.approx(grid[np.argmin(trace)], abs=1e-4)


def _problem(rng, k=4):
    prior = _spd(rng, scale=2.0)
    positions = rng.uniform(-15, 15, (1, k, 3))
    truth = np.zeros(3)
    ranges = np.linalg.norm(positions[0] - truth, axis=1)[None] + rng.normal(0, 0.3, (1, k))
    covs = np.stack([_spd(rng) for _ in range(k)])[None]
    return prior, positions, ranges, covs


@FAST
@given(st.integers(0, 10_000))
def test_with_nothing_shared_it_is_the_independent_fusion(seed):
    """Every part independent (D = 0 on both sides): omega scales nothing and the solve is the
    independent one."""
    rng = np.random.default_rng(seed)
    prior, positions, ranges, covs = _problem(rng)
    mean = rng.normal(0, 1, (1, 3))
    common = (mean, prior[None], positions, ranges, np.full((1, 4), 0.5), np.ones((1, 4)),
              covs, np.ones((1, 4), bool))
    a = refine_problems(BatchProblems(*common), INDEPENDENT, "batch")
    b = refine_problems(BatchProblems(*common, prior[None], covs), SPLIT, "batch")
    np.testing.assert_allclose(b.position, a.position, atol=1e-9)
    np.testing.assert_allclose(b.covariance, a.covariance, atol=1e-9)


@FAST
@given(st.integers(0, 10_000))
def test_the_graph_sees_the_intersected_parts(seed):
    """The prior the graph used is A + D / omega and every range's variance is sigma^2 +
    u^T A_j u + u^T D_j u / (1 - omega), u from the neighbour to the prior mean."""
    rng = np.random.default_rng(seed)
    prior, positions, ranges, covs = _problem(rng)
    shared = 0.5 * prior
    ind = 0.3 * covs
    mean = rng.normal(0, 1, (1, 3))
    res = refine_problems(BatchProblems(mean, prior[None], positions, ranges,
                                        np.full((1, 4), 0.5), np.ones((1, 4)), covs,
                                        np.ones((1, 4), bool), (prior - shared)[None], ind),
                          SPLIT, "batch")
    w = res.split.omega[0]
    assert 0.0 < w < 1.0
    np.testing.assert_allclose(res.split.prior_used[0], prior - shared + shared / w, rtol=1e-12)
    u = mean[0] - positions[0]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    los = lambda c: np.einsum("ki,kij,kj->k", u, c, u)  # noqa: E731
    want = 0.25 + los(ind[0]) + los(covs[0] - ind[0]) / (1.0 - w)
    np.testing.assert_allclose(res.split.sigma_used[0] ** 2, want, rtol=1e-10)


@FAST
@given(st.integers(0, 10_000))
def test_the_fresh_part_stays_within_the_covariance(seed):
    """After a refinement the fresh part is positive semidefinite and below the state's
    covariance; with no information (the prior itself returned) it is unchanged."""
    rng = np.random.default_rng(seed)
    p = _spd(rng, 9, 2.0)
    fresh = 0.3 * p + 0.1 * _spd(rng, 9, 0.01)
    fresh = motion.within(p, fresh)
    x = rng.normal(size=9)
    posterior = 0.6 * p[:3, :3]
    noise = 0.5 * (np.linalg.inv(posterior) - np.linalg.inv(p[:3, :3]))
    _, p_new, f_new = motion.split_posterior(x[None], p[None], fresh[None],
                                             x[None, :3] + 0.1, posterior[None], noise[None])
    assert np.linalg.eigvalsh(f_new[0]).min() > -1e-9
    assert np.linalg.eigvalsh(p_new[0] - f_new[0]).min() > -1e-9
    _, same_p, same_f = motion.split_posterior(x[None], p[None], fresh[None], x[None, :3],
                                               p[None, :3, :3], np.zeros((1, 3, 3)))
    np.testing.assert_allclose(same_p[0], p, atol=1e-9)
    np.testing.assert_allclose(same_f[0], fresh, atol=1e-9)


def test_the_prior_parts_add_up():
    """D + R + fresh = P after predict and fix update, D and R are the last posterior's old and
    new parts carried (no process noise in either)."""
    rng = np.random.default_rng(4)
    p = _spd(rng, 9, 1.0)
    x = rng.normal(size=(1, 9))
    fresh = motion.within(p, 0.4 * p)[None]
    model = fr.ConstantVelocity()
    fe = motion.FixError(np.array([0.5]), np.eye(3)[None], np.array([False]))
    _, _, (xn, pn, (dep, rec)) = motion.carry(
        model, x[:, :3], p[None, :3, :3], (x, p[None]), np.array([True]), np.array([True]),
        x[:, :3] + 0.2, np.eye(3)[None], 1.0, fix_error=fe, fresh=fresh)
    rest = pn[0] - dep[0] - rec[0]
    assert np.linalg.eigvalsh(dep[0]).min() > -1e-9 and np.linalg.eigvalsh(rec[0]).min() > -1e-9
    assert np.linalg.eigvalsh(rest).min() > -1e-9  # this epoch's own information
    # without the fix update the parts are F (P - fresh) F^T and F fresh F^T exactly
    d0, r0 = motion.split_prior((x, p[None]), fresh, 1.0, fe)
    np.testing.assert_allclose(d0 + r0, motion.predict(x, p[None], 1.0, 0.0, None, motion.FixError(
        fe.rho, 0.0 * fe.sigma, fe.restart))[1], atol=1e-10)


def test_a_predicted_broadcast_is_the_motion_models_prediction():
    cfg = fr.NodeConfig(broadcast="predicted")
    nodes = fr.SwarmNodes(cfg, np.zeros((1, 3)), np.eye(3)[None], id_space=4)
    nodes.motion6[0][0, 3:6] = [1.0, -2.0, 0.5]
    pos, cov, independent, lead = nodes.broadcast(2.0)
    np.testing.assert_allclose(pos[0], [2.0, -4.0, 1.0])
    assert lead == 2.0 and independent is None  # no split without split intersection
    want = motion.predict(*nodes.motion6, 2.0, cfg.motion.accel_sigma_mps2,
                          fix_error=motion.FixError(np.zeros(1), np.zeros((1, 3, 3)),
                                                    np.zeros(1, bool)))[1]
    np.testing.assert_allclose(cov[0], want[0, :3, :3])
    refined = fr.SwarmNodes(fr.NodeConfig(), np.ones((1, 3)), np.eye(3)[None], id_space=4)
    pos, cov, _, lead = refined.broadcast(2.0)
    assert lead == 0.0 and np.all(pos == 1.0)


def test_split_intersection_in_the_swarm_is_consistent_and_beats_the_ageing():
    """The published world attack-free, 30 runs: the variant's error after cold start is below
    the default's and its ANEES within [2.5, 3.5] (measured: 2.86 against 3.01 m, 2.71)."""
    import sim

    variant = sim.Scenario.from_dict({"refine": {
        "preset": "default", "fusion": "split_intersection", "broadcast": "predicted",
        "neighbour_speed_mps": 1.73}, "adversary": {"fraction": 0.0}})
    default = sim.Scenario.from_dict({"refine": {"preset": "default"},
                                      "adversary": {"fraction": 0.0}})
    out = {}
    for name, scenario in (("split", variant), ("default", default)):
        arrays = sim.run_many_arrays(scenario, list(range(1000, 1030)), cramer_rao=False)
        honest = arrays["honest"].astype(bool)[:, 10:]
        out[name] = (np.nanmean(arrays["refined_err"][:, 10:][honest]),
                     np.nanmean(arrays["refined_nees"][:, 10:][honest]))
    assert out["split"][0] < out["default"][0]
    assert 2.5 < out["split"][1] < 3.5


def test_split_and_prediction_bad_input():
    with pytest.raises(fr.FgRefineError, match="broadcast='predicted'"):
        fr.NodeConfig(motion=fr.Static(), broadcast="predicted")
    with pytest.raises(fr.FgRefineError, match="broadcast"):
        fr.NodeConfig(broadcast="shouted")
    with pytest.raises(fr.FgRefineError, match="marginal"):
        fr.RefineConfig(fusion="split_intersection", covariance_rule="damped")
    with pytest.raises(fr.FgRefineError, match="inflate"):
        fr.RefineConfig(fusion="split_intersection", neighbour_uncertainty="exact")


def test_both_engines_give_the_same_split_solve():
    rng = np.random.default_rng(9)
    prior, positions, ranges, covs = _problem(rng)
    pb = BatchProblems(rng.normal(0, 1, (1, 3)), prior[None], positions, ranges,
                       np.full((1, 4), 0.5), np.ones((1, 4)), covs, np.ones((1, 4), bool),
                       0.5 * prior[None], 0.5 * covs)
    a, b = refine_problems(pb, SPLIT, "batch"), refine_problems(pb, SPLIT, "gtsam")
    np.testing.assert_allclose(a.position, b.position, atol=1e-8)
    np.testing.assert_allclose(a.covariance, b.covariance, atol=1e-8)
    assert a.split.omega[0] == b.split.omega[0]
