"""A scenario: the typed, validated configuration of one simulated world and its estimator.

Sections (one dataclass each, and one TOML table each): ``world``, ``motion``, ``fixes``,
``links``, ``ranging``, ``adversary``, ``refine``. Every field defaults to the published setup
(paper-scenario.md), so ``Scenario()`` == ``Scenario.paper()`` and a TOML file only lists what it
changes. Units are in the field names (``_m`` metres, ``_s`` seconds, ``_mps`` m/s, ``_db`` dB).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, fields, make_dataclass
from pathlib import Path
from typing import Any, get_args, get_type_hints

from fg_refine import FgRefineError

__all__ = [
    "ScenarioError",
    "World",
    "Motion",
    "Fixes",
    "Links",
    "Ranging",
    "Adversary",
    "Refine",
    "Scenario",
    "ATTACKS",
    "OWN_FIX_ATTACKS",
    "PRESETS",
    "CENTRALIZED_PRESETS",
    "NODELESS_PRESETS",
]

#: Adversary models the simulator knows (see sim/adversary.py for each model).
ATTACKS = ("spoofing", "covariance-lie", "range-enlarge", "range-reduce", "collusion", "drift",
           "on-off", "gnss-drift", "gnss-jump", "gnss-regional", "gnss-denied")
#: The attacks on the victims' own fixes (sim/adversary.py): ``fraction`` is then the share of
#: UAVs that are victims, and no UAV is malicious.
OWN_FIX_ATTACKS = ("gnss-drift", "gnss-jump", "gnss-regional", "gnss-denied")
#: Refinement presets: the published method, this toolkit's default (both per-UAV nodes), the
#: centralized references (fg_refine.centralized: one fixed-lag smoother over the swarm, the
#: smoother of its whole graph, or one filter per UAV over every fix and that UAV's own ranges,
#: or those and the ranges of the UAVs it hears), ``joint`` (fg_refine.joint: a per-UAV
#: node that carries its neighbours as states, fed their raw fixes; an alternative) and
#: ``node-smoother`` (the same messages on the centre's fixed-lag smoother, one graph per UAV
#: over itself and the UAVs it heard: the centre's view ``heard``; an alternative; and
#: ``node-smoother-neighbourhood``, whose messages also relay what their senders heard).
PRESETS = ("paper", "default", "centralized", "centralized-smoother", "centralized-own-ranges",
           "centralized-neighbourhood", "joint", "node-smoother", "node-smoother-neighbourhood")
#: The presets that run the centre instead of a node per UAV, and the centre's view in each
#: (fg_refine.CentralizedConfig.view).
CENTRALIZED_VIEW = {"centralized": "swarm", "centralized-smoother": "swarm",
                    "centralized-own-ranges": "own-ranges",
                    "centralized-neighbourhood": "neighbourhood", "node-smoother": "heard",
                    "node-smoother-neighbourhood": "heard-neighbourhood"}
CENTRALIZED_PRESETS = tuple(CENTRALIZED_VIEW)
#: The presets that run no fg_refine.NodeConfig (so no [refine] node key, no trust arm, no
#: solver backend): the centre's and the joint node's.
NODELESS_PRESETS = (*CENTRALIZED_PRESETS, "joint")


class ScenarioError(FgRefineError):
    """A scenario value or file is invalid; the message names the key."""


def _check(cond: bool, key: str, value: Any, need: str) -> None:
    if not cond:
        raise ScenarioError(f"{key} must be {need}, got {value!r}")


#: No real scenario value exceeds this in magnitude in its unit (metres, seconds, dB, ...):
#: far beyond any swarm, and far from float overflow in the products the simulator forms.
MAX_SCENARIO_VALUE = 1e7


def _num(key: str, value: Any, low: float | None = None, high: float | None = None,
         low_open: bool = False, integer: bool = False, allow_inf: bool = False) -> None:
    kind = int if integer else (int, float)
    _check(isinstance(value, kind) and not isinstance(value, bool), key, value,
           "an integer" if integer else "a number")
    _check(not (isinstance(value, float) and math.isnan(value)), key, value, "a number")
    _check(allow_inf or not (isinstance(value, float) and math.isinf(value)), key, value, "finite")
    if low is not None:
        _check(value > low if low_open else value >= low, key, value,
               f"{'>' if low_open else '>='} {low}")
    if high is not None:
        _check(value <= high, key, value, f"<= {high}")
    if not integer:  # counts are bounded by the machine (sim.check_footprint), not here
        _check(not math.isfinite(value) or abs(value) <= MAX_SCENARIO_VALUE, key, value,
               f"at most {MAX_SCENARIO_VALUE:g} in magnitude")


class _Section:
    """A scenario section (a frozen dataclass, made so by subclassing): after construction each
    numeric field is checked against its bounds in ``_LIMITS[section]``, the section being the
    class name in lower case, and ``_more`` adds the section's other checks."""

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        dataclass(frozen=True)(cls)

    def __post_init__(self) -> None:
        section = type(self).__name__.lower()
        for name, limits in _LIMITS[section].items():
            _num(f"{section}.{name}", getattr(self, name), **limits)
        self._more()

    def _more(self) -> None:
        """Checks beyond the bounds of single fields (none by default)."""


_COUNT = {"low": 1, "integer": True}
_COUNT0 = {"low": 0, "integer": True}
_POSITIVE = {"low": 0.0, "low_open": True}
_NONNEG = {"low": 0.0}
_UNIT = {"low": 0.0, "high": 1.0}

#: The value that turns an optional sensor model off (not in the published setup).
OFF = 0.0

#: Each section's numeric fields and their bounds (the keywords of ``_num``).
_LIMITS: dict[str, dict[str, dict[str, Any]]] = {
    "world": {"n_uavs": _COUNT, "epochs": _COUNT, "box_m": _POSITIVE, "dt_s": _POSITIVE},
    "motion": {"init_speed_sigma_mps": _NONNEG, "init_speed_clip_mps": _NONNEG,
               "accel_sigma_mps": _NONNEG, "speed_clip_mps": _NONNEG},
    "fixes": {"scale_min_m": _POSITIVE, "scale_max_m": _POSITIVE, "vertical_factor": _POSITIVE,
              "cold_epochs": _COUNT0, "cold_factor": _POSITIVE, "loss_probability": _UNIT,
              "cohort_size": _COUNT0, "cohort_epochs": _COUNT0, "velocity_sigma_mps": _NONNEG,
              "correlation_s": _NONNEG},
    "links": {"radius_m": _POSITIVE, "max_neighbours": _COUNT, "min_quality": _UNIT,
              "max_age_s": {**_POSITIVE, "allow_inf": True}, "rssi_1m_dbm": {},
              "path_loss_exponent": _POSITIVE, "shadowing_db": _NONNEG, "sensitivity_dbm": {},
              "rssi_floor_dbm": {}, "rssi_ceiling_dbm": {}, "alpha": _UNIT,
              "prr_window": _COUNT},
    "ranging": {"sigma0_m": _POSITIVE, "slope": _NONNEG, "bias_sigma_m": _NONNEG,
                "scale_sigma": _NONNEG, "nlos_probability": _UNIT, "nlos_mean_m": _NONNEG},
    "adversary": {"fraction": _UNIT, "spoof_box_m": _NONNEG, "claimed_sigma_m": _POSITIVE,
                  "range_bias_m": _NONNEG, "collusion_offset_m": _NONNEG,
                  "drift_m_per_epoch": _NONNEG, "on_epochs": _COUNT, "off_epochs": _COUNT0,
                  "report_sigma_m": _POSITIVE, "drift_mps": _NONNEG, "jump_m": _NONNEG},
}


class World(_Section):
    """n_uavs UAVs in the cube [0, box_m]^3 for ``epochs`` epochs of ``dt_s`` seconds."""

    n_uavs: int = 10
    box_m: float = 50.0
    epochs: int = 30
    dt_s: float = 1.0


class Motion(_Section):
    """Bounded random walk: v0 ~ N(0, init_speed_sigma^2) clipped to +-init_speed_clip; each
    epoch v += N(0, accel_sigma^2), v clipped to +-speed_clip, p += v dt, reflect at the walls."""

    init_speed_sigma_mps: float = 1.0
    init_speed_clip_mps: float = 2.0
    accel_sigma_mps: float = 0.2
    speed_clip_mps: float = 3.0


class Fixes(_Section):
    """Local fixes: truth + N(0, diag(s^2, s^2, (vertical_factor s)^2)), s ~ U(scale_min,
    scale_max) per UAV and run, reported with exactly that covariance.

    Cold start (epochs < cold_epochs): s is multiplied by cold_factor (noise and covariance), and
    the fix is marked low-confidence when ``cold_low_confidence`` (Algorithm 2 then inflates it by
    gamma_boot). From cold_epochs on, each fix is missing with ``loss_probability``. A cohort of
    ``cohort_size`` UAVs (chosen per run) has no fix at all before ``cohort_epochs``. The state
    before epoch 0 is truth + N(0, s^2) per axis with covariance diag(s^2, s^2, (1.5 s)^2).

    ``velocity_sigma_mps`` > 0 adds an onboard velocity sensor (not in the published setup):
    every epoch each UAV measures its true velocity + N(0, velocity_sigma_mps^2) per axis and
    reports that covariance; 0 (published) means no sensor.

    ``correlation_s`` > 0 (not in the published setup, 0 = white as published) makes each
    axis's fix error a first-order Gauss-Markov process with that time constant and the same
    stationary sigma: z(t) = phi z(t-1) + sqrt(1 - phi^2) n(t), phi = exp(-dt / tau), error
    = s z. The cold-start window is a separate such process, independent of the errors after it
    (a receiver that has just acquired errs differently); the reported covariance stays what
    the receiver claims (white).
    """

    def _more(self) -> None:
        _num("fixes.scale_max_m", self.scale_max_m, low=self.scale_min_m)
        _check(isinstance(self.cold_low_confidence, bool), "fixes.cold_low_confidence",
               self.cold_low_confidence, "true or false")

    scale_min_m: float = 0.8
    scale_max_m: float = 4.0
    vertical_factor: float = 1.5
    cold_epochs: int = 10
    cold_factor: float = 4.0
    cold_low_confidence: bool = True
    loss_probability: float = 0.05
    cohort_size: int = 0
    cohort_epochs: int = 10
    velocity_sigma_mps: float = OFF
    correlation_s: float = OFF


class Links(_Section):
    """Neighbour discovery and link quality.

    Every other UAV within ``radius_m`` (true distance) is heard. ``model = "linear"`` (published):
    q = max(0, 1 - d / radius_m), every message arrives. ``model = "rssi"``: a log-distance RSSI,
    rssi = rssi_1m_dbm - 10 path_loss_exponent log10(d / 1 m) + N(0, shadowing_db^2); a message
    arrives when rssi >= sensitivity_dbm; q = q_rssi^alpha PRR^(1 - alpha) (eq. 3) with q_rssi
    the linear map between rssi_floor_dbm and rssi_ceiling_dbm and PRR counted over the last
    prr_window epochs. The node keeps the best ``max_neighbours`` with q >= min_quality and drops
    messages older than max_age_s.
    """

    def _more(self) -> None:
        _check(self.model in ("linear", "rssi"), "links.model", self.model, '"linear" or "rssi"')
        _check(self.rssi_ceiling_dbm > self.rssi_floor_dbm, "links.rssi_ceiling_dbm",
               self.rssi_ceiling_dbm, f"> links.rssi_floor_dbm ({self.rssi_floor_dbm})")

    radius_m: float = 20.0
    model: str = "linear"
    max_neighbours: int = 6
    min_quality: float = 0.0
    max_age_s: float = 1.5
    rssi_1m_dbm: float = -40.0
    path_loss_exponent: float = 2.2
    shadowing_db: float = 3.0
    sensitivity_dbm: float = -88.0
    rssi_floor_dbm: float = -95.0
    rssi_ceiling_dbm: float = -45.0
    alpha: float = 0.5
    prr_window: int = 10


class Ranging(_Section):
    """Measured range d + N(0, sigma_d^2), sigma_d = sigma0_m + slope * d, drawn separately for
    i->j and j->i; a negative draw is clipped to 0 m (published). Real UWB links err in ways
    the published model leaves out, each off by default (sim/world.py):

    - ``bias_sigma_m``: a constant offset b_ij ~ N(0, bias_sigma_m^2) per ordered link, drawn
      per run (clock and antenna-delay errors);
    - ``scale_sigma``: range = (1 + s_ij) d with s_ij ~ N(0, scale_sigma^2) per ordered link
      per run (clock-rate error);
    - ``nlos_probability``, ``nlos_mean_m``: with that probability a range gets a positive
      excess ~ Exp(nlos_mean_m) (a blocked direct path).

    The sigma a range is reported with stays sigma_d: the receiver does not know these."""

    def _more(self) -> None:
        _check((self.nlos_probability > 0.0) == (self.nlos_mean_m > 0.0), "ranging.nlos_mean_m",
               self.nlos_mean_m, "> 0 exactly when ranging.nlos_probability is (an excess "
               "needs a size, and a size without a probability does nothing)")

    sigma0_m: float = 0.5
    slope: float = 0.02
    bias_sigma_m: float = OFF
    scale_sigma: float = OFF
    nlos_probability: float = OFF
    nlos_mean_m: float = OFF


class Adversary(_Section):
    """round(fraction * n_uavs) malicious UAVs, chosen uniformly per run, running ``attack``
    (one of ATTACKS; each model and the parameters it reads are documented in sim/adversary.py).
    ``spoofing`` (published): each epoch each broadcasts truth + U(-spoof_box_m, spoof_box_m) per
    axis (a fresh draw) and no covariance. The attacks of OWN_FIX_ATTACKS spoof or jam the own
    fixes of round(fraction * n_uavs) honest victims instead (``drift_mps``, ``jump_m``).
    ``unheard`` (a yardstick, not an attack): nobody hears or ranges the malicious UAVs, and the
    centralized presets get none of their fixes, so the honest UAVs run as if the liars were not
    there (the loss of the liars' information without their lies; ``fg-refine compare``'s
    ``attack_*_unheard`` rows)."""

    def _more(self) -> None:
        _check(self.attack in ATTACKS, "adversary.attack", self.attack,
               "one of " + ", ".join(ATTACKS))
        _check(isinstance(self.unheard, bool), "adversary.unheard", self.unheard,
               "true or false")

    fraction: float = 0.2
    attack: str = "spoofing"
    unheard: bool = False
    spoof_box_m: float = 20.0
    claimed_sigma_m: float = 0.05
    range_bias_m: float = 5.0
    collusion_offset_m: float = 15.0
    drift_m_per_epoch: float = 0.3
    on_epochs: int = 5
    off_epochs: int = 5
    report_sigma_m: float = 1.0
    drift_mps: float = 1.0
    jump_m: float = 30.0


#: Node options that a scenario sets in [links] (and the epoch length, from [world]).
_LINK_KEYS = ("max_neighbours", "min_quality", "max_age_s")


def _refine_keys() -> dict[str, tuple[str, str, Any]]:
    """Every [refine] override key -> (part, field, type), generated from fg_refine's configs:
    RefineConfig fields by name, TrustConfig fields as ``trust_<field>``, IntegrityConfig fields
    as ``integrity_<field>``, NodeConfig fields by name (less the [links] ones),
    ``motion_model`` (the motion model's kind) and each motion model's parameters by name (less
    default_dt_s, which is [world] dt_s)."""
    import fg_refine as fr

    keys: dict[str, tuple[str, str, Any]] = {}
    for part, klass, prefix, skip in (
            ("refine", fr.RefineConfig, "", ()), ("trust", fr.TrustConfig, "trust_", ("enabled",)),
            ("integrity", fr.IntegrityConfig, "integrity_", ()),
            ("node", fr.NodeConfig, "", ("refine", "trust", "motion", "integrity",
                                         *_LINK_KEYS))):
        hints = get_type_hints(klass)
        for f in fields(klass):
            if f.name not in skip:
                keys[prefix + f.name] = (part, f.name, hints[f.name])
    keys["motion_model"] = ("motion", "kind", str)
    for model in fr.MOTION_MODELS.values():
        hints = get_type_hints(model)
        for f in fields(model):
            if f.name != "default_dt_s":
                keys[f.name] = ("motion", f.name, hints[f.name])
    return keys


REFINE_KEYS = _refine_keys()


def _check_type(key: str, value: Any, hint: Any) -> Any:
    """A TOML value for a config field of type ``hint`` (TOML integers where floats go)."""
    kinds = get_args(hint) or (hint,)
    if isinstance(value, bool):
        _check(bool in kinds, key, value, f"of type {hint}")
        return value
    if isinstance(value, int) and float in kinds and int not in kinds:
        return float(value)
    _check(isinstance(value, tuple(k for k in kinds if isinstance(k, type))), key, value,
           f"of type {getattr(hint, '__name__', hint)}")
    return value


def _refine_post_init(self) -> None:
    _check(self.preset in PRESETS, "refine.preset", self.preset, "one of " + ", ".join(PRESETS))
    _check(isinstance(self.trust, bool), "refine.trust", self.trust, "true or false")
    if self.preset in NODELESS_PRESETS:
        _refuse_node_keys(self)
    for key, (_, _, hint) in REFINE_KEYS.items():
        value = getattr(self, key)
        if value is not None:
            object.__setattr__(self, key, _check_type(f"refine.{key}", value, hint))
    try:
        self.node_config(Links(), 1.0)
    except FgRefineError as exc:
        raise ScenarioError(f"refine: {exc}") from None


def _refuse_node_keys(self) -> None:
    """The centre and the joint node run no fg_refine.NodeConfig: a [refine] key of that node is
    an error naming it."""
    given = [key for key in REFINE_KEYS if getattr(self, key) is not None]
    if not self.trust:
        given.insert(0, "trust")
    if given:
        raise ScenarioError(
            f"refine.{given[0]} is an option of the per-UAV node (fg_refine.NodeConfig); "
            f"preset {self.preset!r} runs none (it weighs every range itself: leave it out)")


def _centralized_config(self, accel_sigma_mps2: float, speed_sigma_mps: float,
                        fix_correlation_s: float = 0.0):
    """The centre's models (fg_refine.CentralizedConfig) for a centralized preset, given the
    platform's motion (sim.run derives both from the world) and the fixes' error correlation
    time (the world's: the reference knows the model), the smoother for centralized-smoother,
    each UAV's own view for the others (CENTRALIZED_VIEW)."""
    import fg_refine as fr

    return fr.CentralizedConfig(accel_sigma_mps2=accel_sigma_mps2,
                                speed_sigma_mps=speed_sigma_mps,
                                fix_correlation_s=fix_correlation_s,
                                smoother=self.preset == "centralized-smoother",
                                view=CENTRALIZED_VIEW[self.preset])


def _joint_config(self, accel_sigma_mps2: float, speed_sigma_mps: float, links: Links,
                  speed_limit_mps: float):
    """The joint node's models (fg_refine.JointConfig) for preset ``joint``: the platform's
    motion (sim.run derives sigma_a from the world, as for the centre), the world's spread of
    initial speeds, the [links] budget as its slots, and the platform's RMS speed from its
    per-axis speed limit (a velocity spread evenly within it: the limit over sqrt(3)). It
    reads none of the world's sensor-error parameters: each fix stream's correlation is
    estimated online."""
    import fg_refine as fr

    return fr.JointConfig(accel_sigma_mps2=accel_sigma_mps2, speed_sigma_mps=speed_sigma_mps,
                          slots=links.max_neighbours,
                          platform_speed_mps=speed_limit_mps / math.sqrt(3.0))


def _node_config(self, links: Links, dt_s: float):
    """The NodeConfig every honest UAV runs: the preset with this section's overrides, trust
    on or off, the [links] budget, quality floor and message age, and the epoch length."""
    import fg_refine as fr

    base = fr.NodeConfig.paper() if self.preset == "paper" else fr.NodeConfig()
    parts: dict[str, dict[str, Any]] = {"refine": {}, "trust": {}, "integrity": {}, "node": {},
                                        "motion": {}}
    for key, (part, name, _) in REFINE_KEYS.items():
        if getattr(self, key) is not None:
            parts[part][name] = getattr(self, key)
    if self.trust:
        trust = base.trust.replace(**parts["trust"])
    else:
        extra = sorted(set(parts["trust"]) - {"weight_rule"})
        if extra:
            raise ScenarioError(f"refine.trust_{extra[0]} does nothing with trust = false")
        trust = fr.TrustConfig.disabled(parts["trust"].get("weight_rule",
                                                           base.trust.weight_rule))
    return base.replace(refine=base.refine.replace(**parts["refine"]), trust=trust,
                        integrity=base.integrity.replace(**parts["integrity"]),
                        motion=_motion(base.motion, parts["motion"], dt_s),
                        max_neighbours=links.max_neighbours, min_quality=links.min_quality,
                        max_age_s=links.max_age_s, **parts["node"])


def _motion(base, params: dict[str, Any], dt_s: float):
    """The preset's motion model, or the one ``params["kind"]`` names, with params applied."""
    import fg_refine as fr

    kind = params.pop("kind", base.kind)
    _check(kind in fr.MOTION_MODELS, "refine.motion_model", kind,
           "one of " + ", ".join(fr.MOTION_MODELS))
    klass = fr.MOTION_MODELS[kind]
    own = {f.name for f in fields(klass)}
    for name in params:
        _check(name in own, f"refine.{name}", params[name],
               f"left out: it is not a parameter of motion_model {kind!r}")
    if "default_dt_s" in own:
        params = {**params, "default_dt_s": dt_s}
    return (base if type(base) is klass else klass()).replace(**params)


_REFINE_DOC = """The estimator every UAV runs: ``preset`` (``paper`` or ``default``) and whether
    trust (Algorithm 3) is on; ``trust = false`` is the "no trust" arm (omega = q, or 1 with the
    gate weight rule). Every other key overrides the preset's value of one fg_refine option; the
    keys are generated from the config dataclasses (``REFINE_KEYS``): RefineConfig fields by
    name (``kernel``, ``fusion``, ...), TrustConfig fields as ``trust_<field>``
    (``trust_flag_rule``, ``trust_lam``, ...), IntegrityConfig fields as ``integrity_<field>``
    (``integrity_enabled``, ``integrity_window_epochs``, ...), NodeConfig fields by name
    (``gamma_boot``, ``select_unflagged``, ...), ``motion_model`` (``static``, ``random_walk`` or
    ``constant_velocity``) and the motion model's parameters (``gamma_loss``,
    ``process_speed_mps``, ``loss_speed_mps``, ``speed_sigma_mps``, ``accel_sigma_mps2``).
    A key left out takes the preset's value; a value fg_refine refuses (out of range, or a knob
    that does nothing in the resulting configuration) is an error naming it."""

Refine = make_dataclass(
    "Refine",
    [("preset", str, field(default="paper")), ("trust", bool, field(default=True))]
    + [(key, hint | None, field(default=None)) for key, (_, _, hint) in REFINE_KEYS.items()],
    frozen=True,
    namespace={"__post_init__": _refine_post_init, "node_config": _node_config,
               "centralized_config": _centralized_config, "joint_config": _joint_config,
               "__module__": __name__, "__doc__": _REFINE_DOC})


_SECTIONS = {"world": World, "motion": Motion, "fixes": Fixes, "links": Links,
             "ranging": Ranging, "adversary": Adversary, "refine": Refine}


@dataclass(frozen=True)
class Scenario:
    """One simulated world and estimator; defaults are the published setup."""

    world: World = field(default_factory=World)
    motion: Motion = field(default_factory=Motion)
    fixes: Fixes = field(default_factory=Fixes)
    links: Links = field(default_factory=Links)
    ranging: Ranging = field(default_factory=Ranging)
    adversary: Adversary = field(default_factory=Adversary)
    refine: Refine = field(default_factory=Refine)

    def __post_init__(self) -> None:
        n, f = self.world.n_uavs, self.adversary.fraction
        if self.adversary.attack not in OWN_FIX_ATTACKS and int(round(f * n)) >= n:
            raise ScenarioError(f"adversary.fraction = {f!r} makes all {n} UAVs malicious: no "
                                "honest UAV is left to measure; use a fraction below "
                                f"{(n - 0.5) / n:.3g}")

    @classmethod
    def paper(cls) -> Scenario:
        """The published setup (experiment 1's world: 10 UAVs, 20 % spoofers, paper preset)."""
        return cls()

    def with_(self, **changes: dict[str, Any]) -> Scenario:
        """A copy with some keys of some sections changed: ``s.with_(world={"n_uavs": 50})``."""
        return Scenario.from_dict({**self.to_dict(), **{
            name: {**asdict(getattr(self, name)), **values} for name, values in changes.items()
        }}, source="with_()")

    def with_trust(self, on: bool) -> Scenario:
        """The trust arm (``on``) or the no-trust arm of this scenario: the latter turns trust
        off and drops the trust overrides that then do nothing (all but the weight rule)."""
        if on:
            return self.with_(refine={"trust": True})
        cleared = {key: None for key, (part, name, _) in REFINE_KEYS.items()
                   if part == "trust" and name != "weight_rule"}
        return self.with_(refine={"trust": False, **cleared})

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {name: asdict(getattr(self, name)) for name in _SECTIONS}

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "scenario") -> Scenario:
        """Build from {section: {key: value}}; unknown sections or keys are errors naming them."""
        if not isinstance(data, dict):
            raise ScenarioError(f"{source}: expected tables of keys, got {data!r}")
        sections = {}
        for name, table in data.items():
            if name not in _SECTIONS:
                raise ScenarioError(
                    f"{source}: unknown section [{name}]; sections are {', '.join(_SECTIONS)}"
                )
            if not isinstance(table, dict):
                raise ScenarioError(f"{source}: [{name}] must be a table, got {table!r}")
            klass = _SECTIONS[name]
            hints = get_type_hints(klass)
            known = {f.name for f in fields(klass)}
            for key, value in table.items():
                if key not in known:
                    raise ScenarioError(f"{source}: unknown key {name}.{key}; "
                                        f"[{name}] has {', '.join(sorted(known))}")
                # TOML integers are fine where a float is expected
                if hints.get(key) is float and isinstance(value, int) \
                        and not isinstance(value, bool):
                    table = {**table, key: float(value)}
            try:
                sections[name] = klass(**table)
            except ScenarioError as exc:
                raise ScenarioError(f"{source}: {exc}") from None
        return cls(**sections)

    @classmethod
    def load(cls, path: str | Path) -> Scenario:
        """Read a TOML file; keys left out take the published values."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ScenarioError(f"cannot read scenario file {path}: {exc.strerror}") from None
        except UnicodeDecodeError:
            raise ScenarioError(f"{path}: not a text file (a scenario is TOML in UTF-8)") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
        return cls.from_dict(data, source=str(path))

    def dumps(self) -> str:
        """This scenario as TOML text (every key, so the file documents the whole setup)."""
        lines: list[str] = []
        for name in _SECTIONS:
            lines.append(f"[{name}]")
            for key, value in asdict(getattr(self, name)).items():
                if value is None:  # a [refine] key left to the preset
                    continue
                lines.append(f"{key} = {_toml_value(value)}")
            lines.append("")
        return "\n".join(lines)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.dumps(), encoding="utf-8")


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise TypeError(f"cannot write {value!r} to TOML")


