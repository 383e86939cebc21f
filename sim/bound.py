"""The posterior Cramer-Rao bound of the whole swarm over time (Tichavsky, Muravchik and Nehorai
1998, for linear motion): what no causal estimator of the swarm's positions can beat under the
measurement and motion models, counting everything measured up to now.

State of run r: x = (p_1..p_N, v_1..v_N), 6N numbers, moving as the simulator moves the truth:
v' = v + a, a ~ N(0, accel_sigma^2 I) per epoch, p' = p + dt v'; where that step crossed a wall,
the coordinate and its velocity are mirrored, p' = 2 W - (p + dt v'), v'' = -v', whose Jacobian
is the same map with that axis's sign flipped (S = diag(+-1)). With F the linear map and Q the
noise of a, the bound's covariance form is

    P^-_k = S_k (F P_{k-1} F^T + Q) S_k,        P_k = ((P^-_k)^{-1} + M_k)^{-1},

P_0 the initial states' true error covariance and a velocity spread of init_speed_sigma_mps, M_k the
Fisher information of epoch k's measurements at the true positions: Sigma_i^{-1} on p_i for each
honest UAV's unspoofed fix (its true covariance), and for each range honest UAV i measured to honest
UAV j, u u^T / sigma_d^2 on (p_i, p_i) and (p_j, p_j) and -u u^T / sigma_d^2 across, u the unit
vector j -> i. Malicious UAVs measure nothing, and their fixes and the ranges to them carry no
information here. The trace of P_k's p_i block is the bound's m^2 for UAV i.

This is the bound of an estimator that knows the walls (the reflections are deterministic given
the state) and the Gaussian acceleration: the speed limit's clipping is left out (rare; a clipped
step would carry more information, not less). A recorded world has no model: its bound takes the
recording's own motion RMS as a Gaussian acceleration and no walls. Dense 6N x 6N matrices:
computed for up to POSTERIOR_BOUND_MAX_UAVS UAVs, NaN above.
"""

from __future__ import annotations

import numpy as np

__all__ = ["PosteriorBound", "POSTERIOR_BOUND_MAX_UAVS"]

#: Above this many UAVs the bound (a dense 6N x 6N covariance per run) is not computed.
POSTERIOR_BOUND_MAX_UAVS = 50


class PosteriorBound:
    """The recursion of the module docstring for R runs of N UAVs."""

    def __init__(self, initial_cov: np.ndarray, speed_sigma_mps: float, accel_sigma_mps2: float,
                 dt_s: float, kinematic_sigma_m: float) -> None:
        r_count, n = initial_cov.shape[:2]
        self.n = n
        self.p = np.zeros((r_count, 6 * n, 6 * n))
        for i in range(n):
            self.p[:, 3 * i:3 * i + 3, 3 * i:3 * i + 3] = initial_cov[:, i]
        self.p[:, 3 * n:, 3 * n:] = speed_sigma_mps**2 * np.eye(3 * n)
        eye = np.eye(3 * n)
        self.f = np.block([[eye, dt_s * eye], [np.zeros_like(eye), eye]])
        g = np.vstack([dt_s * eye, eye])
        self.q = (accel_sigma_mps2 * dt_s) ** 2 * g @ g.T
        self.q[:3 * n, :3 * n] += kinematic_sigma_m**2 * eye

    def step(self, truth, reflected, fix_info, fix_used, recv_run, recv, send,
             sigma) -> np.ndarray:
        """Epoch k: truth (R, N, 3); reflected (R, N, 3) the coordinates mirrored at a wall in
        the move to it; fix_info (R, N, 3, 3) the fixes' information, fix_used (R, N) which
        count; the ranges as (run, receiver, sender, sigma_d) arrays (P,), already restricted
        to honest pairs. Returns the bound's trace per (run, UAV), m^2."""
        n = self.n
        pred = self.f @ self.p @ self.f.T + self.q
        sign = np.where(reflected.reshape(-1, 3 * n), -1.0, 1.0)
        sign = np.concatenate([sign, sign], axis=1)  # the position and velocity of each axis
        pred = sign[:, :, None] * pred * sign[:, None, :]
        info = np.linalg.inv(pred)
        pos_info = np.zeros((truth.shape[0], n, n, 3, 3))
        idx = np.arange(n)
        pos_info[:, idx, idx] = np.where(fix_used[..., None, None], fix_info, 0.0)
        d = truth[recv_run, recv] - truth[recv_run, send]
        dist = np.linalg.norm(d, axis=-1)
        ok = dist > 0.0
        u = d[ok] / dist[ok, None]
        w = np.einsum("pi,pj->pij", u, u) / sigma[ok, None, None] ** 2
        rr, ii, jj = recv_run[ok], recv[ok], send[ok]
        np.add.at(pos_info, (rr, ii, ii), w)
        np.add.at(pos_info, (rr, jj, jj), w)
        np.add.at(pos_info, (rr, ii, jj), -w)
        np.add.at(pos_info, (rr, jj, ii), -w)
        info[:, :3 * n, :3 * n] += pos_info.transpose(0, 1, 3, 2, 4).reshape(-1, 3 * n, 3 * n)
        self.p = np.linalg.inv(info)
        diag = np.diagonal(self.p[:, :3 * n, :3 * n], axis1=1, axis2=2)
        return diag.reshape(-1, n, 3).sum(axis=-1)
