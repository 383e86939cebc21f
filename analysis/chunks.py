"""One chunk of runs, computed where the work is: the only module a pool worker needs.

A chunk is a :class:`Task` (plain data: the scenario as a dict, seeds, run offset, backend and
the name of a reduction). :func:`compute` simulates it with ``sim.run_many_arrays`` and returns
the (runs, epochs, UAVs) arrays of the columns its reduction reads; the calling process makes
the reduced table of them (:func:`as_frame`, with ``analysis.metrics``). A worker imports
neither pandas nor this package's other modules, so a spawned one starts in about 0.15 s
instead of half a second (and a forked one, which the CLI starts before it imports pandas, at
once).

The reductions, per run r and epoch t (means over UAVs, NaN entries left out):

- ``ensemble``: local_err over honest UAVs with a fix, refined_err over honest UAVs;
- ``cohort``: baseline_err and refined_err over the cold-start cohort (runs without one drop out);
- ``final``: final_err, refined_err over honest UAVs at the last epoch;
- ``own_fix``: no reduction, the tidy rows' run, epoch, uav, honest, own_fix_attacked,
  own_fix_suspect, refined_err and local_err (analysis.ownfix reduces them);
- ``rows``: no reduction, every tidy row (``sim.COLUMNS``).
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import time
from dataclasses import dataclass

import numpy as np

import sim

__all__ = ["Task", "REDUCERS", "compute", "as_frame", "twins", "watch_parent"]

#: How often a pool worker checks that the process that started it is still there (s).
PARENT_POLL_S = 0.5


def watch_parent(parent_pid: int) -> None:
    """A pool worker's initializer: a daemon thread that ends the worker once its parent is
    gone (killed without a chance to stop the pool), so no worker outlives the command and
    keeps its output pipes open."""

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="fg-refine-parent-watch", daemon=True).start()

#: Part of every chunk's key: bump it when what a chunk holds changes, so that ``--resume``
#: never mixes chunks of two formats.
FORMAT = 3


@dataclass(frozen=True)
class Task:
    """One chunk: ``seeds`` of ``scenario`` (a Scenario dict) as runs offset, offset + 1, ...,
    reduced by ``reducer``; ``tag`` names the arm or point it belongs to."""

    tag: str
    scenario: dict
    seeds: tuple[int, ...]
    offset: int
    backend: str
    reducer: str

    def key(self) -> str:
        """A stable digest of everything that determines this chunk's result."""
        text = json.dumps([FORMAT, self.tag, self.scenario, self.seeds, self.offset,
                           self.backend, self.reducer], sort_keys=True, default=repr)
        return hashlib.sha256(text.encode()).hexdigest()[:20]


#: The columns each reduction reads (``rows`` reads all of ``sim.COLUMNS``).
NEEDS = {
    "ensemble": ("run", "epoch", "honest", "local_err", "refined_err"),
    "cohort": ("run", "epoch", "cohort", "baseline_err", "refined_err"),
    "final": ("run", "epoch", "honest", "refined_err"),
    "own_fix": ("run", "epoch", "uav", "honest", "own_fix_attacked", "own_fix_suspect",
                "refined_err", "local_err"),
}
#: The reductions a task can name (module docstring).
REDUCERS = (*NEEDS, "rows")


def compute(task: Task) -> dict:
    """Run one chunk (the function every executor calls); columns, not yet a table."""
    scenario = sim.Scenario.from_dict(task.scenario)
    cramer_rao = task.reducer == "rows"  # the reduced tables never read the bound columns
    names = NEEDS.get(task.reducer)  # None: every column (and an unknown reducer fails below)
    if task.backend != "gtsam":
        out = sim.run_many_arrays(scenario, list(task.seeds), run_offset=task.offset,
                                  backend=task.backend, cramer_rao=cramer_rao, columns=names)
    else:  # one UavNode graph per UAV and epoch, a run at a time
        parts = [sim.run_many_arrays(scenario, [s], run_offset=task.offset + k,
                                     backend="gtsam", cramer_rao=cramer_rao, columns=names)
                 for k, s in enumerate(task.seeds)]
        out = {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}
    if task.reducer == "rows":
        return out
    if task.reducer not in NEEDS:
        raise sim.ScenarioError(
            f"reducer must be one of {', '.join(REDUCERS)}, got {task.reducer!r}")
    return {name: out[name] for name in NEEDS[task.reducer]}


def twins(tasks: list[Task], pending: list[int]) -> dict[int, list[int]]:
    """Chunks of ``pending`` (indices into ``tasks``) that another one's columns can serve:
    {the chunk computed: the chunks reduced from its columns too}. Two chunks are twins when
    they simulate the same runs (scenario, seeds, offset, backend) and every column one reads
    is among the other's (``reproduce``'s ensemble and the sweep's 20 %/trust point are the
    same 100 runs); ``rows``, which also computes the bound columns, has no twin."""
    groups: dict[str, list[int]] = {}
    for k in pending:
        t = tasks[k]
        if t.reducer in NEEDS:
            text = json.dumps([t.scenario, t.seeds, t.offset, t.backend], sort_keys=True,
                              default=repr)
            groups.setdefault(text, []).append(k)
    out: dict[int, list[int]] = {}
    taken: set[int] = set()  # computed for another, or computing for others
    for members in groups.values():
        for k in members:
            if k in taken:
                continue
            served = [j for j in members if j != k and j not in taken and
                      set(NEEDS[tasks[j].reducer]) <= set(NEEDS[tasks[k].reducer])]
            if served:
                out[k] = served
                taken.update(served, (k,))
    return out


def as_frame(task: Task, columns: dict):
    """The reduced table of a chunk's :func:`compute` result (or of a twin's, which holds the
    columns it reads and more), made in the calling process (pandas and ``analysis.metrics``
    are imported here, never in a worker)."""
    if task.reducer == "rows":
        return sim.frame_of(columns)
    import pandas as pd

    from . import metrics as m

    rows = pd.DataFrame({name: columns[name].reshape(-1) for name in NEEDS[task.reducer]})
    for name in ("run", "epoch"):
        rows[name] = rows[name].astype(np.int64)
    for name in ("honest", "cohort", "own_fix_attacked", "own_fix_suspect"):
        if name in rows:
            rows[name] = rows[name].astype(bool)
    if task.reducer == "own_fix":
        return rows
    if task.reducer == "ensemble":
        return m.honest_epoch_means(rows)
    if task.reducer == "cohort":
        return m.cohort_epoch_means(rows)
    final = m.final_epoch_errors(rows)
    return pd.DataFrame({"run": final.index.to_numpy(), "final_err": final.to_numpy()})
