"""The ``fg-refine`` command: a thin layer over the analysis library.

Each subcommand parses its arguments, calls the library function a notebook would call, and
writes CSV tables and figures into ``--out``. Bad arguments, a bad config file or an unwritable
output directory print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import sim
from fg_refine import FgRefineError

from . import experiments as ex
from .executors import DEFAULT_CHUNK_RUNS, EXECUTORS, Runner
from .io import TABLE_FORMATS, OutputError, prepare_out_dir, read_table, save_figure, write_table
from .progress import ProgressBar


class _Figures:
    """``analysis.figures``, imported on first use: matplotlib adds about a third of a second
    to the start of a command that draws nothing."""

    def __getattr__(self, name: str):
        from . import figures

        return getattr(figures, name)


fg = _Figures()

__all__ = ["main", "build_parser"]

#: The seed of the paper's representative run (Fig. 2).
PAPER_SNAPSHOT_SEED = 570687052


class UsageError(Exception):
    """Bad command-line input: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, no usage dump
        raise UsageError(f"{self.prog}: {message}")


def _fractions(text: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated fractions like 0,0.1,0.2, got {text!r}") from None
    if not values or any(not 0.0 <= v < 1.0 for v in values):
        raise argparse.ArgumentTypeError(
            f"fractions must lie in [0, 1) (1 leaves no honest UAV), got {text!r}")
    if len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(f"fractions must not repeat, got {text!r}")
    return values


def _int_at_least(low: int, what: str):
    """An argparse type: an integer >= low, with a message naming ``what`` is expected."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < low:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    return parse


_positive_int = _int_at_least(1, "a positive integer")
_seed = _int_at_least(0, "a non-negative integer")


def _common() -> argparse.ArgumentParser:
    """The options of every simulating command."""
    common = _Parser(add_help=False)
    common.add_argument("--preset", choices=sim.PRESETS,
                        help="refinement preset (default: the config's, else paper)")
    common.add_argument("--config", type=Path, metavar="FILE",
                        help="scenario TOML; keys left out take the published values")
    _output_options(common, "no progress bar")
    common.add_argument("--backend", choices=sim.BACKENDS, default="batch",
                        help="solver engine: batch (vectorised numpy, default), compiled (the same "
                        "bits, in machine code) or gtsam (one GTSAM graph per UAV)")
    return common


def _output_options(p: argparse.ArgumentParser, quiet: str) -> None:
    p.add_argument("--out", type=Path, default=Path("results"), metavar="DIR",
                   help="output directory, created if missing (default: results)")
    p.add_argument("--format", choices=("png", "svg", "pdf"), default="png",
                   help="figure format (default: png)")
    p.add_argument("--quiet", action="store_true", help=quiet)
    _tables_option(p)


def _tables_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tables", choices=TABLE_FORMATS, default="csv",
                   help="table format: csv (default) or parquet (same columns and dtypes; "
                   "needs pyarrow)")


def _many() -> argparse.ArgumentParser:
    """The options of the experiments (many runs)."""
    many = _Parser(add_help=False)
    many.add_argument("--runs", type=_positive_int, default=100, help="runs (default 100)")
    many.add_argument("--seed", type=_seed, default=0, help="master seed (default 0)")
    many.add_argument("--executor", choices=("auto", *EXECUTORS), default="auto",
                      help="auto (default: a process pool of every core when the runs are "
                      "estimated at over half a second, else serial), serial, process (local "
                      "pool) or dask; every choice writes the same tables")
    many.add_argument("--jobs", type=_positive_int, default=None,
                      help="workers for process/dask (default: the number of CPUs)")
    many.add_argument("--scheduler", metavar="ADDRESS", default=None,
                      help="Dask scheduler address (default: start a LocalCluster)")
    many.add_argument("--chunk-runs", type=_positive_int, default=DEFAULT_CHUNK_RUNS,
                      help=f"runs per chunk of work (default {DEFAULT_CHUNK_RUNS})")
    many.add_argument("--resume", action="store_true",
                      help="reuse the finished chunks in --out/.chunks instead of starting afresh")
    return many


def _add_experiments(sub, common, many) -> None:
    p = sub.add_parser("run", parents=[common], help="one run: epochs.csv and the snapshot figure")
    p.add_argument("--seed", type=_seed, default=PAPER_SNAPSHOT_SEED,
                   help=f"seed (default {PAPER_SNAPSHOT_SEED}, the paper's Fig. 2 run)")
    p.add_argument("--epoch", type=int, default=None, help="snapshot epoch (default: the last)")
    p.set_defaults(handler=cmd_run)
    p = sub.add_parser("ensemble", parents=[common, many], help="experiment 1 (paper Fig. 3)")
    p.set_defaults(handler=cmd_ensemble)
    p = sub.add_parser("cold-start", parents=[common, many], help="experiment 2: cold-start cohort")
    p.set_defaults(handler=cmd_cold_start)
    p = sub.add_parser("malicious", parents=[common, many], help="experiment 3 (paper Fig. 4)")
    p.add_argument("--fractions", type=_fractions, default=list(ex.DEFAULT_FRACTIONS),
                   help="malicious fractions (default 0,0.1,0.2,0.3,0.4,0.5)")
    p.add_argument("--attack", choices=sim.ATTACKS, default=None,
                   help="adversary model (default: the config's, else spoofing)")
    p.set_defaults(handler=cmd_malicious)
    p = sub.add_parser("reproduce", parents=[common, many],
                       help="all three experiments, every figure and paper_comparison.csv")
    p.set_defaults(handler=cmd_reproduce)
    p = sub.add_parser("compare", parents=[common, many],
                       help="paired comparison of presets and scenario variants: compare.csv")
    p.add_argument("--presets", default="paper,default",
                   help="comma-separated presets to compare (default paper,default)")
    p.add_argument("--variants", type=Path, nargs="*", default=[], metavar="TOML",
                   help="scenario files to compare as well (named by their file stem)")
    p.add_argument("--attack", choices=sim.ATTACKS, default="spoofing",
                   help="adversary model of the sweep rows (default spoofing)")
    p.set_defaults(handler=cmd_compare)
    p = sub.add_parser("own-fix", parents=[common, many],
                       help="victims' own fixes spoofed, jumped or jammed: own_fix_sweep.csv")
    p.add_argument("--attack", choices=sim.scenario.OWN_FIX_ATTACKS, default="gnss-drift",
                   help="the attack on the victims' own fixes (default gnss-drift)")
    p.add_argument("--fractions", type=_fractions, default=[0.0, 0.1, 0.2, 0.3],
                   help="victim fractions (default 0,0.1,0.2,0.3)")
    p.add_argument("--presets", default="paper,default",
                   help="comma-separated presets (default paper,default)")
    p.set_defaults(handler=cmd_own_fix)
    _add_witness_bound(sub)


def _levels(text: str) -> list[float]:
    """An argparse type: comma-separated levels in (0, 1)."""
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        values = []
    if not values or any(not 0.0 < v < 1.0 for v in values):
        raise argparse.ArgumentTypeError(
            f"expected comma-separated levels in (0, 1) like 1e-2,1e-3, got {text!r}")
    return values


def _add_witness_bound(sub) -> None:
    """The perfect-witness detection yardstick (analysis.witness_bound): it runs in this process
    and draws no figure, so it takes none of the experiments' executor, backend, preset or
    figure options."""
    from sim.adversary import SPOOFED_FIX_ONSETS

    p = sub.add_parser("witness-bound", help="how soon a node with perfect witnesses could "
                       "catch its own spoofed fix: witness_bound.csv")
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="scenario TOML; keys left out take the published values")
    p.add_argument("--attack", choices=tuple(SPOOFED_FIX_ONSETS), default="gnss-drift",
                   help="the attack on the victims' own fixes (default gnss-drift)")
    p.add_argument("--fractions", type=_fractions, default=[0.2, 0.3],
                   help="victim fractions, each in (0, 1) (default 0.2,0.3)")
    p.add_argument("--alphas", type=_levels, default=[1e-2, 1e-3, 1e-5],
                   help="false-alarm levels of the test (default 1e-2,1e-3,1e-5)")
    p.add_argument("--runs", type=_positive_int, default=100, help="runs (default 100)")
    p.add_argument("--seed", type=_seed, default=1, help="master seed (default 1)")
    p.add_argument("--out", type=Path, default=Path("results"), metavar="DIR",
                   help="output directory, created if missing (default: results)")
    p.add_argument("--quiet", action="store_true", help="do not print the table")
    _tables_option(p)
    p.set_defaults(handler=cmd_witness_bound)


def _add_replay(sub) -> None:
    p = sub.add_parser("replay", help="replay real UWB recordings: murp (3 quadrotors) or plaza "
                       "(robot and beacons)")
    datasets = p.add_subparsers(dest="dataset", required=True, parser_class=_Parser)
    m = datasets.add_parser("murp", help="MURP: three quadrotors ranging to each other")
    m.add_argument("--data", type=Path, required=True, metavar="DIR",
                   help="the folder holding one folder per trial")
    m.add_argument("--trials", default=None,
                   help="comma-separated trial folders (default: all in --data)")
    m.add_argument("--presets", default="paper,default",
                   help="comma-separated presets (default paper,default)")
    m.add_argument("--runs", type=_positive_int, default=10,
                   help="seeds of synthetic fixes per trial (default 10)")
    m.add_argument("--seed", type=_seed, default=1, help="master seed (default 1)")
    m.add_argument("--fix-sigma", type=float, default=1.0, metavar="M",
                   help="synthetic fix noise per axis, metres (default 1.0)")
    m.add_argument("--spoofer", action="store_true",
                   help="also replay with one vehicle spoofing (drawn per seed)")
    m.add_argument("--column", default="r", metavar="NAME",
                   help="the range column, r (the aggregate centre-to-centre range, default) or "
                   "a single antenna pair such as 1_1")
    m.add_argument("--no-calibration", action="store_true",
                   help="use ranges as measured (default: bias and sigma per pair from the "
                   "other trials)")
    _output_options(m, "no summary printout")
    m.set_defaults(handler=cmd_replay_murp)
    z = datasets.add_parser("plaza", help="Plaza: a robot ranging to four beacons")
    z.add_argument("--data", type=Path, required=True, metavar="PATH",
                   help="a Plaza .mat file, or the folder holding it and its _DR.txt / _TD.txt")
    z.add_argument("--methods", default=None,
                   help="comma-separated methods (default: all of sim.realdata.PLAZA_METHODS)")
    _output_options(z, "no summary printout")
    z.set_defaults(handler=cmd_replay_plaza)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="fg-refine", description="Cooperative 3D position refinement for UAV "
                     "swarms: simulate, run the paper's experiments, write tables and figures.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    _add_experiments(sub, _common(), _many())
    _add_replay(sub)
    p = sub.add_parser("spread", help="set several reproduce outputs beside the published numbers")
    p.add_argument("dirs", nargs="+", type=Path, metavar="DIR",
                   help="output directories of `fg-refine reproduce` (different --seed)")
    p.add_argument("--out", type=Path, default=Path("results"), metavar="DIR",
                   help="where reproduction_spread.csv goes (default: results)")
    p.add_argument("--quiet", action="store_true", help="do not print the table")
    _tables_option(p)
    p.set_defaults(handler=cmd_spread)
    return parser


def _scenario(args, preset_default: str | None = None) -> sim.Scenario:
    scenario = sim.Scenario.load(args.config) if args.config else sim.Scenario.paper()
    preset = args.preset or preset_default
    if preset:
        scenario = scenario.with_(refine={"preset": preset})
    return scenario


def _options(args, out: Path, runner: Runner | None = None) -> ex.RunOptions:
    jobs = args.jobs or (os.cpu_count() or 1)
    return ex.RunOptions(backend=args.backend, executor=args.executor, jobs=jobs,
                         scheduler=args.scheduler, chunk_runs=args.chunk_runs,
                         cache_dir=out / ".chunks", resume=args.resume, runner=runner)


#: ``--executor auto`` starts a process pool when the work is estimated at this many seconds
#: or more (sim.footprint): below it, starting the workers (about 0.3 s) does not pay.
AUTO_PROCESS_S = 0.5


def _runner(args, scenario: sim.Scenario) -> Runner:
    """The executor of an experiment; ``auto`` is resolved here, from the work's estimate."""
    if args.executor == "auto":
        _, seconds = sim.footprint(scenario, args.runs, args.backend)
        args.executor = "process" if (os.cpu_count() or 1) > 1 and seconds >= AUTO_PROCESS_S \
            else "serial"
    if args.scheduler and args.executor != "dask":
        raise UsageError("fg-refine: --scheduler needs --executor dask")
    return Runner(args.executor, args.jobs or (os.cpu_count() or 1), args.scheduler)


def _progress(args, label: str):
    return None if args.quiet else ProgressBar(label)


def _say(args, text: str) -> None:
    if not args.quiet:
        print(text, file=sys.stderr)


def cmd_run(args, out: Path) -> list[Path]:
    scenario = _scenario(args)
    if args.epoch is not None and not 0 <= args.epoch < scenario.world.epochs:
        raise UsageError(f"fg-refine run: --epoch must be in [0, {scenario.world.epochs}) for "
                         f"this scenario's {scenario.world.epochs} epochs, got {args.epoch}")
    rows = sim.run(scenario, args.seed, backend=args.backend)
    written = [write_table(rows, out / "epochs", args.tables)]
    fig = fg.snapshot_figure(rows, args.epoch)
    written.append(save_figure(fig, out / f"snapshot.{args.format}", args.format))
    return written


def _write_ensemble(args, out: Path, result: ex.EnsembleResult) -> list[Path]:
    written = [write_table(result.epochs, out / "ensemble_epochs", args.tables),
               write_table(result.runs, out / "ensemble_runs", args.tables)]
    return written + [save_figure(fg.ensemble_figure(result.epochs),
                                  out / f"ensemble.{args.format}", args.format)]


def _write_cold(args, out: Path, result: ex.ColdStartResult) -> list[Path]:
    written = [write_table(result.summary, out / "cold_start_summary", args.tables),
               write_table(result.epochs, out / "cold_start_epochs", args.tables),
               write_table(result.runs, out / "cold_start_runs", args.tables)]
    return written + [save_figure(fg.cold_start_figure(result.epochs, result.runs),
                                  out / f"cold_start.{args.format}", args.format)]


def _write_sweep(args, out: Path, result: ex.SweepResult) -> list[Path]:
    written = [write_table(result.table, out / "malicious_sweep", args.tables),
               write_table(result.runs, out / "malicious_runs", args.tables)]
    return written + [save_figure(fg.sweep_figure(result.table),
                                  out / f"malicious_sweep.{args.format}", args.format)]


def cmd_ensemble(args, out: Path) -> list[Path]:
    scenario = _scenario(args)
    with _runner(args, scenario) as runner:
        result = ex.ensemble(scenario, args.runs, args.seed, _progress(args, "ensemble"),
                             _options(args, out, runner))
    return _write_ensemble(args, out, result)


def cmd_cold_start(args, out: Path) -> list[Path]:
    scenario = _scenario(args)
    with _runner(args, scenario) as runner:
        result = ex.cold_start(scenario, args.runs, args.seed, _progress(args, "cold-start"),
                               options=_options(args, out, runner))
    return _write_cold(args, out, result)


def cmd_malicious(args, out: Path) -> list[Path]:
    scenario = _scenario(args)
    if args.attack:
        scenario = scenario.with_(adversary={"attack": args.attack})
    with _runner(args, scenario) as runner:
        result = ex.malicious_sweep(scenario, args.runs, args.seed, args.fractions,
                                    _progress(args, "malicious"), _options(args, out, runner))
    return _write_sweep(args, out, result)


def cmd_reproduce(args, out: Path) -> list[Path]:
    scenario = _scenario(args, preset_default="paper")
    written: list[Path] = []

    def snapshot() -> None:
        rows = sim.run(scenario, PAPER_SNAPSHOT_SEED, backend=args.backend)
        written.append(write_table(rows, out / "epochs", args.tables))
        written.append(save_figure(fg.snapshot_figure(rows), out / f"snapshot.{args.format}",
                                   args.format))

    writers = (_write_ensemble, _write_cold, _write_sweep)

    def write(k: int, result) -> None:  # each experiment's files as soon as it is done
        written.extend(writers[k](args, out, result))

    with _runner(args, scenario) as runner:
        runner.alongside(snapshot)  # made here while the workers start on the chunks
        ens, cold, sweep = ex.reproduce(scenario, args.runs, args.seed,
                                        _progress(args, "reproduce"), _options(args, out, runner),
                                        on_result=write)
    from .reproduce import paper_comparison

    comparison = paper_comparison(ens, cold, sweep)
    written.append(write_table(comparison, out / "paper_comparison", args.tables))
    if not args.quiet:
        print(comparison.to_string(index=False, float_format=lambda v: f"{v:.2f}"))
    return written


def _names(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def cmd_compare(args, out: Path) -> list[Path]:
    from .compare import compare_presets

    base = sim.Scenario.load(args.config) if args.config else sim.Scenario.paper()
    with _runner(args, base) as runner:
        table = compare_presets(base, _names(args.presets), args.variants, args.runs, args.seed,
                                args.attack, _options(args, out, runner),
                                _progress(args, "compare"))
    if not args.quiet:
        print(table.drop(columns="meaning").to_string(index=False,
                                                      float_format=lambda v: f"{v:.3f}"))
    return [write_table(table, out / "compare", args.tables)]


def cmd_own_fix(args, out: Path) -> list[Path]:
    from .ownfix import own_fix_sweep

    base = sim.Scenario.load(args.config) if args.config else sim.Scenario.paper()
    if args.preset:
        raise UsageError("fg-refine own-fix: use --presets (every preset is a column), not "
                         "--preset")
    with _runner(args, base.with_(adversary={"attack": args.attack})) as runner:
        result = own_fix_sweep(base, args.attack, args.fractions, _names(args.presets),
                               args.runs, args.seed, _options(args, out, runner),
                               _progress(args, "own-fix"))
    written = [write_table(result.table, out / "own_fix_sweep", args.tables),
               write_table(result.runs, out / "own_fix_runs", args.tables),
               write_table(result.epochs, out / "own_fix_epochs", args.tables)]
    if not args.quiet:
        print(result.table.to_string(index=False, float_format=lambda v: f"{v:.2f}"))
    written.append(save_figure(fg.own_fix_figure(result.epochs), out / f"own_fix.{args.format}",
                               args.format))
    return written


def cmd_witness_bound(args, out: Path) -> list[Path]:
    from .witness_bound import perfect_witness_detection

    base = sim.Scenario.load(args.config) if args.config else sim.Scenario.paper()
    if 0.0 in args.fractions:
        raise UsageError("fg-refine witness-bound: --fractions must be above 0 (victims are "
                         "what it tests)")
    table = perfect_witness_detection(base, args.attack, args.fractions, args.runs, args.seed,
                                      args.alphas)
    if not args.quiet:
        print(table.to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    return [write_table(table, out / "witness_bound", args.tables)]


def _write_replay(args, out: Path, result) -> list[Path]:
    """The replay's tables, then its figures."""
    written = [write_table(result.rows, out / f"replay_{result.dataset}", args.tables),
               write_table(result.summary, out / "replay_summary", args.tables)]
    for name, make in result.figures.items():
        written.append(save_figure(make(), out / f"{name}.{args.format}", args.format))
    if not args.quiet:
        print(result.summary.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    return written


def cmd_replay_murp(args, out: Path) -> list[Path]:
    from . import replay as rp

    result = rp.murp_replay(args.data, args.trials.split(",") if args.trials else None,
                            _names(args.presets), args.runs, args.seed, args.fix_sigma,
                            args.spoofer, args.column, calibrate=not args.no_calibration)
    return _write_replay(args, out, result)


def cmd_replay_plaza(args, out: Path) -> list[Path]:
    from . import replay as rp

    result = rp.plaza_replay(args.data, _names(args.methods) if args.methods else None)
    return _write_replay(args, out, result)


def cmd_spread(args, out: Path) -> list[Path]:
    frames = []
    for d in args.dirs:
        try:
            frames.append(read_table(d / "paper_comparison"))
        except OutputError as exc:
            raise UsageError(f"fg-refine spread: {exc}") from None
    if len(frames) < 2:
        raise UsageError("fg-refine spread: give at least two reproduce output directories")
    from .reproduce import spread_table

    table = spread_table(frames)
    if not args.quiet:
        print(table.to_string(index=False, float_format=lambda v: f"{v:.2f}"))
    return [write_table(table, out / "reproduction_spread", args.tables)]


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        out = prepare_out_dir(args.out)
        written = args.handler(args, out)
    except UsageError as exc:
        print(f"{exc}", file=sys.stderr)
        return 2
    except (FgRefineError, OutputError) as exc:
        print(f"fg-refine: error: {exc}", file=sys.stderr)
        return 2
    except BrokenProcessPool:
        print("fg-refine: error: a worker process died (out of memory?); finished chunks are "
              "kept in --out/.chunks: rerun with --resume", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("fg-refine: interrupted; files already written are complete, finished chunks are "
              "kept in --out/.chunks (rerun with --resume)", file=sys.stderr)
        return 130
    _say(args, "wrote " + ", ".join(str(p) for p in written))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
