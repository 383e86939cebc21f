"""The constant-velocity motion model of ``NodeConfig.motion_model = "constant_velocity"``.

A node keeps x = (p, v), position (m) and velocity (m/s), with a 6 x 6 covariance P (blocks
P_pp m^2, P_pv m^2/s, P_vv m^2/s^2). Per epoch of dt seconds:

    predict    x <- F x,  P <- F P F^T + Q,   F = [[I, dt I], [0, I]],
               Q = sigma_a^2 [[dt^4/4 I, dt^3/2 I], [dt^3/2 I, dt^2 I]]
               (a white acceleration of sigma_a m/s^2 per axis, constant over each epoch);
    fix        a Kalman update with H = [I 0] and the fix's covariance R;
    velocity   (a measured velocity, when the world gives one) the same with H = [0 I];
    refine     the graph of Algorithm 1 takes the position marginal (x_p, P_pp) as its prior and
               returns the posterior (p^, Sigma^) of the position alone. The ranges say nothing
               about v directly, so v follows through its correlation with p (the Gaussian
               conditional, exact for any measurement of p alone):
                   G = P_xp P_pp^-1,  x <- x + G (p^ - x_p),  P <- P - G (P_pp - Sigma^) G^T,
               which leaves the position block equal to Sigma^.

Every function works on one state ((6,), (6, 6)) or on a batch ((B, 6), (B, 6, 6)).
"""

from __future__ import annotations

import numpy as np

__all__ = ["initial_motion", "predict", "update", "condition_on_position"]

_P = slice(0, 3)
_V = slice(3, 6)


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))


def initial_motion(position, covariance, speed_sigma_mps: float):
    """x = (p, 0), P = diag(Sigma, speed_sigma^2 I): a state whose velocity is unknown up to
    the swarm's spread of speeds (m/s per axis)."""
    position = np.asarray(position, dtype=float)
    covariance = np.asarray(covariance, dtype=float)
    x = np.concatenate([position, np.zeros_like(position)], axis=-1)
    p6 = np.zeros(covariance.shape[:-2] + (6, 6))
    p6[..., _P, _P] = covariance
    p6[..., _V, _V] = speed_sigma_mps**2 * np.eye(3)
    return x, p6


def predict(x, p6, dt_s: float, accel_sigma_mps2: float):
    """(F x, F P F^T + Q) for an epoch of ``dt_s`` seconds (see the module docstring)."""
    x = np.asarray(x, dtype=float)
    p6 = np.asarray(p6, dtype=float)
    f = np.eye(6)
    f[_P, _V] = dt_s * np.eye(3)
    a2 = accel_sigma_mps2**2
    q = np.zeros((6, 6))
    q[_P, _P] = a2 * dt_s**4 / 4.0 * np.eye(3)
    q[_P, _V] = q[_V, _P] = a2 * dt_s**3 / 2.0 * np.eye(3)
    q[_V, _V] = a2 * dt_s**2 * np.eye(3)
    x_new = np.einsum("ij,...j->...i", f, x)
    return x_new, _sym(f @ p6 @ f.T + q)


def update(x, p6, z, r, block: str = "position"):
    """Kalman update by a measurement z (3,) of the ``position`` or ``velocity`` block with
    covariance r (3, 3): K = P H^T (H P H^T + R)^-1, x + K (z - H x), P - K H P."""
    idx = {"position": _P, "velocity": _V}[block]
    x = np.asarray(x, dtype=float)
    p6 = np.asarray(p6, dtype=float)
    s = p6[..., idx, idx] + np.asarray(r, dtype=float)
    cross = p6[..., :, idx]                                    # P H^T, (..., 6, 3)
    # K = cross S^-1; S symmetric, so K^T = S^-1 cross^T
    gain = np.swapaxes(np.linalg.solve(s, np.swapaxes(cross, -1, -2)), -1, -2)
    innov = np.asarray(z, dtype=float) - x[..., idx]
    x_new = x + np.einsum("...ij,...j->...i", gain, innov)
    return x_new, _sym(p6 - gain @ np.swapaxes(cross, -1, -2))


def condition_on_position(x, p6, position, covariance):
    """The state after the position marginal (x_p, P_pp) became (``position``, ``covariance``)
    by a measurement of the position alone: G = P_xp P_pp^-1, x + G (p^ - x_p),
    P - G (P_pp - Sigma^) G^T (module docstring)."""
    x = np.asarray(x, dtype=float)
    p6 = np.asarray(p6, dtype=float)
    cross = p6[..., :, _P]                                     # (..., 6, 3)
    gain = np.swapaxes(np.linalg.solve(p6[..., _P, _P], np.swapaxes(cross, -1, -2)), -1, -2)
    shift = np.asarray(position, dtype=float) - x[..., _P]
    x_new = x + np.einsum("...ij,...j->...i", gain, shift)
    drop = p6[..., _P, _P] - np.asarray(covariance, dtype=float)
    p_new = p6 - gain @ drop @ np.swapaxes(gain, -1, -2)
    p_new = _sym(p_new)
    # the position block is the posterior itself (exactly, not up to rounding)
    p_new[..., _P, _P] = _sym(np.asarray(covariance, dtype=float))
    return x_new, p_new
