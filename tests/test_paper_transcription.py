"""RefineConfig.paper() against an independent, step-by-step numpy transcription of the
published refinement step (paper-scenario.md, steps 5-6), written here and nowhere else."""

from __future__ import annotations

import numpy as np
import pytest

import fg_refine as fr
from tests.conftest import random_problem

KINDS = ("typical", "weak", "strong", "far", "zero")


def published_step(p_prior, cov, nb_pos, ranges, sigmas, weights):
    """Steps 5-6 as published: damped Gauss-Newton from the prior mean, at most 6 iterations."""
    info = np.linalg.inv(cov + 1e-6 * np.eye(3))
    p = np.array(p_prior, dtype=float)
    h = None
    iterations = 0
    for iterations in range(1, 7):  # noqa: B007
        h = info.copy()
        g = info @ (p - p_prior)
        for j in range(len(ranges)):
            if weights[j] == 0:
                continue
            diff = p - nb_pos[j]
            dist = np.linalg.norm(diff)
            if dist < 1e-8:
                continue
            jac = diff / dist
            wj = weights[j] / sigmas[j] ** 2
            h = h + wj * np.outer(jac, jac)
            g = g + wj * jac * (dist - ranges[j])
        delta = np.linalg.solve(h + 1e-3 * np.eye(3), -g)
        p = p + delta
        if np.linalg.norm(delta) < 1e-4:
            break
    return p, np.linalg.inv(h + 1e-3 * np.eye(3)), iterations


def _arrays(prior, nbs):
    return (
        prior.position,
        prior.covariance,
        [nb.position for nb in nbs],
        [nb.range for nb in nbs],
        [nb.range_sigma for nb in nbs],
        [nb.weight for nb in nbs],
    )


@pytest.mark.parametrize("kind", KINDS)
def test_paper_preset_matches_transcription(kind):
    rng = np.random.default_rng({"typical": 1, "weak": 2, "strong": 3, "far": 4, "zero": 5}[kind])
    config = fr.RefineConfig.paper()
    worst_pos = worst_cov = 0.0
    for _ in range(80):  # 5 kinds x 80 = 400 problems
        _, prior, nbs = random_problem(rng, kind=kind)
        p_ref, cov_ref, iters = published_step(*_arrays(prior, nbs))
        got = fr.refine_uav(prior, nbs, config)
        worst_pos = max(worst_pos, float(np.max(np.abs(got.position - p_ref))))
        rel = np.max(np.abs(got.covariance - cov_ref)) / np.max(np.abs(cov_ref))
        worst_cov = max(worst_cov, float(rel))
        assert got.iterations == iters
    assert worst_pos <= 1e-9, f"{kind}: worst position difference {worst_pos:.3g} m"
    assert worst_cov <= 1e-9, f"{kind}: worst relative covariance difference {worst_cov:.3g}"


def test_paper_preset_coincident_neighbour_is_skipped():
    # The prior mean sits exactly on neighbour 0: the published step skips it in that iteration.
    prior = fr.Prior([10.0, 10.0, 10.0], np.diag([9.0, 9.0, 16.0]))
    nbs = [
        fr.Neighbour(0, [10.0, 10.0, 10.0], 3.0, 0.5, 0.7),
        fr.Neighbour(1, [20.0, 10.0, 10.0], 9.0, 0.5, 0.6),
        fr.Neighbour(2, [10.0, 22.0, 10.0], 11.0, 0.5, 0.6),
    ]
    p_ref, cov_ref, _ = published_step(*_arrays(prior, nbs))
    got = fr.refine_uav(prior, nbs, fr.RefineConfig.paper())
    np.testing.assert_allclose(got.position, p_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.covariance, cov_ref, rtol=1e-9)
    assert np.all(np.isfinite(got.covariance))


def test_paper_preset_all_weightless_applies_damped_covariance():
    prior = fr.Prior([1.0, 2.0, 3.0], np.diag([4.0, 1.0, 9.0]))
    nbs = [fr.Neighbour(0, [5.0, 2.0, 3.0], 4.0, 0.5, 0.0)]
    got = fr.refine_uav(prior, nbs, fr.RefineConfig.paper())
    expected = np.linalg.inv(np.linalg.inv(np.diag([4.0, 1.0, 9.0]) + 1e-6 * np.eye(3))
                             + 1e-3 * np.eye(3))
    np.testing.assert_array_equal(got.position, prior.position)
    np.testing.assert_allclose(got.covariance, expected, rtol=1e-12)
    assert got.used == ()
