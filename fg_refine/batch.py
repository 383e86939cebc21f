"""The numpy engine of the Gauss-Newton driver (fg_refine.solver): the normal equations and the
cost of many independent per-UAV problems at once, with the mathematics of GTSAM's linearisation
of the same graph (fg_refine.graph):

    H = Lambda + sum_k w_k u_k u_k^T / s_k^2,   g = Lambda (p - p~) + sum_k w_k u_k e_k / s_k,

Lambda = (Sigma~ + j I)^-1, e_k = (||p - p^_k|| - d^_k) / s_k, s_k = sigma_k / sqrt(omega_k),
u_k the unit vector from p^_k to p, w_k the mEstimator weight of e_k (robust kernels reweight
whitened rows by sqrt(w), i.e. IRLS). The cost is GTSAM's graph error:
0.5 (p - p~)^T Lambda (p - p~) + sum_k rho(e_k), rho(e) = e^2 / 2 for ``none`` and the
mEstimator loss otherwise.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .config import RefineConfig
from .solver import BatchProblems, inverse3, pack, refine_problems
from .types import Neighbour, Prior, RefinedState, check_neighbours

__all__ = ["ArrayLinearisation", "refine_batch"]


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
    loss = np.where(inside, c * c / 6.0 * (1.0 - t * t * t), c * c / 6.0)  # not t**3: numpy's
    # power and libm's differ in the last bit, and the compiled engine (fg_refine.compiled) must
    # give the same bits
    return weight, loss


class ArrayLinearisation:
    """The numpy engine of fg_refine.solver: H, g and the cost of problems ``idx`` of ``pb`` at
    given points (the module docstring's formulas)."""

    def __init__(self, problems: BatchProblems, idx: np.ndarray, config: RefineConfig) -> None:
        info = _prior_information(problems, config)
        pb = problems if idx.size == problems.prior_position.shape[0] else problems.rows(idx)
        info = info if pb is problems else info[idx]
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


def _prior_information(pb: BatchProblems, config: RefineConfig) -> np.ndarray:
    """Lambda = (Sigma~ + j I)^-1 per problem, symmetrised."""
    cov_in = pb.prior_covariance + config.prior_jitter_m2 * np.eye(3)
    try:
        info = np.linalg.inv(cov_in)
    except np.linalg.LinAlgError:  # a prior so weak it is numerically singular (long outages)
        info = inverse3(cov_in, 0.0)
    return 0.5 * (info + np.swapaxes(info, 1, 2))


def refine_batch(priors: Sequence[Prior], neighbour_lists: Sequence[Sequence[Neighbour]],
                 config: RefineConfig | None = None) -> list[RefinedState]:
    """``refine_uav`` for many UAVs at once, through the numpy engine."""
    lists = [[nb for nb in check_neighbours(nbs, f"neighbour_lists[{i}]") if nb.weight > 0.0]
             for i, nbs in enumerate(neighbour_lists)]
    config = RefineConfig() if config is None else config
    res = refine_problems(pack(priors, lists), config, "batch")
    return [RefinedState.of_result(res, i, nbs) for i, nbs in enumerate(lists)]
