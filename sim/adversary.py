"""Adversary models: what a malicious UAV broadcasts instead of its refined state.

An attack is a class with ``broadcast(truth, malicious, rng) -> (positions, covariances)``:
``truth`` (N, 3) true positions this epoch (metres), ``malicious`` (N,) bool, ``rng`` the run's
adversary stream. It returns the positions every malicious UAV broadcasts (rows of honest UAVs
are ignored) and their reported covariances ((N, 3, 3), or None for "no covariance"). Attacks
draw a fixed amount of randomness per epoch, so the stream stays aligned whatever else happens.
Register a new attack in ``ATTACK_MODELS``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scenario import Adversary

__all__ = ["Spoofing", "ATTACK_MODELS", "make_attack"]


@dataclass(frozen=True)
class Spoofing:
    """The published attack: each epoch, truth + U(-box_m, box_m) on each axis (a fresh draw),
    no covariance."""

    box_m: float = 20.0

    def broadcast(self, truth: np.ndarray, malicious: np.ndarray, rng: np.random.Generator):
        offset = rng.uniform(-self.box_m, self.box_m, truth.shape)
        return truth + offset, None


ATTACK_MODELS = {"spoofing": lambda cfg: Spoofing(cfg.spoof_box_m)}


def make_attack(config: Adversary):
    """The attack object of an ``[adversary]`` section."""
    return ATTACK_MODELS[config.attack](config)
