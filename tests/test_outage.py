"""The outage smoother (fg_refine.outage): GTSAM against numpy, against Algorithm 1 where the two
must coincide, by hand in the linear case, and inside the node."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fg_refine as fr
import sim
from fg_refine.outage import OutageEpoch, smooth, smooth_batch

CONFIGS = {"default": fr.RefineConfig(), "huber": fr.RefineConfig(kernel="huber"),
           "cauchy": fr.RefineConfig(kernel="cauchy", prior_jitter_m2=1e-6)}


def _window(rng, length, width, speed=1.5, velocity=False):
    """A random walk truth, an anchor near its start, ``width`` neighbours per epoch (some of
    weight 0, i.e. padding) ranging to it."""
    truth = 25.0 + np.cumsum(rng.normal(0, speed, (length + 1, 3)), axis=0)
    anchor = fr.RefinedState(truth[0] + rng.normal(0, 2, 3), np.diag([4.0, 4.0, 9.0]))
    epochs = []
    for k in range(1, length + 1):
        nbs = []
        for j in range(width):
            p = truth[k] + rng.normal(0, 10, 3)
            d = abs(np.linalg.norm(truth[k] - p) + rng.normal(0, 0.5))
            nbs.append(fr.Neighbour(j, p, d, 0.5 + 0.02 * d, float(rng.choice([0.0, 0.4, 1.0]))))
        inc = truth[k] - truth[k - 1] + rng.normal(0, 0.3, 3) if velocity else np.zeros(3)
        cov = (0.3**2 if velocity else (2 * speed) ** 2) * np.eye(3)
        epochs.append(OutageEpoch(inc, cov, tuple(nb for nb in nbs if nb.weight > 0)))
    return anchor, epochs, truth, width


def _as_arrays(anchor, epochs, width):
    """smooth_batch's arrays of one window (padding to ``width`` with weight 0)."""
    n = len(epochs)
    pos, rng_m, sig, w = np.zeros((n, width, 3)), np.zeros((n, width)), np.ones((n, width)), \
        np.zeros((n, width))
    for k, ep in enumerate(epochs):
        for j, nb in enumerate(ep.neighbours):
            pos[k, j], rng_m[k, j], sig[k, j], w[k, j] = nb.position, nb.range, nb.range_sigma, \
                nb.weight
    inc = np.stack([ep.increment for ep in epochs])
    inc_cov = np.stack([ep.increment_covariance for ep in epochs])
    return (anchor.position[None], anchor.covariance[None], inc[None], inc_cov[None], pos[None],
            rng_m[None], sig[None], w[None])


@pytest.mark.parametrize("name", list(CONFIGS))
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), length=st.integers(1, 6), velocity=st.booleans())
def test_numpy_windows_equal_the_gtsam_graph(name, seed, length, velocity):
    config = CONFIGS[name]
    rng = np.random.default_rng(seed)
    anchor, epochs, _, width = _window(rng, length, 3, velocity=velocity)
    start = [anchor.position] * (length + 1)
    g = smooth(anchor, epochs, start, config)
    pos, cov, its, conv = smooth_batch(*_as_arrays(anchor, epochs, width),
                                       np.array(start)[None], config)
    assert its[0] == g.iterations and conv[0] == g.converged
    np.testing.assert_allclose(pos[0], g.position, atol=1e-9)
    np.testing.assert_allclose(cov[0], g.covariance, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_one_epoch_window_is_algorithm_1_on_the_carried_prior(name):
    """Marginalising x_s out of prior + random walk is exact: N(a + delta, A + Q)."""
    config = CONFIGS[name]
    rng = np.random.default_rng(7)
    for velocity in (False, True):
        anchor, epochs, _, _ = _window(rng, 1, 4, velocity=velocity)
        ep = epochs[0]
        s = smooth(anchor, epochs, [anchor.position, anchor.position + ep.increment], config)
        prior = fr.Prior(anchor.position + ep.increment,
                         anchor.covariance + ep.increment_covariance)
        r = fr.refine_uav(prior, list(ep.neighbours), config)
        np.testing.assert_allclose(s.position, r.position, atol=1e-8)
        # both stop within step_tolerance_m of the optimum, where a kernel's weights differ
        np.testing.assert_allclose(s.covariance, r.covariance, rtol=1e-7, atol=1e-6)


def test_without_ranges_the_window_is_the_summed_random_walk():
    """By hand: no ranges leave x_t = a + sum delta_k with A + sum Q_k."""
    a = np.array([1.0, 2.0, 3.0])
    anchor = fr.RefinedState(a, np.diag([1.0, 2.0, 3.0]))
    epochs = [OutageEpoch(np.array([0.5, 0.0, -1.0]), 4.0 * np.eye(3), ()),
              OutageEpoch(np.array([0.5, 1.0, 0.0]), np.diag([1.0, 2.0, 0.5]), ())]
    s = smooth(anchor, epochs, [a, a, a], fr.RefineConfig())
    np.testing.assert_allclose(s.position, [2.0, 3.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(s.covariance, np.diag([6.0, 8.0, 7.5]), atol=1e-12)
    pos, cov, _, _ = smooth_batch(a[None], anchor.covariance[None],
                                  np.stack([e.increment for e in epochs])[None],
                                  np.stack([e.increment_covariance for e in epochs])[None],
                                  np.zeros((1, 2, 0, 3)), np.zeros((1, 2, 0)),
                                  np.ones((1, 2, 0)), np.zeros((1, 2, 0)),
                                  np.stack([a, a, a])[None], fr.RefineConfig())
    np.testing.assert_allclose(pos[0], [2.0, 3.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(cov[0], np.diag([6.0, 8.0, 7.5]), atol=1e-12)


def test_later_ranges_pull_the_whole_window_and_shrink_the_last_covariance():
    rng = np.random.default_rng(3)
    anchor, epochs, truth, _ = _window(rng, 6, 3)
    config = fr.RefineConfig()
    full = smooth(anchor, epochs, [anchor.position] * 7, config)
    blind = smooth(anchor, [OutageEpoch(ep.increment, ep.increment_covariance, ())
                            for ep in epochs], [anchor.position] * 7, config)
    assert np.trace(full.covariance) < np.trace(blind.covariance)
    assert np.linalg.norm(full.position - truth[-1]) < np.linalg.norm(blind.position - truth[-1])


def test_the_node_solves_the_last_window_epochs_from_its_own_earlier_state():
    """outage_window = 2 over four missing fixes: epoch 3's state is the window of epochs 2..3
    anchored at the node's own state of epoch 1 (rebuilt here from the node's outputs)."""
    refine = fr.RefineConfig(neighbour_uncertainty="exact")
    config = fr.NodeConfig(outage_window=2, outage_speed_mps=3.0, refine=refine,
                           motion_model="random_walk",
                           trust=fr.TrustConfig(enabled=False, weight_rule="quality_score"))
    rng = np.random.default_rng(11)
    initial = fr.Prior([20.0, 20.0, 20.0], np.diag([4.0, 4.0, 9.0]))
    node = fr.UavNode(config, initial=initial)
    truth = np.array([21.0, 19.0, 22.0])
    states, epochs = [], []
    for t in range(4):
        truth = truth + rng.normal(0, 1.0, 3)
        nbs = []
        for j in range(3):
            p = truth + rng.normal(0, 10, 3)
            nbs.append(fr.Neighbour(j, p, float(np.linalg.norm(p - truth)), 0.6,
                                    float(rng.uniform(0.3, 1.0)), stamp=t - 1.0))
        step = node.step(None, nbs, now=float(t))
        assert step.mode == "loss"
        states.append(step.state)
        epochs.append(OutageEpoch(np.zeros(3), 9.0 * np.eye(3), tuple(nbs)))
    expect = smooth(states[1], epochs[2:], [states[1].position, states[2].position,
                                           states[2].position], refine)
    np.testing.assert_allclose(states[3].position, expect.position, atol=1e-12)
    np.testing.assert_allclose(states[3].covariance, expect.covariance, atol=1e-12)
    # a longer window (anchored earlier) is a different estimate: the window did slide
    longer = smooth(states[0], epochs[1:], [states[0].position, states[1].position,
                                           states[2].position, states[2].position], refine)
    assert np.abs(longer.position - expect.position).max() > 1e-7
    # a fix ends the outage: the next epoch is Algorithm 1 again
    fix = fr.Prior(truth, np.eye(3))
    assert node.step(fix, [], now=4.0).mode == "fix"


def test_config_refuses_what_the_smoother_cannot_run():
    with pytest.raises(fr.FgRefineError, match="outage_window"):
        fr.NodeConfig(outage_window=3, motion_model="constant_velocity")
    with pytest.raises(fr.FgRefineError, match="outage_window"):
        fr.NodeConfig(outage_window=3, refine=fr.RefineConfig(fusion="covariance_intersection"))
    with pytest.raises(fr.FgRefineError, match="outage_window"):
        fr.NodeConfig(outage_window=-1)
    with pytest.raises(fr.FgRefineError, match="outage_speed_mps"):
        fr.NodeConfig(outage_speed_mps=0.0)
    with pytest.raises(fr.FgRefineError, match="weight_rule"):
        fr.TrustConfig(weight_rule="linear")
    with pytest.raises(fr.FgRefineError, match="outage_window"):
        sim.Scenario.from_dict({"refine": {"outage_window": True}})
    with pytest.raises(fr.FgRefineError, match="trust_weight_rule"):
        sim.Scenario.from_dict({"refine": {"trust_weight_rule": "soft"}})
    with pytest.raises(fr.FgRefineError, match="one epoch"):
        smooth(fr.RefinedState([0.0, 0, 0], np.eye(3)), [], [np.zeros(3)], fr.RefineConfig())
    with pytest.raises(fr.FgRefineError, match="marginal"):
        smooth(fr.RefinedState([0.0, 0, 0], np.eye(3)), [], [], fr.RefineConfig.paper())


def test_gate_weights_are_one_unless_flagged():
    tracker = fr.TrustTracker(fr.TrustConfig(weight_rule="gate"))
    good = fr.Neighbour(1, [10.0, 0.0, 0.0], 10.0, 0.5, 0.3)
    bad = fr.Neighbour(2, [0.0, 10.0, 0.0], 30.0, 0.5, 0.8)
    for _ in range(5):
        up = tracker.update([0.0, 0.0, 0.0], [good, bad])
    assert up.weights[1] == 1.0 and 2 in up.flagged and up.weights[2] == 0.0
    off = fr.TrustTracker(fr.TrustConfig(enabled=False, weight_rule="gate"))
    assert off.update([0.0, 0.0, 0.0], [good, bad]).weights == {1: 1.0, 2: 1.0}


def test_scenario_keys_reach_the_node_and_backends_agree():
    s = sim.Scenario.from_dict({"refine": {"preset": "default", "outage_window": 3,
                                           "motion_model": "random_walk",
                                           "outage_speed_mps": 3.5,
                                           "trust_weight_rule": "gate"},
                                "fixes": {"cohort_size": 3, "cohort_epochs": 6,
                                          "cold_epochs": 0}})
    config = sim.node_config(s)
    assert (config.outage_window, config.outage_speed_mps, config.trust.weight_rule) == \
        (3, 3.5, "gate")
    a = sim.run_many_arrays(s, [5, 6], backend="gtsam")
    b = sim.run_many_arrays(s, [5, 6], backend="batch")
    np.testing.assert_allclose(b["refined_x"], a["refined_x"], atol=1e-6)
    np.testing.assert_allclose(b["refined_trace_m2"], a["refined_trace_m2"], rtol=1e-6)
    # the smoother changed the cohort's estimates against the filter
    f = sim.run_many_arrays(s.with_(refine={"outage_window": 0}), [5, 6], backend="batch")
    cohort = b["cohort"].astype(bool)
    assert not np.allclose(b["refined_x"][cohort], f["refined_x"][cohort])
