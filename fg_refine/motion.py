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

With own-fix integrity (fg_refine.integrity) the state carries a third block, b (m): the error of
the fix that the receiver does not report, x = (p, v, b) with a 9 x 9 covariance. While the fix
is trusted b = 0 with P_bb = 0 and nothing changes. While the fix is suspect b is open: it starts
at 0 with the integrity test's uncertainty about it (fg_refine.node), walks by (a_b dt^2)^2 I
per epoch (``bias_accel``, the motion model's sigma_a: a spoofer that pulls the fix more
abruptly than the UAV can accelerate is seen by the motion model anyway), and the fix measures
p + b (H = [I 0 I]). The fix then carries how the UAV moved (its increments), the ranges say
where it is, and b is their difference.

With ``fix_correlation = "estimated"`` (the default) b is always open: it is the fix's whole
error, a first-order Gauss-Markov process of the reported covariance Sigma and lag-one
correlation rho (estimated online, fg_refine.fixerror):

    predict    b <- rho b,  P <- F P F^T + Q with the b rows and columns of F P F^T times rho
               and Q_bb = (1 - rho^2) Sigma (rho = 1 while the fix is suspect: a spoofer's
               offset does not fade);
    fix        z = p + b exactly (H = [I 0 I], R = 0: the error is the state b); while the fix
               is suspect b is the spoofer's offset and R = (1 - rho^2) Sigma the part of the
               receiver's error that is new each epoch;
    new error  when the receiver starts a new accuracy regime (its first fix, a re-acquisition),
               b restarts at 0 with P_bb = Sigma, uncorrelated with (p, v);
    unknown    before the first sample of rho (a regime's second fix), rho may be anything in
               [0, 1]: b walks, rho = 1 with Q_bb = 2 Sigma, the largest change any rho gives
               (Var(b_t - b_{t-1}) = 2 (1 - rho) Sigma). A fix then adds no level to the first
               one's and its increment counts at white noise's variance: for fix weights a on
               z_{t-1} and c >= 0 on z_t with a + c >= 0 the claimed variance exceeds the true
               one by 2 c (a (1 - rho) + c) Sigma >= 0 whatever rho is (counting the two as
               independent, rho = 0, would be overconfident by the shared error).

With rho = 0 this is the white filter exactly (b is redrawn every epoch and z = p + b is a fix of
covariance Sigma); with rho near 1 consecutive fixes share their error and count as one.

Every function works on one state ((6,), (6, 6)) or on a batch ((B, 6), (B, 6, 6)), and on the
9-dimensional state alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import ConstantVelocity, RandomWalk, Static

__all__ = ["initial_motion", "predict", "update", "condition_on_position", "carry",
           "fuse_with_prediction", "start", "FixError", "split_prior",
           "split_posterior"]

_P = slice(0, 3)
_V = slice(3, 6)
_B = slice(6, 9)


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


@dataclass(frozen=True)
class FixError:
    """The fix-error process of B rows for one epoch (the module docstring): ``rho`` (B,) its
    lag-one correlation, ``sigma`` (B, 3, 3) m^2 its stationary covariance, ``restart`` (B,)
    rows whose receiver starts a new error now, ``noise`` (B, 3, 3) m^2 or None: the fix's own
    measurement noise beside b (0 when b is its whole error; while the fix is suspect b is a
    spoofer's offset that does not fade, rho = 1, and the receiver's error of each epoch that
    the offset cannot carry is this noise, (1 - rho^2) Sigma with rho the estimated one);
    ``unknown`` (B,) or None: rows whose rho is not estimated yet, whose b walks by 2 Sigma
    (rho must be 1 there; the module docstring)."""

    rho: np.ndarray
    sigma: np.ndarray
    restart: np.ndarray
    noise: np.ndarray | None = None
    unknown: np.ndarray | None = None


def _restart_fix_error(x, p6, rows, sigma) -> None:
    """b = 0 with P_bb = ``sigma`` (rows', (m, 3, 3)), uncorrelated with (p, v), in place."""
    x[rows, _B] = 0.0
    p6[rows, _B, :] = 0.0
    p6[rows, :, _B] = 0.0
    p6[rows, _B, _B] = sigma


def predict(x, p6, dt_s: float, accel_sigma_mps2: float, bias_accel=None, fix_error=None):
    """(F x, F P F^T + Q) for an epoch of ``dt_s`` seconds (see the module docstring).
    ``bias_accel`` (B,) m/s^2: the walk a_b of each row's fix-error block, (a_b dt^2)^2 I per
    epoch (9-dimensional states; 0 for a closed block). ``fix_error``: a :class:`FixError`
    whose rho and sigma carry the b block as a Gauss-Markov process (None: b held)."""
    x = np.asarray(x, dtype=float)
    p6 = np.asarray(p6, dtype=float)
    dim = x.shape[-1]
    f = np.eye(dim)
    f[_P, _V] = dt_s * np.eye(3)
    a2 = accel_sigma_mps2**2
    q = np.zeros((dim, dim))
    q[_P, _P] = a2 * dt_s**4 / 4.0 * np.eye(3)
    q[_P, _V] = q[_V, _P] = a2 * dt_s**3 / 2.0 * np.eye(3)
    q[_V, _V] = a2 * dt_s**2 * np.eye(3)
    x_new = np.einsum("ij,...j->...i", f, x)
    p_new = f @ p6 @ f.T + q
    if fix_error is not None:
        rho = np.asarray(fix_error.rho, dtype=float)
        x_new[..., _B] *= rho[..., None]
        p_new[..., _B, :] *= rho[..., None, None]
        p_new[..., :, _B] *= rho[..., None, None]
        p_new[..., _B, _B] += (1.0 - rho**2)[..., None, None] * fix_error.sigma
        if fix_error.unknown is not None:
            walk = np.asarray(fix_error.unknown, dtype=float)[..., None, None]
            p_new[..., _B, _B] += 2.0 * walk * fix_error.sigma
    if bias_accel is not None:
        step = np.asarray(bias_accel, dtype=float) * dt_s**2
        p_new[..., _B, _B] += step[..., None, None] ** 2 * np.eye(3)
    return x_new, _sym(p_new)


def _observation(dim: int, block: str) -> np.ndarray:
    """H (3, dim) of a measurement of the ``position``, ``velocity`` or ``fix`` block (a fix
    measures p + b on a 9-dimensional state, p on a 6-dimensional one)."""
    h = np.zeros((3, dim))
    h[:, _V if block == "velocity" else _P] = np.eye(3)
    if block == "fix" and dim == 9:
        h[:, _B] = np.eye(3)
    return h


def _gain(p6, r, block: str):
    """(K, H, P H^T) of a Kalman update: K = P H^T (H P H^T + R)^-1."""
    h = _observation(p6.shape[-1], block)
    cross = p6 @ h.T                                           # P H^T, (..., n, 3)
    s = h @ cross + np.asarray(r, dtype=float)
    # K = cross S^-1; S symmetric, so K^T = S^-1 cross^T
    gain = np.swapaxes(np.linalg.solve(s, np.swapaxes(cross, -1, -2)), -1, -2)
    return gain, h, cross


def update(x, p6, z, r, block: str = "position"):
    """Kalman update by a measurement z (3,) of the ``position`` or ``velocity`` block with
    covariance r (3, 3): K = P H^T (H P H^T + R)^-1, x + K (z - H x), P - K H P. ``fix``: a
    fix, which measures p + b on a 9-dimensional state (p on a 6-dimensional one)."""
    return _update_parts(x, p6, z, r, block)[:2]


def _update_parts(x, p6, z, r, block: str, parts=()):
    """:func:`update`, and the covariance parts (each (..., n, n)) that it makes of P's parts
    with the same gain: (I - K H) C (I - K H)^T each (the measurement's own noise K R K^T is
    new, fresh information and belongs to none of them). Returns (x, P, parts)."""
    x = np.asarray(x, dtype=float)
    p6 = np.asarray(p6, dtype=float)
    gain, h, cross = _gain(p6, r, block)
    innov = np.asarray(z, dtype=float) - np.einsum("ij,...j->...i", h, x)
    x_new = x + np.einsum("...ij,...j->...i", gain, innov)
    m = np.eye(p6.shape[-1]) - gain @ h if parts else None
    new_parts = tuple(_sym(m @ c @ np.swapaxes(m, -1, -2)) for c in parts)
    return x_new, _sym(p6 - gain @ np.swapaxes(cross, -1, -2)), new_parts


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


def split_posterior(x, p_used, fresh, position, covariance, noise_info):
    """The state after split intersection (fg_refine.ci) refined its position: conditioned as in
    :func:`condition_on_position` on the prior the graph used, P' = P + D (1/omega - 1) (the
    prior's shared part D intersected), and the fresh part of the new covariance, the part that
    no neighbour holds: the old fresh part through the update, M A M^T with
    M = I - G (I - Sigma^ P'_pp^-1) E (G = P'_xp P'_pp^-1, E picking p), plus what the ranges' own
    noise gave, G Sigma^ J_n Sigma^ G^T (``noise_info`` J_n, fg_refine.ci.noise_information).
    Returns (x, P, fresh)."""
    x_new, p_new = condition_on_position(x, p_used, position, covariance)
    p_used = np.asarray(p_used, dtype=float)
    covariance = np.asarray(covariance, dtype=float)
    gain = np.swapaxes(np.linalg.solve(p_used[..., _P, _P],
                                       np.swapaxes(p_used[..., :, _P], -1, -2)), -1, -2)
    kept = np.swapaxes(np.linalg.solve(p_used[..., _P, _P], covariance), -1, -2)  # Sigma^ P'^-1
    m = np.broadcast_to(np.eye(p_used.shape[-1]), p_used.shape).copy()
    m[..., :, _P] -= gain @ (np.eye(3) - kept)
    spread = gain @ covariance
    fresh_new = (m @ fresh @ np.swapaxes(m, -1, -2)
                 + spread @ noise_info @ np.swapaxes(spread, -1, -2))
    return x_new, p_new, within(p_new, fresh_new)


def _psd(a: np.ndarray) -> np.ndarray:
    """The positive semidefinite part of symmetric matrices (negative eigenvalues set to 0)."""
    vals, vecs = np.linalg.eigh(_sym(a))
    return np.einsum("...ik,...k,...jk->...ij", vecs, np.maximum(vals, 0.0), vecs)


def within(p6, part):
    """``part`` held to 0 <= part <= P in the semidefinite order (rounding in the updates of a
    nearly singular state can leave it a little outside): its positive part, then P minus the
    positive part of what is left."""
    return _sym(p6 - _psd(p6 - _psd(part)))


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
          fix_covariance, dt_s, velocity=None, velocity_cov=None, bias_accel=None,
          fix_error=None, fresh=None):
    """This epoch's prior for B rows under ``model`` (the module docstring).

    position (B, 3), covariance (B, 3, 3): the previous refined states (rows without one,
    ``has_state`` False, are ignored); state6: the (x, P) of ConstantVelocity, else None;
    fix_available (B,), fix_position (B, 3) and fix_covariance (B, 3, 3) (after Algorithm 2's
    inflation); dt_s the time since the last step (None: the model's default_dt_s); velocity
    (B, 3) and velocity_cov (B, 3, 3): a measured velocity, or None (Static ignores it);
    bias_accel (B,): see :func:`predict` (ConstantVelocity with a fix-error block only);
    fix_error: a :class:`FixError` (``fix_correlation = "estimated"``): b is the fix's error
    and the fix measures p + b exactly. fresh (B, n, n): the part of the last posterior's
    covariance from the information of its own epoch (:func:`split_posterior`), for split
    intersection; the new state6 is then (x, P, (D, R)) with D the prior's part that may be
    shared with the neighbours and R the part from the last epoch's information
    (:func:`split_prior`). Returns (prior position, prior covariance, the new state6 or None);
    rows with neither a fix nor a state are NaN.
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
    return _carry_moving(model, state6, has_state, fix_available, fix_position, fix_covariance,
                         dt, velocity, velocity_cov, bias_accel, fix_error, fresh)


def _carry_moving(model, state6, has_state, fix_available, fix_position, fix_covariance, dt,
                  velocity, velocity_cov, bias_accel, fix_error, fresh):
    """:func:`carry` for ConstantVelocity."""
    parts = None if fresh is None else split_prior(state6, fresh, dt, fix_error)
    x, p6 = predict(*state6, dt, model.accel_sigma_mps2, bias_accel, fix_error)
    if velocity is not None:
        x, p6, moved = _update_parts(x, p6, velocity, velocity_cov, "velocity", parts or ())
        parts = moved if parts is not None else None
    x, p6 = x.copy(), p6.copy()
    parts = None if parts is None else tuple(c.copy() for c in parts)
    r = fix_covariance
    if fix_error is not None:
        restart = np.flatnonzero(fix_error.restart & has_state)
        _restart_fix_error(x, p6, restart, fix_error.sigma[restart])
        r = np.zeros_like(fix_covariance) if fix_error.noise is None else fix_error.noise
        for c in parts or ():  # a new error is new information
            c[restart, _B, :], c[restart, :, _B] = 0.0, 0.0
    fused = np.flatnonzero(fix_available & has_state)
    if fused.size:
        x[fused], p6[fused], moved = _update_parts(
            x[fused], p6[fused], fix_position[fused], r[fused], "fix",
            tuple(c[fused] for c in parts or ()))
        for c, new in zip(parts or (), moved, strict=True):
            c[fused] = new
    new = np.flatnonzero(fix_available & ~has_state)
    if new.size:
        x_new, p_new = initial_motion(fix_position[new], fix_covariance[new],
                                      model.speed_sigma_mps)
        x[new], p6[new] = 0.0, 0.0
        x[new, :6], p6[new, :6, :6] = x_new, p_new
        if fix_error is not None:  # p = z - b: the fix's error is the position's
            p6[new, _B, _B] = fix_covariance[new]
            p6[new, _P, _B] = p6[new, _B, _P] = -fix_covariance[new]
        for c in parts or ():
            c[new] = 0.0
    state = (x, p6) if parts is None else (x, p6, parts)
    return x[:, :3].copy(), p6[:, :3, :3].copy(), state


def split_prior(state6, fresh, dt_s: float, fix_error=None):
    """The parts of this epoch's predicted covariance for split intersection (fg_refine.ci):
    D = F (P - fresh) F^T, what the last posterior held before its own epoch (it has been
    broadcast, so a neighbour's report may share it), and R = F fresh F^T, what the last epoch
    added (no neighbour's report heard now can hold it: it was composed at the end of the last
    epoch from messages of the epoch before). The process noise Q, and in the update the fix,
    are this epoch's own information: P - D - R. F as in :func:`predict` (the error block
    fading by rho), Q left out."""
    x, p6 = state6
    fading = None if fix_error is None else FixError(fix_error.rho, 0.0 * fix_error.sigma,
                                                     fix_error.restart)
    _, dependent = predict(x, p6 - fresh, dt_s, 0.0, None, fading)
    _, recent = predict(x, fresh, dt_s, 0.0, None, fading)
    return dependent, recent


def start(model, position, covariance, fix_error: bool = False):
    """The state6 of rows that start at (position, covariance) (ConstantVelocity: velocity 0
    with the model's speed sigma; with ``fix_error`` a closed fix-error block after it, b = 0,
    P_bb = 0), or None for the other models."""
    if not isinstance(model, ConstantVelocity):
        return None
    x, p6 = initial_motion(position, covariance, model.speed_sigma_mps)
    if fix_error:
        x = np.concatenate([x, np.zeros(x.shape[:-1] + (3,))], axis=-1)
        p9 = np.zeros(p6.shape[:-2] + (9, 9))
        p9[..., :6, :6] = p6
        p6 = p9
    return x, p6
