"""Adversary models: what a malicious UAV broadcasts and how it tampers with ranging.

Malicious UAVs run no estimator. Each epoch an attack returns the position (and optionally the
covariance) every malicious UAV broadcasts, and may change the ranges that honest UAVs measure
to it (a ranging reply can be delayed or, with more effort, advanced). One attack object serves
one run and may keep state across its epochs; all its randomness comes from the run's adversary
stream. Distances in metres.

Models and the ``[adversary]`` parameters they read:

- ``spoofing`` (published): truth + U(-spoof_box_m, spoof_box_m) per axis, a fresh draw each
  epoch, no covariance.
- ``covariance-lie``: the same spoofed positions, claiming covariance claimed_sigma_m^2 I (a
  tiny, confident lie).
- ``range-enlarge``: broadcasts honestly (truth + N(0, report_sigma_m^2), with that covariance)
  but every range measured to it reads range_bias_m longer (a delayed reply).
- ``range-reduce``: as range-enlarge, ranges read range_bias_m shorter (clipped at 0).
- ``collusion``: all malicious UAVs of a run shift their broadcasts by one shared offset (a
  random direction, collusion_offset_m long, drawn once per run), so their reports are mutually
  consistent; no covariance.
- ``drift``: each malicious UAV walks its report away along its own random direction by
  drift_m_per_epoch per epoch (below any per-epoch jump test), claiming report_sigma_m^2 I.
- ``on-off``: spoofing for on_epochs, then honest-looking broadcasts for off_epochs, repeating.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .scenario import Adversary

__all__ = ["ATTACK_MODELS", "make_attack", "Spoofing", "CovarianceLie", "RangeBias",
           "Collusion", "Drift", "OnOff"]


def _isotropic(sigma_m: float, n: int) -> np.ndarray:
    """n covariances sigma_m^2 I (m^2)."""
    return np.broadcast_to(sigma_m**2 * np.eye(3), (n, 3, 3)).copy()


def _honest_report(truth: np.ndarray, sigma_m: float, rng: np.random.Generator):
    return truth + rng.normal(0.0, sigma_m, truth.shape), _isotropic(sigma_m, truth.shape[0])


class _Attack:
    """Default behaviour: truthful ranging."""

    #: Whether ``ranges`` changes anything (the run loop skips it otherwise).
    tampers_ranges = False

    def ranges(self, epoch: int, measured: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Ranges (metres) honest UAVs measure to malicious ones, given the untampered ones."""
        return measured


@dataclass
class Spoofing(_Attack):
    box_m: float = 20.0

    def broadcast(self, epoch, truth, malicious, rng):
        return truth + rng.uniform(-self.box_m, self.box_m, truth.shape), None


@dataclass
class CovarianceLie(_Attack):
    box_m: float = 20.0
    claimed_sigma_m: float = 0.05

    def broadcast(self, epoch, truth, malicious, rng):
        pos = truth + rng.uniform(-self.box_m, self.box_m, truth.shape)
        return pos, _isotropic(self.claimed_sigma_m, truth.shape[0])


@dataclass
class RangeBias(_Attack):
    bias_m: float = 5.0
    report_sigma_m: float = 1.0

    tampers_ranges = True

    def broadcast(self, epoch, truth, malicious, rng):
        return _honest_report(truth, self.report_sigma_m, rng)

    def ranges(self, epoch, measured, rng):
        return np.maximum(measured + self.bias_m, 0.0)


@dataclass
class Collusion(_Attack):
    offset_m: float = 15.0
    offset: np.ndarray | None = field(default=None, repr=False)

    def broadcast(self, epoch, truth, malicious, rng):
        direction = rng.normal(size=3)  # drawn every epoch to keep the stream aligned
        if self.offset is None:
            self.offset = self.offset_m * direction / np.linalg.norm(direction)
        return truth + self.offset, None


@dataclass
class Drift(_Attack):
    rate_m: float = 0.3
    report_sigma_m: float = 1.0
    directions: np.ndarray | None = field(default=None, repr=False)

    def broadcast(self, epoch, truth, malicious, rng):
        draw = rng.normal(size=truth.shape)
        if self.directions is None:
            self.directions = draw / np.linalg.norm(draw, axis=1, keepdims=True)
        pos = truth + self.directions * self.rate_m * (epoch + 1)
        return pos, _isotropic(self.report_sigma_m, truth.shape[0])


@dataclass
class OnOff(_Attack):
    box_m: float = 20.0
    on_epochs: int = 5
    off_epochs: int = 5
    report_sigma_m: float = 1.0

    def broadcast(self, epoch, truth, malicious, rng):
        spoof = truth + rng.uniform(-self.box_m, self.box_m, truth.shape)
        honest_pos, honest_cov = _honest_report(truth, self.report_sigma_m, rng)
        if epoch % (self.on_epochs + self.off_epochs) < self.on_epochs:
            return spoof, None
        return honest_pos, honest_cov


ATTACK_MODELS = {
    "spoofing": lambda c: Spoofing(c.spoof_box_m),
    "covariance-lie": lambda c: CovarianceLie(c.spoof_box_m, c.claimed_sigma_m),
    "range-enlarge": lambda c: RangeBias(c.range_bias_m, c.report_sigma_m),
    "range-reduce": lambda c: RangeBias(-c.range_bias_m, c.report_sigma_m),
    "collusion": lambda c: Collusion(c.collusion_offset_m),
    "drift": lambda c: Drift(c.drift_m_per_epoch, c.report_sigma_m),
    "on-off": lambda c: OnOff(c.spoof_box_m, c.on_epochs, c.off_epochs, c.report_sigma_m),
}


def make_attack(config: Adversary):
    """A fresh attack object (for one run) of an ``[adversary]`` section."""
    return ATTACK_MODELS[config.attack](config)
