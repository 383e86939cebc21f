"""The two solver engines (numpy and GTSAM) against each other, per problem and in the swarm."""

from __future__ import annotations

import zlib

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fg_refine as fr
import sim
from fg_refine.batch import refine_batch
from fg_refine.node import MODE_CODES, Candidates, SwarmNodes
from fg_refine.solver import pack, refine_problems
from tests.conftest import degenerate_problems, random_problem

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


def test_batch_degenerate_problems_match_the_gtsam_engine():
    """A neighbour on the prior mean, a weak prior with collinear neighbours and no neighbour
    at all: the numpy engine gives what the GTSAM engine gives, and the empty problem keeps
    its prior under the marginal rule."""
    problems = degenerate_problems(1e8)
    prior = problems[2][0]
    for config in (fr.RefineConfig(), fr.RefineConfig.paper()):
        out = refine_batch([p for p, _ in problems], [n for _, n in problems], config)
        for (p, nbs), got in zip(problems, out, strict=True):
            ref = fr.refine_uav(p, nbs, config)
            assert (got.iterations, got.converged, got.used) == (ref.iterations, ref.converged,
                                                                 ref.used)
            np.testing.assert_allclose(got.position, ref.position, rtol=0, atol=1e-6)
            np.testing.assert_allclose(got.covariance, ref.covariance, rtol=1e-6,
                                       atol=1e-9 * np.abs(ref.covariance).max())
        if config.covariance_rule == "marginal":
            np.testing.assert_array_equal(out[2].covariance, prior.covariance)
            np.testing.assert_array_equal(out[2].position, prior.position)


def test_pack_pads_and_marks_weightless():
    priors = [fr.Prior([0.0, 0, 0], np.eye(3)), fr.Prior([1.0, 0, 0], np.eye(3))]
    nbs = [[fr.Neighbour(0, [1.0, 0, 0], 1.0, 0.1)],
           [fr.Neighbour(0, [1.0, 0, 0], 1.0, 0.1), fr.Neighbour(1, [2.0, 0, 0], 1.0, 0.1, 0.0)]]
    problems = pack(priors, nbs)
    assert problems.weights.tolist() == [[1.0, 0.0], [1.0, 0.0]]
    res = refine_problems(problems, fr.RefineConfig())
    assert res.used.tolist() == [[True, False], [True, False]]
    with pytest.raises(fr.FgRefineError, match="same length"):
        pack(priors, nbs[:1])


NODE_CONFIGS = {
    "paper": fr.NodeConfig.paper(),
    "default": fr.NodeConfig(),
    "no-trust": fr.NodeConfig(trust=fr.TrustConfig.disabled(), max_neighbours=3,
                              min_quality=0.3, sigma_max_m2=40.0),
    "score": fr.NodeConfig(trust=fr.TrustConfig(flag_rule="score")),
    "tight-nis": fr.NodeConfig(max_neighbours=3, trust=fr.TrustConfig(nis_limit=1.5)),
    "static": fr.NodeConfig(neighbour_speed_mps=1.5, motion=fr.Static(gamma_loss=30.0)),
    "random-walk": fr.NodeConfig(motion=fr.RandomWalk(process_speed_mps=0.7),
                                 trust=fr.TrustConfig(weight_rule="quality_score")),
    "cv-mean": fr.NodeConfig(motion=fr.ConstantVelocity(accel_sigma_mps2=0.8),
                             trust=fr.TrustConfig(mean_limit=0.7)),
    "huber-ci": fr.NodeConfig(refine=fr.RefineConfig(
        kernel="huber", unreported_variance_m2=100.0, fusion="covariance_intersection")),
}


def _scripted_world(rng, b=40, c=7, epochs=12):
    """Epochs of a scripted world: fixes (some missing, some low-confidence) and candidate
    messages (random ids, qualities, stale stamps, liars, reported covariances or none)."""
    truth = rng.uniform(0, 40, (b, 3))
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
        yield t, (avail, fpos, fcov, low), Candidates(ids, pos, rng_m, sig, q, stamp, ccov_in), \
            count


@pytest.mark.parametrize("name", list(NODE_CONFIGS))
def test_uav_node_is_the_swarm_node_for_one_row(name):
    """UavNode (Neighbour objects, one row) against the same rows of one SwarmNodes: the same
    code, so every output is equal (to rounding), whatever order the messages come in."""
    config = NODE_CONFIGS[name]
    rng = np.random.default_rng(4)
    b = 40
    init_cov = np.repeat(np.diag([4.0, 4.0, 9.0])[None], b, axis=0)
    init = rng.uniform(0, 40, (b, 3))
    swarm = SwarmNodes(config, init, init_cov, id_space=100)
    nodes = [fr.UavNode(config, initial=fr.Prior(init[k], init_cov[k]), engine="batch")
             for k in range(b)]
    for t, (avail, fpos, fcov, low), cand, count in _scripted_world(rng, b):
        out = swarm.step(avail, fpos, fcov, low, cand, now=float(t))
        for k in range(b):
            order = rng.permutation(count[k])  # message order must not matter
            nbs = [fr.Neighbour(int(cand.ids[k, m]), cand.position[k, m], cand.range[k, m],
                                cand.sigma[k, m], cand.quality[k, m],
                                covariance=None if np.isnan(cand.covariance[k, m, 0, 0])
                                else cand.covariance[k, m], stamp=cand.stamp[k, m])
                   for m in order]
            fix = fr.Prior(fpos[k], fcov[k], bool(low[k])) if avail[k] else None
            ref = nodes[k].step(fix, nbs, now=float(t))
            assert out.mode[k] == MODE_CODES[ref.mode]
            assert [i for i in out.selected[k] if i >= 0] == list(ref.selected)
            assert [i for i in out.checked[k] if i >= 0] == list(ref.checked)
            assert {int(i) for i, f in zip(out.checked[k], out.checked_flagged[k],
                                           strict=True) if f} == set(ref.flagged)
            for i, w in zip(out.selected[k], out.weight[k], strict=True):
                if i >= 0:
                    assert w == pytest.approx(ref.weights[int(i)], rel=1e-12, abs=1e-15)
            assert out.n_used[k] == len(ref.state.used)
            np.testing.assert_allclose(out.position[k], ref.state.position, rtol=0, atol=1e-9)
            np.testing.assert_allclose(out.covariance[k], ref.state.covariance, rtol=1e-9,
                                       atol=1e-12)


@pytest.mark.parametrize("name", list(NODE_CONFIGS))
def test_engines_agree_in_the_swarm(name):
    """One SwarmNodes on the numpy engine and one on GTSAM, fed the same world for 12 epochs:
    the same selections, flags and modes, and converged solves within 1e-8 m of each other."""
    config = NODE_CONFIGS[name]
    rng = np.random.default_rng(7)
    b = 40
    init_cov = np.repeat(np.diag([4.0, 4.0, 9.0])[None], b, axis=0)
    init = rng.uniform(0, 40, (b, 3))
    numpy_nodes = SwarmNodes(config, init, init_cov, id_space=100, engine="batch")
    gtsam_nodes = SwarmNodes(config, init, init_cov, id_space=100, engine="gtsam")
    solved = 0
    for t, fix, cand, _ in _scripted_world(rng, b):
        a = numpy_nodes.step(*fix, cand, now=float(t))
        g = gtsam_nodes.step(*fix, cand, now=float(t))
        np.testing.assert_array_equal(a.mode, g.mode)
        np.testing.assert_array_equal(a.selected, g.selected)
        np.testing.assert_array_equal(a.checked_flagged, g.checked_flagged)
        np.testing.assert_array_equal(a.iterations, g.iterations)
        ok = a.converged & g.converged & (a.iterations > 0)
        solved += int(ok.sum())
        np.testing.assert_allclose(a.position[ok], g.position[ok], rtol=0, atol=1e-8)
        scale = np.abs(g.covariance[ok]).max(axis=(1, 2))[:, None, None]
        assert np.all(np.abs(a.covariance[ok] - g.covariance[ok]) <= 1e-8 * scale)
    assert solved > 100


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
    a = pd.concat([sim.run(s, seed, run_index=r, backend="gtsam") for r, seed in enumerate(seeds)],
                  ignore_index=True)
    b = sim.run_many_lockstep(s, seeds)
    first = a["epoch"] == 0
    np.testing.assert_allclose(b.loc[first, "refined_x"], a.loc[first, "refined_x"], atol=1e-9)
    num = [col for col in a.columns if a[col].dtype.kind == "f"]
    np.testing.assert_allclose(b[num].to_numpy(), a[num].to_numpy(), rtol=1e-4, atol=1e-6)
    ma = a.groupby("epoch")["refined_err"].mean()
    mb = b.groupby("epoch")["refined_err"].mean()
    np.testing.assert_allclose(mb, ma, atol=1e-5)
