"""The batched solver and the vectorised nodes against the GTSAM path."""

from __future__ import annotations

import zlib

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fg_refine as fr
import sim
from fg_refine.batch import pack, refine_batch, solve_batch
from fg_refine.swarm import MODE_CODES, Candidates, SwarmNodes
from tests.conftest import random_problem

KINDS = ("typical", "weak", "strong", "far", "zero")
CONFIGS = {
    "paper": fr.RefineConfig.paper(),
    "default": fr.RefineConfig(),
    "huber": fr.RefineConfig(kernel="huber"),
    "cauchy": fr.RefineConfig(kernel="cauchy"),
    "tukey": fr.RefineConfig(kernel="tukey"),
    "paper-huber": fr.RefineConfig.paper().replace(kernel="huber"),
    "damped-marginal": fr.RefineConfig(damping=1e-3, covariance_rule="marginal",
                                       line_search=False, max_iterations=8),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_batch_matches_gtsam_path_on_random_problems(name):
    """Converged solves: positions within 1e-8 m, covariances within 1e-8 relative, on 1000
    problems per config.

    A solve that stops unconverged (slow Gauss-Newton in a flat valley: a weak prior with one or
    two neighbours, or large residuals) is still moving along the valley floor, where 1e-16
    differences between GTSAM's and numpy's sums steer the iterates apart. For those the two
    must still take the same number of steps, end at the same cost (1e-8 relative) and within
    1e-5 m of each other (measured: at most 3e-6 m).
    """
    config = CONFIGS[name]
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    problems = [random_problem(rng, kind=KINDS[k % 5]) for k in range(1000)]
    priors = [p for _, p, _ in problems]
    nbs = [n for _, _, n in problems]
    batch = refine_batch(priors, nbs, config)
    converged = 0
    for prior, neighbours, got in zip(priors, nbs, batch, strict=True):
        ref = fr.refine_uav(prior, neighbours, config)
        assert got.iterations == ref.iterations
        assert got.converged == ref.converged
        assert got.used == ref.used
        assert got.cost == pytest.approx(ref.cost, rel=1e-8, abs=1e-12)
        if ref.converged:
            converged += 1
            np.testing.assert_allclose(got.position, ref.position, rtol=0, atol=1e-8)
            np.testing.assert_allclose(got.covariance, ref.covariance, rtol=0,
                                       atol=1e-8 * np.abs(ref.covariance).max())
        else:
            np.testing.assert_allclose(got.position, ref.position, rtol=0, atol=1e-5)
    assert converged >= 600


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), name=st.sampled_from(sorted(CONFIGS)))
def test_batch_property_converged_solves_agree(seed, name):
    rng = np.random.default_rng(seed)
    _, prior, nbs = random_problem(rng, kind=KINDS[seed % 5])
    config = CONFIGS[name]
    ref = fr.refine_uav(prior, nbs, config)
    got = refine_batch([prior], [nbs], config)[0]
    if ref.converged:
        np.testing.assert_allclose(got.position, ref.position, atol=1e-8)
        np.testing.assert_allclose(got.covariance, ref.covariance, rtol=1e-8,
                                   atol=1e-8 * np.abs(ref.covariance).max())


def test_batch_degenerate_problems_stay_finite():
    prior = fr.Prior([5.0, 5.0, 5.0], np.eye(3))
    coincident = [fr.Neighbour(0, [5.0, 5.0, 5.0], 2.0, 0.5),
                  fr.Neighbour(1, [9.0, 5, 5], 4.5, 0.5)]
    weak = fr.Prior([10.0, 10.0, 10.0], 1e8 * np.eye(3))
    collinear = [fr.Neighbour(k, [10.0 + 3 * k, 10.0, 10.0], 3.0 * k + 0.1, 0.3)
                 for k in range(1, 5)]
    for config in (fr.RefineConfig(), fr.RefineConfig.paper()):
        out = refine_batch([prior, weak, prior], [coincident, collinear, []], config)
        for state in out:
            assert np.all(np.isfinite(state.position)) and np.all(np.isfinite(state.covariance))
        if config.covariance_rule == "marginal":
            np.testing.assert_array_equal(out[2].covariance, prior.covariance)


def test_pack_pads_and_marks_weightless():
    priors = [fr.Prior([0.0, 0, 0], np.eye(3)), fr.Prior([1.0, 0, 0], np.eye(3))]
    nbs = [[fr.Neighbour(0, [1.0, 0, 0], 1.0, 0.1)],
           [fr.Neighbour(0, [1.0, 0, 0], 1.0, 0.1), fr.Neighbour(1, [2.0, 0, 0], 1.0, 0.1, 0.0)]]
    problems = pack(priors, nbs)
    assert problems.weights.tolist() == [[1.0, 0.0], [1.0, 0.0]]
    res = solve_batch(problems)
    assert res.used.tolist() == [[True, False], [True, False]]
    with pytest.raises(fr.FgRefineError, match="same length"):
        pack(priors, nbs[:1])


def test_swarm_nodes_match_uav_nodes_over_epochs():
    """Algorithm 2 + 3 + 1 vectorised vs one UavNode per UAV, on a scripted 12-epoch world."""
    rng = np.random.default_rng(4)
    b, c, epochs = 40, 7, 12
    for config in (fr.NodeConfig.paper(), fr.NodeConfig(), fr.NodeConfig(
            trust=fr.TrustConfig(enabled=False), no_neighbour_rule="prior", max_neighbours=3,
            min_quality=0.3, sigma_max_m2=40.0), fr.NodeConfig(
            refine=fr.RefineConfig(neighbour_uncertainty="inflate"),
            trust=fr.TrustConfig(residual_scale="full", flag_rule="score")),
            fr.NodeConfig(max_neighbours=3, trust=fr.TrustConfig(nis_limit=1.5)),
            fr.NodeConfig(trust_reference="prior", process_speed_mps=0.7,
                          neighbour_speed_mps=1.5, loss_prior="scale",
                          motion_model="random_walk"),
            fr.NodeConfig(motion_model="random_walk",
                          trust=fr.TrustConfig(weight_rule="quality_score")),
            fr.NodeConfig(motion_model="constant_velocity", accel_sigma_mps2=0.8,
                          trust=fr.TrustConfig(mean_limit=0.7)),
            fr.NodeConfig(outage_window=2, outage_speed_mps=3.0, motion_model="random_walk"),
            fr.NodeConfig(neighbour_covariance_scale=4.0, neighbour_speed_mps=3.0),
            fr.NodeConfig(outage_window=4, trust=fr.TrustConfig(weight_rule="gate"),
                          motion_model="random_walk",
                          refine=fr.RefineConfig(kernel="huber"))):
        truth = rng.uniform(0, 40, (b, 3))
        init_cov = np.repeat(np.diag([4.0, 4.0, 9.0])[None], b, axis=0)
        init = truth + rng.normal(0, 2, (b, 3))
        swarm = SwarmNodes(config, init, init_cov, id_space=100)
        nodes = [fr.UavNode(config, initial=fr.Prior(init[k], init_cov[k])) for k in range(b)]
        for t in range(epochs):
            avail = rng.random(b) > 0.2
            low = rng.random(b) < 0.3
            fcov = np.repeat(np.diag([4.0, 4.0, 9.0])[None], b, axis=0) * \
                rng.uniform(0.5, 4, b)[:, None, None]
            fpos = truth + rng.normal(0, 2, (b, 3))
            count = rng.integers(0, c + 1, b)
            ids = np.full((b, c), -1)
            for k in range(b):
                ids[k, :count[k]] = rng.choice(100, count[k], replace=False)
            pos = truth[:, None, :] + rng.normal(0, 8, (b, c, 3))
            d = np.linalg.norm(pos - truth[:, None, :], axis=2)
            liar = rng.random((b, c)) < 0.2
            rng_m = np.abs(d + rng.normal(0, 0.5, (b, c)) + liar * 6.0)
            sig = 0.5 + 0.02 * d
            q = rng.uniform(0, 1, (b, c))
            stamp = np.where(rng.random((b, c)) < 0.1, t - 5.0, t - 1.0)
            a = rng.normal(size=(b, c, 3, 3))
            ccov = np.einsum("bkij,bklj->bkil", a, a) + 0.1 * np.eye(3)
            reported = rng.random((b, c)) < 0.7
            ccov_in = np.where(reported[..., None, None], ccov, np.nan)
            out = swarm.step(avail, fpos, fcov, low,
                             Candidates(ids, pos, rng_m, sig, q, stamp, ccov_in), now=float(t))
            for k in range(b):
                nbs = [fr.Neighbour(int(ids[k, m]), pos[k, m], rng_m[k, m], sig[k, m], q[k, m],
                                    covariance=ccov[k, m] if reported[k, m] else None,
                                    stamp=stamp[k, m]) for m in range(count[k])]
                fix = fr.Prior(fpos[k], fcov[k], bool(low[k])) if avail[k] else None
                ref = nodes[k].step(fix, nbs, now=float(t))
                assert out.mode[k] == MODE_CODES[ref.mode]
                assert [i for i in out.selected[k] if i >= 0] == list(ref.selected)
                flagged = {int(i) for i, f in zip(out.selected[k], out.flagged[k], strict=True)
                           if f}
                assert flagged <= set(ref.flagged)
                assert [i for i in out.checked[k] if i >= 0] == list(ref.checked)
                assert {int(i) for i, f in zip(out.checked[k], out.checked_flagged[k],
                                               strict=True) if f} == set(ref.flagged)
                for i, w in zip(out.selected[k], out.weight[k], strict=True):
                    if i >= 0:
                        assert w == pytest.approx(ref.weights[int(i)], rel=1e-6, abs=1e-12)
                assert out.n_used[k] == len(ref.state.used)
                # unconverged default solves drift apart by up to a few micrometres (see above);
                # after repeated losses (covariance x 200 each) the prior is so weak that such
                # drifts move the covariance of the unobserved direction by up to 1e-3 relative
                np.testing.assert_allclose(out.position[k], ref.state.position, atol=1e-4)
                np.testing.assert_allclose(out.covariance[k], ref.state.covariance, rtol=1e-3,
                                           atol=1e-7 * np.abs(ref.state.covariance).max())


@pytest.mark.parametrize("preset", ["paper", "default"])
def test_backends_give_the_same_table_in_a_well_conditioned_world(preset):
    s = sim.Scenario.paper().with_(fixes={"cold_epochs": 0}, refine={"preset": preset})
    seeds = [3, 4, 5]
    a = pd.concat([sim.run(s, seed, run_index=r, backend="gtsam")
                   for r, seed in enumerate(seeds)], ignore_index=True)
    b = sim.run_many_lockstep(s, seeds, backend="batch")
    num = [col for col in a.columns if a[col].dtype.kind == "f"]
    pd.testing.assert_frame_equal(a.drop(columns=num), b.drop(columns=num))
    np.testing.assert_allclose(b[num].to_numpy(), a[num].to_numpy(), rtol=1e-8, atol=1e-8)


def test_backends_agree_in_the_published_world():
    """With cold start (priors of 100+ m sigma), the coupled swarm amplifies 1e-16 rounding
    differences over epochs: rows agree to 1e-4 relative, every statistic to 1e-5 m."""
    s = sim.Scenario.paper()
    seeds = [1, 2, 3, 4]
    a = pd.concat([sim.run(s, seed, run_index=r) for r, seed in enumerate(seeds)],
                  ignore_index=True)
    b = sim.run_many_lockstep(s, seeds)
    first = a["epoch"] == 0
    np.testing.assert_allclose(b.loc[first, "refined_x"], a.loc[first, "refined_x"], atol=1e-9)
    num = [col for col in a.columns if a[col].dtype.kind == "f"]
    np.testing.assert_allclose(b[num].to_numpy(), a[num].to_numpy(), rtol=1e-4, atol=1e-6)
    ma = a.groupby("epoch")["refined_err"].mean()
    mb = b.groupby("epoch")["refined_err"].mean()
    np.testing.assert_allclose(mb, ma, atol=1e-5)
