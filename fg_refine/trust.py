"""Algorithm 3: range-consistency trust of each neighbour, smoothed over time.

For neighbour j of UAV i at epoch t, with reference position p_ref (the fix if available, else
this epoch's prior) and range d^_ij to the reported position p^_j:

    eps_ij  = | ||p_ref - p^_j|| - d^_ij | / scale_ij              normalised range mismatch
    scale   = sigma_d (``range``) or sqrt(sigma_d^2 + u^T (Sigma_j + Sigma_ref) u) (``full``)
    s_ij    = exp(-eps_ij^2 / (2 lambda^2))                        instantaneous trust
    sbar_ij = eta sbar_ij(t-1) + (1 - eta) s_ij                     EMA, sbar(-1) = initial
    j in F_i(t)  iff  sbar_ij < s_min                               flagged (``score``, published)
    nbar_ij = eta_n nbar_ij(t-1) + (1 - eta_n) eps_ij^2             smoothed NIS, nbar(-1) = 1
    mbar_ij = eta_n mbar_ij(t-1) + (1 - eta_n) e_ij                 smoothed signed residual
    j in F_i(t)  iff  nbar_ij > nis_limit, or |mbar_ij| > mean_limit and
                      |mbar_ij| scale_ij >= mean_floor_m            flagged (``nis``)
    omega_ij = q_ij sbar_ij (``quality_score``, published) or 1 (``gate``); 0 for j in F_i(t)

with e = (d^ - ||p_ref - p^_j|| + b) / scale and b = (tr Sigma - u^T Sigma u) / (2 ||p_ref -
p^_j||), Sigma = Sigma_ref + Sigma_j, the mean by which noise in the two positions lengthens
their distance (distance floored at sqrt(tr Sigma); b = 0 on the ``range`` scale). A bias of
beta sigmas on a link moves eps^2 by only beta^2 on average, but mbar by beta. The bounded score
saturates for any large lie, so a neighbour whose lie is large in some epochs and small in
others averages to a middling sbar; eps^2 keeps the size of each lie, and for an honest
neighbour it is chi-square with 1 dof when the scale is right, which sets the false-flag rate.

:func:`update` is the one implementation, over B UAVs x K neighbours; :class:`TrustTracker` is
its front for one UAV with neighbour ids of any kind.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from . import _validation as v
from .config import TrustConfig
from .errors import FgRefineError
from .geometry import line_of_sight_variance
from .integrity import chi2_quantile
from .types import Neighbour, NeighbourId, check_neighbours

__all__ = ["TrustTracker", "TrustUpdate", "TrustMemory", "TrustArrays", "update"]


class PairStore:
    """Sparse map int64 key -> float with sorted keys, vectorised get, set and delete."""

    def __init__(self, default: float) -> None:
        self.default = default
        self.keys = np.empty(0, dtype=np.int64)
        self.vals = np.empty(0, dtype=float)

    def _find(self, keys: np.ndarray):
        pos = np.minimum(np.searchsorted(self.keys, keys), self.keys.size - 1)
        return pos, self.keys[pos] == keys

    def get(self, keys: np.ndarray) -> np.ndarray:
        if self.keys.size == 0:
            return np.full(keys.shape, self.default)
        pos, found = self._find(keys)
        return np.where(found, self.vals[pos], self.default)

    def set(self, keys: np.ndarray, vals: np.ndarray) -> None:
        if self.keys.size:
            pos, found = self._find(keys)
            self.vals[pos[found]] = vals[found]
            keys, vals = keys[~found], vals[~found]
        if keys.size:
            all_keys = np.concatenate([self.keys, keys])
            all_vals = np.concatenate([self.vals, vals])
            order = np.argsort(all_keys, kind="stable")
            self.keys, self.vals = all_keys[order], all_vals[order]

    def delete(self, keys: np.ndarray | None = None) -> None:
        """Drop the given keys (all of them when None)."""
        if keys is None:
            self.keys, self.vals = self.keys[:0], self.vals[:0]
            return
        keep = ~np.isin(self.keys, keys)
        self.keys, self.vals = self.keys[keep], self.vals[keep]


class TrustMemory:
    """What Algorithm 3 remembers between epochs, per integer pair key: sbar, nbar and mbar."""

    def __init__(self, config: TrustConfig) -> None:
        self.config = config
        self.sbar = PairStore(config.initial)
        self.nbar = PairStore(1.0)
        self.mbar = PairStore(0.0)

    def forget(self, keys: np.ndarray | None = None) -> None:
        for store in (self.sbar, self.nbar, self.mbar):
            store.delete(keys)


@dataclass
class TrustArrays:
    """One update of B x K pairs: eps, s, sbar (1 where trust is off), nbar and mbar (NaN where
    their rule is off), flagged and omega (0 for padding)."""

    residual: np.ndarray
    score: np.ndarray
    smoothed: np.ndarray
    nis: np.ndarray
    mean: np.ndarray
    flagged: np.ndarray
    weight: np.ndarray


def statistical_limits(false_alarm: float, memory: float) -> tuple[float, float]:
    """(nis_limit, mean_limit) of the ``nis`` rule whose false alarm per check is
    ``false_alarm`` for an honest link whose residuals are N(0, 1) and white (a consistent
    filter's normalised innovations). With memory eta, nbar = sum_n (1 - eta) eta^n eps^2 has
    mean 1 and variance 2 (1 - eta) / (1 + eta): chi2_nu / nu with nu = (1 + eta) / (1 - eta)
    matches both moments, and its (1 - alpha) quantile is the NIS limit. mbar is exactly
    N(0, (1 - eta) / (1 + eta)); its limit is the two-sided normal quantile z_(1 - alpha / 2)
    in those units."""
    alpha = v.real("false_alarm", false_alarm, low=0.0, high=1.0, low_open=True,
                   high_open=True)
    eta = v.real("memory", memory, low=0.0, high=1.0, high_open=True)
    nu = (1.0 + eta) / (1.0 - eta)
    z = math.sqrt(chi2_quantile(1.0 - alpha, 1))
    return chi2_quantile(1.0 - alpha, nu) / nu, z / math.sqrt(nu)


def statistical_config(false_alarm: float) -> TrustConfig:
    """The ``nis`` rules with both limits at ``false_alarm`` per check (statistical_limits, over
    the default memory nis_eta) and no floor on the bias: the joint node's trust, whose
    residuals have each link's offset estimate removed, so an honest link's constant offset
    leaves no bias in them."""
    base = TrustConfig()
    nis_limit, mean_limit = statistical_limits(false_alarm, base.nis_eta)
    return replace(base, nis_limit=nis_limit, mean_limit=mean_limit, mean_floor_m=0.0)


def signed_residual(range_m, dist_m, trace_m2, los_m2, scale_m):
    """e of the mean test (module docstring): (d^ - ||p_ref - p^_j|| + b) / scale."""
    floor = np.maximum(np.maximum(dist_m, np.sqrt(trace_m2)), 1e-12)
    return (range_m - dist_m + (trace_m2 - los_m2) / (2.0 * floor)) / scale_m


def _scales(ref, ref_cov, pos, sigma, nb_cov, valid, full: bool):
    """(scale (B, K), the positions' variance on the line of sight, their covariance trace)."""
    scale = np.where(valid, sigma, 1.0)
    var = scale**2
    trace = 0.0
    if full:
        if ref_cov is not None:
            var = var + line_of_sight_variance(ref, pos, np.broadcast_to(
                ref_cov[:, None], pos.shape + (3,)))
            trace = np.trace(ref_cov, axis1=1, axis2=2)[:, None]
        if nb_cov is not None:
            var += line_of_sight_variance(ref, pos, nb_cov)
            trace = trace + np.trace(nb_cov, axis1=2, axis2=3)
        scale = np.sqrt(np.maximum(var, 0.0))
    return scale, var - np.where(valid, sigma, 1.0) ** 2, trace


def _smooth(store: PairStore, keys, valid, eta: float, value, shape) -> np.ndarray:
    """x(t) = eta x(t-1) + (1 - eta) value on the valid pairs, stored; NaN elsewhere."""
    out = np.full(shape, np.nan)
    out[valid] = eta * store.get(keys) + (1.0 - eta) * value[valid]
    store.set(keys, out[valid])
    return out


def update(memory: TrustMemory, keys: np.ndarray, valid: np.ndarray, ref: np.ndarray,
           ref_cov: np.ndarray | None, pos: np.ndarray, range_m: np.ndarray, sigma: np.ndarray,
           quality: np.ndarray, nb_cov: np.ndarray | None) -> TrustArrays:
    """Check B x K pairs (module docstring) and update ``memory``.

    keys (B, K) int64 pair keys; valid (B, K) which pairs exist; ref (B, 3) m and ref_cov
    (B, 3, 3) m^2 (or None) the reference; pos (B, K, 3) reported positions, range_m, sigma,
    quality (B, K); nb_cov (B, K, 3, 3) reported covariances, 0 where none (or None).
    """
    tc = memory.config
    shape = valid.shape
    diff = ref[:, None, :] - pos
    dist = np.sqrt(np.einsum("bkd,bkd->bk", diff, diff))
    scale, los, trace = _scales(ref, ref_cov, pos, sigma, nb_cov, valid,
                                tc.residual_scale == "full")
    eps = np.abs(dist - range_m) / scale
    nis = np.full(shape, np.nan)
    mean = np.full(shape, np.nan)
    if not tc.enabled:
        weight = np.ones(shape) if tc.weight_rule == "gate" else quality.copy()
        return TrustArrays(eps, np.exp(-0.5 * eps * eps), np.ones(shape), nis, mean,
                           np.zeros(shape, dtype=bool), np.where(valid, weight, 0.0))
    k = keys[valid]
    score = np.exp(-eps * eps / (2.0 * tc.lam * tc.lam))
    sbar = _smooth(memory.sbar, k, valid, tc.eta, score, shape)
    if tc.flag_rule == "nis":
        nis = _smooth(memory.nbar, k, valid, tc.nis_eta, eps * eps, shape)
        flagged = valid & (nis > tc.nis_limit)
        if np.isfinite(tc.mean_limit):
            e = signed_residual(range_m, dist, trace, los, scale)
            mean = _smooth(memory.mbar, k, valid, tc.nis_eta, e, shape)
            flagged |= valid & (np.abs(mean) > tc.mean_limit) & (
                np.abs(mean) * scale >= tc.mean_floor_m)
    else:
        flagged = valid & (sbar < tc.s_min)
    weight = np.where(flagged, 0.0, 1.0 if tc.weight_rule == "gate" else quality * sbar)
    return TrustArrays(eps, score, sbar, nis, mean, flagged, np.where(valid, weight, 0.0))


@dataclass(frozen=True)
class TrustUpdate:
    """What one trust update found, keyed by neighbour id (the neighbours of that update).

    ``residuals`` eps (sigmas), ``scores`` s, ``smoothed`` sbar, ``weights`` omega, the
    ``flagged`` set F_i(t) and, for the ``nis`` flag rule, ``nis`` nbar and (with a finite
    ``mean_limit``) ``mean`` mbar (else empty).
    """

    residuals: Mapping[NeighbourId, float]
    scores: Mapping[NeighbourId, float]
    smoothed: Mapping[NeighbourId, float]
    weights: Mapping[NeighbourId, float]
    flagged: frozenset[NeighbourId]
    nis: Mapping[NeighbourId, float] = field(default_factory=dict)
    mean: Mapping[NeighbourId, float] = field(default_factory=dict)


class TrustTracker:
    """The trust memory of one UAV i over its neighbours j (Algorithm 3, :func:`update`).

    Each neighbour's ``weight`` is read as its link quality q_ij. A neighbour absent from an
    update keeps its memory until it is heard again. ``keys`` maps neighbour ids (int or str)
    to the integer keys of the memory; a node that shares this tracker uses the same map.
    """

    def __init__(self, config: TrustConfig | None = None) -> None:
        if config is None:
            config = TrustConfig()
        elif not isinstance(config, TrustConfig):
            raise FgRefineError(f"config must be a TrustConfig or None, got {config!r}")
        self.config = config
        self.store = TrustMemory(config)
        self.keys: dict[NeighbourId, int] = {}

    def key(self, neighbour_id: NeighbourId) -> int:
        """The memory key of a neighbour id (a new one for an id never seen)."""
        return self.keys.setdefault(neighbour_id, len(self.keys))

    def smoothed(self, neighbour_id: NeighbourId) -> float:
        """Current sbar of a neighbour (``initial`` if never checked; 1 with trust disabled)."""
        if not self.config.enabled:
            return 1.0
        key = np.array([self.keys.get(neighbour_id, -1)], dtype=np.int64)
        return float(self.store.sbar.get(key)[0])

    @property
    def memory(self) -> dict[NeighbourId, float]:
        """A copy of the smoothed trust of every neighbour checked so far."""
        by_key = dict(zip(self.store.sbar.keys.tolist(), self.store.sbar.vals.tolist(),
                          strict=True))
        return {nid: by_key[k] for nid, k in self.keys.items() if k in by_key}

    def forget(self, neighbour_id: NeighbourId | None = None) -> None:
        """Drop one neighbour's trust memory, or everyone's when called without an id."""
        if neighbour_id is None:
            self.store.forget()
        elif neighbour_id in self.keys:
            self.store.forget(np.array([self.keys[neighbour_id]], dtype=np.int64))

    def update(self, reference: Iterable[float], neighbours: Iterable[Neighbour],
               reference_covariance=None) -> TrustUpdate:
        """Check every neighbour against ``reference`` (metres), update the memory, return
        omega and F. ``reference_covariance`` (m^2): the uncertainty of the reference, used by
        ``residual_scale = "full"``."""
        ref = v.position3("reference", reference)
        ref_cov = None
        if reference_covariance is not None:
            ref_cov = v.covariance3("reference_covariance", reference_covariance)[None]
        items = check_neighbours(neighbours)
        k = len(items)
        cov = np.zeros((1, k, 3, 3))
        for c, nb in enumerate(items):
            if nb.covariance is not None:
                cov[0, c] = nb.covariance
        out = update(self.store, np.array([[self.key(nb.id) for nb in items]], dtype=np.int64),
                     np.ones((1, k), dtype=bool), ref[None],
                     ref_cov, np.array([nb.position for nb in items]).reshape(1, k, 3),
                     np.array([[nb.range for nb in items]]),
                     np.array([[nb.range_sigma for nb in items]]),
                     np.array([[nb.weight for nb in items]]), cov)
        return self.as_update([nb.id for nb in items], out, 0)

    def as_update(self, ids, out: TrustArrays, row: int) -> TrustUpdate:
        """Row ``row`` of an update of ``ids`` (its columns) as a TrustUpdate."""
        def keyed(arr) -> dict:
            return {nid: float(arr[row, c]) for c, nid in enumerate(ids)}

        cfg = self.config
        by_nis = cfg.enabled and cfg.flag_rule == "nis"
        return TrustUpdate(
            keyed(out.residual), keyed(out.score), keyed(out.smoothed), keyed(out.weight),
            frozenset(nid for c, nid in enumerate(ids) if out.flagged[row, c]),
            keyed(out.nis) if by_nis else {},
            keyed(out.mean) if by_nis and np.isfinite(cfg.mean_limit) else {})
