"""Shared helpers for the tests: seeded random per-UAV problems; the CLI as a user runs it."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import fg_refine as fr


def random_problem(rng: np.random.Generator, n_nb: int | None = None, kind: str = "typical"):
    """A random per-UAV problem: (truth, Prior, [Neighbour]).

    kind: ``typical`` (the published geometry), ``weak`` (prior sigma 2.5-190 m, the span of the
    cold-start and loss inflations), ``strong`` (prior sigma 1-100 mm), ``far`` (neighbours
    50-500 m away), ``zero`` (about half the weights exactly 0).
    """
    if n_nb is None:
        n_nb = int(rng.integers(0, 8))
    truth = rng.uniform(0, 50, 3)
    scale = rng.uniform(0.8, 4.0)
    if kind == "weak":
        scale *= 10 ** rng.uniform(0.5, 1.5)
    elif kind == "strong":
        scale = 10 ** rng.uniform(-3, -1)
    cov = np.diag([scale**2, scale**2, (1.5 * scale) ** 2])
    a = rng.normal(size=(3, 3)) * 0.3
    rot, _ = np.linalg.qr(np.eye(3) + a)
    cov = rot @ cov @ rot.T
    cov = 0.5 * (cov + cov.T)
    fix = truth + np.linalg.cholesky(cov) @ rng.normal(size=3)
    lo, hi = (50.0, 500.0) if kind == "far" else (1.0, 20.0)
    direction = rng.normal(size=(n_nb, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    nb_pos = truth + direction * rng.uniform(lo, hi, (n_nb, 1)) + rng.normal(0, 1.0, (n_nb, 3))
    d_true = np.linalg.norm(nb_pos - truth, axis=1)
    sig = 0.5 + 0.02 * d_true
    ranges = np.abs(d_true + rng.normal(0, 1, n_nb) * sig)
    w = rng.uniform(0.05, 1.0, n_nb)
    if kind == "zero":
        w[rng.random(n_nb) < 0.5] = 0.0
    nbs = [fr.Neighbour(j, nb_pos[j], ranges[j], sig[j], w[j]) for j in range(n_nb)]
    return truth, fr.Prior(fix, cov), nbs


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261214)


def degenerate_problems(weak_variance_m2: float):
    """(prior, neighbours) pairs that reach the solver's edge cases: a neighbour on the prior
    mean, collinear neighbours under a prior of ``weak_variance_m2`` per axis, no neighbour."""
    prior = fr.Prior([5.0, 5.0, 5.0], np.eye(3))
    coincident = [fr.Neighbour(0, [5.0, 5.0, 5.0], 2.0, 0.5),
                  fr.Neighbour(1, [9.0, 5, 5], 4.5, 0.5)]
    weak = fr.Prior([10.0, 10.0, 10.0], weak_variance_m2 * np.eye(3))
    collinear = [fr.Neighbour(k, [10.0 + 3 * k, 10.0, 10.0], 3.0 * k + 0.1, 0.3)
                 for k in range(1, 5)]
    return [(prior, coincident), (weak, collinear), (prior, [])]


def fg_cli(*args: str) -> subprocess.CompletedProcess:
    """``python -m analysis ARGS`` in a subprocess (what ``fg-refine ARGS`` runs), its output
    captured."""
    return subprocess.run([sys.executable, "-m", "analysis", *args], capture_output=True,
                          text=True, timeout=600)
