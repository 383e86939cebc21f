"""Where the runs of an experiment are computed: serially, in a local process pool, or on Dask.

Work is cut into chunks of consecutive runs with a fixed size, independent of the executor and
of the number of workers; each chunk is computed by one pure function of (scenario, seeds,
offset, backend, reducer), so every executor produces the same numbers, and results are put
back in run order whatever order chunks finish in. Workers receive seeds and plain
configuration (the scenario as a dict), never GTSAM objects, and run ``analysis.chunks`` alone
(no pandas); their columns become tables here. Chunks that finish are persisted
by a :class:`ChunkStore` when one is given, so an interrupted sweep resumes where it stopped.
"""

from __future__ import annotations

import hashlib
import logging
import multiprocessing
import os
import pickle
import threading
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pandas as pd

import sim

from .chunks import REDUCERS, Task, as_frame, compute, watch_parent
from .io import OutputError, atomic_write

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

    def run(self, tasks: Sequence[Task],
            store: ChunkStore | Sequence[ChunkStore | None] | None = None,
            progress: Callable[[int, int], None] | None = None) -> list[pd.DataFrame]:
        """Compute every task (skipping those its store has), return results in task order.

        ``store``: one ChunkStore for all tasks, or one (or None) per task.
        ``progress(done_runs, total_runs)`` is called as chunks finish.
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

        def finish(k: int, result: pd.DataFrame) -> None:
            nonlocal done_runs
            results[k] = result
            if stores[k] is not None:
                stores[k].save(tasks[k], result)
            done_runs += len(tasks[k].seeds)
            if progress is not None:
                progress(done_runs, total)

        if self.executor == "serial" or not pending:
            for k in pending:
                finish(k, as_frame(tasks[k], compute(tasks[k])))
        elif self.executor == "process":
            self._run_process(tasks, pending, finish)
        else:
            from dask.distributed import as_completed
            futures = self._client.map(compute, [tasks[k] for k in pending], pure=False)
            index = {f.key: k for f, k in zip(futures, pending, strict=True)}
            for fut in as_completed(futures):
                k = index[fut.key]
                finish(k, as_frame(tasks[k], fut.result()))
        return results  # type: ignore[return-value]

    def _run_process(self, tasks, pending, finish) -> None:
        """``jobs`` processes share the chunks: this one and jobs - 1 spawned workers. The
        calling process computes too, so the work starts at once while the workers are still
        starting (spawning and importing numpy and the simulator takes about 0.15 s).

        Each worker is fed by a thread of this process that hands it one chunk at a time and
        takes the next from the shared queue as soon as the result is back, so no chunk waits in
        a worker's queue while this process runs out of work (the tail stays balanced to within
        one chunk). The threads only wait on the pool; the GIL is theirs for microseconds.
        """
        queue = deque(pending)
        workers = self.jobs - 1
        if workers and self._pool is None:
            # One BLAS thread per worker: the processes are the parallelism (as Dask's nannies
            # do). Spawned children read these at start; they are restored on close().
            for name in _BLAS_THREADS:
                self._saved_env[name] = os.environ.get(name)
                os.environ.setdefault(name, "1")
            self._pool = ProcessPoolExecutor(max_workers=workers,
                                             mp_context=multiprocessing.get_context("spawn"),
                                             initializer=watch_parent,
                                             initargs=(os.getpid(),))
        lock = threading.Lock()
        errors: list[BaseException] = []

        def take() -> int | None:
            with lock:
                return queue.popleft() if queue and not errors else None

        def feed() -> None:
            try:
                while (k := take()) is not None:
                    result = self._pool.submit(compute, tasks[k]).result()
                    with lock:
                        finish(k, as_frame(tasks[k], result))
            except BaseException as exc:  # re-raised in the calling thread below
                with lock:
                    errors.append(exc)

        feeders = [threading.Thread(target=feed, daemon=True) for _ in range(workers)]
        for t in feeders:
            t.start()
        try:
            while (k := take()) is not None:
                result = as_frame(tasks[k], compute(tasks[k]))
                with lock:
                    finish(k, result)
        except BaseException:
            with lock:
                queue.clear()  # the feeders stop after their current chunk
            raise
        finally:
            for t in feeders:
                t.join()
        if errors:
            raise errors[0]


def run_tasks(tasks: Sequence[Task], executor: str = "serial", jobs: int = 1,
              scheduler: str | None = None,
              store: ChunkStore | Sequence[ChunkStore | None] | None = None,
              progress: Callable[[int, int], None] | None = None) -> list[pd.DataFrame]:
    """Compute ``tasks`` with a Runner opened for just this call."""
    with Runner(executor, jobs, scheduler) as runner:
        return runner.run(tasks, store, progress)
