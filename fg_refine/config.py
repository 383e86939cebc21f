"""Validated configuration of the refinement (Algorithm 1), trust (Algorithm 3) and the per-UAV
node (Algorithm 2, neighbour selection).

Each class has ``paper()``: the settings of the published method (paper-scenario.md). The class
defaults are this toolkit's current default method. Invalid values raise
:class:`~fg_refine.errors.FgRefineError` naming the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

from . import _validation as v
from .errors import FgRefineError

__all__ = ["KERNELS", "COVARIANCE_RULES", "NEIGHBOUR_UNCERTAINTY", "RESIDUAL_SCALES",
           "FLAG_RULES", "WEIGHT_RULES", "FUSIONS", "MOTION_MODELS", "RefineConfig", "TrustConfig",
           "NodeConfig"]

#: Robust kernels and their default parameter (in units of the whitened residual, i.e. sigmas).
KERNELS: dict[str, float | None] = {"none": None, "huber": 1.345, "cauchy": 2.3849, "tukey": 4.6851,
                                    "gnc": 3.0}

#: ``damped``: Sigma^ = (H + eps I)^-1 with H the normal matrix of the last linearisation
#: (Algorithm 1 line 13, the published rule). ``marginal``: Sigma^ = H(p^)^-1, the marginal
#: covariance of x at the returned estimate (neighbour positions held fixed), no damping.
COVARIANCE_RULES = ("damped", "marginal")

#: Line search: at most this many halvings of a Gauss-Newton step (down to 2^-10 of it).
MAX_HALVINGS = 10
#: Line search: a step is accepted when cost <= (1 + COST_RTOL) * current cost, so that rounding
#: near the optimum (cost differences of a few ulps) never rejects a step.
COST_RTOL = 1e-12

#: How a neighbour's own uncertainty enters its range factor (RefineConfig.neighbour_uncertainty).
#: ``variables`` makes each neighbour a variable with a prior at its reported covariance,
#: solved jointly by GTSAM's GaussNewtonOptimizer with the own position's marginal from
#: gtsam.Marginals (GTSAM path only; ``inflate`` is its first-order equivalent).
NEIGHBOUR_UNCERTAINTY = ("exact", "inflate", "variables")

#: How the prior and the range information combine (RefineConfig.fusion): ``independent``
#: (published) adds them; ``covariance_intersection`` takes w Lambda_p + (1 - w) Lambda_r with
#: the w that minimises the determinant of the covariance (fg_refine.ci), consistent whatever
#: their correlation.
FUSIONS = ("independent", "covariance_intersection")

#: How Algorithm 3 normalises a range residual (TrustConfig.residual_scale). ``range``
#: (published): eps = |r| / sigma_d. ``full``: eps = |r| / sqrt(sigma_d^2 + u^T (Sigma_j +
#: Sigma_ref) u), counting the neighbour's reported covariance and the uncertainty of the
#: reference position itself (the prior of Algorithm 2), so that a weak own fix does not make
#: honest neighbours look inconsistent.
RESIDUAL_SCALES = ("range", "full")

#: When Algorithm 3 flags a neighbour (TrustConfig.flag_rule). ``score`` (published): while the
#: smoothed score sbar < s_min. ``nis``: while the smoothed normalised residual squared
#: nbar(t) = nis_eta nbar(t-1) + (1 - nis_eta) eps(t)^2 (nbar(-1) = 1, its expectation for a
#: consistent neighbour) exceeds nis_limit. The bounded score saturates at 0 for any large
#: residual, so a neighbour whose lie is large in some epochs and small in others averages to a
#: middling sbar; eps^2 keeps the size of each lie, and for an honest neighbour it is chi-square
#: with 1 dof when the scale is right (residual_scale = "full"), which sets the false-flag rate.
#: The ``nis`` rule's second test (TrustConfig.mean_limit): the smoothed signed residual
#: mbar(t) = nis_eta mbar(t-1) + (1 - nis_eta) e(t), mbar(-1) = 0, with
#: e = (d^ - ||p_ref - p^_j|| + b) / scale and b = (tr Sigma - u^T Sigma u) / (2 ||p_ref - p^_j||)
#: the mean by which noise in the two positions (Sigma = Sigma_ref + Sigma_j) lengthens their
#: distance (distance floored at sqrt(tr Sigma)); flag while |mbar| > mean_limit. A bias of
#: beta sigmas on a link (a delayed or advanced ranging reply) moves eps^2 by only beta^2 on
#: average, but mbar by beta, while mbar's spread shrinks to sqrt((1 - eta) / (1 + eta)) of one
#: residual's for independent residuals.
FLAG_RULES = ("score", "nis")

#: How trust turns into a range factor's weight omega (TrustConfig.weight_rule).
WEIGHT_RULES = ("quality_score", "gate")

#: How a node carries its state between epochs (NodeConfig.motion_model).
MOTION_MODELS = ("random_walk", "constant_velocity")


class _Validated:
    """Shared ``replace`` for the frozen configs below."""

    def replace(self, **changes):
        names = {f.name for f in fields(self)}  # type: ignore[arg-type]
        unknown = sorted(set(changes) - names)
        if unknown:
            raise FgRefineError(
                f"{type(self).__name__} has no field {unknown[0]!r}; fields are {sorted(names)}"
            )
        return replace(self, **changes)  # type: ignore[type-var]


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
    kernel : robust kernel on the range factors: ``none``, ``huber``, ``cauchy`` or ``tukey``;
        or ``gnc``: graduated non-convexity with a truncated-quadratic loss (GTSAM's
        GncGaussNewtonOptimizer, the prior a known inlier; a range is an inlier while its
        whitened residual is below ``kernel_param`` sigmas). ``gnc`` runs on the GTSAM path only
        (the batched solver refuses it) and needs the ``marginal`` rule and no damping.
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
        ``variables``: each neighbour is a variable y_j with a prior N(p^_j, Sigma_j) in the
        graph; x and every y_j are solved jointly (GTSAM's GaussNewtonOptimizer) and the refined
        covariance is x's marginal (gtsam.Marginals). Needs the ``marginal`` rule and no
        damping; the batched solver refuses it.
    unreported_variance_m2 : for ``inflate`` and ``variables``, the variance given to a neighbour
        that reports no covariance (0: it stays exact, which favours exactly the neighbours that
        say least; ``variables`` then holds it with a 1e-4 m prior).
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
        if (self.neighbour_uncertainty == "variables" or self.kernel == "gnc") and (
                self.covariance_rule != "marginal" or self.damping != 0.0):
            raise FgRefineError("RefineConfig.neighbour_uncertainty='variables' and "
                                "kernel='gnc' need covariance_rule='marginal' and damping=0 "
                                "(GTSAM's optimizers and Marginals), got "
                                f"{self.covariance_rule!r}, {self.damping!r}")
        for name in ("keep_best", "line_search"):
            if not isinstance(getattr(self, name), bool):
                raise FgRefineError(
                    f"RefineConfig.{name} must be a bool, got {getattr(self, name)!r}")
        v.choice("RefineConfig.fusion", self.fusion, FUSIONS)
        if self.fusion == "covariance_intersection" and (
                self.covariance_rule != "marginal" or self.damping != 0.0
                or self.neighbour_uncertainty == "variables" or self.kernel == "gnc"):
            raise FgRefineError("RefineConfig.fusion='covariance_intersection' needs "
                                "covariance_rule='marginal', damping=0, and neither "
                                "neighbour_uncertainty='variables' nor kernel='gnc'")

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
                   neighbour_uncertainty="exact", unreported_variance_m2=0.0,
                   fusion="independent")


@dataclass(frozen=True)
class TrustConfig(_Validated):
    """Range-consistency trust (Algorithm 3).

    Fields
    ------
    enabled : False gives the "no trust" arm: sbar is fixed at 1, so omega = q and nothing is
        flagged.
    lam : lambda > 0, the residual scale of s = exp(-eps^2 / (2 lambda^2)) (eps in sigmas).
    eta : the EMA memory in [0, 1): sbar(t) = eta sbar(t-1) + (1 - eta) s(t).
    s_min : flag a neighbour while sbar < s_min, in [0, 1].
    initial : sbar before a neighbour's first check, in [0, 1].
    residual_scale : ``range`` (published) or ``full`` (see RESIDUAL_SCALES).
    flag_rule : ``score`` (published) or ``nis`` (see FLAG_RULES); omega = q sbar either way.
    nis_eta : the memory of nbar in [0, 1) (``nis`` rule).
    nis_limit : flag while nbar > nis_limit (``nis`` rule, > 0; nbar is 1 on average for an
        honest neighbour).
    mean_limit : the ``nis`` rule also flags while |mbar| > mean_limit (see FLAG_RULES; > 0,
        inf turns the test off). With ``residual_scale = "range"`` no covariance is counted
        (b = 0, residuals over sigma_d).
    mean_floor_m : the mean test flags only while the bias it sees is also at least this many
        metres, |mbar| x this epoch's scale >= mean_floor_m (>= 0; 0: any size).
    weight_rule : ``quality_score`` (published): omega = q sbar, 0 while flagged. ``gate``:
        omega = 1, 0 while flagged: trust only decides whether a range enters, and how much it
        says is left to its variance (sigma_d^2, with neighbour uncertainty the neighbour's
        covariance on the line of sight too), which q and sbar would otherwise shrink by a
        factor that no measurement sets.
    """

    enabled: bool = True
    lam: float = 1.0
    eta: float = 0.6
    s_min: float = 0.2
    initial: float = 0.5
    residual_scale: str = "full"
    flag_rule: str = "nis"
    nis_eta: float = 0.9
    nis_limit: float = 2.5
    mean_limit: float = 0.8
    mean_floor_m: float = 2.0
    weight_rule: str = "gate"

    def __post_init__(self) -> None:
        v.choice("TrustConfig.weight_rule", self.weight_rule, WEIGHT_RULES)
        v.choice("TrustConfig.residual_scale", self.residual_scale, RESIDUAL_SCALES)
        v.choice("TrustConfig.flag_rule", self.flag_rule, FLAG_RULES)
        v.real("TrustConfig.nis_eta", self.nis_eta, low=0.0, high=1.0, high_open=True)
        v.real("TrustConfig.nis_limit", self.nis_limit, low=0.0, low_open=True)
        v.real("TrustConfig.mean_limit", self.mean_limit, low=0.0, low_open=True,
               allow_inf=True)
        v.real("TrustConfig.mean_floor_m", self.mean_floor_m, low=0.0)
        if not isinstance(self.enabled, bool):
            raise FgRefineError(f"TrustConfig.enabled must be a bool, got {self.enabled!r}")
        v.real("TrustConfig.lam", self.lam, low=0.0, low_open=True)
        v.real("TrustConfig.eta", self.eta, low=0.0, high=1.0, high_open=True)
        v.real("TrustConfig.s_min", self.s_min, low=0.0, high=1.0)
        v.real("TrustConfig.initial", self.initial, low=0.0, high=1.0)

    @classmethod
    def paper(cls) -> TrustConfig:
        """lambda = 2, eta = 0.8, s_min = 0.2, sbar starting at 0.8, residuals in sigma_d, flag
        while sbar < s_min."""
        return cls(enabled=True, lam=2.0, eta=0.8, s_min=0.2, initial=0.8, residual_scale="range",
                   flag_rule="score", mean_limit=math.inf, mean_floor_m=0.0,
                   weight_rule="quality_score")


@dataclass(frozen=True)
class NodeConfig(_Validated):
    """Everything a :class:`~fg_refine.UavNode` needs (Algorithm 2 around Algorithms 1 and 3).

    Fields
    ------
    refine, trust : the configs of Algorithm 1 and Algorithm 3.
    gamma_boot : covariance inflation (>= 1) for a low-confidence fix (flagged by its stack, or
        trace(Sigma~) > sigma_max_m2). The default, 1, believes the covariance a fix reports
        (its fusion with the previous state then weighs it); the published 50 discards most of
        a weak fix, which its prior of the fix alone needed.
    gamma_loss : covariance inflation (>= 1) of the previous refined state when the fix is missing.
    sigma_max_m2 : Sigma_max, the trace (m^2) above which a fix counts as low-confidence; inf
        leaves the decision to ``Prior.low_confidence`` alone.
    max_age_s : Delta_max, messages older than this (seconds, against ``now``) are discarded.
    max_neighbours : n, the neighbour budget (top-n by link quality).
    min_quality : links with quality below this are not used, in [0, 1].
    no_neighbour_rule : what an epoch with no neighbour left yields. ``prior``: the bootstrapped
        prior of Algorithm 2, unrefined. ``fix_or_previous`` (published): the raw fix and its
        covariance if there is one, else the previous refined state, not inflated.
    loss_prior : the prior when the fix is missing. ``scale`` (published): the previous refined
        covariance times gamma_loss. ``motion``: the previous covariance grown by how far the UAV
        may have moved since, Sigma + (loss_speed_mps * dt)^2 I, with dt the time since the last
        step (``now`` differences; ``default_dt_s`` when unknown).
    loss_speed_mps, default_dt_s : for ``motion`` (m/s, s; > 0).
    fuse_previous : False (published): a fix is the prior as it is. True: the fix (after
        Algorithm 2's inflation) is fused with the previous state predicted to now, a Kalman
        update with a random-walk motion model: P = Sigma^(t-1) + (process_speed_mps dt)^2 I,
        K = P (P + Sigma~)^-1, prior mean p^(t-1) + K (p~ - p^(t-1)), covariance (I - K) P.
    process_speed_mps : the random walk's speed per axis for ``fuse_previous`` (m/s, > 0).
    neighbour_speed_mps : a reported covariance is grown by (neighbour_speed_mps age)^2 I, age
        = now - the message's stamp (s) (m/s per axis, >= 0; 0: the report as it is, the
        published rule). It stands for more than the neighbour's motion since it wrote the
        message (2 m/s would cover that in the published world): for the correlation of its
        filtered error with the reports heard before, and as a floor under what it claims, so
        that a small claimed covariance buys no weight. The default's 10 m/s was set by
        measurement (docs/methods.md), against the ANEES band and the range attacks.
    neighbour_covariance_scale : kappa >= 1; a reported covariance is taken as kappa Sigma_j
        (before the age growth). A neighbour's filtered error is correlated from epoch to epoch
        (coefficient rho), so a node that ranges to it every epoch averages that error down by
        only (1 - rho) / (1 + rho) of what independent errors would give: kappa =
        (1 + rho) / (1 - rho) counts it once. 1: the report as it is (published).
    trust_reference : where Algorithm 3 measures residuals: ``fix`` (published: the fix as
        reported, else the previous refined position with this epoch's prior covariance) or
        ``prior`` (this epoch's prior, after Algorithm 2 and ``fuse_previous``).
    motion_model : how the previous state is carried to now, for ``fuse_previous`` and a missing
        fix. ``random_walk``: the position alone, its covariance grown as described under
        ``fuse_previous`` and ``loss_prior``. ``constant_velocity``: the node also estimates its
        velocity (fg_refine.motion): p + v dt with the covariance of a white acceleration of
        accel_sigma_mps2; a fix is a Kalman update of (p, v), a missing fix leaves the
        prediction as the prior (loss_speed_mps and gamma_loss are not used), and the refined
        position updates v through its correlation with p. Needs ``fuse_previous`` and the
        ``motion`` loss prior and the ``prior`` no-neighbour rule.
    speed_sigma_mps : the velocity's standard deviation (m/s per axis, > 0) before the node has
        seen any motion (``constant_velocity``): the swarm's spread of speeds, or wider (the
        default's 2 m/s is twice the published world's spread; measured, docs/methods.md).
    accel_sigma_mps2 : the white acceleration (m/s^2 per axis, > 0) of ``constant_velocity``.
    select_unflagged : False (published): selection keeps the best n links and trust checks
        those n. True: trust checks every fresh message of good enough quality, and the budget n
        goes to the best links among the neighbours not flagged (flagged ones fill any slots
        left, at weight 0), so a flagged attacker no longer takes an honest neighbour's slot.
    outage_window : 0 (published): a missing fix is one filter step on the loss prior. N >= 1
        epochs: while the fix is missing, the node solves its last min(N, outage length) epochs
        again as one trajectory (fg_refine.outage): the state before them, the random walk of
        ``outage_speed_mps`` (or the measured velocity) between them and every range they used,
        relinearised together. The loss prior still serves trust and selection. Needs the
        ``random_walk`` motion model, the ``marginal`` covariance rule without damping, the
        ``independent`` fusion, and neighbour uncertainty ``exact`` or ``inflate``.
    outage_speed_mps : the random walk's speed per axis between the epochs of an outage window
        (m/s, > 0). Larger than the swarm's speeds on purpose: the neighbours' reported
        positions are filtered, so their errors are correlated over epochs, which the window
        would otherwise count as independent news.
    """

    refine: RefineConfig = field(default_factory=lambda: RefineConfig(unreported_variance_m2=100.0))
    trust: TrustConfig = field(default_factory=TrustConfig)
    gamma_boot: float = 1.0
    gamma_loss: float = 200.0
    sigma_max_m2: float = math.inf
    max_age_s: float = 1.5
    max_neighbours: int = 6
    min_quality: float = 0.0
    no_neighbour_rule: str = "prior"
    loss_prior: str = "motion"
    loss_speed_mps: float = 6.0
    default_dt_s: float = 1.0
    select_unflagged: bool = True
    fuse_previous: bool = True
    process_speed_mps: float = 1.95
    neighbour_speed_mps: float = 10.0
    neighbour_covariance_scale: float = 1.0
    trust_reference: str = "fix"
    motion_model: str = "constant_velocity"
    speed_sigma_mps: float = 2.0
    accel_sigma_mps2: float = 0.49
    outage_window: int = 0
    outage_speed_mps: float = 4.0

    def __post_init__(self) -> None:
        if not isinstance(self.refine, RefineConfig):
            raise FgRefineError(f"NodeConfig.refine must be a RefineConfig, got {self.refine!r}")
        if not isinstance(self.trust, TrustConfig):
            raise FgRefineError(f"NodeConfig.trust must be a TrustConfig, got {self.trust!r}")
        v.real("NodeConfig.gamma_boot", self.gamma_boot, low=1.0)
        v.real("NodeConfig.gamma_loss", self.gamma_loss, low=1.0)
        v.real("NodeConfig.sigma_max_m2", self.sigma_max_m2, low=0.0, low_open=True,
               allow_inf=True)
        v.real("NodeConfig.max_age_s", self.max_age_s, low=0.0, low_open=True, allow_inf=True)
        v.integer("NodeConfig.max_neighbours", self.max_neighbours, low=1)
        v.real("NodeConfig.min_quality", self.min_quality, low=0.0, high=1.0)
        v.choice("NodeConfig.no_neighbour_rule", self.no_neighbour_rule,
                 ("prior", "fix_or_previous"))
        v.choice("NodeConfig.loss_prior", self.loss_prior, ("scale", "motion"))
        v.real("NodeConfig.loss_speed_mps", self.loss_speed_mps, low=0.0, low_open=True)
        v.real("NodeConfig.default_dt_s", self.default_dt_s, low=0.0, low_open=True)
        for name in ("select_unflagged", "fuse_previous"):
            if not isinstance(getattr(self, name), bool):
                raise FgRefineError(
                    f"NodeConfig.{name} must be a bool, got {getattr(self, name)!r}")
        v.real("NodeConfig.process_speed_mps", self.process_speed_mps, low=0.0, low_open=True)
        v.real("NodeConfig.neighbour_speed_mps", self.neighbour_speed_mps, low=0.0)
        v.real("NodeConfig.neighbour_covariance_scale", self.neighbour_covariance_scale,
               low=1.0)
        v.choice("NodeConfig.trust_reference", self.trust_reference, ("fix", "prior"))
        v.choice("NodeConfig.motion_model", self.motion_model, MOTION_MODELS)
        v.real("NodeConfig.speed_sigma_mps", self.speed_sigma_mps, low=0.0, low_open=True)
        v.real("NodeConfig.accel_sigma_mps2", self.accel_sigma_mps2, low=0.0, low_open=True)
        if self.motion_model == "constant_velocity" and not (
                self.fuse_previous and self.loss_prior == "motion"
                and self.no_neighbour_rule == "prior"):
            raise FgRefineError("NodeConfig.motion_model='constant_velocity' needs "
                                "fuse_previous=True, loss_prior='motion' and "
                                "no_neighbour_rule='prior', got "
                                f"{self.fuse_previous!r}, {self.loss_prior!r}, "
                                f"{self.no_neighbour_rule!r} (motion_model='random_walk' "
                                "allows the others)")
        v.integer("NodeConfig.outage_window", self.outage_window, low=0)
        v.real("NodeConfig.outage_speed_mps", self.outage_speed_mps, low=0.0, low_open=True)
        rc = self.refine
        if self.outage_window and (
                self.motion_model != "random_walk" or rc.covariance_rule != "marginal"
                or rc.damping != 0.0 or rc.fusion != "independent" or rc.kernel == "gnc"
                or rc.neighbour_uncertainty == "variables"):
            raise FgRefineError(
                "NodeConfig.outage_window > 0 needs motion_model='random_walk' and a RefineConfig "
                "with covariance_rule='marginal', damping=0, fusion='independent', a kernel "
                "other than 'gnc' and neighbour_uncertainty 'exact' or 'inflate'; got "
                f"{self.motion_model!r}, {rc.covariance_rule!r}, {rc.damping!r}, "
                f"{rc.fusion!r}, {rc.kernel!r}, {rc.neighbour_uncertainty!r} "
                "(outage_window=0 turns the smoother off)")

    @classmethod
    def paper(cls) -> NodeConfig:
        """The published node: gamma_boot = 50 (applied to fixes marked low-confidence, i.e. the
        cold-start epochs), gamma_loss = 200, top 6 neighbours, the published refinement and
        trust. ``max_age_s = 1.5`` keeps every previous-epoch message (dt = 1 s), as published."""
        return cls(refine=RefineConfig.paper(), trust=TrustConfig.paper(), gamma_boot=50.0,
                   gamma_loss=200.0, sigma_max_m2=math.inf, max_age_s=1.5, max_neighbours=6,
                   min_quality=0.0, no_neighbour_rule="fix_or_previous", loss_prior="scale",
                   select_unflagged=False, fuse_previous=False, neighbour_speed_mps=0.0,
                   trust_reference="fix", motion_model="random_walk")
