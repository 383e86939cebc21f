"""What the centralized reference costs: a 100-run ensemble of the published world (serial) for
the centralized presets against the default, and the centre's cost per epoch as a run grows
longer, with its 10 s window and with a window as long as the run (nothing marginalised).

    python -m benchmarks.bench_centralized [--runs 100] [--epochs 90] [--presets A,B]

The presets that give each UAV a graph of its own (centralized-own-ranges,
centralized-neighbourhood) cost n graphs a run; ``--presets`` picks what to time.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import fg_refine as fr
import sim
from analysis.experiments import run_seeds
from sim.epoch import SimWorld
from sim.run import _candidates, platform_accel_sigma

PRESETS = ("default", "centralized", "centralized-smoother")


def _ensemble(runs: int, presets) -> None:
    seeds = run_seeds(1, runs)
    for preset in presets:
        scenario = sim.Scenario.paper().with_(refine={"preset": preset})
        start = time.perf_counter()
        sim.run_many_arrays(scenario, seeds, cramer_rao=False)
        seconds = time.perf_counter() - start
        print(f"{preset:22s}: {seconds:7.2f} s  ({seconds / runs * 1e3:.0f} ms a run of 30 "
              f"epochs x 10 UAVs, serial)")


def _per_epoch(epochs: int, lag_s: float) -> list[float]:
    """Seconds of the centre's step at each epoch of one long published run (20 % spoofers)."""
    scenario = sim.Scenario.paper().with_(world={"epochs": epochs})
    world = SimWorld(scenario, [3])
    b = world.n
    config = fr.CentralizedConfig(accel_sigma_mps2=platform_accel_sigma(scenario), lag_s=lag_s)
    centre = fr.CentralizedSwarm(config, world.initial.reshape(b, 3),
                                 world.initial_cov.reshape(b, 3, 3), id_space=b)
    times = []
    bp, bc = world.initial.copy(), world.initial_cov.copy()
    for t in range(epochs):
        ep = world.epoch(t, bp, bc)
        cand = _candidates(ep, b, False)
        start = time.perf_counter()
        centre.step(ep.available.reshape(b), ep.fix_pos.reshape(b, 3),
                    ep.fix_cov.reshape(b, 3, 3), cand, now=ep.now)
        times.append(time.perf_counter() - start)
    return times


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_centralized")
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--epochs", type=int, default=90)
    parser.add_argument("--presets", default=",".join(PRESETS))
    args = parser.parse_args(argv)
    presets = args.presets.split(",")
    bad = [p for p in presets if p not in sim.PRESETS]
    if bad:
        parser.error(f"--presets: {bad[0]!r} is not one of {', '.join(sim.PRESETS)}")
    print(f"command: python -m benchmarks.bench_centralized --runs {args.runs} "
          f"--epochs {args.epochs} --presets {args.presets}")
    _ensemble(args.runs, presets)
    marks = [k for k in (5, 15, 30, 60, 90) if k <= args.epochs]
    for lag in (10.0, 1e9):
        times = np.array(_per_epoch(args.epochs, lag))
        where = ", ".join(f"epoch {k}: {np.median(times[max(0, k - 5):k]) * 1e3:.1f}"
                          for k in marks)
        name = "10 s window" if lag == 10.0 else "whole past"
        print(f"centre, {name:11s}: ms per epoch (median of the 5 before) {where}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
