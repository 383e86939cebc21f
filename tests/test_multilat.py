"""Closed-form multilateration: exact recovery, its covariance by a second path, refusals, and
the node's bootstrap from it when it has neither a fix nor a state."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fg_refine as fr

CORNERS = np.array([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0], [0.0, 20.0, 0.0], [0.0, 0.0, 20.0],
                    [20.0, 20.0, 20.0]])


def exact(truth, positions, sigma=0.5):
    return [fr.Neighbour(k, p, float(np.linalg.norm(p - truth)), sigma)
            for k, p in enumerate(positions)]


def test_exact_ranges_give_the_position_and_the_range_information_covariance():
    truth = np.array([7.0, 5.0, 3.0])
    pos, cov = fr.multilaterate(exact(truth, CORNERS))
    np.testing.assert_allclose(pos, truth, atol=1e-9)
    # second path: the Fisher information of the ranges at the truth, by hand
    u = (truth - CORNERS) / np.linalg.norm(truth - CORNERS, axis=1)[:, None]
    np.testing.assert_allclose(cov, np.linalg.inv(u.T @ u / 0.25), rtol=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_recovers_random_positions_in_general_position(seed):
    rng = np.random.default_rng(seed)
    truth = rng.uniform(-30, 30, 3)
    positions = truth + rng.normal(0, 15, (int(rng.integers(4, 9)), 3))
    found = fr.multilaterate(exact(truth, positions))
    if found is None:  # refused: the draw happened to be too flat
        centred = positions - positions.mean(axis=0)
        sv = np.linalg.svd(centred, compute_uv=False)
        assert sv[2] / sv[0] < fr.multilat.MIN_SPREAD_RATIO
        return
    np.testing.assert_allclose(found[0], truth, atol=1e-6 * (1 + np.abs(truth).max()))


def test_refuses_too_few_or_coplanar_neighbours():
    truth = np.array([5.0, 5.0, 5.0])
    assert fr.multilaterate(exact(truth, CORNERS[:3])) is None
    flat = np.array([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0], [0.0, 20.0, 0.0], [20.0, 20.0, 0.1]])
    assert fr.multilaterate(exact(truth, flat)) is None       # nearly coplanar: mirror ambiguity
    weightless = [nb.with_weight(0.0) for nb in exact(truth, CORNERS)]
    assert fr.multilaterate(weightless) is None
    with pytest.raises(fr.FgRefineError, match="min_spread_ratio"):
        fr.multilaterate(exact(truth, CORNERS), min_spread_ratio=0.0)


def test_node_without_fix_or_state_bootstraps_from_its_neighbours():
    truth = np.array([7.0, 5.0, 3.0])
    rng = np.random.default_rng(2)
    nbs = [fr.Neighbour(nb.id, nb.position, nb.range + rng.normal(0, 0.3), 0.3, 1.0)
           for nb in exact(truth, CORNERS)]
    node = fr.UavNode(fr.NodeConfig(refine=fr.RefineConfig()))
    step = node.step(None, nbs)
    assert step.mode == "multilateration" and step.prior.low_confidence
    assert np.linalg.norm(step.state.position - truth) < 1.0
    assert set(step.state.used) == set(range(5))
    # the next epoch without a fix is an ordinary loss from that state
    assert node.step(None, nbs).mode == "loss"
    with pytest.raises(fr.FgRefineError, match="fewer than four"):
        fr.UavNode().step(None, nbs[:3])
