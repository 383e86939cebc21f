"""The compiled engine of the Gauss-Newton driver: fg_refine.solver's iteration, one problem at a
time, in machine code (numba, cached on disk next to this file).

This is a backend of the same logic, not a second method. For each problem it runs exactly the
rules of ``solver.gauss_newton`` on the normal equations and the cost of ``batch`` (the numpy
engine, which stays the reference):

    H = Lambda + sum_k w_k u_k u_k^T / s_k^2,   g = Lambda (p - p~) + sum_k w_k u_k e_k / s_k,
    (H + eps I) Delta = -g  (3 x 3 Cholesky),   line search by halving,   keep-best,

and it performs the same floating-point operations in the same order as the numpy engine does on
this machine (numpy sums a row of fewer than 8 terms left to right and longer rows pairwise with
8 accumulators; its einsum over 3 terms adds the first and the third, then the second), so the
two give the same bits, not just the same metres. ``tests/test_compiled.py`` holds them equal
(to 1e-10 m, and counts the problems that are bit-identical). The covariance is not compiled:
the kernel returns the normal matrix the rule asks for and ``solver.inverse3`` inverts it, with
its fallbacks for matrices that are not positive definite.

The first call on a fresh machine compiles the kernel (a few seconds, docs/benchmarks.md); later
processes load it from numba's cache.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .batch import ArrayLinearisation
from .config import COST_RTOL, MAX_HALVINGS, RefineConfig
from .solver import inverse3

__all__ = ["CompiledLinearisation", "gauss_newton", "KERNEL_CODES"]

#: The robust kernels by code inside the compiled loop.
KERNEL_CODES = {"none": 0, "huber": 1, "cauchy": 2, "tukey": 3}


@njit(cache=True)
def _row_sum(a, n):
    """sum(a[:n]) in numpy's order: left to right below 8 terms, else pairwise in 8 lanes."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return res
    r = a[:8].copy()
    i = 8
    stop = n - n % 8
    while i < stop:
        for j in range(8):
            r[j] += a[i + j]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        res += a[i]
        i += 1
    return res


@njit(cache=True)
def _weight_loss(e, code, c):
    """(weight, loss) of a whitened residual e (batch._kernel, term by term)."""
    a = abs(e)
    if code == 0:
        return 1.0, 0.5 * e * e
    if code == 1:
        if a <= c:
            return 1.0, 0.5 * e * e
        return c / a, c * a - 0.5 * c * c
    x = e / c
    q = x * x
    if code == 2:
        return 1.0 / (1.0 + q), 0.5 * c * c * math.log1p(q)
    if a <= c:
        t = 1.0 - q
        return t * t, c * c / 6.0 * (1.0 - t * t * t)
    return 0.0, c * c / 6.0


@njit(cache=True)
def _normal(p, info, prior, nb, ranges, s, active, n, code, c, near_sq, h, g, terms):
    """H (into h) and g (into g) of one problem at p: batch.ArrayLinearisation.normal."""
    for k in range(n):
        dx = p[0] - nb[k, 0]
        dy = p[1] - nb[k, 1]
        dz = p[2] - nb[k, 2]
        dist_sq = dx * dx + dy * dy + dz * dz
        dist = math.sqrt(dist_sq)
        use = active[k] and dist_sq >= near_sq
        e = (dist - ranges[k]) / s[k]
        w = 0.0
        if use:
            w = 1.0 if code == 0 else _weight_loss(e, code, c)[0]
        inv = 1.0 / (dist if use else 1.0)
        ux, uy, uz = dx * inv, dy * inv, dz * inv
        coef = w / (s[k] * s[k])
        cx, cy, cz = coef * ux, coef * uy, coef * uz
        ge = w * e / s[k]
        terms[0, k], terms[1, k], terms[2, k] = cx * ux, cy * uy, cz * uz
        terms[3, k], terms[4, k], terms[5, k] = cx * uy, cx * uz, cy * uz
        terms[6, k], terms[7, k], terms[8, k] = ge * ux, ge * uy, ge * uz
    for i in range(3):
        for j in range(3):
            h[i, j] = info[i, j]
    for i in range(3):
        h[i, i] += _row_sum(terms[i], n)
    xy, xz, yz = _row_sum(terms[3], n), _row_sum(terms[4], n), _row_sum(terms[5], n)
    h[0, 1] += xy
    h[1, 0] += xy
    h[0, 2] += xz
    h[2, 0] += xz
    h[1, 2] += yz
    h[2, 1] += yz
    d0, d1, d2 = p[0] - prior[0], p[1] - prior[1], p[2] - prior[2]
    for i in range(3):
        g[i] = (info[i, 0] * d0 + info[i, 2] * d2) + info[i, 1] * d1
        g[i] += _row_sum(terms[6 + i], n)


@njit(cache=True)
def _cost(p, info, prior, nb, ranges, s, active, n, code, c, losses):
    """The graph error of one problem at p: batch.ArrayLinearisation.cost."""
    acc = 0.0
    for i in range(3):
        for j in range(3):
            acc += (p[i] - prior[i]) * info[i, j] * (p[j] - prior[j])
    for k in range(n):
        d0, d1, d2 = p[0] - nb[k, 0], p[1] - nb[k, 1], p[2] - nb[k, 2]
        dist = math.sqrt((d0 * d0 + d2 * d2) + d1 * d1)
        loss = _weight_loss((dist - ranges[k]) / s[k], code, c)[1]
        losses[k] = loss if active[k] else 0.0
    return 0.5 * acc + _row_sum(losses, n)


@njit(cache=True)
def _step(h, g, damping, delta):
    """delta = -(h + damping I)^-1 g by solver.cholesky3 and _chol_solve; False where h +
    damping I is not numerically positive definite or the step is not finite."""
    a00 = h[0, 0] + damping
    ok = a00 > 0.0
    l00 = math.sqrt(a00 if ok else 1.0)
    l10 = h[1, 0] / l00
    l20 = h[2, 0] / l00
    d1 = h[1, 1] + damping - l10 * l10
    ok = ok and d1 > 0.0
    l11 = math.sqrt(d1 if ok else 1.0)
    l21 = (h[2, 1] - l20 * l10) / l11
    d2 = h[2, 2] + damping - l20 * l20 - l21 * l21
    ok = ok and d2 > 0.0
    l22 = math.sqrt(d2 if ok else 1.0)
    y0 = -g[0] / l00
    y1 = (-g[1] - l10 * y0) / l11
    y2 = (-g[2] - l20 * y0 - l21 * y1) / l22
    delta[2] = y2 / l22
    delta[1] = (y1 - l21 * delta[2]) / l11
    delta[0] = (y0 - l10 * delta[1] - l20 * delta[2]) / l00
    return ok and math.isfinite(delta[0]) and math.isfinite(delta[1]) and \
        math.isfinite(delta[2])


@njit(cache=True)
def _solve_one(p, info, prior, nb, ranges, s, active, code, c, near_sq, damping, line_search,
               keep_best, max_iterations, tol_sq, marginal, h_out, scratch):
    """solver.gauss_newton's loop for one problem from p (updated in place to the answer);
    h_out gets the normal matrix the covariance rule inverts; ``scratch`` the work arrays,
    allocated once for all problems by :func:`_solve_all`. Returns (iterations, converged)."""
    n = ranges.shape[0]
    terms, losses, h, g, delta, new_p, best_p = scratch
    best_p[:] = p
    cost = _cost(p, info, prior, nb, ranges, s, active, n, code, c, losses) \
        if (keep_best or line_search) else np.inf
    best_cost, have_h, conv, iters = cost, False, False, 0
    for _ in range(max_iterations):
        iters += 1
        _normal(p, info, prior, nb, ranges, s, active, n, code, c, near_sq, h, g, terms)
        if not _step(h, g, damping, delta):
            break
        for i in range(3):
            new_p[i] = p[i] + delta[i]
        if not (math.isfinite(new_p[0]) and math.isfinite(new_p[1]) and
                math.isfinite(new_p[2])):
            break
        h_out[:, :] = h
        have_h = True
        step_sq = (delta[0] * delta[0] + delta[2] * delta[2]) + delta[1] * delta[1]
        big = step_sq >= tol_sq
        if line_search and big:
            limit = cost * (1.0 + COST_RTOL)
            trial = _cost(new_p, info, prior, nb, ranges, s, active, n, code, c, losses)
            for _ in range(MAX_HALVINGS):
                if trial <= limit:
                    break
                for i in range(3):
                    delta[i] *= 0.5
                    new_p[i] = p[i] + delta[i]
                trial = _cost(new_p, info, prior, nb, ranges, s, active, n, code, c, losses)
            if not trial <= limit:
                break  # no descent: stop where it is
            cost = trial
        p[:] = new_p
        if keep_best:
            if not (line_search and big):
                cost = _cost(p, info, prior, nb, ranges, s, active, n, code, c, losses)
            if cost < best_cost:
                best_p[:], best_cost = p, cost
        if step_sq < tol_sq:
            conv = True
            break
    if keep_best and not conv:
        p[:] = best_p
    if marginal or not have_h:
        _normal(p, info, prior, nb, ranges, s, active, n, code, c, near_sq, h_out, g, terms)
    return iters, conv


@njit(cache=True)
def _solve_all(p, info, prior, nb, ranges, s, active, code, c, near_sq, damping, line_search,
               keep_best, max_iterations, tol_sq, marginal):
    m = p.shape[0]
    h_out = np.empty((m, 3, 3))
    iters = np.zeros(m, dtype=np.int64)
    conv = np.zeros(m, dtype=np.bool_)
    scratch = (np.empty((9, ranges.shape[1])), np.empty(ranges.shape[1]), np.empty((3, 3)),
               np.empty(3), np.empty(3), np.empty(3), np.empty(3))
    for b in range(m):
        iters[b], conv[b] = _solve_one(
            p[b], info[b], prior[b], nb[b], ranges[b], s[b], active[b], code, c, near_sq,
            damping, line_search, keep_best, max_iterations, tol_sq, marginal, h_out[b],
            scratch)
    return h_out, iters, conv


@njit(cache=True)
def _cost_all(p, info, prior, nb, ranges, s, active, code, c):
    m, n = p.shape[0], ranges.shape[1]
    out, losses = np.empty(m), np.empty(n)
    for b in range(m):
        out[b] = _cost(p[b], info[b], prior[b], nb[b], ranges[b], s[b], active[b], n, code, c,
                       losses)
    return out


class CompiledLinearisation(ArrayLinearisation):
    """The numpy engine's arrays (prior information, s_k, the active mask: prepared in numpy,
    once) with its cost evaluated by the compiled kernel."""

    def __init__(self, problems, idx: np.ndarray, config: RefineConfig) -> None:
        super().__init__(problems, idx, config)
        c = config.kernel_threshold
        self.code, self.c = KERNEL_CODES[config.kernel], 0.0 if c is None else float(c)
        for name in ("info", "prior_position", "positions", "ranges", "s"):
            setattr(self, name, np.ascontiguousarray(getattr(self, name), dtype=float))
        self.active = np.ascontiguousarray(self.active)

    def cost(self, idx: np.ndarray | None, p: np.ndarray) -> np.ndarray:
        arrays = self.take(idx, "info", "prior_position", "positions", "ranges", "s", "active")
        return _cost_all(np.ascontiguousarray(p, dtype=float), *arrays, self.code, self.c)


def gauss_newton(lin: CompiledLinearisation, p: np.ndarray, config: RefineConfig):
    """``solver.gauss_newton`` compiled: the same contract, (position, covariance, iterations,
    converged) of every problem of ``lin`` from points p (m, 3)."""
    p = np.ascontiguousarray(p, dtype=float)
    marginal = config.covariance_rule == "marginal"
    h, iters, conv = _solve_all(
        p, lin.info, lin.prior_position, lin.positions, lin.ranges, lin.s, lin.active, lin.code,
        lin.c, float(lin.near_sq), float(config.damping), bool(config.line_search),
        bool(config.keep_best), int(config.max_iterations), float(config.step_tolerance_m) ** 2,
        marginal)
    return p, inverse3(h, 0.0 if marginal else config.damping), iters, conv
