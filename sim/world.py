"""The simulated world's pieces, each drawing from its own random stream.

Streams are split per component with numpy's SeedSequence, so every component draws the same
numbers for the same seed whatever the estimator does: two arms of a paired comparison (trust vs
no trust, preset A vs B) see the same truth, fixes, losses, ranges and attacks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scenario import Scenario

__all__ = ["STREAMS", "streams", "Truth", "reflect", "range_sigma"]

#: Names of the independent random streams of one run, in spawn order.
STREAMS = ("motion", "scales", "fix_noise", "loss", "ranging", "adversary_choice",
           "adversary_noise", "initial", "cohort", "links")


def streams(seed: int) -> dict[str, np.random.Generator]:
    """One generator per component, spawned from ``SeedSequence(seed)``."""
    children = np.random.SeedSequence(seed).spawn(len(STREAMS))
    return {name: np.random.default_rng(child)
            for name, child in zip(STREAMS, children, strict=True)}


def reflect(p: np.ndarray, v: np.ndarray, box_m: float) -> None:
    """Mirror coordinates that left [0, box_m] back inside and flip that velocity (in place)."""
    low = p < 0.0
    p[low] = -p[low]
    v[low] = -v[low]
    high = p > box_m
    p[high] = 2.0 * box_m - p[high]
    v[high] = -v[high]
    np.clip(p, 0.0, box_m, out=p)  # a step longer than the box cannot leave it either


def range_sigma(distance_m: np.ndarray, scenario: Scenario) -> np.ndarray:
    """sigma_d = sigma0 + slope * d (metres)."""
    return scenario.ranging.sigma0_m + scenario.ranging.slope * distance_m


@dataclass
class Truth:
    """True positions and velocities of all UAVs (bounded random walk, reflective walls)."""

    position: np.ndarray  # (N, 3) metres
    velocity: np.ndarray  # (N, 3) m/s

    @classmethod
    def initial(cls, scenario: Scenario, rng: np.random.Generator) -> Truth:
        w, m = scenario.world, scenario.motion
        p = rng.uniform(0.0, w.box_m, (w.n_uavs, 3))
        v = np.clip(rng.normal(0.0, m.init_speed_sigma_mps, (w.n_uavs, 3)),
                    -m.init_speed_clip_mps, m.init_speed_clip_mps)
        return cls(p, v)

    def step(self, scenario: Scenario, rng: np.random.Generator) -> None:
        """v += N(0, accel^2), clip to +-speed_clip, p += v dt, reflect."""
        m = scenario.motion
        self.velocity += rng.normal(0.0, m.accel_sigma_mps, self.velocity.shape)
        np.clip(self.velocity, -m.speed_clip_mps, m.speed_clip_mps, out=self.velocity)
        self.position += self.velocity * scenario.world.dt_s
        reflect(self.position, self.velocity, scenario.world.box_m)
