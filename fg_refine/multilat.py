"""Closed-form multilateration: a position from ranges to four or more neighbours, with no prior.

For ranges d_j to reported positions p_j (j = 1..n), ||x - p_j||^2 = d_j^2. Subtracting the mean
of the n equations removes the quadratic term ||x||^2 and leaves a linear system in x:

    2 (p_j - pbar)^T x = (||p_j||^2 - mean ||p||^2) - (d_j^2 - mean d^2),

solved by weighted least squares (weights 1 / sigma_j^2). Its covariance is the first-order one
of the range model at the solution: (sum_j u_j u_j^T / sigma_j^2)^-1 with u_j the unit vector
from p_j to x, the range information the estimate rests on.

The answer is only as good as the geometry: with neighbours nearly coplanar (or collinear) the
system is ill-conditioned and a mirror solution across their plane fits as well, so the function
refuses (returns None) unless the spread of the neighbours is three-dimensional enough.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from .errors import FgRefineError
from .types import Neighbour, check_neighbours

__all__ = ["multilaterate", "multilaterate_arrays", "MIN_SPREAD_RATIO"]

#: Smallest accepted ratio of the least to the largest singular value of the centred neighbour
#: positions (1: a perfectly round spread; 0: coplanar).
MIN_SPREAD_RATIO = 0.1


def multilaterate(neighbours: Iterable[Neighbour], min_spread_ratio: float = MIN_SPREAD_RATIO
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """(position m, covariance m^2) from the ranges to ``neighbours`` of positive weight, or None
    when fewer than four remain or their spread is too flat (see the module docstring).

    Each neighbour's range sigma is scaled by its weight as in the graph (sigma / sqrt(weight)).
    """
    if not 0.0 < min_spread_ratio <= 1.0:
        raise FgRefineError(f"min_spread_ratio must be in (0, 1], got {min_spread_ratio!r}")
    items = [nb for nb in check_neighbours(neighbours) if nb.weight > 0.0]
    if not items:
        return None
    return multilaterate_arrays(np.array([nb.position for nb in items]),
                                np.array([nb.range for nb in items]),
                                np.array([nb.range_sigma / np.sqrt(nb.weight) for nb in items]),
                                min_spread_ratio)


def multilaterate_arrays(positions: np.ndarray, ranges: np.ndarray, sigmas: np.ndarray,
                         min_spread_ratio: float = MIN_SPREAD_RATIO
                         ) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`multilaterate` on arrays: positions (K, 3) m, ranges (K,) m, sigmas (K,) m."""
    if not 0.0 < min_spread_ratio <= 1.0:
        raise FgRefineError(f"min_spread_ratio must be in (0, 1], got {min_spread_ratio!r}")
    p, d, sigma = positions, ranges, sigmas
    if len(d) < 4:
        return None
    centred = p - p.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if not sv[0] > 0.0 or sv[2] / sv[0] < min_spread_ratio:
        return None
    sq = np.einsum("jk,jk->j", p, p)
    a = 2.0 * centred
    b = (sq - sq.mean()) - (d * d - (d * d).mean())
    w = 1.0 / sigma**2
    x = np.linalg.solve(a.T @ (w[:, None] * a), a.T @ (w * b))
    diff = x - p
    dist = np.linalg.norm(diff, axis=1)
    if np.any(dist == 0.0):
        return None
    u = diff / dist[:, None]
    info = np.einsum("j,ji,jk->ik", w, u, u)
    cov = np.linalg.inv(info)
    return x, 0.5 * (cov + cov.T)
