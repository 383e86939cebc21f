"""Algorithm 1: refine one UAV's position at one epoch (a pure function)."""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from .config import RefineConfig
from .errors import FgRefineError
from .types import Neighbour, Prior, RefinedState

__all__ = ["refine_uav", "check_neighbours", "line_of_sight_variance", "inflate_neighbours"]


def line_of_sight_variance(origin, position, covariance) -> float:
    """u^T Sigma u (m^2) for u the unit vector from ``position`` to ``origin``; trace / 3 when
    the two coincide (no direction)."""
    d = np.asarray(origin, dtype=float) - position
    n = math.sqrt(float(d @ d))
    if n == 0.0:
        return float(np.trace(covariance)) / 3.0
    u = d / n
    return float(u @ covariance @ u)


def inflate_neighbours(origin, neighbours: list[Neighbour],
                       unreported_variance_m2: float = 0.0) -> list[Neighbour]:
    """Each neighbour's range sigma grown by its reported covariance on the line of sight from
    ``origin``: sigma' = sqrt(sigma_d^2 + u^T Sigma_j u); a neighbour that reports none gets
    ``unreported_variance_m2`` instead."""
    out = []
    for nb in neighbours:
        if nb.covariance is None:
            if unreported_variance_m2 == 0.0:
                out.append(nb)
                continue
            extra = unreported_variance_m2
        else:
            extra = line_of_sight_variance(origin, nb.position, nb.covariance)
        var = nb.range_sigma**2 + extra
        out.append(Neighbour(nb.id, nb.position, nb.range, math.sqrt(var), nb.weight,
                             nb.covariance, nb.stamp))
    return out


def check_neighbours(neighbours: Iterable[Neighbour], name: str = "neighbours") -> list[Neighbour]:
    """The neighbours as a list, refusing non-Neighbour items and duplicate ids."""
    if isinstance(neighbours, Neighbour):
        raise FgRefineError(f"{name} must be a sequence of Neighbour, got a single Neighbour")
    try:
        items = list(neighbours)
    except TypeError:
        raise FgRefineError(
            f"{name} must be a sequence of Neighbour, got {neighbours!r}"
        ) from None
    seen: set = set()
    for k, nb in enumerate(items):
        if not isinstance(nb, Neighbour):
            raise FgRefineError(f"{name}[{k}] must be a Neighbour, got {nb!r}")
        if nb.id in seen:
            raise FgRefineError(f"{name} has duplicate id {nb.id!r}; ids must be unique")
        seen.add(nb.id)
    return items


def refine_uav(
    prior: Prior, neighbours: Iterable[Neighbour], config: RefineConfig | None = None
) -> RefinedState:
    """Refine one UAV's position from its prior and its neighbours' ranges (Algorithm 1).

    Minimises, by Gauss-Newton from p = p~,

        (p - p~)^T Sigma~^-1 (p - p~) + sum_j omega_j rho((||p - p^_j|| - d^_j) / sigma_d,j)

    on the GTSAM graph of :mod:`fg_refine.graph` (rho the squared residual, or a robust kernel).

    Parameters
    ----------
    prior : the local fix (p~, Sigma~), used as given: Algorithm 2's inflation is the node's job.
    neighbours : the neighbours with their trust-weighted ``weight`` omega; weight 0 adds no factor.
    config : :class:`RefineConfig`; None takes the default.

    Returns
    -------
    RefinedState. With no neighbour of positive weight there is nothing to solve: under the
    ``marginal`` covariance rule the prior comes back unchanged (iterations 0); under the
    published ``damped`` rule the one prior-only step still returns (Sigma~^-1 + eps I)^-1, as the
    published code does.
    """
    if not isinstance(prior, Prior):
        raise FgRefineError(f"prior must be a Prior, got {prior!r}")
    if config is None:
        config = RefineConfig()
    elif not isinstance(config, RefineConfig):
        raise FgRefineError(f"config must be a RefineConfig or None, got {config!r}")
    active = [nb for nb in check_neighbours(neighbours) if nb.weight > 0.0]
    if not active and config.covariance_rule == "marginal":
        return RefinedState(prior.position, prior.covariance, 0, True, (), 0.0)
    if config.neighbour_uncertainty == "inflate":
        active = inflate_neighbours(prior.position, active, config.unreported_variance_m2)
    if config.neighbour_uncertainty == "variables" or config.kernel == "gnc":
        from .graph import solve_joint

        return solve_joint(prior, active, config)
    from .graph import solve  # GTSAM is loaded on first use: batch-only workers start faster

    first = solve(prior, active, config)
    if config.fusion == "independent":
        return first
    # covariance intersection (fg_refine.ci): w from the first solve, then the scaled graph
    from .ci import weight_after_solve

    w = float(weight_after_solve(prior.covariance, first.covariance, config.prior_jitter_m2))
    scaled = [nb.with_weight(nb.weight * (1.0 - w)) for nb in active]
    scaled = [nb for nb in scaled if nb.weight > 0.0]
    if not scaled:
        return RefinedState(prior.position, prior.covariance, first.iterations,
                            first.converged, (), 0.0)
    second = solve(Prior(prior.position, prior.covariance / w, prior.low_confidence), scaled,
                   config)
    return RefinedState(second.position, second.covariance,
                        first.iterations + second.iterations,
                        first.converged and second.converged, second.used, second.cost)
