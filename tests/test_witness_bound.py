"""The perfect-witness detection yardstick (analysis.witness_bound)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import sim
from analysis.witness_bound import _update, perfect_witness_detection
from tests.conftest import fg_cli


def test_the_scalar_update_is_the_kalman_update():
    # second path: K = P H^T (H P H^T + R)^-1, x + K (z - H x), (I - K H) P
    rng = np.random.default_rng(4)
    a = rng.normal(size=(3, 8, 8))
    p = a @ np.swapaxes(a, 1, 2) + np.eye(8)
    x = rng.normal(size=(3, 8))
    h = rng.normal(size=(2, 8))
    z, r = np.array([0.7, -1.2]), np.array([0.5, 2.0])
    rows = np.array([0, 2])
    want_x, want_p = x.copy(), p.copy()
    for k, row in enumerate(rows):
        hk = h[k][None]
        gain = p[row] @ hk.T / (hk @ p[row] @ hk.T + r[k])
        want_x[row] = x[row] + (gain * (z[k] - hk @ x[row])).ravel()
        want_p[row] = (np.eye(8) - gain @ hk) @ p[row]
    _update(x, p, h, z, r, rows)
    np.testing.assert_allclose(x, want_x, atol=1e-12)
    np.testing.assert_allclose(p, want_p, atol=1e-12)


def test_a_fast_drift_is_caught_at_once_and_honest_fixes_rarely():
    fast = sim.Scenario.paper().with_(adversary={"drift_mps": 20.0})
    [row] = perfect_witness_detection(fast, fractions=(0.3,), runs=10, seed=3,
                                      alphas=(1e-2,)).to_dict("records")
    assert row["victims"] == 30 and row["detected_pct"] == 100.0
    assert row["detection_delay_median_epochs"] == 0.0
    # honest fixes: about alpha (the walls and the speed limit are outside the filter's model)
    assert 0.2 <= row["bystander_over_limit_pct"] <= 4.0


def test_a_slow_drift_takes_longer_than_a_fast_one():
    slow = perfect_witness_detection(fractions=(0.3,), runs=10, seed=3, alphas=(1e-3,))
    fast = perfect_witness_detection(sim.Scenario.paper().with_(adversary={"drift_mps": 3.0}),
                                     fractions=(0.3,), runs=10, seed=3, alphas=(1e-3,))
    assert slow["detection_delay_median_epochs"].iloc[0] > \
        fast["detection_delay_median_epochs"].iloc[0]


@pytest.mark.parametrize("kwargs, match", [
    ({"attack": "gnss-denied"}, "attack must be one of"),
    ({"fractions": (0.0,)}, "fractions must be distinct"),
    ({"fractions": (0.3, 1.0)}, "fractions must be distinct"),
    ({"fractions": (0.3, 0.3)}, "fractions must be distinct"),
    ({"fractions": ()}, "fractions must be distinct"),
    ({"alphas": ()}, "alphas must be levels"),
    ({"alphas": (0.5, 1.0)}, "alphas must be levels"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(sim.ScenarioError, match=match):
        perfect_witness_detection(runs=2, **kwargs)


def test_the_cli_writes_the_library_table(tmp_path):
    res = fg_cli("witness-bound", "--fractions", "0.3", "--alphas", "1e-2,1e-3", "--runs", "6",
             "--seed", "4", "--out", str(tmp_path), "--quiet")
    assert res.returncode == 0, res.stderr
    got = pd.read_csv(tmp_path / "witness_bound.csv")
    want = perfect_witness_detection(fractions=(0.3,), runs=6, seed=4, alphas=(1e-2, 1e-3))
    pd.testing.assert_frame_equal(got, want, check_exact=False, rtol=1e-12)


@pytest.mark.parametrize("args, message", [
    (["--fractions", "0,0.2"], "fg-refine witness-bound: --fractions must be above 0"),
    (["--alphas", "0.5,2"], "argument --alphas: expected comma-separated levels in (0, 1)"),
    (["--attack", "gnss-denied"], "argument --attack: invalid choice: 'gnss-denied'"),
    (["--executor", "serial"], "unrecognized arguments: --executor serial"),
])
def test_the_cli_refuses_bad_input_in_one_line(tmp_path, args, message):
    res = fg_cli("witness-bound", *args, "--out", str(tmp_path))
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1 and message in res.stderr
    assert not (tmp_path / "witness_bound.csv").exists()
