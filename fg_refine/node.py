"""The stateful refiner: Algorithm 2 around trust (Algorithm 3) and refinement (Algorithm 1), with
neighbour selection, written once for B UAVs (:class:`SwarmNodes`); :class:`UavNode` is the same
code for one UAV with neighbours as :class:`~fg_refine.Neighbour` objects. A node remembers
what must persist between epochs: the last refined state (and velocity), and the trust memory.

One epoch, per UAV:

0. Own-fix integrity (``NodeConfig.integrity``, fg_refine.integrity): the fix is tested against
   the ranges of the last epochs. While it is suspect, the constant-velocity filter carries its
   error as a state (the fix then measures position plus that error: its increments still
   count, its absolute level does not), or, with another motion model, the fix is dropped; trust
   then checks against the prior, not the fix, so honest neighbours are not flagged because the
   fix lies. ``own_fix_suspect`` reports it.
1. Prior (Algorithm 2, :func:`fg_refine.motion.carry`). A fix marked low-confidence (by its
   stack, or trace(Sigma~) > Sigma_max) is inflated by gamma_boot; the motion model then carries
   the previous state to now and fuses the fix with it (or stands in for a missing one). No fix
   and no state at all: closed-form multilateration (fg_refine.multilat) from four or more
   well-spread neighbours, its covariance times MULTILATERATION_INFLATION.
2. Selection (fg_refine.links): drop messages older than Delta_max and links below the minimum
   quality, keep the top n by quality q_ij. A reported covariance is grown by the message's age.
3. Trust (Algorithm 3, fg_refine.trust) against p_ref = the prior of step 1 (TrustConfig
   reference ``prior``) or, as published, the fix as reported if there is one (and it is not
   suspect), else that prior: omega_ij and F_i(t). With ``select_unflagged`` steps 2 and 3
   swap: trust checks every fresh message, then the top n go to unflagged neighbours first.
4. Refinement (Algorithm 1, fg_refine.solver) of the UAVs that kept a neighbour, by the
   ``batch`` (numpy), ``compiled`` (the same driver in machine code) or ``gtsam`` engine; the
   others keep their prior (or, by the published rule, the raw fix or the previous state).
   With ConstantVelocity the refined position then updates the velocity.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from . import _validation as v
from . import motion
from .ci import noise_information
from .config import ConstantVelocity, NodeConfig
from .errors import FgRefineError
from .fixerror import FixCorrelation
from .integrity import FixIntegrity
from .links import natural_rank, select_columns
from .multilat import multilaterate_arrays
from .solver import ENGINES, BatchProblems, inverse3, refine_problems
from .trust import TrustTracker, update
from .types import NeighbourId, Prior, RefinedState, Velocity, check_neighbours

__all__ = ["UavNode", "NodeStep", "SwarmNodes", "SwarmStep", "Candidates", "MODES", "MODE_CODES"]

#: How the prior of an epoch was made: the fix as given, an inflated low-confidence fix, the
#: previous state standing in for a missing fix, or (no fix and no state at all) a
#: closed-form multilateration from four or more well-spread neighbours.
MODES = ("fix", "low_confidence", "loss", "multilateration")
#: Integer codes of MODES used in array outputs.
MODE_CODES = {name: code for code, name in enumerate(MODES)}

#: The jump test (SwarmNodes._jumped) leaves out a fix whose reported variance (the trace of
#: its covariance) differs from the UAV's last fix's by more than this factor: the receiver has
#: changed its mode, and its error with it. A judgement, not a fit: the published cold start
#: changes it 16-fold; an honest receiver's report drifts far less between two epochs.
REGIME_CHANGE = 2.0


def new_regime(fix_available, fix_covariance, last_trace) -> np.ndarray:
    """(B,) the rows whose fix starts a new accuracy regime: the first fix (``last_trace`` NaN),
    or a reported variance (the trace of ``fix_covariance`` (B, 3, 3)) more than REGIME_CHANGE
    away from the last fix's ``last_trace`` (B,) (the receiver changed its mode, and its error
    with it)."""
    trace = np.trace(np.asarray(fix_covariance, dtype=float), axis1=1, axis2=2)
    same = (trace <= REGIME_CHANGE * last_trace) & (last_trace <= REGIME_CHANGE * trace)
    return np.asarray(fix_available, dtype=bool) & ~same

#: A multilaterated start rests on the very ranges the graph then uses, so its covariance (the
#: range information at the solution) is inflated by this before it becomes the prior: it is
#: mostly a starting point (the published gamma_boot).
MULTILATERATION_INFLATION = 50.0


@dataclass
class Candidates:
    """The messages heard by each of B UAVs, padded to C columns.

    ids (B, C) int64 neighbour ids in [0, id_space), -1 for padding; position (B, C, 3) m;
    range (B, C) m; sigma (B, C) m; quality (B, C) in [0, 1] (q_ij); stamp (B, C) s, NaN where
    unknown; covariance (B, C, 3, 3) m^2, the reported covariances, NaN where none was reported
    (None: nobody reported one); tie (B, C): the order among equal qualities (None: by id);
    independent (B, C, 3, 3) m^2: the part of each reported covariance from the sender's own
    newest information (:meth:`SwarmNodes.broadcast`), NaN or None where not given (then all of
    it may be shared).
    """

    ids: NDArray[np.int64]
    position: NDArray[np.float64]
    range: NDArray[np.float64]
    sigma: NDArray[np.float64]
    quality: NDArray[np.float64]
    stamp: NDArray[np.float64]
    covariance: NDArray[np.float64] | None = None
    tie: NDArray[np.int64] | None = None
    independent: NDArray[np.float64] | None = None

    def predicted(self, row: int | None = None) -> NDArray[np.bool_]:
        """Which messages hold their sender's prediction from its own fixes, not a fix
        (fg_refine.FixTrack): an independent part given and zero. (B, C), or (C,) of ``row``."""
        if self.independent is None:
            return np.zeros(self.ids.shape if row is None else self.ids.shape[1:], dtype=bool)
        ind = self.independent if row is None else self.independent[row]
        return (np.asarray(ind, dtype=float) == 0.0).all(axis=(-1, -2))


class StepClock:
    """Seconds between a node's steps, from the ``now`` each step is given: ``tick(now)`` is
    None when this or the last ``now`` is unknown; time may not run backwards."""

    def __init__(self) -> None:
        self.last_s: float | None = None

    def tick(self, now: float | None) -> float | None:
        if now is not None:
            now = v.time_s("now", now)
            if self.last_s is not None and now < self.last_s:
                raise FgRefineError(f"now = {now!r} s is before the previous step's "
                                    f"{self.last_s!r} s; time must not run backwards")
        dt = now - self.last_s if (now is not None and self.last_s is not None) else None
        if now is not None:
            self.last_s = now
        return dt


@dataclass
class SwarmStep:
    """One epoch of B nodes. position (B, 3), covariance (B, 3, 3), mode (B,) codes of
    MODE_CODES; prior_position (B, 3), prior_covariance (B, 3, 3) the priors of step 1;
    selected (B, n) ids best link first (-1 pads), weight (B, n) omega, flagged (B, n), used
    (B, n) which entered the graph; n_used (B,); iterations (B,), converged (B,), cost (B,) (0
    unless the nodes were made ``with_cost``); checked (B, K) the ids trust checked
    (``selected``, or every fresh candidate with ``select_unflagged``) and checked_flagged (B, K)
    which of them are flagged; own_fix_suspect (B,) whose fix the node treats as suspect this
    epoch (an integrity test failed and has not cleared; always False with the tests off)."""

    position: np.ndarray
    covariance: np.ndarray
    mode: np.ndarray
    prior_position: np.ndarray
    prior_covariance: np.ndarray
    selected: np.ndarray
    weight: np.ndarray
    flagged: np.ndarray
    used: np.ndarray
    n_used: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    cost: np.ndarray
    checked: np.ndarray
    checked_flagged: np.ndarray
    own_fix_suspect: np.ndarray


@dataclass
class _Selection:
    """The candidates of step 2 in trust/selection order: one (B, K) array per attribute."""

    valid: np.ndarray
    ids: np.ndarray
    position: np.ndarray
    range: np.ndarray
    sigma: np.ndarray
    quality: np.ndarray
    covariance: np.ndarray | None
    reported: np.ndarray | None
    witness_covariance: np.ndarray | None = None
    independent: np.ndarray | None = None

    def take(self, cols: np.ndarray) -> _Selection:
        """Columns ``cols`` (B, n) of every row."""
        rows = np.arange(cols.shape[0])[:, None]
        return _Selection(*(None if a is None else a[rows, cols] for a in (
            self.valid, self.ids, self.position, self.range, self.sigma, self.quality,
            self.covariance, self.reported, self.witness_covariance, self.independent)))


def _aged(cov, reported, age, speed_mps: float):
    """Reported covariances (B, K, 3, 3) grown by (speed_mps age)^2 I where reported."""
    if speed_mps == 0.0:
        return cov
    grow = np.where(reported, (speed_mps * age) ** 2, 0.0)
    return cov + grow[..., None, None] * np.eye(3)


class SwarmNodes:
    """B per-UAV nodes with one configuration, stepped together.

    Parameters
    ----------
    config : NodeConfig shared by all nodes (None: the default).
    initial_position (B, 3), initial_covariance (B, 3, 3) : the states before the first epoch;
        a row of NaN has no state (its first epoch needs a fix, or multilateration).
    id_space : neighbour ids are integers in [0, id_space); trust keys are row * id_space + id.
    engine : ``batch`` (numpy, all rows at once), ``compiled`` (the same bits, fg_refine.compiled)
        or ``gtsam`` (one GTSAM graph per row).
    with_cost : also return each solve's graph error (``SwarmStep.cost``).
    tracker : a TrustTracker whose memory the nodes use (UavNode shares its own).
    """

    def __init__(self, config: NodeConfig | None, initial_position, initial_covariance,
                 id_space: int, engine: str = "batch", with_cost: bool = False,
                 tracker: TrustTracker | None = None) -> None:
        if config is None:
            config = NodeConfig()
        elif not isinstance(config, NodeConfig):
            raise FgRefineError(f"config must be a NodeConfig or None, got {config!r}")
        v.choice("engine", engine, ENGINES)
        self.config, self.engine, self.with_cost = config, engine, with_cost
        self.position = np.array(initial_position, dtype=float)
        self.covariance = np.array(initial_covariance, dtype=float)
        b = self.position.shape[0]
        if self.position.shape != (b, 3) or self.covariance.shape != (b, 3, 3):
            raise FgRefineError("initial_position must be (B, 3) and initial_covariance "
                                f"(B, 3, 3), got {self.position.shape} and "
                                f"{self.covariance.shape}")
        self.has_state = np.isfinite(self.position).all(axis=1)
        self.id_space = int(id_space)
        self.tracker = tracker if tracker is not None else TrustTracker(config.trust)
        self._clock = StepClock()
        ic, model = config.integrity, config.motion
        #: the fix's error estimated as a Gauss-Markov state (fg_refine.fixerror), or None
        self.fix_correlation = None
        if isinstance(model, ConstantVelocity) and model.fix_correlation == "estimated":
            self.fix_correlation = FixCorrelation(b, model.accel_sigma_mps2)
        # (p, v) per row and its 6 x 6 covariance, for ConstantVelocity; (p, v, b) and 9 x 9
        # with a fix-error block (the integrity test's, or the estimated fix error)
        self._nine = ic.enabled or self.fix_correlation is not None
        self.motion6 = motion.start(model, self.position, self.covariance, self._nine)
        #: split intersection (fg_refine.ci) with the filter: the part of the state's
        #: covariance from its own newest information (the initial state is all its own)
        self._fresh = None
        if self.motion6 is not None and config.refine.fusion == "split_intersection":
            self._fresh = self.motion6[1].copy()
        # rows whose fix is treated as suspect (its error block open), the trace of each
        # row's last fix covariance (m^2; NaN before the first) and that covariance itself
        self.fix_suspect = np.zeros(b, dtype=bool)
        self._fix_trace = np.full(b, np.nan)
        self._fix_sigma = np.zeros((b, 3, 3))
        self._flagged = np.full((b, 1), -1, dtype=np.int64)  # ids trust flagged last epoch
        self.integrity = None if not ic.enabled else FixIntegrity(
            b, ic.window_epochs, config.max_neighbours, ic.false_alarm,
            ic.huber_k)

    def _inflated(self, fix_available, fix_covariance, fix_low_confidence):
        """Algorithm 2's first step: the mode codes (B,) and the fix covariances after the
        low-confidence inflation by gamma_boot."""
        cfg = self.config
        trace = np.trace(fix_covariance, axis1=1, axis2=2)
        low = fix_available & (np.asarray(fix_low_confidence, dtype=bool)
                               | (trace > cfg.sigma_max_m2))
        mode = np.where(~fix_available, MODE_CODES["loss"],
                        np.where(low, MODE_CODES["low_confidence"], MODE_CODES["fix"]))
        return mode, fix_covariance * np.where(low, cfg.gamma_boot, 1.0)[:, None, None]

    def _new_regime(self, fix_available, fix_covariance) -> np.ndarray:
        """Rows whose fix starts a new accuracy regime (:func:`new_regime` against each row's
        last fix)."""
        return new_regime(fix_available, fix_covariance, self._fix_trace)

    def _fix_error(self, fix_available, fix_cov, dt_s, new_regime, estimate):
        """This epoch's fix-error process (motion.FixError) with the correlation ``estimate``
        gives (a fixerror.FixCorrelation; 1, no fading, where the fix is suspect, and the
        receiver's new error of each epoch then a noise of the fix; a walk where no sample has
        estimated it yet), or None without an estimated fix error."""
        if estimate is None:
            return None
        dt = self.config.motion.default_dt_s if dt_s is None else dt_s
        estimated = estimate.rho(dt)
        sigma = np.where(fix_available[:, None, None], fix_cov, self._fix_sigma)
        noise = np.where(self.fix_suspect[:, None, None],
                         (1.0 - estimated**2)[:, None, None] * sigma, 0.0)
        unknown = ~estimate.sampled & ~self.fix_suspect
        return motion.FixError(np.where(self.fix_suspect | unknown, 1.0, estimated), sigma,
                               new_regime, noise, unknown)

    def bootstrap(self, fix_available, fix_position, fix_covariance, fix_low_confidence,
                  dt_s: float | None = None, velocity=None, velocity_cov=None,
                  bias_accel=None):
        """Algorithm 2 for all rows, without changing the nodes: prior mean (B, 3), covariance
        (B, 3, 3), mode codes (B,), and the motion state behind them (or None). ``velocity``
        (B, 3) m/s and ``velocity_cov`` (B, 3, 3): each row's measured velocity, or None;
        ``bias_accel`` (B,) m/s^2 the walk of each row's fix-error block (fg_refine.motion). Rows
        with neither fix nor state are NaN (see :meth:`step`)."""
        fix_available = np.asarray(fix_available, dtype=bool)
        mode, fix_cov = self._inflated(fix_available, fix_covariance, fix_low_confidence)
        new_regime = self._new_regime(fix_available, fix_covariance)
        # the fix's own sample counts, as in step, on a copy of the estimate
        estimate = self._observe_fix(copy.deepcopy(self.fix_correlation), fix_available,
                                     fix_position, fix_cov, new_regime, dt_s)
        pos, cov, state6 = self._prior(fix_available, fix_position, fix_cov, new_regime, dt_s,
                                       velocity, velocity_cov, bias_accel, estimate)
        return pos, cov, mode, state6

    def _observe_fix(self, estimate, fix_available, fix_position, fix_cov, new_regime, dt_s):
        """This epoch's fixes into ``estimate`` (a fixerror.FixCorrelation, or None), before
        they are fused: a fix's own sample counts for the rho it is fused with. Returns it."""
        if estimate is not None:
            dt = self.config.motion.default_dt_s if dt_s is None else dt_s
            estimate.observe(fix_available, fix_position, fix_cov, new_regime, dt)
        return estimate

    def _prior(self, fix_available, fix_position, fix_cov, new_regime, dt_s, velocity,
               velocity_cov, bias_accel, estimate):
        """:meth:`bootstrap` from the inflated fix covariances, the rows starting a new regime
        and the fix-error correlation ``estimate``: (prior mean, prior covariance, motion
        state)."""
        fix_error = self._fix_error(fix_available, fix_cov, dt_s, new_regime, estimate)
        return motion.carry(self.config.motion, self.position, self.covariance, self.motion6,
                            self.has_state, fix_available, fix_position, fix_cov, dt_s,
                            velocity, velocity_cov, bias_accel, fix_error, self._fresh)

    def _multilaterate(self, rows, cand: Candidates, now, prior_pos, prior_cov, mode, state6):
        """Rows with neither fix nor state start from multilateration (in place)."""
        cfg = self.config
        _, fresh = select_columns(cand.ids >= 0, cand.quality, cand.stamp, cand.ids, now,
                                  cfg.max_age_s, cfg.min_quality)
        for r in rows:
            use = fresh[r] & (cand.quality[r] > 0.0)
            found = multilaterate_arrays(cand.position[r, use], cand.range[r, use],
                                         cand.sigma[r, use] / np.sqrt(cand.quality[r, use]))
            if found is None:
                raise FgRefineError(
                    "fix is None, the node has no previous state, and fewer than four "
                    "well-spread neighbours can place it; pass a fix, or give the node an "
                    "initial state (UavNode(config, initial=Prior(...)))")
            cov = MULTILATERATION_INFLATION * found[1]
            prior_pos[r], prior_cov[r], mode[r] = found[0], cov, MODE_CODES["multilateration"]
            self.position[r], self.covariance[r] = found[0], cov
            started = motion.start(cfg.motion, found[0][None], cov[None], self._nine)
            if started is not None:
                state6[0][r], state6[1][r] = started[0][0], started[1][0]
                for c in state6[2] if len(state6) == 3 else ():  # a new start is its own
                    c[r] = 0.0

    def _select(self, cand: Candidates, now) -> _Selection:
        """Step 2: the candidates in link order (all fresh ones with select_unflagged, else the
        best n), reported covariances grown by their age."""
        cfg = self.config
        order, valid = select_columns(cand.ids >= 0, cand.quality, cand.stamp,
                                      cand.ids if cand.tie is None else cand.tie, now,
                                      cfg.max_age_s, cfg.min_quality)
        n = min(cfg.max_neighbours, cand.ids.shape[1])
        take = order if cfg.select_unflagged else order[:, :n]
        rows = np.arange(take.shape[0])[:, None]
        sel_valid = valid[rows, take]
        sel = _Selection(sel_valid, np.where(sel_valid, cand.ids[rows, take], -1),
                         cand.position[rows, take], cand.range[rows, take],
                         cand.sigma[rows, take], cand.quality[rows, take], None, None)
        if cand.covariance is not None:
            cov = cand.covariance[rows, take]
            sel.reported = sel_valid & np.isfinite(cov[..., 0, 0])
            cov = np.where(sel.reported[..., None, None], cov, 0.0)
            age = np.zeros(cov.shape[:2])
            if now is not None:
                stamp = cand.stamp[rows, take]
                age = np.where(np.isfinite(stamp), np.maximum(now - stamp, 0.0), 0.0)
            sel.covariance = _aged(cov, sel.reported, age, cfg.neighbour_speed_mps)
            if cand.independent is not None:  # the growth by age is the sender's new motion
                ind = cand.independent[rows, take]
                ind = np.where(sel.reported[..., None, None] & np.isfinite(ind), ind, 0.0)
                sel.independent = _aged(ind, sel.reported, age, cfg.neighbour_speed_mps)
            if cfg.integrity.enabled:
                sel.witness_covariance = _aged(cov, sel.reported, age,
                                               cfg.integrity.neighbour_speed_mps)
        return sel

    def _jumped(self, fix_available, fix_position, fix_covariance, dt, new_regime):
        """The fix against the filter's prediction, before it is fused (rows whose fix is not
        suspect and of the same accuracy regime as their last, REGIME_CHANGE: a receiver that
        has started a new error is not tested against a prediction built on the old one):
        nu = z - x_p, S = P_pp + Sigma_z of the predicted state, jumped where nu^T S^-1 nu >
        chi2_3(1 - alpha). With an estimated fix error this is the test under a fresh error
        (b ~ N(0, Sigma_z), its estimate and correlation not used): the error's correlation
        with the state only makes the innovation smaller, and a jump needs no model of how the
        honest error evolves. Returns (jumped (B,), nu (B, 3), S (B, 3, 3))."""
        model = self.config.motion
        b = fix_available.shape[0]
        jumped, nu, s = np.zeros(b, dtype=bool), np.zeros((b, 3)), np.zeros((b, 3, 3))
        rows = np.flatnonzero(fix_available & self.has_state & ~self.fix_suspect & ~new_regime)
        if rows.size:
            x, p = motion.predict(self.motion6[0][rows], self.motion6[1][rows],
                                  model.default_dt_s if dt is None else dt,
                                  model.accel_sigma_mps2)
            nu[rows] = np.asarray(fix_position, dtype=float)[rows] - x[:, :3]
            s[rows] = p[:, :3, :3] + np.asarray(fix_covariance, dtype=float)[rows]
            nis = np.einsum("bi,bij,bj->b", nu[rows], inverse3(s[rows], 0.0), nu[rows])
            jumped[rows] = nis > self.integrity.bias_limit
        return jumped, nu, s

    def _witness_step_m2(self, dt) -> float:
        """(v dt)^2: a witness's motion over this epoch at IntegrityConfig.neighbour_speed_mps
        (dt the time since the last step, else the motion model's default_dt_s; 0, errors
        constant over the window, for a model without one and no time given)."""
        dt = getattr(self.config.motion, "default_dt_s", 0.0) if dt is None else dt
        return (self.config.integrity.neighbour_speed_mps * dt) ** 2

    def _own_fix_test(self, fix_available, fix_position, fix_covariance, sel: _Selection,
                      dt, new_regime):
        """The integrity tests of every row's fix and the state of its error block in the
        constant-velocity filter. Tests: the window's ranges (fg_refine.integrity) and, with
        that filter, :meth:`_jumped` (the fix against the prediction: it needs no witness).
        Opened when a test first fails: b = 0 with covariance J^-1 + b^ b^T (the test's
        uncertainty and its estimate's size, so that a false alarm moves nothing and a true
        bias is free to take what the fix says; after a jump b^ = nu, J^-1 = S), uncorrelated
        with (p, v); trust forgets what it learnt of the row's neighbours (its flags were
        raised against the lying fix). Closed (b = 0, P_b = 0) once the tests pass and the
        block's own estimate is within the test's limit of 0 (b^T P_bb^-1 b). Returns each
        row's bias walk (m/s^2): the motion model's sigma_a while open, else 0. Without that
        filter (Static, RandomWalk) a suspect fix is dropped instead (:meth:`step`)."""
        # the test hears neighbours that report a covariance and that trust did not flag at
        # the previous epoch (a flagged one may be the liar)
        if sel.reported is None:  # nobody reported a covariance: no witness
            witness = np.zeros(sel.valid.shape, dtype=bool)
            covariance = np.zeros(sel.valid.shape + (3, 3))
        else:
            witness, covariance = sel.reported, sel.witness_covariance
        witness = witness & ~(sel.ids[:, :, None] == self._flagged[:, None, :]).any(axis=2)
        failed, _, bias, bias_cov = self.integrity.check(
            fix_available, np.asarray(fix_position, dtype=float),
            np.asarray(fix_covariance, dtype=float), witness, sel.ids, sel.position, sel.range,
            sel.sigma, covariance, self._witness_step_m2(dt))
        if self.motion6 is not None:
            jumped, nu, s_cov = self._jumped(fix_available, fix_position, fix_covariance, dt,
                                             new_regime)
            by_jump = jumped & ~failed
            bias = np.where(by_jump[:, None], nu, bias)
            bias_cov = np.where(by_jump[:, None, None], s_cov, bias_cov)
            failed = failed | jumped
        opening = np.flatnonzero(failed & ~self.fix_suspect & self.has_state)
        # flags that trust raised against the lying fix before the test caught it are void
        self._forget_rows(opening)
        if self.motion6 is None:
            self.fix_suspect = failed & self.has_state
            return None
        x, p = self.motion6
        x[opening, 6:], p[opening, 6:, :], p[opening, :, 6:] = 0.0, 0.0, 0.0
        spread = np.einsum("bi,bj->bij", bias[opening], bias[opening])
        p[opening, 6:, 6:] = bias_cov[opening] + spread
        if self._fresh is not None:  # the opened block is the node's own, new information
            f = self._fresh
            f[opening, 6:, :], f[opening, :, 6:] = 0.0, 0.0
            f[opening, 6:, 6:] = p[opening, 6:, 6:]
        # close where the test passes and the error block itself no longer tells b from 0
        was_open = self.fix_suspect & ~failed
        b_nis = np.einsum("bi,bij,bj->b", x[:, 6:], inverse3(p[:, 6:, 6:], 1e-12), x[:, 6:])
        closing = np.flatnonzero(was_open & (b_nis < self.integrity.bias_limit))
        self.fix_suspect = (self.fix_suspect | failed) & self.has_state
        if self.fix_correlation is None:  # else b stays the fix's (estimated) error
            x[closing, 6:], p[closing, 6:, :], p[closing, :, 6:] = 0.0, 0.0, 0.0
        self.fix_suspect[closing] = False
        return np.where(self.fix_suspect, self.config.motion.accel_sigma_mps2, 0.0)

    @property
    def splits(self) -> bool:
        """Whether the nodes keep the independent part of their covariance (split intersection
        with the constant-velocity filter), so that :meth:`broadcast` gives it."""
        return self._fresh is not None

    def broadcast(self, dt_s: float | None = None):
        """What each row tells its neighbours after its step: (position (B, 3) m, covariance
        (B, 3, 3) m^2, independent (B, 3, 3) m^2 or None, lead_s). ``predicted``
        (NodeConfig.broadcast): the state carried by the motion model ``dt_s`` seconds
        ahead (the model's default_dt_s when None; the fix error fading by its estimated
        correlation), valid then, lead_s = dt_s; ``refined``: the state as refined, lead_s = 0.
        ``independent`` (split intersection): the part of that covariance from the row's own
        information of this epoch, which no neighbour can hold yet (fg_refine.ci), else None."""
        cfg = self.config
        if cfg.broadcast == "refined":
            independent = None if self._fresh is None else self._fresh[:, :3, :3].copy()
            return self.position.copy(), self.covariance.copy(), independent, 0.0
        dt = cfg.motion.default_dt_s if dt_s is None else float(dt_s)
        b = self.position.shape[0]
        none = np.zeros(b, dtype=bool)
        fe = self._fix_error(none, self._fix_sigma, dt, none, self.fix_correlation)
        x, p = motion.predict(*self.motion6, dt, cfg.motion.accel_sigma_mps2, fix_error=fe)
        independent = None
        if self._fresh is not None:
            _, fresh = motion.predict(self.motion6[0], self._fresh, dt,
                                      cfg.motion.accel_sigma_mps2, fix_error=fe)
            independent = fresh[:, :3, :3].copy()
        return x[:, :3].copy(), p[:, :3, :3].copy(), independent, dt

    def _split_posterior(self, state6, sel: _Selection, weight, split, position, covariance):
        """The filter after a split-intersection refinement, and the fresh part of its
        covariance for the next epoch (fg_refine.motion.split_posterior)."""
        x, p, (dependent, recent) = state6
        omega, sigma_used = split
        p_used = p + dependent * (1.0 / omega - 1.0)[:, None, None]
        noise = noise_information(position, sel.position, np.where(sel.valid, sel.sigma, 1.0),
                                  sigma_used, weight)
        x, p, self._fresh = motion.split_posterior(x, p_used, p - dependent - recent, position,
                                                   covariance, noise)
        self.motion6 = (x, p)

    def _remember_fix(self, fix_available, fix_covariance, fix_cov) -> None:
        """After the prior: each row's last fix variance (of the reported covariance) and
        covariance (``fix_cov``, after the inflation)."""
        trace = np.trace(np.asarray(fix_covariance, dtype=float), axis1=1, axis2=2)
        self._fix_trace = np.where(fix_available, trace, self._fix_trace)
        self._fix_sigma = np.where(fix_available[:, None, None], fix_cov, self._fix_sigma)

    def _forget_rows(self, rows: np.ndarray) -> None:
        """Trust's memory of every neighbour of ``rows`` (flags raised against a lying fix
        are void)."""
        memory = self.tracker.store
        keys = np.unique(np.concatenate([memory.sbar.keys, memory.nbar.keys, memory.mbar.keys]))
        memory.forget(keys[np.isin(keys // self.id_space, rows)])

    def _refine(self, sel: _Selection, weight, has_nb, prior_pos, prior_cov, fix_available,
                fix_position, fix_covariance, prior_independent=None):
        """Step 4: (position, covariance, iterations, converged, cost, used, split) of every
        row; split is (omega (B,), the range sigmas used (B, K)) of split intersection (omega
        1 where nothing was solved), else None. ``prior_independent`` (B, 3, 3): the part of
        each prior covariance no neighbour can hold (fg_refine.motion.split_prior)."""
        b = prior_pos.shape[0]
        position, covariance = np.empty((b, 3)), np.empty((b, 3, 3))
        iterations, converged = np.zeros(b, dtype=np.int64), np.ones(b, dtype=bool)
        cost, used = np.zeros(b), np.zeros(weight.shape, dtype=bool)
        split = None
        if self.config.refine.fusion == "split_intersection":
            split = (np.ones(b), np.ones(weight.shape))
        solve = np.flatnonzero(has_nb)
        if solve.size:
            def part(a):
                return None if a is None else a[solve]
            res = refine_problems(BatchProblems(
                prior_pos[solve], prior_cov[solve], sel.position[solve], sel.range[solve],
                np.where(sel.valid, sel.sigma, 1.0)[solve], weight[solve], part(sel.covariance),
                part(sel.reported), part(prior_independent), part(sel.independent)),
                self.config.refine, self.engine, with_cost=self.with_cost)
            position[solve], covariance[solve] = res.position, res.covariance
            iterations[solve], converged[solve] = res.iterations, res.converged
            cost[solve], used[solve] = res.cost, res.used
            if split is not None:
                split[0][solve], split[1][solve] = res.split.omega, res.split.sigma_used
        lonely = np.flatnonzero(~has_nb)
        if lonely.size:
            if self.config.no_neighbour_rule == "fix_or_previous":
                fa = fix_available[lonely]
                position[lonely] = np.where(fa[:, None], fix_position[lonely],
                                            self.position[lonely])
                covariance[lonely] = np.where(fa[:, None, None], fix_covariance[lonely],
                                              self.covariance[lonely])
            else:
                position[lonely], covariance[lonely] = prior_pos[lonely], prior_cov[lonely]
        return position, covariance, iterations, converged, cost, used, split

    def step(self, fix_available: np.ndarray, fix_position: np.ndarray,
             fix_covariance: np.ndarray, fix_low_confidence: np.ndarray, cand: Candidates,
             now: float | None = None, velocity: np.ndarray | None = None,
             velocity_cov: np.ndarray | None = None) -> SwarmStep:
        """One epoch for every row (the module docstring). Rows without a fix ignore their
        ``fix_*`` entries."""
        cfg = self.config
        fix_available = np.asarray(fix_available, dtype=bool)
        dt = self._clock.tick(now)
        sel = self._select(cand, now)
        new_regime = self._new_regime(fix_available, fix_covariance)
        bias_accel = None
        if self.integrity is not None:
            bias_accel = self._own_fix_test(fix_available, fix_position, fix_covariance, sel, dt,
                                            new_regime)
            if self.motion6 is None:  # no filter to carry the fix's error: drop a suspect fix
                fix_available = fix_available & ~self.fix_suspect
                bias_accel = None
        mode, fix_cov = self._inflated(fix_available, fix_covariance, fix_low_confidence)
        self._observe_fix(self.fix_correlation, fix_available, fix_position, fix_cov,
                          new_regime, dt)
        prior_pos, prior_cov, state6 = self._prior(fix_available, fix_position, fix_cov,
                                                   new_regime, dt, velocity, velocity_cov,
                                                   bias_accel, self.fix_correlation)
        self._remember_fix(fix_available, fix_covariance, fix_cov)
        stateless = np.flatnonzero(~fix_available & ~self.has_state)
        if stateless.size:
            self._multilaterate(stateless, cand, now, prior_pos, prior_cov, mode, state6)
        has_nb = sel.valid.any(axis=1)
        # Trust against the fix as reported (reference "fix": not Algorithm 2's inflation, which
        # is a choice to distrust it in the refinement), else the prior of this epoch.
        believed = fix_available & ~self.fix_suspect & (cfg.trust.reference == "fix")
        ref = np.where(believed[:, None], fix_position, prior_pos)
        ref_cov = np.where(believed[:, None, None], fix_covariance, prior_cov)
        rows = np.arange(has_nb.size)[:, None]
        checked = update(self.tracker.store, rows * self.id_space + sel.ids, sel.valid, ref,
                         ref_cov, sel.position, sel.range, sel.sigma, sel.quality,
                         sel.covariance)
        checked_ids, weight, flagged = sel.ids, checked.weight, checked.flagged
        if cfg.select_unflagged:
            # unflagged first, each group in link order (the column order); keep n
            n = min(cfg.max_neighbours, cand.ids.shape[1])
            again = np.argsort(flagged | ~sel.valid, axis=1, kind="stable")[:, :n]
            sel, weight, flagged = sel.take(again), weight[rows, again], flagged[rows, again]
        shared = None if state6 is None or len(state6) == 2 else state6[2][0]
        position, covariance, iterations, converged, cost, used, split = self._refine(
            sel, weight, has_nb, prior_pos, prior_cov, fix_available, fix_position,
            fix_covariance, None if shared is None else (state6[1] - shared)[:, :3, :3])
        self.position, self.covariance = position, covariance
        self._flagged = np.where(checked.flagged, checked_ids, -1)
        self.has_state = np.ones(has_nb.size, dtype=bool)
        if shared is not None:
            self._split_posterior(state6, sel, np.where(used, weight, 0.0), split, position,
                                  covariance)
        elif state6 is not None:
            self.motion6 = motion.condition_on_position(*state6, position, covariance)
        return SwarmStep(position.copy(), covariance.copy(), mode, prior_pos, prior_cov,
                         sel.ids, weight, flagged, used, used.sum(axis=1), iterations,
                         converged, cost, checked_ids, checked.flagged,
                         self.fix_suspect.copy())


@dataclass(frozen=True)
class NodeStep:
    """The outcome of one :meth:`UavNode.step`.

    state : the refined state of this epoch.
    weights : omega_ij of each selected neighbour (0 for flagged ones).
    flagged : F_i(t), the checked neighbours flagged this epoch.
    prior : the prior that entered Algorithm 1 (after Algorithm 2's inflation and fusion).
    mode : one of MODES.
    selected : ids of the neighbours kept by selection, best link first.
    checked : ids of the neighbours trust checked this epoch (``selected``, or with
        ``select_unflagged`` every fresh message); ``flagged`` is a subset of these.
    own_fix_suspect : the fix failed the integrity test (fg_refine.integrity) and entered
        corrected by the bias the ranges show (``prior`` is built on the corrected fix).
    """

    state: RefinedState
    weights: dict[NeighbourId, float]
    flagged: frozenset[NeighbourId]
    prior: Prior
    mode: str
    selected: tuple[NeighbourId, ...]
    checked: tuple[NeighbourId, ...] = ()
    own_fix_suspect: bool = False


def _frozen(a: np.ndarray) -> np.ndarray:
    out = a.copy()
    out.flags.writeable = False
    return out


def _as_state(value: Prior | RefinedState | None):
    if value is None:
        return np.full((1, 3), np.nan), np.full((1, 3, 3), np.nan)
    if isinstance(value, Prior | RefinedState):
        return value.position[None], value.covariance[None]
    raise FgRefineError(f"initial must be a Prior, a RefinedState or None, got {value!r}")


def _fix_arrays(fix: Prior | None):
    if fix is None:
        return np.zeros(1, dtype=bool), np.zeros((1, 3)), np.eye(3)[None], np.zeros(1, bool)
    if not isinstance(fix, Prior):
        raise FgRefineError(f"fix must be a Prior or None, got {fix!r}")
    return (np.ones(1, dtype=bool), fix.position[None], fix.covariance[None],
            np.array([fix.low_confidence]))


def _velocity_arrays(velocity: Velocity | None):
    if velocity is None:
        return None, None
    if not isinstance(velocity, Velocity):
        raise FgRefineError(f"velocity must be a Velocity or None, got {velocity!r}")
    return velocity.velocity[None], velocity.covariance[None]


class UavNode:
    """One UAV's refiner across epochs: :class:`SwarmNodes` for one row, on the GTSAM engine
    unless told otherwise.

    Parameters
    ----------
    config : :class:`NodeConfig`; None takes the default, ``NodeConfig.paper()`` the published one.
    initial : the state before the first epoch (stands in for a missing first fix).
    engine : ``gtsam`` (the per-UAV factor graph), ``compiled`` (fg_refine.compiled: 5-7x
        faster a solve) or ``batch`` (the numpy engine).
    """

    def __init__(self, config: NodeConfig | None = None,
                 initial: Prior | RefinedState | None = None, engine: str = "gtsam") -> None:
        config = NodeConfig() if config is None else config
        if not isinstance(config, NodeConfig):
            raise FgRefineError(f"config must be a NodeConfig or None, got {config!r}")
        self.trust = TrustTracker(config.trust)
        self._core = SwarmNodes(config, *_as_state(initial), id_space=2**40, engine=engine,
                                with_cost=True, tracker=self.trust)

    @property
    def config(self) -> NodeConfig:
        return self._core.config

    @property
    def state(self) -> RefinedState | None:
        """The last refined state (or the initial one before the first step)."""
        if not self._core.has_state[0]:
            return None
        return RefinedState(_frozen(self._core.position[0]), _frozen(self._core.covariance[0]))

    @property
    def velocity(self) -> Velocity | None:
        """The estimated velocity (m/s) and its covariance (ConstantVelocity only; None with
        another model)."""
        if self._core.motion6 is None or not self._core.has_state[0]:
            return None
        x, p6 = self._core.motion6
        return Velocity(x[0, 3:6], p6[0, 3:6, 3:6])

    def bootstrap_prior(self, fix: Prior | None, dt_s: float | None = None,
                        velocity: Velocity | None = None) -> tuple[Prior, str]:
        """Algorithm 2: the prior for this epoch and the mode that produced it, without changing
        the node. ``dt_s``: seconds since the previous state (None: the motion model's
        default); ``velocity``: the UAV's own measured velocity (see fg_refine.motion)."""
        arrays = _fix_arrays(fix)
        if fix is None and self.state is None:
            raise FgRefineError(
                "fix is None and the node has no previous state; pass a fix, or give the "
                "node an initial state (UavNode(config, initial=Prior(...)))")
        pos, cov, mode, _ = self._core.bootstrap(*arrays, dt_s, *_velocity_arrays(velocity))
        name = MODES[int(mode[0])]
        return Prior(pos[0], cov[0], name == "low_confidence"), name

    def _candidates(self, items) -> tuple[Candidates, list]:
        """The neighbours as one row of candidates, in their natural id order (and that
        order)."""
        items = [items[c] for c in np.argsort(natural_rank([nb.id for nb in items]))]
        k = len(items)
        reported = any(nb.covariance is not None for nb in items)
        cov = np.full((1, k, 3, 3), np.nan) if reported else None
        for c, nb in enumerate(items):
            if nb.covariance is not None:
                cov[0, c] = nb.covariance
        return Candidates(
            np.array([[self.trust.key(nb.id) for nb in items]], dtype=np.int64).reshape(1, k),
            np.array([nb.position for nb in items]).reshape(1, k, 3),
            np.array([[nb.range for nb in items]]).reshape(1, k),
            np.array([[nb.range_sigma for nb in items]]).reshape(1, k),
            np.array([[nb.weight for nb in items]]).reshape(1, k),
            np.array([[np.nan if nb.stamp is None else nb.stamp for nb in items]]).reshape(1, k),
            cov, np.arange(k, dtype=np.int64)[None]), items

    def step(self, fix: Prior | None, neighbours: Iterable, now: float | None = None,
             velocity: Velocity | None = None) -> NodeStep:
        """Refine this epoch (see the module docstring) and remember the result.

        fix : this epoch's local fix, or None when it is missing. neighbours : the messages
        heard, each a Neighbour whose ``weight`` is its link quality. now : the current time in
        seconds, against which message stamps are aged (None skips the age check). velocity :
        the UAV's own measured velocity since the previous step, or None.
        """
        arrays = _fix_arrays(fix)
        cand, items = self._candidates(check_neighbours(neighbours))
        out = self._core.step(*arrays, cand, now, *_velocity_arrays(velocity))
        by_key = {self.trust.key(nb.id): nb.id for nb in items}
        selected = tuple(by_key[int(k)] for k in out.selected[0] if k >= 0)
        weights = {by_key[int(k)]: float(w) for k, w in zip(out.selected[0], out.weight[0],
                                                           strict=True) if k >= 0}
        used = tuple(by_key[int(k)] for k, u in zip(out.selected[0], out.used[0], strict=True)
                     if u)
        state = RefinedState(_frozen(out.position[0]), _frozen(out.covariance[0]),
                             int(out.iterations[0]),
                             bool(out.converged[0]), used, float(out.cost[0]))
        mode = MODES[int(out.mode[0])]
        prior = Prior(out.prior_position[0], out.prior_covariance[0],
                      mode in ("low_confidence", "multilateration"))
        flagged = frozenset(by_key[int(k)] for k, f in zip(out.checked[0],
                                                          out.checked_flagged[0], strict=True)
                            if f)
        checked = tuple(by_key[int(k)] for k in out.checked[0] if k >= 0)
        return NodeStep(state, weights, flagged, prior, mode, selected, checked,
                        bool(out.own_fix_suspect[0]))
