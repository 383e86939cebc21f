"""Bad input, case by case: FgRefineError (a ValueError) naming the argument and the value."""

from __future__ import annotations

import numpy as np
import pytest

import fg_refine as fr

GOOD_COV = np.diag([1.0, 2.0, 3.0])


def good_nb(**kw):
    args = dict(id=1, position=[1.0, 2.0, 3.0], range=4.0, range_sigma=0.5)
    args.update(kw)
    return fr.Neighbour(**args)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(position=[0.0, np.nan, 0.0]), r"Prior\.position must be finite"),
        (dict(position=[0.0, np.inf, 0.0]), r"Prior\.position must be finite"),
        (dict(position=[0.0, 1.0]), r"Prior\.position must have shape \(3,\), got shape \(2,\)"),
        (dict(position=[[0.0, 1.0, 2.0]]), r"Prior\.position must have shape \(3,\)"),
        (dict(position="abc"), r"Prior\.position must be a 3-vector"),
        (dict(covariance=np.eye(2)), r"Prior\.covariance must have shape \(3, 3\)"),
        (dict(covariance=np.diag([1.0, np.nan, 1.0])), r"Prior\.covariance must be finite"),
        (dict(covariance=[[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]), r"Prior\.covariance must be symm"),
        (dict(covariance=np.diag([1.0, -1.0, 1.0])), r"Prior\.covariance must be positive def"),
        (dict(covariance=np.zeros((3, 3))), r"Prior\.covariance must be positive definite"),
        (dict(low_confidence="yes"), r"Prior\.low_confidence must be a bool, got 'yes'"),
    ],
)
def test_bad_prior(kwargs, match):
    args = dict(position=[0.0, 0.0, 0.0], covariance=GOOD_COV)
    args.update(kwargs)
    with pytest.raises(fr.FgRefineError, match=match):
        fr.Prior(**args)


def test_tiny_asymmetry_is_tolerated_and_symmetrised():
    cov = np.array(GOOD_COV)
    cov[0, 1] = 1e-12
    prior = fr.Prior([0.0, 0.0, 0.0], cov)
    assert prior.covariance[0, 1] == prior.covariance[1, 0]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(range=-1.0), r"Neighbour\(id=1\)\.range must be >= 0.0, got -1.0"),
        (dict(range=np.nan), r"Neighbour\(id=1\)\.range must be finite, got nan"),
        (dict(range=np.inf), r"Neighbour\(id=1\)\.range must be finite"),
        (dict(range="4"), r"Neighbour\(id=1\)\.range must be a real number, got '4'"),
        (dict(range_sigma=0.0), r"Neighbour\(id=1\)\.range_sigma must be >= 1e-06, got 0.0"),
        (dict(range_sigma=-0.1), r"range_sigma must be >= 1e-06, got -0.1"),
        (dict(weight=1.5), r"Neighbour\(id=1\)\.weight must be <= 1.0, got 1.5"),
        (dict(weight=-0.1), r"Neighbour\(id=1\)\.weight must be >= 0.0, got -0.1"),
        (dict(position=[1.0, np.nan, 0.0]), r"Neighbour\(id=1\)\.position must be finite"),
        (dict(covariance=-np.eye(3)), r"Neighbour\(id=1\)\.covariance must be positive def"),
        (dict(stamp=np.nan), r"Neighbour\(id=1\)\.stamp must be finite"),
        (dict(id=None), r"Neighbour\.id must be an int or a str, got None"),
        (dict(id=1.5), r"Neighbour\.id must be an int or a str, got 1.5"),
    ],
)
def test_bad_neighbour(kwargs, match):
    with pytest.raises(fr.FgRefineError, match=match):
        good_nb(**kwargs)


def test_duplicate_neighbour_ids():
    prior = fr.Prior([0.0, 0.0, 0.0], GOOD_COV)
    with pytest.raises(fr.FgRefineError, match=r"duplicate id 1"):
        fr.refine_uav(prior, [good_nb(), good_nb(position=[5.0, 0, 0])])


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda p: fr.refine_uav("prior", []), r"prior must be a Prior, got 'prior'"),
        (lambda p: fr.refine_uav(p, [1, 2]), r"neighbours\[0\] must be a Neighbour, got 1"),
        (lambda p: fr.refine_uav(p, good_nb()), r"got a single Neighbour"),
        (lambda p: fr.refine_uav(p, 5), r"neighbours must be a sequence of Neighbour, got 5"),
        (lambda p: fr.refine_uav(p, [], config="paper"), r"config must be a RefineConfig"),
        (lambda p: fr.UavNode().step("fix", []), r"fix must be a Prior or None, got 'fix'"),
        (lambda p: fr.UavNode().step(p, [], now=np.nan), r"now must be finite"),
        (lambda p: fr.UavNode(config=fr.RefineConfig()), r"config must be a NodeConfig"),
        (lambda p: fr.UavNode(initial=[0, 0, 0]), r"initial must be a Prior, a RefinedState"),
        (lambda p: fr.TrustTracker(fr.RefineConfig()), r"config must be a TrustConfig"),
        (lambda p: fr.TrustTracker().update([0, 0], []), r"reference must have shape \(3,\)"),
        (lambda p: fr.select_neighbours([], 0), r"max_neighbours must be >= 1, got 0"),
        (lambda p: fr.select_neighbours([], 3, min_quality=2), r"min_quality must be <= 1.0"),
        (lambda p: fr.rssi_quality(-50, -40, -60), r"ceiling_dbm must be > floor_dbm"),
        (lambda p: fr.link_quality(0.5, 1.2, 0.5), r"prr must be <= 1.0, got 1.2"),
        (lambda p: fr.link_quality(0.5, 0.5, -1), r"alpha must be >= 0.0, got -1"),
        (lambda p: fr.distance_quality(3, 0), r"radius_m must be > 0.0, got 0"),
        (lambda p: fr.PrrWindow(window=0), r"window must be >= 1, got 0"),
    ],
)
def test_bad_calls(call, match):
    prior = fr.Prior([0.0, 0.0, 0.0], GOOD_COV)
    with pytest.raises(fr.FgRefineError, match=match):
        call(prior)


@pytest.mark.parametrize(
    "cls, kwargs, match",
    [
        (fr.RefineConfig, dict(max_iterations=0), r"max_iterations must be >= 1, got 0"),
        (fr.RefineConfig, dict(max_iterations=2.5), r"max_iterations must be an integer"),
        (fr.RefineConfig, dict(step_tolerance_m=0.0), r"step_tolerance_m must be > 0.0"),
        (fr.RefineConfig, dict(step_tolerance_m=-1e-3), r"step_tolerance_m must be > 0.0"),
        (fr.RefineConfig, dict(damping=-1e-3), r"damping must be >= 0.0, got -0.001"),
        (fr.RefineConfig, dict(prior_jitter_m2=np.nan), r"prior_jitter_m2 must be finite"),
        (fr.RefineConfig, dict(kernel="l1"), r"kernel must be one of none, huber, cauchy, tukey"),
        (fr.RefineConfig, dict(kernel="huber", kernel_param=0.0), r"kernel_param must be > 0"),
        (fr.RefineConfig, dict(covariance_rule="exact"), r"covariance_rule must be one of"),
        (fr.RefineConfig, dict(coincident_tol_m=0.0), r"coincident_tol_m must be > 0.0"),
        (fr.RefineConfig, dict(keep_best=1), r"keep_best must be a bool"),
        (fr.TrustConfig, dict(lam=0.0), r"TrustConfig\.lam must be > 0.0, got 0.0"),
        (fr.TrustConfig, dict(eta=1.0), r"TrustConfig\.eta must be < 1.0, got 1.0"),
        (fr.TrustConfig, dict(eta=-0.1), r"TrustConfig\.eta must be >= 0.0"),
        (fr.TrustConfig, dict(s_min=1.1), r"TrustConfig\.s_min must be <= 1.0, got 1.1"),
        (fr.TrustConfig, dict(s_min=-0.1), r"TrustConfig\.s_min must be >= 0.0"),
        (fr.TrustConfig, dict(initial=2.0), r"TrustConfig\.initial must be <= 1.0"),
        (fr.NodeConfig, dict(gamma_boot=0.5), r"NodeConfig\.gamma_boot must be >= 1.0, got 0.5"),
        (fr.Static, dict(gamma_loss=np.inf), r"Static\.gamma_loss must be finite"),
        (fr.NodeConfig, dict(sigma_max_m2=0.0), r"NodeConfig\.sigma_max_m2 must be > 0.0"),
        (fr.NodeConfig, dict(max_age_s=0.0), r"NodeConfig\.max_age_s must be > 0.0"),
        (fr.NodeConfig, dict(max_neighbours=0), r"NodeConfig\.max_neighbours must be >= 1"),
        (fr.NodeConfig, dict(min_quality=1.5), r"NodeConfig\.min_quality must be <= 1.0"),
        (fr.NodeConfig, dict(no_neighbour_rule="x"), r"no_neighbour_rule must be one of"),
        (fr.NodeConfig, dict(refine="paper"), r"NodeConfig\.refine must be a RefineConfig"),
    ],
)
def test_bad_config(cls, kwargs, match):
    with pytest.raises(fr.FgRefineError, match=match):
        cls(**kwargs)


def test_config_replace_refuses_unknown_fields():
    with pytest.raises(fr.FgRefineError, match=r"RefineConfig has no field 'iters'"):
        fr.RefineConfig().replace(iters=3)
    assert fr.RefineConfig().replace(max_iterations=3).max_iterations == 3


def test_errors_are_value_errors():
    assert issubclass(fr.FgRefineError, ValueError)
