"""The per-UAV factor graph and its Gauss-Newton solve: the one place that touches GTSAM.

One unknown, x = p_i (a Point3, key ``X``). Factors (Algorithm 1, in the paper's notation):

* prior:  PriorFactorPoint3(x; p~_i, Gaussian.Covariance(Sigma~_i + j I)),  j = prior jitter;
* ranges: for each neighbour with omega_ij > 0, RangeFactor3(x, y_j; d^_ij, sigma_ij) with
  sigma_ij = sigma_d,ij / sqrt(omega_ij), inside noiseModel.Robust when a kernel is set. The
  neighbour's reported position p^_j is the value of y_j and is held fixed: only x moves.

Each Gauss-Newton step linearises the whole graph with GTSAM at the current x (robust kernels
reweight the whitened rows there, i.e. IRLS) and keeps the x columns, which is exact because
Delta y_j = 0:

    H = A_x^T A_x,   A_x^T b = -g,   (H + eps I) Delta = -g,   x <- x + Delta.

With ``line_search`` each step is halved until the graph's error does not increase (at most
MAX_HALVINGS times; if none decreases it, the solve stops there), so the cost never grows.

``GaussNewtonOptimizer`` cannot add eps I to every step (the published damping) and would need an
equality constraint per neighbour, so the iteration runs here on GTSAM's own linearisation. The
refined covariance is (H + eps I)^-1 of the last linearisation (``damped``) or H(x^)^-1 at the
estimate (``marginal``: the marginal covariance of x with neighbours fixed, what
``gtsam.Marginals`` returns on the same graph with the neighbours constrained).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import gtsam
import numpy as np

from .config import COST_RTOL, MAX_HALVINGS, RefineConfig
from .types import Neighbour, Prior, RefinedState

__all__ = ["X", "build_graph", "solve", "solve_joint"]

#: Key of the UAV's own position; neighbour k (0-based) is key k + 1.
X = 0


_MESTIMATORS = {
    "huber": gtsam.noiseModel.mEstimator.Huber,
    "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
    "tukey": gtsam.noiseModel.mEstimator.Tukey,
}


def _range_noise(sigma_m: float, config: RefineConfig) -> gtsam.noiseModel.Base:
    """sigma_ij = sigma_d / sqrt(omega) as a 1-D model, robust where an M-estimator kernel is
    configured (GNC works on the plain Gaussian factors)."""
    base = gtsam.noiseModel.Isotropic.Sigma(1, sigma_m)
    if config.kernel in ("none", "gnc"):
        return base
    estimator = _MESTIMATORS[config.kernel].Create(config.kernel_threshold)
    return gtsam.noiseModel.Robust.Create(estimator, base)


def build_graph(
    prior: Prior, neighbours: Sequence[Neighbour], config: RefineConfig
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The graph of the module docstring and initial values (x at the prior mean).

    ``neighbours`` must all have weight > 0; factor k + 1 is neighbour k's range factor.
    """
    graph = gtsam.NonlinearFactorGraph()
    cov = prior.covariance
    if config.prior_jitter_m2:
        cov = cov + config.prior_jitter_m2 * np.eye(3)
    graph.add(gtsam.PriorFactorPoint3(X, prior.position, gtsam.noiseModel.Gaussian.Covariance(cov)))
    values = gtsam.Values()
    values.insert(X, prior.position)
    for k, nb in enumerate(neighbours, start=1):
        sigma = nb.range_sigma / math.sqrt(nb.weight)
        graph.add(gtsam.RangeFactor3(X, k, nb.range, _range_noise(sigma, config)))
        values.insert(k, nb.position)
    return graph, values


def _normal_equations(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    ordering: gtsam.Ordering,
    skip_rows: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """H = A_x^T A_x and A_x^T b (= -g) from GTSAM's linearisation at ``values``.

    ``skip_rows``: boolean mask over factors; those factors' rows are dropped (a neighbour
    coincident with x has an undefined range Jacobian, which GTSAM returns as NaN).
    """
    linear = graph.linearize(values)
    if skip_rows is None:
        info, eta = linear.hessian(ordering)
        return info[:3, :3], eta[:3]
    jac, rhs = linear.jacobian(ordering)
    # Rows: 3 for the prior, then one per range factor, in factor order.
    keep = np.concatenate(([True, True, True], ~skip_rows))
    a_x = jac[keep, :3]
    return a_x.T @ a_x, a_x.T @ rhs[keep]


def _cholesky3(h: list[list[float]], damping: float):
    """Lower Cholesky factor (l00, l10, l11, l20, l21, l22) of h + damping I for a symmetric 3x3 h,
    in plain floats (numpy's per-call overhead dwarfs 3x3 arithmetic); None if not positive
    definite."""
    a00 = h[0][0] + damping
    if not a00 > 0.0:
        return None
    l00 = math.sqrt(a00)
    l10 = h[1][0] / l00
    l20 = h[2][0] / l00
    d1 = h[1][1] + damping - l10 * l10
    if not d1 > 0.0:
        return None
    l11 = math.sqrt(d1)
    l21 = (h[2][1] - l20 * l10) / l11
    d2 = h[2][2] + damping - l20 * l20 - l21 * l21
    if not d2 > 0.0:
        return None
    return l00, l10, l11, l20, l21, math.sqrt(d2)


def _solve_chol3(chol, rhs: list[float]) -> tuple[float, float, float]:
    """delta with L L^T delta = rhs: forward then back substitution."""
    l00, l10, l11, l20, l21, l22 = chol
    y0 = rhs[0] / l00
    y1 = (rhs[1] - l10 * y0) / l11
    y2 = (rhs[2] - l20 * y0 - l21 * y1) / l22
    x2 = y2 / l22
    x1 = (y1 - l21 * x2) / l11
    x0 = (y0 - l10 * x1 - l20 * x2) / l00
    return x0, x1, x2


def _inverse(h: list[list[float]], damping: float) -> np.ndarray:
    """(h + damping I)^-1 = L^-T L^-1 from the Cholesky factor, symmetric by construction.

    Falls back to numpy's LU inverse (and then its pseudo-inverse) if h is not numerically
    positive definite, so the result is always finite for finite h.
    """
    chol = _cholesky3(h, damping)
    if chol is None:
        mat = np.asarray(h) + damping * np.eye(3)
        try:
            cov = np.linalg.inv(mat)
        except np.linalg.LinAlgError:
            cov = np.linalg.pinv(mat)
        cov = 0.5 * (cov + cov.T)
    else:
        l00, l10, l11, l20, l21, l22 = chol
        # M = L^-1 (lower triangular)
        m00 = 1.0 / l00
        m11 = 1.0 / l11
        m22 = 1.0 / l22
        m10 = -l10 * m00 / l11
        m21 = -l21 * m11 / l22
        m20 = -(l20 * m00 + l21 * m10) / l22
        # cov = M^T M
        c00 = m00 * m00 + m10 * m10 + m20 * m20
        c01 = m10 * m11 + m20 * m21
        c02 = m20 * m22
        c11 = m11 * m11 + m21 * m21
        c12 = m21 * m22
        c22 = m22 * m22
        cov = np.array(((c00, c01, c02), (c01, c11, c12), (c02, c12, c22)))
    cov.flags.writeable = False
    return cov


def solve(prior: Prior, neighbours: Sequence[Neighbour], config: RefineConfig) -> RefinedState:
    """Damped Gauss-Newton on the graph of :func:`build_graph` (neighbours with weight > 0)."""
    graph, values = build_graph(prior, neighbours, config)
    ordering = gtsam.Ordering()
    for key in range(len(neighbours) + 1):
        ordering.push_back(key)
    anchors = [nb.position.tolist() for nb in neighbours]
    damping = config.damping
    tol_sq = config.step_tolerance_m**2
    near_sq = config.coincident_tol_m**2
    keep_best = config.keep_best

    def skip_mask(x: float, y: float, z: float) -> np.ndarray | None:
        near = [(ax - x) ** 2 + (ay - y) ** 2 + (az - z) ** 2 < near_sq for ax, ay, az in anchors]
        return np.array(near) if any(near) else None

    px, py, pz = prior.position.tolist()
    line_search = config.line_search
    cur_cost = graph.error(values) if (keep_best or line_search) else math.inf
    best, best_cost = (px, py, pz), cur_cost
    last_h: list[list[float]] | None = None
    converged = False
    iterations = 0
    for iterations in range(1, config.max_iterations + 1):  # noqa: B007
        values.update(X, np.array((px, py, pz)))
        h, rhs = _normal_equations(graph, values, ordering, skip_mask(px, py, pz))
        h_list = h.tolist()
        chol = _cholesky3(h_list, damping)
        if chol is None:
            break
        dx, dy, dz = _solve_chol3(chol, rhs.tolist())
        qx, qy, qz = px + dx, py + dy, pz + dz
        if not (math.isfinite(qx) and math.isfinite(qy) and math.isfinite(qz)):
            break
        step_sq = dx * dx + dy * dy + dz * dz
        last_h = h_list
        if line_search and step_sq >= tol_sq:
            # Backtracking: halve the step until the cost does not increase.
            values.update(X, np.array((qx, qy, qz)))
            cost = graph.error(values)
            limit = cur_cost * (1.0 + COST_RTOL)
            halvings = 0
            while not cost <= limit and halvings < MAX_HALVINGS:
                dx, dy, dz = 0.5 * dx, 0.5 * dy, 0.5 * dz
                qx, qy, qz = px + dx, py + dy, pz + dz
                values.update(X, np.array((qx, qy, qz)))
                cost = graph.error(values)
                halvings += 1
            if not cost <= limit:
                break  # no descent along the Gauss-Newton direction: stop where we are
            cur_cost = cost
        px, py, pz = qx, qy, qz
        if keep_best:
            if not (line_search and step_sq >= tol_sq):
                values.update(X, np.array((px, py, pz)))
                cur_cost = graph.error(values)
            if cur_cost < best_cost:
                best, best_cost = (px, py, pz), cur_cost
        if step_sq < tol_sq:
            converged = True
            break
    final = np.array((px, py, pz) if converged or not keep_best else best)
    values.update(X, final)
    cost = graph.error(values)
    if config.covariance_rule == "damped":
        if last_h is None:  # not even the first step was finite
            last_h = _normal_equations(graph, values, ordering, skip_mask(*final))[0].tolist()
        cov = _inverse(last_h, damping)
    else:
        h_final = _normal_equations(graph, values, ordering, skip_mask(*final))[0]
        cov = _inverse(h_final.tolist(), 0.0)
    final.flags.writeable = False
    return RefinedState(final, cov, iterations, converged, tuple(nb.id for nb in neighbours), cost)


#: Prior sigma (m) that holds a neighbour reporting no covariance (with no unreported variance)
#: in the joint graph: effectively exact, yet well conditioned.
HELD_SIGMA_M = 1e-4


def solve_joint(prior: Prior, neighbours: Sequence[Neighbour],
                config: RefineConfig) -> RefinedState:
    """All variables solved by a GTSAM optimizer: ``neighbour_uncertainty = "variables"`` and/or
    ``kernel = "gnc"``.

    The graph of :func:`build_graph` plus a prior PriorFactorPoint3(y_j; p^_j, Sigma_j) on every
    neighbour: with ``variables`` Sigma_j is the reported covariance (else
    ``unreported_variance_m2`` I, else HELD_SIGMA_M^2 I); otherwise every neighbour is held at
    HELD_SIGMA_M, i.e. fixed as in :func:`solve` (an inflated range sigma already carries its
    uncertainty). ``gnc``: GncGaussNewtonOptimizer (truncated quadratic; the own prior and the
    neighbour priors are known inliers; a range is an inlier while its factor error is below
    0.5 c^2, c = ``kernel_param`` sigmas); otherwise GaussNewtonOptimizer. The covariance is x's
    marginal (gtsam.Marginals) on the graph of the inlier ranges. Stops after
    ``max_iterations`` or when the error changes by less than 1e-12 relative.
    """
    graph, values = build_graph(prior, neighbours, config)
    variables = config.neighbour_uncertainty == "variables"
    for k, nb in enumerate(neighbours, start=1):
        if variables and nb.covariance is not None:
            noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(nb.covariance))
        else:
            var = (config.unreported_variance_m2 if variables else 0.0) or HELD_SIGMA_M**2
            noise = gtsam.noiseModel.Isotropic.Variance(3, var)
        graph.add(gtsam.PriorFactorPoint3(k, nb.position, noise))
    n = len(neighbours)
    base = gtsam.GaussNewtonParams()
    base.setMaxIterations(config.max_iterations)
    base.setRelativeErrorTol(1e-12)
    base.setAbsoluteErrorTol(0.0)
    inlier = [True] * n
    if config.kernel == "gnc" and n:
        params = gtsam.GncGaussNewtonParams(base)
        # factor 0 is the own prior, 1..n the ranges, n+1..2n the neighbour priors
        params.setKnownInliers([0, *range(n + 1, 2 * n + 1)])
        optimizer = gtsam.GncGaussNewtonOptimizer(graph, values, params)
        threshold = 0.5 * config.kernel_threshold**2
        optimizer.setInlierCostThresholds(threshold)
        result = optimizer.optimize()
        weights = np.asarray(optimizer.getWeights())
        inlier = [bool(weights[k] > 0.5) for k in range(1, n + 1)]
        iterations = config.max_iterations  # GNC does not report its inner iterations
        kept = gtsam.NonlinearFactorGraph()
        for idx in range(graph.size()):
            if not 1 <= idx <= n or inlier[idx - 1]:
                kept.add(graph.at(idx))
        graph = kept
        params_ok = True
    else:
        optimizer = gtsam.GaussNewtonOptimizer(graph, values, base)
        result = optimizer.optimize()
        iterations = int(optimizer.iterations())
        params_ok = iterations < config.max_iterations
    position = np.asarray(result.atPoint3(X), dtype=float)
    if not np.all(np.isfinite(position)):
        result, position, iterations, params_ok = values, prior.position.copy(), 0, False
    cov = np.asarray(gtsam.Marginals(graph, result).marginalCovariance(X), dtype=float)
    cov = 0.5 * (cov + cov.T)
    position.flags.writeable = False
    cov.flags.writeable = False
    used = tuple(nb.id for nb, ok in zip(neighbours, inlier, strict=True) if ok)
    return RefinedState(position, cov, iterations, params_ok, used, float(graph.error(result)))
