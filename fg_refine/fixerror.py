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

    g^ = median_t(q_t - sigma_a^2 dt^4 tr(Sigma_t^-1)) / m_3 * (1 + z s / sqrt(n)),

with m_3 the median of chi2_3, n the samples, s = 1 / (2 f(m_3) m_3) the relative standard
error of a median of chi2_3 samples times sqrt(n) (f the chi2_3 density) and z = 1.645: g at its
one-sided 95 % upper limit, so that rho^ is a lower limit and white fixes are found white (a
correlation is used as far as the samples show it, no further: with rho^ = 0.3 on white fixes
the filter would count their differences as more exact than they are), and

    rho^ = 2 - sqrt(1 + max(g^, g_0) / 2)   (the root of g(rho) = g^ in [0, 1]),

clipped at 0. g_0 = median_t(sigma_a^2 dt^4 tr(Sigma_t^-1)) / 3 is the statistic's resolution:
an error whose second difference is smaller than the platform's own motion per degree of freedom
cannot be told from a constant one, and rho^ = 1 (an error that never changes, so that every fix
difference would be an exact measurement of the motion) would be the most overconfident answer.

Samples are kept only for three consecutive fixes of one accuracy regime (a receiver that starts
another error, fg_refine.node.REGIME_CHANGE, is not differenced across it), the last MEMORY of
them per UAV. Before the first sample rho^ = 0: the receiver's report is taken as it is given.
A slow drift of the fix (a spoofer's) has no second difference and does not move rho^.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["FixCorrelation", "CHI2_3_MEDIAN", "MEDIAN_SE", "CONFIDENCE_Z", "MEMORY",
           "rho_from_g"]

#: The median of a chi-square variable with 3 degrees of freedom (regularised gamma P(3/2, x/2)
#: = 1/2; tests/test_fixerror.py checks it against fg_refine.integrity's chi-square CDF).
CHI2_3_MEDIAN = 2.365973884375338
#: The standard error of the median of n chi2_3 samples relative to that median, times sqrt(n):
#: 1 / (2 f(m_3) m_3), f(x) = sqrt(x) exp(-x / 2) / sqrt(2 pi) the chi2_3 density (the
#: asymptotic variance of a sample median is 1 / (4 n f(m)^2)); 1.1241.
MEDIAN_SE = 1.0 / (2.0 * math.sqrt(CHI2_3_MEDIAN / (2.0 * math.pi))
                   * math.exp(-CHI2_3_MEDIAN / 2.0) * CHI2_3_MEDIAN)
#: One-sided 95 % normal quantile: g^ is taken at its upper confidence limit, so that white
#: fixes are found white (a correlation is used only as far as the samples show it).
CONFIDENCE_Z = 1.6449
#: The samples of q_t each UAV keeps (a memory bound: a receiver whose error changes character
#: is followed within this many epochs; the median of 32 three-dof samples is within about
#: 20 % of g).
MEMORY = 32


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
            g = np.nanmedian(self._samples[rows], axis=1) / CHI2_3_MEDIAN
            n = np.minimum(self._count[rows], MEMORY)
            g = g * (1.0 + CONFIDENCE_Z * MEDIAN_SE / np.sqrt(n))
            floor = np.nanmedian(self._motion[rows], axis=1) / 3.0
            self.rho1[rows] = rho_from_g(np.maximum(g, floor))
        self._last[1] = np.where(avail[:, None], self._last[0], np.nan)
        self._last[0] = np.where(avail[:, None], z, np.nan)

    def rho(self, dt_s: float) -> np.ndarray:
        """rho^ (B,) for an epoch of ``dt_s`` seconds: the estimate's time constant
        tau = -dt' / ln rho^ (dt' the spacing it was estimated at) carried to dt_s,
        exp(-dt_s / tau) = rho^ ** (dt_s / dt'); 0 before any sample."""
        out = np.zeros_like(self.rho1)
        known = np.isfinite(self._dt) & (self.rho1 > 0.0)
        if known.any():
            out[known] = self.rho1[known] ** (dt_s / self._dt[known])
        return out
