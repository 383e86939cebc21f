"""Nothing silently wrong, tried as an adversarial user would (hypothesis, bounded examples):
whatever the input, the API raises FgRefineError or returns a finite position with a symmetric
positive-definite covariance; the CLI exits 0 with tables free of NaN where a value must exist,
or 2 with one line; the loaders give a valid recording or RealDataError; a damaged chunk is
recomputed."""

from __future__ import annotations

import contextlib
import io
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fg_refine as fr
from analysis.cli import main
from sim import realdata as rd
from tests.test_realdata import _plaza_mat, _toy_trial

# derandomize: the same examples every run (CI reproducible); widen max_examples locally to hunt
FAST = settings(max_examples=60, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture])

# every kind of float an adversary would try, in and beyond the physical bounds
reals = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                  st.floats(-1e3, 1e3), st.floats(0.01, 100.0), st.floats(0.01, 100.0),
                  st.sampled_from([0.0, -0.0, 1e-300, 1e-14, 1e-6, 1e8, 1e9, 1e160, 1e300,
                                   -1e300]))
vec3 = st.lists(reals, min_size=3, max_size=3)


def _spd_or_error(make):
    """Call make(); an FgRefineError is a valid answer, anything else must be a sound state."""
    try:
        state = make()
    except fr.FgRefineError:
        return None
    pos, cov = np.asarray(state.position), np.asarray(state.covariance)
    assert np.all(np.isfinite(pos)) and np.all(np.isfinite(cov))
    np.testing.assert_allclose(cov, cov.T, rtol=1e-9, atol=0)
    values = np.linalg.eigvalsh(cov)
    # positive definite to the precision double arithmetic has at this condition number
    assert values[-1] > 0.0 and values[0] > -1e-12 * values[-1]
    return state


def _neighbour(k, pos, rng_m, sigma, weight, cov_scale, stamp):
    cov = None if cov_scale is None else cov_scale * np.eye(3)
    return fr.Neighbour(k, pos, rng_m, sigma, weight, covariance=cov, stamp=stamp)


neighbours = st.lists(st.tuples(vec3, reals, reals, st.floats(0, 1), st.one_of(st.none(), reals),
                                st.one_of(st.none(), reals)), max_size=5)


@FAST
@given(prior=vec3, var=reals, nbs=neighbours, paper=st.booleans())
def test_refine_uav_is_sound_or_refuses(prior, var, nbs, paper):
    config = fr.RefineConfig.paper() if paper else fr.RefineConfig(unreported_variance_m2=4.0)

    def make():
        p = fr.Prior(prior, var * np.eye(3))
        items = [_neighbour(k, *nb[:4], nb[4], nb[5]) for k, nb in enumerate(nbs)]
        return fr.refine_uav(p, items, config)

    _spd_or_error(make)


@FAST
@given(steps=st.lists(st.tuples(st.one_of(st.none(), vec3), reals, neighbours), min_size=1,
                      max_size=4), paper=st.booleans())
def test_uav_node_step_is_sound_or_refuses(steps, paper):
    node = fr.UavNode(fr.NodeConfig.paper() if paper else fr.NodeConfig(),
                      initial=fr.Prior([1.0, 2.0, 3.0], 4.0 * np.eye(3)))
    for fix, now, nbs in steps:
        def make(fix=fix, now=now, nbs=nbs):
            f = None if fix is None else fr.Prior(fix, 4.0 * np.eye(3))
            items = [_neighbour(k, *nb[:4], nb[4], nb[5]) for k, nb in enumerate(nbs)]
            return node.step(f, items, now=now).state

        _spd_or_error(make)
        assert node.state is None or np.all(np.isfinite(node.state.position))


# --- the CLI ------------------------------------------------------------------------------------

KEYS = {"world": ["n_uavs", "box_m", "epochs", "dt_s"],
        "fixes": ["scale_min_m", "scale_max_m", "cold_epochs", "loss_probability",
                  "cohort_size", "velocity_sigma_mps"],
        "links": ["radius_m", "max_neighbours", "min_quality", "max_age_s"],
        "ranging": ["sigma0_m", "slope"],
        "adversary": ["fraction", "attack", "range_bias_m"],
        "refine": ["preset", "trust", "kernel", "gamma_boot", "motion_model",
                   "neighbour_speed_mps", "trust_nis_limit", "loss_speed_mps"]}
toml_values = st.one_of(st.integers(-3, 40), st.floats(-5, 60, allow_nan=False),
                        st.sampled_from(['"default"', '"paper"', '"huber"', '"static"',
                                         '"random_walk"', '"drift"', "true", "false", "inf",
                                         "nan", "-inf", '"x"', "1e308", "[1, 2]"]))


def _toml(section, key, value) -> str:
    """A small scenario (6 UAVs, 4 epochs) with one key set to ``value`` (TOML text)."""
    tables = {"world": {"epochs": "4", "n_uavs": "6"}}
    tables.setdefault(section, {})[key] = value if isinstance(value, str) else repr(value)
    return "".join(f"[{name}]\n" + "".join(f"{k} = {v}\n" for k, v in keys.items())
                   for name, keys in tables.items())


def _cli(args) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(args)
    return rc, err.getvalue()


@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(section=st.sampled_from(sorted(KEYS)), data=st.data(), value=toml_values)
def test_cli_on_random_scenario_values(tmp_path, section, data, value):
    key = data.draw(st.sampled_from(KEYS[section]))
    cfg = tmp_path / "s.toml"
    cfg.write_text(_toml(section, key, value))
    out = tmp_path / "out"
    shutil.rmtree(out, ignore_errors=True)
    rc, err = _cli(["ensemble", "--runs", "2", "--config", str(cfg), "--out", str(out),
                    "--quiet"])
    assert rc in (0, 2), err
    if rc == 2:
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
        return
    table = pd.read_csv(out / "ensemble_epochs.csv")
    epochs = int(value) if (section, key) == ("world", "epochs") else 4
    assert len(table) == epochs and not table["refined_mean"].isna().any()
    assert np.isfinite(table["refined_mean"]).all()


# --- the loaders --------------------------------------------------------------------------------

def _damage(path: Path, where: list[int], values: bytes, cut: int | None) -> None:
    raw = bytearray(path.read_bytes())
    for k, b in zip(where, values, strict=False):
        if raw:
            raw[k % len(raw)] = b
    path.write_bytes(bytes(raw[:cut] if cut is not None else raw))


damage = st.tuples(st.lists(st.integers(0, 10**6), max_size=6), st.binary(max_size=6),
                   st.one_of(st.none(), st.integers(0, 400)))


@FAST
@given(hit=damage, which=st.integers(0, 1))
def test_murp_loader_on_damaged_files(tmp_path, hit, which):
    folder = tmp_path / "trial" / "7"
    shutil.rmtree(folder.parent, ignore_errors=True)
    _toy_trial(folder)
    _damage(sorted(folder.glob("*.csv"))[which], *hit)
    try:
        trial = rd.load_murp_trial(folder)
    except rd.RealDataError as exc:
        assert str(exc)
        return
    assert np.isfinite(trial.truth).all() and trial.time_s.size >= 2
    assert np.all(trial.range_m[np.isfinite(trial.range_m)] >= 0)


@settings(max_examples=25, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(hit=damage)
def test_plaza_loader_on_damaged_files(tmp_path, hit):
    path = tmp_path / "Plaza1_.mat"
    _plaza_mat(path)
    _damage(path, *hit)
    try:
        data = rd.load_plaza(path)
    except rd.RealDataError as exc:
        assert str(exc)
        return
    assert np.isfinite(data.td).all() and (np.diff(data.td[:, 0]) >= 0).all()
    assert ((data.td[:, 3] >= 0) & (data.td[:, 3] <= rd.MAX_UWB_RANGE_M)).all()


@pytest.fixture(scope="module")
def whole_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("whole")
    assert _cli(["ensemble", "--runs", "4", "--chunk-runs", "2", "--out", str(out),
                 "--quiet"])[0] == 0
    return out


@settings(max_examples=15, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(hit=damage)
def test_damaged_chunks_are_recomputed(tmp_path, whole_run, hit):
    out = tmp_path / "resumed"
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(whole_run, out)
    chunk = sorted((out / ".chunks" / "ensemble").glob("chunk-*.pkl"))[0]
    _damage(chunk, *hit)
    rc, err = _cli(["ensemble", "--runs", "4", "--chunk-runs", "2", "--out", str(out),
                    "--quiet", "--resume"])
    assert rc == 0, err
    for name in ("ensemble_epochs.csv", "ensemble_runs.csv"):
        assert (out / name).read_bytes() == (whole_run / name).read_bytes()


# --- the cases an adversarial user tried, one by one ------------------------------------------

def _case(tmp_path, name):
    """Set up case ``name``; returns the CLI arguments that must fail with one line."""
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    if name == "binary config":
        (tmp_path / "junk.toml").write_bytes(bytes(range(256)))
        return ["run", "--config", str(tmp_path / "junk.toml"), "--out", str(out)]
    if name == "table name taken by a directory":
        (out / "epochs.csv").mkdir()
        return ["run", "--out", str(out)]
    if name == "chunk store is a file":
        (out / ".chunks").write_text("")
        return ["ensemble", "--runs", "2", "--out", str(out)]
    if name == "no honest UAV":
        (tmp_path / "s.toml").write_text("[adversary]\nfraction = 1.0\n")
        return ["ensemble", "--runs", "2", "--config", str(tmp_path / "s.toml"), "--out", str(out)]
    if name == "a trillion runs":
        return ["ensemble", "--runs", str(10**12), "--out", str(out)]
    if name == "a billion UAVs":
        (tmp_path / "s.toml").write_text("[world]\nn_uavs = 1000000000\n")
        return ["run", "--config", str(tmp_path / "s.toml"), "--out", str(out)]
    if name == "duplicate fractions":
        return ["malicious", "--runs", "2", "--fractions", "0.2,0.2,0.1", "--out", str(out)]
    if name == "fraction 1":
        return ["malicious", "--runs", "2", "--fractions", "0,1", "--out", str(out)]
    if name == "epoch beyond the run":
        return ["run", "--epoch", "999", "--out", str(out)]
    if name == "scheduler without dask":
        return ["ensemble", "--runs", "2", "--scheduler", "tcp://127.0.0.1:1", "--out", str(out)]
    mat = tmp_path / "Plaza1_.mat"
    if name == "empty mat":
        mat.write_bytes(b"")
    elif name == "text mat":
        mat.write_text("not a MATLAB file\n")
    elif name == "cut mat":
        _plaza_mat(mat)
        mat.write_bytes(mat.read_bytes()[:100])
    elif name == "csv folder":
        (tmp_path / "murp" / "7" / "7_base-1_targ-2_win-1_step-1.csv").mkdir(parents=True)
        return ["replay", "murp", "--data", str(tmp_path / "murp"), "--out", str(out)]
    return ["replay", "plaza", "--data", str(mat), "--out", str(out)]


@pytest.mark.parametrize("name", [
    "binary config", "table name taken by a directory", "chunk store is a file", "no honest UAV",
    "a trillion runs", "a billion UAVs", "duplicate fractions", "fraction 1",
    "epoch beyond the run", "scheduler without dask", "empty mat", "text mat", "cut mat",
    "csv folder"])
def test_each_reported_case_is_one_line_and_exit_2(tmp_path, name):
    rc, err = _cli(_case(tmp_path, name))
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not [p for p in (tmp_path / "out").glob("*.csv") if p.is_file()]  # no table made
