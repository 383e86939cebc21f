"""The compiled engine's start-up: ``python -m benchmarks.bench_compiled [--repeats 3]``.

Each measurement is a fresh interpreter that imports fg_refine and makes one
``refine_uav(..., engine="compiled")`` call with one neighbour, timed with perf_counter. "Fresh
machine" points numba's cache at an empty directory (NUMBA_CACHE_DIR), so the kernel compiles;
"warm" uses the cache next to fg_refine/compiled.py, as every later process does.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

CHILD = """
import time
t0 = time.perf_counter()
import numpy as np
import fg_refine as fr
t1 = time.perf_counter()
prior = fr.Prior([0.0, 0.0, 0.0], np.eye(3))
fr.refine_uav(prior, [fr.Neighbour(0, [5.0, 0.0, 0.0], 4.0, 0.5)], engine="compiled")
t2 = time.perf_counter()
print(f"{t1 - t0:.3f} {t2 - t1:.3f}")
"""


def _child(env: dict) -> tuple[float, float]:
    out = subprocess.run([sys.executable, "-c", CHILD], env=env, check=True,
                         capture_output=True, text=True).stdout.split()
    return float(out[0]), float(out[1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    print(f"command: python -m benchmarks.bench_compiled {' '.join(argv or sys.argv[1:])}".rstrip())
    warm_env = dict(os.environ)
    _child(warm_env)  # make sure the cache beside the module exists
    for label, fresh in (("fresh machine", True), ("warm", False)):
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory() as empty:
                env = dict(os.environ, NUMBA_CACHE_DIR=empty) if fresh else warm_env
                imp, first = _child(env)
            print(f"  {label:13s}: import fg_refine {imp:.2f} s, first compiled call {first:.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
