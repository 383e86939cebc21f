"""Covariance intersection of the own prior with the range information
(``RefineConfig.fusion = "covariance_intersection"``), and its split form
(``"split_intersection"``, the second half of this module).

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

from .geometry import line_of_sight

__all__ = ["intersection_weight", "range_information", "weight_after_solve", "split_weight",
           "noise_information"]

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


# --- split covariance intersection (RefineConfig.fusion = "split_intersection") --------------
#
# Each side's covariance is split into a part from information the other side cannot have seen
# (independent, A) and the rest (dependent, D, correlated with the other side in any way):
#
#     prior      A_0 + D_0                    (the node's filter, fg_refine.motion)
#     range k    r_k = sigma_k^2 + u_k^T A_k u_k  +  u_k^T D_k u_k
#                      (the range noise and the neighbour's independent part; its dependent part)
#
# and for any omega in (0, 1) the fusion of A_0 + D_0 / omega with ranges of variance
# r_k^A + r_k^D / (1 - omega) is consistent (Julier and Uhlmann's split covariance
# intersection): the dependent parts are intersected, the independent ones added. omega is the
# one that minimises tr Sigma(omega) of the posterior linearised at the prior mean,
#
#     Sigma(omega)^-1 = (A_0 + D_0 / omega)^-1
#                       + sum_k w_k u_k u_k^T / (r_k^A + r_k^D / (1 - omega)),
#
# found by golden-section search on [MIN_WEIGHT, 1 - MIN_WEIGHT] (SPLIT_ITERATIONS steps shrink
# the bracket to 0.618^40 ~ 4e-9 of its length).

#: Golden-section steps of the split weight's search.
SPLIT_ITERATIONS = 40
_GOLD = 0.5 * (5.0**0.5 - 1.0)


def _split_trace(w, a0, d0, u, r_ind, r_dep, weights):
    """tr Sigma(omega) of the block comment above, for one omega per row."""
    prior = a0 + d0 / w[:, None, None]
    r = r_ind + r_dep / (1.0 - w)[:, None]
    info = np.linalg.inv(prior) + np.einsum("bk,bki,bkj->bij", weights / r, u, u)
    return np.trace(np.linalg.inv(info), axis1=1, axis2=2)


def split_weight(prior_independent, prior_dependent, prior_position, positions, r_independent,
                 r_dependent, weights) -> np.ndarray:
    """omega (B,) of split covariance intersection (the block comment above): A_0, D_0 (B, 3, 3)
    m^2, the prior mean (B, 3), the neighbours' positions (B, K, 3), the ranges' independent and
    dependent variances (B, K) m^2 and their weights (B, K) (0: no factor)."""
    u, _ = line_of_sight(np.asarray(prior_position, dtype=float), np.asarray(positions, float))
    args = (prior_independent, prior_dependent, u, r_independent, r_dependent, weights)
    b = u.shape[0]
    lo, hi = np.full(b, MIN_WEIGHT), np.full(b, 1.0 - MIN_WEIGHT)
    for _ in range(SPLIT_ITERATIONS):
        left, right = hi - _GOLD * (hi - lo), lo + _GOLD * (hi - lo)
        lower = _split_trace(left, *args) < _split_trace(right, *args)
        hi, lo = np.where(lower, right, hi), np.where(lower, lo, left)
    return 0.5 * (lo + hi)


def noise_information(position, positions, sigma_noise, sigma_used, weights) -> np.ndarray:
    """The share of the ranges' information that their own noise carries, at the estimate:
    sum_k w_k u_k u_k^T sigma_k^2 / s_k^4 (B, 3, 3), s_k the sigma the graph used (B, K), sigma_k
    the range's own (B, K), w_k the weight (0 for factors that did not enter). It is the part of
    the posterior's information that no neighbour holds (fg_refine.motion.condition_split)."""
    u, _ = line_of_sight(np.asarray(position, dtype=float), np.asarray(positions, dtype=float))
    share = weights * sigma_noise**2 / sigma_used**4
    return np.einsum("bk,bki,bkj->bij", share, u, u)
