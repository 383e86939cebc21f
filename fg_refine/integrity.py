"""Own-fix integrity: is this UAV's own fix consistent with the ranges it measures?

Model. The fix is z = p + b + n: p the true position, n ~ N(0, Sigma_z) the noise the receiver
reports (white from epoch to epoch), and b an error it does not report. An honest receiver has
b = 0 (H0); a spoofed or jumped one has b != 0 (H1), taken as constant over a window. A range d_j
to neighbour j, whose broadcast position is p_j = p_j,true + e_j with reported covariance
Sigma_j (grown by the neighbour's motion since it wrote the message,
IntegrityConfig.neighbour_speed_mps), taken at the fix:

    r_j = ||z - p_j|| - d_j - c_j  ~=  u_j^T b + u_j^T n - u_j^T e_j + w_j,
    u_j = (z - p_j) / ||z - p_j||,   c_j = tr(P_j S_j) / (2 ||z - p_j||),   P_j = I - u_j u_j^T,

where S_j = Sigma_z + Sigma_j and c_j centres the second-order term (a point off by a random
e lies on average |e_perp|^2 / (2 d) further away; its variance tr((P S)^2) / (2 d^2) joins the
range noise w_j ~ N(0, sigma_j^2)). The residuals of one window are correlated: n is shared by
the ranges of one epoch, e_j by the ranges to neighbour j, decorrelating from one report to
the next as the neighbour's filter corrects it: reports k epochs apart are correlated by rho^k,
rho = tr(Sigma_j (Sigma_j + Q)^-1) / 3 with Q = (v dt)^2 I the neighbour's motion over an
epoch (IntegrityConfig.neighbour_speed_mps), the lag-one correlation P (P + Q)^-1 of a
position filter's error. (Taken as constant over the window, an error the neighbour corrects
looked like a bias of this UAV's fix: attack-free, 0.13 % of the published world's tests
exceeded chi2_3(1 - 1e-5), 135 times alpha; with the decorrelation 0.009 %.) With that
covariance C (fg_refine.integrity.FixIntegrity._entries), b is the
generalised least-squares fit, Huber-reweighted so that one bad range cannot move it,

    b^ = J^-1 U^T C^-1 r,   J = U^T C^-1 U,   T = b^T J b,

chi-square with rank(J) <= 3 dof under H0 (the 3-dof limit is conservative where the lines of
sight span fewer directions). The fix is suspect when, for a bias that began 2 epochs ago (a
jump) or one that spans the window (a drift), T > chi2_3(1 - alpha) AND the corrected fix
explains the ranges: what the fit leaves, r(b)^T C^-1 r(b) at z - b^ (after two Gauss-Newton
steps on the ranges, for offsets too large for the linear model), is within chi2(1 - alpha) of
max(m - 3, 1) dof for m ranges. A liar's fresh lies are not one constant bias, so they fail it.

Witnesses. Only ranges to neighbours that report a covariance, that trust did not flag at the
previous epoch, and whose broadcasts move like a UAV: each step between consecutive epochs'
positions within chi2_3(1 - alpha) of the two reported covariances, and at least one such
step seen (a neighbour heard once is not checked yet). A spoofer that redraws its lie every
epoch testifies to nothing.

Because the residuals are taken at the fix itself, not at the node's state, the test does not
weaken when the state has followed a slow drift, and it clears by itself when the fix is
consistent again. What the node does with a suspect fix (the fix-error block of the
constant-velocity filter) is in fg_refine.node and fg_refine.motion.
"""

from __future__ import annotations

import math

import numpy as np

from .solver import inverse3

__all__ = ["FixIntegrity", "chi2_cdf", "chi2_quantile"]

#: The variance (m^2) that stands for "no information" in J's null space (a 10 km sigma).
MAX_BIAS_VARIANCE_M2 = 1e8
#: Iterations of the reweighted least squares (Huber weights at the previous fit).
IRLS_ITERATIONS = 2
#: The groups of rows packed together by their count of ranges (numerics only: the same
#: answers, smaller matrices).
PACK_GROUPS = ((2, 8), (9, 16), (17, 1 << 30))
#: Gauss-Newton steps on the ranges at the corrected fix, for the fit's leftover.
NONLINEAR_STEPS = 2


def chi2_cdf(x: float, dof: int) -> float:
    """P(X <= x) for X chi-square with ``dof`` degrees of freedom: the regularised lower
    incomplete gamma P(k/2, x/2) = (x/2)^(k/2) e^(-x/2) sum_n (x/2)^n / Gamma(k/2 + n + 1)."""
    if x <= 0.0:
        return 0.0
    s, y = dof / 2.0, x / 2.0
    term = math.exp(s * math.log(y) - y - math.lgamma(s + 1.0))
    total, n = term, 0
    while term > 1e-17 * total:
        n += 1
        term *= y / (s + n)
        total += term
    return min(total, 1.0)


def chi2_quantile(p: float, dof: int) -> float:
    """The x with chi2_cdf(x, dof) = p, 0 < p < 1 (bisection to 1e-12 relative)."""
    lo, hi = 0.0, 1.0
    while chi2_cdf(hi, dof) < p:
        hi *= 2.0
    while hi - lo > 1e-12 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if chi2_cdf(mid, dof) < p else (lo, mid)
    return 0.5 * (lo + hi)


class FixIntegrity:
    """The window of ranges heard at the fix of B rows, and the test (module docstring).

    window_epochs : W; width : ranges kept per epoch (the best links first); false_alarm :
    alpha, the level of both tests; huber_k : the Huber kernel's corner (sigmas).
    """

    def __init__(self, rows: int, window_epochs: int, width: int, false_alarm: float,
                 huber_k: float) -> None:
        self.huber_k = huber_k
        self.bias_limit = chi2_quantile(1.0 - false_alarm, 3)
        n = window_epochs * width
        # fit_limit[m]: the goodness-of-fit limit for m residuals, chi2 with max(m - 3, 1) dof
        self.fit_limit = np.array([np.inf] + [chi2_quantile(1.0 - false_alarm, max(m - 3, 1))
                                              for m in range(1, n + 1)])
        shape = (rows, window_epochs, width)
        self.ok = np.zeros(shape, dtype=bool)
        self.ids = np.full(shape, -1, dtype=np.int64)
        self.position = np.zeros(shape + (3,))  # p_j (m)
        self.range = np.zeros(shape)
        self.white = np.ones(shape)  # sigma_j^2: the range's own variance
        self.nb_cov = np.zeros(shape + (3, 3))
        self.fix = np.zeros((rows, window_epochs, 3))  # z (m)
        self.fix_cov = np.zeros((rows, window_epochs, 3, 3))
        # rho of each report: how much of its error the witness still has one epoch later
        self.nb_rho = np.zeros(shape)
        self._slot = 0

    def _record(self, available, fix, fix_cov, valid, ids, position, rng, sigma,
                covariance, step_m2) -> None:
        """This epoch's ranges (where there is a fix and ``valid``: a message with a reported
        covariance) into the window's oldest slot."""
        width = min(self.ok.shape[2], valid.shape[1])
        offset = fix[:, None, :] - position[:, :width]
        ok = available[:, None] & valid[:, :width] & (np.linalg.norm(offset, axis=-1) > 0.0)
        s = self._slot
        self.ok[:, s], self.ids[:, s], self.white[:, s] = False, -1, 1.0
        self.position[:, s], self.range[:, s], self.nb_cov[:, s] = 0.0, 0.0, 0.0
        self.ok[:, s, :width], self.ids[:, s, :width] = ok, np.where(ok, ids[:, :width], -1)
        self.position[:, s, :width] = np.where(ok[..., None], position[:, :width], 0.0)
        self.range[:, s, :width] = np.where(ok, rng[:, :width], 0.0)
        self.white[:, s, :width] = np.where(ok, sigma[:, :width] ** 2, 1.0)
        self.nb_cov[:, s, :width] = np.where(ok[..., None, None], covariance[:, :width], 0.0)
        # a witness's error is its filter's, corrected every epoch: its reports k epochs apart
        # are correlated by rho^k, rho = tr(S (S + Q)^-1) / 3 of each report's covariance S,
        # Q = (v dt)^2 I its motion over the epoch (the lag-one correlation P (P + Q)^-1 of a
        # position filter's error; Q = 0 would make the error constant over the window)
        eig = np.linalg.eigvalsh(self.nb_cov[:, s])
        self.nb_rho[:, s] = np.where(self.ok[:, s], np.mean(
            eig / np.maximum(eig + step_m2, 1e-300), axis=-1), 0.0)
        self.fix[:, s], self.fix_cov[:, s] = fix, fix_cov
        self._slot = (s + 1) % self.ok.shape[1]

    def _steady(self, row, slot, col):
        """Which entries come from a neighbour whose broadcasts move like a UAV: each step
        between its broadcasts of consecutive epochs in the window, p_j(t) - p_j(t-1), within
        chi2_3(1 - alpha) of the sum of the two reported covariances (which carry the motion
        between them, the ageing term of the test). A spoofer that redraws its lie every
        epoch fails at once; its ranges then testify to nothing."""
        w_max = self.ok.shape[1]
        age = (self._slot - 1 - slot) % w_max
        ids = self.ids[row, slot, col]
        order = np.lexsort((age, ids, row))
        r_o, id_o, age_o = row[order], ids[order], age[order]
        nxt = (r_o[1:] == r_o[:-1]) & (id_o[1:] == id_o[:-1]) & (age_o[1:] == age_o[:-1] + 1)
        a, b = order[:-1][nxt], order[1:][nxt]
        step = (self.position[row[a], slot[a], col[a]] - self.position[row[b], slot[b], col[b]])
        cov = self.nb_cov[row[a], slot[a], col[a]] + self.nb_cov[row[b], slot[b], col[b]]
        nis = np.einsum("ei,eij,ej->e", step, inverse3(cov, 0.0), step)
        jumped = np.zeros(row.shape, dtype=bool)
        jumped[a[nis > self.bias_limit]] = True
        jumped[b[nis > self.bias_limit]] = True
        checked = np.zeros(row.shape, dtype=bool)
        checked[a], checked[b] = True, True
        # one jump anywhere in the window discredits all of that neighbour's ranges, and a
        # neighbour heard once only has not been checked yet
        key = row * (ids.max() + 2 if ids.size else 1) + ids
        return np.isin(key, np.unique(key[checked])) & ~np.isin(key, np.unique(key[jumped]))

    def _entries(self, entries, tested):
        """The window's ranges ``entries`` (row, slot, column) of the rows ``tested``, padded per
        row to the most any of them has (m): u (B, m, 3) lines of sight at the fix, r (B, m)
        residuals ||z - p_j|| - d_j, age (B, m) epochs (0 the newest; -1 pads), and C (B, m, m)
        their covariance: range noise sigma_j^2 on the diagonal, the fix's noise
        u_i^T Sigma_z u_k between ranges of one epoch (it is white across epochs), and a
        neighbour's error u_i^T Sigma_j u_k between ranges to one neighbour, times rho^k for
        reports k epochs apart (the module docstring)."""
        w_max = self.ok.shape[1]
        row, slot, col = entries
        keep = np.isin(row, tested)
        row, slot, col = row[keep], slot[keep], col[keep]
        slot_row = row
        row = np.searchsorted(tested, row)
        b_rows = tested.size
        count = np.bincount(row, minlength=b_rows)
        m = max(int(count.max()) if count.size else 0, 1)
        at = np.arange(row.size) - np.concatenate([[0], np.cumsum(count)[:-1]])[row]
        offset = self.fix[slot_row, slot] - self.position[slot_row, slot, col]  # z - p_j
        dist = np.linalg.norm(offset, axis=1)
        u = np.zeros((b_rows, m, 3))
        r = np.zeros((b_rows, m))
        age = np.full((b_rows, m), -1)
        ids = np.full((b_rows, m), -1, dtype=np.int64)
        fix_cov = np.zeros((b_rows, m, 3, 3))
        nb_cov = np.zeros((b_rows, m, 3, 3))
        white = np.ones((b_rows, m))
        u[row, at] = unit = offset / dist[:, None]
        offsets = np.zeros((b_rows, m, 3))
        offsets[row, at] = offset
        # second order: a point off by e (covariance S) from where it is taken to be lies on
        # average |e_perp|^2 / (2 dist) further away, tr((I - u u^T) S) / (2 dist), for the
        # fix's noise and the neighbour's error alike; the residual is centred on it
        # (and it varies: var |e_perp|^2 / (2 dist) = tr((P S)^2) / (2 dist^2), P = I - u u^T,
        # added to the range's own variance)
        spread = self.fix_cov[slot_row, slot] + self.nb_cov[slot_row, slot, col]
        perp = np.eye(3) - unit[:, :, None] * unit[:, None, :]
        ps = perp @ spread
        excess = np.trace(ps, axis1=1, axis2=2) / (2.0 * dist)
        reach = np.zeros((b_rows, m))
        reach[row, at] = self.range[slot_row, slot, col] + excess
        r[row, at] = dist - reach[row, at]
        age[row, at] = (self._slot - 1 - slot) % w_max
        ids[row, at] = self.ids[slot_row, slot, col]
        fix_cov[row, at] = self.fix_cov[slot_row, slot]
        nb_cov[row, at] = self.nb_cov[slot_row, slot, col]
        white[row, at] = (self.white[slot_row, slot, col]
                          + np.einsum("eij,eji->e", ps, ps) / (2.0 * dist**2))
        ut = np.swapaxes(u, 1, 2)
        us_fix = np.matmul(u[:, :, None, :], fix_cov)[:, :, 0, :]  # u_i^T Sigma_z,i
        us_nb = np.matmul(u[:, :, None, :], nb_cov)[:, :, 0, :]
        same_epoch = (age[:, :, None] == age[:, None, :]) & (age[:, :, None] >= 0)
        same_nb = (ids[:, :, None] == ids[:, None, :]) & (ids[:, :, None] >= 0)
        nb_part = np.matmul(us_nb, ut)
        rho = np.zeros((b_rows, m))
        rho[row, at] = self.nb_rho[slot_row, slot, col]  # per report (_record)
        fading = np.sqrt(rho[:, :, None] * rho[:, None, :]) ** np.abs(age[:, :, None]
                                                                      - age[:, None, :])
        cov = (np.where(same_epoch, np.matmul(us_fix, ut), 0.0)
               + np.where(same_nb, fading * 0.5 * (nb_part + np.swapaxes(nb_part, 1, 2)), 0.0))
        idx = np.arange(m)
        cov[:, idx, idx] += white
        return u, r, age, cov, (offsets, reach)

    def _window_fit(self, u, r, use, cov, geometry):
        """:meth:`_gls` of the rows with two or more ranges in ``use``, packed to the most
        ranges one of them has (the other rows: b^ = 0, J = 0, T = 0, nothing left)."""
        b_rows = r.shape[0]
        count = use.sum(axis=1)
        out = (np.zeros((b_rows, 3)), np.zeros((b_rows, 3, 3)), np.zeros(b_rows),
               np.zeros(b_rows), count)
        rows = np.flatnonzero(count >= 2)
        if rows.size == 0:
            return out
        width = int(count[rows].max())
        cols = np.argsort(~use[rows], axis=1, kind="stable")[:, :width]
        pick = rows[:, None]
        found = self._gls(u[pick, cols], r[pick, cols], use[pick, cols],
                          cov[pick[:, :, None], cols[:, :, None], cols[:, None, :]],
                          tuple(g[pick, cols] for g in geometry))
        for target, value in zip(out[:4], found, strict=True):
            target[rows] = value
        return out

    def _gls(self, u, r, use, cov, geometry):
        """Generalised least squares of r ~= U b under C over the entries ``use`` (B, m), the
        others made inert (unit variance, no correlation, zero residual): b^ = J^-1 U^T C^-1 r,
        J = U^T C^-1 U, Huber-reweighted (a residual the previous fit puts beyond huber_k of its
        sigma has its variance divided by huber_k / z). Returns b^ (B, 3), J, T = b^T J b,
        what the fit leaves, (r - U b^)^T C^-1 (r - U b^) under the plain C (a neighbour the
        fit had to down-weight makes it large), and the count of ranges."""
        pair = use[:, :, None] & use[:, None, :]
        idx = np.arange(r.shape[1])
        plain = np.where(pair, cov, 0.0)
        plain[:, idx, idx] = np.where(use, cov[:, idx, idx], 1.0)
        u = np.where(use[..., None], u, 0.0)
        r = np.where(use, r, 0.0)
        sigma = np.sqrt(plain[:, idx, idx])
        rhs = np.concatenate([u, r[..., None]], axis=2)
        c = plain
        inv = np.linalg.inv(plain)  # C^-1, used for every plain solve below
        sol = np.matmul(inv, rhs)
        j_plain = np.matmul(np.swapaxes(u, 1, 2), sol[..., :3])
        j = j_plain
        for it in range(IRLS_ITERATIONS):
            if it:
                sol = np.linalg.solve(c, rhs)
                j = np.matmul(np.swapaxes(u, 1, 2), sol[..., :3])
            bias = np.einsum("bij,bj->bi", inverse3(j, 1.0 / MAX_BIAS_VARIANCE_M2),
                             np.einsum("bmi,bm->bi", u, sol[..., 3]))
            z = np.abs(r - np.einsum("bmi,bi->bm", u, bias)) / sigma
            c = plain.copy()
            c[:, idx, idx] /= np.minimum(1.0, self.huber_k / np.maximum(z, 1e-300))
        stat = np.einsum("bi,bij,bj->b", bias, j_plain, bias)
        return bias, j_plain, stat, self._leftover(bias, use, inv, *geometry)

    @staticmethod
    def _leftover(bias, use, inv, offsets, reach):
        """What the fit leaves, r(b)^T C^-1 r(b), with r(b) = ||z - b - p_j|| - d_j (centred)
        the ranges at the corrected fix: the smaller of its value at the linear b^ and after up
        to NONLINEAR_STEPS Gauss-Newton steps from there (r(b + delta) ~= r(b) - u(b)^T delta),
        each kept only where it lowers it. A large offset (a jump of a third of the range)
        leaves second-order residuals the linear model cannot explain; the steps remove them
        where the ranges determine b, and change nothing where they do not."""

        def at(b):
            diff = offsets - b[:, None, :]
            dist = np.maximum(np.linalg.norm(diff, axis=2), 1e-9)
            res = np.where(use, dist - reach, 0.0)
            return np.einsum("bm,bmn,bn->b", res, inv, res), res, np.where(
                use[..., None], diff / dist[..., None], 0.0)

        best, res, grad_u = at(bias)
        for _ in range(NONLINEAR_STEPS):
            sol = np.matmul(inv, np.concatenate([grad_u, res[..., None]], axis=2))
            j = np.matmul(np.swapaxes(grad_u, 1, 2), sol[..., :3])
            step = np.einsum("bij,bj->bi", inverse3(j, 1.0 / MAX_BIAS_VARIANCE_M2),
                             np.einsum("bmi,bm->bi", grad_u, sol[..., 3]))
            trial, trial_res, trial_u = at(bias + step)
            better = trial < best
            bias = np.where(better[:, None], bias + step, bias)
            best = np.where(better, trial, best)
            res = np.where(better[:, None], trial_res, res)
            grad_u = np.where(better[:, None, None], trial_u, grad_u)
        return np.maximum(best, 0.0)

    def _fit(self):
        """The test for a bias that began 2 epochs ago (a jump: the first window whose
        witnesses are checked) and one that has lasted the whole window (a drift). A window
        calls the fix biased when T exceeds chi2_3(1 - alpha), the corrected fix explains its
        ranges (what is left is within chi2(1 - alpha) of max(m - 3, 1) dof for m ranges: a
        liar's lies are not one constant bias), and it holds at least two ranges. Returns b^
        (B, 3), its covariance J^-1 (B, 3, 3) and T / limit (B,) of the window that exceeds
        its limit the most (0 where none passes)."""
        b_rows = self.ok.shape[0]
        row, slot, col = np.nonzero(self.ok)
        keep = self._steady(row, slot, col)
        entries = row[keep], slot[keep], col[keep]
        # rows with two ranges or more can be tested; they are packed in groups of similar
        # counts, so that a crowded row does not make every row's matrices large
        count = np.bincount(entries[0], minlength=b_rows)
        out = np.zeros(b_rows), np.zeros((b_rows, 3)), np.zeros((b_rows, 3, 3))
        for low, high in PACK_GROUPS:
            tested = np.flatnonzero((count >= low) & (count <= high))
            if tested.size:
                best, bias, info = self._fit_rows(*self._entries(entries, tested))
                out[0][tested], out[1][tested] = best, bias
                out[2][tested] = inverse3(info, 1.0 / MAX_BIAS_VARIANCE_M2)
        return out[1], out[2], out[0]

    def _fit_rows(self, u, r, age, cov, geometry):
        """The windows' fits of packed rows: (T / limit, b^, J) of the window that exceeds its
        limit the most (0, 0, 0 where none passes; :meth:`_fit`)."""
        w_max = self.ok.shape[1]
        best = np.zeros(r.shape[0])
        bias, info = np.zeros((r.shape[0], 3)), np.zeros((r.shape[0], 3, 3))
        for w in sorted({min(2, w_max), w_max}):
            b_w, j_w, t_w, left, count = self._window_fit(u, r, (age >= 0) & (age < w), cov,
                                                          geometry)
            fits = (count >= 2) & (left <= self.fit_limit[count])
            score = np.where(fits, t_w / self.bias_limit, 0.0)
            better = score > best
            best = np.where(better, score, best)
            bias = np.where(better[:, None], b_w, bias)
            info = np.where(better[:, None, None], j_w, info)
        return best, bias, info

    def check(self, available, fix, fix_cov, valid, ids, position, rng, sigma, covariance,
              step_m2: float = 0.0):
        """Record this epoch and test: (suspect (B,), T (B,), b^ (B, 3) and its covariance
        J^-1 (B, 3, 3) from the window that called the fix biased). ``step_m2``: the variance
        (m^2 per axis) of a witness's motion over one epoch, (v dt)^2, by which its error
        decorrelates from one report to the next (0: constant over the window)."""
        self._record(available, fix, fix_cov, valid, ids, position, rng, sigma, covariance,
                     float(step_m2))
        bias, bias_cov, score = self._fit()
        return available & (score > 1.0), score * self.bias_limit, bias, bias_cov
