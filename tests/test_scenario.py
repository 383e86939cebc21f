"""Scenario: published defaults, validation naming the key, TOML round trips."""

from __future__ import annotations

import dataclasses
import math
import tomllib

import pytest

import fg_refine as fr
import sim


def test_paper_scenario_is_the_published_setup():
    s = sim.Scenario.paper()
    assert s == sim.Scenario()
    assert (s.world.n_uavs, s.world.box_m, s.world.epochs, s.world.dt_s) == (10, 50.0, 30, 1.0)
    assert (s.fixes.scale_min_m, s.fixes.scale_max_m, s.fixes.cold_epochs) == (0.8, 4.0, 10)
    assert (s.fixes.cold_factor, s.fixes.loss_probability) == (4.0, 0.05)
    assert (s.links.radius_m, s.links.max_neighbours, s.links.model) == (20.0, 6, "linear")
    assert (s.ranging.sigma0_m, s.ranging.slope) == (0.5, 0.02)
    assert (s.adversary.fraction, s.adversary.attack, s.adversary.spoof_box_m) == (
        0.2, "spoofing", 20.0)
    assert s.refine.preset == "paper" and s.refine.trust


def test_toml_round_trip(tmp_path):
    s = sim.Scenario.paper().with_(world={"n_uavs": 5000, "box_m": 500.0},
                                   links={"max_age_s": math.inf, "model": "rssi"},
                                   refine={"preset": "default"})
    path = tmp_path / "s.toml"
    s.save(path)
    assert sim.Scenario.load(path) == s


def test_keys_left_out_take_published_values(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("[world]\nn_uavs = 40\nbox_m = 80\n\n[adversary]\nfraction = 0.3\n"
                    "\n[refine]\npreset = \"default\"\n")
    s = sim.Scenario.load(path)
    assert s.world.n_uavs == 40 and s.world.box_m == 80.0 and isinstance(s.world.box_m, float)
    assert s.adversary.fraction == 0.3 and s.refine.preset == "default"
    assert s.world.epochs == 30 and s.links == sim.Links()


@pytest.mark.parametrize(
    "text, match",
    [
        ("[world]\nn_uav = 3\n", r"unknown key world\.n_uav"),
        ("[wrld]\nn_uavs = 3\n", r"unknown section \[wrld\]"),
        ("[world]\nn_uavs = 0\n", r"world\.n_uavs must be >= 1, got 0"),
        ("[world]\nn_uavs = 2.5\n", r"world\.n_uavs must be an integer, got 2.5"),
        ("[world]\nbox_m = -5\n", r"world\.box_m must be > 0.0"),
        ("[adversary]\nfraction = 1.5\n", r"adversary\.fraction must be <= 1.0, got 1.5"),
        ("[adversary]\nattack = \"jam\"\n", r"adversary\.attack must be one of spoofing"),
        ("[refine]\npreset = \"best\"\n", r"refine\.preset must be one of paper, default"),
        ("[refine]\ntrust = 1\n", r"refine\.trust must be true or false"),
        ("[fixes]\nscale_max_m = 0.5\n", r"fixes\.scale_max_m must be >= 0.8"),
        ("[links]\nmodel = \"magic\"\n", r"links\.model must be"),
        ("world = 3\n", r"\[world\] must be a table"),
        ("[world\n", r"not valid TOML"),
    ],
)
def test_bad_files_name_the_key(tmp_path, text, match):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(sim.ScenarioError, match=match) as info:
        sim.Scenario.load(path)
    assert str(path) in str(info.value)


def test_missing_file_is_a_scenario_error(tmp_path):
    with pytest.raises(sim.ScenarioError, match="cannot read scenario file"):
        sim.Scenario.load(tmp_path / "nope.toml")


def test_refine_overrides_reach_the_node_config():
    s = sim.Scenario.paper().with_(refine={"preset": "default", "kernel": "cauchy",
                                           "unreported_variance_m2": 50.0,
                                           "trust_residual_scale": "range",
                                           "motion_model": "random_walk",
                                           "loss_speed_mps": 2.5})
    cfg = sim.node_config(s)
    assert cfg.refine.kernel == "cauchy" and cfg.refine.unreported_variance_m2 == 50.0
    assert cfg.trust.residual_scale == "range"
    # a new motion model starts from its class defaults; the epoch length is the world's
    assert cfg.motion == fr.RandomWalk(loss_speed_mps=2.5, default_dt_s=1.0)
    more = sim.node_config(sim.Scenario.paper().with_(refine={
        "trust_flag_rule": "nis", "trust_nis_eta": 0.7, "trust_nis_limit": 4.0,
        "gamma_loss": 30, "select_unflagged": True}, world={"dt_s": 0.5}))
    assert (more.trust.flag_rule, more.trust.nis_eta, more.trust.nis_limit) == ("nis", 0.7, 4.0)
    assert (more.motion, more.select_unflagged) == (fr.Static(gamma_loss=30.0), True)
    assert more.refine == fr.RefineConfig.paper()  # the paper preset otherwise
    assert sim.node_config(sim.Scenario.paper().with_(refine={"preset": "default"})).refine \
        == fr.NodeConfig().refine
    # every key is generated from a config field: none is written by hand
    fields = {f.name for f in dataclasses.fields(fr.RefineConfig)}
    assert fields <= set(sim.scenario.REFINE_KEYS)
    assert {f"trust_{f.name}" for f in dataclasses.fields(fr.TrustConfig)} - {
        "trust_enabled"} <= set(sim.scenario.REFINE_KEYS)
    with pytest.raises(sim.ScenarioError, match=r"refine\.select_unflagged must be of type"):
        sim.Refine(select_unflagged="yes")
    with pytest.raises(sim.ScenarioError, match=r"kernel must be one of"):
        sim.Refine(kernel="l1")
    with pytest.raises(sim.ScenarioError, match=r"process_speed_mps .*not a parameter of "
                                                r"motion_model 'constant_velocity'"):
        sim.Refine(preset="default", process_speed_mps=2.0)
    with pytest.raises(sim.ScenarioError, match=r"loss_speed_mps must be > 0.0, got 0.0"):
        sim.Refine(preset="default", motion_model="random_walk", loss_speed_mps=0.0)
    with pytest.raises(sim.ScenarioError, match=r"TrustConfig.nis_limit = 3.0 does nothing"):
        sim.Refine(trust_nis_limit=3.0)  # the paper preset flags by score
    with pytest.raises(sim.ScenarioError, match=r"refine.trust_flag_rule does nothing with "
                                                r"trust = false"):
        sim.Refine(trust=False, trust_flag_rule="nis")
    # a scenario written out and read back is the same scenario, [refine] overrides included
    assert sim.Scenario.from_dict(tomllib.loads(s.dumps())) == s
