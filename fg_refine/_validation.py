"""Input checks shared by the public types (internal).

All distances are metres, covariances m^2, times seconds. Each checker returns a cleaned value
(float64 arrays are copied and made read-only, so a caller's array is never aliased or changed)
or raises :class:`~fg_refine.errors.FgRefineError` naming the argument.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .errors import FgRefineError

#: Relative tolerance for the symmetry check of a covariance: |C - C^T| <= tol * max|C|.
SYMMETRY_RTOL = 1e-8

#: Physical bounds of the inputs. Coordinates and ranges: 1e8 m (a quarter of the way to the
#: Moon; any local frame of a swarm is far inside it, and squares stay far from overflow).
#: Variances: a standard deviation from 0.1 micrometre to 1e8 m. Range sigmas: at least 1
#: micrometre (below any ranging radio). Times: |t| <= 1e12 s (31,700 years).
MAX_COORDINATE_M = 1e8
MIN_VARIANCE_M2 = 1e-14
MAX_VARIANCE_M2 = 1e16
MIN_RANGE_SIGMA_M = 1e-6
MAX_TIME_S = 1e12
#: The largest ratio of a covariance's largest to smallest variance: standard deviations a
#: million times apart (beyond it the matrix is singular in double precision for all practical
#: purposes, and its inverse meaningless).
MAX_CONDITION = 1e12


def _short(value: Any) -> str:
    text = np.array2string(np.asarray(value), precision=6, threshold=12) if isinstance(
        value, np.ndarray | list | tuple
    ) else repr(value)
    return text if len(text) <= 120 else text[:117] + "..."


def position3(name: str, value: Any) -> np.ndarray:
    """A finite 3-vector in metres, as a read-only float64 copy."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FgRefineError(f"{name} must be a 3-vector of metres, got {_short(value)}") from exc
    if arr.shape != (3,):
        raise FgRefineError(f"{name} must have shape (3,), got shape {arr.shape}: {_short(value)}")
    if not np.all(np.isfinite(arr)):
        raise FgRefineError(f"{name} must be finite, got {_short(arr)}")
    if np.abs(arr).max() > MAX_COORDINATE_M:
        raise FgRefineError(f"{name} must lie within {MAX_COORDINATE_M:g} m of the origin (use "
                            f"a local frame), got {_short(arr)}")
    arr.flags.writeable = False
    return arr


def covariance3(name: str, value: Any) -> np.ndarray:
    """A finite, symmetric, positive-definite 3x3 matrix (m^2), symmetrised, read-only copy."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FgRefineError(f"{name} must be a 3x3 covariance in m^2, got {_short(value)}") from exc
    if arr.shape != (3, 3):
        raise FgRefineError(f"{name} must have shape (3, 3), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise FgRefineError(f"{name} must be finite, got {_short(arr)}")
    scale = float(np.max(np.abs(arr)))
    if scale > MAX_VARIANCE_M2:
        raise FgRefineError(f"{name} must have variances of at most {MAX_VARIANCE_M2:g} m^2, "
                            f"got {_short(arr)}")
    asym = float(np.max(np.abs(arr - arr.T)))
    if asym > SYMMETRY_RTOL * max(scale, 1e-300):
        raise FgRefineError(
            f"{name} must be symmetric, got max |C - C^T| = {asym:.3g} for {_short(arr)}"
        )
    arr = 0.5 * (arr + arr.T)
    eig = np.linalg.eigvalsh(arr)
    if not eig[0] > 0.0:
        raise FgRefineError(f"{name} must be positive definite, got eigenvalues {_short(eig)}")
    if eig[0] < MIN_VARIANCE_M2 or eig[-1] > MAX_VARIANCE_M2:
        raise FgRefineError(f"{name} must have variances in [{MIN_VARIANCE_M2:g}, "
                            f"{MAX_VARIANCE_M2:g}] m^2, got eigenvalues {_short(eig)}")
    if eig[-1] > MAX_CONDITION * eig[0]:
        raise FgRefineError(f"{name} is too ill-conditioned: its variances (eigenvalues "
                            f"{_short(eig)}) may be at most {MAX_CONDITION:g} apart")
    arr.flags.writeable = False
    return arr


def real(name: str, value: Any, *, low: float | None = None, high: float | None = None,
         low_open: bool = False, high_open: bool = False, allow_inf: bool = False) -> float:
    """A real number inside [low, high] (ends open where asked); NaN never passes."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise FgRefineError(f"{name} must be a real number, got {value!r}")
    x = float(value)
    if math.isnan(x) or (math.isinf(x) and not allow_inf):
        raise FgRefineError(f"{name} must be finite, got {value!r}")
    if low is not None and (x < low or (low_open and x == low)):
        bound = f"> {low}" if low_open else f">= {low}"
        raise FgRefineError(f"{name} must be {bound}, got {value!r}")
    if high is not None and (x > high or (high_open and x == high)):
        bound = f"< {high}" if high_open else f"<= {high}"
        raise FgRefineError(f"{name} must be {bound}, got {value!r}")
    return x


def integer(name: str, value: Any, *, low: int | None = None) -> int:
    """An integer (bool refused) no smaller than ``low``."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise FgRefineError(f"{name} must be an integer, got {value!r}")
    if low is not None and value < low:
        raise FgRefineError(f"{name} must be >= {low}, got {value!r}")
    return int(value)


def choice(name: str, value: Any, options: tuple[str, ...]) -> str:
    """One of a fixed set of strings."""
    if value not in options:
        raise FgRefineError(f"{name} must be one of {', '.join(options)}; got {value!r}")
    return value


def boolean(name: str, value: Any) -> bool:
    """A bool (numpy's too); 0, 1 and strings are refused."""
    if not isinstance(value, bool | np.bool_):
        raise FgRefineError(f"{name} must be a bool, got {value!r}")
    return bool(value)


def time_s(name: str, value: Any) -> float:
    """A time in seconds, finite and within MAX_TIME_S of 0."""
    return real(name, value, low=-MAX_TIME_S, high=MAX_TIME_S)


def instance(name: str, value: Any, kind: type) -> Any:
    """``value`` if it is a ``kind``, else an error naming the type expected."""
    if not isinstance(value, kind):
        raise FgRefineError(f"{name} must be a {kind.__name__}, got {value!r}")
    return value
