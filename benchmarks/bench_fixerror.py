"""The default node's cost per UAV-epoch with its estimated fix error (fg_refine.fixerror), the
whole simulated run included: ``python -m benchmarks.bench_fixerror`` (compare a checkout of an
earlier commit by running the same module there)."""

from __future__ import annotations

import time

import sim


def main(runs: int = 100, repeats: int = 3) -> None:
    scenario = sim.Scenario.from_dict({"refine": {"preset": "default"}})
    uav_epochs = runs * scenario.world.n_uavs * scenario.world.epochs
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        sim.run_many_arrays(scenario, list(range(1, runs + 1)), cramer_rao=False)
        best = min(best, time.perf_counter() - start)
    print(f"{runs} default runs ({uav_epochs} UAV-epochs): best of {repeats} {best:.3f} s, "
          f"{best / uav_epochs * 1e6:.1f} us per UAV-epoch")


if __name__ == "__main__":
    main()
