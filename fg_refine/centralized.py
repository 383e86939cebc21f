"""The centralized reference: one GTSAM graph over a whole swarm, every fix and every range heard.

Where the per-UAV node (fg_refine.node) solves a small graph of its own position against the
positions its neighbours report, the centre sees every measurement itself and estimates every
UAV jointly: the best estimate the swarm's data allow under the same measurement models, the
yardstick the decentralized methods are measured against (docs/methods.md, "The centralized
reference"). Neighbours' broadcast positions are not used: the centre has the fixes themselves.

State of UAV i at step k (k = 0 the state before the first epoch, k = t + 1 epoch t): its position
p_i^k and v_i^k, the mean velocity over the step into k (Point3 each). Factors:

* start: PriorFactorPoint3(p_i^0; the initial state and its covariance) and
  PriorFactorPoint3(v_i^0; 0, sigma_v^2 I);
* kinematics: p_i^k = p_i^{k-1} + dt v_i^k, exact because v^k is the step's mean velocity; a
  linear JacobianFactor [-I, -dt I, I] in a LinearContainerFactor with sigma KINEMATIC_SIGMA_M;
* acceleration: v_i^k - v_i^{k-1} ~ N(0, (sigma_a dt)^2 I), a BetweenFactorPoint3 inside a
  Huber kernel (a turn at a wall or a speed limit is a rare large change, not Gaussian);
* fixes: PriorFactorPoint3(p_i^k; z_i^k, Sigma_i^k) with the covariance the receiver reports
  (``unreported_sigma_m``^2 I when it reports none), Huber: a spoofed fix is an outlier;
* ranges: RangeFactor3(p_i^k, p_j^k; d_ij, sigma_ij) for every range UAV i measured to UAV j this
  epoch, Huber;
* velocity readings, when a UAV has a velocity sensor: PriorFactorPoint3(v_i^k; its reading and
  covariance).

``CentralizedSwarm.step`` adds an epoch's factors to a fixed-lag smoother
(gtsam.BatchFixedLagSmoother: Levenberg-Marquardt over the last ``lag_s`` seconds, older states
marginalised into a prior on the newer ones, so an epoch's cost stays flat): the estimate of epoch
t uses the measurements up to t (causal, a filter), its covariance is gtsam.Marginals' on the
window's graph. Not ISAM2: its Gauss-Newton steps fall into a two-cycle on this problem (a UAV
with a cold-start fix and a single range has two mirror solutions about its neighbour; plain
Gauss-Newton on the whole graph alternates between them, with its error rising, where
Levenberg-Marquardt's damping settles; docs/methods.md). ``smoothed()`` re-solves the whole graph
once with Levenberg-Marquardt from the filter's estimates and returns every epoch's estimate given
all epochs (the offline smoother) with gtsam.Marginals. Rows are grouped into swarms by
``row // id_space`` (a run of the simulator): one smoother per swarm, the ids of neighbours index
rows of the same swarm.

``CentralizedConfig.view`` other than ``swarm`` gives each UAV a graph of its own, with the same
states and fixes but only the ranges that UAV measured (``own-ranges``) or those and the ranges
of the UAVs it heard that epoch (``neighbourhood``), and reads that UAV's estimate from it: the
one-hop yardsticks between a node and the centre (docs/methods.md, "Where the gaps come from").
"""

from __future__ import annotations

import gtsam
import numpy as np

from . import _validation as v
from .config import KINEMATIC_SIGMA_M, CentralizedConfig
from .errors import FgRefineError
from .node import MODE_CODES, Candidates, SwarmStep

__all__ = ["CentralizedConfig", "CentralizedSwarm", "KINEMATIC_SIGMA_M", "HUBER_K"]

#: Levenberg-Marquardt iterations at most, per epoch and for the smoother (GTSAM's default is
#: 100; the window's problems converge in a few).
MAX_ITERATIONS = 50
#: Huber's threshold in sigmas: 95 % efficiency at the Gaussian (Huber 1964; the statistical
#: constant, not a value fitted here).
HUBER_K = 1.345


def _huber(base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K), base)


def _lm_params() -> gtsam.LevenbergMarquardtParams:
    """Levenberg-Marquardt to convergence: GTSAM's stopping rule (the cost's relative decrease
    below 1e-5, which leaves millimetres), at most MAX_ITERATIONS."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(MAX_ITERATIONS)
    return params


def _key(kind: str, step: int, uav: int, n: int) -> int:
    """The key of p (``kind='p'``) or v of ``uav`` at step k (of a swarm of n)."""
    return gtsam.symbol(kind, step * n + uav)


class _Swarm:
    """One swarm's fixed-lag smoother and, for ``smoothed()``, its whole graph."""

    def __init__(self, n: int, initial_position: np.ndarray, initial_covariance: np.ndarray,
                 config: CentralizedConfig, ego: int | None = None) -> None:
        self.n, self.config, self.step, self.time_s = n, config, 0, 0.0
        self.ego = ego  # None: the swarm's graph; else the UAV whose own view it is
        self.last_fix: dict[int, tuple] = {}  # UAV -> (step, time s, fix, covariance)
        self.lag = gtsam.BatchFixedLagSmoother(config.lag_s, _lm_params())
        self.all_factors = gtsam.NonlinearFactorGraph() if config.smoother else None
        self.all_values = gtsam.Values()  # every state's latest estimate (the smoother's start)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        self.speed = gtsam.noiseModel.Isotropic.Sigma(3, config.speed_sigma_mps)
        #: the UAVs with states at the current step (the heard view's grow as it hears them)
        self.present = [ego] if config.view.startswith("heard") else list(range(n))
        self.last_heard_s = {ego: 0.0}  # the heard view: UAV -> when its message came last
        for i in self.present:
            graph.add(gtsam.PriorFactorPoint3(_key("p", 0, i, n), initial_position[i],
                                              gtsam.noiseModel.Gaussian.Covariance(
                                                  initial_covariance[i])))
            graph.add(gtsam.PriorFactorPoint3(_key("v", 0, i, n), np.zeros(3), self.speed))
            values.insert(_key("p", 0, i, n), initial_position[i])
            values.insert(_key("v", 0, i, n), np.zeros(3))
        self.position = np.array(initial_position, dtype=float)
        self.velocity = np.zeros((n, 3))
        self._update(graph, values)

    def _update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        """The new factors and states into the smoother (Levenberg-Marquardt over the window);
        states older than the lag are marginalised into a prior on the ones after them."""
        self.lag.update(graph, values, {key: self.time_s for key in values.keys()})
        self.estimate = self.lag.calculateEstimate()
        if self.all_factors is not None:
            self.all_factors.push_back(graph)
            for key in self.estimate.keys():
                if self.all_values.exists(key):
                    self.all_values.update(key, self.estimate.atPoint3(key))
                else:
                    self.all_values.insert(key, self.estimate.atPoint3(key))

    @staticmethod
    def _origin(*keys: int) -> gtsam.Values:
        """Zero for each key: the point a linear factor on absolute values is linear about."""
        values = gtsam.Values()
        for key in keys:
            values.insert(key, np.zeros(3))
        return values

    def _motion(self, graph, values, dt: float) -> None:
        """The kinematic and acceleration factors into step k of every present UAV, and the
        predicted values."""
        n, k, cfg = self.n, self.step, self.config
        kin = gtsam.noiseModel.Isotropic.Sigma(3, KINEMATIC_SIGMA_M)
        accel = _huber(gtsam.noiseModel.Isotropic.Sigma(3, cfg.accel_sigma_mps2 * dt))
        eye = np.eye(3)
        for i in self.present:
            p0, p1 = _key("p", k - 1, i, n), _key("p", k, i, n)
            v0, v1 = _key("v", k - 1, i, n), _key("v", k, i, n)
            linear = gtsam.JacobianFactor(p0, -eye, v1, -dt * eye, p1, eye, np.zeros(3), kin)
            graph.add(gtsam.LinearContainerFactor(linear, self._origin(p0, v1, p1)))
            graph.add(gtsam.BetweenFactorPoint3(v0, v1, np.zeros(3), accel))
            values.insert(p1, self.position[i] + dt * self.velocity[i])
            values.insert(v1, self.velocity[i])

    def _measurements(self, graph, values, fix_available, fix_position, fix_covariance,
                      cand: Candidates, rows: slice, velocity, velocity_cov,
                      messages=()) -> None:
        """The fixes, ranges and velocity readings of this epoch (in one UAV's own view only the
        ranges its ``view`` names: :meth:`_rangers`); a fix is also the initial value of its
        UAV's position."""
        n, k, cfg = self.n, self.step, self.config
        unreported = gtsam.noiseModel.Isotropic.Sigma(3, cfg.unreported_sigma_m)
        ids, ranges, sigmas = cand.ids[rows], cand.range[rows], cand.sigma[rows]
        rangers = self._rangers(ids)
        present = set(self.present)
        fixes = self._fixes_seen(fix_available, fix_position, fix_covariance, rows, messages)
        for i in self.present:
            b = rows.start + i
            key = _key("p", k, i, n)
            if i in fixes:
                graph.add(self._fix_factor(i, *fixes[i], unreported))
                values.update(key, fixes[i][0])
            if velocity is not None and (not cfg.view.startswith("heard") or i == self.ego):
                graph.add(gtsam.PriorFactorPoint3(_key("v", k, i, n), velocity[b],
                                                  gtsam.noiseModel.Gaussian.Covariance(
                                                      velocity_cov[b])))
            if not rangers[i]:
                continue
            for slot in np.flatnonzero(ids[i] >= 0):
                j = int(ids[i, slot])
                if j not in present:
                    continue
                model = _huber(gtsam.noiseModel.Isotropic.Sigma(1, float(sigmas[i, slot])))
                graph.add(gtsam.RangeFactor3(key, _key("p", k, j, n), float(ranges[i, slot]),
                                             model))

    def _messages(self, cand: Candidates, rows: slice) -> list[tuple]:
        """The heard views' messages this epoch, as (sender, position, reported covariance
        (NaN: none), whether it is the sender's prediction rather than a fix): each a UAV's
        raw fix of this epoch (NaN: none). The ego's candidates are the UAVs it hears; with
        ``heard-neighbourhood`` each of them relays what it heard (its own candidates' row:
        their fixes, and its ranges to them)."""
        row = rows.start + self.ego
        senders = [row]
        if self.config.view == "heard-neighbourhood":
            senders += [rows.start + int(j) for j in cand.ids[row] if j >= 0]
        out = []
        for r in senders:
            predicted = cand.predicted(r)
            for c in np.flatnonzero(cand.ids[r] >= 0):
                cov = np.full((3, 3), np.nan) if cand.covariance is None else cand.covariance[r, c]
                out.append((int(cand.ids[r, c]), np.asarray(cand.position[r, c], dtype=float),
                            np.asarray(cov, dtype=float), bool(predicted[c])))
        return out

    def _fixes_seen(self, fix_available, fix_position, fix_covariance, rows: slice,
                    messages) -> dict:
        """UAV -> (fix, covariance) of this epoch that this graph holds: every UAV's own (the
        heard views: the ego's, and each message's raw fix, its covariance NaN where it
        reported none)."""
        if not self.config.view.startswith("heard"):
            return {i: (fix_position[rows.start + i], fix_covariance[rows.start + i])
                    for i in range(self.n) if fix_available[rows.start + i]}
        row = rows.start + self.ego
        seen = {self.ego: (fix_position[row], fix_covariance[row])} if fix_available[row] else {}
        for j, z, cov, predicted in messages:
            if (j in self.present and j not in seen and j != self.ego and np.isfinite(z).all()
                    and not predicted):
                seen[j] = (z, cov)
        return seen

    def _fix_factor(self, i: int, z: np.ndarray, cov: np.ndarray,
                    unreported) -> gtsam.NonlinearFactor:
        """UAV i's fix z at this step, Huber. White fixes (or a fix that starts a regime: the
        first, or one whose reported covariance changed): a prior N(z, Sigma). With a
        Gauss-Markov error of time constant tau, b_k = r b_{k-m} + w, r = exp(-age / tau), w ~
        N(0, (1 - r^2) Sigma), m steps (age seconds) after the regime's last fix z', the fix
        given the past is p_k - r p_{k-m} = z - r z' + w: a linear factor on the two positions
        (exact: the process is Markov, so this chain of conditionals is the fixes' joint
        likelihood). A last fix older than the smoother's window starts a regime too."""
        n, k, cfg = self.n, self.step, self.config
        key = _key("p", k, i, n)
        last = self.last_fix.get(i)
        self.last_fix[i] = (k, self.time_s, z.copy(), cov.copy())
        reported = not np.isnan(cov).any()
        if (cfg.fix_correlation_s == 0.0 or not reported or last is None
                or not np.array_equal(last[3], cov) or self.time_s - last[1] >= cfg.lag_s):
            model = gtsam.noiseModel.Gaussian.Covariance(cov) if reported else unreported
            return gtsam.PriorFactorPoint3(key, z, _huber(model))
        r = float(np.exp(-(self.time_s - last[1]) / cfg.fix_correlation_s))
        rhs = z - r * last[2]
        jac = [-r * np.eye(3), np.eye(3)]

        def error(this, values, jacobians):
            if jacobians is not None:
                jacobians[0], jacobians[1] = jac
            keys = this.keys()
            return values.atPoint3(keys[1]) - r * values.atPoint3(keys[0]) - rhs

        noise = gtsam.noiseModel.Gaussian.Covariance((1.0 - r * r) * cov)
        return gtsam.CustomFactor(_huber(noise), [_key("p", last[0], i, n), key], error)

    def _rangers(self, ids: np.ndarray) -> np.ndarray:
        """(n,) whose ranges this graph holds: everyone's (the swarm's graph), the ego's
        (``own-ranges``, ``heard``), or the ego's and those of the UAVs it heard this epoch
        (``neighbourhood``, ``heard-neighbourhood``: the ones they relay); ``ids`` (n, C) the
        swarm's candidates."""
        if self.ego is None:
            return np.ones(self.n, dtype=bool)
        rangers = np.zeros(self.n, dtype=bool)
        rangers[self.ego] = True
        if self.config.view in ("neighbourhood", "heard-neighbourhood"):
            rangers[ids[self.ego][ids[self.ego] >= 0]] = True
        return rangers

    def advance(self, dt: float, fix_available, fix_position, fix_covariance,
                cand: Candidates, rows: slice, velocity, velocity_cov):
        """One epoch: its factors into the smoother; (position (n, 3), covariance (n, 3, 3)),
        the covariance from gtsam.Marginals of the window's graph (the heard view: the ego's
        only, NaN for the others)."""
        self.step += 1
        self.time_s += dt
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        heard = self.config.view.startswith("heard")
        messages = self._messages(cand, rows) if heard else []
        newcomers = self._admit(messages) if heard else {}
        self._motion(graph, values, dt)
        for j, (z, predicted) in newcomers.items():  # states from this step on, at z
            key = _key("p", self.step, j, self.n)
            values.insert(key, z)
            values.insert(_key("v", self.step, j, self.n), np.zeros(3))
            graph.add(gtsam.PriorFactorPoint3(_key("v", self.step, j, self.n), np.zeros(3),
                                              self.speed))
            if predicted is not None:  # a sender without a fix: its prediction, once
                graph.add(gtsam.PriorFactorPoint3(key, z, _huber(
                    gtsam.noiseModel.Gaussian.Covariance(predicted))))
        self.present = sorted([*self.present, *newcomers])
        self._measurements(graph, values, fix_available, fix_position, fix_covariance, cand,
                           rows, velocity, velocity_cov, messages)
        self._update(graph, values)
        marginals = gtsam.Marginals(self.lag.getFactors(), self.estimate)
        n, k = self.n, self.step
        cov = np.full((n, 3, 3), np.nan)
        for i in self.present:
            self.position[i] = self.estimate.atPoint3(_key("p", k, i, n))
            self.velocity[i] = self.estimate.atPoint3(_key("v", k, i, n))
            if not heard or i == self.ego:
                cov[i] = marginals.marginalCovariance(_key("p", k, i, n))
        return self.position.copy(), cov

    def _admit(self, messages) -> dict[int, tuple]:
        """The heard views' UAVs this epoch, from its ``messages`` (:meth:`_messages`): one heard
        for the first time, or again after ``lag_s`` unheard, with a position is a newcomer;
        one unheard for ``lag_s`` gets no new states (the smoother marginalises its old ones).
        Returns the newcomers, each with its message's position and, for a prediction, its
        covariance (a prior once; None for a fix, which its fix factor carries); ``present``
        keeps the others that stay."""
        ego = self.ego
        newcomers = {}
        for j, z, cov, predicted in messages:
            self.last_heard_s[j] = self.time_s
            if j != ego and j not in self.present and j not in newcomers and np.isfinite(z).all():
                newcomers[j] = (z, cov if predicted else None)
        self.present = [i for i in self.present
                        if i == ego or self.time_s - self.last_heard_s[i] < self.config.lag_s]
        return newcomers

    def smoothed(self) -> tuple[np.ndarray, np.ndarray]:
        """(position (K, n, 3), covariance (K, n, 3, 3)) of epochs 1..K given all of them."""
        est = gtsam.LevenbergMarquardtOptimizer(self.all_factors, self.all_values,
                                                _lm_params()).optimize()
        marginals = gtsam.Marginals(self.all_factors, est)
        n, steps = self.n, self.step
        pos, cov = np.empty((steps, n, 3)), np.empty((steps, n, 3, 3))
        for k in range(1, steps + 1):
            for i in range(n):
                pos[k - 1, i] = est.atPoint3(_key("p", k, i, n))
                cov[k - 1, i] = marginals.marginalCovariance(_key("p", k, i, n))
        return pos, cov


class CentralizedSwarm:
    """Every row's state estimated jointly, one fixed-lag smoother per swarm of ``id_space``
    rows.

    Parameters
    ----------
    config : CentralizedConfig (None: the defaults).
    initial_position (B, 3), initial_covariance (B, 3, 3) : every row's state before the first
        epoch; B a multiple of ``id_space``.
    id_space : the UAVs of one swarm; candidate ids are UAV indices within the row's swarm.
    default_dt_s : the step length when ``now`` is not given (s).
    """

    def __init__(self, config: CentralizedConfig | None, initial_position, initial_covariance,
                 id_space: int, default_dt_s: float = 1.0) -> None:
        config = CentralizedConfig() if config is None else config
        if not isinstance(config, CentralizedConfig):
            raise FgRefineError(f"config must be a CentralizedConfig or None, got {config!r}")
        v.integer("id_space", id_space, low=1)
        v.real("default_dt_s", default_dt_s, low=0.0, low_open=True)
        position = np.asarray(initial_position, dtype=float)
        covariance = np.asarray(initial_covariance, dtype=float)
        b = position.shape[0]
        if position.shape != (b, 3) or covariance.shape != (b, 3, 3) or b % id_space:
            raise FgRefineError(f"initial_position must be (B, 3) and initial_covariance "
                                f"(B, 3, 3) with B a multiple of id_space={id_space}, got "
                                f"{position.shape} and {covariance.shape}")
        if not (np.isfinite(position).all() and np.isfinite(covariance).all()):
            raise FgRefineError("the centre needs a finite initial state for every row")
        self.config, self.n, self.default_dt_s = config, id_space, default_dt_s
        egos = [None] if config.view == "swarm" else range(id_space)
        # per swarm, its graphs: one, or (a UAV's own view) one per UAV, its row read from it
        self.swarms = [[_Swarm(id_space, position[s:s + id_space], covariance[s:s + id_space],
                               config, ego) for ego in egos] for s in range(0, b, id_space)]
        self.b, self.now = b, None

    def _dt(self, now: float | None) -> float:
        if now is None or self.now is None:
            dt = self.default_dt_s
        else:
            dt = float(now) - self.now
            if not dt > 0.0:
                raise FgRefineError(f"now must increase from step to step, got {now!r} after "
                                    f"{self.now!r}")
        self.now = None if now is None else float(now)
        return dt

    def step(self, fix_available, fix_position, fix_covariance, cand: Candidates,
             now: float | None = None, velocity=None, velocity_cov=None) -> SwarmStep:
        """One epoch of every swarm: rows with a fix add it (a NaN covariance: reported none),
        each row's candidates add their ranges to the rows they name (their reported positions
        are not read, but in the ``heard`` view, where they are the neighbours' raw fixes and
        only a UAV's own fix is its own). The result has the fields of a node's SwarmStep:
        every range enters (selected, weight 1), no trust checks anyone (``checked`` is
        empty), no own-fix test (the kernels down-weight a bad fix or range)."""
        dt = self._dt(now)
        fix_available = np.asarray(fix_available, dtype=bool)
        position, covariance = np.empty((self.b, 3)), np.empty((self.b, 3, 3))
        for s, graphs in enumerate(self.swarms):
            rows = slice(s * self.n, (s + 1) * self.n)
            for graph in graphs:
                pos, cov = graph.advance(dt, fix_available, fix_position, fix_covariance, cand,
                                         rows, velocity, velocity_cov)
                mine = slice(None) if graph.ego is None else slice(graph.ego, graph.ego + 1)
                position[rows][mine], covariance[rows][mine] = pos[mine], cov[mine]
        return self._result(position, covariance, fix_available, cand)

    def _result(self, position, covariance, fix_available, cand: Candidates) -> SwarmStep:
        used = cand.ids >= 0
        b, width = used.shape
        mode = np.where(fix_available, MODE_CODES["fix"], MODE_CODES["loss"])
        none = np.zeros((b, width), dtype=bool)
        unchecked = np.full((b, 1), -1, dtype=np.int64)  # no trust: nobody is checked
        return SwarmStep(position, covariance, mode, position.copy(), covariance.copy(),
                         cand.ids.copy(), used.astype(float), none, used, used.sum(1),
                         np.ones(b, dtype=np.int64), np.ones(b, dtype=bool), np.zeros(b),
                         unchecked, np.zeros((b, 1), dtype=bool), np.zeros(b, dtype=bool))

    def smoothed(self) -> tuple[np.ndarray, np.ndarray]:
        """(position (T, B, 3), covariance (T, B, 3, 3)) of every epoch stepped so far given all
        of them (needs ``CentralizedConfig(smoother=True)``)."""
        if not self.config.smoother:
            raise FgRefineError("smoothed() needs CentralizedConfig(smoother=True)")
        parts = [graphs[0].smoothed() for graphs in self.swarms]
        return (np.concatenate([p[0] for p in parts], axis=1),
                np.concatenate([p[1] for p in parts], axis=1))

