"""The paper's three experiments as library functions returning pandas tables.

Each takes a base scenario (``sim.Scenario.paper()`` if None), a number of runs and a master
seed. Run r of an experiment uses the seed ``run_seeds(seed, runs)[r]``, the same for every arm
and every point of a sweep, so paired comparisons share truth, fixes and ranges.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

import sim

from .executors import DEFAULT_CHUNK_RUNS, ChunkStore, Runner, make_tasks, run_tasks

__all__ = [
    "RunOptions",
    "run_seeds",
    "run_many",
    "cold_start_scenario",
    "EnsembleResult",
    "ColdStartResult",
    "SweepResult",
    "ensemble",
    "cold_start",
    "malicious_sweep",
    "reproduce",
    "DEFAULT_FRACTIONS",
]

if TYPE_CHECKING:
    import pandas as pd

Progress = Callable[[int, int], None] | None


def _tables():
    """(pandas, analysis.metrics), imported when a result is assembled rather than when the work
    is planned: a command's forked workers then start on their chunks before this process has
    imported pandas."""
    import pandas as pd

    from . import metrics as m

    return pd, m

#: Malicious fractions of the published sweep.
DEFAULT_FRACTIONS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)


@dataclass(frozen=True)
class RunOptions:
    """How an experiment's runs are computed (none of it changes the numbers).

    backend : ``batch`` (vectorised, the default) or ``gtsam`` (one GTSAM graph per UAV).
    executor, jobs, scheduler : ``serial``, ``process`` (``jobs`` processes: this one and a pool
        of jobs - 1 workers, forked on Linux, else spawned: analysis.executors.start_method) or
        ``dask`` (``scheduler`` address, or a LocalCluster of ``jobs`` workers).
    chunk_runs : runs per chunk of work.
    cache_dir : persist every finished chunk there (None: keep nothing); ``resume`` reuses the
        chunks found there instead of starting afresh.
    runner : an open :class:`Runner` to use instead of opening one per experiment.
    """

    backend: str = "batch"
    executor: str = "serial"
    jobs: int = 1
    scheduler: str | None = None
    chunk_runs: int = DEFAULT_CHUNK_RUNS
    cache_dir: Path | None = None
    resume: bool = False
    runner: Runner | None = None

    def store(self, name: str) -> ChunkStore | None:
        if self.cache_dir is None:
            return None
        return ChunkStore(Path(self.cache_dir) / name, resume=self.resume)


@dataclass(frozen=True)
class _Plan:
    """One experiment's work: (tag, scenario) parts run over ``seeds``, each chunk reduced by
    ``reducer``; ``assemble`` turns {tag: reduced table} into the experiment's result."""

    name: str
    parts: list[tuple[str, sim.Scenario]]
    seeds: list[int]
    reducer: str
    assemble: Callable[[dict[str, pd.DataFrame]], object]


def _execute(plans: Sequence[_Plan], options: RunOptions | None, progress: Progress,
             on_result: Callable[[int, object], None] | None = None) -> list:
    """Run the chunks of every plan in one go (so a pool stays busy across experiments) and
    assemble each plan's result as soon as its chunks are in; ``on_result(k, result)`` is then
    called with plan k's result (the CLI writes its tables and figure while the next plans'
    chunks are computed). Returns the results in plan order."""
    options = options or RunOptions()
    for plan in plans:
        for _, scenario in plan.parts:
            check_work(scenario, len(plan.seeds), options)
    tasks, owner, stores = [], [], []
    for k, plan in enumerate(plans):
        store = options.store(plan.name)
        for tag, scenario in plan.parts:
            made = make_tasks(tag, scenario, plan.seeds, options.backend, plan.reducer,
                              options.chunk_runs)
            tasks += made
            owner += [k] * len(made)
            stores += [store] * len(made)
    out: list = [None] * len(plans)

    def assemble(k: int, results: list) -> None:
        pd, _ = _tables()
        parts: dict[str, list[pd.DataFrame]] = {}
        for task, res in zip((t for t, o in zip(tasks, owner, strict=True) if o == k), results,
                             strict=True):
            parts.setdefault(task.tag, []).append(res)
        out[k] = plans[k].assemble({tag: pd.concat(frames, ignore_index=True)
                                    for tag, frames in parts.items()})
        if on_result is not None:
            on_result(k, out[k])

    if options.runner is None:
        run_tasks(tasks, options.executor, options.jobs, options.scheduler, stores, progress,
                  owner, assemble)
    else:
        options.runner.run(tasks, stores, progress, owner, assemble)
    return out


#: The most runs of one experiment (their seeds alone take a minute to make and 80 MB).
MAX_RUNS = 10_000_000

#: Work longer than this (seconds, estimated from the measured cost of a run) is refused at
#: once: 30 days.
MAX_WORK_S = 30 * 24 * 3600.0


def check_work(scenario: sim.Scenario, runs: int, options: RunOptions | None = None) -> None:
    """Refuse, with the estimate, ``runs`` runs that would take longer than MAX_WORK_S on this
    machine, or a chunk of them that would not fit in its memory."""
    options = options or RunOptions()
    _, seconds = sim.footprint(scenario, runs, options.backend)
    if seconds > MAX_WORK_S:
        raise sim.ScenarioError(
            f"{runs} runs of {scenario.world.n_uavs} UAVs x {scenario.world.epochs} epochs would "
            f"take about {seconds / 86400:.3g} days here (the limit is "
            f"{MAX_WORK_S / 86400:.0f}); use fewer runs")
    sim.check_footprint(scenario, min(runs, options.chunk_runs), options.backend)


def run_seeds(master_seed: int, runs: int) -> list[int]:
    """The seed of each run: word 0 of SeedSequence((master_seed, r)), independent of ``runs``."""
    if isinstance(master_seed, bool) or not isinstance(master_seed, int | np.integer) \
            or master_seed < 0:
        raise sim.ScenarioError(f"seed must be a non-negative integer, got {master_seed!r}")
    if isinstance(runs, bool) or not isinstance(runs, int | np.integer) or runs < 1:
        raise sim.ScenarioError(f"runs must be a positive integer, got {runs!r}")
    if runs > MAX_RUNS:
        raise sim.ScenarioError(
            f"runs = {runs} is more than one experiment takes (at most {MAX_RUNS}; the published "
            f"world alone would need about {runs * 5e-3 / 86400:.3g} days); split the sweep "
            "over several master seeds")
    return [int(np.random.SeedSequence((int(master_seed), r)).generate_state(1)[0])
            for r in range(int(runs))]


def run_many(scenario: sim.Scenario, seeds: Sequence[int], progress: Progress = None,
             options: RunOptions | None = None) -> pd.DataFrame:
    """The tidy rows of runs 0, 1, ... with ``seeds`` (all of them, concatenated)."""
    plan = _Plan("rows", [("rows", scenario)], list(seeds), "rows", lambda parts: parts["rows"])
    return _execute([plan], options, progress)[0]


def _base(scenario: sim.Scenario | None) -> sim.Scenario:
    if scenario is None:
        return sim.Scenario.paper()
    if not isinstance(scenario, sim.Scenario):
        raise sim.ScenarioError(f"scenario must be a sim.Scenario, got {scenario!r}")
    return scenario


# --- experiment 1: ensemble (Fig. 3) ------------------------------------------------------------

@dataclass(frozen=True)
class EnsembleResult:
    """``epochs``: per epoch mean / P10 / P90 over runs of the honest mean error, local and refined
    (``ensemble_epochs.csv``). ``runs``: per run and epoch those honest means
    (``ensemble_runs.csv``)."""

    epochs: pd.DataFrame
    runs: pd.DataFrame


def _ensemble_plan(scenario: sim.Scenario | None, runs: int, seed: int) -> _Plan:
    scenario = _base(scenario)
    seeds = run_seeds(seed, runs)

    def assemble(parts: dict[str, pd.DataFrame]) -> EnsembleResult:
        _, m = _tables()
        per_run = parts["ensemble"]
        per_run.insert(1, "seed", [seeds[r] for r in per_run["run"]])
        epochs = m.per_epoch_band(per_run, {"local_err": "local", "refined_err": "refined"})
        return EnsembleResult(epochs,
                              per_run[["run", "seed", "epoch", "local_err", "refined_err"]])

    return _Plan("ensemble", [("ensemble", scenario)], seeds, "ensemble", assemble)


def ensemble(scenario: sim.Scenario | None = None, runs: int = 100, seed: int = 0,
             progress: Progress = None, options: RunOptions | None = None) -> EnsembleResult:
    """Experiment 1: the scenario as given (published: 20 % spoofers), ``runs`` runs."""
    return _execute([_ensemble_plan(scenario, runs, seed)], options, progress)[0]


# --- experiment 2: cold-start cohort ------------------------------------------------------------

def cold_start_scenario(base: sim.Scenario | None = None, cohort_size: int = 4,
                        cohort_epochs: int = 10) -> sim.Scenario:
    """The cohort experiment's world: no spoofers, no random loss, no cold-start window for
    anyone; ``cohort_size`` UAVs have no fix before ``cohort_epochs``."""
    return _base(base).with_(
        adversary={"fraction": 0.0},
        fixes={"loss_probability": 0.0, "cold_epochs": 0, "cohort_size": cohort_size,
               "cohort_epochs": cohort_epochs},
    )


SUMMARY_ROWS = ("cold_mean", "cold_p10", "cold_p90", "post_mean", "post_p10", "post_p90",
                "better_pct_cold", "better_pct_post", "recovered_runs", "recovery_median",
                "recovery_p90")


@dataclass(frozen=True)
class ColdStartResult:
    """``summary``: metric, baseline, refined (``cold_start_summary.csv``). ``epochs``: per epoch
    mean / P10 / P90 over runs of the cohort's mean error. ``runs``: per run the window means and
    recovery epochs."""

    summary: pd.DataFrame
    epochs: pd.DataFrame
    runs: pd.DataFrame


def cold_start(scenario: sim.Scenario | None = None, runs: int = 100, seed: int = 0,
               progress: Progress = None, cohort_size: int = 4, cold_epochs: int = 10,
               recovery_threshold_m: float = 5.0, recovery_hold: int = 3,
               options: RunOptions | None = None) -> ColdStartResult:
    """Experiment 2: the cohort of ``cohort_size`` UAVs without fixes in epochs 0..cold_epochs-1.

    Windows: cold = epochs 0..cold_epochs-1, post = cold_epochs..last. Recovery: the first epoch
    t >= cold_epochs whose cohort error is <= recovery_threshold_m for recovery_hold epochs.
    """
    plan = _cold_start_plan(scenario, runs, seed, cohort_size, cold_epochs,
                            recovery_threshold_m, recovery_hold)
    return _execute([plan], options, progress)[0]


def _cold_start_plan(scenario, runs, seed, cohort_size=4, cold_epochs=10,
                     recovery_threshold_m=5.0, recovery_hold=3) -> _Plan:
    scenario = cold_start_scenario(scenario, cohort_size, cold_epochs)
    seeds = run_seeds(seed, runs)

    def assemble(parts: dict[str, pd.DataFrame]) -> ColdStartResult:
        return _cold_start_tables(parts["cohort"], seeds, cold_epochs, recovery_threshold_m,
                                  recovery_hold)

    return _Plan("cold_start", [("cohort", scenario)], seeds, "cohort", assemble)


def _cold_start_tables(per_epoch: pd.DataFrame, seeds: list[int], cold_epochs: int,
                       recovery_threshold_m: float, recovery_hold: int) -> ColdStartResult:
    pd, m = _tables()
    last = int(per_epoch["epoch"].max())
    cols = ("baseline_err", "refined_err")
    cold = m.window_means(per_epoch, 0, cold_epochs - 1, cols)
    post = m.window_means(per_epoch, cold_epochs, last, cols)
    rec_b = m.recovery_epochs(per_epoch, "baseline_err", cold_epochs, recovery_threshold_m,
                              recovery_hold)
    rec_r = m.recovery_epochs(per_epoch, "refined_err", cold_epochs, recovery_threshold_m,
                              recovery_hold)
    per_run = pd.DataFrame({
        "run": cold["run"], "seed": [seeds[r] for r in cold["run"]],
        "cold_baseline": cold["baseline_err"], "cold_refined": cold["refined_err"],
        "post_baseline": post["baseline_err"].to_numpy(),
        "post_refined": post["refined_err"].to_numpy(),
        "recovery_baseline": rec_b.to_numpy(), "recovery_refined": rec_r.to_numpy(),
    })

    def stats(col: str) -> tuple[float, float, float]:
        return m.band(per_run[col])

    def rec(col: str) -> tuple[float, float, float]:
        x = per_run[col].to_numpy()
        x = x[np.isfinite(x)]
        if x.size == 0:
            return 0.0, float("nan"), float("nan")
        return float(x.size), float(np.median(x)), float(np.percentile(x, 90))

    cb, cr = stats("cold_baseline"), stats("cold_refined")
    pb, pr = stats("post_baseline"), stats("post_refined")
    rb, rr = rec("recovery_baseline"), rec("recovery_refined")
    nan = float("nan")
    values = {
        "cold_mean": (cb[0], cr[0]), "cold_p10": (cb[1], cr[1]), "cold_p90": (cb[2], cr[2]),
        "post_mean": (pb[0], pr[0]), "post_p10": (pb[1], pr[1]), "post_p90": (pb[2], pr[2]),
        "better_pct_cold": (nan, m.better_share(per_run["cold_refined"],
                                                per_run["cold_baseline"])),
        "better_pct_post": (nan, m.better_share(per_run["post_refined"],
                                                per_run["post_baseline"])),
        "recovered_runs": (rb[0], rr[0]),
        "recovery_median": (rb[1], rr[1]),
        "recovery_p90": (rb[2], rr[2]),
    }
    summary = pd.DataFrame([(k, *values[k]) for k in SUMMARY_ROWS],
                           columns=["metric", "baseline", "refined"])
    epochs = m.per_epoch_band(per_epoch, {"baseline_err": "baseline", "refined_err": "refined"})
    return ColdStartResult(summary, epochs, per_run)


# --- experiment 3: malicious sweep (Fig. 4) -----------------------------------------------------

ARMS = ("trust", "no_trust")


@dataclass(frozen=True)
class SweepResult:
    """``table``: fraction, arm, mean, p10, p90, runs of the final-epoch honest refined error
    (``malicious_sweep.csv``). ``runs``: per fraction, arm and run that error."""

    table: pd.DataFrame
    runs: pd.DataFrame


def check_preset(preset: str) -> str:
    """``preset`` if it is one of sim.PRESETS, else a ScenarioError naming them."""
    if preset not in sim.PRESETS:
        raise sim.ScenarioError(f"unknown preset {preset!r}; presets are "
                                f"{', '.join(sim.PRESETS)}")
    return preset


def _fractions(fractions: Sequence[float]) -> list[float]:
    out = []
    for f in fractions:
        if isinstance(f, bool) or not isinstance(f, int | float) or not 0.0 <= f < 1.0:
            raise sim.ScenarioError(f"fractions must lie in [0, 1) (1 leaves no honest UAV), "
                                    f"got {f!r}")
        out.append(float(f))
    if not out:
        raise sim.ScenarioError("fractions must not be empty")
    if len(set(out)) != len(out):
        raise sim.ScenarioError(f"fractions must not repeat, got {list(fractions)!r}")
    return out


def _arms(scenario: sim.Scenario) -> tuple[str, ...]:
    """The sweep's arms: both for a node preset; the centralized presets and the joint node
    have no trust to turn off, and run the method's own arm alone (reported as ``trust``, the
    method as configured)."""
    return ARMS[:1] if scenario.refine.preset in sim.NODELESS_PRESETS else ARMS


def _sweep_plan(scenario, runs, seed, fractions, arms: Sequence[str] | None = None) -> _Plan:
    """The sweep's work: every fraction on every arm (``arms``: those of :func:`_arms`, or the
    named subset)."""
    scenario = _base(scenario)
    fracs = _fractions(fractions)
    seeds = run_seeds(seed, runs)
    arms = _arms(scenario) if arms is None else tuple(a for a in _arms(scenario) if a in arms)
    parts = [(f"{f!r}/{arm}", scenario.with_(adversary={"fraction": f}).with_trust(
                  arm == "trust"))
             for f in fracs for arm in arms]

    def assemble(finals: dict[str, pd.DataFrame]) -> SweepResult:
        pd, m = _tables()
        records = []
        for f in fracs:
            for arm in arms:
                final = finals[f"{f!r}/{arm}"]
                for r, err in zip(final["run"], final["final_err"], strict=True):
                    records.append((f, arm, int(r), seeds[int(r)], float(err)))
        per_run = pd.DataFrame(records, columns=["fraction", "arm", "run", "seed", "final_err"])
        table = []
        for (f, arm), group in per_run.groupby(["fraction", "arm"], sort=False):
            mean, p10, p90 = m.band(group["final_err"])
            table.append((f, arm, mean, p10, p90, int(group["final_err"].notna().sum())))
        return SweepResult(pd.DataFrame(table, columns=["fraction", "arm", "mean", "p10", "p90",
                                                        "runs"]), per_run)

    return _Plan("malicious", parts, seeds, "final", assemble)


def malicious_sweep(scenario: sim.Scenario | None = None, runs: int = 100, seed: int = 0,
                    fractions: Sequence[float] = DEFAULT_FRACTIONS,
                    progress: Progress = None, options: RunOptions | None = None) -> SweepResult:
    """Experiment 3: each fraction, each run seed twice (trust, no trust); metric: final-epoch
    mean honest refined error."""
    return _execute([_sweep_plan(scenario, runs, seed, fractions)], options, progress)[0]


def reproduce(scenario: sim.Scenario | None = None, runs: int = 100, seed: int = 0,
              progress: Progress = None, options: RunOptions | None = None,
              on_result: Callable[[int, object], None] | None = None
              ) -> tuple[EnsembleResult, ColdStartResult, SweepResult]:
    """The three experiments with their published settings, their chunks run together (a pool
    stays busy across all of them); the same results as calling the three one by one.
    ``on_result(k, result)``, if given, gets experiment k (0 ensemble, 1 cold start, 2 sweep)
    as soon as its chunks are in, while the later ones are still computed."""
    plans = [_ensemble_plan(scenario, runs, seed), _cold_start_plan(scenario, runs, seed),
             _sweep_plan(scenario, runs, seed, DEFAULT_FRACTIONS)]
    ens, cold, sweep = _execute(plans, options, progress, on_result)
    return ens, cold, sweep
