"""The simulated world's pieces, each drawing from its own random stream.

Streams are split per component with numpy's SeedSequence, so every component draws the same
numbers for the same seed whatever the estimator does: two arms of a paired comparison (trust vs
no trust, preset A vs B) see the same truth, fixes, losses, ranges and attacks. Per-UAV draws are
made for the whole run at its start (one call per stream; numpy's generators give the same numbers
as drawing epoch by epoch); draws per link are made each epoch, in a canonical link order.
"""

from __future__ import annotations

import numpy as np

from .scenario import Scenario

__all__ = ["STREAMS", "streams", "reflect", "range_sigma", "RunDraws", "links_within",
           "DENSE_DISCOVERY_MAX"]

#: Names of the independent random streams of one run, in spawn order.
STREAMS = ("motion", "scales", "fix_noise", "loss", "ranging", "adversary_choice",
           "adversary_noise", "initial", "cohort", "links", "velocity")

#: Up to this many UAVs, neighbour discovery uses the all-pairs distance matrix; above it a
#: k-d tree (scipy.spatial.cKDTree), whose cost grows with N log N instead of N^2.
DENSE_DISCOVERY_MAX = 200


def streams(seed: int) -> dict[str, np.random.Generator]:
    """One generator per component, spawned from ``SeedSequence(seed)``."""
    children = np.random.SeedSequence(seed).spawn(len(STREAMS))
    return {name: np.random.default_rng(child)
            for name, child in zip(STREAMS, children, strict=True)}


def reflect(p: np.ndarray, v: np.ndarray, box_m: float) -> None:
    """Mirror coordinates that left [0, box_m] back inside and flip that velocity (in place)."""
    low = p < 0.0
    p[low] = -p[low]
    v[low] = -v[low]
    high = p > box_m
    p[high] = 2.0 * box_m - p[high]
    v[high] = -v[high]
    np.clip(p, 0.0, box_m, out=p)  # a step longer than the box cannot leave it either


def range_sigma(distance_m: np.ndarray, scenario: Scenario) -> np.ndarray:
    """sigma_d = sigma0 + slope * d (metres)."""
    return scenario.ranging.sigma0_m + scenario.ranging.slope * distance_m


class RunDraws:
    """Everything one run draws per UAV, made at its start from the run's streams.

    truth0 (N, 3), velocity0 (N, 3), accel (T, N, 3) motion noise; scale (N,); malicious (N,)
    and cohort (N,) masks; initial (N, 3) the noisy state before epoch 0; fix_noise (T, N, 3)
    standard normals; loss_u (T, N) uniforms; velocity_noise (T, N, 3) standard normals of the
    velocity sensor (None without one). ``rng`` keeps the streams for per-epoch link and
    attack draws.
    """

    def __init__(self, scenario: Scenario, seed: int) -> None:
        w, m, fx, adv = scenario.world, scenario.motion, scenario.fixes, scenario.adversary
        n, t = w.n_uavs, w.epochs
        self.rng = rng = streams(seed)
        self.truth0 = rng["motion"].uniform(0.0, w.box_m, (n, 3))
        self.velocity0 = np.clip(rng["motion"].normal(0.0, m.init_speed_sigma_mps, (n, 3)),
                                 -m.init_speed_clip_mps, m.init_speed_clip_mps)
        self.accel = rng["motion"].normal(0.0, m.accel_sigma_mps, (t, n, 3))
        self.scale = rng["scales"].uniform(fx.scale_min_m, fx.scale_max_m, n)
        self.malicious = np.zeros(n, dtype=bool)
        n_bad = int(round(adv.fraction * n))
        self.malicious[rng["adversary_choice"].choice(n, size=n_bad, replace=False)] = True
        self.cohort = np.zeros(n, dtype=bool)
        if fx.cohort_size:
            k = min(fx.cohort_size, n)
            self.cohort[rng["cohort"].choice(n, size=k, replace=False)] = True
        self.initial = self.truth0 + rng["initial"].normal(0.0, 1.0, (n, 3)) * self.scale[:, None]
        self.fix_noise = rng["fix_noise"].normal(0.0, 1.0, (t, n, 3))
        self.loss_u = rng["loss"].random((t, n))
        #: (T, N, 3) standard normals of the velocity sensor, or None without one
        self.velocity_noise = rng["velocity"].normal(0.0, 1.0, (t, n, 3)) \
            if fx.velocity_sigma_mps > 0 else None


def links_within(position: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """All ordered pairs (i, j), i != j, with ||p_i - p_j|| <= radius_m, sorted by (i, j)."""
    n = position.shape[0]
    if n <= DENSE_DISCOVERY_MAX:
        diff = position[:, None, :] - position[None, :, :]
        near = np.einsum("ijk,ijk->ij", diff, diff) <= radius_m * radius_m
        np.fill_diagonal(near, False)
        i, j = np.nonzero(near)  # row-major: sorted by (i, j)
        return i, j
    from scipy.spatial import cKDTree  # only large swarms need it (0.3 s to import)

    pairs = cKDTree(position).query_pairs(radius_m, output_type="ndarray")
    if pairs.size == 0:
        return np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64)
    i = np.concatenate([pairs[:, 0], pairs[:, 1]])
    j = np.concatenate([pairs[:, 1], pairs[:, 0]])
    order = np.lexsort((j, i))
    return i[order].astype(np.int64), j[order].astype(np.int64)
