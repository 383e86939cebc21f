"""Simulated runs: ``run(scenario, seed)`` for one, ``run_many_lockstep(scenario, seeds)`` for many
stepped together. Both return one tidy row per (run, epoch, UAV) with the columns ``COLUMNS``.

Per epoch t the world (sim.epoch.SimWorld) gives plain arrays: truth, fixes and the messages
each honest UAV heard; the messages become each receiver's candidate row
(``fg_refine.Candidates``); one ``fg_refine.SwarmNodes`` over every UAV of every run refines
(malicious UAVs run no node: their refined columns are NaN); a column writer fills the tidy
arrays. The backends are the node's solver engines and give the same tables: ``batch`` (the
default: numpy, all UAVs at once), ``compiled`` (the same driver in machine code,
fg_refine.compiled: the same bits; no faster inside a simulation, docs/benchmarks.md) and
``gtsam`` (one GTSAM graph per UAV and epoch).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

import fg_refine as fr

from .bound import POSTERIOR_BOUND_MAX_UAVS, PosteriorBound
from .epoch import Epoch, SimWorld, fix_broadcast, motion_rms_mps
from .scenario import (
    CENTRALIZED_PRESETS,
    CENTRALIZED_VIEW,
    NODELESS_PRESETS,
    Scenario,
    ScenarioError,
)
from .world import range_sigma

if TYPE_CHECKING:  # pandas is imported where a frame is made: pool workers start without it
    import pandas as pd

__all__ = ["run", "run_many_lockstep", "run_many_arrays", "frame_of", "COLUMNS", "BACKENDS",
           "node_config", "footprint", "check_footprint", "check_backend", "platform_accel_sigma"]

#: Estimator backends of the run loop.
BACKENDS = ("batch", "compiled", "gtsam")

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
    "own_fix_attacked": "an own-fix attack (gnss-*) spoofs or jams this UAV's fix this epoch",
    "own_fix_suspect": "the node treats this UAV's own fix as suspect this epoch "
                       "(fg_refine.integrity; False for malicious UAVs, which run no node)",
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
    "pcrlb_trace_m2": "trace of the posterior Cramer-Rao bound of this UAV's position over time "
                      "(sim.bound): every honest fix and every range among honest UAVs up to "
                      "this epoch, and the motion, at the true states, for the whole swarm "
                      "jointly (NaN above sim.bound.POSTERIOR_BOUND_MAX_UAVS UAVs)",
}
#: The mode column's names by code: fg_refine.MODES, then "" (code -1) for a UAV without a node.
_MODE_NAMES = np.array([*fr.MODES, ""], dtype=object)
#: The mode code of a malicious UAV (it runs no node).
NO_NODE = -1


def node_config(scenario: Scenario) -> fr.NodeConfig:
    """The NodeConfig every honest UAV runs (``Refine.node_config``: the preset, its
    overrides, trust on or off, the scenario's links and epoch length)."""
    return scenario.refine.node_config(scenario.links, scenario.world.dt_s)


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


#: Measured cost of one UAV-epoch (docs/benchmarks.md, 2 cores): seconds by engine (the node's
#: three, and the centralized presets' smoother), and bytes of the tidy arrays plus the epoch's
#: working arrays per candidate message.
SECONDS_PER_UAV_EPOCH = {"compiled": 1e-5, "batch": 1e-5, "gtsam": 5e-4, "centralized": 2.5e-3,
                         "joint": 3e-4}
#: The joint node's peak memory per UAV (bytes): its (10 (k + 1))^2 covariance and the range
#: update's temporaries (measured 180 KB a UAV between 1,000 and 4,000 UAVs with k = 6,
#: docs/benchmarks.md).
JOINT_BYTES_PER_UAV = 2e5
#: The centre's cost with correlated fixes against white ones: each differenced fix is a
#: gtsam.CustomFactor whose error is a Python callback (4 realistic runs: about 4 s a run
#: against 1.3 s published, docs/benchmarks.md).
CORRELATED_FIX_COST = 3.0
BYTES_PER_UAV_EPOCH = 8 * len(COLUMNS)
BYTES_PER_MESSAGE = 1200


def _memory_bytes() -> int:
    """This machine's physical memory (bytes)."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def footprint(scenario: Scenario, runs: int = 1, backend: str = "batch") -> tuple[float, float]:
    """(bytes, seconds): the memory of simulating ``runs`` runs together and their time, from
    the measured costs above and the expected neighbours of a UAV (the link sphere's share of
    the box, at most N - 1; the all-pairs matrix of small swarms counted too)."""
    w, r = scenario.world, scenario.links.radius_m
    n = w.n_uavs
    share = 1.0 if r >= w.box_m else min(1.0, 4.0 / 3.0 * math.pi * (r / w.box_m) ** 3)
    heard = max(1.0, min(n - 1.0, share * n))
    uav_epochs = float(runs) * w.epochs * n
    per_epoch = float(runs) * n * (3.0 * heard * BYTES_PER_MESSAGE + (n * 24.0 if n <= 200 else 0))
    preset = scenario.refine.preset
    engine = "centralized" if preset in CENTRALIZED_PRESETS else \
        "joint" if preset == "joint" else backend
    # a UAV's own view: n graphs, each with every state and fix but a share of the ranges (the
    # heard view's hold the UAV and those it hears: together as many states as 1 + heard
    # swarm graphs)
    view = CENTRALIZED_VIEW.get(scenario.refine.preset, "swarm")
    graphs, share = {"swarm": (1, 1.0), "own-ranges": (n, 1.0 / n),
                     "neighbourhood": (n, min(1.0, (1.0 + heard) / n)),
                     "heard": (1.0 + heard, 1.0 / n),  # n graphs of (1 + heard) UAVs
                     "heard-neighbourhood": (min(n, 1.0 + heard * (1.0 + heard)),
                                             min(1.0, (1.0 + heard) / n))}[view]
    slower = CORRELATED_FIX_COST if engine == "centralized" and scenario.fixes.correlation_s \
        else 1.0
    if preset == "joint":
        per_epoch += float(runs) * n * JOINT_BYTES_PER_UAV
    return (uav_epochs * BYTES_PER_UAV_EPOCH + per_epoch,
            uav_epochs * SECONDS_PER_UAV_EPOCH[engine] * graphs * slower
            * (1.0 + share * heard / 3.0))


def check_backend(scenario: Scenario, backend: str) -> None:
    """Refuse a backend the scenario's estimator cannot honour: ``backend`` picks the per-UAV
    node's solver engine, and a centralized preset runs no node."""
    if backend not in BACKENDS:
        raise ScenarioError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend != "batch" and scenario.refine.preset in NODELESS_PRESETS:
        raise ScenarioError(
            f"backend={backend!r} selects the per-UAV node's solver engine; preset "
            f"{scenario.refine.preset!r} runs no such node (it has one solver of its own): "
            "leave the backend at its default")


def check_footprint(scenario: Scenario, runs: int = 1, backend: str = "batch") -> None:
    """Refuse, at once and with the estimate, work whose memory exceeds this machine's."""
    need, _ = footprint(scenario, runs, backend)
    have = _memory_bytes()
    if need > have:
        raise fr.FgRefineError(
            f"{runs} run(s) of {scenario.world.n_uavs} UAVs x {scenario.world.epochs} epochs "
            f"need about {need / 2**30:.3g} GiB at once; this machine has "
            f"{have / 2**30:.3g} GiB (use fewer UAVs, epochs or runs per chunk)")


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise fr.FgRefineError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def run(scenario: Scenario, seed: int, run_index: int = 0, messages: list | None = None,
        backend: str = "batch", cramer_rao: bool = True) -> pd.DataFrame:
    """Simulate one run and return its tidy rows (``COLUMNS``), epoch-major, UAV-minor.

    ``messages``: if a list is given, one dict per message an honest UAV received is appended to
    it (run, epoch, uav, neighbour, malicious, true_range_m, range_m, range_sigma_m, quality, the
    reported position ``reported_x/y/z`` and the sender's ``truth_x/y/z``), for inspection.
    ``cramer_rao=False`` skips the Cramer-Rao bounds (their columns stay NaN; about 15 % faster).
    """
    return run_many_lockstep(scenario, [seed], run_offset=run_index, messages=messages,
                             backend=backend, cramer_rao=cramer_rao)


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
    for name in ("honest", "cold", "cohort", "fix_available", "own_fix_attacked",
                 "own_fix_suspect"):
        frame[name] = frame[name].astype(bool)
    frame["mode"] = _MODE_NAMES[arrays["mode"].reshape(-1)].astype(str)
    return frame


def _candidates(ep: Epoch, b: int, with_covariance: bool, lead_s: float = 0.0) -> fr.Candidates:
    """The messages as each receiver's padded candidate row (sender order); ``lead_s``: how far
    ahead of the epoch they were composed the broadcasts are valid (predicted ones: dt)."""
    m = ep.messages
    counts = np.bincount(m.recv, minlength=b)
    width = max(1, int(counts.max()) if counts.size else 1)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(m.recv.size) - start[m.recv]

    def padded(values, fill, dtype=float):
        out = np.full((b, width) + values.shape[1:], fill, dtype=dtype)
        out[m.recv, slot] = values
        return out

    cov = ind = None
    if with_covariance:
        cov = padded(np.where(m.no_cov[:, None, None], np.nan, m.rep_cov), np.nan)
        if m.rep_ind is not None:
            ind = padded(np.where(m.no_cov[:, None, None], np.nan, m.rep_ind), np.nan)
    return fr.Candidates(padded(m.send, -1, np.int64), padded(m.rep_pos, 0.0),
                         padded(m.range_m, 0.0), padded(m.sigma_m, 1.0),
                         padded(m.quality, 0.0), np.full((b, width), ep.stamp + lead_s), cov,
                         independent=ind)


#: The columns every run fills whatever is asked (cheap; the smoother's rewrite reads truth).
_ALWAYS = ("run", "seed", "epoch", "uav", "honest", "cohort", "truth_x", "truth_y", "truth_z")


class _Columns:
    """The (R, T, N) arrays of COLUMNS (or of ``names`` and _ALWAYS), filled epoch by epoch."""

    def __init__(self, world: SimWorld, seeds, epochs: int, run_offset: int,
                 cramer_rao: bool, names=None) -> None:
        r_count, n = world.r_count, world.n
        wanted = set(COLUMNS) if names is None else set(names) | set(_ALWAYS)
        bounds = {"crlb_trace_m2", "crlb_nbunc_trace_m2", "pcrlb_trace_m2"}
        cramer_rao = cramer_rao and bool(bounds & wanted)
        self.world, self.cramer_rao = world, cramer_rao
        self.honest = ~world.malicious
        shape = (r_count, epochs, n)
        out = {name: np.full(shape, np.nan) for name in COLUMNS
               if name != "mode" and name in wanted}
        if "mode" in wanted:
            out["mode"] = np.full(shape, NO_NODE, dtype=np.int8)
        out["run"][:] = (run_offset + np.arange(r_count))[:, None, None]
        out["seed"][:] = np.array(seeds, dtype=float)[:, None, None]
        out["epoch"][:] = np.arange(epochs)[None, :, None]
        out["uav"][:] = np.arange(n)[None, None, :]
        out["honest"][:] = self.honest[:, None, :]
        out["cohort"][:] = world.cohort[:, None, :]
        self.out = out
        self.bound = None
        if cramer_rao and n <= POSTERIOR_BOUND_MAX_UAVS:
            sc = world.scenario
            # the initial states' true errors: N(0, s^2) on every axis (their reported
            # covariance claims (1.5 s)^2 vertically)
            true_initial = world.scale[..., None, None] ** 2 * np.eye(3)
            accel = platform_accel_sigma(sc, world.world) if world.world is not None \
                else sc.motion.accel_sigma_mps / sc.world.dt_s  # the real, Gaussian noise
            self.bound = PosteriorBound(true_initial, sc.motion.init_speed_sigma_mps, accel,
                                        sc.world.dt_s, fr.config.KINEMATIC_SIGMA_M)

    def _counts(self, o, ids: np.ndarray, total: str, bad: str) -> None:
        """How many of each row's ids (-1 pads) there are, and how many are malicious."""
        h, mal = self.honest, self.world.malicious
        r_count, n = h.shape
        valid = ids >= 0
        run_idx = np.repeat(np.arange(r_count), n)
        is_bad = valid & mal[run_idx[:, None], np.maximum(ids, 0)]
        if total in o:
            o[total][:] = np.where(h, valid.sum(1).reshape(r_count, n), np.nan)
        if bad in o:
            o[bad][:] = np.where(h, is_bad.sum(1).reshape(r_count, n), np.nan)

    def write(self, ep: Epoch, step: fr.SwarmStep, broadcast_cov: np.ndarray) -> None:
        """Epoch ep.t's columns from the world and the nodes' step."""
        h, pos = self.honest, ep.truth
        r_count, n = h.shape
        ref_pos = step.position.reshape(r_count, n, 3)
        ref_cov = step.covariance.reshape(r_count, n, 3, 3)
        o = {name: self.out[name][:, ep.t] for name in self.out}

        def put(name, value) -> None:  # value: a function, called only for a wanted column
            if name in o:
                o[name][:] = value()

        put("cold", lambda: ep.cold)
        put("fix_available", lambda: ep.available)
        put("own_fix_attacked", lambda: ep.own_fix_attacked)
        put("own_fix_suspect", lambda: h & step.own_fix_suspect.reshape(r_count, n))
        put("mode", lambda: np.where(h, step.mode.reshape(r_count, n), NO_NODE))
        for axis, c in enumerate("xyz"):
            o[f"truth_{c}"][:] = pos[..., axis]
            put(f"local_{c}", lambda a=axis: np.where(ep.available, ep.fix_pos[..., a], np.nan))
            put(f"baseline_{c}", lambda a=axis: ep.baseline[..., a])
        put("local_err", lambda: np.where(ep.available, np.linalg.norm(ep.fix_pos - pos, axis=-1),
                                          np.nan))
        put("baseline_err", lambda: np.linalg.norm(ep.baseline - pos, axis=-1))
        self._refined(o, pos, ref_pos, ref_cov)
        put("n_neighbours", lambda: ep.n_heard)
        put("n_used", lambda: np.where(h, step.n_used.reshape(r_count, n), np.nan))
        if {"n_flagged", "n_flagged_malicious"} & o.keys():
            self._counts(o, np.where(step.checked_flagged, step.checked, -1), "n_flagged",
                         "n_flagged_malicious")
        if {"n_selected", "n_selected_malicious"} & o.keys():
            self._counts(o, step.checked, "n_selected", "n_selected_malicious")
        if self.cramer_rao:
            self._crlb(o, ep, step.selected, broadcast_cov)
        if self.bound is not None:
            self._posterior_bound(o, ep)

    def _refined(self, o, truth, ref_pos, ref_cov) -> None:
        """The refined columns of one epoch ((R, N) views) from the estimates."""
        h = self.honest
        for axis, c in enumerate("xyz"):
            if f"refined_{c}" in o:
                o[f"refined_{c}"][:] = np.where(h, ref_pos[..., axis], np.nan)
        if "refined_err" in o:
            o["refined_err"][:] = np.where(h, np.linalg.norm(ref_pos - truth, axis=-1), np.nan)
        if "refined_trace_m2" in o:
            o["refined_trace_m2"][:] = np.where(h, np.trace(ref_cov, axis1=-2, axis2=-1), np.nan)
        if "refined_nees" in o:
            o["refined_nees"][:] = np.where(h, _nees(ref_pos - truth, ref_cov, h), np.nan)

    def rewrite_refined(self, position: np.ndarray, covariance: np.ndarray) -> None:
        """Every epoch's refined columns again, from (T, R * N, 3) positions and (T, R * N, 3,
        3) covariances (the centralized smoother's, known once the last epoch is in)."""
        r_count, n = self.honest.shape
        for t in range(position.shape[0]):
            o = {name: self.out[name][:, t] for name in self.out}
            truth = np.stack([o[f"truth_{c}"] for c in "xyz"], axis=-1)
            self._refined(o, truth, position[t].reshape(r_count, n, 3),
                          covariance[t].reshape(r_count, n, 3, 3))

    def _posterior_bound(self, o, ep: Epoch) -> None:
        """The swarm's posterior bound (sim.bound) one epoch on: honest UAVs' fixes that are
        not spoofed, the ranges honest UAVs measured to honest UAVs."""
        h, n = self.honest, self.world.n
        m = ep.messages
        pair = ~m.malicious
        used = ep.available & h & ~ep.own_fix_attacked
        info = np.linalg.inv(np.where(used[..., None, None], ep.fix_cov, np.eye(3)))
        trace = self.bound.step(ep.truth, ep.reflected, info, used, m.recv[pair] // n,
                                m.recv[pair] % n, m.send[pair], m.sigma_m[pair])
        o["pcrlb_trace_m2"][:] = np.where(h, trace, np.nan)

    def _crlb(self, o, ep: Epoch, selected: np.ndarray, broadcast_cov: np.ndarray) -> None:
        h, mal = self.honest, self.world.malicious
        r_count, n = h.shape
        b = r_count * n
        run_idx = np.repeat(np.arange(r_count), n)
        sel_valid = selected >= 0
        sel = np.maximum(selected, 0)
        sel_bad = sel_valid & mal[run_idx[:, None], sel]
        crlb, crlb_unc = _crlb(ep.truth.reshape(b, 3), ep.available.reshape(b),
                               ep.fix_cov.reshape(b, 3, 3), sel_valid & ~sel_bad,
                               ep.truth[run_idx[:, None], sel],
                               broadcast_cov[run_idx[:, None], sel], self.world.scenario)
        o["crlb_trace_m2"][:] = np.where(h, crlb.reshape(r_count, n), np.nan)
        o["crlb_nbunc_trace_m2"][:] = np.where(h, crlb_unc.reshape(r_count, n), np.nan)


def _nees(err: np.ndarray, cov: np.ndarray, honest: np.ndarray) -> np.ndarray:
    """(p^ - p)^T Sigma^-1 (p^ - p) per (run, UAV) (identity covariance where not honest)."""
    shape = err.shape[:-1]
    err = err.reshape(-1, 3)
    safe_cov = np.where(honest.reshape(-1)[:, None, None], cov.reshape(-1, 3, 3), np.eye(3))
    try:
        whitened = np.linalg.solve(safe_cov, err[..., None])[..., 0]
    except np.linalg.LinAlgError:  # a numerically singular covariance somewhere
        whitened = np.einsum("bij,bj->bi", np.linalg.pinv(safe_cov), err)
    return np.einsum("bi,bi->b", err, whitened).reshape(shape)


def run_many_arrays(scenario: Scenario, seeds: Sequence[int], run_offset: int = 0,
                    messages: list | None = None, backend: str = "batch",
                    cramer_rao: bool = True, world=None,
                    columns: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """:func:`run_many_lockstep` before it becomes a table: one (R, T, N) array per name of
    ``COLUMNS``, or of ``columns`` (and run, seed, epoch, uav, honest, cohort and truth) when
    given, the others not computed (R runs, T epochs, N UAVs; float, NaN where a value does
    not exist, ``mode`` int8 codes of fg_refine.MODES with NO_NODE for malicious UAVs).

    Every UAV of every run is one row of one ``fg_refine.SwarmNodes``; ``backend`` is its solver
    engine (``batch``: numpy, ``gtsam``: a GTSAM graph per UAV). ``world``: a recorded world
    (``sim.realdata.RecordedWorld``) instead of the simulated motion and ranging: its ``truth``
    (T, N, 3) m is every run's truth and ``ranges(t)`` gives the measured ranges of epoch t; the
    scenario's world section must match its shape, and the scenario still supplies the fixes,
    links, adversary and estimator. Each seed then draws its own fixes, initial states and
    attackers over the same recording."""
    if not isinstance(scenario, Scenario):
        raise fr.FgRefineError(f"scenario must be a sim.Scenario, got {scenario!r}")
    seeds = [_check_seed(s) for s in seeds]
    if not seeds:
        raise fr.FgRefineError("seeds must not be empty")
    w = scenario.world
    if world is not None and world.truth.shape != (w.epochs, w.n_uavs, 3):
        raise fr.FgRefineError(
            f"the recorded world has truth of shape {world.truth.shape}; the scenario's world "
            f"section asks for ({w.epochs}, {w.n_uavs}, 3) (epochs, n_uavs, 3)")
    check_backend(scenario, backend)
    check_footprint(scenario, len(seeds), backend)
    sw = SimWorld(scenario, seeds, world, messages, run_offset)
    estimator = _Estimator(scenario, sw, backend)
    if columns is not None and set(columns) - set(COLUMNS):
        raise fr.FgRefineError(f"unknown columns: {sorted(set(columns) - set(COLUMNS))}")
    columns = _Columns(sw, seeds, w.epochs, run_offset, cramer_rao, columns)
    honest = columns.honest
    broadcast_pos, broadcast_cov = sw.initial.copy(), sw.initial_cov.copy()
    broadcast_ind = estimator.initial_independent(broadcast_cov)
    for t in range(w.epochs):
        if estimator.sends_fixes:  # each UAV's message: its raw fix of this epoch
            track = estimator.track
            track.predict(w.dt_s)
            predicted = track.position.reshape(broadcast_pos.shape), \
                track.covariance.reshape(broadcast_cov.shape)
            ep = sw.epoch(t, *predicted, raw_fixes=True)
            columns.write(ep, estimator.step(ep),
                          fix_broadcast(ep.fix_pos, ep.fix_cov, ep.available, *predicted)[1])
            track.update(ep.available.reshape(-1), ep.fix_pos.reshape(-1, 3),
                         ep.fix_cov.reshape(-1, 3, 3))
            continue
        ep = sw.epoch(t, broadcast_pos, broadcast_cov, broadcast_ind)
        step = estimator.step(ep)
        columns.write(ep, step, broadcast_cov)
        pos, cov, ind = estimator.broadcast(step)
        broadcast_pos = np.where(honest[..., None], pos.reshape(broadcast_pos.shape),
                                 broadcast_pos)
        broadcast_cov = np.where(honest[..., None, None], cov.reshape(broadcast_cov.shape),
                                 broadcast_cov)
        if ind is not None:
            broadcast_ind = np.where(honest[..., None, None], ind.reshape(broadcast_cov.shape),
                                     broadcast_ind)
    if estimator.smoother:
        columns.rewrite_refined(*estimator.smoothed())
    return columns.out


def platform_accel_sigma(scenario: Scenario, world=None) -> float:
    """sigma_a (m/s^2) of the platform's real motion, walls included (sim.epoch.motion_rms_mps
    over dt; the stated accel_sigma_mps where too few epochs show it): the centre's motion
    model and the posterior bound's."""
    rms = motion_rms_mps(scenario, world)
    if not math.isfinite(rms):
        rms = scenario.motion.accel_sigma_mps
    return rms / scenario.world.dt_s


class _Estimator:
    """What refines the swarm each epoch: one fg_refine.SwarmNodes row per UAV of every run (the
    node presets; ``backend`` its solver engine), or fg_refine.CentralizedSwarm (the centralized
    presets: one fixed-lag smoother per run over all its UAVs, fed every fix, the malicious
    UAVs' claimed fixes among them, and every range an honest UAV measured; the heard views,
    one per UAV over what it heard), or fg_refine.JointSwarm (preset joint)."""

    def __init__(self, scenario: Scenario, sw: SimWorld, backend: str) -> None:
        self.sw, self.b = sw, sw.r_count * sw.n
        b = self.b
        initial, initial_cov = sw.initial.reshape(-1, 3), sw.initial_cov.reshape(-1, 3, 3)
        self.vel_cov = np.broadcast_to(scenario.fixes.velocity_sigma_mps**2 * np.eye(3),
                                       (b, 3, 3))
        self.central = scenario.refine.preset in CENTRALIZED_PRESETS
        self.joint = scenario.refine.preset == "joint"
        self.smoother = False
        self.lead_s = 0.0  # how far ahead the last broadcasts are valid (s)
        #: the UAVs send their raw fix of each epoch (sim.epoch.fix_broadcast), not an estimate
        self.sends_fixes = self.joint
        self.track = None  # their senders' fix-only states (fg_refine.FixTrack)
        accel = platform_accel_sigma(scenario, sw.world) \
            if self.central or self.joint else math.nan
        if self.central:
            config = scenario.refine.centralized_config(accel,
                                                        scenario.motion.init_speed_sigma_mps,
                                                        scenario.fixes.correlation_s)
            self.nodes = fr.CentralizedSwarm(config, initial, initial_cov, id_space=sw.n,
                                             default_dt_s=scenario.world.dt_s)
            self.smoother = config.smoother
            # the heard view's UAVs broadcast their raw fixes and the covariance reported
            self.with_covariance = self.sends_fixes = config.view.startswith("heard")
        elif self.joint:
            if scenario.fixes.velocity_sigma_mps > 0:
                raise ScenarioError("fixes.velocity_sigma_mps > 0 gives velocity readings, which "
                                    "preset 'joint' does not use; set it to 0 or use another "
                                    "preset")
            config = scenario.refine.joint_config(accel,
                                                  scenario.motion.init_speed_sigma_mps,
                                                  scenario.links, scenario.motion.speed_clip_mps)
            self.nodes = fr.JointSwarm(config, initial, initial_cov, id_space=sw.n,
                                       default_dt_s=scenario.world.dt_s)
            self.with_covariance = True
        else:
            config = node_config(scenario)
            self.nodes = fr.SwarmNodes(config, initial, initial_cov, id_space=sw.n,
                                       engine=backend)
            self.with_covariance = config.reads_reported_covariance
        if self.sends_fixes:
            self.track = fr.FixTrack(initial, initial_cov, accel,
                                     scenario.motion.init_speed_sigma_mps)

    def initial_independent(self, initial_cov: np.ndarray) -> np.ndarray | None:
        """The independent part of the states broadcast before epoch 0 (R, N, 3, 3): all of
        each initial covariance (every UAV's start is its own), where the nodes split."""
        if self.central or not self.nodes.splits:
            return None
        return initial_cov.copy()

    def broadcast(self, step: fr.SwarmStep):
        """What the UAVs broadcast at the end of the epoch: (position, covariance, independent
        part or None), flat over runs x UAVs (fg_refine.SwarmNodes.broadcast; the centre's
        estimates carry no message). Not called where ``sends_fixes``: those UAVs send their
        raw fix of each epoch (sim.epoch.fix_broadcast, with ``track``'s prediction where
        they have none)."""
        if self.central:
            return step.position, step.covariance, None
        position, covariance, independent, self.lead_s = self.nodes.broadcast(
            self.sw.scenario.world.dt_s)
        return position, covariance, independent

    def step(self, ep: Epoch) -> fr.SwarmStep:
        b = self.b
        cand = _candidates(ep, b, self.with_covariance,
                           ep.now - ep.stamp if self.sends_fixes else self.lead_s)
        vel_cov = None if ep.measured_vel is None else self.vel_cov
        if self.joint:  # velocity readings are not modelled by the joint node
            return self.nodes.step(ep.available.reshape(b), ep.fix_pos.reshape(b, 3),
                                   ep.fix_cov.reshape(b, 3, 3), cand, now=ep.now)
        if not self.central:  # malicious rows have no candidates: they keep their prior
            return self.nodes.step(ep.available.reshape(b), ep.fix_pos.reshape(b, 3),
                                   ep.fix_cov.reshape(b, 3, 3), np.full(b, ep.low_confidence),
                                   cand, now=ep.now, velocity=ep.measured_vel,
                                   velocity_cov=vel_cov)
        bad = self.sw.malicious  # their claimed fixes are what they broadcast
        if self.sw.scenario.adversary.unheard:
            bad = np.zeros_like(bad)
        available = ep.available | bad
        fix_pos = np.where(bad[..., None], ep.lie_pos, ep.fix_pos)
        fix_cov = np.where(bad[..., None, None], ep.lie_cov, ep.fix_cov)
        return self.nodes.step(available.reshape(b), fix_pos.reshape(b, 3),
                               fix_cov.reshape(b, 3, 3), cand, now=ep.now,
                               velocity=ep.measured_vel, velocity_cov=vel_cov)

    def smoothed(self):
        return self.nodes.smoothed()
