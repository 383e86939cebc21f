"""Link quality (eq. 3) and neighbour selection (the budget n, a minimum quality, Delta_max).

    q_ij = (q_ij^RSSI)^alpha * PRR_ij^(1 - alpha),   alpha in [0, 1]                  (eq. 3)

q^RSSI maps received signal strength linearly onto [0, 1] between a floor (the receiver's
sensitivity: 0) and a ceiling (a strong, close link: 1), clipped outside:

    q^RSSI = clip((rssi_dBm - floor_dBm) / (ceiling_dBm - floor_dBm), 0, 1).

PRR is the packet reception ratio over a sliding window of the last W epochs,
PRR = sum(received) / sum(expected), with a configurable value before anything was expected.
The published simulation uses the distance model q = max(0, 1 - d / R) instead
(:func:`distance_quality`).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable

from . import _validation as v
from .errors import FgRefineError
from .refine import check_neighbours
from .types import Neighbour

__all__ = [
    "rssi_quality",
    "link_quality",
    "distance_quality",
    "PrrWindow",
    "select_neighbours",
]

#: Default RSSI end points (dBm) of the q^RSSI map: a typical 2.4 GHz receiver's floor and a
#: close link.
RSSI_FLOOR_DBM = -95.0
RSSI_CEILING_DBM = -45.0


def rssi_quality(
    rssi_dbm: float, floor_dbm: float = RSSI_FLOOR_DBM, ceiling_dbm: float = RSSI_CEILING_DBM
) -> float:
    """q^RSSI in [0, 1]: 0 at or below ``floor_dbm``, 1 at or above ``ceiling_dbm``, linear
    between."""
    rssi = v.real("rssi_dbm", rssi_dbm)
    lo = v.real("floor_dbm", floor_dbm)
    hi = v.real("ceiling_dbm", ceiling_dbm)
    if hi <= lo:
        raise FgRefineError(f"ceiling_dbm must be > floor_dbm ({lo}), got {hi}")
    return min(1.0, max(0.0, (rssi - lo) / (hi - lo)))


def link_quality(q_rssi: float, prr: float, alpha: float) -> float:
    """Eq. 3: q = q_rssi^alpha * prr^(1 - alpha), with 0^0 = 1 (alpha = 0 or 1 uses one term)."""
    qr = v.real("q_rssi", q_rssi, low=0.0, high=1.0)
    pr = v.real("prr", prr, low=0.0, high=1.0)
    a = v.real("alpha", alpha, low=0.0, high=1.0)
    return (qr**a) * (pr ** (1.0 - a))


def distance_quality(distance_m: float, radius_m: float) -> float:
    """The published link model: q = max(0, 1 - d / R), d and R in metres."""
    d = v.real("distance_m", distance_m, low=0.0)
    r = v.real("radius_m", radius_m, low=0.0, low_open=True)
    return max(0.0, 1.0 - d / r)


class PrrWindow:
    """Packet reception ratio of one link over the last ``window`` epochs.

    Each epoch, :meth:`record` how many messages were expected from the neighbour and how many
    arrived; :attr:`prr` is sum(received) / sum(expected) over the window, or ``initial`` while
    nothing has been expected.
    """

    def __init__(self, window: int = 10, initial: float = 1.0) -> None:
        self.window = v.integer("window", window, low=1)
        self.initial = v.real("initial", initial, low=0.0, high=1.0)
        self._log: deque[tuple[int, int]] = deque(maxlen=self.window)

    def record(self, expected: int = 1, received: int = 1) -> None:
        """Log one epoch: ``received`` of ``expected`` messages arrived (received <= expected)."""
        e = v.integer("expected", expected, low=0)
        r = v.integer("received", received, low=0)
        if r > e:
            raise FgRefineError(f"received must be <= expected ({e}), got {r}")
        self._log.append((e, r))

    @property
    def prr(self) -> float:
        expected = sum(e for e, _ in self._log)
        if expected == 0:
            return self.initial
        return sum(r for _, r in self._log) / expected


def _sort_key(nb: Neighbour) -> tuple:
    # Highest quality first; ties broken by id (ints before strs, each in its natural order) so
    # that input order never matters.
    return (-nb.weight, 0, nb.id, "") if isinstance(nb.id, int) else (-nb.weight, 1, 0, nb.id)


def select_neighbours(
    neighbours: Iterable[Neighbour],
    max_neighbours: int,
    min_quality: float = 0.0,
    now: float | None = None,
    max_age_s: float = math.inf,
) -> list[Neighbour]:
    """The neighbours a UAV keeps: fresh ones (now - stamp <= max_age_s, when both are known),
    with quality (their ``weight``) >= min_quality, the best ``max_neighbours`` of them, best first.
    """
    items = check_neighbours(neighbours)
    n = v.integer("max_neighbours", max_neighbours, low=1)
    q_min = v.real("min_quality", min_quality, low=0.0, high=1.0)
    age = v.real("max_age_s", max_age_s, low=0.0, low_open=True, allow_inf=True)
    if now is not None:
        t = v.real("now", now)
        items = [nb for nb in items if nb.stamp is None or t - nb.stamp <= age]
    items = [nb for nb in items if nb.weight >= q_min]
    items.sort(key=_sort_key)
    return items[:n]
