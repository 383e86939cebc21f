"""Plain containers that cross the fg_refine boundary: numpy arrays in metres, no GTSAM objects.

All positions are metres in one local Cartesian frame (e.g. ENU), covariances m^2, times seconds.
Instances are immutable; their arrays are read-only float64 copies of what was passed.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable
from dataclasses import dataclass, field

import numpy as np

from . import _validation as v
from .errors import FgRefineError

__all__ = ["NeighbourId", "Prior", "Neighbour", "RefinedState", "Velocity", "check_neighbours"]

NeighbourId = int | str


def _neighbour_id(value: Hashable) -> NeighbourId:
    if isinstance(value, bool) or not isinstance(value, int | np.integer | str):
        raise FgRefineError(f"Neighbour.id must be an int or a str, got {value!r}")
    return int(value) if isinstance(value, np.integer) else value


@dataclass(frozen=True, slots=True)
class Prior:
    """The local fix p~_i(t) with its covariance Sigma~_i(t) (eq. 1).

    Parameters
    ----------
    position : (3,) array_like, metres.
    covariance : (3, 3) array_like, m^2; symmetric positive definite.
    low_confidence : the local stack itself distrusts this fix (e.g. GNSS cold start); Algorithm 2
        then inflates its covariance by gamma_boot.
    """

    position: np.ndarray
    covariance: np.ndarray
    low_confidence: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", v.position3("Prior.position", self.position))
        object.__setattr__(self, "covariance", v.covariance3("Prior.covariance", self.covariance))
        if not isinstance(self.low_confidence, bool | np.bool_):
            raise FgRefineError(
                f"Prior.low_confidence must be a bool, got {self.low_confidence!r}"
            )
        object.__setattr__(self, "low_confidence", bool(self.low_confidence))


@dataclass(frozen=True, slots=True)
class Neighbour:
    """One neighbour j as heard by UAV i: its reported state and the range measured to it.

    Parameters
    ----------
    id : int or str, unique among the neighbours of one call.
    position : (3,) array_like, metres — p^_j(t), the position j reports.
    range : metres, >= 0 — d^_ij(t), the measured distance from i to j.
    range_sigma : metres, >= 1e-6 — sigma_d,ij(t), the standard deviation of that range.
    weight : in [0, 1] — omega_ij(t). In :func:`~fg_refine.refine_uav` it scales the range noise
        (sigma = range_sigma / sqrt(weight)) and 0 drops the neighbour; :class:`~fg_refine.UavNode`
        reads it as the link quality q_ij (eq. 3) and multiplies it by trust.
    covariance : optional (3, 3) array_like, m^2 — the covariance j reports with its position.
    stamp : optional, seconds — when j's message was made; stale messages are dropped by the node.
    """

    id: NeighbourId
    position: np.ndarray
    range: float
    range_sigma: float
    weight: float = 1.0
    covariance: np.ndarray | None = None
    stamp: float | None = None

    def __post_init__(self) -> None:
        nid = _neighbour_id(self.id)
        object.__setattr__(self, "id", nid)
        label = f"Neighbour(id={nid!r})"
        object.__setattr__(self, "position", v.position3(f"{label}.position", self.position))
        object.__setattr__(self, "range", v.real(f"{label}.range", self.range, low=0.0,
                                                 high=v.MAX_COORDINATE_M))
        object.__setattr__(
            self, "range_sigma",
            v.real(f"{label}.range_sigma", self.range_sigma, low=v.MIN_RANGE_SIGMA_M,
                   high=v.MAX_COORDINATE_M),
        )
        object.__setattr__(
            self, "weight", v.real(f"{label}.weight", self.weight, low=0.0, high=1.0)
        )
        if self.covariance is not None:
            object.__setattr__(
                self, "covariance", v.covariance3(f"{label}.covariance", self.covariance)
            )
        if self.stamp is not None:
            object.__setattr__(self, "stamp", v.time_s(f"{label}.stamp", self.stamp))

    def with_covariance(self, covariance: np.ndarray) -> Neighbour:
        """A copy reporting another covariance (m^2; validated)."""
        out = object.__new__(Neighbour)
        for name in Neighbour.__slots__:
            object.__setattr__(out, name, getattr(self, name))
        object.__setattr__(out, "covariance", v.covariance3(
            f"Neighbour(id={self.id!r}).covariance", covariance))
        return out

    def with_weight(self, weight: float) -> Neighbour:
        """A copy with another weight (the other fields are already validated)."""
        out = object.__new__(Neighbour)
        for name in Neighbour.__slots__:
            object.__setattr__(out, name, getattr(self, name))
        object.__setattr__(
            out, "weight", v.real(f"Neighbour(id={self.id!r}).weight", weight, low=0.0, high=1.0)
        )
        return out


@dataclass(frozen=True, slots=True)
class Velocity:
    """The UAV's own measured velocity over the last epoch (an INS or optical-flow output).

    velocity : (3,) m/s, the mean velocity since the previous step.
    covariance : (3, 3) (m/s)^2, its uncertainty; symmetric positive definite.
    """

    velocity: np.ndarray
    covariance: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "velocity", v.position3("Velocity.velocity", self.velocity))
        object.__setattr__(self, "covariance",
                           v.covariance3("Velocity.covariance", self.covariance))


@dataclass(frozen=True, slots=True)
class RefinedState:
    """The refined state (p^_i(t), Sigma^_i(t)) of one UAV at one epoch.

    Attributes
    ----------
    position : (3,) metres.
    covariance : (3, 3) m^2, by the configured covariance rule.
    iterations : Gauss-Newton steps taken (0 when nothing was solved).
    converged : the last step was shorter than the step tolerance.
    used : ids of the neighbours that entered the graph (weight > 0), in input order.
    cost : the graph's error at ``position`` (GTSAM's 0.5 * sum of squared whitened residuals,
        robust loss where a kernel is set); 0 when nothing was solved.
    """

    position: np.ndarray
    covariance: np.ndarray
    iterations: int = 0
    converged: bool = True
    used: tuple[NeighbourId, ...] = field(default_factory=tuple)
    cost: float = 0.0

    @classmethod
    def of_result(cls, result, row: int, neighbours) -> RefinedState:
        """Row ``row`` of a solver result (fg_refine.solver.BatchResult) whose columns are
        ``neighbours``, as read-only arrays."""
        pos = result.position[row].copy()
        cov = result.covariance[row].copy()
        pos.flags.writeable = False
        cov.flags.writeable = False
        used = tuple(nb.id for k, nb in enumerate(neighbours) if result.used[row, k])
        return cls(pos, cov, int(result.iterations[row]), bool(result.converged[row]), used,
                   float(result.cost[row]))

    def as_prior(self, low_confidence: bool = False) -> Prior:
        """This state as a :class:`Prior` (e.g. to carry it to the next epoch)."""
        return Prior(self.position, self.covariance, low_confidence)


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
