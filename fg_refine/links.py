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

import numpy as np

from . import _validation as v
from .errors import FgRefineError
from .types import Neighbour, check_neighbours

__all__ = [
    "rssi_quality",
    "link_quality",
    "distance_quality",
    "PrrWindow",
    "select_neighbours",
    "select_columns",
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


def _natural_key(nid) -> tuple:
    # ints before strs, each in its natural order
    return (0, nid, "") if isinstance(nid, int) else (1, 0, nid)


def natural_rank(ids) -> np.ndarray:
    """The rank of each id in the natural order (ints before strs, each ascending)."""
    order = sorted(range(len(ids)), key=lambda k: _natural_key(ids[k]))
    rank = np.empty(len(ids), dtype=np.int64)
    rank[order] = np.arange(len(ids))
    return rank


#: A message stamped more than this many seconds after ``now`` comes from a clock that is
#: wrong: it is dropped, as a stale one is (small skews between clocks are tolerated).
FUTURE_STAMP_S = 0.1


def select_columns(present: np.ndarray, quality: np.ndarray, stamp: np.ndarray,
                   tie: np.ndarray, now: float | None, max_age_s: float,
                   min_quality: float) -> tuple[np.ndarray, np.ndarray]:
    """Selection for B UAVs x C candidate columns: which candidates are usable (``present``,
    fresh: now - stamp <= max_age_s and not stamped more than FUTURE_STAMP_S after now, where
    both are known (stamp NaN: unknown), quality >= min_quality) and every row's columns best
    first (highest quality, ties by ``tie`` ascending, unusable ones last). Returns (order
    (B, C), usable (B, C))."""
    valid = present.copy()
    if now is not None:
        age = now - stamp
        valid &= ~(np.isfinite(stamp) & ((age > max_age_s) | (age < -FUTURE_STAMP_S)))
    valid &= quality >= min_quality
    neg_q = np.where(valid, -quality, np.inf)
    order = np.lexsort((np.where(valid, tie, np.iinfo(np.int64).max), neg_q), axis=-1)
    return order, valid


def select_neighbours(
    neighbours: Iterable[Neighbour],
    max_neighbours: int,
    min_quality: float = 0.0,
    now: float | None = None,
    max_age_s: float = math.inf,
) -> list[Neighbour]:
    """The neighbours a UAV keeps: fresh ones (now - stamp <= max_age_s, and not from the future
    by more than FUTURE_STAMP_S, when both are known),
    with quality (their ``weight``) >= min_quality, the best ``max_neighbours`` of them, best first
    (ties by id: ints before strs, each in its natural order).
    """
    items = check_neighbours(neighbours)
    n = v.integer("max_neighbours", max_neighbours, low=1)
    q_min = v.real("min_quality", min_quality, low=0.0, high=1.0)
    age = v.real("max_age_s", max_age_s, low=0.0, low_open=True, allow_inf=True)
    t = None if now is None else v.real("now", now)
    stamps = np.array([[np.nan if nb.stamp is None else nb.stamp for nb in items]])
    order, valid = select_columns(np.ones((1, len(items)), dtype=bool),
                                  np.array([[nb.weight for nb in items]]), stamps,
                                  natural_rank([nb.id for nb in items])[None], t, age, q_min)
    return [items[c] for c in order[0, :n] if valid[0, c]]
