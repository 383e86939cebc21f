"""``python -m benchmarks``: every benchmark, one after the other, with its command line."""

from __future__ import annotations

from . import (
    bench_centralized,
    bench_compiled,
    bench_fixerror,
    bench_integrity,
    bench_refine,
    bench_sweeps,
)


def main() -> int:
    bench_refine.main([])
    print()
    bench_compiled.main([])
    print()
    bench_integrity.main([])
    print()
    bench_centralized.main([])
    print()
    bench_fixerror.main()
    print()
    for what in ("reproduce", "parallel", "scaling"):
        bench_sweeps.main([what])
        print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
