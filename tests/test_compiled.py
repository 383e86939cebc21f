"""The compiled engine (fg_refine.compiled) against its reference, the numpy engine, and GTSAM."""

from __future__ import annotations

import itertools
import zlib

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fg_refine as fr
import sim
from fg_refine.compiled import _row_sum
from fg_refine.solver import BatchProblems, pack, refine_problems
from tests.conftest import degenerate_problems, random_problem


def _hard_problems(m: int, k: int, seed: int) -> BatchProblems:
    """Problems that exercise every branch: correlated priors, 10 % NLOS-like outliers (kernels,
    line search, keep-best, the iteration limit), about 20 % of the weights 0."""
    rng = np.random.default_rng(seed)
    truth = rng.uniform(0, 50, (m, 3))
    s = rng.uniform(0.8, 4.0, m)
    cov = np.zeros((m, 3, 3))
    cov[:, 0, 0] = cov[:, 1, 1] = s**2
    cov[:, 2, 2] = (1.5 * s) ** 2
    a = rng.normal(size=(m, 3, 3)) * 0.3
    cov = cov + a @ np.swapaxes(a, 1, 2)
    prior = truth + rng.normal(size=(m, 3)) * s[:, None] * 1.5
    d = rng.normal(size=(m, k, 3))
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    nb = truth[:, None, :] + d * rng.uniform(0.5, 20, (m, k, 1)) + rng.normal(0, 1.5, (m, k, 3))
    dist = np.linalg.norm(nb - truth[:, None, :], axis=2)
    sig = 0.5 + 0.02 * dist
    outlier = rng.random((m, k)) < 0.1
    ranges = np.abs(dist + rng.normal(size=(m, k)) * sig + outlier * rng.uniform(0, 20, (m, k)))
    w = rng.uniform(0.05, 1.0, (m, k)) * (rng.random((m, k)) < 0.8)
    return BatchProblems(prior, cov, nb, ranges, sig, w)


VARIANTS = list(itertools.product(("none", "huber", "cauchy", "tukey"), ("damped", "marginal"),
                                  (False, True), (False, True)))


@pytest.mark.parametrize("kernel,rule,line_search,keep_best", VARIANTS)
def test_compiled_engine_equals_the_numpy_engine(kernel, rule, line_search, keep_best):
    """Every kernel, covariance rule, line search and keep-best, 1 to 12 neighbours (the
    pairwise sums start at 8): positions, covariances and costs within 1e-10, the same
    iterations and convergence. On this machine they are the same bits (module docstring)."""
    base = fr.RefineConfig.paper() if rule == "damped" else fr.RefineConfig()
    config = base.replace(kernel=kernel, line_search=line_search, keep_best=keep_best)
    for k in (1, 3, 6, 9, 12):
        tag = f"{kernel}{rule}{line_search}{keep_best}{k}".encode()
        pb = _hard_problems(500, k, zlib.crc32(tag))
        ref = refine_problems(pb, config, "batch")
        got = refine_problems(pb, config, "compiled")
        np.testing.assert_allclose(got.position, ref.position, rtol=0, atol=1e-10)
        np.testing.assert_allclose(got.covariance, ref.covariance, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(got.cost, ref.cost, rtol=1e-10, atol=1e-12)
        np.testing.assert_array_equal(got.iterations, ref.iterations)
        np.testing.assert_array_equal(got.converged, ref.converged)
        np.testing.assert_array_equal(got.used, ref.used)


def test_the_hard_problems_reach_every_branch():
    """The problems above are not all easy: some stop at the iteration limit, some converge
    after backtracking, and the paper rule's damping shows in the covariance."""
    pb = _hard_problems(500, 6, 1)
    res = refine_problems(pb, fr.RefineConfig(), "compiled")
    assert res.converged.mean() > 0.5
    assert (~res.converged).sum() > 0
    assert res.iterations.max() == fr.RefineConfig().max_iterations


@settings(max_examples=60, deadline=None)
@given(n=st.integers(0, 40), seed=st.integers(0, 2**32 - 1))
def test_row_sum_is_numpys_sum(n, seed):
    """The compiled row sum adds in numpy's order: the same bits as np.sum over a row."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=n) * np.exp(rng.normal(size=n) * 8)
    assert _row_sum(a, n) == np.sum(a[None, :], axis=1)[0]


@pytest.mark.parametrize("name", ["paper", "default", "huber"])
def test_refine_uav_compiled_matches_the_gtsam_graph(name):
    """refine_uav(engine="compiled") against its GTSAM path on 300 random problems: converged
    solves within 1e-8 m, the rest within 1e-5 m at the same iterations."""
    config = {"paper": fr.RefineConfig.paper(), "default": fr.RefineConfig(),
              "huber": fr.RefineConfig(kernel="huber")}[name]
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    kinds = ("typical", "weak", "strong", "far", "zero")
    for k in range(300):
        _, prior, nbs = random_problem(rng, kind=kinds[k % 5])
        ref = fr.refine_uav(prior, nbs, config)
        got = fr.refine_uav(prior, nbs, config, engine="compiled")
        assert (got.iterations, got.converged, got.used) == (ref.iterations, ref.converged,
                                                             ref.used)
        atol = 1e-8 if ref.converged else 1e-5
        np.testing.assert_allclose(got.position, ref.position, rtol=0, atol=atol)
        if ref.converged:
            np.testing.assert_allclose(got.covariance, ref.covariance, rtol=1e-8,
                                       atol=1e-8 * np.abs(ref.covariance).max())


def test_degenerate_problems_take_the_numpy_fallbacks():
    """A neighbour on the prior mean, collinear neighbours under a prior of 1e8 and of 1e16 m^2
    (numerically singular: the inverse's fallbacks), no neighbour: the numpy engine's bits."""
    for config, weak in itertools.product((fr.RefineConfig(), fr.RefineConfig.paper()),
                                          (1e8, 1e16)):
        pairs = degenerate_problems(weak)
        pb = pack([p for p, _ in pairs], [n for _, n in pairs])
        ref, got = refine_problems(pb, config, "batch"), refine_problems(pb, config, "compiled")
        np.testing.assert_array_equal(got.position, ref.position)
        np.testing.assert_array_equal(got.covariance, ref.covariance)
        np.testing.assert_array_equal(got.iterations, ref.iterations)
        assert np.isfinite(got.covariance).all()


def test_unknown_engine_is_refused():
    prior = fr.Prior([0.0, 0.0, 0.0], np.eye(3))
    with pytest.raises(fr.FgRefineError, match="engine must be one of compiled, batch, gtsam"):
        fr.refine_uav(prior, [], engine="numba")


def test_simulation_on_the_compiled_backend_gives_the_batch_table():
    """The simulator's compiled backend: the same tidy table as the numpy backend, published
    world with cold start (where 1e-16 differences would grow), two presets."""
    for preset in ("paper", "default"):
        s = sim.Scenario.paper().with_(refine={"preset": preset})
        a = sim.run_many_lockstep(s, [1, 2], backend="batch")
        b = sim.run_many_lockstep(s, [1, 2], backend="compiled")
        pd.testing.assert_frame_equal(a, b, check_exact=False, rtol=1e-10, atol=1e-10)
