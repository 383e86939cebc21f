"""What the default's own-fix integrity test costs: one 100-run ensemble of the published world,
serial, with the default preset, the default without the test, and the paper preset.

    python -m benchmarks.bench_integrity [--runs 100] [--repeats 3]
"""

from __future__ import annotations

import argparse
import time

import sim
from analysis.experiments import run_seeds

VARIANTS = (("default", {"preset": "default"}),
            ("default, integrity off", {"preset": "default", "integrity_enabled": False}),
            ("paper", {"preset": "paper"}))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_integrity")
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    seeds = run_seeds(1, args.runs)
    print(f"command: python -m benchmarks.bench_integrity --runs {args.runs} "
          f"--repeats {args.repeats}")
    for name, refine in VARIANTS:
        scenario = sim.Scenario.paper().with_(refine=refine)
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            sim.run_many_arrays(scenario, seeds, cramer_rao=False)
            times.append(time.perf_counter() - start)
        times.sort()
        print(f"{name:24s}: min {times[0]:.2f}  median {times[len(times) // 2]:.2f}  "
              f"max {times[-1]:.2f} s  ({args.runs} runs x 30 epochs x 10 UAVs, serial)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
