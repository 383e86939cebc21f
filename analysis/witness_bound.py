"""How soon could any node catch its own spoofed fix? A detection yardstick with perfect witnesses.

The own-fix test of the default (fg_refine.integrity) compares the fix with ranges to neighbours
whose broadcast positions carry their own errors. This module asks what a UAV's data could tell
if those positions were exact: a detector that knows every neighbour's true position, the
platform's motion model, the attack's onset and its shape, and otherwise has what the node has
(its fixes and the covariance its receiver reports, the ranges it measured and their sigmas).

It is a Kalman filter per UAV over x = (p, v, beta): position and velocity under the platform's
motion (a white velocity change of sigma_a dt per epoch, sigma_a the RMS of the real motion with
its walls, sim.run.platform_accel_sigma, as the centralized reference uses), and beta the
attack's horizontal offset rate (m per epoch; diffuse prior, N(0, 10^4 I)):

    fix        z_t = p_t + s_t E beta + n,   n ~ N(0, Sigma_z),  E = [[1, 0], [0, 1], [0, 0]],
               s_t = t - onset + 1 from the onset on (a drift; 1 for a jump), 0 before;
    range      d_j = ||p_t - y_j|| + w_j, linearised at the true position (u_j the unit vector
               from y_j to it): d_j - ||p_true - y_j|| + u_j^T p_true = u_j^T p_t + w_j.

From the onset on, T_t = beta^T P_beta^-1 beta of the filter's estimate is chi-square with 2
degrees of freedom when the fix is honest (the motion model's walls and speed limit aside), and
the first epoch with T_t > chi2_2(1 - alpha) is the detection. Knowing the neighbours' positions,
the onset and the shape, and linearising at the truth, all favour the detector: a target that it
misses is beyond a node that hears the same ranges.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

import sim
from fg_refine.integrity import chi2_quantile
from sim.adversary import SPOOFED_FIX_ONSETS as ATTACKS
from sim.world import RunDraws

from .experiments import run_seeds

__all__ = ["perfect_witness_detection", "ATTACKS"]


def _world(scenario: sim.Scenario, seeds: list[int]):
    """(truth (R, T, N, 3), fix (R, T, N, 3) NaN where missing, attacked (R, T, N), fix
    covariances (R, N, 3, 3), the states before epoch 0 (R, N, 3), the received messages as a
    table)."""
    messages: list = []
    rows = sim.run_many_lockstep(scenario, seeds, messages=messages, cramer_rao=False)
    w = scenario.world
    shape = (len(seeds), w.epochs, w.n_uavs)
    rows = rows.sort_values(["run", "epoch", "uav"], kind="stable")

    def xyz(prefix: str) -> np.ndarray:
        return np.stack([rows[f"{prefix}_{c}"].to_numpy().reshape(shape) for c in "xyz"], -1)

    draws = [RunDraws(scenario, s) for s in seeds]
    scale = np.stack([d.scale for d in draws])
    vertical = scenario.fixes.vertical_factor
    cov = (scale[..., None] * np.array([1.0, 1.0, vertical])) ** 2
    cov = cov[..., None] * np.eye(3)
    attacked = rows["own_fix_attacked"].to_numpy().reshape(shape)
    initial = np.stack([d.initial for d in draws])
    return xyz("truth"), xyz("local"), attacked, cov, initial, pd.DataFrame(messages)


def _padded_ranges(msgs: pd.DataFrame, truth: np.ndarray):
    """Per epoch, the received ranges as (B, K) arrays over B = runs x UAVs: the linearised
    measurement rho, its unit vectors u (B, K, 3), sigma and a mask."""
    r_count, epochs, n, _ = truth.shape
    out = []
    for t in range(epochs):
        m = msgs[msgs["epoch"] == t]
        row = m["run"].to_numpy() * n + m["uav"].to_numpy()
        slot = m.groupby(["run", "uav"]).cumcount().to_numpy()
        width = int(slot.max()) + 1 if slot.size else 1
        p = truth[m["run"].to_numpy(), t, m["uav"].to_numpy()]
        y = truth[m["run"].to_numpy(), t, m["neighbour"].to_numpy()]
        dist = np.linalg.norm(p - y, axis=1)
        u = (p - y) / dist[:, None]
        rho = m["range_m"].to_numpy() - dist + np.einsum("ki,ki->k", u, p)
        arrays = [np.zeros((r_count * n, width)), np.zeros((r_count * n, width, 3)),
                  np.ones((r_count * n, width)), np.zeros((r_count * n, width), dtype=bool)]
        for a, v in zip(arrays, (rho, u, m["range_sigma_m"].to_numpy(), True), strict=True):
            a[row, slot] = v
        out.append(arrays)
    return out


def _update(x, p, h, z, r, rows):
    """Kalman update of rows ``rows`` by scalar measurements z = h x + noise of variance r."""
    hp = np.einsum("bi,bij->bj", h, p[rows])
    s = np.einsum("bj,bj->b", hp, h) + r
    k = hp / s[:, None]
    x[rows] += k * (z - np.einsum("bi,bi->b", h, x[rows]))[:, None]
    p[rows] -= k[:, :, None] * hp[:, None, :]


def _statistics(scenario: sim.Scenario, seeds: list[int], onset: int, ramp: bool):
    """T per UAV and epoch from the onset on (R, T - onset, N), the victims (R, N), ranges an
    epoch."""
    from sim.run import platform_accel_sigma

    truth, fix, attacked, cov, initial, msgs = _world(scenario, seeds)
    r_count, epochs, n, _ = truth.shape
    b, dt = r_count * n, scenario.world.dt_s
    fx = scenario.fixes
    x = np.zeros((b, 8))
    x[:, :3] = initial.reshape(b, 3)
    p = np.zeros((b, 8, 8))
    p[:, :3, :3] = cov.reshape(b, 3, 3)
    p[:, 3:6, 3:6] = scenario.motion.init_speed_sigma_mps**2 * np.eye(3)
    p[:, 6:, 6:] = 1e4 * np.eye(2)
    q = (platform_accel_sigma(scenario) * dt) ** 2
    f = np.eye(8)
    f[:3, 3:6] = dt * np.eye(3)
    qm = np.zeros((8, 8))
    qm[:3, :3] = q * dt * dt * np.eye(3)
    qm[:3, 3:6] = qm[3:6, :3] = q * dt * np.eye(3)
    qm[3:6, 3:6] = q * np.eye(3)
    stats = np.full((r_count, epochs - onset, n), np.nan)
    for t, (rho, u, sig, mask) in enumerate(_padded_ranges(msgs, truth)):
        x, p = x @ f.T, f @ p @ f.T + qm
        s_t = 0.0 if t < onset else (float(t - onset + 1) if ramp else 1.0)
        zt = fix[:, t].reshape(b, 3)
        scale = fx.cold_factor**2 if t < fx.cold_epochs else 1.0
        rz = cov.reshape(b, 3, 3) * scale
        have = np.flatnonzero(np.isfinite(zt).all(axis=1))
        for axis in range(3):  # the fix's axes are independent (a diagonal covariance)
            h = np.zeros((have.size, 8))
            h[:, axis] = 1.0
            if axis < 2:
                h[:, 6 + axis] = s_t
            _update(x, p, h, zt[have, axis], rz[have, axis, axis], have)
        for k in range(rho.shape[1]):
            rows = np.flatnonzero(mask[:, k])
            h = np.zeros((rows.size, 8))
            h[:, :3] = u[rows, k]
            _update(x, p, h, rho[rows, k], sig[rows, k] ** 2, rows)
        if t >= onset:
            beta = x[:, 6:]
            stats[:, t - onset] = np.einsum("bi,bij,bj->b", beta, np.linalg.inv(p[:, 6:, 6:]),
                                            beta).reshape(r_count, n)
    return stats, attacked.any(axis=1), len(msgs) / max(r_count * epochs * n, 1)


def perfect_witness_detection(base: sim.Scenario | None = None, attack: str = "gnss-drift",
                              fractions: Sequence[float] = (0.2, 0.3), runs: int = 100,
                              seed: int = 1, alphas: Sequence[float] = (1e-2, 1e-3, 1e-5)
                              ) -> pd.DataFrame:
    """The module docstring's detector on ``runs`` runs of ``attack`` at each victim fraction.
    One row per fraction and alpha: ``detected_pct`` (victims whose T crossed the limit from the
    onset to the last epoch), ``detection_delay_median_epochs`` (over the detected, as in
    own_fix_sweep.csv), ``detected_within_5_pct``, ``bystander_over_limit_pct`` (the other
    UAVs' tests above the limit: the false alarms), ``ranges_per_epoch`` and ``victims``."""
    if attack not in ATTACKS:
        raise sim.ScenarioError(f"attack must be one of {', '.join(ATTACKS)}, got {attack!r}")
    fractions = list(fractions)
    if not fractions or len(set(fractions)) != len(fractions) or \
            not all(0.0 < f < 1.0 for f in fractions):
        raise sim.ScenarioError("fractions must be distinct victim fractions in (0, 1), got "
                                f"{fractions!r}")
    if not alphas or not all(0.0 < a < 1.0 for a in alphas):
        raise sim.ScenarioError(f"alphas must be levels in (0, 1), got {alphas!r}")
    base = base or sim.Scenario.paper()
    rows = []
    for fraction in fractions:
        scenario = base.with_(adversary={"attack": attack, "fraction": fraction})
        stats, victim, per_epoch = _statistics(scenario, run_seeds(seed, runs), ATTACKS[attack],
                                               attack != "gnss-jump")
        rows += [(attack, fraction, alpha, *_detection(stats, victim, alpha), per_epoch,
                  int(victim.sum())) for alpha in alphas]
    return pd.DataFrame(rows, columns=[
        "attack", "fraction", "alpha", "detected_pct", "detection_delay_median_epochs",
        "detected_within_5_pct", "bystander_over_limit_pct", "ranges_per_epoch", "victims"])


def _detection(stats: np.ndarray, victim: np.ndarray, alpha: float):
    """(detected %, median delay, detected within 5 epochs %, bystanders' tests over the limit
    %) of T (R, epochs from the onset, N) at level alpha."""
    over = stats > chi2_quantile(1.0 - alpha, 2)
    delay = np.argmax(over, axis=1)
    detected = over.any(axis=1) & victim
    delays = delay[detected]
    n_victims = max(int(victim.sum()), 1)
    return (100.0 * detected.sum() / n_victims,
            float(np.median(delays)) if delays.size else np.nan,
            100.0 * float((delays <= 5).sum()) / n_victims,
            100.0 * float(over.transpose(0, 2, 1)[~victim].mean()))
