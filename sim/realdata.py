"""Real UWB recordings as worlds for the run loop: loaders for the public MURP and Plaza formats,
a range-error calibration, and the Plaza replay (a robot ranging to fixed beacons).

MURP (Fishberg et al., RA-L 2024; parsed form): one CSV per ordered vehicle pair,
``<trial>_base-<i>_targ-<j>_win-1_step-1.csv``, one row per second with the motion-capture poses
``A_x..A_z`` (base i) and ``B_x..B_z`` (target j) in metres, the aggregate range ``r`` and the
single antenna-pair ranges ``<a>_<b>`` (metres). :func:`load_murp_trial` turns one trial folder
into a :class:`MurpTrial`; :meth:`MurpTrial.world` into a :class:`RecordedWorld` that
``sim.run_many_lockstep(..., world=...)`` steps like a simulated one.

Plaza 1 (Djugash and Singh; as distributed with GTSAM): ``GT`` truth (t s, x m, y m, heading
rad), ``DR`` odometry (t, distance since the previous row m, heading change rad), ``DRp`` the
dead-reckoned path (t, x, y, heading), ``TD`` ranges
(t, sender, beacon id, range m), ``TL`` beacons (id, x, y). Planar: the replay runs in 3D with
z = 0 and a tight vertical prior.

Every loader error is a :class:`RealDataError` naming the file and, where it applies, the row
(1-based data rows, the header not counted).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

import fg_refine as fr

__all__ = ["RealDataError", "MurpTrial", "RecordedWorld", "RangeCalibration", "load_murp_trial",
           "load_murp", "calibrate_ranges", "PlazaData", "load_plaza",
           "replay_plaza", "PLAZA_METHODS"]

_MURP_NAME = re.compile(r"^(?P<trial>[^_]+)_base-(?P<i>\d+)_targ-(?P<j>\d+)_.*\.csv$")
_POSE = ("A_x", "A_y", "A_z", "B_x", "B_y", "B_z")


class RealDataError(fr.FgRefineError):
    """A recording that cannot be read as its format says."""


def _bad_row(path, column: str, mask: np.ndarray, what: str) -> None:
    rows = np.flatnonzero(mask)
    if rows.size:
        raise RealDataError(f"{path}: row {rows[0] + 1}: column {column!r} {what}")


@dataclass(frozen=True)
class RecordedWorld:
    """Truth and measured ranges of a recording, epoch by epoch, for the run loop.

    truth (T, N, 3) m; range_m (T, N, N) m, [t, i, j] the range vehicle i measured to j (NaN where
    none); sigma_m (N, N) the range standard deviation to assume per ordered pair (m).
    """

    truth: np.ndarray
    range_m: np.ndarray
    sigma_m: np.ndarray
    dt_s: float = 1.0

    def ranges(self, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(i, j, range_m, sigma_m) of the pairs measured at epoch t, sorted by (i, j)."""
        i, j = np.nonzero(np.isfinite(self.range_m[t]))
        return i, j, self.range_m[t, i, j], self.sigma_m[i, j]


@dataclass(frozen=True)
class RangeCalibration:
    """Per ordered pair (vehicle index i, j) range bias and standard deviation (metres):
    measured = true + bias + noise(sigma). Pairs never calibrated hold the pooled values."""

    bias_m: np.ndarray
    sigma_m: np.ndarray
    source: str


@dataclass(frozen=True)
class MurpTrial:
    """One MURP trial. vehicles: the vehicle ids (index k of the arrays is ``vehicles[k]``);
    time_s (T,); truth (T, N, 3) motion capture (m); range_m (T, N, N) (m, NaN where absent)."""

    name: str
    vehicles: tuple[int, ...]
    time_s: np.ndarray
    truth: np.ndarray
    range_m: np.ndarray
    column: str

    def errors(self) -> np.ndarray:
        """(T, N, N) measured minus motion-capture centre distance (m); NaN where no range."""
        d = np.linalg.norm(self.truth[:, :, None, :] - self.truth[:, None, :, :], axis=-1)
        return self.range_m - d

    def world(self, calibration: RangeCalibration | None = None,
              sigma_m: float = 0.1) -> RecordedWorld:
        """The recording as a run-loop world. With a calibration each range is corrected by its
        pair's bias and assumed to have its pair's sigma; without one, ranges are used as
        measured with ``sigma_m`` for every pair."""
        n = len(self.vehicles)
        if calibration is None:
            return RecordedWorld(self.truth, self.range_m, np.full((n, n), float(sigma_m)))
        if calibration.bias_m.shape != (n, n):
            raise RealDataError(f"calibration is for {calibration.bias_m.shape[0]} vehicles, "
                                f"trial {self.name} has {n}")
        return RecordedWorld(self.truth, self.range_m - calibration.bias_m[None],
                             calibration.sigma_m.copy())


def load_murp_trial(folder, column: str = "r") -> MurpTrial:
    """Read one MURP trial folder (its ``*_base-*_targ-*.csv`` files).

    ``column``: the range to use, ``r`` (the aggregate centre-to-centre estimate, default) or a
    single antenna pair such as ``"1_1"``.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise RealDataError(f"{folder}: not a directory (expected one MURP trial folder)")
    if column != "r" and not re.fullmatch(r"[1-6]_[1-6]", column):
        raise RealDataError(f"column must be 'r' or an antenna pair 'a_b' (a, b in 1..6), "
                            f"got {column!r}")
    files = sorted(folder.glob("*.csv"))
    if not files:
        raise RealDataError(f"{folder}: no CSV files")
    for path in files:
        if not path.is_file():
            raise RealDataError(f"{path}: not a file (a MURP trial folder holds pair CSVs)")
    tables: dict[tuple[int, int], pd.DataFrame] = {}
    paths: dict[tuple[int, int], Path] = {}
    trial = None
    for path in files:
        m = _MURP_NAME.match(path.name)
        if m is None:
            raise RealDataError(f"{path}: not a MURP pair file "
                                "(<trial>_base-<i>_targ-<j>_win-1_step-1.csv)")
        i, j = int(m["i"]), int(m["j"])
        if i == j:
            raise RealDataError(f"{path}: base and target are the same vehicle ({i})")
        if trial is not None and m["trial"] != trial:
            raise RealDataError(f"{path}: trial {m['trial']!r} in a folder of trial {trial!r}")
        trial = m["trial"]
        try:
            frame = pd.read_csv(path)
        except (pd.errors.ParserError, UnicodeDecodeError, pd.errors.EmptyDataError,
                OSError) as exc:
            raise RealDataError(f"{path}: unreadable CSV ({exc})") from None
        if len(frame) < 2:
            raise RealDataError(f"{path}: {len(frame)} data rows (a trial needs at least two)")
        need = ("t", *_POSE, column)
        missing = [c for c in need if c not in frame.columns]
        if missing:
            raise RealDataError(f"{path}: missing column(s) {', '.join(missing)}")
        for c in need:
            values = pd.to_numeric(frame[c], errors="coerce").to_numpy(float)
            _bad_row(path, c, ~np.isfinite(values), "is not a finite number")
            frame[c] = values
        t = frame["t"].to_numpy()
        _bad_row(path, "t", np.r_[False, np.diff(t) <= 0], "does not increase")
        _bad_row(path, column, frame[column].to_numpy() < 0, "is a negative range")
        tables[(i, j)] = frame
        paths[(i, j)] = path
    vehicles = tuple(sorted({k for pair in tables for k in pair}))
    index = {v: k for k, v in enumerate(vehicles)}
    first = next(iter(tables.values()))
    time_s = first["t"].to_numpy()
    n, big_t = len(vehicles), time_s.size
    truth = np.full((big_t, n, 3), np.nan)
    rng = np.full((big_t, n, n), np.nan)
    for (i, j), frame in tables.items():
        path = paths[(i, j)]
        if frame["t"].size != big_t or np.any(frame["t"].to_numpy() != time_s):
            raise RealDataError(f"{path}: its times differ from the other files of trial {trial}")
        for side, vid in (("A", i), ("B", j)):
            pose = frame[[f"{side}_{c}" for c in "xyz"]].to_numpy()
            k = index[vid]
            known = np.isfinite(truth[:, k, 0])
            if known.any():
                gap = np.abs(truth[:, k] - pose).max(axis=1)
                _bad_row(path, f"{side}_x", gap > 1e-6,
                         f"disagrees with vehicle {vid}'s pose in another file")
            truth[:, k] = pose
        rng[:, index[i], index[j]] = frame[column].to_numpy()
    return MurpTrial(str(trial), vehicles, time_s, truth, rng, column)


def load_murp(data_dir, trials: Sequence[str | int] | None = None,
              column: str = "r") -> dict[str, MurpTrial]:
    """Every trial folder of ``data_dir`` (one folder per trial), or those named in ``trials``."""
    root = Path(data_dir)
    if not root.is_dir():
        raise RealDataError(f"{root}: not a directory (expected one folder per MURP trial)")
    found = sorted(p.name for p in root.iterdir() if p.is_dir())
    names = found if trials is None else [str(t) for t in trials]
    unknown = [t for t in names if t not in found]
    if unknown:
        raise RealDataError(f"{root}: no trial folder {unknown[0]!r} (found: "
                            f"{', '.join(found) or 'none'})")
    if not names:
        raise RealDataError(f"{root}: no trial folders")
    return {name: load_murp_trial(root / name, column) for name in names}


def calibrate_ranges(trials: Iterable[MurpTrial], min_sigma_m: float = 0.02) -> RangeCalibration:
    """Range bias and sigma per ordered vehicle pair from calibration recordings.

    bias = mean(r - |A - B|) and sigma = std(r - |A - B|) over every epoch of the given trials,
    per pair (floored at ``min_sigma_m``), the error against motion capture: this reads the
    truth, so calibrate on trials other than the one replayed (as a calibration flight would).
    """
    trials = list(trials)
    if not trials:
        raise RealDataError("calibrate_ranges needs at least one trial")
    vehicles = trials[0].vehicles
    if any(tr.vehicles != vehicles for tr in trials):
        raise RealDataError("calibration trials must have the same vehicles")
    err = np.concatenate([tr.errors() for tr in trials], axis=0)
    pooled = err[np.isfinite(err)]
    if pooled.size < 2:
        raise RealDataError("calibration trials hold fewer than two ranges")
    with np.errstate(invalid="ignore", divide="ignore"):
        count = np.isfinite(err).sum(axis=0)
        bias = np.where(count >= 2, np.nanmean(np.where(count >= 2, err, 0.0), axis=0),
                        pooled.mean())
        sigma = np.where(count >= 2, np.nanstd(np.where(count >= 2, err, 0.0), axis=0, ddof=1),
                         pooled.std(ddof=1))
    return RangeCalibration(bias, np.maximum(sigma, min_sigma_m),
                            "trials " + ", ".join(tr.name for tr in trials))


# ----------------------------------------------------------------------------------------------
# Plaza


@dataclass(frozen=True)
class PlazaData:
    """Plaza 1: gt (K, 4) t, x, y, heading; dr (M, 3) t, distance (m), heading change (rad);
    drp (K, 4) the dead-reckoned path t, x, y, heading;
    td (R, 4) t, sender, beacon, range (m), in time order; beacons {id: (x, y)} (m);
    td_reordered: how many times the file's TD stepped back in time (the loader sorts it);
    name: the recording's name (its file's stem, e.g. plaza1)."""

    gt: np.ndarray
    dr: np.ndarray
    drp: np.ndarray
    td: np.ndarray
    beacons: dict[int, tuple[float, float]]
    source: str
    td_reordered: int = 0
    name: str = "plaza"


def _plaza_array(path, mat, key: str, width: int, min_rows: int = 1) -> np.ndarray:
    if key not in mat:
        raise RealDataError(f"{path}: no variable {key!r}")
    try:
        arr = np.asarray(mat[key], dtype=float)
    except (ValueError, TypeError):
        raise RealDataError(f"{path}: {key} holds something other than numbers") from None
    if arr.ndim != 2 or arr.shape[1] != width:
        raise RealDataError(f"{path}: {key} must have {width} columns, has shape {arr.shape}")
    if arr.shape[0] < min_rows:
        raise RealDataError(f"{path}: {key} has {arr.shape[0]} rows, needs at least {min_rows}")
    bad = ~np.isfinite(arr).all(axis=1)
    _bad_row(f"{path} [{key}]", "any", bad, "is not a finite number")
    return arr


def _plaza_txt(path: Path, width: int) -> np.ndarray:
    """A whitespace-separated table of ``width`` numbers per row (<name>_DR.txt, _TD.txt)."""
    rows = []
    with open(path, encoding="ascii", errors="replace") as fh:
        for k, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                values = [float(x) for x in line.split()]
            except ValueError:
                raise RealDataError(f"{path}: row {k}: not a number") from None
            if len(values) != width:
                raise RealDataError(f"{path}: row {k}: {len(values)} columns, expected {width}")
            if not all(np.isfinite(values)):
                raise RealDataError(f"{path}: row {k}: not a finite number")
            rows.append(values)
    if not rows:
        raise RealDataError(f"{path}: no rows")
    return np.array(rows)


#: The longest range a UWB link measures (m): beyond it a range is a logging error, refused
#: with its row (UWB radios reach a few hundred metres outdoors).
MAX_UWB_RANGE_M = 1000.0


def _load_mat_variables(path: str) -> dict:
    """scipy's MATLAB reader, in the child process of :func:`_read_mat`: the variables as
    plain objects, or the error it raised as a string."""
    from scipy.io import loadmat

    try:
        return {k: v for k, v in loadmat(path).items() if not k.startswith("__")}
    except Exception as exc:  # empty, text, truncated: whatever the MATLAB reader raises
        return {"__error__": str(exc) or type(exc).__name__}


def _read_mat(path: Path) -> dict:
    """The variables of a .mat file. scipy's reader can crash the interpreter on damaged bytes
    (a segmentation fault in its v5 reader, found by tests/test_robustness.py), so it runs in a
    child process: a crash there is an error naming the file, not the end of this one."""
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool
    from multiprocessing import get_context

    with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
        try:
            mat = pool.submit(_load_mat_variables, str(path)).result()
        except BrokenProcessPool:
            raise RealDataError(f"{path}: not a readable MATLAB file (the reader crashed "
                                "on it)") from None
    if "__error__" in mat:
        raise RealDataError(f"{path}: not a readable MATLAB file ({mat['__error__']})")
    return mat


def _check_plaza(path, gt, dr, drp, td, tl, dr_src, td_src) -> None:
    """Row checks across the tables; errors name the file (and table) a bad row is in."""
    for src, key, arr in ((path, "GT", gt), (dr_src, "DR", dr), (path, "DRp", drp)):
        _bad_row(f"{src} [{key}]", "time", np.r_[False, np.diff(arr[:, 0]) <= 0],
                 "does not increase")
    if dr.shape[0] < drp.shape[0] - 1:
        raise RealDataError(f"{dr_src} [DR]: {dr.shape[0]} rows, but DRp in {path} has "
                            f"{drp.shape[0]}: each DRp step after the first needs its DR row")
    _bad_row(f"{path} [TL]", "id", tl[:, 0] != np.round(tl[:, 0]), "is not an integer id")
    _bad_row(f"{td_src} [TD]", "beacon", td[:, 2] != np.round(td[:, 2]),
             "is not an integer beacon id")
    _bad_row(f"{td_src} [TD]", "beacon", ~np.isin(td[:, 2], tl[:, 0]), "names a beacon not in TL")
    _bad_row(f"{td_src} [TD]", "range", td[:, 3] < 0, "is a negative range")
    _bad_row(f"{td_src} [TD]", "range", td[:, 3] > MAX_UWB_RANGE_M,
             f"is beyond any UWB link ({MAX_UWB_RANGE_M:g} m)")
    lo, hi = max(gt[0, 0], drp[0, 0]) - 1.0, min(gt[-1, 0], drp[-1, 0]) + 1.0
    _bad_row(f"{td_src} [TD]", "time", (td[:, 0] < lo) | (td[:, 0] > hi),
             f"lies outside the truth and dead-reckoning times [{lo + 1:.3f}, {hi - 1:.3f}] s")


def _plaza_file(path: Path) -> tuple[Path, Path | None]:
    """(the .mat, the folder whose .txt tables to read, or None) of a Plaza path: a .mat file,
    or a folder holding exactly one."""
    if path.is_dir():
        mats = sorted(path.glob("*.mat"))
        if len(mats) != 1:
            raise RealDataError(f"{path}: expected one Plaza .mat file in the folder, found "
                                f"{len(mats)}")
        return mats[0], path
    if not path.is_file():
        raise RealDataError(f"{path}: no such file (expected a Plaza .mat, e.g. Plaza1_.mat)")
    return path, None


def load_plaza(path) -> PlazaData:
    """Read a Plaza-format recording: ``<name>_.mat`` (MATLAB v5: GT, DR, DRp, TD, TL), or a
    folder holding one, in which case ``<name>_DR.txt`` and ``<name>_TD.txt`` beside it, when
    present, supply DR and TD (the .mat still supplies the truth, the beacons and the
    dead-reckoned path). The recording is named after its file (``Plaza1_.mat``: plaza1).
    Every table is checked row by row (finite, times increasing, ranges in [0,
    MAX_UWB_RANGE_M], beacon ids integers of TL, ranges within the truth's time span); an error
    names the file and row."""
    path, folder = _plaza_file(Path(path))
    mat = _read_mat(path)
    gt = _plaza_array(path, mat, "GT", 4, min_rows=2)
    dr = _plaza_array(path, mat, "DR", 3)
    drp = _plaza_array(path, mat, "DRp", 4, min_rows=2)
    td = _plaza_array(path, mat, "TD", 4)
    tl = _plaza_array(path, mat, "TL", 3)
    dr_src = td_src = path
    if folder is not None:
        if path.with_name(f"{path.stem}DR.txt").is_file():
            dr_src = path.with_name(f"{path.stem}DR.txt")
            dr = _plaza_txt(dr_src, 3)
        if path.with_name(f"{path.stem}TD.txt").is_file():
            td_src = path.with_name(f"{path.stem}TD.txt")
            td = _plaza_txt(td_src, 4)
    # Ranges are time-stamped events; the public TD holds two blocks out of time order (rows
    # 1989 and 2867 step back 64 s and 50 s), so they are put in time order (stable) here.
    reordered = int(np.sum(np.diff(td[:, 0]) < 0))
    _check_plaza(path, gt, dr, drp, td, tl, dr_src, td_src)
    td = td[np.argsort(td[:, 0], kind="stable")]
    beacons = {int(row[0]): (float(row[1]), float(row[2])) for row in tl}
    return PlazaData(gt, dr, drp, td, beacons, str(path), reordered,
                     path.stem.rstrip("_").lower())


#: Plaza methods: the node preset, an optional robust kernel, and whether a range bias is
#: estimated online.
PLAZA_METHODS = {
    "paper": ("paper", None, False),
    "node": ("default", None, False),
    "node+huber": ("default", "huber", False),
    "node+bias": ("default", None, True),
    "default": None,  # fg_refine.planar: odometry, heading and range calibration, smoothed
}


def replay_plaza(data: PlazaData, method: str = "default", range_sigma_m: float = 1.0,
                 odometry_var_m2_per_m: float = 0.5, initial_sigma_m: float = 1.0,
                 vertical_sigma_m: float = 0.01, bias_window: int = 50) -> pd.DataFrame:
    """Replay Plaza 1: one refinement per range, the beacon a neighbour at its surveyed position.

    Truth and dead reckoning are interpolated linearly in time at each range's stamp.
    Prior at range k: the previous refined position moved by the odometry since, with covariance
    Sigma + q * s I_xy (q = ``odometry_var_m2_per_m``, s the distance travelled, m), z held at 0
    with ``vertical_sigma_m``. The beacon reports covariance 1e-6 m^2 I (surveyed, near exact).
    Methods
    (PLAZA_METHODS): a node preset, optionally a robust kernel, optionally an online bias
    estimate b (the median of the last ``bias_window`` innovations r - ||p~ - beacon||, p~ the
    prior mean, of ranges not flagged, subtracted from each new range; truth is never read).

    Returns one row per range: time_s, beacon, range_m, truth_x/y, dr_x/y, refined_x/y,
    dr_err, refined_err (m, planar), flagged, bias_m.
    """
    if method not in PLAZA_METHODS:
        raise RealDataError(f"method must be one of {', '.join(PLAZA_METHODS)}, got {method!r}")
    if PLAZA_METHODS[method] is None:
        return replay_plaza_planar(data)
    preset, kernel, estimate_bias = PLAZA_METHODS[method]
    cfg = fr.NodeConfig.paper() if preset == "paper" else fr.NodeConfig()
    if kernel:
        cfg = cfg.replace(refine=cfg.refine.replace(kernel=kernel))
    # the prior is odometry propagated from the previous state already: no second fusion with it
    # and no motion model of the node's own
    cfg = cfg.replace(max_age_s=math.inf, motion=fr.Static())
    drp, gt = data.drp, data.gt  # the file's dead-reckoned path is the odometry
    # odometry distance travelled up to each DRp row (DR row k ends at DRp row k + 1)
    odo_m = np.r_[0.0, np.cumsum(data.dr[:, 1])][:drp.shape[0]]

    def at(table: np.ndarray, col: int, t: float) -> float:  # linear in time, clamped
        return float(np.interp(t, table[:, 0], table[:, col]))

    node_cov = np.diag([initial_sigma_m**2, initial_sigma_m**2, vertical_sigma_m**2])
    node = fr.UavNode(cfg, initial=fr.Prior([gt[0, 1], gt[0, 2], 0.0], node_cov))
    residuals: list[float] = []
    rows = []
    t_prev = float(drp[0, 0])
    for t, _, beacon, rng_m in data.td:
        t = float(t)
        dr_xy = np.array([at(drp, 1, t), at(drp, 2, t)])
        moved = dr_xy - [at(drp, 1, t_prev), at(drp, 2, t_prev)]
        travelled = float(np.interp(t, drp[:, 0], odo_m) - np.interp(t_prev, drp[:, 0], odo_m))
        t_prev = t
        state = node.state
        prior_pos = state.position + np.r_[moved, 0.0]
        prior_pos[2] = 0.0
        prior_cov = state.covariance.copy()
        prior_cov[:2, :2] += odometry_var_m2_per_m * travelled * np.eye(2)
        prior_cov[2, :] = prior_cov[:, 2] = 0.0
        prior_cov[2, 2] = vertical_sigma_m**2
        bias = float(np.median(residuals[-bias_window:])) if estimate_bias and residuals else 0.0
        bx, by = data.beacons[int(beacon)]
        nb = fr.Neighbour(int(beacon), [bx, by, 0.0], max(float(rng_m) - bias, 0.0),
                          range_sigma_m, 1.0, covariance=1e-6 * np.eye(3), stamp=t)
        step = node.step(fr.Prior(prior_pos, prior_cov), [nb], now=t)
        p = step.state.position
        if estimate_bias and int(beacon) not in step.flagged:  # the innovation, before the fit
            residuals.append(float(rng_m) - math.hypot(prior_pos[0] - bx, prior_pos[1] - by))
        truth = np.array([at(gt, 1, t), at(gt, 2, t)])
        rows.append((t, int(beacon), float(rng_m), truth[0], truth[1], dr_xy[0], dr_xy[1],
                     p[0], p[1], float(np.hypot(*(dr_xy - truth))),
                     float(np.hypot(*(p[:2] - truth))), int(beacon) in step.flagged, bias))
    return pd.DataFrame(rows, columns=["time_s", "beacon", "range_m", "truth_x", "truth_y",
                                       "dr_x", "dr_y", "refined_x", "refined_y", "dr_err",
                                       "refined_err", "flagged", "bias_m"])


def _odometry_until(data: PlazaData, t: float, cursor: list) -> list[tuple[float, float]]:
    """The DR increments from the cursor (row, time reached) up to time t, the row that
    straddles t split in proportion to time. DR row k covers (DRp[k] time, DR[k] time]."""
    dr, drp = data.dr, data.drp
    out = []
    k, reached = cursor
    while k < dr.shape[0]:
        start, end = drp[k, 0], dr[k, 0]
        share = (min(t, end) - max(reached, start)) / (end - start) if end > start else 1.0
        if share > 0.0:
            out.append((dr[k, 1] * share, dr[k, 2] * share))
        if t < end:
            cursor[:] = [k, t]
            return out
        k, reached = k + 1, end
    cursor[:] = [k, reached]
    return out


#: A range whose residual at the estimate exceeds this many of its sigmas is reported as an
#: outlier (``flagged``; 0.27 % of ranges for Gaussian noise of the sigma in use).
OUTLIER_SIGMAS = 3.0


def replay_plaza_planar(data: PlazaData, config: fr.PlanarConfig | None = None) -> pd.DataFrame:
    """Plaza with fg_refine.planar: the estimator reads the start pose, DR and the ranges only
    (truth is read for scoring); rows as :func:`replay_plaza`, ``flagged`` where the range's
    residual at the estimate exceeds OUTLIER_SIGMAS of the sigma it entered with, ``bias_m`` the
    beacon's offset learned so far, ``scale`` its scale error."""
    gt, drp = data.gt, data.drp
    node = fr.PlanarNode(data.beacons, gt[0, 1:4], float(gt[0, 0]), config)
    cursor = [0, float(drp[0, 0])]
    rows = []
    for t, _, beacon, rng_m in data.td:
        for d, dth in _odometry_until(data, float(t), cursor):
            node.odometry(d, dth)
        sigma = node.range_sigma_m  # the sigma this range enters with
        est = node.range(float(t), int(beacon), float(rng_m))
        offset, scale = node.calibration()[int(beacon)]
        resid = node.residual(est.position, int(beacon), float(rng_m))
        truth = np.array([np.interp(t, gt[:, 0], gt[:, 1]), np.interp(t, gt[:, 0], gt[:, 2])])
        dr_xy = np.array([np.interp(t, drp[:, 0], drp[:, 1]), np.interp(t, drp[:, 0], drp[:, 2])])
        rows.append((float(t), int(beacon), float(rng_m), *truth, *dr_xy, *est.position,
                     float(np.hypot(*(dr_xy - truth))), float(np.hypot(*(est.position - truth))),
                     abs(resid) > OUTLIER_SIGMAS * sigma, offset, scale))
    return pd.DataFrame(rows, columns=["time_s", "beacon", "range_m", "truth_x", "truth_y",
                                       "dr_x", "dr_y", "refined_x", "refined_y", "dr_err",
                                       "refined_err", "flagged", "bias_m", "scale"])
