"""fg_refine.planar: odometry composed by hand, a toy robot whose range errors are learned, and
the node's input errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

import fg_refine as fr
from fg_refine.planar import compose_odometry


def test_odometry_composes_in_the_body_frame_by_hand():
    # a quarter turn in one increment: half the turn, 1 m, the other half
    np.testing.assert_allclose(compose_odometry(np.array([[1.0, math.pi / 2]])),
                               [math.cos(math.pi / 4), math.sin(math.pi / 4), math.pi / 2])
    # straight 2 m, turn left in place, 1 m: (2, 1) facing +y
    inc = np.array([[2.0, 0.0], [0.0, math.pi / 2], [1.0, 0.0]])
    np.testing.assert_allclose(compose_odometry(inc), [2.0, 1.0, math.pi / 2], atol=1e-12)


def _drive(node, offsets, scales, beacons, steps=300, noise=0.0, seed=0):
    """A robot on a circle of radius 10 m at 1 m/s, odometry exact, one range per step
    (r = (1 + s) d + o + noise), beacons in turn. Returns the position errors."""
    rng = np.random.default_rng(seed)
    ids = list(beacons)
    errors = []
    for k in range(1, steps + 1):
        node.odometry(1.0, 0.1)                 # 1 m, then 0.1 rad: a circle of radius 10 m
        th = 0.1 * k
        truth = np.array([10.0 * math.sin(th), 10.0 - 10.0 * math.cos(th)])
        # (x, y) of the pose after k increments of (1 m, 0.1 rad), midpoint heading
        x, y, h = 0.0, 0.0, 0.0
        for _ in range(k):
            h += 0.05
            x, y = x + math.cos(h), y + math.sin(h)
            h += 0.05
        truth = np.array([x, y])
        b = ids[k % len(ids)]
        d = float(np.hypot(*(truth - beacons[b])))
        est = node.range(float(k), b, (1 + scales[b]) * d + offsets[b] + noise * rng.normal())
        errors.append(float(np.hypot(*(est.position - truth))))
    return np.array(errors)


def test_a_toy_robot_learns_its_beacons_range_offsets_and_scales():
    beacons = {1: np.array([30.0, 0.0]), 2: np.array([-20.0, 25.0]), 3: np.array([5.0, 40.0])}
    offsets, scales = {1: 1.5, 2: -0.8, 3: 0.4}, {1: 0.03, 2: -0.02, 3: 0.0}
    node = fr.PlanarNode(beacons, [0.0, 0.0, 0.0], 0.0)
    errors = _drive(node, offsets, scales, beacons, noise=0.05)
    calib = node.calibration()
    for b in beacons:
        assert calib[b][0] == pytest.approx(offsets[b], abs=0.15)
        assert calib[b][1] == pytest.approx(scales[b], abs=0.006)
    assert errors[-50:].max() < 0.1
    est = node.estimate()
    np.testing.assert_allclose(est.covariance, est.covariance.T)
    assert np.linalg.eigvalsh(est.covariance)[0] > 0.0
    # the noise in use is learned from the residuals, never below the radios' spec
    assert node.range_sigma_m == pytest.approx(node.config.uwb.range_sigma_m)


def test_planar_node_refuses_bad_input():
    node = fr.PlanarNode({1: (5.0, 0.0)}, [0.0, 0.0, 0.0], 10.0)
    with pytest.raises(fr.FgRefineError, match="distance_m must be finite"):
        node.odometry(float("nan"), 0.0)
    with pytest.raises(fr.FgRefineError, match="distance_m must be >= 0"):
        node.odometry(-1.0, 0.0)
    with pytest.raises(fr.FgRefineError, match="heading_change_rad"):
        node.odometry(1.0, 7.0)
    node.range(11.0, 1, 5.0)
    with pytest.raises(fr.FgRefineError, match="time must not run backwards"):
        node.range(10.5, 1, 5.0)
    with pytest.raises(fr.FgRefineError, match="beacon 9 is not one of"):
        node.range(12.0, 9, 5.0)
    with pytest.raises(fr.FgRefineError, match="range_m must be >= 0"):
        node.range(12.0, 1, -1.0)
    with pytest.raises(fr.FgRefineError, match="pose must be"):
        fr.PlanarNode({1: (5.0, 0.0)}, [0.0, 0.0], 0.0)
    with pytest.raises(fr.FgRefineError, match="UwbSpec.range_sigma_m must be > 0"):
        fr.planar.UwbSpec(range_sigma_m=0.0)
    with pytest.raises(fr.FgRefineError, match="PlanarConfig.uwb must be a UwbSpec"):
        fr.PlanarConfig(uwb=0.3)
