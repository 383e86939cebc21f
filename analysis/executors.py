"""Where the runs of an experiment are computed: serially, in a local process pool, or on Dask.

Work is cut into chunks of consecutive runs with a fixed size, independent of the executor and
of the number of workers; each chunk is computed by one pure function of (scenario, seeds,
offset, backend, reducer), so every executor produces the same numbers, and results are put
back in run order whatever order chunks finish in. Workers receive seeds and plain
configuration (the scenario as a dict), never GTSAM objects, and run ``analysis.chunks`` alone
(no pandas); their columns become tables here. Chunks that simulate the same runs are
computed once and reduced for each (:func:`analysis.chunks.twins`). Chunks that finish are
persisted by a :class:`ChunkStore` when one is given, so an interrupted sweep resumes where it
stopped.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import multiprocessing
import os
import pickle
import sys
import threading
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING

import sim

from .chunks import REDUCERS, Task, as_frame, compute, twins, watch_parent
from .io import OutputError, atomic_write

if TYPE_CHECKING:  # pandas is imported where a table is made (analysis.chunks.as_frame)
    import pandas as pd

__all__ = ["Task", "EXECUTORS", "REDUCERS", "ExecutorError", "ChunkStore", "Runner",
           "run_tasks", "make_tasks", "compute", "DEFAULT_CHUNK_RUNS"]

#: How the runs are computed.
EXECUTORS = ("serial", "process", "dask")
#: Runs per chunk (fixed: results must not depend on the executor or the number of workers).
DEFAULT_CHUNK_RUNS = 100


class ExecutorError(sim.ScenarioError):
    """The executor cannot run (a missing optional dependency, an unreachable scheduler)."""


def make_tasks(tag: str, scenario: sim.Scenario, seeds: Sequence[int], backend: str,
               reducer: str, chunk_runs: int = DEFAULT_CHUNK_RUNS) -> list[Task]:
    """Cut ``seeds`` into chunks of ``chunk_runs`` consecutive runs."""
    sim.check_backend(scenario, backend)
    data = scenario.to_dict()
    return [Task(tag, data, tuple(int(s) for s in seeds[k:k + chunk_runs]), k, backend, reducer)
            for k in range(0, len(seeds), chunk_runs)]


class ChunkStore:
    """Finished chunks in ``directory``, one pickle per chunk named by the chunk's key, each
    written atomically: a killed sweep loses at most the chunks in flight."""

    def __init__(self, directory: str | Path, resume: bool = False) -> None:
        self.directory = Path(directory)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            if not resume:
                for old in self.directory.glob("chunk-*.pkl"):
                    old.unlink()
        except OSError as exc:
            raise OutputError(f"cannot keep chunks in {self.directory}: "
                              f"{exc.strerror or exc}") from None

    def _path(self, task: Task) -> Path:
        return self.directory / f"chunk-{task.key()}.pkl"

    #: A chunk file: this tag, the SHA-256 of the pickle, then the pickle.
    MAGIC = b"fg-refine chunk 1\n"

    def load(self, task: Task) -> pd.DataFrame | None:
        """The stored result of ``task``, or None when there is none or it is damaged (its
        checksum does not match, or it does not unpickle to a table): a damaged chunk is
        removed and the task is computed again."""
        path = self._path(task)
        if not path.is_file():
            return None
        raw = path.read_bytes()
        head, digest = len(self.MAGIC), len(self.MAGIC) + 32
        result = None
        if raw[:head] == self.MAGIC and hashlib.sha256(raw[digest:]).digest() == raw[head:digest]:
            try:
                result = pickle.loads(raw[digest:])
            except Exception:  # written by another version: whatever unpickling raises
                result = None
        import pandas as pd

        if not isinstance(result, pd.DataFrame):
            path.unlink(missing_ok=True)
            return None
        return result

    def save(self, task: Task, result: pd.DataFrame) -> None:
        payload = pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL)

        def write(tmp: str) -> None:
            with open(tmp, "wb") as fh:
                fh.write(self.MAGIC + hashlib.sha256(payload).digest() + payload)
                fh.flush()
                os.fsync(fh.fileno())
        atomic_write(self._path(task), write)

    def done(self, tasks: Iterable[Task]) -> int:
        return sum(self._path(t).exists() for t in tasks)


def _dask_client(jobs: int, scheduler: str | None):
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise ExecutorError('--executor dask needs Dask: pip install ".[dask]"') from None
    if scheduler:
        try:
            return Client(scheduler, timeout="10s"), None
        except (OSError, ValueError, TypeError) as exc:  # unreachable, or not an address
            raise ExecutorError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True,
                           dashboard_address=None, silence_logs=logging.ERROR)
    return Client(cluster), cluster


_BLAS_THREADS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


class Runner:
    """An executor kept open across several experiments (one process pool or Dask client for
    all of them, so workers start once). Use as a context manager, or call :meth:`close`."""

    def __init__(self, executor: str = "serial", jobs: int = 1,
                 scheduler: str | None = None) -> None:
        if executor not in EXECUTORS:
            raise ExecutorError(
                f"executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
        if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
            raise ExecutorError(f"jobs must be a positive integer, got {jobs!r}")
        self.executor, self.jobs, self.scheduler = executor, jobs, scheduler
        self._saved_env: dict[str, str | None] = {}
        self._pool = None
        self._client = None
        self._cluster = None
        self._alongside: list[Callable[[], None]] = []
        if executor == "dask":  # fail early and clearly when Dask is missing or unreachable
            self._client, self._cluster = _dask_client(jobs, scheduler)

    def __enter__(self) -> Runner:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        for name, value in self._saved_env.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
        self._saved_env = {}
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def alongside(self, job: Callable[[], None]) -> None:
        """Have the next :meth:`run` call ``job()`` in this process once the workers have their
        first chunks, before this process takes chunks itself (serially: before the chunks).
        For work of the command's own (a snapshot run and its figure) that then overlaps with
        the workers' chunks instead of delaying them."""
        self._alongside.append(job)

    def _side_jobs(self) -> None:
        jobs, self._alongside = self._alongside, []
        for job in jobs:
            job()

    def run(self, tasks: Sequence[Task],
            store: ChunkStore | Sequence[ChunkStore | None] | None = None,
            progress: Callable[[int, int], None] | None = None,
            groups: Sequence[int] | None = None,
            on_group: Callable[[int, list], None] | None = None) -> list[pd.DataFrame]:
        """Compute every task (skipping those its store has), return results in task order.

        ``store``: one ChunkStore for all tasks, or one (or None) per task.
        ``progress(done_runs, total_runs)`` is called as chunks finish.
        ``groups`` (a group id per task) and ``on_group(g, results)``: as soon as every task of
        group g is done, ``on_group`` gets them (in task order), in this process's calling
        thread, between its own chunks: an experiment's tables and figure are made while the
        workers compute the next experiment's chunks.
        """
        stores = list(store) if isinstance(store, list | tuple) else [store] * len(tasks)
        results: list[pd.DataFrame | None] = [None] * len(tasks)
        total = sum(len(t.seeds) for t in tasks)
        done_runs = 0
        pending = []
        for k, task in enumerate(tasks):
            cached = stores[k].load(task) if stores[k] is not None else None
            if cached is not None:
                results[k] = cached
                done_runs += len(task.seeds)
            else:
                pending.append(k)
        if progress is not None and done_runs:
            progress(done_runs, total)
        served = twins(list(tasks), pending)  # each computed once, reduced for each
        reduced_only = {j for twins_of_k in served.values() for j in twins_of_k}
        pending = [k for k in pending if k not in reduced_only]
        ready = _Groups(groups, len(tasks), on_group, results)
        for k in range(len(tasks)):
            if results[k] is not None:
                ready.done(k)

        def finish(k: int, result: pd.DataFrame) -> None:
            nonlocal done_runs
            results[k] = result
            if stores[k] is not None:
                stores[k].save(tasks[k], result)
            done_runs += len(tasks[k].seeds)
            if progress is not None:
                progress(done_runs, total)
            ready.done(k)

        def deliver(k: int, columns: dict, lock=None) -> None:
            """Chunk k's tables, and its twins', from its columns (reduced outside ``lock``)."""
            frames = [(j, as_frame(tasks[j], columns)) for j in (k, *served.get(k, ()))]
            with lock or contextlib.nullcontext():
                for j, frame in frames:
                    finish(j, frame)

        if self.executor == "serial" or not pending:
            self._side_jobs()
            ready.call()
            for k in pending:
                deliver(k, compute(tasks[k]))
                ready.call()
        elif self.executor == "process":
            self._run_process(tasks, pending, deliver, ready)
        else:
            from dask.distributed import as_completed
            futures = self._client.map(compute, [tasks[k] for k in pending], pure=False)
            index = {f.key: k for f, k in zip(futures, pending, strict=True)}
            self._side_jobs()
            for fut in as_completed(futures):
                k = index[fut.key]
                deliver(k, fut.result())
                ready.call()
        ready.call()
        return results  # type: ignore[return-value]

    def start(self) -> None:
        """Start the process pool's workers (a no-op for the other executors, or when they
        run). :meth:`run` calls it before it hands out the first chunks; a forked worker (the
        Linux default, :func:`start_method`) then begins at once with this process's modules,
        before anything the command imports later (pandas, matplotlib)."""
        workers = self.jobs - 1
        if self.executor != "process" or not workers or self._pool is not None:
            return
        method = start_method()
        if method == "spawn":
            # One BLAS thread per worker: the processes are the parallelism (as Dask's nannies
            # do). Spawned children read these at start; they are restored on close().
            for name in _BLAS_THREADS:
                self._saved_env[name] = os.environ.get(name)
                os.environ.setdefault(name, "1")
        self._pool = ProcessPoolExecutor(max_workers=workers,
                                         mp_context=multiprocessing.get_context(method),
                                         initializer=watch_parent, initargs=(os.getpid(),))
        for _ in range(workers):  # starts them (forked: from this thread, before any feeder)
            self._pool.submit(int)

    def _run_process(self, tasks, pending, deliver, ready: _Groups) -> None:
        """``jobs`` processes share the chunks: this one and jobs - 1 workers (:meth:`start`).
        The calling process computes too, so the work starts at once while spawned workers are
        still starting (spawning and importing numpy and the simulator takes about 0.15 s).

        Each worker is fed by a thread of this process that hands it one chunk at a time and
        takes the next from the shared queue as soon as the result is back (and hands it over
        before it reduces the result, so the worker does not wait for that), so no chunk waits
        in a worker's queue while this process runs out of work (the tail stays balanced to
        within one chunk). The threads mostly wait on the pool.
        """
        queue = deque(pending)
        workers = self.jobs - 1
        self.start()
        lock = threading.Lock()
        errors: list[BaseException] = []

        def take() -> int | None:
            with lock:
                return queue.popleft() if queue and not errors else None

        def feed() -> None:
            try:
                k = take()
                future = None if k is None else self._pool.submit(compute, tasks[k])
                while future is not None:
                    result = future.result()
                    nxt = take()  # the worker's next chunk goes out before this one is reduced
                    future = None if nxt is None else self._pool.submit(compute, tasks[nxt])
                    deliver(k, result, lock)
                    k = nxt
            except BaseException as exc:  # re-raised in the calling thread below
                with lock:
                    errors.append(exc)

        feeders = [threading.Thread(target=feed, daemon=True) for _ in range(workers)]
        for t in feeders:
            t.start()
        try:
            self._side_jobs()
            while (k := take()) is not None:
                ready.call()
                deliver(k, compute(tasks[k]), lock)
            while any(t.is_alive() for t in feeders):  # groups that finish in the workers
                ready.call()
                ready.wait(0.05)
        except BaseException:
            with lock:
                queue.clear()  # the feeders stop after their current chunk
            raise
        finally:
            for t in feeders:
                t.join()
        if errors:
            raise errors[0]


class _Groups:
    """Which groups of tasks are complete, and their ``on_group`` calls, made by the thread that
    calls :meth:`call` (the feeders only mark tasks done)."""

    def __init__(self, groups, n_tasks: int, on_group, results: list) -> None:
        self.on_group, self.results = on_group, results
        self.groups = list(groups) if groups is not None else [0] * n_tasks
        if len(self.groups) != n_tasks:
            raise ExecutorError(f"groups has {len(self.groups)} entries for {n_tasks} tasks")
        self.left: dict[int, int] = {}
        for g in self.groups:
            self.left[g] = self.left.get(g, 0) + 1
        self.complete: deque[int] = deque()
        self.changed = threading.Condition()

    def done(self, k: int) -> None:
        with self.changed:
            g = self.groups[k]
            self.left[g] -= 1
            if self.left[g] == 0:
                self.complete.append(g)
            self.changed.notify_all()

    def wait(self, timeout_s: float) -> None:
        with self.changed:
            if not self.complete:
                self.changed.wait(timeout_s)

    def call(self) -> None:
        while True:
            with self.changed:
                if not self.complete:
                    return
                g = self.complete.popleft()
            if self.on_group is not None:
                self.on_group(g, [r for r, h in zip(self.results, self.groups, strict=True)
                                  if h == g])


def start_method() -> str:
    """How pool workers start: ``fork`` on Linux while this process runs no thread of its own
    and has not loaded GTSAM (whose thread pool does not survive a fork), else ``spawn``. A
    forked worker starts in milliseconds with the modules already imported here; a spawned one
    imports numpy and the simulator first (about 0.15-0.2 s of CPU). Both compute the same
    chunks, so the tables do not depend on it. (numpy's OpenBLAS keeps a thread of its own,
    which survives a fork through OpenBLAS's fork handlers; Python 3.12 and later count it and
    issue a DeprecationWarning, hidden by default.)"""
    if sys.platform.startswith("linux") and threading.active_count() == 1 \
            and "gtsam" not in sys.modules:
        return "fork"
    return "spawn"


def run_tasks(tasks: Sequence[Task], executor: str = "serial", jobs: int = 1,
              scheduler: str | None = None,
              store: ChunkStore | Sequence[ChunkStore | None] | None = None,
              progress: Callable[[int, int], None] | None = None,
              groups: Sequence[int] | None = None,
              on_group: Callable[[int, list], None] | None = None) -> list[pd.DataFrame]:
    """Compute ``tasks`` with a Runner opened for just this call (:meth:`Runner.run`)."""
    with Runner(executor, jobs, scheduler) as runner:
        return runner.run(tasks, store, progress, groups, on_group)
