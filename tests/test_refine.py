"""refine_uav: hand-computed covariances, GTSAM's own Marginals, properties, numerics."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fg_refine as fr
from fg_refine.graph import X, build_graph
from tests.conftest import random_problem

DEFAULT = fr.RefineConfig()
PAPER = fr.RefineConfig.paper()
TIGHT = fr.RefineConfig(max_iterations=1000, step_tolerance_m=1e-11)
seeds = st.integers(min_value=0, max_value=2**32 - 1)


def graph_of(prior, nbs, config):
    """fg_refine.graph's GTSAM graph of one refine_uav problem (neighbours of weight > 0)."""
    active = [nb for nb in nbs if nb.weight > 0]
    return build_graph(prior.position, prior.covariance, [nb.position for nb in active],
                       [nb.range for nb in active],
                       [nb.range_sigma / math.sqrt(nb.weight) for nb in active], config)


def hand_normal_matrix(p, prior, nbs):
    """H = Sigma~^-1 + sum_j omega_j u_j u_j^T / sigma_j^2 at p, u_j the unit vector j -> p."""
    h = np.linalg.inv(prior.covariance)
    for nb in nbs:
        if nb.weight == 0:
            continue
        u = (p - nb.position) / np.linalg.norm(p - nb.position)
        h += nb.weight / nb.range_sigma**2 * np.outer(u, u)
    return h


def test_marginal_covariance_is_inverse_of_hand_normal_matrix(rng):
    for _ in range(50):
        _, prior, nbs = random_problem(rng, n_nb=int(rng.integers(1, 8)))
        state = fr.refine_uav(prior, nbs, DEFAULT)
        expected = np.linalg.inv(hand_normal_matrix(state.position, prior, nbs))
        np.testing.assert_allclose(state.covariance, expected, rtol=1e-10, atol=1e-14)


def test_marginal_covariance_equals_gtsam_marginals_with_neighbours_constrained(rng):
    # A second GTSAM path: neighbours as variables pinned by NonlinearEqualityPoint3, solved by
    # GaussNewtonOptimizer, read back by gtsam.Marginals.
    for _ in range(20):
        _, prior, nbs = random_problem(rng, n_nb=int(rng.integers(1, 7)))
        active = [nb for nb in nbs if nb.weight > 0]
        graph, values = graph_of(prior, active, DEFAULT)
        for k, nb in enumerate(active, start=1):
            graph.add(gtsam.NonlinearEqualityPoint3(k, nb.position))
        params = gtsam.GaussNewtonParams()
        params.setMaxIterations(1000)
        params.setRelativeErrorTol(1e-15)
        params.setAbsoluteErrorTol(1e-15)
        result = gtsam.GaussNewtonOptimizer(graph, values, params).optimize()
        marginal = gtsam.Marginals(graph, result).marginalCovariance(X)
        # Gauss-Newton on ranges with residuals converges linearly: iterate both to the end.
        state = fr.refine_uav(prior, nbs, TIGHT)
        assert state.converged
        np.testing.assert_allclose(state.position, result.atPoint3(X), atol=1e-5)
        np.testing.assert_allclose(state.covariance, marginal, atol=1e-6 * np.abs(marginal).max())


def test_single_neighbour_on_axis_hand_values():
    # Prior at the origin, sigma 2 m isotropic; one neighbour 10 m along +x measured at 8 m with
    # sigma 1 m. Along x the problem is linear: minimise x^2/4 + (10 - x - 8)^2 -> x = 1.6 m.
    prior = fr.Prior([0.0, 0.0, 0.0], 4.0 * np.eye(3))
    nbs = [fr.Neighbour("a", [10.0, 0.0, 0.0], 8.0, 1.0)]
    state = fr.refine_uav(prior, nbs)
    np.testing.assert_allclose(state.position, [1.6, 0.0, 0.0], atol=1e-9)
    # H = diag(1/4 + 1, 1/4, 1/4) -> covariance diag(0.8, 4, 4)
    np.testing.assert_allclose(state.covariance, np.diag([0.8, 4.0, 4.0]), atol=1e-12)
    assert state.converged and state.used == ("a",)
    # cost = 0.5 * (1.6^2 / 4 + 0.4^2) (GTSAM's 0.5 * squared whitened residuals)
    assert state.cost == pytest.approx(0.5 * (1.6**2 / 4 + 0.4**2), rel=1e-12)


def test_weight_scales_range_sigma():
    # omega = 0.25 doubles sigma: (10 - x - 8)^2 / 4 + x^2 / 4 -> x = 1.0 m
    prior = fr.Prior([0.0, 0.0, 0.0], 4.0 * np.eye(3))
    nbs = [fr.Neighbour(1, [10.0, 0.0, 0.0], 8.0, 1.0, weight=0.25)]
    np.testing.assert_allclose(fr.refine_uav(prior, nbs).position, [1.0, 0, 0], atol=1e-9)


def test_no_neighbours_returns_prior_unchanged():
    prior = fr.Prior([1.0, 2.0, 3.0], np.diag([1.0, 2.0, 3.0]))
    for nbs in ([], [fr.Neighbour(1, [5.0, 2.0, 3.0], 4.0, 0.5, weight=0.0)]):
        state = fr.refine_uav(prior, nbs)
        np.testing.assert_array_equal(state.position, prior.position)
        np.testing.assert_array_equal(state.covariance, prior.covariance)
        assert state.iterations == 0 and state.used == ()


def test_result_arrays_are_read_only_and_inputs_untouched(rng):
    _, prior, nbs = random_problem(rng, n_nb=4)
    pos = np.array(prior.position)
    state = fr.refine_uav(prior, nbs)
    with pytest.raises(ValueError):
        state.position[0] = 0.0
    np.testing.assert_array_equal(prior.position, pos)


@settings(max_examples=60, deadline=None)
@given(seed=seeds, paper=st.booleans())
def test_neighbour_order_does_not_matter(seed, paper):
    rng = np.random.default_rng(seed)
    _, prior, nbs = random_problem(rng, n_nb=int(rng.integers(2, 8)))
    config = PAPER if paper else DEFAULT
    a = fr.refine_uav(prior, nbs, config)
    b = fr.refine_uav(prior, [nbs[k] for k in rng.permutation(len(nbs))], config)
    np.testing.assert_allclose(a.position, b.position, atol=1e-9)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-9, atol=1e-15)
    assert set(a.used) == set(b.used)


@settings(max_examples=60, deadline=None)
@given(seed=seeds)
def test_exact_ranges_to_spread_neighbours_pull_onto_truth(seed):
    rng = np.random.default_rng(seed)
    truth = rng.uniform(0, 50, 3)
    # six neighbours along +-x, +-y, +-z (randomly rotated), 3-20 m away: well spread
    rot, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    dirs = np.vstack([np.eye(3), -np.eye(3)]) @ rot.T
    nb_pos = truth + dirs * rng.uniform(3, 20, (6, 1))
    nbs = [
        fr.Neighbour(j, nb_pos[j], float(np.linalg.norm(nb_pos[j] - truth)), 1e-3)
        for j in range(6)
    ]
    prior = fr.Prior(truth + rng.normal(0, 2.0, 3), 25.0 * np.eye(3))
    state = fr.refine_uav(prior, nbs)
    assert state.converged
    assert np.linalg.norm(state.position - truth) < 1e-5


@settings(max_examples=60, deadline=None)
@given(seed=seeds)
def test_extra_neighbour_never_grows_covariance_trace(seed):
    # Plain least squares on consistent data: prior mean and exact ranges agree at the truth, so
    # the estimate stays there and each neighbour adds omega u u^T / sigma^2 >= 0 of information.
    rng = np.random.default_rng(seed)
    truth, prior, nbs = random_problem(rng, n_nb=int(rng.integers(1, 8)))
    prior = fr.Prior(truth, prior.covariance)
    exact = [
        fr.Neighbour(nb.id, nb.position, float(np.linalg.norm(nb.position - truth)),
                     nb.range_sigma, nb.weight)
        for nb in nbs
    ]
    traces = [np.trace(fr.refine_uav(prior, exact[:k]).covariance) for k in range(len(exact) + 1)]
    assert all(b <= a * (1 + 1e-12) for a, b in zip(traces, traces[1:], strict=False))


@settings(max_examples=60, deadline=None)
@given(seed=seeds, paper=st.booleans())
def test_translation_translates_the_answer(seed, paper):
    rng = np.random.default_rng(seed)
    _, prior, nbs = random_problem(rng, n_nb=int(rng.integers(0, 8)))
    shift = rng.uniform(-500, 500, 3)
    moved_prior = fr.Prior(prior.position + shift, prior.covariance)
    moved = [fr.Neighbour(nb.id, nb.position + shift, nb.range, nb.range_sigma, nb.weight)
             for nb in nbs]
    config = PAPER if paper else DEFAULT
    a = fr.refine_uav(prior, nbs, config)
    b = fr.refine_uav(moved_prior, moved, config)
    np.testing.assert_allclose(b.position - shift, a.position, atol=1e-7)
    np.testing.assert_allclose(b.covariance, a.covariance, rtol=1e-6, atol=1e-12)


# --- numerics: finite answers on degenerate problems ---------------------------------------


def _finite(state):
    return bool(np.all(np.isfinite(state.position)) and np.all(np.isfinite(state.covariance)))


@pytest.mark.parametrize("config", [DEFAULT, PAPER], ids=["default", "paper"])
def test_neighbour_coincident_with_iterate(config):
    # Neighbour 0 sits on the prior mean, so its range has no direction at the start and is
    # skipped in that step; neighbour 1 pulls along -x, after which both count. Along x
    # (x < 5) the cost is (x - 5)^2 + 4 (3 - x)^2 + 4 (4.5 - x)^2 (sigma 0.5 m): its minimum is
    # 18 x = 70, and H = 1 + 4 + 4 = 9 there; y and z keep the prior's unit variance.
    prior = fr.Prior([5.0, 5.0, 5.0], np.eye(3))
    nbs = [fr.Neighbour(0, [5.0, 5.0, 5.0], 2.0, 0.5), fr.Neighbour(1, [9.0, 5.0, 5.0], 4.5, 0.5)]
    state = fr.refine_uav(prior, nbs, config)
    assert state.converged and state.used == (0, 1)
    np.testing.assert_allclose(state.position, [70.0 / 18.0, 5.0, 5.0], atol=2e-7)
    want = np.diag([1.0 / 9.0, 1.0, 1.0])
    if config.covariance_rule == "damped":  # (H + 1e-3 I)^-1, H with the jittered prior
        want = np.linalg.inv(np.diag([1.0 / (1 + 1e-6) + 8.0, 1.0 / (1 + 1e-6),
                                      1.0 / (1 + 1e-6)]) + 1e-3 * np.eye(3))
    np.testing.assert_allclose(state.covariance, want, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("config", [DEFAULT, PAPER], ids=["default", "paper"])
@pytest.mark.parametrize("layout", ["collinear", "coplanar"])
def test_degenerate_geometry_with_weak_prior(config, layout):
    """Exact ranges, a prior of 10 km sigma: the ranges are fitted, and the directions they do
    not observe keep a large variance. Collinear (all neighbours on the +x ray): x alone is
    observed, by 5 ranges of sigma 0.3 m, so its variance is 0.09 / 5 m^2. Coplanar (all in
    the UAV's z plane): z is the unobserved direction."""
    rng = np.random.default_rng(7)
    truth = np.array([10.0, 10.0, 10.0])
    if layout == "collinear":
        nb_pos = truth + np.outer(rng.uniform(3, 15, 5), [1.0, 0.0, 0.0])
    else:
        nb_pos = truth + np.column_stack([rng.uniform(-15, 15, 5), rng.uniform(-15, 15, 5),
                                          np.zeros(5)])
    nbs = [fr.Neighbour(j, nb_pos[j], float(np.linalg.norm(nb_pos[j] - truth)), 0.3)
           for j in range(5)]
    prior = fr.Prior(truth + [1.0, -2.0, 3.0], 1e8 * np.eye(3))
    state = fr.refine_uav(prior, nbs, config)
    residuals = [np.linalg.norm(state.position - nb.position) - nb.range for nb in nbs]
    assert np.max(np.abs(residuals)) < 1e-3
    values, vectors = np.linalg.eigh(state.covariance)
    if layout == "collinear":
        assert values[0] == pytest.approx(0.09 / 5, rel=1e-3)
        assert abs(vectors[0, 0]) > 0.999            # ... along x
        assert values[1] > 1e2
    else:
        assert values[1] < 1.0 < 10.0 < values[2]
        assert abs(vectors[2, 2]) > 0.999            # the unobserved direction is z


@pytest.mark.parametrize("config", [DEFAULT, PAPER], ids=["default", "paper"])
@pytest.mark.parametrize("prior_sigma", [1e-6, 1e4])
def test_prior_far_stronger_or_weaker_than_ranges(config, prior_sigma, rng):
    truth, prior, nbs = random_problem(rng, n_nb=6)
    prior = fr.Prior(prior.position, prior_sigma**2 * np.eye(3))
    state = fr.refine_uav(prior, nbs, config)
    if prior_sigma > 1.0:  # a prior that says nothing: the same answer started at the truth
        again = fr.refine_uav(fr.Prior(truth, prior.covariance), nbs, TIGHT)
        np.testing.assert_allclose(state.position, again.position, atol=1e-3)
        info = hand_normal_matrix(again.position, prior, nbs)
        np.testing.assert_allclose(np.linalg.inv(state.covariance), info, rtol=1e-2,
                                   atol=1e-2 * np.abs(info).max())
    if prior_sigma < 1e-3:  # a millimetre-free prior wins
        np.testing.assert_allclose(state.position, prior.position, atol=1e-6)


def test_unconverged_solve_returns_best_iterate():
    # Inconsistent ranges (both neighbours 1 m away, both read 10 m) with an almost flat prior:
    # the first Gauss-Newton step jumps far. With two iterations the solve cannot converge; it
    # returns its lowest-cost iterate, never worse than the prior mean.
    prior = fr.Prior([0.0, 1e-3, 0.0], 1e6 * np.eye(3))
    nbs = [
        fr.Neighbour(0, [1.0, 0.0, 0.0], 10.0, 0.1),
        fr.Neighbour(1, [-1.0, 0.0, 0.0], 10.0, 0.1),
    ]
    config = fr.RefineConfig(max_iterations=2)
    state = fr.refine_uav(prior, nbs, config)
    graph, values = graph_of(prior, nbs, config)
    start_cost = graph.error(values)
    assert not state.converged
    assert _finite(state)
    assert state.cost <= start_cost


@pytest.mark.parametrize("kernel", ["huber", "cauchy", "tukey"])
def test_robust_kernels_limit_an_outlier(kernel):
    rng = np.random.default_rng(11)
    truth = np.array([25.0, 25.0, 25.0])
    dirs = rng.normal(size=(7, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    nb_pos = truth + dirs * rng.uniform(5, 15, (7, 1))
    ranges = np.linalg.norm(nb_pos - truth, axis=1) + rng.normal(0, 0.05, 7)
    ranges[0] += 15.0  # one gross outlier
    nbs = [fr.Neighbour(j, nb_pos[j], ranges[j], 0.5) for j in range(7)]
    # Tukey's weight is 0 beyond 4.685 sigma: the start must be within ~2 m for it to work.
    prior = fr.Prior(truth + [1.0, -0.5, 0.5], 9.0 * np.eye(3))
    plain = fr.refine_uav(prior, nbs)
    robust = fr.refine_uav(prior, nbs, fr.RefineConfig(kernel=kernel))
    err_plain = np.linalg.norm(plain.position - truth)
    err_robust = np.linalg.norm(robust.position - truth)
    assert err_plain > 0.5
    assert err_robust < 0.25 * err_plain


def test_inflate_adds_the_neighbours_covariance_on_the_line_of_sight():
    prior = fr.Prior([0.0, 0.0, 0.0], 4.0 * np.eye(3))
    cov = np.diag([1.0, 4.0, 9.0])  # along x (the line of sight): 1 m^2
    nb = fr.Neighbour("a", [10.0, 0.0, 0.0], 8.0, 1.0, covariance=cov)
    inflated = fr.refine_uav(prior, [nb], fr.RefineConfig(neighbour_uncertainty="inflate"))
    same = fr.refine_uav(prior, [fr.Neighbour("a", [10.0, 0, 0], 8.0, np.sqrt(2.0))],
                         fr.RefineConfig(neighbour_uncertainty="exact"))
    np.testing.assert_allclose(inflated.position, same.position, atol=1e-12)
    np.testing.assert_allclose(inflated.covariance, same.covariance, atol=1e-12)
    # by hand: minimise x^2/4 + (2 - x)^2 / 2 -> x = 4/3
    np.testing.assert_allclose(inflated.position, [4.0 / 3.0, 0, 0], atol=1e-9)
    exact = fr.refine_uav(prior, [nb], fr.RefineConfig(neighbour_uncertainty="exact"))
    np.testing.assert_allclose(exact.position, [1.6, 0, 0], atol=1e-9)
    # the default inflates by a reported covariance
    np.testing.assert_allclose(fr.refine_uav(prior, [nb]).position, inflated.position, atol=0)


def test_inflate_batch_matches_gtsam_path():
    from fg_refine.batch import refine_batch
    rng = np.random.default_rng(31)
    config = fr.RefineConfig(neighbour_uncertainty="inflate")
    priors, lists = [], []
    for _ in range(200):
        _, prior, nbs = random_problem(rng, n_nb=int(rng.integers(1, 7)))
        a = rng.normal(size=(len(nbs), 3, 3))
        covs = np.einsum("kij,klj->kil", a, a) + 0.1 * np.eye(3)
        lists.append([fr.Neighbour(nb.id, nb.position, nb.range, nb.range_sigma, nb.weight,
                                   covariance=c) for nb, c in zip(nbs, covs, strict=True)])
        priors.append(prior)
    for got, prior, nbs in zip(refine_batch(priors, lists, config), priors, lists, strict=True):
        ref = fr.refine_uav(prior, nbs, config)
        assert got.used == ref.used and got.iterations == ref.iterations
        tol = 1e-8 if ref.converged else 1e-5
        np.testing.assert_allclose(got.position, ref.position, atol=tol)


def test_unreported_covariance_gets_the_configured_variance():
    prior = fr.Prior([0.0, 0.0, 0.0], 4.0 * np.eye(3))
    silent = fr.Neighbour("s", [10.0, 0.0, 0.0], 8.0, 1.0)  # reports no covariance
    cfg = fr.RefineConfig(neighbour_uncertainty="inflate", unreported_variance_m2=3.0)
    got = fr.refine_uav(prior, [silent], cfg)
    same = fr.refine_uav(prior, [fr.Neighbour("s", [10.0, 0, 0], 8.0, 2.0)])  # 1 + 3 = 2^2
    np.testing.assert_allclose(got.position, same.position, atol=1e-12)
    exact = fr.refine_uav(prior, [silent], cfg.replace(unreported_variance_m2=0.0))
    np.testing.assert_allclose(exact.position, [1.6, 0, 0], atol=1e-9)


def _consistent_problems(n, seed, cov_scale=0.3):
    """Problems whose neighbour positions really carry their reported covariance."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        truth = rng.uniform(0, 50, 3)
        pc = 4.0 * np.eye(3)
        prior = fr.Prior(truth + rng.multivariate_normal(np.zeros(3), pc), pc)
        nbs = []
        for j in range(int(rng.integers(1, 6))):
            p = truth + rng.normal(0, 15, 3)
            a = rng.normal(size=(3, 3))
            c = cov_scale * (a @ a.T) + 0.1 * cov_scale * np.eye(3)
            nbs.append(fr.Neighbour(j, p + rng.multivariate_normal(np.zeros(3), c),
                                    float(np.linalg.norm(p - truth) + rng.normal(0, 0.5)), 0.5,
                                    covariance=c))
        out.append((truth, prior, nbs))
    return out


def test_inflation_is_consistent_where_exact_neighbours_are_not():
    """Counting the neighbours' reported uncertainty on the line of sight keeps the refined
    covariance honest (ANEES near 3) where taking their positions as exact does not."""
    stats = {}
    for mode in ("exact", "inflate"):
        sq, nees = [], []
        for truth, prior, nbs in _consistent_problems(400, 11):
            r = fr.refine_uav(prior, nbs, fr.RefineConfig(neighbour_uncertainty=mode))
            e = r.position - truth
            sq.append(e @ e)
            nees.append(e @ np.linalg.solve(r.covariance, e))
        stats[mode] = (math.sqrt(np.mean(sq)), np.mean(nees))
    # 400 x 3 dof: the 99 % band of a consistent ANEES is about [2.73, 3.29]
    assert 2.7 < stats["inflate"][1] < 3.35
    assert stats["exact"][1] > 6.0                     # exact neighbours: overconfident
    assert stats["inflate"][0] < stats["exact"][0]


def test_removed_options_are_refused_with_the_choices():
    with pytest.raises(fr.FgRefineError, match="neighbour_uncertainty must be one of exact, "
                                               "inflate"):
        fr.RefineConfig(neighbour_uncertainty="variables")
    with pytest.raises(fr.FgRefineError, match="kernel must be one of"):
        fr.RefineConfig(kernel="gnc")


def test_intersection_weight_by_hand_and_by_grid():
    from fg_refine.ci import MIN_WEIGHT, intersection_weight

    # log det = log(3w + 1) + 2 log(4 - 3w): its derivative 3/(3w+1) - 6/(4-3w) is 0 at w = 2/9
    a, b = np.diag([4.0, 1.0, 1.0]), np.diag([1.0, 4.0, 4.0])
    assert intersection_weight(a, b) == pytest.approx(2.0 / 9.0, abs=1e-12)
    # the prior says more in every direction: the ranges get no weight; the other way round
    assert intersection_weight(4.0 * np.eye(3), np.eye(3)) == 1.0
    assert intersection_weight(np.eye(3), 4.0 * np.eye(3)) == pytest.approx(MIN_WEIGHT, rel=1e-3)
    # random pairs against a fine grid of log det (second path), batched in one call
    rng = np.random.default_rng(21)
    m = rng.normal(size=(40, 2, 3, 3))
    infos = np.einsum("bkij,bklj->bkil", m, m) + 0.05 * np.eye(3)
    w = intersection_weight(infos[:, 0], infos[:, 1])
    grid = np.linspace(MIN_WEIGHT, 1.0, 20001)
    for k in range(40):
        j = grid[:, None, None] * infos[k, 0] + (1 - grid)[:, None, None] * infos[k, 1]
        best = grid[np.argmax(np.linalg.slogdet(j)[1])]
        assert w[k] == pytest.approx(best, abs=1e-4)


def test_covariance_intersection_is_consistent_for_any_correlation():
    # two estimates of one position whose errors are correlated (unknown to the fusion): the
    # intersection's covariance bounds the true covariance of its fused error; adding the two
    # informations as if independent does not
    from fg_refine.ci import intersection_weight

    rng = np.random.default_rng(9)
    overconfident = 0
    for _ in range(200):
        g = rng.normal(size=(6, 6))
        joint = g @ g.T + 0.1 * np.eye(6)       # joint covariance of (e_a, e_b)
        pa, pb = joint[:3, :3], joint[3:, 3:]
        a, b = np.linalg.inv(pa), np.linalg.inv(pb)
        w = float(intersection_weight(a, b))
        info = w * a + (1 - w) * b
        gain = np.linalg.solve(info, np.hstack([w * a, (1 - w) * b]))    # fused = gain e
        true = gain @ joint @ gain.T
        assert np.linalg.eigvalsh(np.linalg.inv(info) - true).min() > -1e-9
        naive = np.linalg.solve(a + b, np.hstack([a, b]))
        overconfident += np.linalg.eigvalsh(np.linalg.inv(a + b)
                                            - naive @ joint @ naive.T).min() < -1e-9
    assert overconfident > 100


def test_covariance_intersection_backends_agree_and_it_is_refused_where_undefined():
    rng = np.random.default_rng(13)
    cfg = fr.RefineConfig(fusion="covariance_intersection", neighbour_uncertainty="inflate",
                          unreported_variance_m2=4.0)
    priors, lists = [], []
    for _ in range(60):
        truth = rng.uniform(0, 30, 3)
        s = rng.uniform(0.5, 6.0)
        priors.append(fr.Prior(truth + rng.normal(0, s, 3), s * s * np.eye(3)))
        nbs = []
        for j in range(int(rng.integers(0, 5))):
            p = truth + rng.normal(0, 10, 3)
            cov = np.eye(3) * rng.uniform(0.1, 4) if rng.random() < 0.7 else None
            nbs.append(fr.Neighbour(j, p, float(np.linalg.norm(p - truth)) + rng.normal(0, .3),
                                    0.3, float(rng.uniform(0.2, 1)), covariance=cov))
        lists.append(nbs)
    got = fr.refine_batch(priors, lists, cfg)
    for prior, nbs, b in zip(priors, lists, got, strict=True):
        a = fr.refine_uav(prior, nbs, cfg)
        np.testing.assert_allclose(b.position, a.position, atol=1e-7)
        np.testing.assert_allclose(b.covariance, a.covariance, rtol=1e-6, atol=1e-10)
        assert b.used == a.used
        plain = fr.refine_uav(prior, nbs, cfg.replace(fusion="independent"))
        # never more confident than the independent fusion
        assert np.trace(a.covariance) >= np.trace(plain.covariance) - 1e-9
    for bad in (dict(covariance_rule="damped"), dict(damping=1e-3)):
        with pytest.raises(fr.FgRefineError, match="covariance_intersection"):
            fr.RefineConfig(fusion="covariance_intersection", **bad)
    with pytest.raises(fr.FgRefineError, match="fusion"):
        fr.RefineConfig(fusion="average")
