"""The per-UAV factor graph: the one module that builds GTSAM graphs, and the GTSAM engine of the
Gauss-Newton driver (fg_refine.solver).

One unknown, x = p_i (a Point3, key ``X``). Factors (Algorithm 1, in the paper's notation):

* prior:  PriorFactorPoint3(x; p~_i, Gaussian.Covariance(Sigma~_i + j I)),  j = prior jitter;
* ranges: for each neighbour with omega_ij > 0, RangeFactor3(x, y_j; d^_ij, sigma_ij) with
  sigma_ij = sigma_d,ij / sqrt(omega_ij), inside noiseModel.Robust when a kernel is set. The
  neighbour's reported position p^_j is the value of y_j and is held fixed: only x moves.

Each Gauss-Newton step linearises the whole graph with GTSAM at the current x (robust kernels
reweight the whitened rows there, i.e. IRLS) and keeps the x block, which is exact because
Delta y_j = 0: H = A_x^T A_x and g = -A_x^T b. GTSAM's own optimizers cannot add eps I to every
step (the published damping) and would need an equality constraint per neighbour, so the
iteration is the driver's, on GTSAM's linearisation and error. The marginal covariance H(x^)^-1
is what ``gtsam.Marginals`` returns on the same graph with the neighbours constrained (a test
holds the two equal).
"""

from __future__ import annotations

import gtsam
import numpy as np

from .config import RefineConfig

__all__ = ["X", "build_graph", "GraphLinearisation"]

#: Key of the UAV's own position; neighbour k (0-based) is key k + 1.
X = 0

_MESTIMATORS = {
    "huber": gtsam.noiseModel.mEstimator.Huber,
    "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
    "tukey": gtsam.noiseModel.mEstimator.Tukey,
}


def range_noise(sigma_m: float, config: RefineConfig) -> gtsam.noiseModel.Base:
    """sigma_ij = sigma_d / sqrt(omega) as a 1-D model, robust where a kernel is configured."""
    base = gtsam.noiseModel.Isotropic.Sigma(1, sigma_m)
    if config.kernel == "none":
        return base
    estimator = _MESTIMATORS[config.kernel].Create(config.kernel_threshold)
    return gtsam.noiseModel.Robust.Create(estimator, base)


def build_graph(prior_position, prior_covariance, positions, ranges, sigmas,
                config: RefineConfig) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The graph of the module docstring for one problem, and initial values (x at the prior
    mean). positions (K, 3), ranges (K,), sigmas (K,): the neighbours that enter (weight > 0),
    each sigma already sigma_d / sqrt(omega); factor k + 1 is neighbour k's range factor."""
    graph = gtsam.NonlinearFactorGraph()
    cov = np.asarray(prior_covariance, dtype=float)
    if config.prior_jitter_m2:
        cov = cov + config.prior_jitter_m2 * np.eye(3)
    prior_position = np.asarray(prior_position, dtype=float)
    graph.add(gtsam.PriorFactorPoint3(X, prior_position,
                                      gtsam.noiseModel.Gaussian.Covariance(cov)))
    values = gtsam.Values()
    values.insert(X, prior_position)
    for k in range(len(ranges)):
        graph.add(gtsam.RangeFactor3(X, k + 1, float(ranges[k]),
                                     range_noise(float(sigmas[k]), config)))
        values.insert(k + 1, np.asarray(positions[k], dtype=float))
    return graph, values


class _Problem:
    """One problem's graph, values, ordering and anchors (the neighbours' positions)."""

    def __init__(self, pb, b: int, config: RefineConfig) -> None:
        use = pb.weights[b] > 0.0
        sig = pb.sigmas[b, use] / np.sqrt(pb.weights[b, use])
        self.anchors = pb.positions[b, use]
        self.graph, self.values = build_graph(pb.prior_position[b], pb.prior_covariance[b],
                                              self.anchors, pb.ranges[b, use], sig, config)
        self.ordering = gtsam.Ordering()
        for key in range(len(sig) + 1):
            self.ordering.push_back(key)
        self.near_sq = config.coincident_tol_m ** 2

    def at(self, p: np.ndarray) -> None:
        self.values.update(X, p)

    def normal(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """H and g at p from GTSAM's linearisation; the rows of a neighbour coincident with p
        (an undefined range Jacobian, NaN in GTSAM) are dropped."""
        self.at(p)
        linear = self.graph.linearize(self.values)
        d = self.anchors - p
        near = np.einsum("kd,kd->k", d, d) < self.near_sq
        if not near.any():
            info, eta = linear.hessian(self.ordering)
            return info[:3, :3], -eta[:3]
        jac, rhs = linear.jacobian(self.ordering)
        keep = np.concatenate(([True, True, True], ~near))  # 3 prior rows, then one per range
        a_x = jac[keep, :3]
        return a_x.T @ a_x, -(a_x.T @ rhs[keep])

    def cost(self, p: np.ndarray) -> float:
        self.at(p)
        return self.graph.error(self.values)


class GraphLinearisation:
    """The GTSAM engine of fg_refine.solver: each problem's graph, linearised by GTSAM."""

    def __init__(self, problems, config: RefineConfig) -> None:
        self.problems = [_Problem(problems, b, config)
                         for b in range(problems.prior_position.shape[0])]

    def _rows(self, idx):
        return range(len(self.problems)) if idx is None else idx

    def normal(self, idx, p: np.ndarray):
        rows = self._rows(idx)
        h, g = np.empty((len(rows), 3, 3)), np.empty((len(rows), 3))
        for r, b in enumerate(rows):
            h[r], g[r] = self.problems[b].normal(p[r])
        return h, g

    def cost(self, idx, p: np.ndarray) -> np.ndarray:
        return np.array([self.problems[b].cost(p[r]) for r, b in enumerate(self._rows(idx))])
