"""The motion models of a node (``NodeConfig.motion``): how the previous state is carried to now
and fused with this epoch's fix (:func:`carry`), and the constant-velocity filter behind
:class:`~fg_refine.config.ConstantVelocity`.

Static (published): the prior is the fix as it is; a missing fix gives the previous state with
its covariance times gamma_loss. RandomWalk: the previous state predicted by a random walk,
P = Sigma^ + (v dt)^2 I (or p^ + v_meas dt, Sigma^ + dt^2 Sigma_v with a measured velocity), is
fused with the fix by a Kalman update, K = P (P + Sigma~)^-1, mean p^ + K (p~ - p^), covariance
(I - K) P; a missing fix leaves the prediction (at the loss speed).

ConstantVelocity keeps x = (p, v), position (m) and velocity (m/s), with a 6 x 6 covariance P
(blocks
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

from .config import ConstantVelocity, RandomWalk, Static

__all__ = ["initial_motion", "predict", "update", "condition_on_position", "carry",
           "fuse_with_prediction", "start"]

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


def fuse_with_prediction(pred_position, pred_covariance, fix_position, fix_covariance):
    """Kalman update of a prediction (P) by a fix (R): K = P (P + R)^-1, mean = pred +
    K (fix - pred), covariance (I - K) P, symmetrised. (3,) / (3, 3) or batches (B, 3) /
    (B, 3, 3)."""
    pred_position = np.asarray(pred_position, dtype=float)
    pred = np.asarray(pred_covariance, dtype=float)
    s = pred + np.asarray(fix_covariance, dtype=float)
    # K = P S^-1, and S, P symmetric: K^T = S^-1 P
    gain = np.swapaxes(np.linalg.solve(s, pred), -1, -2)
    innov = np.asarray(fix_position, dtype=float) - pred_position
    mean = pred_position + np.einsum("...ij,...j->...i", gain, innov)
    cov = pred - gain @ pred
    return mean, _sym(cov)


def _walk(position, covariance, dt, speed_mps, velocity, velocity_cov):
    """The random walk's prediction: (p^, Sigma^ + (v dt)^2 I), or with a measured velocity
    (p^ + v dt, Sigma^ + dt^2 Sigma_v)."""
    if velocity is not None:
        return position + velocity * dt, covariance + dt * dt * velocity_cov
    reach = speed_mps * dt
    return position, covariance + reach * reach * np.eye(3)


def carry(model, position, covariance, state6, has_state, fix_available, fix_position,
          fix_covariance, dt_s, velocity=None, velocity_cov=None):
    """This epoch's prior for B rows under ``model`` (the module docstring).

    position (B, 3), covariance (B, 3, 3): the previous refined states (rows without one,
    ``has_state`` False, are ignored); state6: the (x, P) of ConstantVelocity, else None;
    fix_available (B,), fix_position (B, 3) and fix_covariance (B, 3, 3) (after Algorithm 2's
    inflation); dt_s the time since the last step (None: the model's default_dt_s); velocity
    (B, 3) and velocity_cov (B, 3, 3): a measured velocity, or None (Static ignores it).
    Returns (prior position, prior covariance, the new state6 or None); rows with neither a fix
    nor a state are NaN.
    """
    loss = ~fix_available
    if isinstance(model, Static):
        pos = np.where(loss[:, None], position, fix_position)
        cov = np.where(loss[:, None, None], covariance * model.gamma_loss, fix_covariance)
        return pos, cov, None
    dt = model.default_dt_s if dt_s is None else dt_s
    fused = np.flatnonzero(fix_available & has_state)
    if isinstance(model, RandomWalk):
        lost_pos, lost = _walk(position, covariance, dt, model.loss_speed_mps, velocity,
                               velocity_cov)
        pos = np.where(loss[:, None], lost_pos, fix_position)
        cov = np.where(loss[:, None, None], lost, fix_covariance)
        if fused.size:
            pred_pos, pred_cov = _walk(position, covariance, dt, model.process_speed_mps,
                                       velocity, velocity_cov)
            pos[fused], cov[fused] = fuse_with_prediction(pred_pos[fused], pred_cov[fused],
                                                          pos[fused], cov[fused])
        return pos, cov, None
    if not isinstance(model, ConstantVelocity):
        raise TypeError(f"unknown motion model {model!r}")
    x, p6 = predict(*state6, dt, model.accel_sigma_mps2)
    if velocity is not None:
        x, p6 = update(x, p6, velocity, velocity_cov, "velocity")
    x, p6 = x.copy(), p6.copy()
    if fused.size:
        x[fused], p6[fused] = update(x[fused], p6[fused], fix_position[fused],
                                     fix_covariance[fused], "position")
    fresh = np.flatnonzero(fix_available & ~has_state)
    if fresh.size:
        x[fresh], p6[fresh] = initial_motion(fix_position[fresh], fix_covariance[fresh],
                                             model.speed_sigma_mps)
    return x[:, :3].copy(), p6[:, :3, :3].copy(), (x, p6)


def start(model, position, covariance):
    """The state6 of rows that start at (position, covariance) (ConstantVelocity: velocity 0
    with the model's speed sigma), or None for the other models."""
    if isinstance(model, ConstantVelocity):
        return initial_motion(position, covariance, model.speed_sigma_mps)
    return None
