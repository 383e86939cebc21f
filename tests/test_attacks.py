"""The attack suite: each model does what sim/adversary.py documents."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import sim


def messages(attack: str, epochs: int = 12, fraction: float = 0.3, seed: int = 8, **params):
    s = sim.Scenario.paper().with_(world={"epochs": epochs},
                                   adversary={"attack": attack, "fraction": fraction, **params})
    msgs: list = []
    rows = sim.run(s, seed, messages=msgs, backend="batch")
    m = pd.DataFrame(msgs)
    for c in "xyz":
        m[f"off_{c}"] = m[f"reported_{c}"] - m[f"truth_{c}"]
    return rows, m


def offsets(m):
    return m[["off_x", "off_y", "off_z"]].to_numpy()


def test_spoofing_and_covariance_lie_offsets():
    for attack in ("spoofing", "covariance-lie"):
        _, m = messages(attack)
        bad = m[m.malicious]
        assert np.all(np.abs(offsets(bad)) <= 20.0) and offsets(bad).std() > 8.0
        honest = m[~m.malicious]
        assert np.abs(honest["range_m"] - honest["true_range_m"]).max() < 6 * 0.9


def test_covariance_lie_claims_a_tiny_covariance():
    atk = sim.make_attack(sim.Adversary(attack="covariance-lie", claimed_sigma_m=0.05))
    pos, cov = atk.broadcast(0, np.zeros((4, 3)), np.ones(4, bool), np.random.default_rng(1))
    np.testing.assert_allclose(cov, np.broadcast_to(0.0025 * np.eye(3), (4, 3, 3)))
    assert np.abs(pos).max() <= 20.0


@pytest.mark.parametrize("attack, sign", [("range-enlarge", 1.0), ("range-reduce", -1.0)])
def test_range_attacks_bias_the_ranges_measured_to_the_attacker(attack, sign):
    _, m = messages(attack, range_bias_m=5.0)
    bad = m[m.malicious]
    err = bad["range_m"] - bad["true_range_m"]
    expected = np.maximum(bad["true_range_m"] + sign * 5.0, 0.0) - bad["true_range_m"]
    assert abs((err - expected).mean()) < 0.3  # ranging noise around the bias
    assert np.abs(offsets(bad)).mean() < 1.5    # the positions it reports look honest
    good = m[~m.malicious]
    assert abs((good["range_m"] - good["true_range_m"]).mean()) < 0.2


def test_colluders_share_one_constant_offset():
    _, m = messages("collusion", collusion_offset_m=15.0)
    off = offsets(m[m.malicious])
    np.testing.assert_allclose(off, np.broadcast_to(off[0], off.shape), atol=1e-9)
    assert np.linalg.norm(off[0]) == pytest.approx(15.0)


def test_drift_grows_slowly_and_linearly():
    _, m = messages("drift", drift_m_per_epoch=0.3)
    bad = m[m.malicious]
    size = np.linalg.norm(offsets(bad), axis=1)
    np.testing.assert_allclose(size, 0.3 * (bad["epoch"].to_numpy() + 1), rtol=1e-9)


def test_on_off_alternates():
    _, m = messages("on-off", epochs=20, on_epochs=5, off_epochs=5)
    bad = m[m.malicious]
    on = (bad["epoch"] % 10) < 5
    size = np.abs(offsets(bad))
    assert size[on.to_numpy()].mean() > 5.0
    assert size[~on.to_numpy()].mean() < 1.5


def test_spoofing_stream_is_unchanged_by_the_suite():
    # the published attack draws exactly one U(-20, 20) block of (N, 3) per epoch
    atk = sim.make_attack(sim.Adversary())
    rng = np.random.default_rng(5)
    pos, cov = atk.broadcast(3, np.zeros((10, 3)), np.ones(10, bool), rng)
    np.testing.assert_array_equal(pos, np.random.default_rng(5).uniform(-20, 20, (10, 3)))
    assert cov is None


def test_cli_attack_option(tmp_path):
    import subprocess
    import sys
    res = subprocess.run([sys.executable, "-m", "analysis", "malicious", "--runs", "2",
                          "--fractions", "0.4", "--attack", "drift", "--out", str(tmp_path),
                          "--quiet"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert len(pd.read_csv(tmp_path / "malicious_sweep.csv")) == 2
    res = subprocess.run([sys.executable, "-m", "analysis", "malicious", "--attack", "jam",
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "invalid choice: 'jam'" in res.stderr


def _own_fix_rows(attack, fraction=0.3, **adversary):
    s = sim.Scenario.paper().with_(adversary={"attack": attack, "fraction": fraction,
                                              **adversary},
                                   fixes={"loss_probability": 0.0})
    rows = sim.run(s, 4)
    offset = np.stack([rows.local_x - rows.truth_x, rows.local_y - rows.truth_y,
                       rows.local_z - rows.truth_z], axis=1)
    return rows, offset


def test_own_fix_attacks_move_or_jam_the_victims_fixes():
    """The published scenario with 30 % victims (3 of 10): nobody is malicious; from its onset
    an attack moves (or removes) exactly the victims' fixes, by what it says."""
    from sim.adversary import DRIFT_ONSET_EPOCH, JUMP_ONSET_EPOCH

    clean, clean_off = _own_fix_rows("spoofing", 0.0)
    for attack, onset in (("gnss-drift", DRIFT_ONSET_EPOCH), ("gnss-jump", JUMP_ONSET_EPOCH),
                          ("gnss-regional", DRIFT_ONSET_EPOCH)):
        rows, off = _own_fix_rows(attack, drift_mps=2.0, jump_m=30.0)
        assert rows.honest.all()
        hit = rows.own_fix_attacked.to_numpy()
        victims = set(rows.uav[hit])
        assert len(victims) == 3 and not hit[rows.epoch < onset].any()
        extra = off - clean_off                           # the spoofed part of each fix
        moved = np.linalg.norm(extra, axis=1)
        assert moved[~hit].max() < 1e-9                   # nothing else changed
        assert np.abs(extra[hit, 2]).max() < 1e-9         # horizontal only
        if attack == "gnss-jump":
            np.testing.assert_allclose(moved[hit], 30.0)
        else:                                            # 2 m/s x (epochs since onset + 1)
            np.testing.assert_allclose(moved[hit], 2.0 * (rows.epoch[hit] - onset + 1))
        if attack == "gnss-regional":                     # one shared direction
            last = rows.epoch == rows.epoch.max()
            dirs = extra[hit & last] / moved[hit & last][:, None]
            np.testing.assert_allclose(dirs, np.repeat(dirs[:1], len(dirs), axis=0))
    rows, _ = _own_fix_rows("gnss-denied", 0.5)
    hit = rows.own_fix_attacked.to_numpy()
    assert hit.any() and not rows.fix_available[hit].any()
    assert rows.fix_available[~hit].all()
    assert (rows.refined_err[hit].notna()).all()          # the node carries on without a fix


@pytest.mark.parametrize("attack", ["spoofing", "covariance-lie", "range-enlarge"])
def test_draws_made_at_the_start_give_the_epoch_by_epoch_broadcasts(attack):
    # second path: broadcast() each epoch from a generator of the same seed
    config = sim.Scenario.paper().with_(adversary={"attack": attack}).adversary
    made, stepped = sim.make_attack(config), sim.make_attack(config)
    assert made.predraws
    truth = np.random.default_rng(1).uniform(0, 50, (4, 10, 3))  # 4 epochs x 10 UAVs
    noise = made.noise(np.random.default_rng(9), 4, 10)
    all_pos, all_cov = made.drawn(truth, noise)
    rng = np.random.default_rng(9)
    for t in range(4):
        pos, cov = stepped.broadcast(t, truth[t], np.ones(10, dtype=bool), rng)
        assert (pos == all_pos[t]).all()
        assert (cov is None) == (all_cov is None)
        if cov is not None:
            assert (cov == all_cov[t]).all()


@pytest.mark.parametrize("preset", ["paper", "default", "joint", "centralized"])
def test_unheard_liars_are_neither_heard_nor_ranged_and_their_lies_change_nothing(preset):
    # [adversary] unheard, the yardstick of compare's attack_*_unheard rows: a second path to
    # "as if the liars were not there" is that what they would say cannot matter (lies 20 m or
    # 10 km off give the same bits), while the same lies heard do matter
    def run(box, unheard):
        sc = sim.Scenario.paper().with_(refine={"preset": preset}, world={"epochs": 6},
                                        adversary={"fraction": 0.5, "unheard": unheard,
                                                   "spoof_box_m": box})
        return sim.run_many_arrays(sc, [3, 4], columns=("refined_err", "n_neighbours",
                                                        "n_selected_malicious", "honest"),
                                   cramer_rao=False)

    near, far = run(20.0, True), run(1e4, True)
    np.testing.assert_array_equal(near["refined_err"], far["refined_err"])
    assert np.nansum(near["n_selected_malicious"]) == 0
    heard = run(20.0, False)
    assert not np.array_equal(heard["refined_err"], near["refined_err"], equal_nan=True)
    # nobody counts a liar among the UAVs heard
    assert (near["n_neighbours"] <= heard["n_neighbours"]).all()
    assert (near["n_neighbours"] < heard["n_neighbours"]).any()
    with pytest.raises(sim.ScenarioError, match="adversary.unheard"):
        sim.Scenario.paper().with_(adversary={"unheard": 1})
