"""Per-call time of ``refine_uav`` (GTSAM path and compiled engine) against the published loop,
of GTSAM's own Gauss-Newton on the same graph, and of the GTSAM calls a driver around GTSAM's
linearisation makes (building the graph, one linearisation, one error).

    python -m benchmarks.bench_refine [--calls 3000] [--repeats 7] [--neighbours 6] [--seed 0]

Both solve the same random problems with 6 neighbours (the published budget) in the same process;
the figure that matters is the ratio of the two medians. The baseline is the published refinement
step written the way the authors' simulation does it: numpy, a Python loop over neighbours inside
at most 6 Gauss-Newton iterations (paper-scenario.md, steps 5-6).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time

import numpy as np

import fg_refine as fr


def published_loop(p_prior, cov, nb_pos, ranges, sigmas, weights):
    """The published per-UAV refinement step (baseline, not used by the library)."""
    info_prior = np.linalg.inv(cov + 1e-6 * np.eye(3))
    p = p_prior.copy()
    h = info_prior
    for _ in range(6):
        h = info_prior.copy()
        g = info_prior @ (p - p_prior)
        for j in range(len(ranges)):
            if weights[j] <= 0:
                continue
            diff = p - nb_pos[j]
            dist = np.linalg.norm(diff)
            if dist < 1e-8:
                continue
            jac = diff / dist
            r = dist - ranges[j]
            wj = weights[j] / sigmas[j] ** 2
            h += wj * np.outer(jac, jac)
            g += wj * jac * r
        delta = -np.linalg.solve(h + 1e-3 * np.eye(3), g)
        p = p + delta
        if np.linalg.norm(delta) < 1e-4:
            break
    return p, np.linalg.inv(h + 1e-3 * np.eye(3))


def gtsam_optimizer(p_prior, cov, nb_pos, ranges, sigmas, weights, config):
    """GTSAM's own loop on the same graph (fg_refine.graph.build_graph, the neighbours held by
    NonlinearEqualityPoint3): GaussNewtonOptimizer, then Marginals. What GTSAM's optimizer
    costs per call; not the library's method (no damping, line search or keep-best)."""
    import gtsam

    from fg_refine.graph import X, build_graph

    use = weights > 0
    graph, values = build_graph(p_prior, cov, nb_pos[use], ranges[use],
                                sigmas[use] / np.sqrt(weights[use]), config)
    for k, pos in enumerate(nb_pos[use]):
        graph.add(gtsam.NonlinearEqualityPoint3(k + 1, pos))
    params = gtsam.GaussNewtonParams()
    params.setMaxIterations(config.max_iterations)
    result = gtsam.GaussNewtonOptimizer(graph, values, params).optimize()
    return result.atPoint3(X), gtsam.Marginals(graph, result).marginalCovariance(X)


def gtsam_calls(raw, config) -> str:
    """Median microseconds of the GTSAM calls of one driver step, over the problems ``raw``:
    build_graph, linearize + hessian, error."""
    import gtsam

    from fg_refine.graph import build_graph

    built = [build_graph(r[0], r[1], r[2], r[3], r[4] / np.sqrt(r[5]), config) for r in raw]
    orders = []
    for r in raw:
        order = gtsam.Ordering()
        for key in range(len(r[3]) + 1):
            order.push_back(key)
        orders.append(order)
    cost = {
        "build": time_per_call(lambda r: build_graph(r[0], r[1], r[2], r[3], r[4] / np.sqrt(r[5]),
                                                     config), [(r,) for r in raw]),
        "linearize + hessian": time_per_call(lambda gv, o: gv[0].linearize(gv[1]).hessian(o),
                                             list(zip(built, orders, strict=True))),
        "error": time_per_call(lambda gv: gv[0].error(gv[1]), [(gv,) for gv in built]),
    }
    return "GTSAM calls of one step    : " + ", ".join(f"{k} {v * 1e6:.1f} us"
                                                     for k, v in cost.items())


def make_problems(count: int, n_nb: int, seed: int):
    """Problems like the published simulation's: 50 m cube, ranges within 20 m."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        truth = rng.uniform(10, 40, 3)
        s = rng.uniform(0.8, 4.0)
        cov = np.diag([s**2, s**2, (1.5 * s) ** 2])
        p_prior = truth + rng.normal(0, 1, 3) * np.sqrt(np.diag(cov))
        direction = rng.normal(size=(n_nb, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        nb_pos = truth + direction * rng.uniform(2, 20, (n_nb, 1)) + rng.normal(0, 1.5, (n_nb, 3))
        d_true = np.linalg.norm(nb_pos - truth, axis=1)
        sig = 0.5 + 0.02 * d_true
        ranges = np.abs(d_true + rng.normal(0, sig))
        w = rng.uniform(0.1, 0.8, n_nb)
        prior = fr.Prior(p_prior, cov)
        nbs = [fr.Neighbour(j, nb_pos[j], ranges[j], sig[j], w[j]) for j in range(n_nb)]
        out.append(((p_prior, cov, nb_pos, ranges, sig, w), (prior, nbs)))
    return out


def time_per_call(fn, args_list) -> float:
    start = time.perf_counter()
    for args in args_list:
        fn(*args)
    return (time.perf_counter() - start) / len(args_list)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--neighbours", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    problems = make_problems(args.calls, args.neighbours, args.seed)
    raw = [p[0] for p in problems]
    paper = fr.RefineConfig.paper()
    typed = [(prior, nbs, paper) for _, (prior, nbs) in problems]
    default = [(prior, nbs) for _, (prior, nbs) in problems]
    compiled = [(prior, nbs, paper, "compiled") for _, (prior, nbs) in problems]
    compiled_default = [(prior, nbs, None, "compiled") for _, (prior, nbs) in problems]

    def by_engine(prior, nbs, config, engine):
        return fr.refine_uav(prior, nbs, config, engine=engine)

    own = [(*r, paper) for r in raw]

    # warm up every path (the compiled engine's first call loads numba's cache: ~0.3 s)
    time_per_call(published_loop, raw[:200])
    time_per_call(fr.refine_uav, typed[:200])
    time_per_call(by_engine, compiled[:200])
    time_per_call(gtsam_optimizer, own[:200])
    base, gtsam_paper, gtsam_default, comp_paper, comp_default, floor = [], [], [], [], [], []
    for _ in range(args.repeats):
        base.append(time_per_call(published_loop, raw))
        floor.append(time_per_call(gtsam_optimizer, own))
        gtsam_paper.append(time_per_call(fr.refine_uav, typed))
        gtsam_default.append(time_per_call(fr.refine_uav, default))
        comp_paper.append(time_per_call(by_engine, compiled))
        comp_default.append(time_per_call(by_engine, compiled_default))

    def fmt(xs):
        us = sorted(x * 1e6 for x in xs)
        return f"min {us[0]:7.1f}  median {statistics.median(us):7.1f}  max {us[-1]:7.1f} us/call"

    print(f"command: python -m benchmarks.bench_refine {' '.join(argv or sys.argv[1:])}".rstrip())
    print(f"machine: {platform.machine()} {platform.processor() or ''} python "
          f"{platform.python_version()}, {args.calls} problems x {args.repeats} repeats, "
          f"{args.neighbours} neighbours")
    print(f"published loop (numpy)      : {fmt(base)}")
    print(f"refine_uav, paper preset    : {fmt(gtsam_paper)}")
    print(f"refine_uav, default preset  : {fmt(gtsam_default)}")
    print(f"engine='compiled', paper    : {fmt(comp_paper)}")
    print(f"engine='compiled', default  : {fmt(comp_default)}")
    print(f"GTSAM's own GN + Marginals  : {fmt(floor)}  (the same graph)")
    print(gtsam_calls(raw[:1000], paper))
    for label, xs in (("gtsam", gtsam_paper), ("compiled", comp_paper), ("GTSAM GN", floor)):
        r = sorted(x / b for x, b in zip(xs, base, strict=True))
        print(f"ratio paper/published, {label:8s}: min {r[0]:.3f}  median "
              f"{statistics.median(r):.3f}  max {r[-1]:.3f} over repeats; ratio of medians "
              f"{statistics.median(xs) / statistics.median(base):.3f}  (target <= 0.35)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
