"""One simulated run: ``run(scenario, seed)`` steps one ``fg_refine.UavNode`` per UAV through the
epochs and returns one tidy row per (epoch, UAV).

Per epoch t (paper-scenario.md): the truth moves; each UAV gets its fix (cold start, losses,
cohort outages); every UAV hears each other UAV within the link radius, with the range measured
to it and the state it broadcast at the end of the previous epoch (honest: its refined position
and covariance; malicious: an attack); each honest UAV's node refines. Malicious UAVs run no node
(their refined columns are NaN). Columns: see ``COLUMNS``.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

import fg_refine as fr

from .adversary import make_attack
from .scenario import Scenario
from .world import Truth, range_sigma, streams

__all__ = ["run", "COLUMNS", "node_config"]

#: The tidy columns of ``run``: metres, m^2, seconds; NaN where a value does not exist.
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
}


def node_config(scenario: Scenario) -> fr.NodeConfig:
    """The NodeConfig every honest UAV runs: the preset, trust on or off, the scenario's links."""
    base = fr.NodeConfig.paper() if scenario.refine.preset == "paper" else fr.NodeConfig()
    trust = base.trust if scenario.refine.trust else base.trust.replace(enabled=False)
    links = scenario.links
    return base.replace(trust=trust, max_neighbours=links.max_neighbours,
                        min_quality=links.min_quality, max_age_s=links.max_age_s)


def _cov_diag(scale: np.ndarray, vertical: float) -> np.ndarray:
    """(N, 3, 3) covariances diag(s^2, s^2, (vertical s)^2)."""
    n = scale.shape[0]
    cov = np.zeros((n, 3, 3))
    cov[:, 0, 0] = cov[:, 1, 1] = scale**2
    cov[:, 2, 2] = (vertical * scale) ** 2
    return cov


def run(scenario: Scenario, seed: int, run_index: int = 0,
        messages: list | None = None) -> pd.DataFrame:
    """Simulate one run and return its tidy rows (``COLUMNS``), epoch-major, UAV-minor.

    ``messages``: if a list is given, one dict per message an honest UAV received is appended to
    it (epoch, uav, neighbour, malicious, true_range_m, range_m, range_sigma_m, quality,
    reported position ``reported_x/y/z`` and the sender's ``truth_x/y/z``), for inspection.
    """
    if not isinstance(scenario, Scenario):
        raise fr.FgRefineError(f"scenario must be a sim.Scenario, got {scenario!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise fr.FgRefineError(f"seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    rng = streams(seed)
    w, fx, lk, adv = scenario.world, scenario.fixes, scenario.links, scenario.adversary
    n, epochs, dt = w.n_uavs, w.epochs, w.dt_s

    truth = Truth.initial(scenario, rng["motion"])
    scale = rng["scales"].uniform(fx.scale_min_m, fx.scale_max_m, n)
    n_bad = int(round(adv.fraction * n))
    malicious = np.zeros(n, dtype=bool)
    malicious[rng["adversary_choice"].choice(n, size=n_bad, replace=False)] = True
    honest = ~malicious
    cohort = np.zeros(n, dtype=bool)
    if fx.cohort_size:
        cohort[rng["cohort"].choice(n, size=min(fx.cohort_size, n), replace=False)] = True

    # The state before epoch 0: truth + N(0, s^2) per axis, covariance diag(s^2, s^2, (1.5 s)^2).
    init_pos = truth.position + rng["initial"].normal(0.0, 1.0, (n, 3)) * scale[:, None]
    init_cov = _cov_diag(scale, fx.vertical_factor)
    config = node_config(scenario)
    nodes = [fr.UavNode(config, initial=fr.Prior(init_pos[i], init_cov[i])) if honest[i] else None
             for i in range(n)]
    baseline = init_pos.copy()
    broadcast_pos = init_pos.copy()
    broadcast_cov = init_cov.copy()
    prr = {}

    rows = {name: np.empty(epochs * n, dtype=object if name == "mode" else float)
            for name in COLUMNS}
    radius = lk.radius_m
    attack = make_attack(adv)
    for t in range(epochs):
        truth.step(scenario, rng["motion"])
        p_true = truth.position
        cold_window = t < fx.cold_epochs
        s_eff = scale * (fx.cold_factor if cold_window else 1.0)
        noise = rng["fix_noise"].normal(0.0, 1.0, (n, 3))
        fix_pos = p_true + noise * np.column_stack([s_eff, s_eff, fx.vertical_factor * s_eff])
        fix_cov = _cov_diag(s_eff, fx.vertical_factor)
        lost = rng["loss"].random(n) < fx.loss_probability
        missing = (lost & (t >= fx.cold_epochs)) | (cohort & (t < fx.cohort_epochs))
        cold = cold_window | (cohort & (t < fx.cohort_epochs))

        diff = p_true[:, None, :] - p_true[None, :, :]
        dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
        sig = range_sigma(dist, scenario)
        ranges = np.maximum(dist + rng["ranging"].normal(0.0, 1.0, (n, n)) * sig, 0.0)
        spoof_pos, spoof_cov = attack.broadcast(p_true, malicious, rng["adversary_noise"])
        shadow = rng["links"].normal(0.0, 1.0, (n, n)) if lk.model == "rssi" else None
        stamp = (t - 1) * dt
        now = t * dt

        new_pos = broadcast_pos.copy()
        new_cov = broadcast_cov.copy()
        for i in range(n):
            k = t * n + i
            rows["run"][k], rows["seed"][k] = run_index, seed
            rows["epoch"][k], rows["uav"][k] = t, i
            rows["honest"][k], rows["cold"][k] = honest[i], cold[i]
            rows["cohort"][k] = cohort[i]
            rows["fix_available"][k] = not missing[i]
            rows["truth_x"][k], rows["truth_y"][k], rows["truth_z"][k] = p_true[i]
            if missing[i]:
                fix = None
                rows["local_x"][k] = rows["local_y"][k] = rows["local_z"][k] = math.nan
                rows["local_err"][k] = math.nan
            else:
                baseline[i] = fix_pos[i]
                rows["local_x"][k], rows["local_y"][k], rows["local_z"][k] = fix_pos[i]
                rows["local_err"][k] = float(np.linalg.norm(fix_pos[i] - p_true[i]))
                fix = fr.Prior(fix_pos[i], fix_cov[i],
                               low_confidence=bool(cold_window and fx.cold_low_confidence))
            rows["baseline_x"][k], rows["baseline_y"][k], rows["baseline_z"][k] = baseline[i]
            rows["baseline_err"][k] = float(np.linalg.norm(baseline[i] - p_true[i]))
            heard = [j for j in range(n) if j != i and dist[i, j] <= radius]
            if malicious[i]:
                rows["mode"][k] = ""
                for name in ("refined_x", "refined_y", "refined_z", "refined_err",
                             "refined_trace_m2", "n_used", "n_flagged", "n_flagged_malicious"):
                    rows[name][k] = math.nan
                rows["n_neighbours"][k] = len(heard)
                continue
            nbs = []
            for j in heard:
                if lk.model == "linear":
                    q = max(0.0, 1.0 - dist[i, j] / radius)
                else:
                    rssi = (lk.rssi_1m_dbm - 10.0 * lk.path_loss_exponent
                            * math.log10(max(dist[i, j], 0.1)) + lk.shadowing_db * shadow[i, j])
                    window = prr.setdefault((i, j), fr.PrrWindow(lk.prr_window))
                    arrived = rssi >= lk.sensitivity_dbm
                    window.record(1, int(arrived))
                    if not arrived:
                        continue
                    q = fr.link_quality(
                        fr.rssi_quality(rssi, lk.rssi_floor_dbm, lk.rssi_ceiling_dbm),
                        window.prr, lk.alpha)
                if malicious[j]:
                    pos = spoof_pos[j]
                    cov = None if spoof_cov is None else spoof_cov[j]
                else:
                    pos, cov = broadcast_pos[j], broadcast_cov[j]
                nbs.append(fr.Neighbour(j, pos, float(ranges[i, j]), float(sig[i, j]), q,
                                        covariance=cov, stamp=stamp))
                if messages is not None:
                    messages.append({
                        "epoch": t, "uav": i, "neighbour": j, "malicious": bool(malicious[j]),
                        "true_range_m": float(dist[i, j]), "range_m": float(ranges[i, j]),
                        "range_sigma_m": float(sig[i, j]), "quality": q,
                        "reported_x": pos[0], "reported_y": pos[1], "reported_z": pos[2],
                        "truth_x": p_true[j, 0], "truth_y": p_true[j, 1], "truth_z": p_true[j, 2],
                    })
            step = nodes[i].step(fix, nbs, now=now)
            st = step.state
            new_pos[i] = st.position
            new_cov[i] = st.covariance
            rows["mode"][k] = step.mode
            rows["refined_x"][k], rows["refined_y"][k], rows["refined_z"][k] = st.position
            rows["refined_err"][k] = float(np.linalg.norm(st.position - p_true[i]))
            rows["refined_trace_m2"][k] = float(np.trace(st.covariance))
            rows["n_neighbours"][k] = len(heard)
            rows["n_used"][k] = len(st.used)
            rows["n_flagged"][k] = len(step.flagged)
            rows["n_flagged_malicious"][k] = sum(1 for j in step.flagged if malicious[j])
        broadcast_pos, broadcast_cov = new_pos, new_cov

    frame = pd.DataFrame(rows)
    for name in ("run", "seed", "epoch", "uav"):
        frame[name] = frame[name].astype(np.int64)
    for name in ("honest", "cold", "cohort", "fix_available"):
        frame[name] = frame[name].astype(bool)
    frame["mode"] = frame["mode"].astype(str)
    return frame
