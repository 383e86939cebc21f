"""Algorithm 1: refine one UAV's position at one epoch (a pure function)."""

from __future__ import annotations

from collections.abc import Iterable

from .config import RefineConfig
from .errors import FgRefineError
from .solver import pack, refine_problems
from .types import Neighbour, Prior, RefinedState, check_neighbours

__all__ = ["refine_uav"]


def refine_uav(
    prior: Prior, neighbours: Iterable[Neighbour], config: RefineConfig | None = None,
    *, engine: str = "gtsam",
) -> RefinedState:
    """Refine one UAV's position from its prior and its neighbours' ranges (Algorithm 1).

    Minimises, by Gauss-Newton from p = p~,

        (p - p~)^T Sigma~^-1 (p - p~) + sum_j omega_j rho((||p - p^_j|| - d^_j) / sigma_d,j)

    on the GTSAM graph of :mod:`fg_refine.graph` (rho the squared residual, or a robust kernel),
    driven by :mod:`fg_refine.solver`.

    Parameters
    ----------
    prior : the local fix (p~, Sigma~), used as given: Algorithm 2's inflation is the node's job.
    neighbours : the neighbours with their trust-weighted ``weight`` omega; weight 0 adds no factor.
    config : :class:`RefineConfig`; None takes the default.
    engine : ``gtsam`` (the default: the graph above, linearised by GTSAM), ``compiled`` (the
        same driver in machine code on the numpy engine's arithmetic: 5-7x faster a call,
        equal to the GTSAM path to 1e-8 m; fg_refine.compiled) or ``batch`` (numpy).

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
    result = refine_problems(pack([prior], [active]), config, engine)
    return RefinedState.of_result(result, 0, active)
