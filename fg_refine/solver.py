"""Algorithm 1 for B independent problems: the one Gauss-Newton driver and its two engines.

Problem b has a prior (p~_b, Sigma~_b) and up to K neighbours (padded: weight 0 is "no factor").
Every step linearises each running problem at its current p, in the paper's notation

    e_bk = (||p - p^_bk|| - d^_bk) / s_bk,       s_bk = sigma_bk / sqrt(omega_bk)
    H = Lambda + sum_k w_bk u u^T / s_bk^2,      g = Lambda (p - p~) + sum_k w_bk u e_bk / s_bk
    (H + eps I) Delta = -g                       (3 x 3 Cholesky),   p <- p + Delta

with Lambda = (Sigma~ + j I)^-1, u_bk the unit vector from p^_bk to p (a neighbour within
``coincident_tol_m`` is skipped in that step) and w_bk the robust kernel's weight (IRLS).
``line_search`` halves a step until the cost does not grow (at most MAX_HALVINGS times; a
problem with no descent stops where it is); ``keep_best`` returns the lowest-cost iterate of an
unconverged solve. The covariance is (H + eps I)^-1 of the last linearisation (``damped``) or
H(p^)^-1 at the estimate (``marginal``).

The engine supplies H, g and the cost: ``batch`` computes them in numpy for all problems at once
(fg_refine.batch); ``gtsam`` builds each problem's factor graph (fg_refine.graph) and reads them
from GTSAM's linearisation and error. Everything else (stopping, line search, keep-best,
covariance, the inflation of range variances by reported covariances, covariance intersection) is
written here once; tests hold the two engines equal to 1e-8 m. ``compiled`` (fg_refine.compiled)
is the one exception, for speed on single problems: the loop of :func:`gauss_newton` and the
``batch`` arithmetic in machine code, held to the same bits by tests/test_compiled.py.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np

from .config import COST_RTOL, MAX_HALVINGS, RefineConfig
from .errors import FgRefineError
from .geometry import line_of_sight_variance
from .types import Neighbour, Prior, check_neighbours

__all__ = ["ENGINES", "BatchProblems", "BatchResult", "pack", "refine_problems", "inverse3"]

#: 1 - omega never goes below this in split intersection (a prior of weight 1 drops the
#: neighbours' dependent parts; this keeps their variance finite instead of infinite).
MIN_SPLIT = 1e-12

#: The engines of the driver: ``compiled`` (fg_refine.compiled: the driver and the numpy
#: engine's arithmetic in machine code, one problem at a time), ``batch`` (numpy over all problems
#: at once: the reference the compiled engine is held to) and ``gtsam`` (one GTSAM graph per
#: problem).
ENGINES = ("compiled", "batch", "gtsam")


@dataclass
class BatchProblems:
    """B padded problems: prior_position (B, 3), prior_covariance (B, 3, 3), positions (B, K, 3),
    ranges (B, K), sigmas (B, K) and weights (B, K); weight 0 marks padding or a dropped
    neighbour (its other entries are ignored). ``covariances`` (B, K, 3, 3), the neighbours'
    reported covariances (0 where ``reported`` (B, K) is False), or None when none reported.
    For ``fusion = "split_intersection"`` (fg_refine.ci): ``prior_independent`` (B, 3, 3) the
    part of each prior covariance that no neighbour can have seen, and ``independent`` (B, K,
    3, 3) the same part of each reported covariance (None: all of it may be shared)."""

    prior_position: np.ndarray
    prior_covariance: np.ndarray
    positions: np.ndarray
    ranges: np.ndarray
    sigmas: np.ndarray
    weights: np.ndarray
    covariances: np.ndarray | None = None
    reported: np.ndarray | None = None
    prior_independent: np.ndarray | None = None
    independent: np.ndarray | None = None

    def __post_init__(self) -> None:
        b = self.prior_position.shape[0]
        k = self.weights.shape[1] if self.weights.ndim == 2 else -1
        shapes = {"prior_position": (b, 3), "prior_covariance": (b, 3, 3),
                  "positions": (b, k, 3), "ranges": (b, k), "sigmas": (b, k), "weights": (b, k)}
        if self.covariances is not None:
            shapes.update(covariances=(b, k, 3, 3), reported=(b, k))
        if self.prior_independent is not None:
            shapes.update(prior_independent=(b, 3, 3))
        if self.independent is not None:
            shapes.update(independent=(b, k, 3, 3))
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise FgRefineError(f"BatchProblems.{name} must have shape {shape}, "
                                    f"got {getattr(self, name).shape}")

    def rows(self, idx: np.ndarray) -> BatchProblems:
        """The problems ``idx``."""
        return BatchProblems(*(None if getattr(self, f.name) is None else
                               getattr(self, f.name)[idx] for f in fields(self)))


@dataclass(frozen=True)
class SplitSolve:
    """What split intersection weighed: omega (B,) the weight of the prior's dependent part,
    the prior covariance the graph used (B, 3, 3) and the range sigmas it used (B, K)."""

    omega: np.ndarray
    prior_used: np.ndarray
    sigma_used: np.ndarray


@dataclass
class BatchResult:
    """position (B, 3), covariance (B, 3, 3), iterations (B,), converged (B,), cost (B,) and
    used (B, K): the neighbours that entered the graph (weight > 0); ``split`` the
    :class:`SplitSolve` of split intersection (None for the other fusions)."""

    position: np.ndarray
    covariance: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    cost: np.ndarray
    used: np.ndarray
    split: SplitSolve | None = None


def pack(priors: Sequence[Prior], neighbour_lists: Sequence[Sequence[Neighbour]]) -> BatchProblems:
    """Pad ragged per-UAV problems into arrays (K = the largest neighbour count)."""
    if len(priors) != len(neighbour_lists):
        raise FgRefineError(f"priors and neighbour_lists must have the same length, got "
                            f"{len(priors)} and {len(neighbour_lists)}")
    b = len(priors)
    lists = [check_neighbours(nbs, f"neighbour_lists[{i}]")
             for i, nbs in enumerate(neighbour_lists)]
    k = max((len(x) for x in lists), default=0)
    out = BatchProblems(np.zeros((b, 3)), np.zeros((b, 3, 3)), np.zeros((b, k, 3)),
                        np.zeros((b, k)), np.ones((b, k)), np.zeros((b, k)),
                        np.zeros((b, k, 3, 3)), np.zeros((b, k), dtype=bool))
    for i, (prior, nbs) in enumerate(zip(priors, lists, strict=True)):
        if not isinstance(prior, Prior):
            raise FgRefineError(f"priors[{i}] must be a Prior, got {prior!r}")
        out.prior_position[i] = prior.position
        out.prior_covariance[i] = prior.covariance
        for j, nb in enumerate(nbs):
            out.positions[i, j] = nb.position
            out.ranges[i, j] = nb.range
            out.sigmas[i, j] = nb.range_sigma
            out.weights[i, j] = nb.weight
            if nb.covariance is not None:
                out.covariances[i, j] = nb.covariance
                out.reported[i, j] = True
    return out


def cholesky3(h: np.ndarray, damping: float):
    """Lower Cholesky factor (l00, l10, l11, l20, l21, l22) of h + damping I per row of a
    (m, 3, 3) stack; ``ok`` marks the positive-definite rows."""
    a00 = h[:, 0, 0] + damping
    ok = a00 > 0.0
    l00 = np.sqrt(np.where(ok, a00, 1.0))
    l10 = h[:, 1, 0] / l00
    l20 = h[:, 2, 0] / l00
    d1 = h[:, 1, 1] + damping - l10 * l10
    ok &= d1 > 0.0
    l11 = np.sqrt(np.where(ok, d1, 1.0))
    l21 = (h[:, 2, 1] - l20 * l10) / l11
    d2 = h[:, 2, 2] + damping - l20 * l20 - l21 * l21
    ok &= d2 > 0.0
    l22 = np.sqrt(np.where(ok, d2, 1.0))
    return ok, (l00, l10, l11, l20, l21, l22)


def _chol_solve(chol, rhs: np.ndarray) -> np.ndarray:
    """delta with L L^T delta = rhs: forward then back substitution."""
    l00, l10, l11, l20, l21, l22 = chol
    y0 = rhs[:, 0] / l00
    y1 = (rhs[:, 1] - l10 * y0) / l11
    y2 = (rhs[:, 2] - l20 * y0 - l21 * y1) / l22
    out = np.empty((rhs.shape[0], 3))
    out[:, 2] = x2 = y2 / l22
    out[:, 1] = x1 = (y1 - l21 * x2) / l11
    out[:, 0] = (y0 - l10 * x1 - l20 * x2) / l00
    return out


def inverse3(h: np.ndarray, damping: float) -> np.ndarray:
    """(h + damping I)^-1 = L^-T L^-1 per row, symmetric by construction; where h is not
    numerically positive definite, numpy's inverse (then its pseudo-inverse), and where even
    that is not positive definite the eigenvalue inverse of :func:`_eigen_inverse`, so a finite
    h always gives a finite, symmetric positive-definite answer."""
    ok, (l00, l10, l11, l20, l21, l22) = cholesky3(h, damping)
    m00, m11, m22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    m10 = -l10 * m00 / l11
    m21 = -l21 * m11 / l22
    m20 = -(l20 * m00 + l21 * m10) / l22
    cov = np.empty_like(h)
    cov[:, 0, 0] = m00 * m00 + m10 * m10 + m20 * m20
    cov[:, 0, 1] = cov[:, 1, 0] = m10 * m11 + m20 * m21
    cov[:, 0, 2] = cov[:, 2, 0] = m20 * m22
    cov[:, 1, 1] = m11 * m11 + m21 * m21
    cov[:, 1, 2] = cov[:, 2, 1] = m21 * m22
    cov[:, 2, 2] = m22 * m22
    if not ok.all():
        bad = ~ok
        mat = h[bad] + damping * np.eye(3)
        try:
            fallback = np.linalg.inv(mat)
        except np.linalg.LinAlgError:
            fallback = np.linalg.pinv(mat)
        fallback = 0.5 * (fallback + np.swapaxes(fallback, 1, 2))
        indefinite = ~(np.linalg.eigvalsh(fallback)[:, 0] > 0.0)
        if indefinite.any():
            fallback[indefinite] = _eigen_inverse(mat[indefinite])
        cov[bad] = fallback
    return cov


#: The least information (m^-2) a direction is given when a normal matrix is not numerically
#: positive definite: a variance of at most 1e16 m^2 (the largest a covariance may have).
MIN_INFORMATION = 1e-16


def _eigen_inverse(mat: np.ndarray) -> np.ndarray:
    """V diag(1 / max(|lambda|, MIN_INFORMATION)) V^T per row: rounding's negative or zero
    eigenvalues of a Gauss-Newton normal matrix (positive semi-definite in exact arithmetic)
    become directions of very little information, and the result is positive definite."""
    mat = 0.5 * (mat + np.swapaxes(mat, -1, -2))
    vals, vecs = np.linalg.eigh(mat)
    vals = np.maximum(np.abs(vals), MIN_INFORMATION)
    inv = np.einsum("...ik,...k,...jk->...ij", vecs, 1.0 / vals, vecs)
    return 0.5 * (inv + np.swapaxes(inv, -1, -2))


class _Iterates:
    """The driver's per-problem state: current and best points and costs, the last normal
    matrix, and which problems are done or converged."""

    def __init__(self, p: np.ndarray, cost: np.ndarray) -> None:
        m = p.shape[0]
        self.p, self.cost = p, cost
        self.best_p, self.best_cost = p.copy(), cost.copy()
        self.last_h = np.full((m, 3, 3), np.nan)
        self.have_h = np.zeros(m, dtype=bool)
        self.done = np.zeros(m, dtype=bool)
        self.conv = np.zeros(m, dtype=bool)
        self.iters = np.zeros(m, dtype=np.int64)


def _backtrack(lin, it: _Iterates, run, delta, new_p, big):
    """Halve the steps of rows ``big`` until the cost does not increase; returns the rows of
    ``run`` whose step was accepted."""
    rows = np.flatnonzero(big)
    limit = it.cost[run[rows]] * (1.0 + COST_RTOL)
    c = lin.cost(run[rows], new_p[rows])
    for _ in range(MAX_HALVINGS):
        worse = ~(c <= limit)
        if not worse.any():
            break
        w_rows = rows[worse]
        delta[w_rows] *= 0.5
        new_p[w_rows] = it.p[run[w_rows]] + delta[w_rows]
        c[worse] = lin.cost(run[w_rows], new_p[w_rows])
    failed = ~(c <= limit)
    it.done[run[rows[failed]]] = True  # no descent: stop where it is
    it.cost[run[rows[~failed]]] = c[~failed]
    accept = np.ones(run.size, dtype=bool)
    accept[rows[failed]] = False
    return accept


def _iterate(lin, it: _Iterates, config: RefineConfig, tol_sq: float) -> bool:
    """One Gauss-Newton step of every running problem; False when none is left."""
    run = np.flatnonzero(~it.done)
    if run.size == 0:
        return False
    it.iters[run] += 1
    h, g = lin.normal(run, it.p[run])
    ok, chol = cholesky3(h, config.damping)
    delta = _chol_solve(chol, -g)
    ok &= np.isfinite(delta).all(axis=1)
    new_p = it.p[run] + delta
    ok &= np.isfinite(new_p).all(axis=1)
    if not ok.all():
        it.done[run[~ok]] = True
        run, h, delta, new_p = run[ok], h[ok], delta[ok], new_p[ok]
    it.last_h[run] = h
    it.have_h[run] = True
    step_sq = np.einsum("mi,mi->m", delta, delta)
    big = step_sq >= tol_sq
    if config.line_search and big.any():
        accept = _backtrack(lin, it, run, delta, new_p, big)
        run, new_p, step_sq, big = run[accept], new_p[accept], step_sq[accept], big[accept]
    it.p[run] = new_p
    if config.keep_best and run.size:
        fresh = ~big if config.line_search else np.ones(run.size, dtype=bool)
        if fresh.any():
            it.cost[run[fresh]] = lin.cost(run[fresh], it.p[run[fresh]])
        c = it.cost[run]
        better = c < it.best_cost[run]
        it.best_p[run[better]] = it.p[run[better]]
        it.best_cost[run[better]] = c[better]
    fin = run[step_sq < tol_sq]
    it.conv[fin] = True
    it.done[fin] = True
    return True


def gauss_newton(lin, p: np.ndarray, config: RefineConfig):
    """The driver of the module docstring on the m problems of ``lin`` from points p (m, 3).

    ``lin`` gives ``normal(idx, p) -> (H (n, 3, 3), g (n, 3))`` and ``cost(idx, p) -> (n,)`` for
    the problems ``idx`` (None: all) at points p. Returns (position (m, 3), covariance
    (m, 3, 3), iterations (m,), converged (m,)).
    """
    m = p.shape[0]
    keep_best = config.keep_best
    cost = lin.cost(None, p) if (keep_best or config.line_search) else np.full(m, np.inf)
    it = _Iterates(p, cost)
    tol_sq = config.step_tolerance_m ** 2
    for _ in range(config.max_iterations):
        if not _iterate(lin, it, config, tol_sq):
            break
    final = np.where((it.conv | (not keep_best))[:, None], it.p, it.best_p)
    if config.covariance_rule == "damped":
        missing = np.flatnonzero(~it.have_h)
        if missing.size:
            it.last_h[missing] = lin.normal(missing, final[missing])[0]
        cov = inverse3(it.last_h, config.damping)
    else:
        cov = inverse3(lin.normal(None, final)[0], 0.0)
    return final, cov, it.iters, it.conv


def _linearisation(engine: str, problems: BatchProblems, idx: np.ndarray,
                   config: RefineConfig):
    """(linearisation, driver) of an engine: the compiled engine runs the driver in machine code
    on the numpy engine's arrays."""
    if engine == "batch":
        from .batch import ArrayLinearisation

        return ArrayLinearisation(problems, idx, config), gauss_newton
    if engine == "compiled":
        try:
            from .compiled import CompiledLinearisation
            from .compiled import gauss_newton as compiled_gauss_newton
        except ImportError as exc:  # numba is a dependency; a broken install says so here
            raise FgRefineError(f"engine 'compiled' needs numba ({exc}); pip install numba, or "
                                "use engine 'batch' (the same results in numpy)") from None

        return CompiledLinearisation(problems, idx, config), compiled_gauss_newton
    from .graph import GraphLinearisation  # GTSAM loads on first use: batch workers start faster

    return GraphLinearisation(problems.rows(idx), config), gauss_newton


def _solve(problems: BatchProblems, config: RefineConfig, engine: str,
           with_cost: bool) -> BatchResult:
    """One pass of the driver (prior and ranges fused as independent). Under the ``marginal``
    rule a problem without a range comes back as its prior (iterations 0)."""
    pb = problems
    b = pb.prior_position.shape[0]
    position = pb.prior_position.astype(float, copy=True)
    covariance = pb.prior_covariance.astype(float, copy=True)
    iterations = np.zeros(b, dtype=np.int64)
    converged = np.ones(b, dtype=bool)
    cost = np.zeros(b)
    used = pb.weights > 0.0
    idx = np.arange(b) if config.covariance_rule == "damped" else \
        np.flatnonzero(used.any(axis=1))
    if idx.size:
        lin, driver = _linearisation(engine, pb, idx, config)
        final, cov, iters, conv = driver(lin, position[idx].copy(), config)
        position[idx], covariance[idx] = final, cov
        iterations[idx], converged[idx] = iters, conv
        if with_cost:
            cost[idx] = lin.cost(None, final)
    return BatchResult(position, covariance, iterations, converged, cost, used)


def inflate(problems: BatchProblems, unreported_variance_m2: float) -> np.ndarray:
    """``neighbour_uncertainty = "inflate"``: sigma'^2 = sigma^2 + u^T Sigma_j u, u the line of
    sight from the neighbour to the prior mean, or + ``unreported_variance_m2`` for a
    neighbour that reports no covariance. Returns sigma' (B, K)."""
    pb = problems
    extra = np.full(pb.sigmas.shape, unreported_variance_m2)
    if pb.covariances is not None:
        extra = np.where(pb.reported, line_of_sight_variance(
            pb.prior_position, pb.positions, pb.covariances), extra)
    return np.sqrt(pb.sigmas**2 + np.maximum(extra, 0.0))


def refine_problems(problems: BatchProblems, config: RefineConfig, engine: str = "batch",
                    with_cost: bool = True) -> BatchResult:
    """Algorithm 1 on every problem, by the chosen engine (see the module docstring).

    ``with_cost=False`` leaves ``cost`` at 0 (callers that do not read it skip its
    evaluation). ``fusion = "covariance_intersection"`` (fg_refine.ci) solves twice: w from the
    first solve, then the prior at Sigma~ / w and every range weight times (1 - w)."""
    if not isinstance(config, RefineConfig):
        raise FgRefineError(f"config must be a RefineConfig, got {config!r}")
    if engine not in ENGINES:
        raise FgRefineError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    pb = problems
    if config.fusion == "split_intersection":
        return _split_solve(pb, config, engine, with_cost)
    if config.neighbour_uncertainty == "inflate":
        pb = BatchProblems(pb.prior_position, pb.prior_covariance, pb.positions, pb.ranges,
                           inflate(pb, config.unreported_variance_m2), pb.weights)
    first = _solve(pb, config, engine, with_cost)
    if config.fusion == "independent":
        return first
    from .ci import weight_after_solve

    active = first.used.any(axis=1)
    w = np.ones(pb.prior_position.shape[0])
    if active.any():
        w[active] = weight_after_solve(pb.prior_covariance[active], first.covariance[active],
                                       config.prior_jitter_m2)
    # rows left with no range (w = 1) come back as their prior: the marginal rule's no-solve
    second = _solve(BatchProblems(pb.prior_position, pb.prior_covariance / w[:, None, None],
                                  pb.positions, pb.ranges, pb.sigmas,
                                  pb.weights * (1.0 - w)[:, None]), config, engine, with_cost)
    return BatchResult(second.position, second.covariance, first.iterations + second.iterations,
                       first.converged & second.converged, second.cost, second.used)


def _split_solve(pb: BatchProblems, config: RefineConfig, engine: str,
                 with_cost: bool) -> BatchResult:
    """Split covariance intersection (fg_refine.ci): omega from the prior's and the ranges'
    independent and dependent variances on the line of sight at the prior mean, then one solve
    with the prior at A_0 + D_0 / omega and each range at r^A + r^D / (1 - omega). A prior
    without an independent part given is all dependent, and so is a neighbour's report."""
    from .ci import split_weight

    a0 = pb.prior_independent if pb.prior_independent is not None else \
        np.zeros_like(pb.prior_covariance)
    d0 = pb.prior_covariance - a0
    r_ind = pb.sigmas**2 + config.unreported_variance_m2
    r_dep = np.zeros_like(pb.sigmas)
    if pb.covariances is not None:
        ind = pb.independent if pb.independent is not None else np.zeros_like(pb.covariances)
        los_ind = line_of_sight_variance(pb.prior_position, pb.positions, ind)
        los_all = line_of_sight_variance(pb.prior_position, pb.positions, pb.covariances)
        r_ind = np.where(pb.reported, pb.sigmas**2 + np.maximum(los_ind, 0.0), r_ind)
        r_dep = np.where(pb.reported, np.maximum(los_all - los_ind, 0.0), 0.0)
    w = np.ones(pb.prior_position.shape[0])
    active = (pb.weights > 0.0).any(axis=1)
    if active.any():
        w[active] = split_weight(a0[active], d0[active], pb.prior_position[active],
                                 pb.positions[active], r_ind[active], r_dep[active],
                                 pb.weights[active])
    prior = a0 + d0 / w[:, None, None]
    sigma = np.sqrt(r_ind + r_dep / np.maximum(1.0 - w, MIN_SPLIT)[:, None])
    res = _solve(BatchProblems(pb.prior_position, prior, pb.positions, pb.ranges, sigma,
                               pb.weights), config, engine, with_cost)
    res.split = SplitSolve(w, prior, sigma)
    return res
