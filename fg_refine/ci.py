"""Covariance intersection of the own prior with the range information
(``RefineConfig.fusion = "covariance_intersection"``).

A neighbour's broadcast state already contains ranges to us and so our own earlier states; the
prior of this epoch (fused over time) contains them too. Adding the two informations as if
independent, Lambda = Lambda_p + Lambda_r, is then overconfident. Covariance intersection is
consistent for any correlation between the two:

    Lambda(w) = w Lambda_p + (1 - w) Lambda_r,   w in (0, 1],

with w chosen to minimise det Lambda(w)^-1 (log det Lambda(w) is concave in w, so its
derivative tr(Lambda(w)^-1 (Lambda_p - Lambda_r)) falls monotonically and bisection finds the
root; w = 1 when that derivative is still >= 0 at 1, i.e. tr(Lambda_p^-1 Lambda_r) <= 3).
In the graph this is the prior at Sigma~ / w and every range weight times (1 - w). Lambda_r is
read off a first solve: the information of the posterior minus the prior's,
H(p^) - Sigma~^-1, its negative eigenvalues (rounding) set to 0.
"""

from __future__ import annotations

import numpy as np

__all__ = ["intersection_weight", "range_information", "weight_after_solve"]

#: The smallest weight given to the prior (the bisection's lower end).
MIN_WEIGHT = 1e-6


def range_information(prior_info: np.ndarray, posterior_cov: np.ndarray) -> np.ndarray:
    """Lambda_r = Sigma^-1 - Lambda_p, projected on the PSD cone; (..., 3, 3)."""
    lam = np.linalg.inv(posterior_cov) - prior_info
    lam = 0.5 * (lam + np.swapaxes(lam, -1, -2))
    vals, vecs = np.linalg.eigh(lam)
    vals = np.maximum(vals, 0.0)
    return np.einsum("...ik,...k,...jk->...ij", vecs, vals, vecs)


def intersection_weight(prior_info: np.ndarray, range_info: np.ndarray,
                        iterations: int = 60) -> np.ndarray:
    """w of the module docstring for each of (..., 3, 3) pairs (a scalar array for one)."""
    a = np.asarray(prior_info, dtype=float)
    b = np.asarray(range_info, dtype=float)
    d = a - b

    def slope(w):
        j = w[..., None, None] * a + (1.0 - w)[..., None, None] * b
        return np.trace(np.linalg.solve(j, d), axis1=-2, axis2=-1)

    shape = a.shape[:-2]
    lo = np.full(shape, MIN_WEIGHT)
    hi = np.ones(shape)
    at_one = slope(hi) >= 0.0
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        up = slope(mid) > 0.0
        lo = np.where(up, mid, lo)
        hi = np.where(up, hi, mid)
    return np.where(at_one, 1.0, 0.5 * (lo + hi))


def weight_after_solve(prior_covariance: np.ndarray, posterior_covariance: np.ndarray,
                       prior_jitter_m2: float = 0.0) -> np.ndarray:
    """w for problems whose independent solve gave ``posterior_covariance``: Lambda_p from the
    prior (with the graph's jitter), Lambda_r read off the solve. (..., 3, 3) in, (...) out."""
    prior_info = np.linalg.inv(prior_covariance + prior_jitter_m2 * np.eye(3))
    return intersection_weight(prior_info, range_information(prior_info, posterior_covariance))
