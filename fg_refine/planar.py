"""Odometry-aided planar localisation against surveyed UWB beacons, with the beacons' range
errors estimated online: a ground robot's body-frame odometry (distance and heading change) and
its ranges, solved on GTSAM.

States: a Pose2 x_k (x, y, heading) at every range's time, and per beacon b a calibration
c_b = (o_b, s_b), its range offset (m) and scale error. Factors:

* PriorFactorPose2 on the first pose (where the robot starts);
* BetweenFactorPose2 between consecutive poses: the odometry since the last range, composed in
  the body frame (each increment applies half its heading change, moves, then the other half);
  its noise, per axis of the earlier pose's frame, grows with the distance D and the number of
  increments n: sigma_along = a D, sigma_lateral = l D, sigma_heading = sqrt(n) g + h D;
* a range factor r = (1 + s_b) ||t(x_k) - beacon_b|| + o_b + noise, sigma_r, inside a Huber
  kernel (a blocked path reads long);
* PriorFactorVector on each c_b: N(0, diag(offset_prior_m^2, scale_prior^2)).

GTSAM's IncrementalFixedLagSmoother (iSAM2 over the last ``lag_s`` seconds; older poses are
marginalised, the calibrations stay in the window) gives after every range the estimate of the
current pose from what was measured up to then: causal.

Every constant is a sensor spec, not a fit (the Plaza recording's heading changes equal its
truth's, so a heading noise fitted there would go to zero): PlanarConfig says which.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import _validation as v
from .errors import FgRefineError

__all__ = ["PlanarConfig", "OdometrySpec", "UwbSpec", "PlanarNode", "PlanarEstimate",
           "compose_odometry"]


#: The UWB range model's constants (UwbSpec): the radios' specified ranging accuracy (m), the
#: ranges in the online noise estimate, GTSAM's Huber threshold (sigmas), and the priors of an
#: uncalibrated radio's offset (m) and scale error.
UWB_SIGMA_SPEC_M = 0.3
NOISE_WINDOW = 100
HUBER_K = 1.345
OFFSET_PRIOR_M = 2.0
SCALE_PRIOR = 0.05


class _Spec:
    """Every field a finite real > 0 (noise_window an integer >= 1)."""

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:  # type: ignore[attr-defined]
            if name == "noise_window":
                v.integer(f"{type(self).__name__}.{name}", getattr(self, name), low=1)
            elif not isinstance(getattr(self, name), _Spec):
                v.real(f"{type(self).__name__}.{name}", getattr(self, name), low=0.0,
                       low_open=True)


@dataclass(frozen=True)
class OdometrySpec(_Spec):
    """Odometry noise. along_per_m, lateral_per_m: position noise per metre travelled, along
    and across the motion (a wheel odometer's slip: 2 % and 1 %); heading_per_step_rad,
    heading_per_m_rad: heading noise per increment (a MEMS gyro's noise over one sample,
    0.005 rad) and per metre (wheel-slip steering, 0.01 rad)."""

    along_per_m: float = 0.02
    lateral_per_m: float = 0.01
    heading_per_step_rad: float = 0.005
    heading_per_m_rad: float = 0.01


@dataclass(frozen=True)
class UwbSpec(_Spec):
    """The range model. range_sigma_m: the ranging noise the radios specify (0.3 m), the floor
    of the sigma in use, which is estimated online from the residuals at the estimate (1.4826
    times their median absolute value over the last ``noise_window`` ranges, a robust standard
    deviation), so radios noisier than their spec are not over-trusted; huber_k: the kernel's
    threshold in sigmas (GTSAM's default); offset_prior_m, scale_prior: the calibration priors
    (an uncalibrated radio's antenna delay gives offsets of metres, its clock scale errors of
    per cent), estimated online."""

    range_sigma_m: float = UWB_SIGMA_SPEC_M
    noise_window: int = NOISE_WINDOW
    huber_k: float = HUBER_K
    offset_prior_m: float = OFFSET_PRIOR_M
    scale_prior: float = SCALE_PRIOR


@dataclass(frozen=True)
class PlanarConfig(_Spec):
    """The planar model's specs (module docstring): ``odometry``, ``uwb``, the prior on the
    start pose (``start_sigma_m``, ``start_heading_rad``) and the smoother's window
    ``lag_s`` (s)."""

    odometry: OdometrySpec = field(default_factory=OdometrySpec)
    uwb: UwbSpec = field(default_factory=UwbSpec)
    start_sigma_m: float = 0.1
    start_heading_rad: float = 0.05
    lag_s: float = 10.0

    def __post_init__(self) -> None:
        v.instance("PlanarConfig.odometry", self.odometry, OdometrySpec)
        v.instance("PlanarConfig.uwb", self.uwb, UwbSpec)
        super().__post_init__()


@dataclass(frozen=True)
class PlanarEstimate:
    """The current pose: position (2,) m, heading rad, covariance (3, 3) of (x, y, heading) in
    the body frame (GTSAM's Pose2 tangent), time s."""

    position: np.ndarray
    heading: float
    covariance: np.ndarray
    time_s: float


def compose_odometry(increments: np.ndarray) -> np.ndarray:
    """(dx, dy, dheading) in the frame of the first pose after odometry increments (n, 2):
    distance m and heading change rad each; midpoint heading per increment."""
    x = y = th = 0.0
    for d, dth in increments:
        th += 0.5 * dth
        x += d * math.cos(th)
        y += d * math.sin(th)
        th += 0.5 * dth
    return np.array([x, y, th])


class PlanarNode:
    """The smoother of the module docstring for one robot.

    Parameters: ``beacons`` {id: (x, y)} m, the start ``pose`` (x, y, heading) at ``time_s``,
    ``config`` (None: PlanarConfig()). Feed :meth:`odometry` increments as they come and call
    :meth:`range` for each range; it returns the estimate of the pose at that time.
    """

    def __init__(self, beacons, pose, time_s: float, config: PlanarConfig | None = None) -> None:
        import gtsam

        self.config = config or PlanarConfig()
        if not isinstance(self.config, PlanarConfig):
            raise FgRefineError(f"config must be a PlanarConfig, got {config!r}")
        self.beacons = {b: np.array([v.real(f"beacons[{b}]", x), v.real(f"beacons[{b}]", y)])
                        for b, (x, y) in dict(beacons).items()}
        start = np.array(pose, dtype=float)
        if start.shape != (3,) or not np.all(np.isfinite(start)):
            raise FgRefineError(f"pose must be (x, y, heading), finite, got {pose!r}")
        self.time_s = v.time_s("time_s", time_s)
        params = gtsam.ISAM2Params()
        self._smoother = gtsam.IncrementalFixedLagSmoother(self.config.lag_s, params)
        self._k = 0
        self._pending: list[tuple[float, float]] = []
        self._calib = {b: gtsam.symbol("c", n) for n, b in enumerate(self.beacons)}
        self._residuals: list[float] = []
        self.range_sigma_m = self.config.uwb.range_sigma_m
        self._started = {b: False for b in self.beacons}
        c = self.config
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        graph.add(gtsam.PriorFactorPose2(self._key(0), gtsam.Pose2(*start),
                                         gtsam.noiseModel.Diagonal.Sigmas(np.array(
                                             [c.start_sigma_m, c.start_sigma_m,
                                              c.start_heading_rad]))))
        values.insert(self._key(0), gtsam.Pose2(*start))
        self._update(graph, values, [self._key(0)])

    @staticmethod
    def _key(k: int) -> int:
        import gtsam

        return gtsam.symbol("x", k)

    def odometry(self, distance_m: float, heading_change_rad: float) -> None:
        """One body-frame odometry increment since the previous one (m, rad)."""
        d = v.real("distance_m", distance_m, low=0.0, high=v.MAX_COORDINATE_M)
        th = v.real("heading_change_rad", heading_change_rad, low=-math.pi, high=math.pi)
        self._pending.append((d, th))

    def _between(self):
        """The odometry factor's measurement and noise from the pending increments."""
        import gtsam

        c = self.config.odometry
        inc = np.array(self._pending).reshape(-1, 2)
        dist = float(inc[:, 0].sum())
        n = len(inc)
        sig = np.array([c.along_per_m * dist, c.lateral_per_m * dist,
                        math.sqrt(n) * c.heading_per_step_rad + c.heading_per_m_rad * dist])
        # a floor so that a standstill still has a (tiny) motion model
        sig = np.maximum(sig, [1e-3, 1e-3, c.heading_per_step_rad])
        return gtsam.Pose2(*compose_odometry(inc)), gtsam.noiseModel.Diagonal.Sigmas(sig)

    def range(self, time_s: float, beacon, range_m: float) -> PlanarEstimate:
        """Add the pose at ``time_s`` (after the pending odometry) and the range to ``beacon``;
        return the pose estimate then."""
        import gtsam

        t = v.time_s("time_s", time_s)
        if t < self.time_s:
            raise FgRefineError(f"time_s = {t!r} is before the previous range's "
                                f"{self.time_s!r} s; time must not run backwards")
        if beacon not in self.beacons:
            raise FgRefineError(f"beacon {beacon!r} is not one of {sorted(self.beacons)}")
        r = v.real("range_m", range_m, low=0.0, high=v.MAX_COORDINATE_M)
        self.time_s = t
        prev, key = self._key(self._k), self._key(self._k + 1)
        odo, noise = self._between()
        self._pending = []
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        graph.add(gtsam.BetweenFactorPose2(prev, key, odo, noise))
        values.insert(key, self._values.atPose2(prev).compose(odo))
        calib = self._calib[beacon]
        if not self._started[beacon]:
            c = self.config.uwb
            graph.add(gtsam.PriorFactorVector(calib, np.zeros(2), gtsam.noiseModel.Diagonal
                                              .Sigmas(np.array([c.offset_prior_m,
                                                                c.scale_prior]))))
            values.insert(calib, np.zeros(2))
            self._started[beacon] = True
        graph.add(self._range_factor(key, calib, self.beacons[beacon], r))
        self._k += 1
        self._update(graph, values, [key, *[self._calib[b] for b, s in self._started.items()
                                            if s]])
        out = self.estimate()
        self._learn_noise(out.position, beacon, r)
        return out

    def residual(self, position, beacon, range_m: float) -> float:
        """r - (1 + s_b) ||position - beacon|| - o_b with the calibration estimated now (m)."""
        offset, scale = self.calibration()[beacon]
        return range_m - (1.0 + scale) * float(np.hypot(*(position - self.beacons[beacon]))) \
            - offset

    def _learn_noise(self, position, beacon, range_m: float) -> None:
        """The range sigma in use: max(spec, 1.4826 median |residual|) over the window."""
        c = self.config.uwb
        self._residuals.append(abs(self.residual(position, beacon, range_m)))
        del self._residuals[:-c.noise_window]
        self.range_sigma_m = max(c.range_sigma_m, 1.4826 * float(np.median(self._residuals)))

    def _range_factor(self, pose_key: int, calib_key: int, beacon: np.ndarray, r: float):
        """r = (1 + s) ||t(x) - beacon|| + o: a CustomFactor with analytic Jacobians."""
        import gtsam

        noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(self.config.uwb.huber_k),
            gtsam.noiseModel.Isotropic.Sigma(1, self.range_sigma_m))

        def error(this, values, jacobians):
            pose = values.atPose2(this.keys()[0])
            o, s = values.atVector(this.keys()[1])
            d = np.array([pose.x(), pose.y()]) - beacon
            dist = max(float(np.hypot(*d)), 1e-9)
            if jacobians is not None:
                u = d / dist
                rot = pose.rotation().matrix()  # d t / d (body xy) = R
                jacobians[0] = np.array([[*((1.0 + s) * (u @ rot)), 0.0]])
                jacobians[1] = np.array([[1.0, dist]])
            return np.array([(1.0 + s) * dist + o - r])

        return gtsam.CustomFactor(noise, [pose_key, calib_key], error)

    def _update(self, graph, values, keys) -> None:
        import gtsam

        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        for key in keys:
            stamps.insert((key, self.time_s))
        self._smoother.update(graph, values, stamps)
        self._values = self._smoother.calculateEstimate()  # read once per update

    def estimate(self) -> PlanarEstimate:
        """The estimate of the latest pose."""
        key = self._key(self._k)
        pose = self._values.atPose2(key)
        cov = np.asarray(self._smoother.marginalCovariance(key), dtype=float)
        return PlanarEstimate(np.array([pose.x(), pose.y()]), float(pose.theta()),
                              0.5 * (cov + cov.T), self.time_s)

    def calibration(self) -> dict:
        """{beacon: (offset m, scale)} as estimated so far (beacons not ranged yet: absent)."""
        return {b: tuple(float(x) for x in self._values.atVector(self._calib[b]))
                for b, s in self._started.items() if s}
