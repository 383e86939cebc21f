"""The batched solver: many independent per-UAV problems of Algorithm 1 in one vectorised numpy
call, with the same mathematics as the GTSAM path of :mod:`fg_refine.graph`.

Problem b has a prior (p~_b, Sigma~_b) and up to K neighbours (padded: weight 0 is "no factor").
For each running problem, every step linearises at the current p:

    e_bk = (||p - p^_bk|| - d^_bk) / s_bk,       s_bk = sigma_bk / sqrt(omega_bk)
    u_bk = (p - p^_bk) / ||p - p^_bk||           (0 for a neighbour within coincident_tol_m)
    w_bk = kernel weight of e_bk                 (1 for "none"; GTSAM's mEstimator weights)
    H = Lambda + sum_k w_bk u u^T / s_bk^2,      g = Lambda (p - p~) + sum_k w_bk u e_bk / s_bk
    (H + eps I) Delta = -g                       (3x3 Cholesky, as graph.py)

with Lambda = (Sigma~ + j I)^-1, and (``line_search``) the same backtracking on the cost. This
is what GTSAM's linearisation of the same graph gives
(robust kernels reweight whitened rows by sqrt(w), i.e. IRLS). Stopping, best-iterate keeping,
the guards and the covariance rules are those of ``graph.solve``; a property test holds the two to
1e-8. The cost is GTSAM's graph error: 0.5 (p - p~)^T Lambda (p - p~) + sum_k rho(e_bk), with
rho(e) = e^2 / 2 for ``none`` and the mEstimator loss otherwise.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .ci import weight_after_solve
from .config import COST_RTOL, MAX_HALVINGS, RefineConfig
from .errors import FgRefineError
from .refine import check_neighbours, inflate_neighbours
from .types import Neighbour, Prior, RefinedState

__all__ = ["BatchProblems", "BatchResult", "pack", "solve_batch", "refine_batch"]


@dataclass
class BatchProblems:
    """B padded problems: prior_position (B, 3), prior_covariance (B, 3, 3), positions (B, K, 3),
    ranges (B, K), sigmas (B, K) and weights (B, K); weight 0 marks padding or a dropped
    neighbour (its other entries are ignored)."""

    prior_position: np.ndarray
    prior_covariance: np.ndarray
    positions: np.ndarray
    ranges: np.ndarray
    sigmas: np.ndarray
    weights: np.ndarray

    def __post_init__(self) -> None:
        b = self.prior_position.shape[0]
        k = self.weights.shape[1] if self.weights.ndim == 2 else -1
        shapes = {"prior_position": (b, 3), "prior_covariance": (b, 3, 3),
                  "positions": (b, k, 3), "ranges": (b, k), "sigmas": (b, k), "weights": (b, k)}
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise FgRefineError(f"BatchProblems.{name} must have shape {shape}, "
                                    f"got {getattr(self, name).shape}")


@dataclass
class BatchResult:
    """position (B, 3), covariance (B, 3, 3), iterations (B,), converged (B,), cost (B,) and
    used (B, K): the neighbours that entered the graph (weight > 0)."""

    position: np.ndarray
    covariance: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    cost: np.ndarray
    used: np.ndarray


def pack(priors: Sequence[Prior], neighbour_lists: Sequence[Sequence[Neighbour]]) -> BatchProblems:
    """Pad ragged per-UAV problems into arrays (K = the largest neighbour count)."""
    if len(priors) != len(neighbour_lists):
        raise FgRefineError(f"priors and neighbour_lists must have the same length, got "
                            f"{len(priors)} and {len(neighbour_lists)}")
    b = len(priors)
    lists = [check_neighbours(nbs, f"neighbour_lists[{i}]")
             for i, nbs in enumerate(neighbour_lists)]
    k = max((len(x) for x in lists), default=0)
    out = BatchProblems(np.zeros((b, 3)), np.zeros((b, 3, 3)), np.zeros((b, k, 3)),
                        np.zeros((b, k)), np.ones((b, k)), np.zeros((b, k)))
    for i, (prior, nbs) in enumerate(zip(priors, lists, strict=True)):
        if not isinstance(prior, Prior):
            raise FgRefineError(f"priors[{i}] must be a Prior, got {prior!r}")
        out.prior_position[i] = prior.position
        out.prior_covariance[i] = prior.covariance
        for j, nb in enumerate(nbs):
            out.positions[i, j] = nb.position
            out.ranges[i, j] = nb.range
            out.sigmas[i, j] = nb.range_sigma
            out.weights[i, j] = nb.weight
    return out


def _kernel(e: np.ndarray, config: RefineConfig) -> tuple[np.ndarray, np.ndarray]:
    """(weight, loss) of whitened residuals e under the configured kernel (GTSAM's formulas)."""
    a = np.abs(e)
    if config.kernel == "none":
        return np.ones_like(e), 0.5 * e * e
    c = config.kernel_threshold
    if config.kernel == "huber":
        inside = a <= c
        weight = np.where(inside, 1.0, c / np.where(inside, 1.0, a))
        loss = np.where(inside, 0.5 * e * e, c * a - 0.5 * c * c)
        return weight, loss
    if config.kernel == "cauchy":
        q = (e / c) ** 2
        return 1.0 / (1.0 + q), 0.5 * c * c * np.log1p(q)
    # tukey
    inside = a <= c
    t = 1.0 - (e / c) ** 2
    weight = np.where(inside, t * t, 0.0)
    loss = np.where(inside, c * c / 6.0 * (1.0 - t**3), c * c / 6.0)
    return weight, loss


def _cholesky(h: np.ndarray, damping: float):
    """Vectorised 3x3 Cholesky of h + damping I (as graph._cholesky3); ok marks PD rows."""
    a00 = h[:, 0, 0] + damping
    ok = a00 > 0.0
    l00 = np.sqrt(np.where(ok, a00, 1.0))
    l10 = h[:, 1, 0] / l00
    l20 = h[:, 2, 0] / l00
    d1 = h[:, 1, 1] + damping - l10 * l10
    ok &= d1 > 0.0
    l11 = np.sqrt(np.where(ok, d1, 1.0))
    l21 = (h[:, 2, 1] - l20 * l10) / l11
    d2 = h[:, 2, 2] + damping - l20 * l20 - l21 * l21
    ok &= d2 > 0.0
    l22 = np.sqrt(np.where(ok, d2, 1.0))
    return ok, (l00, l10, l11, l20, l21, l22)


def _chol_solve(chol, rhs: np.ndarray) -> np.ndarray:
    l00, l10, l11, l20, l21, l22 = chol
    y0 = rhs[:, 0] / l00
    y1 = (rhs[:, 1] - l10 * y0) / l11
    y2 = (rhs[:, 2] - l20 * y0 - l21 * y1) / l22
    x2 = y2 / l22
    x1 = (y1 - l21 * x2) / l11
    x0 = (y0 - l10 * x1 - l20 * x2) / l00
    return np.stack([x0, x1, x2], axis=1)


def _inverse(h: np.ndarray, damping: float) -> np.ndarray:
    """(h + damping I)^-1 = L^-T L^-1 per row (as graph._inverse), numpy's inverse where h is not
    numerically positive definite."""
    ok, (l00, l10, l11, l20, l21, l22) = _cholesky(h, damping)
    m00, m11, m22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    m10 = -l10 * m00 / l11
    m21 = -l21 * m11 / l22
    m20 = -(l20 * m00 + l21 * m10) / l22
    cov = np.empty_like(h)
    cov[:, 0, 0] = m00 * m00 + m10 * m10 + m20 * m20
    cov[:, 0, 1] = cov[:, 1, 0] = m10 * m11 + m20 * m21
    cov[:, 0, 2] = cov[:, 2, 0] = m20 * m22
    cov[:, 1, 1] = m11 * m11 + m21 * m21
    cov[:, 1, 2] = cov[:, 2, 1] = m21 * m22
    cov[:, 2, 2] = m22 * m22
    if not ok.all():
        bad = ~ok
        mat = h[bad] + damping * np.eye(3)
        try:
            fallback = np.linalg.inv(mat)
        except np.linalg.LinAlgError:
            fallback = np.linalg.pinv(mat)
        cov[bad] = 0.5 * (fallback + np.swapaxes(fallback, 1, 2))
    return cov


class _Linearisation:
    """The x-block normal equations and the cost of a subset of problems at given points."""

    def __init__(self, pb: BatchProblems, info: np.ndarray, config: RefineConfig) -> None:
        self.positions = pb.positions
        self.ranges = pb.ranges
        self.prior_position = pb.prior_position
        self.info = info
        self.config = config
        active = pb.weights > 0.0
        self.active = active
        safe_w = np.where(active, pb.weights, 1.0)
        self.s = pb.sigmas / np.sqrt(safe_w)          # sigma_d / sqrt(omega)
        self.near_sq = config.coincident_tol_m ** 2
        self.size = info.shape[0]

    def take(self, idx: np.ndarray | None, *names: str):
        """Rows idx (None: all) of the named arrays, without copying when all are wanted."""
        if idx is None or idx.size == self.size:
            return [getattr(self, name) for name in names]
        return [getattr(self, name)[idx] for name in names]

    def normal(self, idx: np.ndarray, p: np.ndarray):
        """H (m, 3, 3) and g (m, 3) for problems idx (None: all) at points p (m, 3)."""
        nb, active, s, ranges, info, prior = self.take(
            idx, "positions", "active", "s", "ranges", "info", "prior_position")
        dx = p[:, 0:1] - nb[:, :, 0]
        dy = p[:, 1:2] - nb[:, :, 1]
        dz = p[:, 2:3] - nb[:, :, 2]
        dist_sq = dx * dx + dy * dy + dz * dz
        dist = np.sqrt(dist_sq)
        use = active & (dist_sq >= self.near_sq)
        e = (dist - ranges) / s
        if self.config.kernel == "none":
            w = use.astype(float)
        else:
            w = np.where(use, _kernel(e, self.config)[0], 0.0)
        inv = 1.0 / np.where(use, dist, 1.0)
        ux, uy, uz = dx * inv, dy * inv, dz * inv
        coef = w / (s * s)
        cx, cy, cz = coef * ux, coef * uy, coef * uz
        h = info.copy()
        h[:, 0, 0] += (cx * ux).sum(axis=1)
        h[:, 1, 1] += (cy * uy).sum(axis=1)
        h[:, 2, 2] += (cz * uz).sum(axis=1)
        xy = (cx * uy).sum(axis=1)
        xz = (cx * uz).sum(axis=1)
        yz = (cy * uz).sum(axis=1)
        h[:, 0, 1] += xy
        h[:, 1, 0] += xy
        h[:, 0, 2] += xz
        h[:, 2, 0] += xz
        h[:, 1, 2] += yz
        h[:, 2, 1] += yz
        dp = p - prior
        g = np.einsum("mij,mj->mi", info, dp)
        ge = w * e / s
        g[:, 0] += (ge * ux).sum(axis=1)
        g[:, 1] += (ge * uy).sum(axis=1)
        g[:, 2] += (ge * uz).sum(axis=1)
        return h, g

    def cost(self, idx: np.ndarray | None, p: np.ndarray) -> np.ndarray:
        nb, active, s, ranges, info, prior = self.take(
            idx, "positions", "active", "s", "ranges", "info", "prior_position")
        dp = p - prior
        prior_cost = 0.5 * np.einsum("mi,mij,mj->m", dp, info, dp)
        diff = p[:, None, :] - nb
        dist = np.sqrt(np.einsum("mkd,mkd->mk", diff, diff))
        _, loss = _kernel((dist - ranges) / s, self.config)
        return prior_cost + np.where(active, loss, 0.0).sum(axis=1)


def solve_batch(problems: BatchProblems, config: RefineConfig | None = None,
                with_cost: bool = True) -> BatchResult:
    """Solve every problem of ``problems`` (see the module docstring). ``with_cost=False``
    leaves ``cost`` at 0 (the callers that do not read it save its evaluation)."""
    if config is None:
        config = RefineConfig()
    elif not isinstance(config, RefineConfig):
        raise FgRefineError(f"config must be a RefineConfig or None, got {config!r}")
    if config.kernel == "gnc":
        raise FgRefineError("kernel='gnc' is solved by GTSAM only: use refine_uav (the gtsam "
                            "backend), or an M-estimator kernel with the batched solver")
    if config.neighbour_uncertainty == "variables":
        raise FgRefineError("neighbour_uncertainty='variables' is solved by GTSAM only: use "
                            "refine_uav (the gtsam backend), or 'inflate', its first-order "
                            "equivalent, with the batched solver")
    first = _solve(problems, config, with_cost)
    if config.fusion == "independent":
        return first
    # covariance intersection (fg_refine.ci), as refine_uav: w from the first solve
    pb = problems
    active = first.used.any(axis=1)
    w = np.ones(pb.prior_position.shape[0])
    if active.any():
        w[active] = weight_after_solve(pb.prior_covariance[active], first.covariance[active],
                                       config.prior_jitter_m2)
    # rows left with no range (w = 1) come back as their prior: the marginal rule's no-solve
    second = _solve(BatchProblems(pb.prior_position, pb.prior_covariance / w[:, None, None],
                                  pb.positions, pb.ranges, pb.sigmas,
                                  pb.weights * (1.0 - w)[:, None]), config, with_cost)
    return BatchResult(second.position, second.covariance, first.iterations + second.iterations,
                       first.converged & second.converged, second.cost, second.used)


def _solve(problems: BatchProblems, config: RefineConfig, with_cost: bool) -> BatchResult:
    """solve_batch's Gauss-Newton (one pass, the fusion of the prior and ranges independent)."""
    pb = problems
    b = pb.prior_position.shape[0]
    eye = np.eye(3)
    cov_in = pb.prior_covariance + config.prior_jitter_m2 * eye
    try:
        info = np.linalg.inv(cov_in)
    except np.linalg.LinAlgError:  # a prior so weak it is numerically singular (long outages)
        info = _inverse(cov_in, 0.0)
    info = 0.5 * (info + np.swapaxes(info, 1, 2))
    damping = config.damping

    position = pb.prior_position.astype(float, copy=True)
    covariance = pb.prior_covariance.astype(float, copy=True)
    iterations = np.zeros(b, dtype=np.int64)
    converged = np.ones(b, dtype=bool)
    cost = np.zeros(b)

    used = pb.weights > 0.0
    solve_idx = np.arange(b) if config.covariance_rule == "damped" else \
        np.flatnonzero(used.any(axis=1))
    if solve_idx.size == 0:
        return BatchResult(position, covariance, iterations, converged, cost, used)
    if solve_idx.size < b:
        sub = BatchProblems(pb.prior_position[solve_idx], pb.prior_covariance[solve_idx],
                            pb.positions[solve_idx], pb.ranges[solve_idx],
                            pb.sigmas[solve_idx], pb.weights[solve_idx])
        lin = _Linearisation(sub, info[solve_idx], config)
    else:
        lin = _Linearisation(pb, info, config)

    p = position[solve_idx].copy()
    m = solve_idx.size
    line_search = config.line_search
    cur_cost = lin.cost(None, p) if (config.keep_best or line_search) else np.full(m, np.inf)
    best_p = p.copy()
    best_cost = cur_cost.copy()
    last_h = np.full((m, 3, 3), np.nan)
    have_h = np.zeros(m, dtype=bool)
    done = np.zeros(m, dtype=bool)
    conv = np.zeros(m, dtype=bool)
    iters = np.zeros(m, dtype=np.int64)
    tol_sq = config.step_tolerance_m ** 2
    for _ in range(config.max_iterations):
        run = np.flatnonzero(~done)
        if run.size == 0:
            break
        iters[run] += 1
        h, g = lin.normal(run, p[run])
        ok, chol = _cholesky(h, damping)
        delta = _chol_solve(chol, -g)
        ok &= np.isfinite(delta).all(axis=1)
        new_p = p[run] + delta
        ok &= np.isfinite(new_p).all(axis=1)
        if not ok.all():
            done[run[~ok]] = True
            run, h, delta, new_p = run[ok], h[ok], delta[ok], new_p[ok]
        last_h[run] = h
        have_h[run] = True
        step_sq = np.einsum("mi,mi->m", delta, delta)
        big = step_sq >= tol_sq
        if line_search and big.any():
            # Backtracking, as graph.solve: halve until the cost does not increase.
            rows = np.flatnonzero(big)
            limit = cur_cost[run[rows]] * (1.0 + COST_RTOL)
            c = lin.cost(run[rows], new_p[rows])
            for _ in range(MAX_HALVINGS):
                worse = ~(c <= limit)
                if not worse.any():
                    break
                w_rows = rows[worse]
                delta[w_rows] *= 0.5
                new_p[w_rows] = p[run[w_rows]] + delta[w_rows]
                c[worse] = lin.cost(run[w_rows], new_p[w_rows])
            failed = ~(c <= limit)
            done[run[rows[failed]]] = True  # no descent: stop where it is
            cur_cost[run[rows[~failed]]] = c[~failed]
            accept = np.ones(run.size, dtype=bool)
            accept[rows[failed]] = False
            run, new_p, step_sq, big = run[accept], new_p[accept], step_sq[accept], big[accept]
        p[run] = new_p
        if config.keep_best and run.size:
            fresh = ~big if line_search else np.ones(run.size, dtype=bool)
            if fresh.any():
                cur_cost[run[fresh]] = lin.cost(run[fresh], p[run[fresh]])
            c = cur_cost[run]
            better = c < best_cost[run]
            best_p[run[better]] = p[run[better]]
            best_cost[run[better]] = c[better]
        fin = run[step_sq < tol_sq]
        conv[fin] = True
        done[fin] = True

    final = np.where((conv | (not config.keep_best))[:, None], p, best_p)
    if config.covariance_rule == "damped":
        missing = np.flatnonzero(~have_h)
        if missing.size:
            last_h[missing] = lin.normal(missing, final[missing])[0]
        cov = _inverse(last_h, damping)
    else:
        cov = _inverse(lin.normal(None, final)[0], 0.0)
    position[solve_idx] = final
    covariance[solve_idx] = cov
    iterations[solve_idx] = iters
    converged[solve_idx] = conv
    if with_cost:
        cost[solve_idx] = lin.cost(None, final)
    return BatchResult(position, covariance, iterations, converged, cost, used)


def refine_batch(priors: Sequence[Prior], neighbour_lists: Sequence[Sequence[Neighbour]],
                 config: RefineConfig | None = None) -> list[RefinedState]:
    """``refine_uav`` for many UAVs at once, through the batched solver."""
    lists = [check_neighbours(nbs, f"neighbour_lists[{i}]")
             for i, nbs in enumerate(neighbour_lists)]
    config = RefineConfig() if config is None else config
    inflate = config.neighbour_uncertainty == "inflate"
    extra = config.unreported_variance_m2 if inflate else 0.0
    problems = pack(priors, [inflate_neighbours(p.position, [nb for nb in nbs if nb.weight > 0],
                                                extra)
                             if inflate else nbs for p, nbs in zip(priors, lists, strict=True)])
    res = solve_batch(problems, config)
    out = []
    for i, nbs in enumerate(lists):
        pos = res.position[i].copy()
        cov = res.covariance[i].copy()
        pos.flags.writeable = False
        cov.flags.writeable = False
        kept = [nb for nb in nbs if nb.weight > 0] if inflate else nbs
        used = tuple(nb.id for k, nb in enumerate(kept) if res.used[i, k])
        out.append(RefinedState(pos, cov, int(res.iterations[i]), bool(res.converged[i]), used,
                                float(res.cost[i])))
    return out
