"""The stateful per-UAV refiner: Algorithm 2 around trust (Algorithm 3) and refinement
(Algorithm 1), with neighbour selection. It remembers what must persist between epochs: the last
refined state and the trust memory.

One epoch, ``UavNode.step(fix, neighbours, now)``:

1. Prior (Algorithm 2). Loss (no fix): p~ = p^(t-1), Sigma~ = gamma_loss Sigma^(t-1).
   No fix and no state at all: closed-form multilateration (fg_refine.multilat) from four or
   more well-spread neighbours, its covariance times MULTILATERATION_INFLATION.
   Low confidence (``fix.low_confidence`` or tr(Sigma~) > Sigma_max): Sigma~ <- gamma_boot Sigma~.
   Otherwise the fix as it is. With ``fuse_previous`` the fix is fused with the previous state
   carried to now (a random walk, or with ``motion_model = "constant_velocity"`` the node's
   own position-and-velocity filter, fg_refine.motion).
2. Selection: drop messages older than Delta_max, links below the minimum quality, keep the top n
   by quality (each neighbour's ``weight`` is its link quality q_ij here).
3. Trust (Algorithm 3) against p_ref = the fix if there is one, else the prior of step 1
   (p^(t-1) under the published rules): omega_ij, F_i(t).
   With ``select_unflagged``, steps 2 and 3 swap: trust checks every fresh message, then the top
   n go to unflagged neighbours first.
4. Refinement (Algorithm 1) with the prior of step 1 and the weights of step 3. With
   ``outage_window`` and no fix, the outage smoother (fg_refine.outage) instead: the last epochs
   of the outage solved again as one trajectory with this epoch's ranges added.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from . import _validation as v
from . import motion
from .config import NodeConfig
from .errors import FgRefineError
from .links import select_neighbours
from .multilat import multilaterate
from .outage import OutageEpoch, smooth
from .refine import check_neighbours, inflate_neighbours, refine_uav
from .trust import TrustTracker
from .types import NeighbourId, Prior, RefinedState, Velocity

__all__ = ["UavNode", "NodeStep", "MODES", "fuse_with_prediction"]

#: How the prior of an epoch was made: the fix as given, an inflated low-confidence fix, the
#: previous refined state standing in for a missing fix, or (no fix and no state at all) a
#: closed-form multilateration from four or more well-spread neighbours.
MODES = ("fix", "low_confidence", "loss", "multilateration")

#: A multilaterated start rests on the very ranges the graph then uses, so its covariance (the
#: range information at the solution) is inflated by this before it becomes the prior: it is
#: mostly a starting point (the published gamma_boot).
MULTILATERATION_INFLATION = 50.0


@dataclass(frozen=True)
class NodeStep:
    """The outcome of one :meth:`UavNode.step`.

    state : the refined state of this epoch.
    weights : omega_ij of each selected neighbour (0 for flagged ones).
    flagged : F_i(t), the selected neighbours flagged this epoch.
    prior : the prior that entered Algorithm 1 (after Algorithm 2's inflation).
    mode : one of MODES.
    selected : ids of the neighbours kept by selection, best link first.
    checked : ids of the neighbours trust checked this epoch (``selected``, or with
        ``select_unflagged`` every fresh message); ``flagged`` is a subset of these.
    """

    state: RefinedState
    weights: Mapping[NeighbourId, float]
    flagged: frozenset[NeighbourId]
    prior: Prior
    mode: str
    selected: tuple[NeighbourId, ...]
    checked: tuple[NeighbourId, ...] = ()


def fuse_with_prediction(pred_position, pred_covariance, fix_position, fix_covariance):
    """Kalman update of a prediction (P, from :meth:`UavNode.predict`) by a fix
    (``NodeConfig.fuse_previous``).

    K = P (P + R)^-1 with R the fix covariance; mean = pred + K (fix - pred); covariance
    (I - K) P, symmetrised. Works on (3,) / (3, 3) or on batches (B, 3) / (B, 3, 3).
    """
    pred_position = np.asarray(pred_position, dtype=float)
    pred = np.asarray(pred_covariance, dtype=float)
    s = pred + np.asarray(fix_covariance, dtype=float)
    # K = P S^-1, and S, P symmetric: K^T = S^-1 P
    gain = np.swapaxes(np.linalg.solve(s, pred), -1, -2)
    innov = np.asarray(fix_position, dtype=float) - pred_position
    mean = pred_position + np.einsum("...ij,...j->...i", gain, innov)
    cov = pred - gain @ pred
    return mean, 0.5 * (cov + np.swapaxes(cov, -1, -2))


def _as_state(name: str, value: Prior | RefinedState | None) -> RefinedState | None:
    if value is None or isinstance(value, RefinedState):
        return value
    if isinstance(value, Prior):
        return RefinedState(value.position, value.covariance)
    raise FgRefineError(f"{name} must be a Prior, a RefinedState or None, got {value!r}")


class UavNode:
    """One UAV's refiner across epochs.

    Parameters
    ----------
    config : :class:`NodeConfig`; None takes the default, ``NodeConfig.paper()`` the published one.
    initial : the state before the first epoch (stands in for a missing first fix).
    """

    def __init__(
        self, config: NodeConfig | None = None, initial: Prior | RefinedState | None = None
    ) -> None:
        if config is None:
            config = NodeConfig()
        elif not isinstance(config, NodeConfig):
            raise FgRefineError(f"config must be a NodeConfig or None, got {config!r}")
        self.config = config
        self.trust = TrustTracker(config.trust)
        self._state = _as_state("initial", initial)
        self._last_now: float | None = None
        # (p, v) and its 6 x 6 covariance for motion_model = "constant_velocity"
        self._motion: tuple[np.ndarray, np.ndarray] | None = None
        # outage_window: (state before the epoch, OutageEpoch) of the current outage's epochs
        self._outage: deque = deque(maxlen=max(config.outage_window, 1))

    @property
    def velocity(self) -> Velocity | None:
        """The estimated velocity (m/s) and its covariance (``constant_velocity`` only; None
        before the first step or with the random walk)."""
        if self._motion is None:
            return None
        x, p6 = self._motion
        return Velocity(x[3:], p6[3:, 3:])

    def _carried_motion(self, dt_s: float | None, velocity: Velocity | None):
        """``constant_velocity``: (p, v) predicted to now, updated by a measured velocity."""
        cfg = self.config
        state6 = self._motion
        if state6 is None:  # the first step from the initial state
            state6 = motion.initial_motion(self._state.position, self._state.covariance,
                                           cfg.speed_sigma_mps)
        dt = cfg.default_dt_s if dt_s is None else dt_s
        x, p6 = motion.predict(*state6, dt, cfg.accel_sigma_mps2)
        if velocity is not None:
            x, p6 = motion.update(x, p6, velocity.velocity, velocity.covariance, "velocity")
        return x, p6

    @property
    def state(self) -> RefinedState | None:
        """The last refined state (or the initial one before the first step)."""
        return self._state

    def predict(self, dt_s: float | None, speed_mps: float,
                velocity: Velocity | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The previous state carried to now: without a velocity, a random walk,
        (p^, Sigma^ + (speed_mps dt)^2 I); with one, (p^ + v dt, Sigma^ + dt^2 Sigma_v)."""
        cfg = self.config
        dt = cfg.default_dt_s if dt_s is None else dt_s
        prev = self._state
        if velocity is not None:
            return prev.position + velocity.velocity * dt, \
                prev.covariance + dt * dt * velocity.covariance
        reach = speed_mps * dt
        return prev.position, prev.covariance + reach * reach * np.eye(3)

    def bootstrap_prior(self, fix: Prior | None, dt_s: float | None = None,
                        velocity: Velocity | None = None) -> tuple[Prior, str]:
        """Algorithm 2, lines 1-5: the prior for this epoch and the mode that produced it.

        ``dt_s``: seconds since the previous state (for ``loss_prior = "motion"`` and
        ``fuse_previous``; None takes ``default_dt_s``). ``velocity``: the UAV's own measured
        velocity, which replaces the random walk of those two predictions (see :meth:`predict`),
        or with ``constant_velocity`` updates the estimated one; the published rules (``scale``
        loss, no fusion) do not use it. The node's state is not changed.
        """
        prior, mode, _ = self._prior(fix, dt_s, velocity)
        return prior, mode

    def _prior(self, fix, dt_s, velocity):
        """(prior, mode, the (p, v) state behind the prior or None): see bootstrap_prior."""
        cfg = self.config
        if velocity is not None and not isinstance(velocity, Velocity):
            raise FgRefineError(f"velocity must be a Velocity or None, got {velocity!r}")
        constant_velocity = cfg.motion_model == "constant_velocity"
        if fix is None:
            if self._state is None:
                raise FgRefineError(
                    "fix is None and the node has no previous state; pass a fix, or give the "
                    "node an initial state (UavNode(config, initial=Prior(...)))"
                )
            prev = self._state
            if constant_velocity:
                x, p6 = self._carried_motion(dt_s, velocity)
                return Prior(x[:3], p6[:3, :3]), "loss", (x, p6)
            if cfg.loss_prior == "motion":
                return Prior(*self.predict(dt_s, cfg.loss_speed_mps, velocity)), "loss", None
            return Prior(prev.position, cfg.gamma_loss * prev.covariance), "loss", None
        if not isinstance(fix, Prior):
            raise FgRefineError(f"fix must be a Prior or None, got {fix!r}")
        if fix.low_confidence or float(np.trace(fix.covariance)) > cfg.sigma_max_m2:
            prior, mode = Prior(fix.position, cfg.gamma_boot * fix.covariance, True), \
                "low_confidence"
        else:
            prior, mode = fix, "fix"
        if constant_velocity:
            if self._state is None:
                state6 = motion.initial_motion(prior.position, prior.covariance,
                                               cfg.speed_sigma_mps)
            else:
                state6 = motion.update(*self._carried_motion(dt_s, velocity), prior.position,
                                       prior.covariance, "position")
            x, p6 = state6
            return Prior(x[:3], p6[:3, :3], prior.low_confidence), mode, state6
        if cfg.fuse_previous and self._state is not None:
            pred_pos, pred_cov = self.predict(dt_s, cfg.process_speed_mps, velocity)
            pos, cov = fuse_with_prediction(pred_pos, pred_cov, prior.position,
                                            prior.covariance)
            prior = Prior(pos, cov, prior.low_confidence)
        return prior, mode, None

    def step(self, fix: Prior | None, neighbours: Iterable, now: float | None = None,
             velocity: Velocity | None = None) -> NodeStep:
        """Refine this epoch (see the module docstring) and remember the result.

        Parameters
        ----------
        fix : this epoch's local fix, or None when it is missing.
        neighbours : the messages heard, each a Neighbour whose ``weight`` is its link quality.
        now : the current time in seconds, against which message stamps are aged; None skips
            the age check.
        velocity : the UAV's own measured velocity since the previous step, or None (see
            :meth:`bootstrap_prior`).
        """
        cfg = self.config
        items = check_neighbours(neighbours)
        if now is not None:
            now = v.real("now", now)
        dt = now - self._last_now if (now is not None and self._last_now is not None) else None
        if now is not None:
            self._last_now = now
        if fix is None and self._state is None:
            # No fix and no history: bootstrap from the neighbours' ranges alone, if they
            # surround the UAV well enough; the estimate rests on the same ranges the graph
            # uses next, so it enters as a prior inflated by MULTILATERATION_INFLATION (mostly a
            # start point).
            fresh = select_neighbours(items, max(len(items), 1), cfg.min_quality, now=now,
                                      max_age_s=cfg.max_age_s)
            found = multilaterate(fresh)
            if found is None:
                raise FgRefineError(
                    "fix is None, the node has no previous state, and fewer than four "
                    "well-spread neighbours can place it; pass a fix, or give the node an "
                    "initial state (UavNode(config, initial=Prior(...)))")
            cov = MULTILATERATION_INFLATION * found[1]
            self._state = RefinedState(found[0], cov)
            prior, mode = Prior(found[0], cov, True), "multilateration"
            state6 = (motion.initial_motion(prior.position, prior.covariance,
                                            cfg.speed_sigma_mps)
                      if cfg.motion_model == "constant_velocity" else None)
        else:
            prior, mode, state6 = self._prior(fix, dt, velocity)
        smoothing = cfg.outage_window > 0 and mode == "loss"
        if not smoothing:
            self._outage.clear()
        budget = max(len(items), 1) if cfg.select_unflagged else cfg.max_neighbours
        selected = select_neighbours(
            items, budget, cfg.min_quality, now=now, max_age_s=cfg.max_age_s
        )
        kappa = cfg.neighbour_covariance_scale
        if kappa != 1.0:
            # a report's error is correlated with the ones heard before (see NodeConfig)
            selected = [nb.with_covariance(kappa * nb.covariance)
                        if nb.covariance is not None else nb for nb in selected]
        if cfg.neighbour_speed_mps > 0.0 and now is not None:
            # a report is as old as its stamp: grow its covariance by the motion since
            speed = cfg.neighbour_speed_mps
            selected = [nb.with_covariance(nb.covariance + (speed * max(now - nb.stamp, 0.0))
                                           ** 2 * np.eye(3))
                        if nb.covariance is not None and nb.stamp is not None else nb
                        for nb in selected]
        if not selected and smoothing:
            state = self._smooth(prior, (), dt, velocity)
            self._remember(state, state6)
            return NodeStep(state, {}, frozenset(), prior, mode, (), ())
        if not selected:
            if cfg.no_neighbour_rule == "fix_or_previous":
                kept = fix if fix is not None else self._state
                state = RefinedState(kept.position, kept.covariance)
            else:
                state = RefinedState(prior.position, prior.covariance)
            self._remember(state, state6)
            return NodeStep(state, {}, frozenset(), prior, mode, (), ())
        # The reference and its uncertainty: the fix as reported (not Algorithm 2's inflation,
        # which is a choice to distrust it in the refinement), else the prior of this epoch.
        # With trust_reference = "prior", the prior of this epoch (fused, with fuse_previous).
        if cfg.trust_reference == "prior" or fix is None:
            reference, reference_cov = prior.position, prior.covariance
        else:
            reference, reference_cov = fix.position, fix.covariance
        update = self.trust.update(reference, selected, reference_cov)
        checked = tuple(nb.id for nb in selected)
        if cfg.select_unflagged:
            # stable sort: unflagged first, each group still best link first
            selected = sorted(selected, key=lambda nb: nb.id in update.flagged)
            selected = selected[:cfg.max_neighbours]
        weights = {nb.id: update.weights[nb.id] for nb in selected}
        weighted = [nb.with_weight(weights[nb.id]) for nb in selected]
        if smoothing:
            state = self._smooth(prior, weighted, dt, velocity)
        else:
            state = refine_uav(prior, weighted, cfg.refine)
        self._remember(state, state6)
        return NodeStep(state, weights, update.flagged, prior, mode,
                        tuple(nb.id for nb in selected), checked)

    def _smooth(self, prior: Prior, weighted, dt_s, velocity) -> RefinedState:
        """``outage_window``: this epoch joins the outage window and the window is solved
        (fg_refine.outage). The ranges enter as refine_uav would use them this epoch (inflated
        on the line of sight from this epoch's prior)."""
        cfg = self.config
        dt = cfg.default_dt_s if dt_s is None else dt_s
        if velocity is not None:
            inc, inc_cov = velocity.velocity * dt, dt * dt * velocity.covariance
        else:
            inc, inc_cov = np.zeros(3), (cfg.outage_speed_mps * dt) ** 2 * np.eye(3)
        active = [nb for nb in weighted if nb.weight > 0.0]
        if cfg.refine.neighbour_uncertainty == "inflate":
            active = inflate_neighbours(prior.position, active, cfg.refine.unreported_variance_m2)
        self._outage.append((self._state, OutageEpoch(inc, inc_cov, tuple(active))))
        window = list(self._outage)
        start = [before.position for before, _ in window] + [prior.position]
        return smooth(window[0][0], [ep for _, ep in window], start, cfg.refine)

    def _remember(self, state: RefinedState, state6) -> None:
        """Keep the refined state; with ``constant_velocity`` carry its news to the velocity."""
        self._state = state
        if state6 is not None:
            self._motion = motion.condition_on_position(*state6, state.position,
                                                        state.covariance)
