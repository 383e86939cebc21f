"""Run-level invariants of the simulator."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

import fg_refine as fr
import sim

SEED = 12345


@pytest.fixture(scope="module")
def paper_run():
    messages: list = []
    rows = sim.run(sim.Scenario.paper(), SEED, messages=messages)
    return rows, pd.DataFrame(messages)


def test_one_row_per_epoch_and_uav_with_the_columns(paper_run):
    rows, _ = paper_run
    assert list(rows.columns) == list(sim.COLUMNS)
    assert len(rows) == 30 * 10
    assert (rows.groupby("epoch")["uav"].apply(list) == [list(range(10))] * 30).all()


def test_truth_stays_in_the_box(paper_run):
    rows, _ = paper_run
    truth = rows[["truth_x", "truth_y", "truth_z"]].to_numpy()
    assert truth.min() >= 0.0 and truth.max() <= 50.0


def test_reflect_mirrors_and_flips():
    p = np.array([[-1.0, 51.0, 25.0]])
    v = np.array([[-2.0, 3.0, 1.0]])
    sim.world.reflect(p, v, 50.0)
    np.testing.assert_allclose(p, [[1.0, 49.0, 25.0]])
    np.testing.assert_allclose(v, [[2.0, -3.0, 1.0]])


def test_fixes_missing_exactly_when_scheduled():
    s = sim.Scenario.paper().with_(fixes={"loss_probability": 0.3, "cohort_size": 3})
    rows = sim.run(s, SEED)
    # cold window: nobody loses a fix except the cohort
    cold = rows[rows["epoch"] < 10]
    assert (cold["fix_available"] == ~cold["cohort"]).all()
    # the cohort has fixes again from epoch 10; losses happen only from epoch 10
    late = rows[rows["epoch"] >= 10]
    assert 0.2 < 1 - late["fix_available"].mean() < 0.4
    assert rows["cohort"].groupby(rows["uav"]).first().sum() == 3
    # no fix means no local coordinates, and the baseline holds the last fix
    missing = rows[~rows["fix_available"]]
    assert missing["local_x"].isna().all() and missing["baseline_x"].notna().all()
    s0 = sim.Scenario.paper().with_(fixes={"loss_probability": 0.0})
    assert sim.run(s0, SEED)["fix_available"].all()


def test_baseline_holds_latest_fix():
    s = sim.Scenario.paper().with_(fixes={"cohort_size": 2, "loss_probability": 0.2})
    rows = sim.run(s, 7)
    for _, g in rows.groupby("uav"):
        g = g.sort_values("epoch")
        held = g["local_x"].ffill()
        has = held.notna()
        np.testing.assert_array_equal(g["baseline_x"][has], held[has])


def test_malicious_broadcasts_differ_from_truth(paper_run):
    rows, msgs = paper_run
    bad = msgs[msgs["malicious"]]
    good = msgs[~msgs["malicious"]]
    assert len(bad) > 0 and len(good) > 0
    off = bad[["reported_x", "reported_y", "reported_z"]].to_numpy() - \
        bad[["truth_x", "truth_y", "truth_z"]].to_numpy()
    assert np.all(np.abs(off) <= 20.0) and np.all(np.linalg.norm(off, axis=1) > 0.5)
    assert rows.loc[rows["epoch"] == 0, "honest"].sum() == 8  # round(0.2 * 10) malicious
    malicious_ids = set(rows.loc[~rows["honest"], "uav"])
    assert set(bad["neighbour"]) <= malicious_ids


def test_ranges_follow_the_model(paper_run):
    _, msgs = paper_run
    assert (msgs["true_range_m"] <= 20.0).all()
    np.testing.assert_allclose(msgs["range_sigma_m"], 0.5 + 0.02 * msgs["true_range_m"])
    z = (msgs["range_m"] - msgs["true_range_m"]) / msgs["range_sigma_m"]
    assert abs(z.mean()) < 0.2 and 0.8 < z.std() < 1.2
    np.testing.assert_allclose(msgs["quality"], 1 - msgs["true_range_m"] / 20.0)


def test_same_seed_same_table_and_other_seed_another(paper_run):
    rows, _ = paper_run
    pd.testing.assert_frame_equal(rows, sim.run(sim.Scenario.paper(), SEED))
    other = sim.run(sim.Scenario.paper(), SEED + 1)
    assert not np.allclose(other["truth_x"], rows["truth_x"])


@pytest.mark.parametrize("change", [{"refine": {"trust": False}},
                                    {"refine": {"preset": "default"}}])
def test_paired_arms_share_truth_fixes_and_ranges(paper_run, change):
    rows, msgs = paper_run
    other_msgs: list = []
    other = sim.run(sim.Scenario.paper().with_(**change), SEED, messages=other_msgs)
    other_msgs = pd.DataFrame(other_msgs)
    shared = ["truth_x", "truth_y", "truth_z", "local_x", "local_y", "local_z", "fix_available",
              "honest", "baseline_x"]
    pd.testing.assert_frame_equal(rows[shared], other[shared])
    key = ["epoch", "uav", "neighbour"]
    both = msgs.merge(other_msgs, on=key, suffixes=("", "_b"))
    assert len(both) == len(msgs) == len(other_msgs)
    np.testing.assert_array_equal(both["range_m"], both["range_m_b"])
    assert not np.allclose(rows["refined_err"].fillna(0), other["refined_err"].fillna(0))


def test_node_config_follows_preset_trust_and_links():
    s = sim.Scenario.paper().with_(links={"max_neighbours": 4}, refine={"trust": False})
    cfg = sim.node_config(s)
    assert cfg.max_neighbours == 4 and not cfg.trust.enabled
    assert cfg.refine == fr.RefineConfig.paper()
    assert sim.node_config(s.with_(refine={"preset": "default"})).refine == fr.NodeConfig().refine


def test_rssi_link_model_runs_and_drops_weak_links():
    s = sim.Scenario.paper().with_(links={"model": "rssi", "sensitivity_dbm": -60.0})
    messages: list = []
    rows = sim.run(s, 3, messages=messages)
    msgs = pd.DataFrame(messages)
    assert len(msgs) > 0 and ((msgs["quality"] > 0) & (msgs["quality"] <= 1)).all()
    # at -60 dBm sensitivity, links past ~10 m rarely arrive: fewer messages than linear model
    linear: list = []
    sim.run(sim.Scenario.paper(), 3, messages=linear)
    assert len(msgs) < 0.8 * len(linear)
    assert rows["refined_err"].notna().sum() == rows["honest"].sum()


def test_bad_run_arguments():
    with pytest.raises(fr.FgRefineError, match="seed must be a non-negative integer"):
        sim.run(sim.Scenario.paper(), -1)
    with pytest.raises(fr.FgRefineError, match="scenario must be a sim.Scenario"):
        sim.run({"world": {}}, 1)


def test_nees_and_crlb_columns_behave():
    """NEES is non-negative, the bound is finite where the problem is observable and infinite
    where it is not, and neighbour uncertainty never tightens it."""
    s = sim.Scenario.paper().with_(adversary={"fraction": 0.0}, world={"epochs": 12})
    rows = sim.run(s, 21, backend="gtsam")
    h = rows[rows["honest"]]
    assert (h["refined_nees"] >= 0).all()
    assert (h["n_selected"] <= 6).all() and (h["n_selected_malicious"] == 0).all()
    with_fix = h[h["fix_available"] & (h["n_selected"] > 0)]
    assert np.isfinite(with_fix["crlb_trace_m2"]).all()
    # without a fix and with fewer than 3 neighbours the bound is infinite (unobservable)
    blind = h[~h["fix_available"] & (h["n_selected"] < 3)]
    assert np.isinf(blind["crlb_trace_m2"]).all()
    assert (h["crlb_nbunc_trace_m2"] >= h["crlb_trace_m2"] - 1e-9).all()


def test_crlb_of_a_single_uav_by_hand():
    from sim.run import _crlb
    truth = np.array([[0.0, 0.0, 0.0]])
    fix_cov = np.diag([4.0, 4.0, 9.0])[None]
    nb = np.array([[[10.0, 0.0, 0.0], [0.0, 10.0, 0.0]]])
    nb_cov = np.repeat(np.diag([1.0, 1.0, 1.0])[None, None], 2, axis=1)
    exact, unc = _crlb(truth, np.array([True]), fix_cov, np.array([[True, True]]), nb, nb_cov,
                       sim.Scenario.paper())
    var = (0.5 + 0.02 * 10.0) ** 2  # sigma_d at 10 m
    expected = 1 / (1 / 4 + 1 / var) * 2 + 9.0
    assert exact[0] == pytest.approx(expected)
    expected_unc = 1 / (1 / 4 + 1 / (var + 1.0)) * 2 + 9.0
    assert unc[0] == pytest.approx(expected_unc)


def test_skipping_the_bounds_changes_nothing_else(paper_run):
    rows, _ = paper_run
    quick = sim.run(sim.Scenario.paper(), SEED, cramer_rao=False)
    bound_cols = ["crlb_trace_m2", "crlb_nbunc_trace_m2", "pcrlb_trace_m2"]
    assert quick[bound_cols].isna().all().all()
    pd.testing.assert_frame_equal(quick.drop(columns=bound_cols), rows.drop(columns=bound_cols))


def test_velocity_sensor_is_its_own_stream_and_both_backends_use_it():
    base = sim.Scenario.paper().with_(fixes={"cold_epochs": 0}, refine={"preset": "default"})
    sensed = base.with_(fixes={"velocity_sigma_mps": 0.1})
    a = sim.run(base, 5, backend="batch")
    b = sim.run(sensed, 5, backend="batch")
    same = ["truth_x", "truth_y", "truth_z", "local_x", "local_err", "fix_available", "honest"]
    pd.testing.assert_frame_equal(a[same], b[same])          # no other draw moved
    assert not np.allclose(a.refined_err, b.refined_err)
    assert b.refined_err.mean() < a.refined_err.mean()       # the sensor helps
    g = sim.run(sensed, 5, backend="gtsam")
    np.testing.assert_allclose(g.refined_err, b.refined_err, atol=1e-6)
    with pytest.raises(sim.ScenarioError, match="velocity_sigma_mps"):
        sim.Fixes(velocity_sigma_mps=-1.0)


@pytest.mark.parametrize("n", [1000, 2500])
def test_kd_tree_discovery_equals_brute_force(n):
    """Above DENSE_DISCOVERY_MAX UAVs the links come from a k-d tree: the same ordered pairs, in
    the same (i, j) order, as every pairwise distance checked by hand (numpy, all N^2)."""
    from sim.world import DENSE_DISCOVERY_MAX, links_within

    assert n > DENSE_DISCOVERY_MAX
    rng = np.random.default_rng(n)
    box = 50.0 * (n / 10) ** (1 / 3)  # the published density
    pos = rng.uniform(0, box, (n, 3))
    pos[1] = pos[0] + [20.0, 0.0, 0.0]  # a pair exactly at the 20 m radius is in range
    i, j = links_within(pos, 20.0)
    d2 = ((pos[:, None, :] - pos[None, :, :]) ** 2).sum(axis=2)
    want_i, want_j = np.nonzero((d2 <= 400.0) & ~np.eye(n, dtype=bool))
    np.testing.assert_array_equal(i, want_i)
    np.testing.assert_array_equal(j, want_j)
    assert {(0, 1), (1, 0)} <= set(zip(i.tolist(), j.tolist(), strict=True))
    assert i.size > 2 * n  # about 2.3 neighbours each at this density: not an empty test


def test_gauss_markov_has_the_stated_statistics():
    from sim.world import gauss_markov

    rng = np.random.default_rng(3)
    phi = math.exp(-1.0 / 30.0)
    z = gauss_markov(rng.normal(size=(60, 4000)), phi, restart=20)
    np.testing.assert_allclose(z.var(axis=1), 1.0, atol=0.08)          # stationary N(0, 1)
    for lag in (1, 5, 15):                                             # corr = phi^k
        a, b = z[21:60 - lag], z[21 + lag:]
        assert np.mean(a * b) == pytest.approx(phi**lag, abs=0.03)
    assert abs(np.mean(z[19] * z[20])) < 0.05                          # a fresh process
    np.testing.assert_array_equal(gauss_markov(z[:3], 0.0), z[:3])     # phi 0: white


def _link_errors(ranging: dict, epochs: int = 12):
    s = sim.Scenario.paper().with_(world={"epochs": epochs, "n_uavs": 40},
                                   adversary={"fraction": 0.0},
                                   ranging={"sigma0_m": 1e-6, "slope": 0.0, **ranging})
    messages: list = []
    sim.run(s, 5, messages=messages)
    m = pd.DataFrame(messages)
    return m.assign(excess=m.range_m - m.true_range_m,
                    rel=m.range_m / m.true_range_m - 1.0)


def test_range_errors_per_link_are_constant_and_have_their_sigma():
    bias = _link_errors({"bias_sigma_m": 0.3})
    per_link = bias.groupby(["uav", "neighbour"]).excess
    assert per_link.std().fillna(0).max() < 1e-5        # one offset per link, every epoch
    offsets = per_link.mean()
    assert len(offsets) > 30 and offsets.std() == pytest.approx(0.3, rel=0.35)
    both = offsets.unstack()                            # i -> j and j -> i differ
    assert (both - both.T).abs().stack().max() > 0.01
    scale = _link_errors({"scale_sigma": 0.02})
    per_link = scale.groupby(["uav", "neighbour"]).rel
    assert per_link.std().fillna(0).max() < 1e-5
    assert per_link.mean().std() == pytest.approx(0.02, rel=0.35)


def test_nlos_excess_has_its_probability_and_mean():
    m = _link_errors({"nlos_probability": 0.2, "nlos_mean_m": 2.0}, epochs=30)
    hit = m.excess > 1e-4
    assert hit.mean() == pytest.approx(0.2, abs=0.03)
    assert m.excess[hit].mean() == pytest.approx(2.0, rel=0.15)
    with pytest.raises(sim.ScenarioError, match="nlos_mean_m"):
        sim.Ranging(nlos_probability=0.1)
    with pytest.raises(sim.ScenarioError, match="nlos_mean_m"):
        sim.Ranging(nlos_mean_m=2.0)


def test_correlated_fix_errors_in_the_run():
    s = sim.Scenario.paper().with_(fixes={"correlation_s": 30.0, "loss_probability": 0.0},
                                   world={"epochs": 30})
    rows = sim.run(s, 2)
    err = (rows.local_x - rows.truth_x).to_numpy().reshape(30, -1)
    post = err[10:] / err[10:].std(axis=0)
    lag1 = np.mean(post[:-1] * post[1:])
    assert lag1 > 0.8                                   # phi = exp(-1/30) = 0.967
    white = sim.run(sim.Scenario.paper().with_(fixes={"loss_probability": 0.0}), 2)
    e = (white.local_x - white.truth_x).to_numpy().reshape(30, -1)[10:]
    assert abs(np.mean((e[:-1] / e.std(0)) * (e[1:] / e.std(0)))) < 0.3
    # the published model is untouched when the options are off
    pd.testing.assert_frame_equal(white, sim.run(sim.Scenario.paper().with_(
        fixes={"loss_probability": 0.0, "correlation_s": 0.0}), 2))


def test_streams_made_on_demand_are_the_spawned_children():
    # second path: numpy's own SeedSequence.spawn, every stream made up front
    from sim.world import STREAMS, _Streams

    for seed in (0, 7, 2**40 + 3):
        children = np.random.SeedSequence(seed).spawn(len(STREAMS))
        assert list(sim.streams(seed)) == list(STREAMS)
        lazy = _Streams(seed)
        assert len(lazy) == 0  # nothing made before it is read
        for name in reversed(STREAMS):  # the order they are first read in does not matter
            want = np.random.default_rng(children[STREAMS.index(name)]).random(4)
            assert (lazy[name].random(4) == want).all(), name


def test_cached_draws_equal_fresh_ones_and_are_shared_read_only():
    from sim import world

    scenario = sim.Scenario.paper()
    world._BASE_CACHE.clear()
    fresh = world.RunDraws(scenario, 99)
    again = world.RunDraws(scenario.with_(adversary={"fraction": 0.5}), 99)  # from the cache
    assert again.accel is fresh.accel and again.fix_noise is fresh.fix_noise
    assert again.malicious.sum() == 5 and fresh.malicious.sum() == 2  # adversary drawn per run
    world._BASE_CACHE.clear()
    rebuilt = world.RunDraws(scenario, 99)
    for name in ("truth0", "velocity0", "accel", "scale", "initial", "fix_noise", "loss_u",
                 "cohort", "malicious"):
        assert (getattr(rebuilt, name) == getattr(fresh, name)).all(), name
    assert rebuilt.link_key == fresh.link_key
    with pytest.raises(ValueError):
        fresh.accel[0, 0, 0] = 1.0
    other = world.RunDraws(scenario.with_(fixes={"correlation_s": 30.0}), 99)
    assert not (other.fix_noise == fresh.fix_noise).all()  # another fixes section: its own


def test_the_draw_cache_keeps_within_its_bytes(monkeypatch):
    from sim import world

    world._BASE_CACHE.clear()
    scenario = sim.Scenario.paper()
    one = world._BaseDraws(scenario.world, scenario.motion, scenario.fixes, 0).nbytes
    monkeypatch.setattr(world, "BASE_CACHE_BYTES", 3 * one)
    for seed in range(10):
        world.RunDraws(scenario, seed)
    assert [k[0] for k in world._BASE_CACHE] == [7, 8, 9]
    world.RunDraws(scenario, 8)  # a hit moves it to the end
    world.RunDraws(scenario, 10)
    assert [k[0] for k in world._BASE_CACHE] == [9, 8, 10]  # the least recent, 7, dropped
    world._BASE_CACHE.clear()


def test_asking_for_some_columns_gives_the_same_values():
    scenario = sim.Scenario.paper().with_(world={"epochs": 6})
    full = sim.run_many_arrays(scenario, [3, 4], cramer_rao=False)
    some = sim.run_many_arrays(scenario, [3, 4], cramer_rao=False,
                               columns=["refined_err", "local_err", "n_flagged",
                                        "n_selected_malicious"])
    assert {"refined_err", "local_err", "n_flagged", "run", "truth_x"} <= set(some)
    assert "refined_nees" not in some and "mode" not in some
    for name, values in some.items():
        np.testing.assert_array_equal(values, full[name], err_msg=name)
    with pytest.raises(fr.FgRefineError, match="unknown columns"):
        sim.run_many_arrays(scenario, [3], columns=["refined_err", "nonsense"])
