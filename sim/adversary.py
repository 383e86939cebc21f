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

Attacks on the victims' own fixes (OWN_FIX_ATTACKS; the victims are honest UAVs, no UAV is
malicious, the reported covariance of a fix is left as the receiver claims):

- ``gnss-drift``: from epoch DRIFT_ONSET_EPOCH each victim's fix moves away at drift_mps along
  its own random horizontal direction;
- ``gnss-jump``: at epoch JUMP_ONSET_EPOCH each victim's fix jumps jump_m along its own random
  horizontal direction and stays offset;
- ``gnss-regional``: one spoofer at a random point of the box; from DRIFT_ONSET_EPOCH the
  victims are the UAVs nearest to it then, and all drift along one shared direction (coherent:
  ranges among victims agree);
- ``gnss-denied``: the victims have no fix from DRIFT_ONSET_EPOCH to the end (jamming).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .scenario import OWN_FIX_ATTACKS, Adversary

__all__ = ["ATTACK_MODELS", "make_attack", "Spoofing", "CovarianceLie", "RangeBias",
           "Collusion", "Drift", "OnOff", "OwnFix", "DRIFT_ONSET_EPOCH", "JUMP_ONSET_EPOCH",
           "SPOOFED_FIX_ONSETS"]

#: When the own-fix attacks start: after the published 10-epoch cold start.
DRIFT_ONSET_EPOCH = 12
JUMP_ONSET_EPOCH = 15
#: The epoch at which each attack that spoofs the victims' fixes starts (gnss-denied jams them
#: instead, from DRIFT_ONSET_EPOCH).
SPOOFED_FIX_ONSETS = {"gnss-drift": DRIFT_ONSET_EPOCH, "gnss-regional": DRIFT_ONSET_EPOCH,
                      "gnss-jump": JUMP_ONSET_EPOCH}


def _isotropic(sigma_m: float, n: int) -> np.ndarray:
    """n covariances sigma_m^2 I (m^2)."""
    return np.broadcast_to(sigma_m**2 * np.eye(3), (n, 3, 3)).copy()


def _honest_report(truth: np.ndarray, sigma_m: float, rng: np.random.Generator):
    return truth + rng.normal(0.0, sigma_m, truth.shape), _isotropic(sigma_m, truth.shape[0])


class _Attack:
    """Default behaviour: truthful ranging."""

    #: Whether ``ranges`` changes anything (the run loop skips it otherwise).
    tampers_ranges = False

    @property
    def predraws(self) -> bool:
        """Whether the attack defines :meth:`noise` (and with it ``drawn``), which then stand
        for :meth:`broadcast`: all epochs' draws made at the run's start, every run's
        broadcasts at once."""
        return type(self).noise is not _Attack.noise

    def ranges(self, epoch: int, measured: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Ranges (metres) honest UAVs measure to malicious ones, given the untampered ones."""
        return measured

    def noise(self, rng: np.random.Generator, epochs: int, n: int) -> np.ndarray | None:
        """All of a run's broadcast draws at once, (epochs, n, 3), for an attack whose every
        epoch draws one such (n, 3) block from ``rng`` and nothing else (numpy's generators
        give the same numbers drawn at once as block by block). Such an attack overrides this
        and defines ``drawn(truth, noise)``: the broadcasts of :meth:`broadcast` from truth
        (..., n, 3) and that epoch's block, for any leading shape (all runs at once). The
        others keep this None and are asked epoch by epoch (:meth:`broadcast`)."""
        return None


@dataclass
class Spoofing(_Attack):
    box_m: float = 20.0

    def broadcast(self, epoch, truth, malicious, rng):
        return self.drawn(truth, rng.uniform(-self.box_m, self.box_m, truth.shape))

    def noise(self, rng, epochs, n):
        return rng.uniform(-self.box_m, self.box_m, (epochs, n, 3))

    def drawn(self, truth, noise):
        return truth + noise, None


@dataclass
class CovarianceLie(Spoofing):
    """Spoofing's positions, claiming a covariance."""

    claimed_sigma_m: float = 0.05

    def drawn(self, truth, noise):
        cov = np.broadcast_to(self.claimed_sigma_m**2 * np.eye(3), truth.shape + (3,)).copy()
        return truth + noise, cov


@dataclass
class RangeBias(_Attack):
    bias_m: float = 5.0
    report_sigma_m: float = 1.0

    tampers_ranges = True

    def broadcast(self, epoch, truth, malicious, rng):
        return _honest_report(truth, self.report_sigma_m, rng)

    def noise(self, rng, epochs, n):  # _honest_report's draws, all epochs at once
        return rng.normal(0.0, self.report_sigma_m, (epochs, n, 3))

    def drawn(self, truth, noise):
        cov = np.broadcast_to(self.report_sigma_m**2 * np.eye(3), truth.shape + (3,)).copy()
        return truth + noise, cov

    def ranges(self, epoch, measured, rng):  # no draws: the same for all runs at once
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


class _NoBroadcastLie(_Attack):
    """The neighbours' side of an own-fix attack: nobody is malicious."""

    def broadcast(self, epoch, truth, malicious, rng):
        return truth, None


for _name in OWN_FIX_ATTACKS:
    ATTACK_MODELS[_name] = lambda c: _NoBroadcastLie()


@dataclass
class OwnFix:
    """An own-fix attack of one run (the module docstring). ``victims`` (N,) the chosen UAVs
    (for ``gnss-regional``: chosen at onset, the nearest to ``spoofer``), ``direction`` (N, 3)
    unit horizontal vectors (one shared vector for ``gnss-regional``)."""

    kind: str
    drift_mps: float
    jump_m: float
    victims: np.ndarray
    direction: np.ndarray
    spoofer: np.ndarray

    @classmethod
    def draw(cls, config: Adversary, box_m: float, victims: np.ndarray, rng) -> OwnFix:
        """The run's victims, directions and spoofer point, from its own-fix stream."""
        angle = rng.uniform(0.0, 2.0 * np.pi, victims.shape[0])
        spoofer = rng.uniform(0.0, box_m, 3)
        if config.attack == "gnss-regional":
            angle[:] = angle[0]
            victims = np.zeros_like(victims)  # chosen at onset
        direction = np.stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)], axis=1)
        return cls(config.attack, config.drift_mps, config.jump_m, victims.copy(), direction,
                   spoofer)

    @property
    def onset(self) -> int:
        return SPOOFED_FIX_ONSETS.get(self.kind, DRIFT_ONSET_EPOCH)

    def apply(self, epoch: int, dt_s: float, truth, fix_pos, available, n_victims: int) -> None:
        """Spoof or jam this epoch's fixes of the victims (in place); ``truth`` (N, 3)."""
        if epoch < self.onset:
            return
        if self.kind == "gnss-regional" and epoch == self.onset:
            nearest = np.argsort(np.linalg.norm(truth - self.spoofer, axis=1),
                                 kind="stable")[:n_victims]
            self.victims[nearest] = True
        v = self.victims
        if self.kind == "gnss-denied":
            available[v] = False
        elif self.kind == "gnss-jump":
            fix_pos[v] += self.jump_m * self.direction[v]
        else:
            fix_pos[v] += self.drift_mps * (epoch - self.onset + 1) * dt_s * self.direction[v]

    def attacked(self, epoch: int) -> np.ndarray:
        """Which UAVs' fixes are under attack at ``epoch``."""
        return self.victims & (epoch >= self.onset)


def make_attack(config: Adversary):
    """A fresh attack object (for one run) of an ``[adversary]`` section."""
    return ATTACK_MODELS[config.attack](config)
