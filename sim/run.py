"""Simulated runs: ``run(scenario, seed)`` for one, ``run_many_lockstep(scenario, seeds)`` for many
stepped together. Both return one tidy row per (run, epoch, UAV) with the columns ``COLUMNS``.

Per epoch t (paper-scenario.md): the truth moves; each UAV gets its fix (cold start, losses,
cohort outages); every UAV hears each other UAV within the link radius, with the range measured
to it and the state it broadcast at the end of the previous epoch (honest: its refined position
and covariance; malicious: an attack); each honest UAV's node refines. Malicious UAVs run no node
(their refined columns are NaN).

Two estimator backends give the same tables: ``gtsam`` steps one ``fg_refine.UavNode`` per UAV
(the GTSAM graph per UAV and epoch), ``batch`` steps all UAVs of all runs together with
``fg_refine.swarm.SwarmNodes`` (the vectorised solver).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

import fg_refine as fr
from fg_refine.swarm import MODE_CODES, Candidates, SwarmNodes

from .adversary import make_attack
from .scenario import Scenario
from .world import DENSE_DISCOVERY_MAX, RunDraws, links_within, range_sigma, reflect

if TYPE_CHECKING:  # pandas is imported where a frame is made: pool workers start without it
    import pandas as pd

__all__ = ["run", "run_many_lockstep", "run_many_arrays", "frame_of", "COLUMNS", "BACKENDS",
           "node_config"]

#: Estimator backends of the run loop.
BACKENDS = ("gtsam", "batch")

#: The tidy columns of a run: metres, m^2, seconds; NaN where a value does not exist.
COLUMNS = {
    "run": "run index within an experiment (0 for a single run)",
    "seed": "the seed of this run",
    "epoch": "epoch index t",
    "uav": "UAV index",
    "honest": "False for malicious UAVs",
    "cold": "in its cold-start phase (cold window or cohort outage)",
    "cohort": "member of the cold-start cohort (no fix before fixes.cohort_epochs)",
    "fix_available": "a local fix exists this epoch",
    "mode": "how the node's prior was made: fix, low_confidence or loss ('' for malicious)",
    "truth_x": "true position (m)", "truth_y": "", "truth_z": "",
    "local_x": "local fix (m), NaN when missing", "local_y": "", "local_z": "",
    "baseline_x": "local-only baseline: the latest fix held, initially the initial estimate (m)",
    "baseline_y": "", "baseline_z": "",
    "refined_x": "refined position (m), NaN for malicious UAVs", "refined_y": "", "refined_z": "",
    "local_err": "||local - truth|| (m), NaN when missing",
    "baseline_err": "||baseline - truth|| (m)",
    "refined_err": "||refined - truth|| (m)",
    "refined_trace_m2": "trace of the refined covariance (m^2)",
    "n_neighbours": "UAVs heard this epoch (before selection)",
    "n_used": "neighbours with weight > 0 in the graph",
    "n_flagged": "selected neighbours flagged by trust",
    "n_flagged_malicious": "of those, truly malicious",
    "n_selected": "neighbours checked by trust (those kept by selection; every fresh message "
                  "with NodeConfig.select_unflagged)",
    "n_selected_malicious": "of those, truly malicious",
    "refined_nees": "NEES (p^ - p)^T Sigma^-1 (p^ - p) of the refined state (chi-square, 3 dof "
                    "if consistent)",
    "crlb_trace_m2": "trace of the Cramer-Rao bound at the true geometry: the fix's true "
                     "information plus the ranges to the selected honest neighbours, their "
                     "positions exact (inf when that information is singular)",
    "crlb_nbunc_trace_m2": "the same with each range variance grown by the neighbour's "
                           "broadcast covariance on the line of sight, sigma^2 + u^T Sigma_j u",
}
_MODE_NAMES = np.array(["fix", "low_confidence", "loss", ""], dtype=object)


def node_config(scenario: Scenario) -> fr.NodeConfig:
    """The NodeConfig every honest UAV runs: the preset, trust on or off, the scenario's links."""
    rf = scenario.refine
    base = fr.NodeConfig.paper() if rf.preset == "paper" else fr.NodeConfig()
    trust = base.trust if rf.trust else base.trust.replace(enabled=False)
    if rf.residual_scale:
        trust = trust.replace(residual_scale=rf.residual_scale)
    if rf.trust_flag_rule:
        trust = trust.replace(flag_rule=rf.trust_flag_rule)
    if rf.trust_weight_rule:
        trust = trust.replace(weight_rule=rf.trust_weight_rule)
    for key, field_name in (("trust_lambda", "lam"), ("trust_eta", "eta"),
                            ("trust_initial", "initial"), ("trust_nis_eta", "nis_eta"),
                            ("trust_nis_limit", "nis_limit"),
                            ("trust_mean_limit", "mean_limit"),
                            ("trust_mean_floor_m", "mean_floor_m")):
        if getattr(rf, key) != -1.0:
            trust = trust.replace(**{field_name: float(getattr(rf, key))})
    refine = base.refine
    if rf.kernel:
        refine = refine.replace(kernel=rf.kernel)
    if rf.neighbour_uncertainty:
        refine = refine.replace(neighbour_uncertainty=rf.neighbour_uncertainty)
    if rf.fusion:
        refine = refine.replace(fusion=rf.fusion)
    if rf.unreported_variance_m2 >= 0:
        refine = refine.replace(unreported_variance_m2=float(rf.unreported_variance_m2))
    links = scenario.links
    extra = {"loss_prior": rf.loss_prior} if rf.loss_prior else {}
    if extra.get("loss_prior", base.loss_prior) == "motion":
        # the preset's speed unless the scenario names one; the scenario's epoch length
        extra["default_dt_s"] = scenario.world.dt_s
        if rf.loss_speed_mps > 0:
            extra["loss_speed_mps"] = float(rf.loss_speed_mps)
    for key in ("select_unflagged", "fuse_previous"):
        if getattr(rf, key):
            extra[key] = getattr(rf, key) == "true"
    if rf.trust_reference:
        extra["trust_reference"] = rf.trust_reference
    if rf.motion_model:
        extra["motion_model"] = rf.motion_model
    for key in ("process_speed_mps", "neighbour_speed_mps", "speed_sigma_mps",
                "accel_sigma_mps2", "gamma_boot", "outage_speed_mps",
                "neighbour_covariance_scale"):
        if getattr(rf, key) >= 0:
            extra[key] = float(getattr(rf, key))
    if rf.outage_window >= 0:
        extra["outage_window"] = int(rf.outage_window)
    if extra.get("fuse_previous", base.fuse_previous):
        extra["default_dt_s"] = scenario.world.dt_s
    return base.replace(refine=refine, trust=trust, max_neighbours=links.max_neighbours,
                        min_quality=links.min_quality, max_age_s=links.max_age_s, **extra)


def _cov_diag(scale: np.ndarray, vertical: float) -> np.ndarray:
    """(..., 3, 3) covariances diag(s^2, s^2, (vertical s)^2)."""
    cov = np.zeros((*scale.shape, 3, 3))
    cov[..., 0, 0] = cov[..., 1, 1] = scale**2
    cov[..., 2, 2] = (vertical * scale) ** 2
    return cov


def _trace_inverse(info: np.ndarray) -> np.ndarray:
    """trace(J^-1) per row, in closed form: the sum of J's principal 2x2 minors over det(J); inf
    where J is singular (an unobservable direction: det <= 1e-12 of trace(J)^3)."""
    a, b, c = info[:, 0, 0], info[:, 1, 1], info[:, 2, 2]
    d, e, f = info[:, 0, 1], info[:, 0, 2], info[:, 1, 2]
    minors = (b * c - f * f) + (a * c - e * e) + (a * b - d * d)
    det = a * (b * c - f * f) - d * (d * c - f * e) + e * (d * f - b * e)
    scale = (a + b + c) ** 3
    singular = det <= 1e-12 * np.maximum(scale, 1e-300)
    return np.where(singular, np.inf, minors / np.where(singular, 1.0, det))


def _crlb(truth, fix_available, fix_cov, honest_sel, nb_truth, nb_cov, scenario):
    """Cramer-Rao bounds (trace, m^2) of each UAV's problem at the true geometry.

    J = Sigma_fix^-1 (if the fix exists; its true covariance) + sum_j u_j u_j^T / v_j over the
    selected honest neighbours, u_j the unit vector j -> i at the true positions, v_j = sigma_j^2
    (positions exact) or sigma_j^2 + u_j^T Sigma_j u_j (the neighbour's broadcast covariance).
    """
    b = truth.shape[0]
    info = np.zeros((b, 3, 3))
    if fix_available.any():
        info[fix_available] = np.linalg.inv(fix_cov[fix_available])
    diff = truth[:, None, :] - nb_truth
    dist = np.sqrt(np.einsum("bkd,bkd->bk", diff, diff))
    use = honest_sel & (dist > 0.0)
    u = diff / np.where(use, dist, 1.0)[..., None]
    var = range_sigma(dist, scenario) ** 2
    proj = np.einsum("bki,bkij,bkj->bk", u, nb_cov, u)
    pairs = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
    out = []
    for w in (np.where(use, 1.0 / var, 0.0), np.where(use, 1.0 / (var + proj), 0.0)):
        j = info.copy()
        for r, c in pairs:  # J += sum_k w_k u_k u_k^T, one component at a time
            term = (w * u[..., r] * u[..., c]).sum(axis=1)
            j[:, r, c] += term
            if r != c:
                j[:, c, r] += term
        out.append(_trace_inverse(j))
    return out[0], out[1]


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise fr.FgRefineError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def run(scenario: Scenario, seed: int, run_index: int = 0, messages: list | None = None,
        backend: str = "gtsam", cramer_rao: bool = True) -> pd.DataFrame:
    """Simulate one run and return its tidy rows (``COLUMNS``), epoch-major, UAV-minor.

    ``messages``: if a list is given, one dict per message an honest UAV received is appended to
    it (run, epoch, uav, neighbour, malicious, true_range_m, range_m, range_sigma_m, quality, the
    reported position ``reported_x/y/z`` and the sender's ``truth_x/y/z``), for inspection.
    ``cramer_rao=False`` skips the Cramer-Rao bounds (their columns stay NaN; about 15 % faster).
    """
    return run_many_lockstep(scenario, [seed], run_offset=run_index, messages=messages,
                             backend=backend, cramer_rao=cramer_rao)


class _Links:
    """Link quality of every heard ordered pair of one epoch, for one run."""

    def __init__(self, scenario: Scenario) -> None:
        self.lk = scenario.links
        self.prr: dict[tuple[int, int], fr.PrrWindow] = {}

    def quality(self, i, j, dist, rng) -> tuple[np.ndarray, np.ndarray]:
        """(q, arrived) per pair. Linear: q = max(0, 1 - d / R), all arrive. RSSI: eq. 3."""
        lk = self.lk
        if lk.model == "linear":
            return np.maximum(0.0, 1.0 - dist / lk.radius_m), np.ones(dist.shape, dtype=bool)
        shadow = rng.normal(0.0, 1.0, dist.shape)
        rssi = (lk.rssi_1m_dbm - 10.0 * lk.path_loss_exponent * np.log10(np.maximum(dist, 0.1))
                + lk.shadowing_db * shadow)
        arrived = rssi >= lk.sensitivity_dbm
        q = np.zeros(dist.shape)
        for k in range(dist.size):
            window = self.prr.setdefault((int(i[k]), int(j[k])), fr.PrrWindow(lk.prr_window))
            window.record(1, int(arrived[k]))
            if arrived[k]:
                q[k] = fr.link_quality(
                    fr.rssi_quality(float(rssi[k]), lk.rssi_floor_dbm, lk.rssi_ceiling_dbm),
                    window.prr, lk.alpha)
        return q, arrived


def _pairs(pos: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(run, i, j) of every ordered in-range pair of every run, sorted by (run, i, j)."""
    r_count, n, _ = pos.shape
    if n <= DENSE_DISCOVERY_MAX:
        diff = pos[:, :, None, :] - pos[:, None, :, :]
        near = np.einsum("rijk,rijk->rij", diff, diff) <= radius_m * radius_m
        near[:, np.arange(n), np.arange(n)] = False
        return np.nonzero(near)
    parts = [links_within(pos[r], radius_m) for r in range(r_count)]
    run_of = np.concatenate([np.full(p[0].shape, r) for r, p in enumerate(parts)])
    return run_of, np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def run_many_lockstep(scenario: Scenario, seeds: Sequence[int], run_offset: int = 0,
                      messages: list | None = None, backend: str = "batch",
                      cramer_rao: bool = True, world=None) -> pd.DataFrame:
    """Simulate ``len(seeds)`` runs of one scenario stepped together; run r uses ``seeds[r]``
    and gets run index ``run_offset + r``. The rows equal those of ``run`` for each seed.
    (``frame_of`` of :func:`run_many_arrays`, which takes the same arguments.)
    """
    return frame_of(run_many_arrays(scenario, seeds, run_offset, messages, backend, cramer_rao,
                                    world))


def frame_of(arrays: dict[str, np.ndarray]) -> pd.DataFrame:
    """The tidy rows (``COLUMNS``, run-major, then epoch, then UAV) of ``run_many_arrays``."""
    import pandas as pd

    frame = pd.DataFrame({name: arrays[name].reshape(-1) for name in COLUMNS})
    for name in ("run", "seed", "epoch", "uav"):
        frame[name] = frame[name].astype(np.int64)
    for name in ("honest", "cold", "cohort", "fix_available"):
        frame[name] = frame[name].astype(bool)
    frame["mode"] = _MODE_NAMES[arrays["mode"].reshape(-1)].astype(str)
    return frame


def run_many_arrays(scenario: Scenario, seeds: Sequence[int], run_offset: int = 0,
                    messages: list | None = None, backend: str = "batch",
                    cramer_rao: bool = True, world=None) -> dict[str, np.ndarray]:
    """:func:`run_many_lockstep` before it becomes a table: one (R, T, N) array per name of
    ``COLUMNS`` (R runs, T epochs, N UAVs; float, NaN where a value does not exist, ``mode`` int8
    codes of MODE_CODES with 3 for malicious UAVs).

    ``world``: a recorded world (``sim.realdata.RecordedWorld``) instead of the simulated
    motion and ranging: its ``truth`` (T, N, 3) m is every run's truth and ``ranges(t)`` gives
    the measured ranges of epoch t; the scenario's world section must match its shape, and the
    scenario still supplies the fixes, links, adversary and estimator. Each seed then draws its
    own fixes, initial states and attackers over the same recording."""
    if not isinstance(scenario, Scenario):
        raise fr.FgRefineError(f"scenario must be a sim.Scenario, got {scenario!r}")
    if backend not in BACKENDS:
        raise fr.FgRefineError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    seeds = [_check_seed(s) for s in seeds]
    if not seeds:
        raise fr.FgRefineError("seeds must not be empty")
    w, fx, lk = scenario.world, scenario.fixes, scenario.links
    n, epochs, dt, r_count = w.n_uavs, w.epochs, w.dt_s, len(seeds)
    if world is not None and world.truth.shape != (epochs, n, 3):
        raise fr.FgRefineError(
            f"the recorded world has truth of shape {world.truth.shape}; the scenario's world "
            f"section asks for ({epochs}, {n}, 3) (epochs, n_uavs, 3)")
    draws = [RunDraws(scenario, s) for s in seeds]
    attacks = [make_attack(scenario.adversary) for _ in seeds]
    links = [_Links(scenario) for _ in seeds]
    config = node_config(scenario)
    # only these options read the covariances that neighbours broadcast
    uses_nb_cov = (config.refine.neighbour_uncertainty != "exact"
                   or config.trust.residual_scale == "full")

    pos = np.stack([d.truth0 for d in draws])            # (R, N, 3)
    vel = np.stack([d.velocity0 for d in draws])
    scale = np.stack([d.scale for d in draws])           # (R, N)
    malicious = np.stack([d.malicious for d in draws])
    honest = ~malicious
    cohort = np.stack([d.cohort for d in draws])
    init = np.stack([d.initial for d in draws])
    if world is not None:  # the same initial errors, around the recorded start
        pos = np.repeat(world.truth[0][None], r_count, axis=0)
        init = init - np.stack([d.truth0 for d in draws]) + pos
    init_cov = _cov_diag(scale, fx.vertical_factor)
    accel = np.stack([d.accel for d in draws])           # (R, T, N, 3)
    fix_noise = np.stack([d.fix_noise for d in draws])
    loss_u = np.stack([d.loss_u for d in draws])

    b = r_count * n
    flat_honest = honest.reshape(b)
    if backend == "batch":
        swarm = SwarmNodes(config, init.reshape(b, 3), init_cov.reshape(b, 3, 3), id_space=n)
    else:
        nodes = [fr.UavNode(config, initial=fr.Prior(init.reshape(b, 3)[k],
                                                     init_cov.reshape(b, 3, 3)[k]))
                 if flat_honest[k] else None for k in range(b)]
    broadcast_pos = init.copy()
    broadcast_cov = init_cov.copy()
    baseline = init.copy()

    shape = (r_count, epochs, n)
    out = {name: np.full(shape, np.nan) for name in COLUMNS if name != "mode"}
    out["mode"] = np.full(shape, 3, dtype=np.int8)
    tt = np.arange(epochs)
    out["run"][:] = (run_offset + np.arange(r_count))[:, None, None]
    out["seed"][:] = np.array(seeds, dtype=float)[:, None, None]
    out["epoch"][:] = tt[None, :, None]
    out["uav"][:] = np.arange(n)[None, None, :]
    out["honest"][:] = honest[:, None, :]
    out["cohort"][:] = cohort[:, None, :]

    sensed = fx.velocity_sigma_mps > 0
    if sensed:
        vel_noise = np.stack([d.velocity_noise for d in draws])      # (R, T, N, 3)
        vel_cov = np.broadcast_to(fx.velocity_sigma_mps**2 * np.eye(3), (b, 3, 3))
    for t in range(epochs):
        prev_pos = pos.copy() if sensed and world is not None else None
        if world is None:
            vel += accel[:, t]
            np.clip(vel, -scenario.motion.speed_clip_mps, scenario.motion.speed_clip_mps,
                    out=vel)
            pos += vel * dt
            reflect(pos, vel, w.box_m)
        else:
            pos = np.repeat(world.truth[t][None], r_count, axis=0)
        if sensed:  # the velocity of this epoch's motion, as the sensor reads it
            true_vel = vel if world is None else (pos - prev_pos) / dt
            measured_vel = (true_vel + fx.velocity_sigma_mps * vel_noise[:, t]).reshape(b, 3)
        cold_window = t < fx.cold_epochs
        s_eff = scale * (fx.cold_factor if cold_window else 1.0)
        fix_pos = pos + fix_noise[:, t] * np.stack([s_eff, s_eff, fx.vertical_factor * s_eff], -1)
        fix_cov = _cov_diag(s_eff, fx.vertical_factor)
        missing = ((loss_u[:, t] < fx.loss_probability) & (t >= fx.cold_epochs)) | \
            (cohort & (t < fx.cohort_epochs))
        available = ~missing
        cold = cold_window | (cohort & (t < fx.cohort_epochs))
        baseline = np.where(available[..., None], fix_pos, baseline)

        # Messages: every ordered in-range pair, per run, in (run, i, j) order.
        if world is None:
            run_of, i, j = _pairs(pos, lk.radius_m)
        else:  # the recorded pairs of this epoch, the same in every run
            wi, wj, w_range, w_sigma = world.ranges(t)
            run_of = np.repeat(np.arange(r_count), wi.size)
            i, j = np.tile(wi, r_count), np.tile(wj, r_count)
        diff = pos[run_of, i] - pos[run_of, j]
        dist = np.sqrt(np.einsum("pk,pk->p", diff, diff))
        per_run = np.bincount(run_of, minlength=r_count)
        if world is None:
            sig = range_sigma(dist, scenario)
            noise = np.concatenate([d.rng["ranging"].normal(0.0, 1.0, per_run[r])
                                    for r, d in enumerate(draws)])
            noisy = np.maximum(dist + noise * sig, 0.0)
        else:
            sig, noisy = np.tile(w_sigma, r_count), np.tile(w_range, r_count)
        spoof_pos = np.empty((r_count, n, 3))
        spoof_cov = None
        has_cov = np.zeros(r_count, dtype=bool)  # runs whose attack reports a covariance
        to_bad = malicious[run_of, j]
        bounds = np.concatenate([[0], np.cumsum(per_run)])
        for r, d in enumerate(draws):
            sp, sc = attacks[r].broadcast(t, pos[r], malicious[r], d.rng["adversary_noise"])
            spoof_pos[r] = sp
            if sc is not None:
                if spoof_cov is None:
                    spoof_cov = np.repeat(np.eye(3)[None, None], r_count, 0).repeat(n, 1)
                spoof_cov[r] = sc
                has_cov[r] = True
            if attacks[r].tampers_ranges:  # ranges measured to its UAVs (pairs sorted by run)
                lo, hi = bounds[r], bounds[r + 1]
                hit = lo + np.flatnonzero(to_bad[lo:hi])
                if hit.size:
                    noisy[hit] = attacks[r].ranges(t, noisy[hit], d.rng["adversary_noise"])
        n_heard = np.bincount(run_of * n + i, minlength=b).reshape(r_count, n)
        if lk.model == "linear":
            q = np.maximum(0.0, 1.0 - dist / lk.radius_m)
            arrived = np.ones(dist.shape, dtype=bool)
        else:
            q = np.empty(dist.shape)
            arrived = np.empty(dist.shape, dtype=bool)
            for r, d in enumerate(draws):
                sl = slice(bounds[r], bounds[r + 1])
                q[sl], arrived[sl] = links[r].quality(i[sl], j[sl], dist[sl], d.rng["links"])
        keep = arrived & honest[run_of, i]
        run_of, i, j, dist, sig, noisy, q = (x[keep] for x in (run_of, i, j, dist, sig, noisy, q))
        bad = malicious[run_of, j]
        rep_pos = np.where(bad[:, None], spoof_pos[run_of, j], broadcast_pos[run_of, j])
        rep_cov = broadcast_cov[run_of, j]
        if spoof_cov is not None:
            rep_cov = np.where(bad[:, None, None], spoof_cov[run_of, j], rep_cov)
        no_cov = bad & ~has_cov[run_of]  # senders that report no covariance
        recv, send, rng_m, sig_m, q_m = run_of * n + i, j, noisy, sig, q
        if messages is not None:
            for k in range(i.size):
                messages.append({
                    "run": run_offset + int(run_of[k]), "epoch": t, "uav": int(i[k]),
                    "neighbour": int(j[k]), "malicious": bool(bad[k]),
                    "true_range_m": float(dist[k]), "range_m": float(noisy[k]),
                    "range_sigma_m": float(sig[k]), "quality": float(q[k]),
                    "reported_x": rep_pos[k, 0], "reported_y": rep_pos[k, 1],
                    "reported_z": rep_pos[k, 2], "truth_x": pos[run_of[k], j[k], 0],
                    "truth_y": pos[run_of[k], j[k], 1], "truth_z": pos[run_of[k], j[k], 2],
                })
        counts = np.bincount(recv, minlength=b)
        width = max(1, int(counts.max()) if counts.size else 1)
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        slot = np.arange(recv.size) - start[recv]
        stamp = (t - 1) * dt
        now = t * dt

        flat_fix_pos = fix_pos.reshape(b, 3)
        flat_fix_cov = fix_cov.reshape(b, 3, 3)
        flat_avail = available.reshape(b)
        low = np.full(b, bool(cold_window and fx.cold_low_confidence))
        if backend == "batch":
            ids = np.full((b, width), -1, dtype=np.int64)
            ids[recv, slot] = send
            c_pos = np.zeros((b, width, 3))
            c_pos[recv, slot] = rep_pos
            c_rng = np.zeros((b, width))
            c_rng[recv, slot] = rng_m
            c_sig = np.ones((b, width))
            c_sig[recv, slot] = sig_m
            c_q = np.zeros((b, width))
            c_q[recv, slot] = q_m
            c_stamp = np.full((b, width), stamp)
            c_cov = None
            if uses_nb_cov:
                c_cov = np.full((b, width, 3, 3), np.nan)
                c_cov[recv, slot] = np.where(no_cov[:, None, None], np.nan, rep_cov)
            # malicious rows have no candidates: they are "lonely" and cost nothing
            step = swarm.step(flat_avail, flat_fix_pos, flat_fix_cov, low,
                              Candidates(ids, c_pos, c_rng, c_sig, c_q, c_stamp, c_cov), now=now,
                              velocity=measured_vel if sensed else None,
                              velocity_cov=vel_cov if sensed else None)
            ref_pos, ref_cov, mode = step.position, step.covariance, step.mode
            n_used = step.n_used
            flagged_ids = np.where(step.checked_flagged, step.checked, -1)
            checked_ids = step.checked
            selected_ids = step.selected
        else:
            ref_pos = np.full((b, 3), np.nan)
            ref_cov = np.full((b, 3, 3), np.nan)
            mode = np.full(b, 3, dtype=np.int8)
            n_used = np.zeros(b, dtype=np.int64)
            flagged_ids = np.full((b, width), -1, dtype=np.int64)
            checked_ids = np.full((b, width), -1, dtype=np.int64)
            selected_ids = np.full((b, lk.max_neighbours), -1, dtype=np.int64)
            bounds = np.concatenate([[0], np.cumsum(counts)])
            for k in np.flatnonzero(flat_honest):
                lo, hi = bounds[k], bounds[k + 1]
                nbs = [fr.Neighbour(int(send[m]), rep_pos[m], float(rng_m[m]), float(sig_m[m]),
                                    float(q_m[m]), covariance=None if no_cov[m] else rep_cov[m],
                                    stamp=stamp) for m in range(lo, hi)]
                fix = fr.Prior(flat_fix_pos[k], flat_fix_cov[k], low_confidence=bool(low[k])) \
                    if flat_avail[k] else None
                st = nodes[k].step(fix, nbs, now=now, velocity=fr.Velocity(
                    measured_vel[k], vel_cov[k]) if sensed else None)
                ref_pos[k] = st.state.position
                ref_cov[k] = st.state.covariance
                mode[k] = MODE_CODES[st.mode]
                n_used[k] = len(st.state.used)
                for slot_k, fid in enumerate(sorted(st.flagged)):
                    flagged_ids[k, slot_k] = fid
                selected_ids[k, :len(st.selected)] = st.selected
                checked_ids[k, :len(st.checked)] = st.checked

        ref_pos = ref_pos.reshape(r_count, n, 3)
        ref_cov = ref_cov.reshape(r_count, n, 3, 3)
        h = honest
        new_pos = np.where(h[..., None], ref_pos, broadcast_pos)
        new_cov = np.where(h[..., None, None], ref_cov, broadcast_cov)

        o = {name: out[name][:, t] for name in out}
        o["cold"][:] = cold
        o["fix_available"][:] = available
        o["mode"][:] = np.where(h, mode.reshape(r_count, n), 3)
        for axis, c in enumerate("xyz"):
            o[f"truth_{c}"][:] = pos[..., axis]
            o[f"local_{c}"][:] = np.where(available, fix_pos[..., axis], np.nan)
            o[f"baseline_{c}"][:] = baseline[..., axis]
            o[f"refined_{c}"][:] = np.where(h, ref_pos[..., axis], np.nan)
        o["local_err"][:] = np.where(available, np.linalg.norm(fix_pos - pos, axis=-1), np.nan)
        o["baseline_err"][:] = np.linalg.norm(baseline - pos, axis=-1)
        o["refined_err"][:] = np.where(h, np.linalg.norm(ref_pos - pos, axis=-1), np.nan)
        o["refined_trace_m2"][:] = np.where(h, np.trace(ref_cov, axis1=-2, axis2=-1), np.nan)
        o["n_neighbours"][:] = n_heard
        flagged_valid = flagged_ids >= 0
        run_idx = np.repeat(np.arange(r_count), n)
        flagged_bad = flagged_valid & malicious[run_idx[:, None], np.maximum(flagged_ids, 0)]
        o["n_used"][:] = np.where(h, n_used.reshape(r_count, n), np.nan)
        o["n_flagged"][:] = np.where(h, flagged_valid.sum(1).reshape(r_count, n), np.nan)
        o["n_flagged_malicious"][:] = np.where(h, flagged_bad.sum(1).reshape(r_count, n), np.nan)
        chk_valid = checked_ids >= 0
        chk_bad = chk_valid & malicious[run_idx[:, None], np.maximum(checked_ids, 0)]
        o["n_selected"][:] = np.where(h, chk_valid.sum(1).reshape(r_count, n), np.nan)
        o["n_selected_malicious"][:] = np.where(h, chk_bad.sum(1).reshape(r_count, n), np.nan)
        sel_valid = selected_ids >= 0
        sel = np.maximum(selected_ids, 0)
        sel_bad = sel_valid & malicious[run_idx[:, None], sel]
        err = (ref_pos - pos).reshape(b, 3)
        safe_cov = np.where(flat_honest[:, None, None], ref_cov.reshape(b, 3, 3), np.eye(3))
        try:
            whitened = np.linalg.solve(safe_cov, err[..., None])[..., 0]
        except np.linalg.LinAlgError:  # a numerically singular covariance somewhere
            whitened = np.einsum("bij,bj->bi", np.linalg.pinv(safe_cov), err)
        nees = np.einsum("bi,bi->b", err, whitened)
        o["refined_nees"][:] = np.where(h, nees.reshape(r_count, n), np.nan)
        if cramer_rao:
            crlb, crlb_unc = _crlb(pos.reshape(b, 3), flat_avail, flat_fix_cov,
                                   sel_valid & ~sel_bad, pos[run_idx[:, None], sel],
                                   broadcast_cov[run_idx[:, None], sel], scenario)
            o["crlb_trace_m2"][:] = np.where(h, crlb.reshape(r_count, n), np.nan)
            o["crlb_nbunc_trace_m2"][:] = np.where(h, crlb_unc.reshape(r_count, n), np.nan)
        broadcast_pos, broadcast_cov = new_pos, new_cov
    return out
