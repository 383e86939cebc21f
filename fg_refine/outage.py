"""Outage smoothing: while the fix is missing, the last epochs are solved again, jointly.

A filter folds each epoch's ranges into a Gaussian linearised at that epoch's estimate. While the
fix is missing that estimate drifts by metres, the line-of-sight directions the filter kept are
wrong by as much as (position error / distance), and the information of the earlier ranges is
kept along the wrong directions. The smoother keeps, instead, the state before the window
(x_s ~ N(a_s, A_s): the node's own estimate of epoch s, which summarises everything before it)
and the ranges of epochs s+1..t as they were used, and minimises over the trajectory
x_s, ..., x_t (metres)

    F = 1/2 (x_s - a_s)^T (A_s + j I)^-1 (x_s - a_s)
      + 1/2 sum_k (x_k - x_{k-1} - delta_k)^T Q_k^-1 (x_k - x_{k-1} - delta_k)
      + sum_k sum_j rho(e_kj),    e_kj = (||x_k - p^_kj|| - d^_kj) / s_kj,

with delta_k = 0 and Q_k = (v dt_k)^2 I (the random walk of ``process_speed_mps``), or
delta_k = v_k dt_k and Q_k = dt_k^2 Sigma_v with a measured velocity; s_kj the range sigma as
the filter used it at epoch k (grown by the neighbour's covariance on the line of sight, over
sqrt(omega_kj)) and rho the configured kernel (e^2 / 2 without one). Gauss-Newton relinearises
every range at the current trajectory: with H the normal matrix of all the x's (block
tridiagonal: the motion couples neighbouring epochs) and g the gradient,

    H Delta = -g,    x <- x + Delta

with the backtracking, stopping and best-iterate rules of :func:`fg_refine.graph.solve` (the
step's norm is the whole trajectory's). The refined state is x_t with the (t, t) block of
H(x^)^-1, its marginal covariance with the neighbours held fixed.

With one epoch in the window (a single missing fix) this is Algorithm 1 on the prior
(a_s + delta, A_s + Q): marginalising x_s out of a linear Gaussian chain is exact.

:func:`smooth` builds the GTSAM graph (PriorFactorPoint3, BetweenFactorPoint3, RangeFactor3)
and iterates on GTSAM's linearisation; :func:`smooth_batch` is the same mathematics for many
windows in numpy; a test holds the two together.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .batch import _kernel
from .config import COST_RTOL, MAX_HALVINGS, RefineConfig
from .errors import FgRefineError
from .types import Neighbour, RefinedState

__all__ = ["OutageEpoch", "smooth", "smooth_batch"]


@dataclass(frozen=True)
class OutageEpoch:
    """One epoch of an outage window: the motion from the epoch before, ``increment`` (3,) m with
    ``increment_covariance`` (3, 3) m^2, and the ranges used, ``neighbours`` (weight > 0, each
    range_sigma the one the filter used, before the weight)."""

    increment: np.ndarray
    increment_covariance: np.ndarray
    neighbours: tuple[Neighbour, ...]


def _check_config(config: RefineConfig) -> None:
    if config.covariance_rule != "marginal" or config.damping != 0.0:
        raise FgRefineError("the outage smoother needs RefineConfig.covariance_rule='marginal' "
                            f"and damping=0, got {config.covariance_rule!r} and "
                            f"{config.damping!r}")
    if config.kernel == "gnc":
        raise FgRefineError("the outage smoother does not run kernel='gnc'")


def smooth(anchor: RefinedState, epochs: Sequence[OutageEpoch], start: Sequence[np.ndarray],
           config: RefineConfig) -> RefinedState:
    """The window's x_t and its marginal covariance (module docstring), on GTSAM.

    anchor : the state of epoch s (x_s's prior). epochs : epochs s+1..t (at least one).
    start : the initial trajectory x_s..x_t (len(epochs) + 1 points, m).
    """
    import gtsam

    from .graph import _range_noise

    _check_config(config)
    n_x = len(epochs) + 1
    if len(epochs) < 1 or len(start) != n_x:
        raise FgRefineError(f"smooth needs at least one epoch and len(epochs) + 1 start points, "
                            f"got {len(epochs)} and {len(start)}")
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    cov = np.asarray(anchor.covariance, dtype=float) + config.prior_jitter_m2 * np.eye(3)
    graph.add(gtsam.PriorFactorPoint3(0, np.asarray(anchor.position, dtype=float),
                                      gtsam.noiseModel.Gaussian.Covariance(cov)))
    for k in range(n_x):
        values.insert(k, np.asarray(start[k], dtype=float))
    anchors: list[tuple[int, list[float]]] = []  # (x key, neighbour position) per range row
    rows: list[int] = [-1, -1, -1]  # per Jacobian row, in factor order: its range (-1: none)
    key = n_x
    for k, ep in enumerate(epochs, start=1):
        graph.add(gtsam.BetweenFactorPoint3(
            k - 1, k, np.asarray(ep.increment, dtype=float),
            gtsam.noiseModel.Gaussian.Covariance(np.asarray(ep.increment_covariance, float))))
        rows += [-1, -1, -1]
        for nb in ep.neighbours:
            if not nb.weight > 0.0:
                raise FgRefineError("outage epochs hold neighbours of weight > 0 only")
            sigma = nb.range_sigma / math.sqrt(nb.weight)
            graph.add(gtsam.RangeFactor3(k, key, nb.range, _range_noise(sigma, config)))
            values.insert(key, nb.position)
            rows.append(len(anchors))
            anchors.append((k, nb.position.tolist()))
            key += 1
    ordering = gtsam.Ordering()
    for k in range(key):
        ordering.push_back(k)
    d = 3 * n_x
    near_sq = config.coincident_tol_m**2
    row_of = np.array(rows)

    def x_of(vals) -> np.ndarray:
        return np.stack([np.asarray(vals.atPoint3(k), dtype=float) for k in range(n_x)])

    def put(x: np.ndarray) -> None:
        for k in range(n_x):
            values.update(k, x[k])

    def normal(x: np.ndarray):
        put(x)
        jac, rhs = graph.linearize(values).jacobian(ordering)
        # a neighbour coincident with x_k has no range Jacobian: its row is dropped
        near = np.array([float(np.sum((x[k] - np.asarray(p)) ** 2)) < near_sq
                         for k, p in anchors] + [False], dtype=bool)
        keep = ~near[row_of]  # row_of -1 picks the trailing False
        a_x = jac[keep, :d]
        return a_x.T @ a_x, a_x.T @ rhs[keep]  # H, -g

    x = x_of(values)
    tol_sq = config.step_tolerance_m**2
    cur_cost = graph.error(values)
    best, best_cost = x.copy(), cur_cost
    converged = False
    iterations = 0
    for iterations in range(1, config.max_iterations + 1):  # noqa: B007
        h, rhs = normal(x)
        try:
            step = np.linalg.solve(h, rhs).reshape(n_x, 3)
        except np.linalg.LinAlgError:
            break
        if not np.all(np.isfinite(step)):
            break
        step_sq = float(np.sum(step * step))
        if config.line_search and step_sq >= tol_sq:
            put(x + step)
            cost = graph.error(values)
            limit = cur_cost * (1.0 + COST_RTOL)
            halvings = 0
            while not cost <= limit and halvings < MAX_HALVINGS:
                step = 0.5 * step
                put(x + step)
                cost = graph.error(values)
                halvings += 1
            if not cost <= limit:
                break
            cur_cost = cost
        x = x + step
        if config.keep_best:
            if not (config.line_search and step_sq >= tol_sq):
                put(x)
                cur_cost = graph.error(values)
            if cur_cost < best_cost:
                best, best_cost = x.copy(), cur_cost
        if step_sq < tol_sq:
            converged = True
            break
    final = x if converged or not config.keep_best else best
    h, _ = normal(final)
    cov_t = _last_block(np.linalg.inv(h)[None])[0]
    put(final)
    position = final[-1].copy()
    position.flags.writeable = False
    cov_t.flags.writeable = False
    used = tuple(nb.id for nb in epochs[-1].neighbours)
    return RefinedState(position, cov_t, iterations, converged, used, float(graph.error(values)))


def _last_block(inv: np.ndarray) -> np.ndarray:
    """The (t, t) 3 x 3 block of (G, D, D) inverses, symmetrised."""
    c = inv[:, -3:, -3:]
    return 0.5 * (c + np.swapaxes(c, 1, 2))


class _Windows:
    """G windows of L epochs (module docstring): the cost, H and g at trajectories x (G, L+1, 3)."""

    def __init__(self, anchor_pos, anchor_cov, increments, increment_cov, positions, ranges,
                 sigmas, weights, config: RefineConfig) -> None:
        self.a = anchor_pos
        self.info_a = np.linalg.inv(anchor_cov + config.prior_jitter_m2 * np.eye(3))
        self.inc = increments
        self.info_q = np.linalg.inv(increment_cov)
        self.nb = positions
        self.rng = ranges
        self.active = weights > 0.0
        self.s = sigmas / np.sqrt(np.where(self.active, weights, 1.0))
        self.config = config
        self.near_sq = config.coincident_tol_m**2

    def take(self, idx):
        sub = object.__new__(_Windows)
        for name in ("a", "info_a", "inc", "info_q", "nb", "rng", "active", "s"):
            setattr(sub, name, getattr(self, name)[idx])
        sub.config, sub.near_sq = self.config, self.near_sq
        return sub

    def cost(self, x: np.ndarray) -> np.ndarray:
        return self._evaluate(x, False)[2]

    def normal(self, x: np.ndarray):
        return self._evaluate(x, True)

    def _evaluate(self, x, with_h):
        g_count, n_x, _ = x.shape
        d = 3 * n_x
        h = np.zeros((g_count, d, d)) if with_h else None
        g = np.zeros((g_count, d)) if with_h else None
        r0 = x[:, 0] - self.a
        lr = np.einsum("gij,gj->gi", self.info_a, r0)
        cost = 0.5 * np.einsum("gi,gi->g", r0, lr)
        if with_h:
            h[:, :3, :3] += self.info_a
            g[:, :3] += lr
        for k in range(1, n_x):
            r = x[:, k] - x[:, k - 1] - self.inc[:, k - 1]
            qi = self.info_q[:, k - 1]
            qr = np.einsum("gij,gj->gi", qi, r)
            cost += 0.5 * np.einsum("gi,gi->g", r, qr)
            diff = x[:, k, None, :] - self.nb[:, k - 1]
            dist = np.sqrt(np.einsum("gkd,gkd->gk", diff, diff))
            active = self.active[:, k - 1]
            s = self.s[:, k - 1]
            e = np.where(active, (dist - self.rng[:, k - 1]) / s, 0.0)
            w, loss = _kernel(e, self.config)
            cost += np.sum(np.where(active, loss, 0.0), axis=1)
            if with_h:
                a, b = 3 * k, 3 * (k - 1)
                h[:, a:a + 3, a:a + 3] += qi
                h[:, b:b + 3, b:b + 3] += qi
                h[:, a:a + 3, b:b + 3] -= qi
                h[:, b:b + 3, a:a + 3] -= qi
                g[:, a:a + 3] += qr
                g[:, b:b + 3] -= qr
                use = active & (dist * dist >= self.near_sq)
                u = diff / np.where(use, dist, 1.0)[..., None]
                c = np.where(use, w / (s * s), 0.0)
                h[:, a:a + 3, a:a + 3] += np.einsum("gk,gki,gkj->gij", c, u, u)
                g[:, a:a + 3] += np.einsum("gk,gki->gi", c * s * e, u)
        return h, g, cost


def smooth_batch(anchor_position, anchor_covariance, increments, increment_covariance,
                 positions, ranges, sigmas, weights, start, config: RefineConfig):
    """:func:`smooth` for G windows of the same length L, vectorised.

    anchor_position (G, 3), anchor_covariance (G, 3, 3): x_s's prior. increments (G, L, 3),
    increment_covariance (G, L, 3, 3): the motion into epochs s+1..t. positions (G, L, K, 3),
    ranges (G, L, K), sigmas (G, L, K), weights (G, L, K): each epoch's ranges (weight 0 is
    padding). start (G, L + 1, 3): the initial trajectory.

    Returns (position (G, 3), covariance (G, 3, 3), iterations (G,), converged (G,)).
    """
    _check_config(config)
    x = np.array(start, dtype=float)
    g_count, n_x, _ = x.shape
    w = _Windows(np.asarray(anchor_position, float), np.asarray(anchor_covariance, float),
                 np.asarray(increments, float), np.asarray(increment_covariance, float),
                 np.asarray(positions, float), np.asarray(ranges, float),
                 np.asarray(sigmas, float), np.asarray(weights, float), config)
    tol_sq = config.step_tolerance_m**2
    cur_cost = w.cost(x)
    best, best_cost = x.copy(), cur_cost.copy()
    running = np.ones(g_count, dtype=bool)
    converged = np.zeros(g_count, dtype=bool)
    iterations = np.zeros(g_count, dtype=np.int64)
    for it in range(1, config.max_iterations + 1):
        idx = np.flatnonzero(running)
        if not idx.size:
            break
        sub = w.take(idx)
        h, g, _ = sub.normal(x[idx])
        iterations[idx] = it
        try:
            step = np.linalg.solve(h, -g[..., None])[..., 0]
        except np.linalg.LinAlgError:  # a singular window: solve the others one by one
            step = np.full(g.shape, np.nan)
            for m in range(idx.size):
                try:
                    step[m] = np.linalg.solve(h[m], -g[m])
                except np.linalg.LinAlgError:
                    pass
        step = step.reshape(idx.size, n_x, 3)
        finite = np.all(np.isfinite(step), axis=(1, 2))
        step = np.where(finite[:, None, None], step, 0.0)
        step_sq = np.sum(step * step, axis=(1, 2))
        ok = finite.copy()
        searched = np.zeros(idx.size, dtype=bool)
        if config.line_search:
            searched = finite & (step_sq >= tol_sq)
            s_idx = np.flatnonzero(searched)
            if s_idx.size:
                s_sub = sub.take(s_idx)
                base = x[idx[s_idx]]
                trial = step[s_idx]
                cost = s_sub.cost(base + trial)
                limit = cur_cost[idx[s_idx]] * (1.0 + COST_RTOL)
                bad = ~(cost <= limit)
                halvings = 0
                while bad.any() and halvings < MAX_HALVINGS:
                    trial[bad] *= 0.5
                    b_idx = np.flatnonzero(bad)
                    cost[b_idx] = s_sub.take(b_idx).cost(base[b_idx] + trial[b_idx])
                    bad = ~(cost <= limit)
                    halvings += 1
                step[s_idx] = trial
                ok[s_idx[bad]] = False
                good = s_idx[~bad]
                cur_cost[idx[good]] = cost[~bad]
        moved = idx[ok]
        x[moved] += step[ok]
        if config.keep_best:
            plain = ok & ~searched
            if plain.any():
                p_idx = idx[plain]
                cur_cost[p_idx] = w.take(p_idx).cost(x[p_idx])
            better = moved[cur_cost[moved] < best_cost[moved]]
            best[better] = x[better]
            best_cost[better] = cur_cost[better]
        done = ok & (step_sq < tol_sq)
        converged[idx[done]] = True
        running[idx[done | ~ok]] = False
    final = np.where((converged | (not config.keep_best))[:, None, None], x, best)
    h, _, _ = w.normal(final)
    cov = _last_block(np.linalg.inv(h))
    return final[:, -1].copy(), cov, iterations, converged
