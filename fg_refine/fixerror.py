"""How correlated a UAV's fix errors are in time, estimated online from the fixes themselves
(``ConstantVelocity.fix_correlation = "estimated"``, fg_refine.motion).

A receiver reports a covariance Sigma with each fix, but not how its error e_t evolves. Real GNSS
errors are correlated over tens of seconds (multipath, atmosphere, the receiver's own filter);
the published model draws them independently every epoch. The node models e_t as a first-order
Gauss-Markov process of stationary covariance Sigma, e_t = rho e_{t-1} + w_t with
Cov(w_t) = (1 - rho^2) Sigma (rho = 0: white, as published), and estimates rho here.

The second difference of three consecutive fixes cancels the position and the velocity:

    D_t = z_t - 2 z_{t-1} + z_{t-2} = a_t dt^2 + (e_t - 2 e_{t-1} + e_{t-2}),
    Cov(e_t - 2 e_{t-1} + e_{t-2}) = (6 - 8 rho + 2 rho^2) Sigma = g(rho) Sigma,

with a_t dt^2 the platform's own acceleration over the step (variance sigma_a^2 dt^4 per axis,
the motion model's sigma_a). Whitened by the reported covariance, q_t = D_t^T Sigma^-1 D_t is
g chi-square with 3 degrees of freedom plus the motion's share, sigma_a^2 dt^4 tr(Sigma^-1). The
estimate is robust (a jump or an outlier fix spoils two samples, not the estimate):

    g^ = median_t(q_t - sigma_a^2 dt^4 tr(Sigma_t^-1)) / c_n,

c_n the one-sided 5 % quantile of the median of n chi2_3 samples (n the samples kept), so that
g^ is g's 95 % upper confidence limit and rho^ a lower limit: white fixes are found white (a
correlation is used as far as the samples show it, no further: with rho^ = 0.3 on white fixes
the filter would count their differences as more exact than they are). c_n comes from order
statistics: the k-th smallest of n samples lies below c with probability P(Bin(n, F(c)) >= k), F
the chi2_3 CDF; for odd n the median is the sample k = (n + 1) / 2 and c_n is exact, for even n
it is the mean of samples n / 2 and n / 2 + 1 and c_n the mean of their quantiles, which errs
towards white (3-5 % of medians below it instead of 5 %; tests/test_fixerror.py). The normal
approximation of the median's standard error (s = 1 / (2 f(m_3) m_3) relative, times sqrt(n), f
the chi2_3 density, m_3 its median, z = 1.645), g^ = median / m_3 (1 + z s / sqrt(n)), holds
only for many samples: at n = 32 it divides by 1.78 where c_32 = 1.68, and with one sample by
0.83 where c_1 = 0.352, calling 16 % of white receivers correlated instead of 5 %.
Then

    rho^ = 2 - sqrt(1 + max(g^, g_0) / 2)   (the root of g(rho) = g^ in [0, 1]),

clipped at 0. g_0 = median_t(sigma_a^2 dt^4 tr(Sigma_t^-1)) / 3 is the statistic's resolution:
an error whose second difference is smaller than the platform's own motion per degree of freedom
cannot be told from a constant one, and rho^ = 1 (an error that never changes, so that every fix
difference would be an exact measurement of the motion) would be the most overconfident answer.

Samples are kept only for three consecutive fixes of one accuracy regime (a receiver that starts
another error, fg_refine.node.REGIME_CHANGE, is not differenced across it), the last MEMORY of
them per UAV. Before the first sample rho^ = 0 and the row is not ``sampled``: the filter does
not use rho^ there but lets the error walk as far as any rho allows (fg_refine.motion).
A slow drift of the fix (a spoofer's) has no second difference and does not move rho^.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from .integrity import chi2_quantile

__all__ = ["FixCorrelation", "CHI2_3_MEDIAN", "CONFIDENCE", "MEMORY",  # noqa: F822
           "MEDIAN_LOWER_QUANTILE", "median_lower_quantile", "rho_from_g"]  # (module __getattr__)

#: The median of a chi-square variable with 3 degrees of freedom (regularised gamma P(3/2, x/2)
#: = 1/2; tests/test_fixerror.py checks it against fg_refine.integrity's chi-square CDF).
CHI2_3_MEDIAN = 2.365973884375338
#: One-sided: g^ is g's 95 % upper confidence limit (rho^ a lower one), so that white fixes are
#: found white (a correlation is used only as far as the samples show it).
CONFIDENCE = 0.05
#: The samples of q_t each UAV keeps (a memory bound: a receiver whose error changes character
#: is followed within this many epochs; the median of 32 three-dof samples is within about
#: 20 % of g).
MEMORY = 32


def _order_statistic_quantile(n: int, k: int, alpha: float) -> float:
    """The ``alpha`` quantile of the k-th smallest of n chi2_3 samples: F^-1(u) with u the root
    of P(Bin(n, u) >= k) = alpha (bisection; F the chi2_3 CDF)."""

    def tail(u: float) -> float:
        return sum(math.comb(n, j) * u**j * (1.0 - u) ** (n - j) for j in range(k, n + 1))

    lo, hi = 0.0, 1.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if tail(mid) < alpha else (lo, mid)
    return chi2_quantile(0.5 * (lo + hi), 3)


def median_lower_quantile(n: int, alpha: float = CONFIDENCE) -> float:
    """c_n: the ``alpha`` quantile of the median of n chi2_3 samples (the module docstring):
    the middle order statistic's for odd n, the mean of the two middle ones' for even n."""
    if n % 2:
        return _order_statistic_quantile(n, (n + 1) // 2, alpha)
    return 0.5 * (_order_statistic_quantile(n, n // 2, alpha)
                  + _order_statistic_quantile(n, n // 2 + 1, alpha))


@functools.cache
def _median_lower_quantiles() -> np.ndarray:
    """MEDIAN_LOWER_QUANTILE, computed on first use (about 20 ms of bisections, which a command
    that runs no fix-error filter, such as ``fg-refine reproduce``, does not pay)."""
    out = np.array([median_lower_quantile(n) for n in range(1, MEMORY + 1)])
    out.flags.writeable = False
    return out


def __getattr__(name: str):
    # MEDIAN_LOWER_QUANTILE: c_n for n = 1 .. MEMORY samples (index n - 1), at CONFIDENCE
    if name == "MEDIAN_LOWER_QUANTILE":
        return _median_lower_quantiles()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def rho_from_g(g: np.ndarray) -> np.ndarray:
    """The root in [0, 1] of g = 6 - 8 rho + 2 rho^2 (g clipped to [0, 6]): 2 - sqrt(1 + g/2)."""
    g = np.clip(np.asarray(g, dtype=float), 0.0, 6.0)
    return 2.0 - np.sqrt(1.0 + 0.5 * g)


class FixCorrelation:
    """rho^ of B receivers (the module docstring), fed one epoch of fixes at a time.

    Parameters
    ----------
    b : the number of rows (UAVs).
    accel_sigma_mps2 : sigma_a of the motion model (m/s^2 per axis): the platform's own share
        of the second difference.
    """

    def __init__(self, b: int, accel_sigma_mps2: float) -> None:
        self.accel_sigma_mps2 = float(accel_sigma_mps2)
        self._last = np.full((2, b, 3), np.nan)      # z_{t-1}, z_{t-2}; NaN: none in this regime
        self._samples = np.full((b, MEMORY), np.nan)  # q_t - motion share, oldest overwritten
        self._motion = np.full((b, MEMORY), np.nan)   # the motion's share of each sample
        self._count = np.zeros(b, dtype=np.int64)
        self._dt = np.full(b, np.nan)                 # the spacing the samples were taken at
        self.rho1 = np.zeros(b)                       # rho^ at that spacing

    def observe(self, fix_available, fix_position, fix_covariance, new_regime, dt_s: float):
        """One epoch: rows with a fix add a sample when their last two epochs had fixes of the
        same regime (``new_regime`` (B,) starts the differencing afresh); rows without a fix
        break the chain. ``dt_s``: the epoch's length (s)."""
        avail = np.asarray(fix_available, dtype=bool)
        z = np.asarray(fix_position, dtype=float)
        restart = avail & np.asarray(new_regime, dtype=bool)
        self._last[:, restart] = np.nan
        rows = np.flatnonzero(avail & np.isfinite(self._last).all(axis=(0, 2)))
        if rows.size:
            d = z[rows] - 2.0 * self._last[0, rows] + self._last[1, rows]
            info = np.linalg.inv(np.asarray(fix_covariance, dtype=float)[rows])
            q = np.einsum("bi,bij,bj->b", d, info, d)
            motion = self.accel_sigma_mps2**2 * dt_s**4 * np.trace(info, axis1=1, axis2=2)
            self._samples[rows, self._count[rows] % MEMORY] = q - motion
            self._motion[rows, self._count[rows] % MEMORY] = motion
            self._count[rows] += 1
            self._dt[rows] = dt_s
            n = np.minimum(self._count[rows], MEMORY)
            g = np.nanmedian(self._samples[rows], axis=1) / _median_lower_quantiles()[n - 1]
            floor = np.nanmedian(self._motion[rows], axis=1) / 3.0
            self.rho1[rows] = rho_from_g(np.maximum(g, floor))
        self._last[1] = np.where(avail[:, None], self._last[0], np.nan)
        self._last[0] = np.where(avail[:, None], z, np.nan)

    @property
    def sampled(self) -> np.ndarray:
        """(B,) rows with at least one sample: rho^ is an estimate there, and unknown (anything
        in [0, 1]) elsewhere; the filter then walks the error (fg_refine.motion, "unknown")."""
        return self._count > 0

    def rho(self, dt_s: float) -> np.ndarray:
        """rho^ (B,) for an epoch of ``dt_s`` seconds: the estimate's time constant
        tau = -dt' / ln rho^ (dt' the spacing it was estimated at) carried to dt_s,
        exp(-dt_s / tau) = rho^ ** (dt_s / dt'); 0 before any sample."""
        out = np.zeros_like(self.rho1)
        known = np.isfinite(self._dt) & (self.rho1 > 0.0)
        if known.any():
            out[known] = self.rho1[known] ** (dt_s / self._dt[known])
        return out
