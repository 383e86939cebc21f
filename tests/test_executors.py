"""Executors give byte-identical CSVs; killed sweeps resume to the same files."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

import analysis as an
import sim
from analysis.executors import ChunkStore, ExecutorError, Runner, make_tasks, run_tasks

FAST = sim.Scenario.paper().with_(world={"epochs": 8})


def fg(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "analysis", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def run_cli(*args):
    proc = fg(*args)
    out, err = proc.communicate(timeout=600)
    return proc.returncode, out, err


def test_chunks_do_not_depend_on_executor_or_jobs():
    seeds = an.run_seeds(3, 12)
    tasks = make_tasks("t", FAST, seeds, "batch", "ensemble", chunk_runs=5)
    assert [len(t.seeds) for t in tasks] == [5, 5, 2]
    assert [t.offset for t in tasks] == [0, 5, 10]
    serial = run_tasks(tasks)
    pooled = run_tasks(tasks, "process", jobs=2)
    for a, b in zip(serial, pooled, strict=True):
        pd.testing.assert_frame_equal(a, b, check_exact=True)


@pytest.mark.parametrize("executor", ["process", "dask"])
def test_cli_csvs_are_byte_identical_across_executors(tmp_path, executor):
    cfg = tmp_path / "fast.toml"
    cfg.write_text("[world]\nepochs = 8\n")
    common = ["malicious", "--runs", "6", "--seed", "4", "--fractions", "0,0.4", "--config",
              str(cfg), "--chunk-runs", "2", "--quiet"]
    rc, _, err = run_cli(*common, "--out", str(tmp_path / "serial"))
    assert rc == 0, err
    rc, _, err = run_cli(*common, "--out", str(tmp_path / executor), "--executor", executor,
                         "--jobs", "2")
    assert rc == 0, err
    for name in ("malicious_sweep.csv", "malicious_runs.csv"):
        serial = (tmp_path / "serial" / name).read_bytes()
        assert serial == (tmp_path / executor / name).read_bytes()


def test_backends_in_the_cli(tmp_path):
    cfg = tmp_path / "calm.toml"  # no cold start: the two backends agree to 1e-8 (test_batch)
    cfg.write_text("[world]\nepochs = 6\n[fixes]\ncold_epochs = 0\n")
    for backend in ("gtsam", "batch"):
        rc, _, err = run_cli("ensemble", "--runs", "3", "--config", str(cfg), "--backend",
                             backend, "--out", str(tmp_path / backend), "--quiet")
        assert rc == 0, err
    a = pd.read_csv(tmp_path / "gtsam" / "ensemble_epochs.csv")
    b = pd.read_csv(tmp_path / "batch" / "ensemble_epochs.csv")
    pd.testing.assert_frame_equal(a, b, check_exact=False, rtol=1e-8, atol=1e-8)


def test_store_resumes_and_fresh_start_discards(tmp_path):
    seeds = an.run_seeds(1, 6)
    tasks = make_tasks("t", FAST, seeds, "batch", "final", chunk_runs=2)
    store = ChunkStore(tmp_path / "c")
    first = run_tasks(tasks[:2], store=store)
    assert store.done(tasks) == 2
    calls = []
    resumed = Runner().run(tasks, ChunkStore(tmp_path / "c", resume=True),
                           progress=lambda d, t: calls.append((d, t)))
    assert calls[0] == (4, 6)  # the stored chunks count as done at once
    for a, b in zip(first, resumed[:2], strict=True):
        pd.testing.assert_frame_equal(a, b, check_exact=True)
    assert ChunkStore(tmp_path / "c", resume=False).done(tasks) == 0


KILL_AFTER_FIVE_CHUNKS = """
import os, signal, sys
from pathlib import Path
import analysis as an, sim
from analysis.experiments import RunOptions

def stop(done_runs, total_runs):  # called once a finished chunk is saved
    if done_runs >= 10:  # 5 chunks of 2 runs
        os.kill(os.getpid(), signal.SIGKILL)

out = Path(sys.argv[2])
an.malicious_sweep(sim.Scenario.load(sys.argv[1]), 40, 9, [0.0, 0.2, 0.4], progress=stop,
                   options=RunOptions(backend="gtsam", chunk_runs=2,
                                      cache_dir=out / ".chunks"))
"""


def test_killed_sweep_resumes_to_the_same_csvs(tmp_path):
    """A sweep SIGKILLed by a hook right after its fifth chunk is saved (no race with a clock)
    leaves exactly five whole chunks; the CLI's --resume then writes the same bytes."""
    cfg = tmp_path / "fast.toml"
    cfg.write_text("[world]\nepochs = 10\n")
    common = ["malicious", "--runs", "40", "--seed", "9", "--fractions", "0,0.2,0.4",
              "--config", str(cfg), "--chunk-runs", "2", "--quiet", "--backend", "gtsam"]
    rc, _, err = run_cli(*common, "--out", str(tmp_path / "whole"))
    assert rc == 0, err
    out = tmp_path / "killed"
    killed = subprocess.run([sys.executable, "-c", KILL_AFTER_FIVE_CHUNKS, str(cfg), str(out)],
                            capture_output=True, text=True, timeout=600)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    chunks = out / ".chunks" / "malicious"
    assert len(list(chunks.glob("chunk-*.pkl"))) == 5  # of 60
    assert not (out / "malicious_sweep.csv").exists()
    assert not list(chunks.glob("*.tmp"))  # nothing half-written is left as a chunk
    rc, _, err = run_cli(*common, "--out", str(out), "--resume")
    assert rc == 0, err
    for name in ("malicious_sweep.csv", "malicious_runs.csv"):
        assert (out / name).read_bytes() == (tmp_path / "whole" / name).read_bytes()


KILL_PARENT_OF_POOL = """
import os, signal, sys
from pathlib import Path
import analysis as an, sim
from analysis.experiments import RunOptions

def started(pid):  # field 22 of /proc/PID/stat: when the process began (clock ticks)
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]

def stop(done_runs, total_runs):  # a chunk is done: the pool's worker is up; die abruptly
    pool = options.runner._pool
    Path(sys.argv[1]).write_text(" ".join(f"{p}:{started(p)}" for p in pool._processes))
    os.kill(os.getpid(), signal.SIGKILL)

with an.executors.Runner("process", 2) as runner:
    options = RunOptions(executor="process", jobs=2, chunk_runs=1, runner=runner)
    an.ensemble(sim.Scenario.paper(), 40, 1, progress=stop, options=options)
"""


def test_pool_workers_end_when_their_parent_is_killed(tmp_path):
    pids_file = tmp_path / "workers"
    proc = subprocess.Popen([sys.executable, "-c", KILL_PARENT_OF_POOL, str(pids_file)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    # the pipes close only when every process holding them is gone: orphans would hang here
    proc.communicate(timeout=120)
    assert proc.returncode == -signal.SIGKILL
    workers = [p.split(":") for p in pids_file.read_text().split()]
    assert workers

    def alive(pid, began):  # not gone, not a zombie, and not another process given the pid
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except FileNotFoundError:
            return False
        return fields[19] == began and fields[0] != "Z"

    # a worker ends on its watch thread's next look (analysis.chunks.watch_parent); on a
    # loaded machine it can still be exiting when its pipes have closed
    for _ in range(300):  # at most about 30 s
        if not any(alive(*w) for w in workers):
            break
        time.sleep(0.1)
    assert not [w for w in workers if alive(*w)]


def test_executor_errors():
    with pytest.raises(ExecutorError, match="executor must be one of"):
        Runner("threads")
    with pytest.raises(ExecutorError, match="jobs must be a positive integer"):
        Runner("process", 0)


def test_dask_missing_is_one_line(tmp_path):
    # Hide dask from a child interpreter: the CLI must say what to install.
    blocker = tmp_path / "dask"
    blocker.mkdir()
    (blocker / "__init__.py").write_text("raise ImportError('no dask here')\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    proc = fg("ensemble", "--runs", "2", "--executor", "dask", "--out", str(tmp_path / "o"),
              env=env)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2
    assert err.strip() == 'fg-refine: error: --executor dask needs Dask: pip install ".[dask]"'


def test_scheduler_without_dask_executor_is_a_usage_error(tmp_path):
    rc, _, err = run_cli("ensemble", "--runs", "2", "--scheduler", "tcp://127.0.0.1:1",
                         "--out", str(tmp_path))
    assert rc == 2 and err.strip() == "fg-refine: --scheduler needs --executor dask"


def test_a_worker_imports_neither_pandas_nor_the_cli():
    # what a spawned worker imports to run a chunk: analysis.chunks and, through it, sim
    code = ("import sys, analysis.chunks, analysis.cli; "
            "bad = [m for m in ('pandas', 'matplotlib', 'analysis.experiments', 'gtsam') "
            "if m in sys.modules]; print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("reducer", ["ensemble", "cohort", "final", "rows"])
def test_chunk_tables_equal_the_reductions_of_the_rows(reducer):
    # second path: the tidy rows of the same seeds, reduced by analysis.metrics directly
    from analysis import chunks
    from analysis import metrics as m

    base = sim.Scenario.paper()
    scenario = an.cold_start_scenario(base) if reducer == "cohort" else base
    [task] = make_tasks("t", scenario, [11, 12, 13], "batch", reducer)
    got = chunks.as_frame(task, chunks.compute(task))
    rows = sim.run_many_lockstep(scenario, [11, 12, 13], cramer_rao=reducer == "rows")
    if reducer == "ensemble":
        want = m.honest_epoch_means(rows)
    elif reducer == "cohort":
        want = m.cohort_epoch_means(rows)
    elif reducer == "final":
        final = m.final_epoch_errors(rows)
        want = pd.DataFrame({"run": final.index.to_numpy(), "final_err": final.to_numpy()})
    else:
        want = rows
    pd.testing.assert_frame_equal(got, want, check_exact=True)
    with pytest.raises(sim.ScenarioError, match="reducer"):
        chunks.compute(chunks.Task("t", scenario.to_dict(), (1,), 0, "batch", "median"))


@pytest.mark.parametrize("executor", ["serial", "process"])
def test_groups_are_handed_over_as_they_complete_and_side_jobs_run_first(executor):
    import threading

    seeds = an.run_seeds(5, 6)
    tasks = make_tasks("a", FAST, seeds[:4], "batch", "final", chunk_runs=2) + \
        make_tasks("b", FAST, seeds[4:], "batch", "final", chunk_runs=2)
    events = []
    with Runner(executor, jobs=2) as runner:
        runner.alongside(lambda: events.append(("side", threading.get_ident())))
        results = runner.run(tasks, groups=[0, 0, 1], on_group=lambda g, res: events.append(
            (g, threading.get_ident(), [len(r) for r in res])))
        runner.run(tasks[:1])  # a side job runs once, with the run it was given to
    me = threading.get_ident()
    assert events[0] == ("side", me)
    assert sorted(events[1:]) == [(0, me, [2, 2]), (1, me, [2])]
    for got, want in zip(results, run_tasks(tasks), strict=True):
        pd.testing.assert_frame_equal(got, want, check_exact=True)
    with pytest.raises(ExecutorError, match="groups has 2 entries for 3 tasks"):
        Runner().run(tasks, groups=[0, 1])


def test_workers_fork_on_linux_unless_a_thread_runs_or_gtsam_is_loaded():
    code = ("import sys, threading, analysis.executors as e; a = e.start_method(); "
            "go = threading.Event(); t = threading.Thread(target=go.wait); t.start(); "
            "b = e.start_method(); go.set(); t.join(); "
            "import gtsam; c = e.start_method(); print(a, b, c)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    want = "fork spawn spawn" if sys.platform.startswith("linux") else "spawn spawn spawn"
    assert out.stdout.strip() == want


def test_a_command_starts_without_pandas():
    # the process pool's workers fork from the command before pandas is imported; building
    # the parser (every subcommand's choices) must not import it either
    code = ("import sys, analysis.commands, analysis.experiments, analysis.executors; "
            "analysis.commands.build_parser(); "
            "print([m for m in ('pandas', 'matplotlib') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("executor", ["serial", "process"])
def test_chunks_of_the_same_runs_are_computed_once(executor, monkeypatch):
    # reproduce's ensemble and the sweep's 20 %/trust point simulate the same runs: the
    # ensemble's columns hold every column the final-epoch reduction reads
    from analysis import chunks, executors

    seeds = an.run_seeds(3, 4)
    ens = make_tasks("ensemble", FAST, seeds, "batch", "ensemble", chunk_runs=2)
    fin = make_tasks("0.2/trust", FAST, seeds, "batch", "final", chunk_runs=2)
    other = make_tasks("x", FAST, an.run_seeds(4, 2), "batch", "final", chunk_runs=2)
    cohort = make_tasks("cohort", FAST, seeds[:2], "batch", "cohort", chunk_runs=2)
    rows = make_tasks("rows", FAST, seeds[:2], "batch", "rows", chunk_runs=2)
    tasks = ens + fin + other + cohort + rows
    assert chunks.twins(tasks, list(range(len(tasks)))) == {0: [2], 1: [3]}
    # a final chunk computed alone is no twin of anything; nor are cohort and rows chunks
    assert chunks.twins(fin + cohort + rows, [0, 1, 2, 3]) == {}
    # the ensemble's twin on another backend is not the same runs
    gtsam = make_tasks("0.2/trust", FAST, seeds[:2], "gtsam", "final", chunk_runs=2)
    assert chunks.twins(ens[:1] + gtsam, [0, 1]) == {}
    want = [chunks.as_frame(t, chunks.compute(t)) for t in tasks]
    computed = []
    if executor == "serial":  # a pool worker's calls are not seen here (nor can it pickle this)
        real = executors.compute
        monkeypatch.setattr(executors, "compute", lambda t: computed.append(t.tag) or real(t))
    with Runner(executor, jobs=2) as runner:
        got = runner.run(tasks)
    for g, w in zip(got, want, strict=True):
        pd.testing.assert_frame_equal(g, w, check_exact=True)
    if executor == "serial":
        assert sorted(computed) == ["cohort", "ensemble", "ensemble", "rows", "x"]
