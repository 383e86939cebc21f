"""The simulated world's pieces, each drawing from its own random stream.

Streams are split per component with numpy's SeedSequence, so every component draws the same
numbers for the same seed whatever the estimator does: two arms of a paired comparison (trust vs
no trust, preset A vs B) see the same truth, fixes, losses, ranges and attacks. Per-UAV draws are
made for the whole run at its start (one call per stream; numpy's generators give the same numbers
as drawing epoch by epoch); draws per link are made each epoch, in a canonical link order.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np

from .adversary import OwnFix
from .scenario import OWN_FIX_ATTACKS, Scenario

__all__ = ["STREAMS", "streams", "reflect", "range_sigma", "RunDraws", "links_within",
           "DENSE_DISCOVERY_MAX", "gauss_markov", "link_normals", "measured_ranges"]

#: Names of the independent random streams of one run, in spawn order.
STREAMS = ("motion", "scales", "fix_noise", "loss", "ranging", "adversary_choice",
           "adversary_noise", "initial", "cohort", "links", "velocity", "link_errors", "nlos",
           "own_fix")

#: Up to this many UAVs, neighbour discovery uses the all-pairs distance matrix; above it a
#: k-d tree (scipy.spatial.cKDTree), whose cost grows with N log N instead of N^2.
DENSE_DISCOVERY_MAX = 200


def streams(seed: int) -> dict[str, np.random.Generator]:
    """One generator per component, spawned from ``SeedSequence(seed)`` (a run makes each
    only when it first reads it: :class:`_Streams`)."""
    lazy = _Streams(seed)
    return {name: lazy[name] for name in STREAMS}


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


class _Streams(dict):
    """The run's generators by name (STREAMS), each made on first use: stream k is the k-th
    child of ``SeedSequence(seed).spawn(len(STREAMS))``, i.e. ``SeedSequence(seed,
    spawn_key=(k,))``, the same generator whenever it is made (spawning all fourteen children
    costs about 0.1 ms a run, and a run reads a few of them)."""

    def __init__(self, seed: int) -> None:
        super().__init__()
        self._seed = seed

    def __missing__(self, name: str) -> np.random.Generator:
        child = np.random.SeedSequence(self._seed, spawn_key=(STREAMS.index(name),))
        gen = self[name] = np.random.default_rng(child)
        return gen


class _BaseDraws:
    """What a run draws per UAV that no adversary setting changes (the motion, fix scales,
    initial states, fix noise, losses, cohort, velocity noise and link key): a function of the
    seed and the world, motion and fixes sections alone, so the runs of a sweep's points and
    arms, which share their seeds, make it once (:func:`_base_draws`). Read-only."""

    def __init__(self, world, motion, fixes, seed: int) -> None:
        w, m, fx = world, motion, fixes
        n, t = w.n_uavs, w.epochs
        rng = _Streams(seed)
        self.truth0 = rng["motion"].uniform(0.0, w.box_m, (n, 3))
        self.velocity0 = np.clip(rng["motion"].normal(0.0, m.init_speed_sigma_mps, (n, 3)),
                                 -m.init_speed_clip_mps, m.init_speed_clip_mps)
        self.accel = rng["motion"].normal(0.0, m.accel_sigma_mps, (t, n, 3))
        self.scale = rng["scales"].uniform(fx.scale_min_m, fx.scale_max_m, n)
        self.cohort = np.zeros(n, dtype=bool)
        if fx.cohort_size:
            k = min(fx.cohort_size, n)
            self.cohort[rng["cohort"].choice(n, size=k, replace=False)] = True
        self.initial = self.truth0 + rng["initial"].normal(0.0, 1.0, (n, 3)) * self.scale[:, None]
        self.fix_noise = rng["fix_noise"].normal(0.0, 1.0, (t, n, 3))
        if fx.correlation_s > 0.0:
            self.fix_noise = gauss_markov(self.fix_noise, math.exp(-w.dt_s / fx.correlation_s),
                                          restart=fx.cold_epochs)
        self.loss_u = rng["loss"].random((t, n))
        self.velocity_noise = rng["velocity"].normal(0.0, 1.0, (t, n, 3)) \
            if fx.velocity_sigma_mps > 0 else None
        self.link_key = int(rng["link_errors"].integers(0, 2**63))
        self.nbytes = sum(a.nbytes for a in vars(self).values() if isinstance(a, np.ndarray))
        for a in vars(self).values():
            if isinstance(a, np.ndarray):
                a.flags.writeable = False


#: The base draws kept for reuse, most recent last, and the most bytes they may hold.
_BASE_CACHE: OrderedDict = OrderedDict()
BASE_CACHE_BYTES = 64 * 2**20


def _base_draws(scenario: Scenario, seed: int) -> _BaseDraws:
    """The run's :class:`_BaseDraws`, from the cache when a run of the same seed, world, motion
    and fixes was drawn before in this process (least recently used ones dropped beyond
    BASE_CACHE_BYTES)."""
    key = (int(seed), scenario.world, scenario.motion, scenario.fixes)
    base = _BASE_CACHE.get(key)
    if base is not None:
        _BASE_CACHE.move_to_end(key)
        return base
    base = _BaseDraws(scenario.world, scenario.motion, scenario.fixes, seed)
    if base.nbytes <= BASE_CACHE_BYTES:
        _BASE_CACHE[key] = base
        held = sum(b.nbytes for b in _BASE_CACHE.values())
        while held > BASE_CACHE_BYTES:
            held -= _BASE_CACHE.popitem(last=False)[1].nbytes
    return base


class RunDraws:
    """Everything one run draws per UAV, made at its start from the run's streams.

    truth0 (N, 3), velocity0 (N, 3), accel (T, N, 3) motion noise; scale (N,); malicious (N,)
    and cohort (N,) masks; initial (N, 3) the noisy state before epoch 0; fix_noise (T, N, 3)
    standard normals; loss_u (T, N) uniforms; velocity_noise (T, N, 3) standard normals of the
    velocity sensor (None without one). The arrays that the adversary does not change are
    shared, read-only, between runs of the same seed (:func:`_base_draws`). ``rng`` keeps the
    streams for per-epoch link and attack draws (fresh for every run).
    """

    def __init__(self, scenario: Scenario, seed: int) -> None:
        n, adv = scenario.world.n_uavs, scenario.adversary
        base = _base_draws(scenario, seed)
        self.truth0, self.velocity0, self.accel = base.truth0, base.velocity0, base.accel
        self.scale, self.cohort, self.initial = base.scale, base.cohort, base.initial
        self.fix_noise, self.loss_u = base.fix_noise, base.loss_u
        self.velocity_noise, self.link_key = base.velocity_noise, base.link_key
        self.rng = rng = _Streams(seed)
        self.malicious = np.zeros(n, dtype=bool)
        n_bad = int(round(adv.fraction * n))
        self.malicious[rng["adversary_choice"].choice(n, size=n_bad, replace=False)] = True
        #: the own-fix attack of this run (sim.adversary.OwnFix), or None: its victims are
        #: the UAVs drawn above, and then nobody is malicious
        self.own_fix = None
        if adv.attack in OWN_FIX_ATTACKS:
            self.own_fix = OwnFix.draw(adv, scenario.world.box_m, self.malicious, rng["own_fix"])
            self.n_victims = n_bad
            self.malicious = np.zeros(n, dtype=bool)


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


def gauss_markov(white: np.ndarray, phi: float, restart: int = 0) -> np.ndarray:
    """First-order Gauss-Markov processes along axis 0 from standard normals ``white`` (T, ...):
    z(0) = n(0), z(t) = phi z(t-1) + sqrt(1 - phi^2) n(t), so every z(t) is N(0, 1) and
    corr(z(t), z(t+k)) = phi^k. At t = ``restart`` (> 0) a new process starts, independent of
    the one before."""
    z = np.array(white, dtype=float)
    gain = math.sqrt(1.0 - phi * phi)
    for t in range(1, z.shape[0]):
        if t != restart:
            z[t] = phi * z[t - 1] + gain * white[t]
    return z


_MIX = (np.uint64(0x9E3779B97F4A7C15), np.uint64(0xBF58476D1CE4E5B9),
        np.uint64(0x94D049BB133111EB))


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """The splitmix64 finaliser (uint64, wrapping): a well-mixed hash of each element."""
    with np.errstate(over="ignore"):
        x = x + _MIX[0]
        x = (x ^ (x >> np.uint64(30))) * _MIX[1]
        x = (x ^ (x >> np.uint64(27))) * _MIX[2]
    return x ^ (x >> np.uint64(31))


def link_normals(key: int, i: np.ndarray, j: np.ndarray, salt: int) -> np.ndarray:
    """A standard normal per ordered link (i, j) of one run, the same every epoch and whatever
    other links exist: Box-Muller on two hashes of (key, salt, i, j). O(links), so a swarm of
    N UAVs never needs an N x N table."""
    base = _splitmix64(np.full(1, key, dtype=np.uint64) ^ np.uint64(salt))[0]
    pair = (np.asarray(i, dtype=np.uint64) << np.uint64(32)) | np.asarray(j, dtype=np.uint64)
    h1 = _splitmix64(pair ^ base)
    h2 = _splitmix64(h1 ^ _MIX[0])
    u1 = ((h1 >> np.uint64(11)).astype(float) + 0.5) * 2.0**-53
    u2 = (h2 >> np.uint64(11)).astype(float) * 2.0**-53
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * math.pi * u2)


def measured_ranges(dist, sigma, noise, scenario: Scenario, key: int, i, j, nlos_u=None,
                    nlos_excess=None) -> np.ndarray:
    """The ranges a UWB link reports (Ranging's docstring): (1 + s_ij) d + b_ij + sigma n,
    plus an NLOS excess where ``nlos_u`` < nlos_probability, clipped at 0 m."""
    rg = scenario.ranging
    out = dist + noise * sigma
    if rg.scale_sigma > 0.0:
        out = out + rg.scale_sigma * link_normals(key, i, j, 1) * dist
    if rg.bias_sigma_m > 0.0:
        out = out + rg.bias_sigma_m * link_normals(key, i, j, 0)
    if nlos_u is not None:
        out = out + np.where(nlos_u < rg.nlos_probability, nlos_excess, 0.0)
    return np.maximum(out, 0.0)
