"""Validated configuration of the refinement (Algorithm 1), trust (Algorithm 3), the motion model
and the per-UAV node (Algorithm 2, neighbour selection).

Each class has ``paper()``: the settings of the published method (paper-scenario.md). The class
defaults are this toolkit's current default method. Invalid values raise
:class:`~fg_refine.errors.FgRefineError` naming the field, and so does a field set away from its
default where the rest of the configuration makes it do nothing (an inert knob): the message says
which setting it would need.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields, replace
from typing import ClassVar

from . import _validation as v
from .errors import FgRefineError
from .planar import OFFSET_PRIOR_M

__all__ = ["KERNELS", "COVARIANCE_RULES", "NEIGHBOUR_UNCERTAINTY", "RESIDUAL_SCALES",
           "FLAG_RULES", "WEIGHT_RULES", "TRUST_REFERENCES", "FUSIONS", "FIX_CORRELATIONS",
           "BROADCASTS", "MOTION_MODELS", "RefineConfig", "TrustConfig",
           "NodeConfig", "IntegrityConfig", "Static", "RandomWalk", "ConstantVelocity",
           "MotionModel", "CentralizedConfig", "CENTRALIZED_VIEWS", "KINEMATIC_SIGMA_M",
           "JointConfig", "JOINT_FIX_CORRELATIONS"]

#: Robust kernels and their default parameter (in units of the whitened residual, i.e. sigmas).
KERNELS: dict[str, float | None] = {"none": None, "huber": 1.345, "cauchy": 2.3849,
                                    "tukey": 4.6851}

#: The per-axis sigma (m) given to a fix reported without a covariance, by the centre and the
#: joint node (the default's ``unreported_variance_m2`` is its square): a judgement, not a fit.
UNREPORTED_SIGMA_M = 10.0

#: ``damped``: Sigma^ = (H + eps I)^-1 with H the normal matrix of the last linearisation
#: (Algorithm 1 line 13, the published rule). ``marginal``: Sigma^ = H(p^)^-1, the marginal
#: covariance of x at the returned estimate (neighbour positions held fixed), no damping.
COVARIANCE_RULES = ("damped", "marginal")

#: Line search: at most this many halvings of a Gauss-Newton step (down to 2^-10 of it).
MAX_HALVINGS = 10
#: Line search: a step is accepted when cost <= (1 + COST_RTOL) * current cost, so that rounding
#: near the optimum (cost differences of a few ulps) never rejects a step.
COST_RTOL = 1e-12

#: How a neighbour's own uncertainty enters its range factor (RefineConfig.neighbour_uncertainty):
#: ``exact`` (published) or ``inflate`` (its covariance on the line of sight added to the range
#: variance).
NEIGHBOUR_UNCERTAINTY = ("exact", "inflate")

#: How the prior and the range information combine (RefineConfig.fusion): ``independent``
#: (published) adds them; ``covariance_intersection`` takes w Lambda_p + (1 - w) Lambda_r with
#: the w that minimises the determinant of the covariance (fg_refine.ci), consistent whatever
#: their correlation; ``split_intersection`` (split covariance intersection) separates from each
#: side the part of its covariance that comes from information the other cannot have seen
#: (this and the last epoch's fixes and range noise; fg_refine.ci), adds those parts as
#: independent and intersects only the rest.
FUSIONS = ("independent", "covariance_intersection", "split_intersection")

#: What a node broadcasts (NodeConfig.broadcast): ``refined`` (published), the refined state of
#: the epoch; ``predicted``, that state carried by the motion model to the next epoch, when its
#: neighbours will use it (ConstantVelocity only).
BROADCASTS = ("refined", "predicted")

#: How a fix's error evolves in the constant-velocity filter (ConstantVelocity.fix_correlation):
#: ``estimated`` carries it as a first-order Gauss-Markov state whose lag-one correlation the
#: node estimates online from its own fixes (fg_refine.fixerror); ``white`` takes every fix's
#: error as independent of the last (the published model).
FIX_CORRELATIONS = ("estimated", "white")

#: How Algorithm 3 normalises a range residual (TrustConfig.residual_scale). ``range``
#: (published): eps = |r| / sigma_d. ``full``: eps = |r| / sqrt(sigma_d^2 + u^T (Sigma_j +
#: Sigma_ref) u), counting the neighbour's reported covariance and the uncertainty of the
#: reference position itself, so that a weak own fix does not make honest neighbours look
#: inconsistent.
RESIDUAL_SCALES = ("range", "full")

#: When Algorithm 3 flags a neighbour (TrustConfig.flag_rule): ``score`` (published, while the
#: smoothed score sbar < s_min) or ``nis`` (while the smoothed squared residual nbar exceeds
#: nis_limit, or the smoothed signed residual |mbar| exceeds mean_limit); the formulas are in
#: fg_refine.trust.
FLAG_RULES = ("score", "nis")

#: How trust turns into a range factor's weight omega (TrustConfig.weight_rule).
WEIGHT_RULES = ("quality_score", "gate")

#: What Algorithm 3 checks each range against (TrustConfig.reference): ``fix`` (published: the
#: fix as reported when there is one and it is not suspect, else the prior) or ``prior`` (the
#: prior of Algorithm 2 always: the fix fused with the motion model's prediction, with its
#: covariance, i.e. the best estimate the node has before the ranges).
TRUST_REFERENCES = ("fix", "prior")


class _Validated:
    """Shared ``replace`` and the inert-knob check for the frozen configs below."""

    def replace(self, **changes):
        names = {f.name for f in fields(self)}  # type: ignore[arg-type]
        unknown = sorted(set(changes) - names)
        if unknown:
            raise FgRefineError(
                f"{type(self).__name__} has no field {unknown[0]!r}; fields are {sorted(names)}"
            )
        return replace(self, **changes)  # type: ignore[type-var]

    def _positive(self) -> None:
        """Every field a finite real > 0 (the motion models' speeds, accelerations, times)."""
        for f in fields(self):  # type: ignore[arg-type]
            v.real(f"{type(self).__name__}.{f.name}", getattr(self, f.name), low=0.0,
                   low_open=True)

    def _refuse_inert(self, inert: dict[str, str], neutral: dict | None = None) -> None:
        """Raise for a field of ``inert`` (name -> why it does nothing here) whose value is not
        its neutral one: ``neutral[name]`` where the field has a value that means "off", else
        its default."""
        neutral = neutral or {}
        for f in fields(self):  # type: ignore[arg-type]
            if f.name not in inert:
                continue
            off = neutral.get(f.name, f.default)
            if off is not MISSING and getattr(self, f.name) != off:
                raise FgRefineError(
                    f"{type(self).__name__}.{f.name} = {getattr(self, f.name)!r} does nothing "
                    f"here: {inert[f.name]}; set it to {off!r}")


@dataclass(frozen=True)
class RefineConfig(_Validated):
    """Gauss-Newton refinement of one UAV's position (Algorithm 1).

    Fields
    ------
    max_iterations : I, the iteration limit (>= 1).
    step_tolerance_m : stop once ||Delta||_2 < this (metres, > 0).
    damping : eps >= 0, added to the normal matrix in every step, (H + eps I) Delta = -g,
        and (for the ``damped`` rule) to the covariance.
    prior_jitter_m2 : added to the prior covariance diagonal before inversion, (Sigma~ + j I)^-1.
    kernel : robust kernel on the range factors: ``none``, ``huber``, ``cauchy`` or ``tukey``
        (GTSAM's mEstimators; the batched solver applies the same weights).
    kernel_param : the kernel's threshold in sigmas; None takes the kernel's default (KERNELS).
    covariance_rule : ``damped`` or ``marginal`` (see COVARIANCE_RULES).
    coincident_tol_m : a neighbour closer than this to the iterate is skipped in that step (its
        range Jacobian is undefined there).
    keep_best : on a solve that does not converge, return the lowest-cost iterate (True) or the
        last finite one (False, the published rule).
    line_search : halve a Gauss-Newton step until the cost does not increase (backtracking), so
        weak, flat priors cannot make the iteration oscillate. The published step has none.
    neighbour_uncertainty : ``exact`` (published): a neighbour's reported position is taken as
        exact. ``inflate``: its reported covariance Sigma_j, projected on the line of sight u
        (from the neighbour to the prior mean), is added to the range variance:
        sigma'^2 = sigma_d^2 + u^T Sigma_j u.
    unreported_variance_m2 : for ``inflate``, the variance given to a neighbour that reports no
        covariance (0: it stays exact, which favours exactly the neighbours that say least).
    fusion : ``independent``, ``covariance_intersection`` or ``split_intersection`` (see
        FUSIONS); the two intersections need the ``marginal`` rule without damping, the split
        one also ``inflate`` (it splits the neighbours' reported covariances).
    """

    max_iterations: int = 20
    step_tolerance_m: float = 1e-6
    damping: float = 0.0
    prior_jitter_m2: float = 0.0
    kernel: str = "none"
    kernel_param: float | None = None
    covariance_rule: str = "marginal"
    coincident_tol_m: float = 1e-8
    keep_best: bool = True
    line_search: bool = True
    neighbour_uncertainty: str = "inflate"
    unreported_variance_m2: float = 0.0
    fusion: str = "independent"

    def __post_init__(self) -> None:
        v.integer("RefineConfig.max_iterations", self.max_iterations, low=1)
        v.real("RefineConfig.step_tolerance_m", self.step_tolerance_m, low=0.0, low_open=True)
        v.real("RefineConfig.damping", self.damping, low=0.0)
        v.real("RefineConfig.prior_jitter_m2", self.prior_jitter_m2, low=0.0)
        v.choice("RefineConfig.kernel", self.kernel, tuple(KERNELS))
        if self.kernel_param is not None:
            v.real("RefineConfig.kernel_param", self.kernel_param, low=0.0, low_open=True)
        v.choice("RefineConfig.covariance_rule", self.covariance_rule, COVARIANCE_RULES)
        v.real("RefineConfig.coincident_tol_m", self.coincident_tol_m, low=0.0, low_open=True)
        v.choice("RefineConfig.neighbour_uncertainty", self.neighbour_uncertainty,
                 NEIGHBOUR_UNCERTAINTY)
        v.real("RefineConfig.unreported_variance_m2", self.unreported_variance_m2, low=0.0)
        v.boolean("RefineConfig.keep_best", self.keep_best)
        v.boolean("RefineConfig.line_search", self.line_search)
        v.choice("RefineConfig.fusion", self.fusion, FUSIONS)
        if self.fusion != "independent" and (
                self.covariance_rule != "marginal" or self.damping != 0.0):
            raise FgRefineError(f"RefineConfig.fusion={self.fusion!r} needs "
                                "covariance_rule='marginal' and damping=0, got "
                                f"{self.covariance_rule!r}, {self.damping!r}")
        if self.fusion == "split_intersection" and self.neighbour_uncertainty != "inflate":
            raise FgRefineError("RefineConfig.fusion='split_intersection' needs "
                                "neighbour_uncertainty='inflate' (it splits the neighbours' "
                                f"covariances), got {self.neighbour_uncertainty!r}")
        inert = {}
        if self.kernel == "none":
            inert["kernel_param"] = "kernel='none' has no threshold"
        if self.neighbour_uncertainty == "exact":
            inert["unreported_variance_m2"] = "it is read by neighbour_uncertainty='inflate'"
        self._refuse_inert(inert, {"kernel_param": None, "unreported_variance_m2": 0.0})

    @property
    def kernel_threshold(self) -> float | None:
        """The kernel parameter in force (None for ``kernel='none'``)."""
        if self.kernel == "none":
            return None
        return self.kernel_param if self.kernel_param is not None else KERNELS[self.kernel]

    @classmethod
    def paper(cls) -> RefineConfig:
        """The published step: I = 6, ||Delta|| < 1e-4 m, eps = 1e-3 in every step and in the
        covariance (H + 1e-3 I)^-1, prior (Sigma~ + 1e-6 I)^-1, plain least squares."""
        return cls(max_iterations=6, step_tolerance_m=1e-4, damping=1e-3, prior_jitter_m2=1e-6,
                   kernel="none", covariance_rule="damped", keep_best=False, line_search=False,
                   neighbour_uncertainty="exact", fusion="independent")


@dataclass(frozen=True)
class TrustConfig(_Validated):
    """Range-consistency trust (Algorithm 3); the formulas are in :mod:`fg_refine.trust`.

    Fields
    ------
    enabled : False gives the "no trust" arm: nothing is checked or flagged, omega = q
        (``quality_score``) or 1 (``gate``); only ``weight_rule`` then matters.
    lam : lambda > 0, the residual scale of s = exp(-eps^2 / (2 lambda^2)) (eps in sigmas).
    eta : the EMA memory of sbar in [0, 1): sbar(t) = eta sbar(t-1) + (1 - eta) s(t).
    s_min : the ``score`` rule flags while sbar < s_min, in [0, 1].
    initial : sbar before a neighbour's first check, in [0, 1].
        (lam, eta and initial make sbar, which only the ``score`` flag rule and the
        ``quality_score`` weight rule read.)
    residual_scale : ``range`` (published) or ``full`` (see RESIDUAL_SCALES).
    flag_rule : ``score`` (published) or ``nis`` (see FLAG_RULES).
    nis_eta : the memory of nbar and mbar in [0, 1) (``nis`` rule).
    nis_limit : flag while nbar > nis_limit (``nis`` rule, > 0; nbar is 1 on average for an
        honest neighbour whose residual scale is right).
    mean_limit : the ``nis`` rule also flags while |mbar| > mean_limit (> 0; inf turns the
        test off). With ``residual_scale = "range"`` no covariance is counted.
    mean_floor_m : the mean test flags only while the bias it sees is also at least this many
        metres, |mbar| x this epoch's scale >= mean_floor_m (>= 0; 0: any size).
    weight_rule : ``quality_score`` (published): omega = q sbar, 0 while flagged. ``gate``:
        omega = 1, 0 while flagged: trust only decides whether a range enters, and how much it
        says is left to its variance.
    reference : p_ref, the position each range is checked against, and its covariance:
        ``fix`` (published) or ``prior`` (see TRUST_REFERENCES). With a static motion model the
        two are the same whenever there is a fix.
    """

    enabled: bool = True
    # the bounded score sbar
    lam: float = 1.0
    eta: float = 0.6
    s_min: float = 0.2
    initial: float = 0.5
    # what a residual is measured against and in
    reference: str = "prior"
    residual_scale: str = "full"
    # the nis flag rule
    flag_rule: str = "nis"
    nis_eta: float = 0.9
    nis_limit: float = 2.5
    mean_limit: float = 0.8
    mean_floor_m: float = 2.0
    weight_rule: str = "gate"

    def __post_init__(self) -> None:
        v.boolean("TrustConfig.enabled", self.enabled)
        v.choice("TrustConfig.reference", self.reference, TRUST_REFERENCES)
        v.choice("TrustConfig.weight_rule", self.weight_rule, WEIGHT_RULES)
        v.choice("TrustConfig.residual_scale", self.residual_scale, RESIDUAL_SCALES)
        v.choice("TrustConfig.flag_rule", self.flag_rule, FLAG_RULES)
        v.real("TrustConfig.nis_eta", self.nis_eta, low=0.0, high=1.0, high_open=True)
        v.real("TrustConfig.nis_limit", self.nis_limit, low=0.0, low_open=True)
        v.real("TrustConfig.mean_limit", self.mean_limit, low=0.0, low_open=True,
               allow_inf=True)
        v.real("TrustConfig.mean_floor_m", self.mean_floor_m, low=0.0)
        v.real("TrustConfig.lam", self.lam, low=0.0, low_open=True)
        v.real("TrustConfig.eta", self.eta, low=0.0, high=1.0, high_open=True)
        v.real("TrustConfig.s_min", self.s_min, low=0.0, high=1.0)
        v.real("TrustConfig.initial", self.initial, low=0.0, high=1.0)
        self._refuse_inert(self._inert())

    def _inert(self) -> dict[str, str]:
        if not self.enabled:
            why = "trust is disabled (enabled=False)"
            return {f.name: why for f in fields(self) if f.name not in ("enabled", "weight_rule")}
        inert = {}
        if not self.uses_score:
            why = "sbar is read by flag_rule='score' or weight_rule='quality_score'"
            inert.update(lam=why, eta=why, initial=why)
        if self.flag_rule != "score":
            inert["s_min"] = "it is the threshold of flag_rule='score'"
        if self.flag_rule != "nis":
            why = "it belongs to flag_rule='nis'"
            inert.update(nis_eta=why, nis_limit=why, mean_limit=why, mean_floor_m=why)
        elif not math.isfinite(self.mean_limit):
            inert["mean_floor_m"] = "the mean test is off (mean_limit=inf)"
        return inert

    @property
    def uses_score(self) -> bool:
        """Whether the bounded score sbar matters (flagging by it, or weighting by it)."""
        return self.enabled and (self.flag_rule == "score" or self.weight_rule == "quality_score")

    @classmethod
    def paper(cls) -> TrustConfig:
        """lambda = 2, eta = 0.8, s_min = 0.2, sbar starting at 0.8, residuals in sigma_d, flag
        while sbar < s_min, omega = q sbar, checked against the fix."""
        return cls(enabled=True, lam=2.0, eta=0.8, s_min=0.2, initial=0.8, residual_scale="range",
                   flag_rule="score", weight_rule="quality_score", reference="fix")

    @classmethod
    def disabled(cls, weight_rule: str = "quality_score") -> TrustConfig:
        """The "no trust" arm: nothing checked, omega = q (or 1 with ``gate``)."""
        return cls(enabled=False, weight_rule=weight_rule)


@dataclass(frozen=True)
class IntegrityConfig(_Validated):
    """Own-fix integrity (fg_refine.integrity): a test of the UAV's fix against its ranges.

    Fields
    ------
    enabled : False (published): the fix is believed as reported.
    window_epochs : W, the epochs of range residuals the test pools (>= 1): a spoofer's offset
        must persist this long to be estimated in full; the issue's detection target is 5.
    false_alarm : alpha in (0, 1), the test's chance per epoch of calling an honest fix suspect
        if the residuals were independent and Gaussian: the limit is the chi-square (3 dof)
        quantile 1 - alpha.
    huber_k : the corner (sigmas, > 0) of the Huber weights that keep one lying neighbour
        from moving the fit (the 95 %-efficiency constant 1.345).
    neighbour_speed_mps : the RMS speed per axis (m/s, >= 0) at which a neighbour moves between
        writing its message and the range: its reported covariance grows by (speed age)^2 I,
        and its error decorrelates from one report to the next by the motion of an epoch
        (fg_refine.integrity). A platform figure, not a fitted one: a velocity spread evenly
        within the published platform's limit of 3 m/s per axis has an RMS of 3 / sqrt(3) =
        1.73 m/s.
    """

    enabled: bool = True
    window_epochs: int = 6
    false_alarm: float = 1e-5
    huber_k: float = 1.345
    neighbour_speed_mps: float = 1.73

    def __post_init__(self) -> None:
        v.boolean("IntegrityConfig.enabled", self.enabled)
        v.integer("IntegrityConfig.window_epochs", self.window_epochs, low=1)
        v.real("IntegrityConfig.false_alarm", self.false_alarm, low=0.0, high=1.0, low_open=True,
               high_open=True)
        v.real("IntegrityConfig.huber_k", self.huber_k, low=0.0, low_open=True)
        v.real("IntegrityConfig.neighbour_speed_mps", self.neighbour_speed_mps, low=0.0)
        if not self.enabled:
            self._refuse_inert({name: "the test is off (enabled=False)" for name in
                                ("window_epochs", "false_alarm", "huber_k",
                                 "neighbour_speed_mps")})

    @classmethod
    def disabled(cls) -> IntegrityConfig:
        """No test: the fix is believed as it reports itself (the published node)."""
        return cls(enabled=False)


@dataclass(frozen=True)
class Static(_Validated):
    """The published motion model: none. A fix is the prior as it is; a missing fix gives the
    previous refined state with its covariance times ``gamma_loss`` (>= 1)."""

    kind: ClassVar[str] = "static"
    gamma_loss: float = 200.0

    def __post_init__(self) -> None:
        v.real("Static.gamma_loss", self.gamma_loss, low=1.0)


class _Moving(_Validated):
    """A motion model whose parameters are all finite reals > 0."""

    def __post_init__(self) -> None:
        self._positive()


@dataclass(frozen=True)
class RandomWalk(_Moving):
    """The position alone, carried by a random walk. A fix is fused with the previous state
    predicted to now (a Kalman update): P = Sigma^ + (process_speed_mps dt)^2 I. A missing fix
    gives the prediction with (loss_speed_mps dt)^2 I instead. A measured velocity replaces the
    walk in both: p^ + v dt, Sigma^ + dt^2 Sigma_v. Speeds in m/s per axis (> 0); dt is the time
    since the last step, ``default_dt_s`` when unknown (s, > 0)."""

    kind: ClassVar[str] = "random_walk"
    process_speed_mps: float = 1.95
    loss_speed_mps: float = 6.0
    default_dt_s: float = 1.0




@dataclass(frozen=True)
class ConstantVelocity(_Moving):
    """Position and velocity filtered (fg_refine.motion): p + v dt with a white acceleration of
    ``accel_sigma_mps2`` (m/s^2 per axis, > 0); the velocity starts at 0 with
    ``speed_sigma_mps`` (m/s per axis, > 0). A fix is a Kalman update of (p, v), a missing fix
    leaves the prediction as the prior, and the refined position updates v through its
    correlation with p. dt as for RandomWalk. ``fix_correlation`` (FIX_CORRELATIONS): how
    the fix's error evolves, ``estimated`` (the default: a Gauss-Markov error state whose
    correlation the node estimates from its own fixes, fg_refine.fixerror) or ``white`` (each
    fix's error independent of the last, the published model)."""

    kind: ClassVar[str] = "constant_velocity"
    speed_sigma_mps: float = 2.0
    accel_sigma_mps2: float = 0.49
    default_dt_s: float = 1.0
    fix_correlation: str = "estimated"

    def __post_init__(self) -> None:
        for name in ("speed_sigma_mps", "accel_sigma_mps2", "default_dt_s"):
            v.real(f"ConstantVelocity.{name}", getattr(self, name), low=0.0, low_open=True)
        v.choice("ConstantVelocity.fix_correlation", self.fix_correlation, FIX_CORRELATIONS)




MotionModel = Static | RandomWalk | ConstantVelocity
#: The motion models by name (``kind``).
MOTION_MODELS: dict[str, type] = {m.kind: m for m in (Static, RandomWalk, ConstantVelocity)}


@dataclass(frozen=True)
class NodeConfig(_Validated):
    """Everything a node needs (Algorithm 2 around Algorithms 1 and 3; fg_refine.node).

    Fields
    ------
    refine, trust : the configs of Algorithm 1 and Algorithm 3.
    motion : how the previous state is carried to now: :class:`Static` (published),
        :class:`RandomWalk` or :class:`ConstantVelocity` (the default), each with its own
        parameters.
    gamma_boot : covariance inflation (>= 1) for a low-confidence fix (flagged by its stack, or
        trace(Sigma~) > sigma_max_m2). The default, 1, believes the covariance a fix reports
        (its fusion with the previous state then weighs it); the published 50 discards most of
        a weak fix, which its prior of the fix alone needed.
    sigma_max_m2 : Sigma_max, the trace (m^2) above which a fix counts as low-confidence; inf
        leaves the decision to ``Prior.low_confidence`` alone.
    max_age_s : Delta_max, messages older than this (seconds, against ``now``) are discarded.
    max_neighbours : n, the neighbour budget (top-n by link quality).
    min_quality : links with quality below this are not used, in [0, 1].
    no_neighbour_rule : what an epoch with no neighbour left yields. ``prior``: the bootstrapped
        prior of Algorithm 2, unrefined. ``fix_or_previous`` (published): the raw fix and its
        covariance if there is one, else the previous refined state, not inflated (not with
        ConstantVelocity, whose state would then disagree with what the node reports).
    select_unflagged : False (published): selection keeps the best n links and trust checks
        those n. True: trust checks every fresh message of good enough quality, and the budget n
        goes to the best links among the neighbours not flagged (flagged ones fill any slots
        left, at weight 0), so a flagged attacker no longer takes an honest neighbour's slot.
    neighbour_speed_mps : a reported covariance is grown by (neighbour_speed_mps age)^2 I, age
        = now - the message's stamp (s) (m/s per axis, >= 0; 0: the report as it is, the
        published rule). It stands for more than the neighbour's motion since it wrote the
        message: for the correlation of its filtered error with the reports heard before, and
        as a floor under what it claims. The default's 10 m/s was set by measurement
        (docs/methods.md); with split intersection, which handles that correlation itself, the
        platform's RMS speed, 1.73 m/s, is what it stands for (docs/variants). Only read where
        reported covariances are (``inflate`` or ``full``).
    broadcast : what the node's broadcast carries (BROADCASTS, :meth:`SwarmNodes.broadcast`):
        ``refined`` (published, the default) or ``predicted`` (ConstantVelocity only).
    integrity : the own-fix integrity test (:class:`IntegrityConfig`; the default's is on, the
        published node's off). With ConstantVelocity a suspect fix is carried with an error
        state; with the other motion models it is dropped while suspect.
    """

    refine: RefineConfig = field(default_factory=lambda: RefineConfig(
        unreported_variance_m2=UNREPORTED_SIGMA_M**2))
    trust: TrustConfig = field(default_factory=TrustConfig)
    motion: MotionModel = field(default_factory=ConstantVelocity)
    gamma_boot: float = 1.0
    sigma_max_m2: float = math.inf
    max_age_s: float = 1.5
    max_neighbours: int = 6
    min_quality: float = 0.0
    no_neighbour_rule: str = "prior"
    select_unflagged: bool = True
    neighbour_speed_mps: float = 10.0
    integrity: IntegrityConfig = field(default_factory=IntegrityConfig)
    broadcast: str = "refined"

    def __post_init__(self) -> None:
        v.instance("NodeConfig.refine", self.refine, RefineConfig)
        v.instance("NodeConfig.trust", self.trust, TrustConfig)
        v.instance("NodeConfig.integrity", self.integrity, IntegrityConfig)
        if not isinstance(self.motion, Static | RandomWalk | ConstantVelocity):
            raise FgRefineError("NodeConfig.motion must be Static(), RandomWalk() or "
                                f"ConstantVelocity(), got {self.motion!r}")
        v.real("NodeConfig.gamma_boot", self.gamma_boot, low=1.0)
        v.real("NodeConfig.sigma_max_m2", self.sigma_max_m2, low=0.0, low_open=True,
               allow_inf=True)
        v.real("NodeConfig.max_age_s", self.max_age_s, low=0.0, low_open=True, allow_inf=True)
        v.integer("NodeConfig.max_neighbours", self.max_neighbours, low=1)
        v.real("NodeConfig.min_quality", self.min_quality, low=0.0, high=1.0)
        v.choice("NodeConfig.no_neighbour_rule", self.no_neighbour_rule,
                 ("prior", "fix_or_previous"))
        v.boolean("NodeConfig.select_unflagged", self.select_unflagged)
        v.real("NodeConfig.neighbour_speed_mps", self.neighbour_speed_mps, low=0.0)
        v.choice("NodeConfig.broadcast", self.broadcast, BROADCASTS)
        if self.broadcast == "predicted" and not isinstance(self.motion, ConstantVelocity):
            raise FgRefineError("NodeConfig.broadcast='predicted' needs the ConstantVelocity "
                                f"motion model (the others predict nothing), got {self.motion!r}")
        if isinstance(self.motion, ConstantVelocity) and self.no_neighbour_rule != "prior":
            raise FgRefineError("NodeConfig.no_neighbour_rule='fix_or_previous' does not go with "
                                "ConstantVelocity (its filtered state would disagree with what "
                                "the node reports); use 'prior', or another motion model")
        if not self._weighs_reports:
            self._refuse_inert({"neighbour_speed_mps": "the refinement and trust read reported "
                                "covariances only with neighbour_uncertainty='inflate' or "
                                "residual_scale='full'"},
                               {"neighbour_speed_mps": 0.0})

    @property
    def _weighs_reports(self) -> bool:
        """Whether the refinement or trust read the covariances neighbours report."""
        return (self.refine.neighbour_uncertainty == "inflate"
                or (self.trust.enabled and self.trust.residual_scale == "full"))

    @property
    def reads_reported_covariance(self) -> bool:
        """Whether the covariances that neighbours broadcast change anything (the refinement,
        trust or the own-fix integrity test read them)."""
        return self._weighs_reports or self.integrity.enabled

    @classmethod
    def paper(cls) -> NodeConfig:
        """The published node: gamma_boot = 50 (applied to fixes marked low-confidence, i.e. the
        cold-start epochs), a lost fix's covariance x 200, top 6 neighbours, the published
        refinement and trust. ``max_age_s = 1.5`` keeps every previous-epoch message (dt = 1 s),
        as published."""
        return cls(refine=RefineConfig.paper(), trust=TrustConfig.paper(),
                   motion=Static(gamma_loss=200.0), gamma_boot=50.0, sigma_max_m2=math.inf,
                   max_age_s=1.5, max_neighbours=6, min_quality=0.0,
                   no_neighbour_rule="fix_or_previous", select_unflagged=False,
                   neighbour_speed_mps=0.0, integrity=IntegrityConfig.disabled(),
                   broadcast="refined")


#: sigma (m) of the exact kinematic relation p^k = p^{k-1} + dt v^k: a numerical stand-in for an
#: equality, 50 times below the smallest range sigma of the published world (its variance,
#: 1e-4 m^2 a step, is lost against every fix's). At 1e-3 m GTSAM's Cholesky factorisation
#: declares the published swarm's systems indeterminate (8 of 10 seeds, measured).
KINEMATIC_SIGMA_M = 1e-2

#: What each of the centre's graphs sees (CentralizedConfig.view).
CENTRALIZED_VIEWS = ("swarm", "own-ranges", "neighbourhood", "heard", "heard-neighbourhood")


@dataclass(frozen=True)
class CentralizedConfig(_Validated):
    """The centre's models.

    Fields
    ------
    accel_sigma_mps2 : sigma_a, the platform's acceleration noise per axis (m/s^2, > 0): its
        velocity changes by N(0, (sigma_a dt)^2) per step. A platform spec (the simulator passes
        its world's motion section).
    speed_sigma_mps : sigma_v, the prior on every velocity before the first epoch (m/s per axis).
    unreported_sigma_m : the per-axis sigma (m) given to a fix reported without a covariance.
    lag_s : the fixed-lag smoother's window (s, > 0): states older than this are marginalised,
        so an epoch's cost stays flat (docs/methods.md: the window against the whole past,
        measured).
    smoother : also keep what ``smoothed()`` needs (the ``centralized-smoother`` preset).
    view : ``swarm``, the centre: one graph per swarm with every range any UAV measured;
        ``own-ranges``, one graph per UAV with only the ranges that UAV measured and every
        UAV's fixes, each UAV's estimate read from its own graph (the
        ``centralized-own-ranges`` preset: what a node could reach whose neighbours sent it
        their raw fixes and that estimated their states jointly with its own; n graphs per
        swarm, n times the centre's cost); ``neighbourhood``, as ``own-ranges`` with the ranges
        the UAVs it hears in an epoch measured then (to anyone) added (``centralized-
        neighbourhood``: neighbours that also sent the ranges they measured); ``heard``, a
        decentralized node on this machinery (the ``node-smoother`` preset): one graph per
        UAV over itself and the UAVs it has heard within ``lag_s``, with its own fixes and
        ranges and, of each neighbour, only the raw fixes in its messages (each a UAV's fix
        of that epoch); ``heard-neighbourhood`` (``node-smoother-neighbourhood``), as
        ``heard`` with each message also relaying what its sender heard that epoch: the fixes
        of the UAVs it heard and its ranges to them. Not with ``smoother``.
    fix_correlation_s : tau, the time constant (s) of each axis's fix error as a first-order
        Gauss-Markov process of the reported covariance (0: white, every fix independent);
        the simulator passes its world's ``[fixes] correlation_s``, so the centre knows the
        error model the node has to learn (docs/methods.md).
    """

    accel_sigma_mps2: float = 0.2
    speed_sigma_mps: float = 1.0
    unreported_sigma_m: float = UNREPORTED_SIGMA_M
    lag_s: float = 10.0
    smoother: bool = False
    view: str = "swarm"
    fix_correlation_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("accel_sigma_mps2", "speed_sigma_mps", "unreported_sigma_m", "lag_s"):
            v.real(f"CentralizedConfig.{name}", getattr(self, name), low=0.0, low_open=True)
        v.boolean("CentralizedConfig.smoother", self.smoother)
        v.choice("CentralizedConfig.view", self.view, CENTRALIZED_VIEWS)
        v.real("CentralizedConfig.fix_correlation_s", self.fix_correlation_s, low=0.0)
        if self.smoother and self.view != "swarm":
            raise FgRefineError(f"CentralizedConfig: smoother needs view='swarm' (the whole "
                                f"swarm's graph), got view={self.view!r}")


#: How the joint node takes the fixes' error in time (JointConfig.fix_correlation).
JOINT_FIX_CORRELATIONS = ("estimated", "white")


@dataclass(frozen=True)
class JointConfig(_Validated):
    """The joint node's models (fg_refine.joint: a node that carries the neighbours it hears as
    states of its own filter, fed their raw fixes).

    Fields
    ------
    accel_sigma_mps2 : sigma_a, every UAV's acceleration noise per axis (m/s^2, > 0), for its
        own state and its neighbours'. A platform spec (the simulator passes its world's
        motion RMS, walls included, as for the centre).
    speed_sigma_mps : sigma_v, the prior on a velocity nobody has measured yet (m/s per axis,
        > 0): the own state's before the first epoch and a neighbour's when its slot opens.
    slots : k, the neighbours carried at once (>= 1): the link budget (the simulator passes its
        ``[links] max_neighbours``); the best k fresh links by quality q_ij keep or take a slot.
    unreported_sigma_m : the per-axis sigma (m) given to a fix reported without a covariance
        (the judgement the default and the centre share).
    huber_k : the Huber threshold (> 0) on a range's innovation in units of its predicted sigma;
        1.345 is 95 % efficiency under Gaussian noise (statistics, not a fit).
    gate_false_alarm : the gates' false-alarm probability (in (0, 1); 1e-3, statistics): a
        neighbour's fix whose innovation's chi-square (3 dof) exceeds its (1 - this) quantile
        restarts that neighbour's slot from the fix alone and gives no range that epoch; a
        range whose innovation exceeds the (1 - this) quantile of chi-square (1 dof) in
        predicted sigmas (3.29 at 1e-3) is left out.
    iterations : iterated-EKF relinearisations of an epoch's ranges (>= 1; 1 is the EKF).
    offset_prior_m : sigma (m, > 0) of the prior on each link's constant range offset, a state
        of the slot it ranges to (estimated online, learned again when the slot reopens): the
        planar node's prior for an uncalibrated radio (fg_refine.planar.OFFSET_PRIOR_M: antenna
        delays give offsets of metres), a sensor judgement shared by both.
    fix_correlation : ``estimated`` (each fix stream's rho^ online, fg_refine.fixerror: the
        own receiver's and, separately, each neighbour's as heard) or ``white`` (every fix
        independent, the published world's model; the tests' linear reference).
    trust : False (preset ``joint``): the gates and Huber weights are the node's only defence.
        True (a documented alternative; docs/methods.md, "Trust on the joint node"): each
        message's range is also tested by the default's trust rules (fg_refine.trust) against
        the node's prior, the link's offset estimate removed, both limits set at
        ``gate_false_alarm`` per check (fg_refine.trust.statistical_limits); a flagged sender
        gets no slot while flagged, and the step reports the flags.
    platform_speed_mps : the platform's RMS speed per axis (m/s, >= 0; a platform spec: 1.73 is
        a velocity spread evenly within the published platform's 3 m/s per axis, the speed
        limit over sqrt(3), as the default's own-fix test takes for its witnesses; the
        simulator passes its world's ``[motion] speed_clip_mps`` / sqrt(3)). The own-fix test
        (fg_refine.joint, step 4) allows a manoeuvre that reverses it within a step.
    relays : False (preset ``joint``). True (a documented alternative; docs/methods.md,
        "Two-hop relays on the joint node"): each message also relays what its sender heard
        this epoch (each fix with its covariance and the range the sender measured to it), and
        UAVs two hops away take the slots the direct ones leave free, tied in by the relay's
        range (fg_refine.joint, "Relays"). Needs every UAV of each swarm as a row of the
        JointSwarm (the simulator's layout).
    """

    accel_sigma_mps2: float = 0.426
    speed_sigma_mps: float = 1.0
    slots: int = 6
    unreported_sigma_m: float = UNREPORTED_SIGMA_M
    huber_k: float = KERNELS["huber"]
    gate_false_alarm: float = 1e-3
    iterations: int = 4
    offset_prior_m: float = OFFSET_PRIOR_M
    fix_correlation: str = "estimated"
    trust: bool = False
    relays: bool = False
    platform_speed_mps: float = 3.0 / math.sqrt(3.0)

    def __post_init__(self) -> None:
        for name in ("accel_sigma_mps2", "speed_sigma_mps", "unreported_sigma_m", "huber_k",
                     "offset_prior_m"):
            v.real(f"JointConfig.{name}", getattr(self, name), low=0.0, low_open=True)
        v.real("JointConfig.platform_speed_mps", self.platform_speed_mps, low=0.0)
        v.integer("JointConfig.slots", self.slots, low=1)
        v.integer("JointConfig.iterations", self.iterations, low=1)
        v.real("JointConfig.gate_false_alarm", self.gate_false_alarm, low=0.0,
               high=1.0, low_open=True, high_open=True)
        v.choice("JointConfig.fix_correlation", self.fix_correlation, JOINT_FIX_CORRELATIONS)
        v.boolean("JointConfig.trust", self.trust)
        v.boolean("JointConfig.relays", self.relays)
