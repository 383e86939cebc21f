"""The centralized reference (fg_refine.centralized and the centralized presets of sim): held to
a Kalman filter written here, to its own smoother, to its own model's statistics, to its errors."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fg_refine as fr
import sim
from fg_refine.centralized import KINEMATIC_SIGMA_M
from fg_refine.node import Candidates
from sim.epoch import (
    MOTION_STAT_ENTROPY,
    MOTION_STAT_RUNS,
    SimWorld,
    motion_rms_mps,
    motion_stat_runs,
)
from sim.run import CORRELATED_FIX_COST


def _no_ranges(b: int) -> Candidates:
    return Candidates(np.full((b, 1), -1), np.zeros((b, 1, 3)), np.zeros((b, 1)),
                      np.ones((b, 1)), np.zeros((b, 1)), np.zeros((b, 1)))


def _kalman(p0, cov0, speed_sigma, accel_sigma, dt, fixes, fix_cov):
    """The centre's motion model as a textbook Kalman filter on x = (p, v): v' = v + a dt,
    p' = p + dt v' + w (w the kinematic relation's sigma); a fix measures p."""
    f = np.block([[np.eye(3), dt * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
    g = np.vstack([dt * np.eye(3), np.eye(3)])
    q = (accel_sigma * dt) ** 2 * g @ g.T
    q[:3, :3] += KINEMATIC_SIGMA_M**2 * np.eye(3)
    x = np.concatenate([p0, np.zeros(3)])
    p = np.zeros((6, 6))
    p[:3, :3], p[3:, 3:] = cov0, speed_sigma**2 * np.eye(3)
    h = np.hstack([np.eye(3), np.zeros((3, 3))])
    out = []
    for z in fixes:
        x, p = f @ x, f @ p @ f.T + q
        s = h @ p @ h.T + fix_cov
        k = p @ h.T @ np.linalg.inv(s)
        x, p = x + k @ (z - h @ x), (np.eye(6) - k @ h) @ p
        out.append((x[:3].copy(), p[:3, :3].copy()))
    return out


@settings(max_examples=15, deadline=None)
@given(st.floats(0.1, 2.0), st.floats(0.5, 3.0), st.floats(0.5, 2.0),
       st.lists(st.floats(-0.5, 0.5), min_size=9, max_size=9))
def test_one_uav_with_fixes_is_the_kalman_filter(accel, fix_sigma, dt, wiggle):
    """Without ranges and with fixes inside Huber's quadratic zone the centre is linear-Gaussian:
    its ISAM2 estimate and marginal equal a Kalman filter's of the same model."""
    cfg = fr.CentralizedConfig(accel_sigma_mps2=accel, speed_sigma_mps=1.0)
    cov0 = np.diag([1.0, 1.0, 2.25])
    centre = fr.CentralizedSwarm(cfg, np.zeros((1, 3)), cov0[None], id_space=1,
                                 default_dt_s=dt)
    fix_cov = fix_sigma**2 * np.eye(3)
    fixes = [0.1 * fix_sigma * np.array(wiggle[3 * k:3 * k + 3]) for k in range(3)]
    expected = _kalman(np.zeros(3), cov0, 1.0, accel, dt, fixes, fix_cov)
    for z, (mean, cov) in zip(fixes, expected, strict=True):
        got = centre.step([True], z[None], fix_cov[None], _no_ranges(1))
        np.testing.assert_allclose(got.position[0], mean, atol=1e-9)
        np.testing.assert_allclose(got.covariance[0], cov, rtol=1e-7, atol=1e-10)


def _kalman_gm(cov0, speed_sigma, accel_sigma, dt, tau, fixes, fix_cov):
    """The same filter with the fix's error b a Gauss-Markov state: x = (p, v, b), b' = r b +
    w with r = exp(-dt / tau) and Var(w) = (1 - r^2) Sigma (b starts stationary, N(0, Sigma)),
    a fix z = p + b exactly, None a missing fix."""
    r = np.exp(-dt / tau)
    f = np.eye(9)
    f[:3, 3:6], f[6:, 6:] = dt * np.eye(3), r * np.eye(3)
    q = np.zeros((9, 9))
    g = np.vstack([dt * np.eye(3), np.eye(3)])
    q[:6, :6] = (accel_sigma * dt) ** 2 * g @ g.T
    q[:3, :3] += KINEMATIC_SIGMA_M**2 * np.eye(3)
    q[6:, 6:] = (1.0 - r * r) * fix_cov
    x, p = np.zeros(9), np.zeros((9, 9))
    p[:3, :3], p[3:6, 3:6], p[6:, 6:] = cov0, speed_sigma**2 * np.eye(3), fix_cov
    h = np.hstack([np.eye(3), np.zeros((3, 3)), np.eye(3)])
    out = []
    for z in fixes:
        x, p = f @ x, f @ p @ f.T + q
        if z is not None:
            k = p @ h.T @ np.linalg.inv(h @ p @ h.T)
            x, p = x + k @ (z - h @ x), (np.eye(9) - k @ h) @ p
        out.append((x[:3].copy(), p[:3, :3].copy()))
    return out


def test_correlated_fixes_are_the_kalman_filter_with_the_error_as_a_state():
    """With fix_correlation_s the centre's chain of differenced fixes (a missing fix between:
    r^2 over two steps) is exactly the filter that carries the Gauss-Markov error as a state,
    which ends less certain than the white filter of the same fixes."""
    dt, tau, sig = 1.0, 2.0, 1.5
    fix_cov = sig**2 * np.eye(3)
    cov0 = np.diag([1.0, 1.0, 2.25])
    rng = np.random.default_rng(8)
    fixes = [0.05 * sig * rng.uniform(-1, 1, 3) for _ in range(6)]
    fixes[3] = None
    cfg = fr.CentralizedConfig(accel_sigma_mps2=0.4, fix_correlation_s=tau)
    centre = fr.CentralizedSwarm(cfg, np.zeros((1, 3)), cov0[None], id_space=1)
    expected = _kalman_gm(cov0, 1.0, 0.4, dt, tau, fixes, fix_cov)
    white = _kalman(np.zeros(3), cov0, 1.0, 0.4, dt, [z for z in fixes if z is not None],
                    fix_cov)
    for z, (mean, cov) in zip(fixes, expected, strict=True):
        got = centre.step([z is not None], (np.zeros(3) if z is None else z)[None],
                          fix_cov[None], _no_ranges(1))
        np.testing.assert_allclose(got.position[0], mean, atol=1e-8)
        np.testing.assert_allclose(got.covariance[0], cov, rtol=1e-6, atol=1e-9)
    # the correlation is what the fixes lose: later fixes count for less than white ones
    assert np.trace(cov) > 1.05 * np.trace(white[-1][1])


def test_a_new_reported_covariance_starts_a_new_error_process():
    """A fix whose reported covariance changed (the end of a cold start) is a prior again:
    the centre then equals one that has never seen a fix of the old regime's error."""
    tau, sig = 5.0, 1.0
    cfg = fr.CentralizedConfig(accel_sigma_mps2=0.4, fix_correlation_s=tau)
    cov_a, cov_b = (4 * sig) ** 2 * np.eye(3), sig**2 * np.eye(3)
    fixes = [np.array([0.1, -0.2, 0.05]), np.array([0.12, -0.1, 0.0])]
    got = fr.CentralizedSwarm(cfg, np.zeros((1, 3)), np.eye(3)[None], id_space=1)
    white = fr.CentralizedSwarm(fr.CentralizedConfig(accel_sigma_mps2=0.4), np.zeros((1, 3)),
                                np.eye(3)[None], id_space=1)
    for z, cov in zip(fixes, (cov_a, cov_b), strict=True):
        a = got.step([True], z[None], cov[None], _no_ranges(1))
        b = white.step([True], z[None], cov[None], _no_ranges(1))
    np.testing.assert_allclose(a.position, b.position, atol=1e-10)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-9)


def test_a_missing_fix_is_the_prediction():
    """Hand-computed: at rest with exact state, one step without a fix grows the position's
    variance by (sigma_a dt)^2 dt^2 + sigma_v^2 dt^2 + the kinematic variance."""
    cfg = fr.CentralizedConfig(accel_sigma_mps2=0.5, speed_sigma_mps=2.0)
    centre = fr.CentralizedSwarm(cfg, np.array([[1.0, 2.0, 3.0]]), np.eye(3)[None] * 4.0,
                                 id_space=1)
    got = centre.step([False], np.zeros((1, 3)), np.eye(3)[None], _no_ranges(1))
    np.testing.assert_allclose(got.position[0], [1.0, 2.0, 3.0], atol=1e-12)
    expected = 4.0 + 2.0**2 + 0.5**2 + KINEMATIC_SIGMA_M**2
    np.testing.assert_allclose(np.diag(got.covariance[0]), [expected] * 3, rtol=1e-9)
    assert got.mode[0] == fr.node.MODE_CODES["loss"]


def _swarm(seed: int, n: int = 4, epochs: int = 8, box: float = 30.0):
    """A small swarm moving by the centre's own model, with fixes for some and ranges among all
    pairs: (truth (T, n, 3), fixes, fix covariances, available, candidates per epoch)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, box, (n, 3))
    v = rng.normal(0, 1.0, (n, 3))
    sig = rng.uniform(1.0, 3.0, n)
    cov = sig[:, None, None] ** 2 * np.eye(3)
    truth, fixes, available, cands = [], [], [], []
    initial = p + rng.normal(0, 1, (n, 3)) * sig[:, None]
    for _ in range(epochs):
        v = v + rng.normal(0, 0.3, (n, 3))
        p = p + v + rng.normal(0, KINEMATIC_SIGMA_M, (n, 3))
        truth.append(p.copy())
        fixes.append(p + rng.normal(0, 1, (n, 3)) * sig[:, None])
        available.append(rng.random(n) > 0.3)
        ids = np.array([[j for j in range(n) if j != i] for i in range(n)])
        d = np.linalg.norm(p[:, None] - p[ids], axis=-1)
        sigma = 0.5 + 0.02 * d
        cands.append(Candidates(ids, np.zeros((n, n - 1, 3)), d + rng.normal(0, 1, d.shape) *
                                sigma, sigma, np.ones_like(d), np.zeros_like(d)))
    return np.array(truth), fixes, cov, available, cands, initial, sig


def test_filter_at_the_last_epoch_is_the_smoother_there():
    """Both condition on every measurement at the last epoch: with a window longer than the run
    (nothing marginalised) the filter's estimate of it and the smoother's are one optimum."""
    truth, fixes, cov, available, cands, initial, sig = _swarm(3)
    cfg = fr.CentralizedConfig(accel_sigma_mps2=0.3, smoother=True, lag_s=1e9)
    centre = fr.CentralizedSwarm(cfg, initial, np.stack([s**2 * np.eye(3) for s in sig]),
                                 id_space=4)
    for t in range(len(truth)):
        last = centre.step(available[t], fixes[t], cov, cands[t], now=float(t))
    pos, pcov = centre.smoothed()
    assert pos.shape == (len(truth), 4, 3) and pcov.shape == (len(truth), 4, 3, 3)
    # Levenberg-Marquardt stops at a relative cost decrease of 1e-5: millimetres apart
    np.testing.assert_allclose(pos[-1], last.position, atol=5e-3)
    np.testing.assert_allclose(pcov[-1], last.covariance, rtol=1e-2, atol=1e-3)


def test_the_window_marginalises_without_losing_the_answer():
    """A 3 s window against the whole past on the same swarm: the marginalised states' priors
    (linearised where they left the window) keep every estimate within a fifth of its own
    standard deviation of the full answer, and its covariance within 10 %."""
    truth, fixes, cov, available, cands, initial, sig = _swarm(4, epochs=10)
    cov0 = np.stack([s**2 * np.eye(3) for s in sig])
    short = fr.CentralizedSwarm(fr.CentralizedConfig(lag_s=3.0), initial, cov0, id_space=4)
    full = fr.CentralizedSwarm(fr.CentralizedConfig(lag_s=1e9), initial, cov0, id_space=4)
    for t in range(len(truth)):
        a = short.step(available[t], fixes[t], cov, cands[t], now=float(t))
        b = full.step(available[t], fixes[t], cov, cands[t], now=float(t))
        d = a.position - b.position
        assert np.einsum("bi,bij,bj->b", d, np.linalg.inv(b.covariance), d).max() < 0.2**2
        np.testing.assert_allclose(np.trace(a.covariance, axis1=1, axis2=2),
                                   np.trace(b.covariance, axis1=1, axis2=2), rtol=0.1)


def test_consistent_under_its_own_model():
    """Truth drawn from the centre's model: the NEES of its filtered estimates averages 3
    (chi-square, 3 dof) within the 99 % band of 40 runs x 8 epochs x 4 UAVs."""
    nees = []
    for seed in range(40):
        truth, fixes, cov, available, cands, initial, sig = _swarm(seed)
        cfg = fr.CentralizedConfig(accel_sigma_mps2=0.3)
        centre = fr.CentralizedSwarm(cfg, initial, np.stack([s**2 * np.eye(3) for s in sig]),
                                     id_space=4)
        for t in range(len(truth)):
            got = centre.step(available[t], fixes[t], cov, cands[t], now=float(t))
            err = got.position - truth[t]
            nees.extend(np.einsum("bi,bij,bj->b", err, np.linalg.inv(got.covariance), err))
    k = len(nees)
    half = 2.58 * math.sqrt(2 * 3 / k) * 3  # normal approximation of chi2(3 k) / k
    assert abs(np.mean(nees) - 3.0) < half + 0.15, np.mean(nees)


def test_swarms_are_independent():
    """Two swarms stepped together give each what it gives alone (rows // id_space)."""
    a = _swarm(1)
    b = _swarm(2)
    cfg = fr.CentralizedConfig()
    cov0 = [np.stack([s**2 * np.eye(3) for s in x[6]]) for x in (a, b)]
    both = fr.CentralizedSwarm(cfg, np.vstack([a[5], b[5]]), np.vstack(cov0), id_space=4)
    alone = fr.CentralizedSwarm(cfg, b[5], cov0[1], id_space=4)
    for t in range(3):
        ca, cb = a[4][t], b[4][t]
        joined = Candidates(*(np.concatenate([getattr(ca, f), getattr(cb, f)])
                              for f in ("ids", "position", "range", "sigma", "quality", "stamp")))
        got = both.step(np.concatenate([a[3][t], b[3][t]]), np.vstack([a[1][t], b[1][t]]),
                        np.vstack([a[2], b[2]]), joined)
        ref = alone.step(b[3][t], b[1][t], b[2], cb)
        np.testing.assert_allclose(got.position[4:], ref.position, atol=1e-12)


def _only_rows(cand: Candidates, rows) -> Candidates:
    """The candidates with every row outside ``rows`` emptied (it measured no range)."""
    keep = np.zeros(cand.ids.shape[0], dtype=bool)
    keep[list(rows)] = True
    return Candidates(np.where(keep[:, None], cand.ids, -1), cand.position, cand.range,
                      cand.sigma, cand.quality, cand.stamp)


def _run(cfg, swarm, cands=None):
    _, fixes, cov, available, own, initial, sig = swarm
    centre = fr.CentralizedSwarm(cfg, initial, np.stack([s**2 * np.eye(3) for s in sig]),
                                 id_space=len(sig))
    return [centre.step(available[t], fixes[t], cov, c)
            for t, c in enumerate(own if cands is None else cands)]


def test_own_view_is_the_centre_of_that_uavs_ranges():
    """Each UAV's own-ranges estimate is the centre's estimate of it when only that UAV
    measured ranges (every UAV's fixes still in): the two graphs are the same graph."""
    swarm = _swarm(4)
    own = _run(fr.CentralizedConfig(accel_sigma_mps2=0.3, view="own-ranges"), swarm)
    centre = fr.CentralizedConfig(accel_sigma_mps2=0.3)
    for ego in range(4):
        ref = _run(centre, swarm, [_only_rows(c, [ego]) for c in swarm[4]])
        for got, want in zip(own, ref, strict=True):
            np.testing.assert_allclose(got.position[ego], want.position[ego], atol=1e-9)
            np.testing.assert_allclose(got.covariance[ego], want.covariance[ego], atol=1e-9)


def test_neighbourhood_view_adds_the_ranges_of_the_uavs_heard():
    """UAV 0 hears only UAV 1 (its other candidates emptied): its neighbourhood estimate is the
    centre's when only UAVs 0 and 1 measured ranges; UAV 2, hearing everyone, gets the whole
    swarm's centre."""
    swarm = list(_swarm(6))
    heard_one = []
    for c in swarm[4]:
        ids = c.ids.copy()
        ids[0, 1:] = -1  # row 0's candidates are [1, 2, 3]: keep UAV 1
        heard_one.append(Candidates(ids, c.position, c.range, c.sigma, c.quality, c.stamp))
    swarm[4] = heard_one
    got = _run(fr.CentralizedConfig(accel_sigma_mps2=0.3, view="neighbourhood"), swarm)
    centre = fr.CentralizedConfig(accel_sigma_mps2=0.3)
    pair = _run(centre, swarm, [_only_rows(c, [0, 1]) for c in swarm[4]])
    whole = _run(centre, swarm)
    for g, p, w in zip(got, pair, whole, strict=True):
        np.testing.assert_allclose(g.position[0], p.position[0], atol=1e-9)
        np.testing.assert_allclose(g.position[2], w.position[2], atol=1e-9)
    assert not np.allclose(got[-1].position[0], whole[-1].position[0], atol=1e-6)


def test_own_view_ignores_the_other_uavs_ranges():
    """UAV 0's own-ranges estimate does not move when the ranges UAV 1 measured change; the
    centre's does (they tie UAV 1 to the others, and through them to UAV 0)."""
    swarm = _swarm(5)
    moved = [Candidates(c.ids, c.position, c.range + 3.0 * (np.arange(4) == 1)[:, None],
                        c.sigma, c.quality, c.stamp) for c in swarm[4]]
    for view, same in (("own-ranges", True), ("swarm", False)):
        cfg = fr.CentralizedConfig(accel_sigma_mps2=0.3, view=view)
        a, b = _run(cfg, swarm)[-1], _run(cfg, swarm, moved)[-1]
        assert np.allclose(a.position[0], b.position[0], atol=1e-9) == same, view


@pytest.mark.parametrize("kwargs, match", [
    ({"view": "neighbours"}, "view"),
    ({"fix_correlation_s": -1.0}, "fix_correlation_s"),
    ({"view": "own-ranges", "smoother": True}, "smoother needs view='swarm'"),
    ({"accel_sigma_mps2": 0.0}, "accel_sigma_mps2"),
    ({"speed_sigma_mps": -1.0}, "speed_sigma_mps"),
    ({"unreported_sigma_m": math.inf}, "unreported_sigma_m"),
    ({"smoother": 1}, "smoother"),
])
def test_config_refuses_bad_values(kwargs, match):
    with pytest.raises(fr.FgRefineError, match=match):
        fr.CentralizedConfig(**kwargs)


def test_bad_inputs_are_refused():
    with pytest.raises(fr.FgRefineError, match="multiple of id_space"):
        fr.CentralizedSwarm(None, np.zeros((3, 3)), np.stack([np.eye(3)] * 3), id_space=2)
    with pytest.raises(fr.FgRefineError, match="finite initial state"):
        fr.CentralizedSwarm(None, np.full((1, 3), np.nan), np.eye(3)[None], id_space=1)
    centre = fr.CentralizedSwarm(None, np.zeros((1, 3)), np.eye(3)[None], id_space=1)
    with pytest.raises(fr.FgRefineError, match="smoother=True"):
        centre.smoothed()
    centre.step([True], np.zeros((1, 3)), np.eye(3)[None], _no_ranges(1), now=1.0)
    with pytest.raises(fr.FgRefineError, match="now must increase"):
        centre.step([True], np.zeros((1, 3)), np.eye(3)[None], _no_ranges(1), now=1.0)
    with pytest.raises(fr.FgRefineError, match="CentralizedConfig"):
        fr.CentralizedSwarm(fr.NodeConfig(), np.zeros((1, 3)), np.eye(3)[None], id_space=1)


# --- the centralized presets in the simulator -------------------------------------------------

def _scenario(preset: str, fraction: float = 0.0, epochs: int = 14) -> sim.Scenario:
    return sim.Scenario.paper().with_(world={"epochs": epochs}, adversary={"fraction": fraction},
                                      refine={"preset": preset})


def test_node_options_are_refused_naming_them():
    with pytest.raises(sim.ScenarioError, match=r"refine\.kernel .*'centralized'"):
        _scenario("centralized").with_(refine={"preset": "centralized", "kernel": "huber"})
    with pytest.raises(sim.ScenarioError, match=r"refine\.trust .*centralized-smoother"):
        _scenario("centralized-smoother").with_(refine={"preset": "centralized-smoother",
                                                        "trust": False})
    with pytest.raises(fr.FgRefineError, match="backend='gtsam'.*'centralized'"):
        sim.run_many_arrays(_scenario("centralized"), [1], backend="gtsam")


def test_own_ranges_preset_runs_a_graph_per_uav():
    """The preset runs through the simulator (finite errors, unlike the centre's from the
    first epoch on, whose graph holds every UAV's ranges), its time estimate is n graphs of
    fewer ranges each, and node keys are refused for it as for the centre."""
    sc = _scenario("centralized-own-ranges", epochs=4)
    out = sim.run_many_arrays(sc, [3], cramer_rao=False)
    ref = sim.run_many_arrays(_scenario("centralized", epochs=4), [3], cramer_rao=False)
    first = out["epoch"] == 0  # the views hold fewer ranges than the centre
    assert np.isfinite(out["refined_err"]).all()
    assert not np.allclose(out["refined_err"][first], ref["refined_err"][first])
    seconds = sim.footprint(sc)[1]
    centre = sim.footprint(_scenario("centralized", epochs=4))[1]
    assert 4.0 * centre < seconds < sc.world.n_uavs * centre  # measured: 5.3x at 10 UAVs
    with pytest.raises(sim.ScenarioError, match=r"refine\.kernel .*'centralized-own-ranges'"):
        sc.with_(refine={"preset": "centralized-own-ranges", "kernel": "huber"})


def test_the_centre_is_told_the_worlds_fix_correlation():
    """The realistic world's 30 s reaches the centre's model and its time estimate (three
    times the white centre's: a Python callback per differenced fix)."""
    real = sim.Scenario.paper().with_(fixes={"correlation_s": 30.0},
                                      refine={"preset": "centralized"})
    assert real.refine.centralized_config(0.4, 1.0, real.fixes.correlation_s) \
        .fix_correlation_s == 30.0
    white = _scenario("centralized", epochs=30)
    assert sim.footprint(real)[1] == pytest.approx(
        CORRELATED_FIX_COST * sim.footprint(white)[1])


def test_the_centre_sees_the_attackers_claimed_fixes():
    """A spoofer's fix, to the centre, is what it broadcasts (the messages' reported position)
    with no covariance (it reports none)."""
    sc = _scenario("centralized", 0.2)
    world = SimWorld(sc, [5])
    ep = world.epoch(0, world.initial.copy(), world.initial_cov.copy())
    bad = ep.messages.malicious
    assert bad.any()
    np.testing.assert_array_equal(ep.messages.rep_pos[bad],
                                  ep.lie_pos[0, ep.messages.send[bad]])
    assert np.isnan(ep.lie_cov[0, world.malicious[0]]).all()


def test_spoofers_do_not_drag_the_centre():
    """Not told who lies, the centre's honest error with 20 % spoofers stays within 1.1x of the
    same seeds' attack-free error after cold start (the issue's target, here on 12 runs)."""
    seeds = list(range(40, 52))

    def post(fraction):
        out = sim.run_many_arrays(_scenario("centralized", fraction), seeds, cramer_rao=False)
        keep = out["honest"].astype(bool) & (out["epoch"] >= 10)
        return np.nanmean(out["refined_err"][keep])

    assert post(0.2) <= 1.1 * post(0.0)


def test_the_smoother_rewrites_every_epoch_and_ends_at_the_filter():
    seeds = [7, 8]
    filt = sim.run_many_arrays(_scenario("centralized"), seeds, cramer_rao=False)
    smooth = sim.run_many_arrays(_scenario("centralized-smoother"), seeds, cramer_rao=False)
    # the same last epoch up to the window's linearised marginals (10 s window)
    np.testing.assert_allclose(smooth["refined_x"][:, -1], filt["refined_x"][:, -1], atol=0.2)
    early = slice(0, 10)
    assert np.nanmean(smooth["refined_err"][:, early]) < 0.8 * np.nanmean(
        filt["refined_err"][:, early])
    np.testing.assert_allclose(smooth["refined_err"], np.sqrt(sum(
        (smooth[f"refined_{c}"] - smooth[f"truth_{c}"]) ** 2 for c in "xyz")), atol=1e-12)


def test_motion_rms_counts_the_walls():
    """The world's real motion varies more than its N(0, 0.2^2) velocity steps: reflections at
    the walls; without walls (a box far larger than the motion) it is the stated 0.2 m/s."""
    sc = sim.Scenario.paper()
    assert 0.3 < motion_rms_mps(sc) < 0.6
    far = sc.with_(world={"box_m": 1e6}, motion={"speed_clip_mps": 1e3})
    assert abs(motion_rms_mps(far) - 0.2) < 0.01


def test_motion_statistic_takes_a_fixed_number_of_tracks(monkeypatch):
    """The statistic needs UAV tracks, not runs: the published 10 UAVs keep all 200 runs, a
    bigger swarm takes ceil(2000 / n) of the same seeds (one run of 10,000 UAVs, where 200 had
    cost 12 GB), and its value is that of all 200 runs to within the sample's error."""
    assert [motion_stat_runs(n) for n in (1, 10, 15, 1000, 3000, 10**5)] == \
        [MOTION_STAT_RUNS, MOTION_STAT_RUNS, 134, 2, 1, 1]
    world = sim.Scenario.paper().with_(world={"n_uavs": 50, "box_m": 80.0, "epochs": 12})
    seeds = np.random.SeedSequence(MOTION_STAT_ENTROPY).generate_state(MOTION_STAT_RUNS)
    sw = SimWorld(sim.Scenario(world=world.world, motion=world.motion), [int(s) for s in seeds])
    steps = [sw.pos.copy()]
    for t in range(world.world.epochs):
        sw._move(t)
        steps.append(sw.pos.copy())
    sq = (np.diff(np.stack(steps), n=2, axis=0) / world.world.dt_s) ** 2
    every_run = float(np.sqrt(np.mean(sq)))  # 200 runs x 50 UAVs
    # the relative standard error of an RMS over the 40 runs' samples (a fifth of these)
    rel_se = 0.5 * float(np.std(sq) / np.mean(sq)) / math.sqrt(sq.size / 5)
    made = []
    real = sim.epoch.SimWorld

    def counted(scenario, run_seeds, *args, **kwargs):
        made.append(len(run_seeds))
        return real(scenario, run_seeds, *args, **kwargs)

    monkeypatch.setattr(sim.epoch, "SimWorld", counted)
    got = motion_rms_mps(world)
    assert made == [40]
    assert got != every_run and abs(got / every_run - 1.0) < 4.0 * rel_se


# --- the swarm's posterior bound (sim.bound) ---------------------------------------------------

def _bound(n=1):
    from sim.bound import PosteriorBound
    return PosteriorBound(np.repeat((np.eye(3) * 4.0)[None, None], n, axis=1), 1.0, 0.3, 1.0,
                          KINEMATIC_SIGMA_M)


def test_bound_of_one_uav_with_fixes_is_the_kalman_covariance():
    """Second path: no ranges, a fix every epoch: the bound's recursion is the Kalman filter's
    covariance of the same model (the one the centre's test filter uses)."""
    bound = _bound()
    fix_cov = np.diag([1.0, 2.0, 3.0])
    expected = _kalman(np.zeros(3), 4.0 * np.eye(3), 1.0, 0.3, 1.0, [np.zeros(3)] * 4, fix_cov)
    none = np.zeros(0, dtype=int)
    for _, cov in expected:
        trace = bound.step(np.zeros((1, 1, 3)), np.zeros((1, 1, 3), dtype=bool),
                           np.linalg.inv(fix_cov)[None, None], np.ones((1, 1), dtype=bool),
                           none, none, none, np.zeros(0))
        assert trace[0, 0] == pytest.approx(np.trace(cov), rel=1e-10)


def test_bound_ranges_and_reflections():
    """A range only adds information (the bound falls); a reflection flips signs only, which a
    lone UAV's bound does not see, but a ranged pair's does."""
    truth = np.array([[[0.0, 0.0, 0.0], [10.0, 3.0, -2.0]]])
    info = np.repeat(np.eye(3)[None, None], 2, axis=1)
    used = np.ones((1, 2), dtype=bool)
    flat = np.zeros((1, 2, 3), dtype=bool)
    rng_args = (np.array([0]), np.array([0]), np.array([1]), np.array([0.7]))
    none = (np.zeros(0, dtype=int),) * 3 + (np.zeros(0),)
    a, b = _bound(2), _bound(2)
    for _ in range(3):
        ta = a.step(truth, flat, info, used, *none)
        tb = b.step(truth, flat, info, used, *rng_args)
    assert (tb < ta - 1e-6).all()
    c, d = _bound(2), _bound(2)
    flip = flat.copy()
    flip[0, 0, 0] = True
    for k in range(3):
        tc = c.step(truth, flip if k == 1 else flat, info, used, *none)
        td = d.step(truth, flip if k == 1 else flat, info, used, *rng_args)
    np.testing.assert_allclose(tc, ta, rtol=1e-12)
    assert not np.allclose(td, tb, rtol=1e-6)


def test_published_bound_is_below_both_estimators():
    """On the published world the posterior bound lies under the centre's and the default's
    errors (RMSE after cold start, 6 runs)."""
    seeds = list(range(60, 66))
    for preset in ("centralized", "default"):
        out = sim.run_many_arrays(_scenario(preset, epochs=20), seeds)
        keep = out["honest"].astype(bool) & (out["epoch"] >= 10)
        rmse = np.sqrt(np.nanmean(out["refined_err"][keep] ** 2))
        assert np.sqrt(np.nanmean(out["pcrlb_trace_m2"][keep])) < rmse


def test_gap_by_epoch_is_the_rows_reduced():
    """Second path: the gap table's RMS error, fix error and bound from the tidy rows of the same
    seeds, reduced here by hand."""
    from analysis.compare import GAP_COLUMNS, gap_by_epoch
    from analysis.experiments import run_seeds

    base = _scenario("default", epochs=11)
    table = gap_by_epoch(base, ["default", "centralized"], runs=2, seed=3)
    assert list(table.columns) == list(GAP_COLUMNS) and len(table) == 22
    rows = sim.run_many_lockstep(base.with_(refine={"preset": "centralized"}), run_seeds(3, 2))
    h = rows[rows["honest"] & (rows["epoch"] == 10)]
    got = table[(table["preset"] == "centralized") & (table["epoch"] == 10)].iloc[0]
    assert got["rmse_m"] == pytest.approx(np.sqrt(np.mean(h["refined_err"] ** 2)))
    assert got["local_rmse_m"] == pytest.approx(np.sqrt(np.nanmean(h["local_err"] ** 2)))
    assert got["pcrlb_m"] == pytest.approx(np.sqrt(h["pcrlb_trace_m2"].mean()))
    with pytest.raises(sim.ScenarioError, match="unknown preset"):
        gap_by_epoch(base, ["best"], runs=1)


def _heard_graph(ego_start, ego_cov, cfg, epochs):
    """The heard view's graph of its docstring, written here: ``epochs`` is a list of
    (ego fix, {neighbour: (its raw fix, range from the ego)}) with fix covariance I; a
    neighbour's states start at the epoch it is first heard. Gaussian noise models (the data
    below stay inside Huber's quadratic zone). Returns the Levenberg-Marquardt estimate of the
    ego's last position and its marginal covariance."""
    import gtsam

    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    p = lambda u, k: gtsam.symbol("a", 100 * k + u)  # noqa: E731
    v = lambda u, k: gtsam.symbol("b", 100 * k + u)  # noqa: E731
    iso = gtsam.noiseModel.Isotropic.Sigma
    graph.add(gtsam.PriorFactorPoint3(p(0, 0), ego_start,
                                      gtsam.noiseModel.Gaussian.Covariance(ego_cov)))
    graph.add(gtsam.PriorFactorPoint3(v(0, 0), np.zeros(3), iso(3, cfg.speed_sigma_mps)))
    values.insert(p(0, 0), ego_start)
    values.insert(v(0, 0), np.zeros(3))
    since = {0: 0}
    for k, (own, heard) in enumerate(epochs, start=1):
        for u in heard:
            if u not in since:  # first heard: states from here, the prior on velocity
                since[u] = k
                values.insert(p(u, k), heard[u][0])
                values.insert(v(u, k), np.zeros(3))
                graph.add(gtsam.PriorFactorPoint3(v(u, k), np.zeros(3),
                                                  iso(3, cfg.speed_sigma_mps)))
        for u, first in since.items():
            if first == k:
                continue
            if not values.exists(p(u, k)):
                values.insert(p(u, k), values.atPoint3(p(u, k - 1)))
                values.insert(v(u, k), values.atPoint3(v(u, k - 1)))
            kin = gtsam.JacobianFactor(p(u, k - 1), -np.eye(3), v(u, k), -np.eye(3), p(u, k),
                                       np.eye(3), np.zeros(3), iso(3, KINEMATIC_SIGMA_M))
            origin = gtsam.Values()
            for key in (p(u, k - 1), v(u, k), p(u, k)):
                origin.insert(key, np.zeros(3))
            graph.add(gtsam.LinearContainerFactor(kin, origin))
            graph.add(gtsam.BetweenFactorPoint3(v(u, k - 1), v(u, k), np.zeros(3),
                                                iso(3, cfg.accel_sigma_mps2)))
        graph.add(gtsam.PriorFactorPoint3(p(0, k), own, iso(3, 1.0)))
        for u, (fix, rng) in heard.items():
            graph.add(gtsam.PriorFactorPoint3(p(u, k), fix, iso(3, 1.0)))
            graph.add(gtsam.RangeFactor3(p(0, k), p(u, k), rng, iso(1, 0.1)))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    est = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    last = p(0, len(epochs))
    return est.atPoint3(last), gtsam.Marginals(graph, est).marginalCovariance(last)


def test_heard_view_is_the_graph_of_the_ego_and_the_fixes_it_heard():
    """UAV 0 hears UAV 1 from epoch 0 and UAV 2 from epoch 2 (their messages: their fixes of
    that epoch); UAV 3 is never heard and its fixes never reach UAV 0's graph. Its estimate is
    that graph's, solved in one batch here (a window longer than the run)."""
    cfg = fr.CentralizedConfig(accel_sigma_mps2=0.3, lag_s=100.0, view="heard")
    rng = np.random.default_rng(3)
    truth = np.array([[0.0, 0, 10], [6.0, 1, 10], [2.0, 7, 11], [30.0, 30, 30]])
    velocity = np.array([0.3, -0.2, 0.1])
    start, cov0 = truth[0] + 0.2, 4.0 * np.eye(3)
    centre = fr.CentralizedSwarm(cfg, truth + 0.2, np.tile(cov0, (4, 1, 1)), id_space=4)
    epochs = []
    for t in range(4):
        now = truth + (t + 1) * velocity
        fixes = now + rng.normal(size=(4, 3)) * 0.05
        heard = [1] + ([2] if t >= 2 else [])
        ids = np.full((4, 2), -1)
        ids[0, :len(heard)] = heard
        rng_m = np.zeros((4, 2))
        rng_m[0, :len(heard)] = np.linalg.norm(now[heard] - now[0], axis=1) + 0.01
        pos = np.zeros((4, 2, 3))
        pos[0, :len(heard)] = fixes[heard]
        fixes[3] += 50.0  # UAV 3's fixes are nobody's business: a wild one changes nothing
        cand = Candidates(ids, pos, rng_m, np.full((4, 2), 0.1), np.ones((4, 2)),
                          np.zeros((4, 2)), np.tile(np.eye(3), (4, 2, 1, 1)))
        got = centre.step(np.ones(4, bool), fixes, np.tile(np.eye(3), (4, 1, 1)), cand,
                          now=float(t + 1))
        epochs.append((fixes[0], {u: (pos[0, c], rng_m[0, c]) for c, u in enumerate(heard)}))
        want_pos, want_cov = _heard_graph(start, cov0, cfg, epochs)
        # the centre stops at GTSAM's relative decrease of 1e-5: a tenth of a millimetre here
        np.testing.assert_allclose(got.position[0], want_pos, atol=1e-4)
        np.testing.assert_allclose(got.covariance[0], want_cov, atol=1e-4)
    assert centre.swarms[0][0].present == [0, 1, 2]


def test_heard_view_drops_a_uav_unheard_for_the_window():
    """A neighbour unheard for lag_s gets no new states; heard again it starts afresh. A
    message without a fix (NaN) does not admit its sender."""
    cfg = fr.CentralizedConfig(lag_s=3.0, view="heard")
    centre = fr.CentralizedSwarm(cfg, np.zeros((3, 3)), np.tile(np.eye(3), (3, 1, 1)),
                                 id_space=3)
    ego = centre.swarms[0][1]
    for t, (who, fix) in enumerate([(0, [5.0, 0, 0]), (1, [np.nan] * 3), (-1, None),
                                    (-1, None), (-1, None), (0, [5.0, 0, 0])]):
        ids = np.full((3, 1), -1)
        pos = np.zeros((3, 1, 3))
        if who >= 0:
            ids[1, 0] = [0, 2][who]
            pos[1, 0] = fix
        cand = Candidates(ids, pos, np.full((3, 1), 5.0), np.full((3, 1), 0.5),
                          np.ones((3, 1)), np.zeros((3, 1)), np.tile(np.eye(3), (3, 1, 1, 1)))
        centre.step(np.ones(3, bool), np.zeros((3, 3)), np.tile(np.eye(3), (3, 1, 1)), cand,
                    now=float(t + 1))
        assert ego.present == ([1] if t in (3, 4) else [0, 1]), t
    assert 2 not in ego.last_heard_s or 2 not in ego.present


def test_heard_neighbourhood_adds_what_the_neighbours_relay():
    """UAV 0 hears UAV 1, which hears UAV 2: with relays UAV 2 is in UAV 0's graph (its fix
    from UAV 1's message, UAV 1's range to it), so UAV 2's fix moves UAV 0's estimate; in the
    plain heard view it does not."""
    def run(view, shift):
        cfg = fr.CentralizedConfig(accel_sigma_mps2=0.3, view=view)
        truth = np.array([[0.0, 0, 10], [6.0, 0, 10], [6.0, 6, 10]])
        centre = fr.CentralizedSwarm(cfg, truth, np.tile(4.0 * np.eye(3), (3, 1, 1)), 3)
        fixes = truth + [[0.3, -0.2, 0.1], [-0.4, 0.5, 0.2], [shift, 0.0, 0.0]]
        ids = np.array([[1], [2], [-1]])
        rng = np.array([[6.0], [6.0], [0.0]])
        cand = Candidates(ids, fixes[ids[:, 0]][:, None], rng, np.full((3, 1), 0.1),
                          np.ones((3, 1)), np.zeros((3, 1)), np.tile(np.eye(3), (3, 1, 1, 1)))
        out = None
        for t in range(3):
            out = centre.step(np.ones(3, bool), fixes, np.tile(np.eye(3), (3, 1, 1)), cand,
                              now=float(t + 1))
        return out.position[0], centre.swarms[0][0].present

    for view, moves, present in (("heard", False, [0, 1]),
                                 ("heard-neighbourhood", True, [0, 1, 2])):
        (a, got), (b, _) = run(view, 0.0), run(view, 3.0)
        assert got == present, view
        assert (np.linalg.norm(a - b) > 1e-3) == moves, view


def test_raw_fix_messages_are_the_fix_of_the_epoch_or_a_marked_prediction():
    """With raw_fixes (presets joint and node-smoother*) a UAV's message is its fix of this
    epoch with the covariance it reports, independent part that covariance; without a fix its
    prediction (independent part zero); a malicious UAV's, its lie."""
    sc = sim.Scenario().with_(world={"n_uavs": 8, "epochs": 2},
                              fixes={"cold_epochs": 0, "loss_probability": 0.5},
                              adversary={"fraction": 0.25})
    sw = SimWorld(sc, [4])
    predicted_pos = np.full((1, 8, 3), 123.0)
    predicted_cov = np.tile(7.0 * np.eye(3), (1, 8, 1, 1))
    ep = sw.epoch(0, predicted_pos, predicted_cov, raw_fixes=True)
    m = ep.messages
    has = ep.available.reshape(-1)[m.send]
    assert has.any() and (~has & ~m.malicious).any()
    fix = ep.fix_pos.reshape(-1, 3)[m.send]
    lie = ep.lie_pos.reshape(-1, 3)[m.send]
    want = np.where(m.malicious[:, None], lie, np.where(has[:, None], fix, 123.0))
    np.testing.assert_allclose(m.rep_pos, want)
    honest = ~m.malicious
    np.testing.assert_allclose(m.rep_ind[honest & ~has], 0.0)
    np.testing.assert_allclose(m.rep_ind[honest & has], m.rep_cov[honest & has])
    assert (m.rep_cov[honest & ~has] == 7.0 * np.eye(3)).all()


def test_node_smoother_presets_run():
    """Both heard views run in the simulator, with their raw-fix messages."""
    for preset in ("node-smoother", "node-smoother-neighbourhood"):
        sc = sim.Scenario().with_(world={"n_uavs": 6, "epochs": 4}, refine={"preset": preset})
        out = sim.run(sc, seed=4)
        assert np.isfinite(out[out.honest].refined_err).all(), preset
