"""Wall-time benchmarks of experiments, executors and swarm scaling.

    python -m benchmarks.bench_sweeps reproduce [--repeats 3]
    python -m benchmarks.bench_sweeps parallel  [--runs 1000] [--repeats 3]
    python -m benchmarks.bench_sweeps scaling   [--sizes 100,1000,10000] [--repeats 3]

reproduce: the three published experiments with 100 runs each (what ``fg-refine reproduce``
computes), serial and on a 2-worker process pool opened once for all three. parallel: a 1,000-run
ensemble serial vs a 2-worker process pool vs a 2-worker Dask LocalCluster (worker start-up
included). scaling: one run of N UAVs for 30 epochs at the published density (the cube's side
grown with N^(1/3)), batch backend, each size in a fresh process so that its peak memory (max
RSS) is its own.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

import analysis as an
import analysis.experiments  # noqa: F401  (analysis loads it lazily: not inside a timing)
from analysis.executors import Runner


def _fmt(xs: list[float], unit: str = "s") -> str:
    xs = sorted(xs)
    return f"min {xs[0]:.2f}  median {statistics.median(xs):.2f}  max {xs[-1]:.2f} {unit}"


def _three(runner: Runner | None, runs: int = 100, seed: int = 1, chunk_runs: int = 100,
           backend: str = "batch") -> float:
    options = an.RunOptions(runner=runner, chunk_runs=chunk_runs, backend=backend)
    start = time.perf_counter()
    an.reproduce(runs=runs, seed=seed, options=options)
    return time.perf_counter() - start


def bench_reproduce(repeats: int, backend: str) -> None:
    serial, pooled = [], []
    for _ in range(repeats):
        serial.append(_three(None, backend=backend))
        start = time.perf_counter()
        with Runner("process", 2) as runner:
            _three(runner, backend=backend)
        pooled.append(time.perf_counter() - start)
    print("the three experiments, 100 runs each (ensemble 100, cold start 100, sweep 6 x 2 x 100):")
    print(f"  serial, {backend:8s} backend       : {_fmt(serial)}")
    print(f"  2-process pool (start included): {_fmt(pooled)}")
    print("  published code on these machines: about 60 s (paper-scenario.md); target 1/20 = 3 s")


_PARALLEL_CHILD = """
import json, sys, time
import analysis as an
import analysis.experiments  # loaded lazily by analysis: import it before the clock starts
from analysis.executors import Runner
if __name__ == "__main__":
    executor, runs, backend = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    start = time.perf_counter()
    with Runner(executor, 1 if executor == "serial" else 2) as runner:
        opts = an.RunOptions(backend=backend, runner=runner)
        an.ensemble(runs=runs, seed=2, options=opts)
        cold = time.perf_counter() - start
        start = time.perf_counter()
        an.ensemble(runs=runs, seed=3, options=opts)   # the same pool: workers running
        warm = time.perf_counter() - start
    print(json.dumps({"cold": cold, "warm": warm}))
"""


def bench_parallel(runs: int, repeats: int, backend: str) -> None:
    """Each measurement in a fresh process (after its imports), so that no pool, cluster or
    Dask thread of one measurement runs during another. The first sweep of a process includes
    starting the pool or cluster (and, for every executor, first-use costs); the second runs on
    the same, running workers. Speed-ups are against serial in the same state."""
    cold = {"serial": [], "process": [], "dask": []}
    warm = {"serial": [], "process": [], "dask": []}
    for _ in range(repeats):
        for executor in cold:
            out = subprocess.run([sys.executable, "-c", _PARALLEL_CHILD, executor, str(runs),
                                  backend], capture_output=True, text=True, check=True)
            rec = json.loads(out.stdout.strip().splitlines()[-1])
            cold[executor].append(rec["cold"])
            warm[executor].append(rec["warm"])
    print(f"{runs}-run ensemble sweep, {backend} backend "
          f"(chunks of {an.executors.DEFAULT_CHUNK_RUNS} runs; each repeat a fresh process):")
    for state, table in (("first sweep, start-up included", cold),
                         ("second sweep, workers running", warm)):
        base = statistics.median(table["serial"])
        print(f"  {state}:")
        for executor, xs in table.items():
            label = executor if executor == "serial" else f"{executor}, 2 workers"
            line = f"    {label:18s}: {_fmt(xs)}  speed-up {base / statistics.median(xs):.2f}x"
            if executor != "serial":  # serial and this executor measured back to back
                paired = sorted(a / b for a, b in zip(table["serial"], xs, strict=True))
                line += (f" (paired per repeat: median {statistics.median(paired):.2f}x, "
                         f"{paired[0]:.2f}-{paired[-1]:.2f}x)")
            print(line)


_CHILD = """
import json, resource, sys, time
import pandas, scipy.spatial  # imported lazily (the table, large swarms): one-time costs,
import sim                     # kept out of the timing
n = int(sys.argv[1])
s = sim.Scenario.paper().with_(world={"n_uavs": n, "box_m": 50.0 * (n / 10) ** (1 / 3)})
start = time.perf_counter()
rows = sim.run_many_lockstep(s, [1])
wall = time.perf_counter() - start
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"wall": wall, "rss_mib": rss, "neighbours": float(rows["n_neighbours"].mean())}))
"""


def bench_scaling(sizes: list[int], repeats: int) -> None:
    print("one run, 30 epochs, published density, batch backend (fresh process per size):")
    per = {}
    for n in sizes:
        walls, rss = [], []
        for _ in range(repeats):
            out = subprocess.run([sys.executable, "-c", _CHILD, str(n)], capture_output=True,
                                 text=True, check=True)
            rec = json.loads(out.stdout)
            walls.append(rec["wall"])
            rss.append(rec["rss_mib"])
        per[n] = statistics.median(walls) / (n * 30) * 1e6
        print(f"  N = {n:6d}: {_fmt(walls)}; {per[n]:.1f} us per UAV-epoch (median); "
              f"peak RSS max {max(rss):.0f} MiB; {rec['neighbours']:.1f} neighbours heard")
    if 1000 in per and 10000 in per:
        print(f"  cost per UAV-epoch at 10,000 / at 1,000: {per[10000] / per[1000]:.2f} "
              "(target <= 1.5)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("reproduce", "parallel", "scaling"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--sizes", default="100,1000,10000")
    ap.add_argument("--backend", default="batch", choices=("batch", "compiled", "gtsam"))
    args = ap.parse_args(argv)
    print(f"command: python -m benchmarks.bench_sweeps {' '.join(argv or sys.argv[1:])}")
    if args.what == "reproduce":
        bench_reproduce(args.repeats, args.backend)
    elif args.what == "parallel":
        bench_parallel(args.runs, args.repeats, args.backend)
    else:
        bench_scaling([int(x) for x in args.sizes.split(",")], args.repeats)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
