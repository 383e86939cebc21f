"""A node that carries its neighbours as states: one Kalman filter per UAV over its own state and
those of the k neighbours it hears, fed their raw fixes (an alternative to the default node;
docs/methods.md, "The joint node").

Why. The default takes a neighbour's broadcast estimate as a measurement of where it is. That
estimate holds our own earlier broadcasts and repeats its own error from one epoch to the next,
so the default grows its covariance by a tuned 10 m/s of message age to stay consistent, and
throws most of it away. Here a UAV broadcasts its raw fix z_j (and the covariance Sigma_j its
receiver reports), which holds nothing of anyone else's, and each receiver estimates the
sender's state itself, with the cross-covariances the ranges create. Nothing is counted twice,
so nothing is aged but by the motion model. A raw fix needs no estimate, so it is sent in the
epoch it is taken, with that epoch's ranging exchange: a message heard at t holds the sender's
fix of t (an estimate can only be sent after the step that makes it: the default's are a step
old).

State of UAV i: blocks b = 0 (itself) and b = 1..k (slots, each holding one neighbour), each
x_b = (p_b, v_b, e_b, o_b) in R^10: position, velocity, the error of that UAV's fixes (a
first-order Gauss-Markov process of the reported covariance, e^t = rho e^{t-1} + w,
Cov(w) = (1 - rho^2) Sigma; rho = 0: white) and o_b, the constant offset of the range i measures
to b (UWB antenna delays; prior N(0, offset_prior_m^2), learned while the slot lives; o_0 is
never observed). P is the joint (10 (k + 1))^2 covariance. One epoch t:

1. Prediction to t: p += dt v, e *= rho, o unchanged; Q = sigma_a^2 [[dt^4/4, dt^3/2],
   [dt^3/2, dt^2]] on (p, v) and (1 - rho^2) Sigma on e, for every block; rho = exp(-dt / tau)
   per fix stream, estimated online from the second differences of that stream's fixes up to
   t - 1 (fg_refine.fixerror).
2. Slots: the k best fresh links by quality q_ij keep their slot or take a free one; a slot
   whose neighbour is no longer among them is marginalised out (its rows and columns dropped,
   which is exact for a Gaussian). A new slot starts from the neighbour's fix alone: p = z,
   e = 0, v = 0, o = 0 with P_pp = Sigma (1 + EPS), P_ee = Sigma, P_pe = -Sigma (the
   constraint p + e = z with e ~ N(0, Sigma)), P_vv = sigma_v^2 I, P_oo = offset_prior_m^2,
   and no correlation with anything: a raw fix is independent of all the node holds.
3. Each kept slot's fix: z = p + e + n, n ~ N(0, EPS Sigma). A fix whose innovation's
   chi-square exceeds the gate restarts the slot (step 2's start from that fix): the report
   contradicts everything heard before (a liar's fresh lie, or a receiver that changed its
   error). A reported covariance more than REGIME_CHANGE away from the stream's last starts a
   new error (e's correlations dropped, P_ee = Sigma), here and in step 4.
4. Own fix at t: the same update on block 0, after the own-fix test. A fix whose innovation
   is beyond the prediction and a manoeuvre of the platform (a velocity of
   ``platform_speed_mps`` reversed within the step) jumped: its error e_0 becomes a spoofer's
   offset b (restarted at N(0, S + nu nu^T), rho = 1, walking by sigma_a dt^2), the
   receiver's own error joins the fix's noise, and the ranges hold the position while the
   fixes still carry the motion; the suspicion closes when b's estimate is back within the
   gate of 0 (:meth:`JointSwarm._own_fix`). A slow drift of the fix passes this test: the
   velocity state takes it up.
5. Ranges at t: d_ib = ||p_0 - p_b|| + o_b + n, n ~ N(0, sigma_ib^2), an iterated EKF over all
   of the epoch's ranges at once (``iterations`` relinearisations of the Gauss-Newton step on
   this epoch's cost, which for fixed weights converges to its MAP; tests/test_joint.py holds it
   to GTSAM's Gauss-Newton on the same graph). A range's variance is sigma_ib^2 plus its
   second-order term 0.5 tr(A P_rel A P_rel), A = (I - u u^T) / d the range's Hessian and P_rel
   the covariance of p_0 - p_b: when the geometry is uncertain a range carries less than its
   linearisation says (measured: without it the filter is overconfident, ANEES 3.7). Its
   innovation in units of its predicted sigma (at the prediction) gives its Huber weight w; a
   down-weighted range's innovation variance is the predicted one over w (bounded influence: it
   pulls as an innovation of k sigma would), and a range beyond the gate, or to a neighbour
   whose fix just failed its gate, is left out.

Order within an epoch: prediction, the own fix (step 4), then with ``JointConfig.trust`` the
test of every message holding a fix against that prior: trust's smoothed NIS and mean of the
residual d - o^_j - ||p_0 - z_j|| (o^_j the link's offset estimate, or 0 for a neighbour without
a slot; its variance, or offset_prior_m^2, joins sigma^2; the fix z_j with its reported
covariance, 0 where none, is independent of the prior), limits at gate_false_alarm, and a
flagged sender gets no slot (step 2) while flagged; then steps 2, 3 and 5. Fusing the own fix
before the neighbours' changes nothing in a linear update (the order of independent
measurements does not matter), only which prior the gates see.

Relays (``JointConfig.relays``, off in preset ``joint``): each message also carries what its
sender a heard this epoch, the fix z_j and covariance of each UAV j it heard and the range
d_aj it measured to j (a second broadcast after the ranging exchange). A UAV j that this node
does not hear itself, relayed by a neighbour a that it does hear (the best such a by
q_ia q_aj), is a candidate ranked after every direct one, so it takes only a slot the direct
ones leave free. Its slot is the same block; its range is d_aj = ||p_a - p_j|| + o_j + n
between a's block and j's, o_j now the offset of the link a -> j (restarted at its prior
whenever the slot's link changes: another relay, or direct <-> relayed). Nothing else changes.

The refined state is block 0's (p, P_pp). Rows are grouped into swarms by ``row // id_space``
(a run of the simulator); neighbours' ids index UAVs of the same swarm.
"""

from __future__ import annotations

import numpy as np

from . import _validation as v
from .config import JointConfig
from .errors import FgRefineError
from .fixerror import FixCorrelation
from .integrity import chi2_quantile
from .node import MODE_CODES, Candidates, StepClock, SwarmStep, new_regime
from .trust import PairStore, TrustMemory, statistical_config
from .trust import update as trust_update

__all__ = ["JointSwarm", "FixTrack", "BLOCK", "EPS"]

#: Entries per UAV block: position, velocity, fix error (3 each), the range offset of the link
#: to it.
BLOCK = 10
#: The fix's own white share, a fraction of its reported covariance: numerics, so that the
#: constraint p + e = z never makes the covariance singular (1e-4 of the variance changes no
#: estimate by more than 1e-4 relative).
EPS = 1e-4


def _psd(p: np.ndarray) -> np.ndarray:
    return 0.5 * (p + np.swapaxes(p, -1, -2))


def _start(x, p, position, covariance, speed_sigma_mps: float) -> None:
    """Block 0 of x (B, D) and P (B, D, D) set to a UAV's start: its position and covariance,
    velocity 0 with sigma_v per axis, the error of its first fix to come (P_ee = covariance)."""
    x[:, :3], p[:, :3, :3] = position, covariance
    p[:, 3:6, 3:6] = speed_sigma_mps**2 * np.eye(3)
    p[:, 6:9, 6:9] = covariance


def _cv_noise(sigma_a: float, dt: float) -> np.ndarray:
    """(6, 6) the constant-velocity process noise of (p, v) over dt seconds."""
    e = np.eye(3)
    return sigma_a**2 * np.block([[dt**4 / 4 * e, dt**3 / 2 * e], [dt**3 / 2 * e, dt**2 * e]])


def predict(x, p, dt: float, sigma_a: float, rho, sigma):
    """Every block of x (B, 10m) and P (B, 10m, 10m) carried dt seconds (step 3 of the module
    docstring: p += dt v, e *= rho, o unchanged); rho (B, m) each block's fix-error correlation
    over dt, sigma (B, m, 3, 3) each block's reported fix covariance (the stationary covariance
    of its error)."""
    b, d = x.shape
    m = d // BLOCK
    x = x.reshape(b, m, BLOCK).copy()
    x[:, :, 0:3] += dt * x[:, :, 3:6]
    x[:, :, 6:9] *= rho[..., None]
    pp = p.reshape(b, m, BLOCK, m, BLOCK).copy()
    pp[:, :, 0:3] += dt * pp[:, :, 3:6]
    pp[:, :, 6:9] *= rho[:, :, None, None, None]
    pp[..., 0:3] += dt * pp[..., 3:6]
    pp[..., 6:9] *= rho[:, None, None, :, None]
    idx = np.arange(m)
    q = np.zeros((b, m, BLOCK, BLOCK))
    q[:, :, :6, :6] = _cv_noise(sigma_a, dt)
    q[:, :, 6:9, 6:9] = (1.0 - rho**2)[..., None, None] * sigma
    pp[:, idx, :, idx, :] += np.swapaxes(q, 0, 1)
    return x.reshape(b, d), pp.reshape(b, d, d)


def innovation(x, p, block, z, noise):
    """The fix z (B, 3) = p + e + n of ``block`` (B,) ints, Cov(n) = ``noise`` (B, 3, 3): (P H^T
    (B, D, 3), S = H P H^T + Cov(n) (B, 3, 3), nu = z - p - e (B, 3))."""
    cols = block[:, None] * BLOCK + np.arange(3)
    ar = np.arange(x.shape[0])[:, None]
    ph = np.swapaxes(p[ar, :, cols] + p[ar, :, cols + 6], 1, 2)   # P H^T (B, D, 3)
    s = ph[ar, cols] + ph[ar, cols + 6] + noise                     # H P H^T + R
    return ph, s, z - x[ar, cols] - x[ar, cols + 6]


def fix_update(x, p, block, z, sigma, rows, gate: float = np.inf, noise=None):
    """Step 2 / 4: z (B, 3) = p + e + n of ``block`` (B,) ints, Cov(n) = EPS sigma (or
    ``noise``), on ``rows`` (B,) bool. Returns (x, P, the rows whose innovation's chi-square
    exceeded ``gate``, which are left as they were)."""
    ph, s, y = innovation(x, p, block, z, EPS * sigma if noise is None else noise)
    s_inv = np.linalg.inv(np.where(rows[:, None, None], s, np.eye(3)))
    chi2 = np.einsum("bi,bij,bj->b", y, s_inv, y)
    bad = rows & (chi2 > gate)
    ok = rows & ~bad
    gain = ph @ s_inv
    x = np.where(ok[:, None], x + np.einsum("bdi,bi->bd", gain, y), x)
    p = np.where(ok[:, None, None], p - gain @ np.swapaxes(ph, 1, 2), p)
    return x, _psd(p), bad


def _geometry(p, use, blk_a, blk_b):
    """The position columns of blocks blk_a and blk_b (B, M, 3) (unused ranges point at blocks
    0 and 1) and the covariance of p_a - p_b (B, M, 3, 3)."""
    ar = np.arange(p.shape[0])[:, None, None, None]
    ca = np.where(use, blk_a, 0)[..., None] * BLOCK + np.arange(3)
    cb = np.where(use, blk_b, 1)[..., None] * BLOCK + np.arange(3)
    p_rel = (p[ar, ca[..., None], ca[..., None, :]] + p[ar, cb[..., None], cb[..., None, :]]
             - p[ar, ca[..., None], cb[..., None, :]] - p[ar, cb[..., None], ca[..., None, :]])
    return ca, cb, p_rel


def _linearised(xi, keep, ca, cb, p_rel, rng):
    """(H (B, M, D) zero where not kept, the residuals d - ||p_a - p_b|| - o_b and the
    ranges' second-order variances) at xi."""
    b, d = xi.shape
    m = keep.shape[1]
    ar = np.arange(b)[:, None, None]
    flat = np.arange(b * m)[:, None]
    diff = xi[ar, ca] - xi[ar, cb]
    dist = np.maximum(np.linalg.norm(diff, axis=-1), 1e-9)
    u = diff / dist[..., None]
    h = np.zeros((b * m, d))
    h[flat, ca.reshape(-1, 3)] = u.reshape(-1, 3)
    h[flat, cb.reshape(-1, 3)] = -u.reshape(-1, 3)
    h[flat[:, 0], (cb[..., 0] + 9).reshape(-1)] = 1.0  # the link's offset, in block b
    h = np.where(keep[..., None], h.reshape(b, m, d), 0.0)
    ap = ((np.eye(3) - u[..., :, None] * u[..., None, :]) / dist[..., None, None]) @ p_rel
    offset = xi[ar[..., 0], cb[..., 0] + 9]
    return (h, np.where(keep, rng - dist - offset, 0.0),
            0.5 * np.einsum("bmij,bmji->bm", ap, ap))


def range_update(x, p, use, blk_a, blk_b, rng, sigma, iterations: int, huber_k: float,
                 gate: float = np.inf):
    """Step 5: ranges d (B, M) between the positions of blocks blk_a and blk_b (B, M) where
    ``use``, sigma (B, M) m: an iterated EKF on all of them at once. A range whose innovation
    exceeds ``gate`` predicted sigmas is left out. Returns (x, P, the Huber weights (B, M), 0
    where unused or gated)."""
    m = use.shape[1]
    ca, cb, p_rel = _geometry(p, use, blk_a, blk_b)
    # Huber on each innovation at the prediction, in its predicted sigma; beyond the gate the
    # range is left out. A down-weighted range's innovation variance grows by 1 / w, so its pull
    # on the state is that of an innovation of k sigma whatever its size (bounded influence).
    h, resid, curvature = _linearised(x, use, ca, cb, p_rel, rng)
    spread2 = np.einsum("bmd,bde,bme->bm", h, p, h) + sigma**2 + curvature
    e = np.abs(resid) / np.sqrt(spread2)
    keep = use & (e <= gate)
    weight = np.where(keep, np.minimum(1.0, huber_k / np.maximum(e, 1e-12)), 0.0)
    extra = np.where(keep, spread2 * (1.0 / np.maximum(weight, 1e-12) - 1.0), 0.0)
    xi = x
    for _ in range(iterations):
        h, resid, curvature = _linearised(xi, keep, ca, cb, p_rel, rng)
        ph = p @ np.swapaxes(h, 1, 2)                                # (B, D, M)
        r = np.where(keep, sigma**2 + curvature + extra, 1.0)
        gain = ph @ np.linalg.inv(h @ ph + r[..., None] * np.eye(m))
        xi = x + np.einsum("bdm,bm->bd", gain, resid + np.einsum("bmd,bd->bm", h, xi - x))
    return xi, _psd(p - gain @ np.swapaxes(ph, 1, 2)), weight


class FixTrack:
    """Each of B UAVs' state filtered from its own fixes alone: one block of the model above
    (constant velocity, white fix errors, no ranges). It holds nothing of anyone else's, so a
    UAV without a fix can send its prediction for a neighbour to start from; sent, it is
    marked as no new information (``Candidates.independent`` zero), so a receiver that
    already holds the sender uses none of it.

    initial_position (B, 3), initial_covariance (B, 3, 3) : the state before the first fix
    (velocity 0 with ``speed_sigma_mps`` per axis); accel_sigma_mps2 : sigma_a.
    """

    def __init__(self, initial_position, initial_covariance, accel_sigma_mps2: float,
                 speed_sigma_mps: float) -> None:
        pos = np.asarray(initial_position, dtype=float)
        cov = np.asarray(initial_covariance, dtype=float)
        b = pos.shape[0]
        self.accel_sigma_mps2 = v.real("accel_sigma_mps2", accel_sigma_mps2, low=0.0,
                                       low_open=True)
        self.x, self.p = np.zeros((b, BLOCK)), np.tile(np.eye(BLOCK), (b, 1, 1))
        _start(self.x, self.p, pos, cov,
               v.real("speed_sigma_mps", speed_sigma_mps, low=0.0, low_open=True))

    def predict(self, dt: float) -> None:
        """Carried dt seconds (the white fix error's covariance is set by the next fix)."""
        b = self.x.shape[0]
        self.x, self.p = predict(self.x, self.p, dt, self.accel_sigma_mps2, np.zeros((b, 1)),
                                 np.broadcast_to(np.eye(3), (b, 1, 3, 3)))

    def update(self, fix_available, fix_position, fix_covariance) -> None:
        """This epoch's fixes (rows without one ignore their entries; covariance reported)."""
        rows = np.asarray(fix_available, dtype=bool)
        z = np.where(rows[:, None], np.asarray(fix_position, dtype=float), 0.0)
        cov = np.where(rows[:, None, None], np.asarray(fix_covariance, dtype=float), np.eye(3))
        self.p[rows, 6:9, 6:9] = cov[rows]  # white: the error of this fix is its own
        self.x, self.p, _ = fix_update(self.x, self.p, np.zeros(rows.size, dtype=int), z, cov,
                                       rows)

    @property
    def position(self) -> np.ndarray:
        return self.x[:, :3].copy()

    @property
    def covariance(self) -> np.ndarray:
        return _psd(self.p[:, :3, :3]).copy()


class JointSwarm:
    """B joint nodes stepped together (the module docstring).

    Parameters
    ----------
    config : JointConfig (None: its defaults).
    initial_position (B, 3), initial_covariance (B, 3, 3) : each UAV's state before the first
        epoch (finite: the joint node needs a start; its velocity starts at 0, sigma_v).
    id_space : neighbour ids are integers in [0, id_space); row r's neighbour j is row
        (r // id_space) * id_space + j of the same swarm.
    default_dt_s : the epoch length (s) before two steps have given one.
    """

    splits = False  # no split-intersection part in its broadcasts (sim.run asks every node)

    def __init__(self, config: JointConfig | None, initial_position, initial_covariance,
                 id_space: int, default_dt_s: float = 1.0) -> None:
        config = JointConfig() if config is None else config
        if not isinstance(config, JointConfig):
            raise FgRefineError(f"config must be a JointConfig or None, got {config!r}")
        pos = np.asarray(initial_position, dtype=float)
        cov = np.asarray(initial_covariance, dtype=float)
        b = pos.shape[0] if pos.ndim else 0
        if pos.shape != (b, 3) or cov.shape != (b, 3, 3) or not np.isfinite(pos).all() \
                or not np.isfinite(cov).all():
            raise FgRefineError("initial_position must be finite (B, 3) and initial_covariance "
                                f"finite (B, 3, 3), got {pos.shape} and {cov.shape}")
        self.config, self.id_space = config, v.integer("id_space", id_space, low=1)
        self.default_dt_s = v.real("default_dt_s", default_dt_s, low=0.0, low_open=True)
        k = config.slots
        self.b, self.k, self.d = b, k, BLOCK * (k + 1)
        self.x = np.zeros((b, self.d))
        self.p = np.tile(np.eye(self.d), (b, 1, 1))
        _start(self.x, self.p, pos, cov, config.speed_sigma_mps)
        self.slot_id = np.full((b, k), -1, dtype=np.int64)
        #: the neighbour whose relayed range ties each slot's UAV in (-1: this node ranges it)
        self.slot_via = np.full((b, k), -1, dtype=np.int64)
        if config.relays and b % self.id_space:
            raise FgRefineError(f"JointConfig.relays needs every UAV of each swarm as a row (B a "
                                f"multiple of id_space = {self.id_space}), got B = {b}")
        #: each block's last reported fix covariance, and whether it has had a fix since its
        #: block (re)started
        self.sigma = np.tile(np.eye(3), (b, k + 1, 1, 1))
        self.sigma[:, 0] = cov
        self._seen = np.zeros((b, k + 1), dtype=bool)
        white = config.fix_correlation == "white"
        self._rho = None if white else FixCorrelation(b * (k + 1), config.accel_sigma_mps2)
        self._gate = chi2_quantile(1.0 - config.gate_false_alarm, 3)
        self._range_gate = float(np.sqrt(chi2_quantile(1.0 - config.gate_false_alarm, 1)))
        self._clock = StepClock()
        self._trust = TrustMemory(statistical_config(config.gate_false_alarm)) if config.trust \
            else None
        self._flags = PairStore(0.0)  # 1 for a pair flagged at its last check
        #: whose own fix the node treats as a spoofer's (step 4's test)
        self.suspect = np.zeros(b, dtype=bool)

    def _marginalise(self, rows, slot: int) -> None:
        """Slot ``slot`` of ``rows`` (B,) dropped: its rows and columns of P cleared."""
        lo = BLOCK * (slot + 1)
        self.p[rows, lo:lo + BLOCK, :] = 0.0
        self.p[rows, :, lo:lo + BLOCK] = 0.0
        self.p[rows, lo:lo + BLOCK, lo:lo + BLOCK] = np.eye(BLOCK)
        self.x[rows, lo:lo + BLOCK] = 0.0
        self._seen[rows, slot + 1] = False

    def _open(self, rows, slot: int, z, sigma) -> None:
        """Slot ``slot`` of ``rows`` started from one fix z (B, 3), sigma (B, 3, 3) (step 1)."""
        self._marginalise(rows, slot)
        lo = BLOCK * (slot + 1)
        r = np.flatnonzero(rows)
        self.x[r, lo:lo + 3] = z[r]
        s = sigma[r]
        self.p[r, lo:lo + 3, lo:lo + 3] = s * (1.0 + EPS)
        self.p[r, lo + 3:lo + 6, lo + 3:lo + 6] = self.config.speed_sigma_mps**2 * np.eye(3)
        self.p[r, lo + 6:lo + 9, lo + 6:lo + 9] = s
        self.p[r, lo:lo + 3, lo + 6:lo + 9] = -s
        self.p[r, lo + 6:lo + 9, lo:lo + 3] = -s
        self.p[r, lo + 9, lo + 9] = self.config.offset_prior_m**2
        self.sigma[r, slot + 1] = s
        self._seen[r, slot + 1] = True

    def _reset(self, rows, cols: slice, cov) -> None:
        """The states ``cols`` of ``rows`` (B,) back to 0 with covariance ``cov`` (one per row,
        or one for all), their correlations with everything dropped."""
        r = np.flatnonzero(rows)
        self.p[r, cols, :] = 0.0
        self.p[r, :, cols] = 0.0
        self.p[r, cols, cols] = cov[r] if np.ndim(cov) == 3 else cov
        self.x[r, cols] = 0.0

    def _restart_error(self, rows, block: int, sigma) -> None:
        """A new error process in ``block`` of ``rows``: e = 0, P_ee = sigma, e's correlations
        dropped (the receiver changed its mode, and its error with it)."""
        lo = BLOCK * block + 6
        self._reset(rows, slice(lo, lo + 3), sigma)

    def _new_regime(self, rows, block, sigma) -> np.ndarray:
        """Rows (of ``rows``) whose fix covariance sigma (B, 3, 3) starts a new error in their
        ``block`` (B,) (fg_refine.node.new_regime against the block's last fix)."""
        ar = np.arange(self.b)
        last = np.where(self._seen[ar, block],
                        np.trace(self.sigma[ar, block], axis1=1, axis2=2), np.nan)
        return new_regime(rows, sigma, last)

    def _slot_match(self, ids) -> np.ndarray:
        """(B, K, k): whether column c's id (of ids (B, K)) holds slot s."""
        return (ids[:, :, None] == self.slot_id[:, None, :]) & (ids[:, :, None] >= 0)

    def _select(self, cand: Candidates, flagged, via):
        """The k best fresh links by quality among those with a message or a slot: (ids (B, k)
        -1 padded, position (B, k, 3), covariance (B, k, 3, 3), range, sigma (B, k), whether
        the message holds a position (B, k), whether that is a fix (B, k): a message whose
        independent part is given and zero is its sender's prediction (FixTrack), only to
        start from)."""
        cfg, b, k = self.config, self.b, self.k
        ids = np.asarray(cand.ids)
        finite = np.isfinite(np.asarray(cand.position, dtype=float)).all(axis=-1)
        slotted = self._slot_match(ids).any(-1)
        usable = (ids >= 0) & (finite | slotted) & ~flagged
        order = np.argsort(np.where(usable, -cand.quality, np.inf), axis=1, kind="stable")[:, :k]
        if order.shape[1] < k:
            order = np.concatenate([order, np.zeros((b, k - order.shape[1]), dtype=int)], 1)
        ar = np.arange(b)[:, None]
        keep = usable[ar, order] & (np.arange(k) < usable.shape[1])
        cov = np.full((b, k, 3, 3), np.nan) if cand.covariance is None \
            else np.asarray(cand.covariance, dtype=float)[ar, order]
        none = np.isnan(cov).any(axis=(-1, -2))
        cov = np.where(none[..., None, None], cfg.unreported_sigma_m**2 * np.eye(3), cov)
        fresh = finite & ~cand.predicted()
        return (np.where(keep, ids[ar, order], -1), np.asarray(cand.position)[ar, order], cov,
                np.asarray(cand.range)[ar, order], np.asarray(cand.sigma)[ar, order],
                keep & finite[ar, order], keep & fresh[ar, order],
                np.where(keep, via[ar, order], -1))

    def _assign(self, ids, position, cov, has_msg):
        """Step 1: slots kept, dropped and opened. Returns (the slot of each column (B, k), -1
        where none; the columns whose slot opened this epoch)."""
        match = np.swapaxes(self._slot_match(ids), 1, 2)  # (B, slot, column)
        for s in np.flatnonzero((~match.any(-1) & (self.slot_id >= 0)).any(0)):
            rows = ~match[:, s].any(-1) & (self.slot_id[:, s] >= 0)
            self._marginalise(rows, s)
            self.slot_id[rows, s] = -1
        new = (ids >= 0) & ~match.any(1) & has_msg
        slot_of = np.where(match.any(1), match.argmax(1), -1)
        # the m-th new column of a row takes the row's m-th free slot
        free = self.slot_id < 0
        free_rank = np.cumsum(free, axis=1) - 1
        new_rank = np.cumsum(new, axis=1) - 1
        for c in np.flatnonzero(new.any(0)):
            rows = new[:, c]
            s = np.argmax((free_rank == new_rank[:, c, None]) & free, axis=1)
            for slot in np.unique(s[rows]):
                r = rows & (s == slot)
                self._open(r, slot, position[:, c], cov[:, c])
                self.slot_id[r, slot] = ids[r, c]
            slot_of[rows, c] = s[rows]
        return slot_of, new

    def _relay_blocks(self, slot_of, opened, via):
        """Each column's range's first block (B, k): 0 (this node) for a direct one, the relay's
        block for a relayed one (-1 if the relay holds no slot). A slot whose link changed (its
        relay, or direct <-> relayed) starts its offset afresh."""
        ar = np.arange(self.b)[:, None]
        s = np.maximum(slot_of, 0)
        changed = (slot_of >= 0) & ~opened & (self.slot_via[ar, s] != via)
        for slot in np.unique(s[changed]):
            col = BLOCK * (slot + 1) + 9  # the link's offset, back to its prior
            self._reset((changed & (s == slot)).any(1), slice(col, col + 1),
                        self.config.offset_prior_m**2)
        rows, cols = np.nonzero(slot_of >= 0)
        self.slot_via[rows, slot_of[rows, cols]] = via[rows, cols]
        match = self._slot_match(via)
        return np.where(via < 0, 0, np.where(match.any(-1), match.argmax(-1) + 1, -1))

    def _neighbour_fixes(self, slot_of, opened, position, cov, has_fix):
        """Step 2: each kept slot's fix; a new error where its covariance changed regime, a
        restart where it fails the gate. Returns (the blocks that had a fix (B, k + 1), those
        fixes (B, k + 1, 3), the blocks whose error started afresh (B, k + 1), the columns whose
        fix failed the gate (B, k))."""
        b, k = self.b, self.k
        fixed, z_all = np.zeros((b, k + 1), dtype=bool), np.zeros((b, k + 1, 3))
        restarted, jumped = np.zeros((b, k + 1), dtype=bool), np.zeros((b, k), dtype=bool)
        rows, cols = np.nonzero(opened & has_fix)
        fixed[rows, slot_of[rows, cols] + 1] = True
        restarted[rows, slot_of[rows, cols] + 1] = True
        z_all[rows, slot_of[rows, cols] + 1] = position[rows, cols]
        for c in range(k):
            rows = has_fix[:, c] & ~opened[:, c] & (slot_of[:, c] >= 0)
            if not rows.any():
                continue
            block = np.where(rows, slot_of[:, c] + 1, 1)
            z, sigma = np.where(rows[:, None], position[:, c], 0.0), cov[:, c]
            regime = self._new_regime(rows, block, sigma)
            for blk in np.unique(block[regime]):
                self._restart_error(regime & (block == blk), blk, sigma)
            self.x, self.p, bad = fix_update(self.x, self.p, block, z, sigma, rows, self._gate)
            for blk in np.unique(block[bad]):
                self._open(bad & (block == blk), blk - 1, z, sigma)
            r = np.flatnonzero(rows)
            self.sigma[r, block[r]] = sigma[r]
            self._seen[r, block[r]] = True
            fixed[r, block[r]] = True
            z_all[r, block[r]] = z[r]
            restarted[r, block[r]] |= (regime | bad)[r]
            jumped[:, c] = bad
        return fixed, z_all, restarted, jumped

    def _correlations(self, dt: float) -> np.ndarray:
        """rho (B, k + 1) of every block's fix error over dt, from the fixes before this epoch:
        each stream's own estimate (fg_refine.fixerror), 0 with ``fix_correlation =
        "white"``."""
        if self._rho is None:
            return np.zeros((self.b, self.k + 1))
        return self._rho.rho(dt).reshape(self.b, self.k + 1)

    def _observe(self, fixed, z, restarted, dt: float) -> None:
        """This epoch's fixes z (B, k + 1, 3) where ``fixed`` into each stream's correlation
        estimate (a stream differenced afresh where ``restarted``)."""
        if self._rho is not None:
            self._rho.observe(fixed.reshape(-1), z.reshape(-1, 3), self.sigma.reshape(-1, 3, 3),
                              (restarted & fixed).reshape(-1), dt)

    def _keys(self, ids):
        """Trust's pair keys (B, K): row * id_space + the neighbour's id."""
        return np.arange(self.b)[:, None] * self.id_space + np.where(ids >= 0, ids, 0)

    def _offsets(self, ids):
        """Each candidate link's range offset (B, K) m and its variance m^2: its slot's
        estimate, or the prior N(0, offset_prior_m^2) for a neighbour without a slot."""
        match = self._slot_match(ids)
        col = BLOCK * (match.argmax(-1) + 1) + 9
        ar = np.arange(self.b)[:, None]
        slotted = match.any(-1)
        return (np.where(slotted, self.x[ar, col], 0.0),
                np.where(slotted, self.p[ar, col, col], self.config.offset_prior_m**2))

    def _check(self, cand: Candidates, ref, ref_cov):
        """Trust (fg_refine.trust, the default's test) of each message that holds a fix: its
        range, less the link's offset (:meth:`_offsets`, whose variance joins the range's),
        against the distance from this node's prior (its own fix fused) to that fix, whose
        error is independent of the prior. Returns (which candidates (B, K) were checked,
        which are flagged: at this check, or, for one not checked now, at its last)."""
        ids = np.asarray(cand.ids)
        if self._trust is None:
            return np.zeros(ids.shape, dtype=bool), np.zeros(ids.shape, dtype=bool)
        keys = self._keys(ids)
        pos = np.asarray(cand.position, dtype=float)
        fresh = (ids >= 0) & np.isfinite(pos).all(axis=-1) & ~cand.predicted()
        cov = np.zeros(ids.shape + (3, 3)) if cand.covariance is None \
            else np.nan_to_num(np.asarray(cand.covariance, dtype=float))
        offset, offset_var = self._offsets(ids)
        out = trust_update(self._trust, keys, fresh, ref, ref_cov,
                           np.where(fresh[..., None], pos, 0.0),
                           np.asarray(cand.range, dtype=float) - offset,
                           np.sqrt(np.asarray(cand.sigma, dtype=float) ** 2 + offset_var),
                           np.asarray(cand.quality), np.where(fresh[..., None, None], cov, 0.0))
        self._flags.set(keys[fresh], out.flagged[fresh].astype(float))
        return fresh, out.flagged | ((ids >= 0) & ~fresh & (self._flags.get(keys) > 0.5))

    def _with_relays(self, cand: Candidates, flagged):
        """The candidates and, after them, up to k UAVs two hops away: each message heard also
        relays the messages its sender heard this epoch (the fix and covariance it heard and the
        range it measured). A UAV this node hears itself, or this node, is not taken from a
        relay; of several relays of one UAV the best by q_ia q_aj is. Returns (the candidates
        (B, C + k), their relaying neighbour's id (B, C + k), -1 for a direct one); a relayed
        one's quality is q_ia q_aj - 2, below every direct one."""
        b, k, n = self.b, self.k, self.id_space
        ids = np.asarray(cand.ids)
        pos = np.asarray(cand.position, dtype=float)
        c = ids.shape[1]
        heard = (ids >= 0) & np.isfinite(pos).all(-1) & ~flagged
        sender = (np.arange(b) // n * n)[:, None] + np.maximum(ids, 0)       # (B, C)
        rid = ids[sender]                                                    # (B, C, C)
        ok = heard[..., None] & (rid >= 0) & np.isfinite(pos[sender]).all(-1)
        ok &= rid != (np.arange(b) % n)[:, None, None]
        ok &= ~(rid[..., None] == ids[:, None, None, :]).any(-1)
        quality = np.asarray(cand.quality, dtype=float)
        q = np.where(ok, quality[:, :, None] * quality[sender], -np.inf)
        q, rid = q.reshape(b, c * c), np.where(ok, rid, -1).reshape(b, c * c)
        # of each relayed id the best relay: sort by (id, -q), keep the first of each id
        order = np.lexsort((-q, rid), axis=1)
        rs, qs = np.take_along_axis(rid, order, 1), np.take_along_axis(q, order, 1)
        first = np.ones_like(rs, dtype=bool)
        first[:, 1:] = rs[:, 1:] != rs[:, :-1]
        qs = np.where(first & (rs >= 0), qs, -np.inf)
        best = np.argsort(-qs, axis=1, kind="stable")[:, :k]
        flat = np.take_along_axis(order, best, 1)                           # (B, k) of C * C
        take = np.isfinite(np.take_along_axis(qs, best, 1))
        col_s, col_j = flat // c, flat % c  # the relay's column, and the relayed one's in its row
        ar = np.arange(b)[:, None]
        srow = sender[ar, col_s]

        def both(direct, relayed):
            return np.concatenate([direct, relayed], axis=1)

        cov = None if cand.covariance is None else both(
            cand.covariance, np.asarray(cand.covariance)[srow, col_j])
        ind = None if cand.independent is None else both(
            cand.independent, np.asarray(cand.independent)[srow, col_j])
        out = Candidates(both(ids, np.where(take, ids[srow, col_j], -1)),
                         both(pos, pos[srow, col_j]),
                         both(cand.range, np.asarray(cand.range)[srow, col_j]),
                         both(cand.sigma, np.asarray(cand.sigma)[srow, col_j]),
                         both(cand.quality, np.take_along_axis(qs, best, 1) - 2.0),
                         both(cand.stamp, np.asarray(cand.stamp)[srow, col_j]), cov,
                         independent=ind)
        return out, both(np.full((b, c), -1), np.where(take, ids[ar, col_s], -1)), \
            both(flagged, np.zeros(take.shape, dtype=bool))

    def _predict(self, dt: float) -> np.ndarray:
        """Step 1 for every block; where the own fix is suspect its error is the spoofer's
        offset b (step 4): rho = 1 and a walk of sigma_a dt^2 per epoch. Returns each row's own
        fix stream's estimated rho over dt (the receiver's own error, which a suspect fix's
        noise carries)."""
        sigma_a = self.config.accel_sigma_mps2
        rho = self._correlations(dt)
        own_rho = rho[:, 0].copy()
        rho[self.suspect, 0] = 1.0
        self.x, self.p = predict(self.x, self.p, dt, sigma_a, rho, self.sigma)
        walk = np.flatnonzero(self.suspect)
        self.p[walk, 6:9, 6:9] += (sigma_a * dt**2) ** 2 * np.eye(3)
        return own_rho

    def _own_fix(self, fa, fpos, fcov, rho, dt: float):
        """Step 4 with the own-fix test. A fix of the same regime jumps when its innovation
        nu is beyond what the filter's prediction and a manoeuvre of the platform allow:
        nu^T (S + M)^-1 nu > chi2_3(1 - gate_false_alarm), M = (2 v dt)^2 I, v =
        ``platform_speed_mps`` (a velocity reversed within the step: the filter's Gaussian
        acceleration, set to the motion's RMS, leaves such manoeuvres in its tails). A jump
        opens suspicion, or restarts it: e_0 becomes b, a spoofer's offset, restarted at
        N(0, S + nu nu^T) (the test's uncertainty and the innovation's size, so a false alarm
        moves nothing and a jump is free to be taken up by b), uncorrelated with the rest.
        While suspect, b has rho = 1 and walks by sigma_a dt^2 per epoch (:meth:`_predict`), and the
        receiver's own error of each epoch that the offset cannot carry, (1 - rho^2) Sigma
        with rho the stream's estimate, joins the fix's noise: z = p + b + w. So the fixes
        still carry the motion and the ranges the position; a spoofer that lets go is a jump
        back. Suspicion closes once a fix leaves b's estimate within the gate of 0 (b^T
        P_bb^-1 b), and e_0 restarts as a new error. Returns (the rows whose fix started a
        new regime, those whose fix jumped)."""
        own = np.zeros(self.b, dtype=int)
        regime = self._new_regime(fa, own, fcov) & ~self.suspect
        self._restart_error(regime, 0, fcov)
        noise = EPS * fcov + np.where(self.suspect[:, None, None],
                                      (1.0 - rho**2)[:, None, None] * fcov, 0.0)
        _, s, nu = innovation(self.x, self.p, own, fpos, noise)
        m = (2.0 * self.config.platform_speed_mps * dt) ** 2 * np.eye(3)
        chi2 = np.einsum("bi,bij,bj->b", nu, np.linalg.inv(s + m), nu)
        jumped = fa & ~regime & (chi2 > self._gate)
        if jumped.any():
            self._restart_error(jumped, 0, s + nu[:, :, None] * nu[:, None, :])
            self.suspect |= jumped
        self.x, self.p, _ = fix_update(self.x, self.p, own, fpos, fcov, fa & ~self.suspect)
        self.x, self.p, _ = fix_update(self.x, self.p, own, fpos, fcov, fa & self.suspect,
                                       noise=noise)
        self.sigma[fa, 0] = fcov[fa]
        self._seen[fa, 0] = True
        rows = fa & self.suspect & ~jumped
        if rows.any():
            b, p_bb = self.x[rows, 6:9], self.p[rows, 6:9, 6:9]
            chi2 = np.full(self.b, np.inf)
            chi2[rows] = np.einsum("bi,bij,bj->b", b, np.linalg.inv(p_bb), b)
            closed = rows & (chi2 <= self._gate)
            self._restart_error(closed, 0, fcov)
            self.suspect &= ~closed
        return regime, jumped

    def step(self, fix_available, fix_position, fix_covariance, cand: Candidates,
             now: float | None = None) -> SwarmStep:
        """One epoch for every row (the module docstring): the fix of this epoch (rows without
        one ignore their ``fix_*`` entries; a NaN covariance: reported none) and the messages
        heard, each a neighbour's raw fix of this epoch and its reported covariance (NaN where
        it has none) with the range measured to it now."""
        cfg, b = self.config, self.b
        fa = np.asarray(fix_available, dtype=bool)
        fpos, fcov = np.asarray(fix_position, dtype=float), np.asarray(fix_covariance, dtype=float)
        ids = np.asarray(cand.ids)
        if fa.shape != (b,) or fpos.shape != (b, 3) or fcov.shape != (b, 3, 3) \
                or ids.ndim != 2 or ids.shape[0] != b:
            raise FgRefineError(f"step needs fix_available (B,), fix_position (B, 3), "
                                f"fix_covariance (B, 3, 3) and candidates of B rows, B = {b}; "
                                f"got {fa.shape}, {fpos.shape}, {fcov.shape} and {ids.shape}")
        dt = self._clock.tick(now)
        dt = self.default_dt_s if dt is None else dt
        fpos = np.where(fa[:, None], fpos, 0.0)
        fcov = np.where(np.isnan(fcov).any(axis=(1, 2))[:, None, None] | ~fa[:, None, None],
                        cfg.unreported_sigma_m**2 * np.eye(3), fcov)
        regime, suspected = self._own_fix(fa, fpos, fcov, self._predict(dt), dt)
        prior_pos, prior_cov = self.x[:, :3].copy(), _psd(self.p[:, :3, :3])
        fresh, flagged = self._check(cand, prior_pos, prior_cov)
        if cfg.relays:
            pool, via_all, flagged_all = self._with_relays(cand, flagged)
        else:
            pool, via_all, flagged_all = cand, np.full(flagged.shape, -1), flagged
        ids, position, cov, rng, sigma, has_msg, has_fix, via = self._select(pool, flagged_all,
                                                                             via_all)
        slot_of, opened = self._assign(ids, position, cov, has_msg)
        blk_a = self._relay_blocks(slot_of, opened, via) if cfg.relays \
            else np.zeros_like(slot_of)
        fixed, z, restarted, jumped = self._neighbour_fixes(slot_of, opened, position, cov,
                                                            has_fix)
        restarted[:, 0], fixed[:, 0], z[:, 0] = regime | suspected, fa, fpos
        self._observe(fixed, z, restarted, dt)
        # a neighbour whose fix just contradicted its past gives no range this epoch
        heard = (slot_of >= 0) & (ids >= 0) & ~jumped & (blk_a >= 0)
        self.x, self.p, weight = range_update(self.x, self.p, heard, np.maximum(blk_a, 0),
                                              slot_of + 1, rng, sigma, cfg.iterations,
                                              cfg.huber_k, self._range_gate)
        used = weight > 0
        return self._result(prior_pos, prior_cov, fa, ids, weight, used,
                            np.where(fresh, cand.ids, -1), flagged & fresh)

    def _result(self, prior_pos, prior_cov, fix_available, ids, weight, used, checked,
                flagged) -> SwarmStep:
        """The epoch as a node's SwarmStep: the selected are never flagged (trust keeps the
        flagged out of the slots); checked and checked_flagged are trust's; own_fix_suspect
        step 4's."""
        b, k = self.b, self.k
        mode = np.where(fix_available, MODE_CODES["fix"], MODE_CODES["loss"])
        n_used = used.sum(axis=1)
        return SwarmStep(self.x[:, :3].copy(), _psd(self.p[:, :3, :3]).copy(), mode, prior_pos,
                         prior_cov, ids, np.where(used, weight, 0.0),
                         np.zeros((b, k), dtype=bool), used, n_used,
                         np.where(n_used > 0, self.config.iterations, 0), np.ones(b, dtype=bool),
                         np.zeros(b), checked, flagged, self.suspect.copy())
