"""Algorithm 3: range-consistency trust of each neighbour, smoothed over time.

For neighbour j of UAV i at epoch t, with reference position p_ref (the fix if available, else
the previous refined position):

    eps_ij  = | ||p_ref - p^_j|| - d^_ij | / sigma_d,ij          normalised range mismatch
    s_ij    = exp(-eps_ij^2 / (2 lambda^2))                       instantaneous trust
    sbar_ij = eta sbar_ij(t-1) + (1 - eta) s_ij                    EMA, sbar(-1) = initial
    j in F_i(t)  iff  sbar_ij < s_min                              flagged (published rule)
    nbar_ij = eta_n nbar_ij(t-1) + (1 - eta_n) eps_ij^2            smoothed NIS, nbar(-1) = 1
    j in F_i(t)  iff  nbar_ij > nis_limit                          flagged (``nis`` rule)
    mbar_ij = eta_n mbar_ij(t-1) + (1 - eta_n) e_ij                smoothed signed residual,
    j in F_i(t)  iff  |mbar_ij| > mean_limit  (also, ``nis`` rule)   e and b in FLAG_RULES
    omega_ij = q_ij sbar_ij,  and 0 for j in F_i(t)                influence weight (published;
    omega_ij = 1,             and 0 for j in F_i(t)                 ``weight_rule = "gate"``)
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from . import _validation as v
from .config import TrustConfig
from .errors import FgRefineError
from .refine import check_neighbours, line_of_sight_variance
from .types import Neighbour, NeighbourId

__all__ = ["TrustTracker", "TrustUpdate", "signed_residual", "mean_flags"]


def signed_residual(range_m, dist_m, trace_m2, los_m2, scale_m):
    """e of the mean test (config.FLAG_RULES): (d^ - ||p_ref - p^_j|| + b) / scale with
    b = (tr Sigma - u^T Sigma u) / (2 max(||p_ref - p^_j||, sqrt(tr Sigma))), Sigma the two
    positions' covariances summed (trace ``trace_m2``, on the line of sight ``los_m2``; both 0
    on the range scale). Scalars or arrays (the batched path calls it too)."""
    floor = np.maximum(np.maximum(dist_m, np.sqrt(trace_m2)), 1e-12)
    return (range_m - dist_m + (trace_m2 - los_m2) / (2.0 * floor)) / scale_m


def mean_flags(mbar, scale_m, config: TrustConfig):
    """Whether the mean test flags: |mbar| > mean_limit and the bias |mbar| x scale is at least
    mean_floor_m metres. Scalars or arrays."""
    return (np.abs(mbar) > config.mean_limit) & (np.abs(mbar) * scale_m >= config.mean_floor_m)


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
    """The trust memory sbar_ij of one UAV i over its neighbours j (Algorithm 3).

    Each neighbour's ``weight`` is read as its link quality q_ij. A neighbour absent from an
    update keeps its smoothed trust until it is heard again.
    """

    def __init__(self, config: TrustConfig | None = None) -> None:
        if config is None:
            config = TrustConfig()
        elif not isinstance(config, TrustConfig):
            raise FgRefineError(f"config must be a TrustConfig or None, got {config!r}")
        self.config = config
        self._sbar: dict[NeighbourId, float] = {}
        self._nbar: dict[NeighbourId, float] = {}
        self._mbar: dict[NeighbourId, float] = {}

    def smoothed(self, neighbour_id: NeighbourId) -> float:
        """Current sbar of a neighbour (``initial`` if never checked; 1 with trust disabled)."""
        if not self.config.enabled:
            return 1.0
        return self._sbar.get(neighbour_id, self.config.initial)

    @property
    def memory(self) -> dict[NeighbourId, float]:
        """A copy of the smoothed trust of every neighbour checked so far."""
        return dict(self._sbar)

    def forget(self, neighbour_id: NeighbourId | None = None) -> None:
        """Drop one neighbour's trust memory, or everyone's when called without an id."""
        if neighbour_id is None:
            self._sbar.clear()
            self._nbar.clear()
            self._mbar.clear()
        else:
            self._sbar.pop(neighbour_id, None)
            self._nbar.pop(neighbour_id, None)
            self._mbar.pop(neighbour_id, None)

    def update(self, reference: Iterable[float], neighbours: Iterable[Neighbour],
               reference_covariance=None) -> TrustUpdate:
        """Check every neighbour against ``reference`` (metres), update sbar, return omega and F.

        ``reference_covariance`` (m^2): the uncertainty of the reference, used by
        ``residual_scale = "full"`` (ignored by ``range``).
        """
        ref = v.position3("reference", reference)
        full = self.config.residual_scale == "full"
        if full and reference_covariance is not None:
            ref_cov = v.covariance3("reference_covariance", reference_covariance)
        else:
            ref_cov = None
        items = check_neighbours(neighbours)
        cfg = self.config
        two_lam_sq = 2.0 * cfg.lam * cfg.lam
        residuals: dict[NeighbourId, float] = {}
        scores: dict[NeighbourId, float] = {}
        smoothed: dict[NeighbourId, float] = {}
        weights: dict[NeighbourId, float] = {}
        flagged: set[NeighbourId] = set()
        nis: dict[NeighbourId, float] = {}
        mean: dict[NeighbourId, float] = {}
        by_nis = cfg.enabled and cfg.flag_rule == "nis"
        by_mean = by_nis and math.isfinite(cfg.mean_limit)
        for nb in items:
            diff = ref - nb.position
            dist = math.sqrt(float(diff @ diff))
            scale = nb.range_sigma
            var = nb.range_sigma**2
            if full:
                if nb.covariance is not None:
                    var += line_of_sight_variance(ref, nb.position, nb.covariance)
                if ref_cov is not None:
                    var += line_of_sight_variance(ref, nb.position, ref_cov)
                scale = math.sqrt(max(var, 0.0))
            eps = abs(dist - nb.range) / scale
            s = math.exp(-eps * eps / two_lam_sq)
            residuals[nb.id] = eps
            scores[nb.id] = s
            if cfg.enabled:
                sbar = cfg.eta * self._sbar.get(nb.id, cfg.initial) + (1.0 - cfg.eta) * s
                self._sbar[nb.id] = sbar
            else:
                sbar = 1.0
            smoothed[nb.id] = sbar
            if by_nis:
                nbar = (cfg.nis_eta * self._nbar.get(nb.id, 1.0)
                        + (1.0 - cfg.nis_eta) * eps * eps)
                self._nbar[nb.id] = nbar
                nis[nb.id] = nbar
                bad = nbar > cfg.nis_limit
                if by_mean:
                    trace = 0.0
                    if full:
                        for cov in (nb.covariance, ref_cov):
                            if cov is not None:
                                trace += float(np.trace(cov))
                    los = var - nb.range_sigma**2  # the positions' part of the scale
                    e = float(signed_residual(nb.range, dist, trace, los, scale))
                    mbar = (cfg.nis_eta * self._mbar.get(nb.id, 0.0)
                            + (1.0 - cfg.nis_eta) * e)
                    self._mbar[nb.id] = mbar
                    mean[nb.id] = mbar
                    bad = bad or bool(mean_flags(mbar, scale, cfg))
            else:
                bad = cfg.enabled and sbar < cfg.s_min
            if bad:
                flagged.add(nb.id)
                weights[nb.id] = 0.0
            elif cfg.weight_rule == "gate":
                weights[nb.id] = 1.0
            else:
                weights[nb.id] = nb.weight * sbar
        return TrustUpdate(residuals, scores, smoothed, weights, frozenset(flagged), nis, mean)


