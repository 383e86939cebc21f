"""Line-of-sight geometry shared by trust and the range factors (metres, m^2)."""

from __future__ import annotations

import numpy as np

__all__ = ["line_of_sight", "line_of_sight_variance"]


def line_of_sight(origin: np.ndarray, position: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u (B, K, 3), distance (B, K) m): the unit vectors from ``position`` (B, K, 3) to
    ``origin`` (B, 3), 0 where the two coincide."""
    d = origin[:, None, :] - position
    n = np.sqrt(np.einsum("bkd,bkd->bk", d, d))
    return d / np.where(n > 0.0, n, 1.0)[..., None], n


def line_of_sight_variance(origin: np.ndarray, position: np.ndarray,
                           covariance: np.ndarray) -> np.ndarray:
    """u^T Sigma u (m^2) per (row, column), u the unit vector from ``position`` (B, K, 3) to
    ``origin`` (B, 3), Sigma = ``covariance`` (B, K, 3, 3); trace / 3 where the two coincide
    (no direction)."""
    u, n = line_of_sight(origin, position)
    proj = np.einsum("bki,bkij,bkj->bk", u, covariance, u)
    return np.where(n > 0.0, proj, np.trace(covariance, axis1=-2, axis2=-1) / 3.0)
