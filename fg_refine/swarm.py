"""Many UAV nodes stepped together with array operations: ``UavNode``'s epoch (Algorithm 2,
selection, Algorithm 3, Algorithm 1) for B UAVs at once, solved by the batched solver.

The semantics are those of :class:`fg_refine.UavNode` (tests hold the two to 1e-8); only the
representation differs. Neighbours arrive as padded candidate arrays, one row per UAV, with
integer ids (-1 pads). Trust memory is kept per (row, neighbour id) pair in a sorted sparse
store, so memory grows with the pairs that were ever checked, not with B^2.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from . import motion
from .batch import BatchProblems, solve_batch
from .config import NodeConfig
from .errors import FgRefineError
from .node import fuse_with_prediction
from .outage import smooth_batch
from .trust import mean_flags, signed_residual

__all__ = ["Candidates", "SwarmStep", "SwarmNodes", "MODE_CODES"]

#: Integer codes of ``fg_refine.MODES`` used in array outputs.
MODE_CODES = {"fix": 0, "low_confidence": 1, "loss": 2}


@dataclass
class Candidates:
    """The messages heard by each of B UAVs, padded to C columns.

    ids (B, C) int64, -1 for padding; position (B, C, 3) m; range (B, C) m; sigma (B, C) m;
    quality (B, C) in [0, 1] (q_ij); stamp (B, C) s, NaN where unknown; covariance (B, C, 3, 3)
    m^2, the reported covariances, NaN where none was reported (None: nobody reported one).
    """

    ids: np.ndarray
    position: np.ndarray
    range: np.ndarray
    sigma: np.ndarray
    quality: np.ndarray
    stamp: np.ndarray
    covariance: np.ndarray | None = None


@dataclass
class SwarmStep:
    """One epoch of B nodes. position (B, 3), covariance (B, 3, 3), mode (B,) codes of
    MODE_CODES; selected (B, n) ids best link first (-1 pads), weight (B, n) omega, flagged
    (B, n); n_used (B,) neighbours in the graph; iterations (B,), converged (B,); checked (B, K)
    the ids trust checked (``selected``, or every fresh candidate with ``select_unflagged``) and
    checked_flagged (B, K) which of them are flagged."""

    position: np.ndarray
    covariance: np.ndarray
    mode: np.ndarray
    selected: np.ndarray
    weight: np.ndarray
    flagged: np.ndarray
    n_used: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    checked: np.ndarray
    checked_flagged: np.ndarray


class _PairStore:
    """Sparse map int64 key -> float, sorted keys, vectorised get and set."""

    def __init__(self, default: float) -> None:
        self.default = default
        self.keys = np.empty(0, dtype=np.int64)
        self.vals = np.empty(0, dtype=float)

    def get(self, keys: np.ndarray) -> np.ndarray:
        if self.keys.size == 0:
            return np.full(keys.shape, self.default)
        pos = np.minimum(np.searchsorted(self.keys, keys), self.keys.size - 1)
        found = self.keys[pos] == keys
        return np.where(found, self.vals[pos], self.default)

    def set(self, keys: np.ndarray, vals: np.ndarray) -> None:
        if self.keys.size:
            pos = np.minimum(np.searchsorted(self.keys, keys), self.keys.size - 1)
            found = self.keys[pos] == keys
            self.vals[pos[found]] = vals[found]
            keys, vals = keys[~found], vals[~found]
        if keys.size:
            all_keys = np.concatenate([self.keys, keys])
            all_vals = np.concatenate([self.vals, vals])
            order = np.argsort(all_keys, kind="stable")
            self.keys, self.vals = all_keys[order], all_vals[order]

    def __len__(self) -> int:
        return int(self.keys.size)


def _los_variance(origin: np.ndarray, position: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """u^T Sigma u per (row, column), u from ``position`` (B, K, 3) to ``origin`` (B, 3);
    trace / 3 where they coincide (as refine.line_of_sight_variance)."""
    d = origin[:, None, :] - position
    n = np.sqrt(np.einsum("bkd,bkd->bk", d, d))
    u = d / np.where(n > 0.0, n, 1.0)[..., None]
    proj = np.einsum("bki,bkij,bkj->bk", u, cov, u)
    return np.where(n > 0.0, proj, np.trace(cov, axis1=-2, axis2=-1) / 3.0)


class SwarmNodes:
    """B per-UAV nodes with one configuration, stepped together.

    Parameters
    ----------
    config : NodeConfig shared by all nodes.
    initial_position (B, 3), initial_covariance (B, 3, 3) : the states before the first epoch.
    id_space : neighbour ids are integers in [0, id_space); trust keys are row * id_space + id.
    """

    def __init__(self, config: NodeConfig, initial_position: np.ndarray,
                 initial_covariance: np.ndarray, id_space: int) -> None:
        if not isinstance(config, NodeConfig):
            raise FgRefineError(f"config must be a NodeConfig, got {config!r}")
        self.config = config
        self.position = np.array(initial_position, dtype=float)
        self.covariance = np.array(initial_covariance, dtype=float)
        b = self.position.shape[0]
        if self.position.shape != (b, 3) or self.covariance.shape != (b, 3, 3):
            raise FgRefineError("initial_position must be (B, 3) and initial_covariance "
                                f"(B, 3, 3), got {self.position.shape} and "
                                f"{self.covariance.shape}")
        self.id_space = int(id_space)
        self.trust = _PairStore(config.trust.initial)
        self.nis = _PairStore(1.0)
        self.mean = _PairStore(0.0)
        self._last_now: float | None = None
        # (p, v) per row and its 6 x 6 covariance, for motion_model = "constant_velocity"
        self.motion = (motion.initial_motion(self.position, self.covariance,
                                             config.speed_sigma_mps)
                       if config.motion_model == "constant_velocity" else None)
        # outage_window: consecutive epochs without a fix per row, and per epoch (the last
        # outage_window of them) every row's state before it, motion into it and ranges used
        self.outage_length = np.zeros(b, dtype=np.int64)
        self._records: deque = deque(maxlen=max(config.outage_window, 1))

    def _predict(self, dt_s, speed_mps, velocity, velocity_cov):
        """UavNode.predict for all rows: a random walk, or v dt with dt^2 Sigma_v."""
        dt = self.config.default_dt_s if dt_s is None else dt_s
        if velocity is not None:
            return self.position + velocity * dt, self.covariance + dt * dt * velocity_cov
        reach = speed_mps * dt
        return self.position, self.covariance + reach * reach * np.eye(3)

    def bootstrap(self, fix_available, fix_position, fix_covariance, fix_low_confidence,
                  dt_s: float | None = None, velocity=None, velocity_cov=None):
        """Algorithm 2 for all rows: prior mean (B, 3), covariance (B, 3, 3), mode codes (B,).
        ``velocity`` (B, 3) m/s and ``velocity_cov`` (B, 3, 3): each row's measured velocity
        (see UavNode.bootstrap_prior), or None."""
        pos, cov, mode, _ = self._bootstrap(fix_available, fix_position, fix_covariance,
                                            fix_low_confidence, dt_s, velocity, velocity_cov)
        return pos, cov, mode

    def _bootstrap(self, fix_available, fix_position, fix_covariance, fix_low_confidence,
                   dt_s, velocity, velocity_cov):
        """bootstrap, and with ``constant_velocity`` the (p, v) state behind each prior."""
        cfg = self.config
        trace = np.trace(fix_covariance, axis1=1, axis2=2)
        low = fix_available & (fix_low_confidence | (trace > cfg.sigma_max_m2))
        loss = ~fix_available
        mode = np.where(loss, MODE_CODES["loss"], np.where(low, MODE_CODES["low_confidence"],
                                                           MODE_CODES["fix"]))
        if self.motion is not None:
            dt = cfg.default_dt_s if dt_s is None else dt_s
            x, p6 = motion.predict(*self.motion, dt, cfg.accel_sigma_mps2)
            if velocity is not None:
                x, p6 = motion.update(x, p6, velocity, velocity_cov, "velocity")
            rows = np.flatnonzero(fix_available)
            if rows.size:
                fix_cov = fix_covariance[rows] * np.where(low[rows], cfg.gamma_boot,
                                                          1.0)[:, None, None]
                x, p6 = x.copy(), p6.copy()
                x[rows], p6[rows] = motion.update(x[rows], p6[rows], fix_position[rows],
                                                  fix_cov, "position")
            return x[:, :3].copy(), p6[:, :3, :3].copy(), mode, (x, p6)
        pos = np.where(loss[:, None], self.position, fix_position)
        if cfg.loss_prior == "motion":
            lost_pos, lost = self._predict(dt_s, cfg.loss_speed_mps, velocity, velocity_cov)
            pos = np.where(loss[:, None], lost_pos, fix_position)
            cov = np.where(loss[:, None, None], lost,
                           fix_covariance * np.where(low, cfg.gamma_boot, 1.0)[:, None, None])
            if cfg.fuse_previous:
                pos, cov = self._fuse(fix_available, pos, cov, dt_s, velocity, velocity_cov)
            return pos, cov, mode, None
        scale = np.where(loss, cfg.gamma_loss, np.where(low, cfg.gamma_boot, 1.0))
        base = np.where(loss[:, None, None], self.covariance, fix_covariance)
        cov = base * scale[:, None, None]
        if cfg.fuse_previous:
            pos, cov = self._fuse(fix_available, pos, cov, dt_s, velocity, velocity_cov)
        return pos, cov, mode, None

    def _fuse(self, fix_available, pos, cov, dt_s, velocity=None, velocity_cov=None):
        """``fuse_previous``: rows with a fix fuse it with the previous state's prediction."""
        rows = np.flatnonzero(fix_available)
        if rows.size:
            pred_pos, pred_cov = self._predict(dt_s, self.config.process_speed_mps, velocity,
                                               velocity_cov)
            pos, cov = pos.copy(), cov.copy()
            pos[rows], cov[rows] = fuse_with_prediction(pred_pos[rows], pred_cov[rows],
                                                        pos[rows], cov[rows])
        return pos, cov

    def step(self, fix_available: np.ndarray, fix_position: np.ndarray,
             fix_covariance: np.ndarray, fix_low_confidence: np.ndarray, cand: Candidates,
             now: float | None = None, velocity: np.ndarray | None = None,
             velocity_cov: np.ndarray | None = None) -> SwarmStep:
        """One epoch for every row; see ``UavNode.step``. Rows without a fix ignore their
        ``fix_*`` entries."""
        cfg = self.config
        b = self.position.shape[0]
        fix_available = np.asarray(fix_available, dtype=bool)
        dt = now - self._last_now if (now is not None and self._last_now is not None) else None
        if now is not None:
            self._last_now = now
        prior_pos, prior_cov, mode, state6 = self._bootstrap(
            fix_available, fix_position, fix_covariance,
            np.asarray(fix_low_confidence, dtype=bool), dt, velocity, velocity_cov)

        # Selection: fresh, good enough, the best n by quality (ties by id).
        valid = cand.ids >= 0
        if now is not None:
            stale = np.isfinite(cand.stamp) & (now - cand.stamp > cfg.max_age_s)
            valid &= ~stale
        valid &= cand.quality >= cfg.min_quality
        neg_q = np.where(valid, -cand.quality, np.inf)
        order = np.lexsort((np.where(valid, cand.ids, np.iinfo(np.int64).max), neg_q), axis=-1)
        n = min(cfg.max_neighbours, cand.ids.shape[1])
        # with select_unflagged trust checks every column, then the top n are taken below
        take = order if cfg.select_unflagged else order[:, :n]
        rows = np.arange(b)[:, None]
        sel_valid = valid[rows, take]
        sel_ids = np.where(sel_valid, cand.ids[rows, take], -1)
        sel_pos = cand.position[rows, take]
        sel_range = cand.range[rows, take]
        sel_sigma = cand.sigma[rows, take]
        sel_q = cand.quality[rows, take]
        has_nb = sel_valid.any(axis=1)
        if cand.covariance is not None:
            sel_cov = cand.covariance[rows, take]
            has_cov = sel_valid & np.isfinite(sel_cov[..., 0, 0])
            sel_cov = np.where(has_cov[..., None, None], sel_cov, 0.0)
            if cfg.neighbour_covariance_scale != 1.0:
                sel_cov = cfg.neighbour_covariance_scale * sel_cov
            if cfg.neighbour_speed_mps > 0.0 and now is not None:
                age = np.where(np.isfinite(cand.stamp[rows, take]),
                               np.maximum(now - cand.stamp[rows, take], 0.0), 0.0)
                grow = np.where(has_cov, (cfg.neighbour_speed_mps * age) ** 2, 0.0)
                sel_cov = sel_cov + grow[..., None, None] * np.eye(3)
        else:
            sel_cov = None

        # Trust (Algorithm 3) against the fix, else the prior (the previous refined position
        # under the published rules).
        by_prior = cfg.trust_reference == "prior"
        ref = prior_pos if by_prior else np.where(fix_available[:, None], fix_position,
                                                  prior_pos)
        diff = ref[:, None, :] - sel_pos
        dist = np.sqrt(np.einsum("bkd,bkd->bk", diff, diff))
        tc = cfg.trust
        scale = np.where(sel_valid, sel_sigma, 1.0)
        full = tc.residual_scale == "full"
        var = scale**2
        if full:
            ref_cov = prior_cov if by_prior else np.where(fix_available[:, None, None],
                                                          fix_covariance, prior_cov)
            var = var + _los_variance(ref, sel_pos, np.broadcast_to(
                ref_cov[:, None], sel_pos.shape + (3,)))
            if sel_cov is not None:
                var += _los_variance(ref, sel_pos, sel_cov)
            scale = np.sqrt(np.maximum(var, 0.0))
        eps = np.abs(dist - sel_range) / scale
        if tc.enabled:
            score = np.exp(-eps * eps / (2.0 * tc.lam * tc.lam))
            keys = (rows * self.id_space + sel_ids)[sel_valid]
            sbar = np.ones(sel_ids.shape)
            sbar[sel_valid] = tc.eta * self.trust.get(keys) + (1.0 - tc.eta) * score[sel_valid]
            self.trust.set(keys, sbar[sel_valid])
            if tc.flag_rule == "nis":
                nbar = np.zeros(sel_ids.shape)
                nbar[sel_valid] = (tc.nis_eta * self.nis.get(keys)
                                   + (1.0 - tc.nis_eta) * (eps * eps)[sel_valid])
                self.nis.set(keys, nbar[sel_valid])
                flagged = sel_valid & (nbar > tc.nis_limit)
                if np.isfinite(tc.mean_limit):  # TrustTracker.update, the mean test
                    trace = 0.0
                    if full:
                        trace = np.trace(ref_cov, axis1=1, axis2=2)[:, None]
                        if sel_cov is not None:
                            trace = trace + np.trace(sel_cov, axis1=2, axis2=3)
                    los = var - np.where(sel_valid, sel_sigma, 1.0) ** 2  # positions' part
                    e = signed_residual(sel_range, dist, trace, los, scale)
                    mbar = np.zeros(sel_ids.shape)
                    mbar[sel_valid] = (tc.nis_eta * self.mean.get(keys)
                                       + (1.0 - tc.nis_eta) * e[sel_valid])
                    self.mean.set(keys, mbar[sel_valid])
                    flagged |= sel_valid & mean_flags(mbar, scale, tc)
            else:
                flagged = sel_valid & (sbar < tc.s_min)
            weight = np.where(flagged, 0.0, 1.0 if tc.weight_rule == "gate" else sel_q * sbar)
        else:
            flagged = np.zeros(sel_ids.shape, dtype=bool)
            weight = np.ones(sel_q.shape) if tc.weight_rule == "gate" else sel_q.copy()
        weight = np.where(sel_valid, weight, 0.0)
        checked, checked_flagged = sel_ids, flagged
        if cfg.select_unflagged:
            # unflagged first, each group in link order (the column order); keep n
            again = np.argsort(flagged | ~sel_valid, axis=1, kind="stable")[:, :n]
            sel_valid = sel_valid[rows, again]
            sel_ids = sel_ids[rows, again]
            sel_pos = sel_pos[rows, again]
            sel_range = sel_range[rows, again]
            sel_sigma = sel_sigma[rows, again]
            weight = weight[rows, again]
            flagged = flagged[rows, again]
            if sel_cov is not None:
                sel_cov = sel_cov[rows, again]
                has_cov = has_cov[rows, again]

        # Refinement (Algorithm 1) of the rows that kept a neighbour.
        position = np.empty((b, 3))
        covariance = np.empty((b, 3, 3))
        iterations = np.zeros(b, dtype=np.int64)
        converged = np.ones(b, dtype=bool)
        n_used = np.zeros(b, dtype=np.int64)
        solve = np.flatnonzero(has_nb)
        solve_sigma = np.where(sel_valid, sel_sigma, 1.0)
        if cfg.refine.neighbour_uncertainty == "inflate":
            extra = np.full(solve_sigma.shape, cfg.refine.unreported_variance_m2)
            if sel_cov is not None:
                extra = np.where(has_cov, _los_variance(prior_pos, sel_pos, sel_cov), extra)
            solve_sigma = np.sqrt(solve_sigma**2 + np.maximum(extra, 0.0))
        smoothed = np.zeros(b, dtype=bool)
        if cfg.outage_window:
            smoothed = self._outage_step(fix_available, dt, velocity, velocity_cov, prior_pos,
                                         sel_pos, sel_range, solve_sigma, weight, position,
                                         covariance, iterations, converged, n_used)
            solve = solve[~smoothed[solve]]
        if solve.size:
            res = solve_batch(BatchProblems(prior_pos[solve], prior_cov[solve], sel_pos[solve],
                                            sel_range[solve], solve_sigma[solve],
                                            weight[solve]), cfg.refine, with_cost=False)
            position[solve] = res.position
            covariance[solve] = res.covariance
            iterations[solve] = res.iterations
            converged[solve] = res.converged
            n_used[solve] = res.used.sum(axis=1)
        lonely = np.flatnonzero(~has_nb & ~smoothed)
        if lonely.size:
            if cfg.no_neighbour_rule == "fix_or_previous":
                fa = fix_available[lonely]
                position[lonely] = np.where(fa[:, None], fix_position[lonely],
                                            self.position[lonely])
                covariance[lonely] = np.where(fa[:, None, None], fix_covariance[lonely],
                                              self.covariance[lonely])
            else:
                position[lonely] = prior_pos[lonely]
                covariance[lonely] = prior_cov[lonely]
        self.position, self.covariance = position, covariance
        if state6 is not None:
            self.motion = motion.condition_on_position(*state6, position, covariance)
        return SwarmStep(position.copy(), covariance.copy(), mode, sel_ids, weight, flagged,
                         n_used, iterations, converged, checked, checked_flagged)

    def _outage_step(self, fix_available, dt_s, velocity, velocity_cov, prior_pos, sel_pos,
                     sel_range, solve_sigma, weight, position, covariance, iterations,
                     converged, n_used) -> np.ndarray:
        """``outage_window``: record this epoch and solve the window of every row without a
        fix (UavNode._smooth), writing into the output arrays; returns those rows' mask."""
        cfg = self.config
        b = self.position.shape[0]
        dt = cfg.default_dt_s if dt_s is None else dt_s
        if velocity is not None:
            inc, inc_cov = velocity * dt, dt * dt * np.asarray(velocity_cov, dtype=float)
        else:
            inc = np.zeros((b, 3))
            inc_cov = np.broadcast_to((cfg.outage_speed_mps * dt) ** 2 * np.eye(3), (b, 3, 3))
        self._records.append((self.position, self.covariance, inc, inc_cov, sel_pos, sel_range,
                              solve_sigma, weight))
        missing = ~fix_available
        self.outage_length = np.where(missing, self.outage_length + 1, 0)
        records = list(self._records)
        span = np.minimum(self.outage_length, len(records))
        for length in np.unique(span[missing]):
            rows = np.flatnonzero(missing & (span == length))
            window = records[-length:]
            width = max(rec[4].shape[1] for rec in window)

            def padded(arr, fill, rows=rows, width=width):
                out = np.full((rows.size, width) + arr.shape[2:], fill, dtype=float)
                out[:, :arr.shape[1]] = arr[rows]
                return out

            pos, cov, its, conv = smooth_batch(
                window[0][0][rows], window[0][1][rows],
                np.stack([rec[2][rows] for rec in window], axis=1),
                np.stack([rec[3][rows] for rec in window], axis=1),
                np.stack([padded(rec[4], 0.0) for rec in window], axis=1),
                np.stack([padded(rec[5], 0.0) for rec in window], axis=1),
                np.stack([padded(rec[6], 1.0) for rec in window], axis=1),
                np.stack([padded(rec[7], 0.0) for rec in window], axis=1),
                np.stack([rec[0][rows] for rec in window] + [prior_pos[rows]], axis=1),
                cfg.refine)
            position[rows], covariance[rows] = pos, cov
            iterations[rows], converged[rows] = its, conv
            n_used[rows] = (weight[rows] > 0.0).sum(axis=1)
        return missing
