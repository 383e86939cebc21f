"""A scenario: the typed, validated configuration of one simulated world and its estimator.

Sections (one dataclass each, and one TOML table each): ``world``, ``motion``, ``fixes``,
``links``, ``ranging``, ``adversary``, ``refine``. Every field defaults to the published setup
(paper-scenario.md), so ``Scenario()`` == ``Scenario.paper()`` and a TOML file only lists what it
changes. Units are in the field names (``_m`` metres, ``_s`` seconds, ``_mps`` m/s, ``_db`` dB).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, get_type_hints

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
    "PRESETS",
]

#: Adversary models the simulator knows (see sim/adversary.py for each model).
ATTACKS = ("spoofing", "covariance-lie", "range-enlarge", "range-reduce", "collusion", "drift",
           "on-off")
#: Refinement presets: the published method and this toolkit's default.
PRESETS = ("paper", "default")


class ScenarioError(FgRefineError):
    """A scenario value or file is invalid; the message names the key."""


def _check(cond: bool, key: str, value: Any, need: str) -> None:
    if not cond:
        raise ScenarioError(f"{key} must be {need}, got {value!r}")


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


@dataclass(frozen=True)
class World:
    """n_uavs UAVs in the cube [0, box_m]^3 for ``epochs`` epochs of ``dt_s`` seconds."""

    n_uavs: int = 10
    box_m: float = 50.0
    epochs: int = 30
    dt_s: float = 1.0

    def __post_init__(self) -> None:
        _num("world.n_uavs", self.n_uavs, low=1, integer=True)
        _num("world.box_m", self.box_m, low=0.0, low_open=True)
        _num("world.epochs", self.epochs, low=1, integer=True)
        _num("world.dt_s", self.dt_s, low=0.0, low_open=True)


@dataclass(frozen=True)
class Motion:
    """Bounded random walk: v0 ~ N(0, init_speed_sigma^2) clipped to +-init_speed_clip; each
    epoch v += N(0, accel_sigma^2), v clipped to +-speed_clip, p += v dt, reflect at the walls."""

    init_speed_sigma_mps: float = 1.0
    init_speed_clip_mps: float = 2.0
    accel_sigma_mps: float = 0.2
    speed_clip_mps: float = 3.0

    def __post_init__(self) -> None:
        for name in ("init_speed_sigma_mps", "init_speed_clip_mps", "accel_sigma_mps",
                     "speed_clip_mps"):
            _num(f"motion.{name}", getattr(self, name), low=0.0)


@dataclass(frozen=True)
class Fixes:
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
    """

    scale_min_m: float = 0.8
    scale_max_m: float = 4.0
    vertical_factor: float = 1.5
    cold_epochs: int = 10
    cold_factor: float = 4.0
    cold_low_confidence: bool = True
    loss_probability: float = 0.05
    cohort_size: int = 0
    cohort_epochs: int = 10
    velocity_sigma_mps: float = 0.0

    def __post_init__(self) -> None:
        _num("fixes.scale_min_m", self.scale_min_m, low=0.0, low_open=True)
        _num("fixes.scale_max_m", self.scale_max_m, low=self.scale_min_m)
        _num("fixes.vertical_factor", self.vertical_factor, low=0.0, low_open=True)
        _num("fixes.cold_epochs", self.cold_epochs, low=0, integer=True)
        _num("fixes.cold_factor", self.cold_factor, low=0.0, low_open=True)
        _check(isinstance(self.cold_low_confidence, bool), "fixes.cold_low_confidence",
               self.cold_low_confidence, "true or false")
        _num("fixes.loss_probability", self.loss_probability, low=0.0, high=1.0)
        _num("fixes.cohort_size", self.cohort_size, low=0, integer=True)
        _num("fixes.cohort_epochs", self.cohort_epochs, low=0, integer=True)
        _num("fixes.velocity_sigma_mps", self.velocity_sigma_mps, low=0.0)


@dataclass(frozen=True)
class Links:
    """Neighbour discovery and link quality.

    Every other UAV within ``radius_m`` (true distance) is heard. ``model = "linear"`` (published):
    q = max(0, 1 - d / radius_m), every message arrives. ``model = "rssi"``: a log-distance RSSI,
    rssi = rssi_1m_dbm - 10 path_loss_exponent log10(d / 1 m) + N(0, shadowing_db^2); a message
    arrives when rssi >= sensitivity_dbm; q = q_rssi^alpha PRR^(1 - alpha) (eq. 3) with q_rssi
    the linear map between rssi_floor_dbm and rssi_ceiling_dbm and PRR counted over the last
    prr_window epochs. The node keeps the best ``max_neighbours`` with q >= min_quality and drops
    messages older than max_age_s.
    """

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

    def __post_init__(self) -> None:
        _num("links.radius_m", self.radius_m, low=0.0, low_open=True)
        _check(self.model in ("linear", "rssi"), "links.model", self.model, '"linear" or "rssi"')
        _num("links.max_neighbours", self.max_neighbours, low=1, integer=True)
        _num("links.min_quality", self.min_quality, low=0.0, high=1.0)
        _num("links.max_age_s", self.max_age_s, low=0.0, low_open=True, allow_inf=True)
        _num("links.rssi_1m_dbm", self.rssi_1m_dbm)
        _num("links.path_loss_exponent", self.path_loss_exponent, low=0.0, low_open=True)
        _num("links.shadowing_db", self.shadowing_db, low=0.0)
        _num("links.sensitivity_dbm", self.sensitivity_dbm)
        _num("links.rssi_floor_dbm", self.rssi_floor_dbm)
        _num("links.rssi_ceiling_dbm", self.rssi_ceiling_dbm)
        _check(self.rssi_ceiling_dbm > self.rssi_floor_dbm, "links.rssi_ceiling_dbm",
               self.rssi_ceiling_dbm, f"> links.rssi_floor_dbm ({self.rssi_floor_dbm})")
        _num("links.alpha", self.alpha, low=0.0, high=1.0)
        _num("links.prr_window", self.prr_window, low=1, integer=True)


@dataclass(frozen=True)
class Ranging:
    """Measured range d + N(0, sigma_d^2), sigma_d = sigma0_m + slope * d, drawn separately for
    i->j and j->i; a negative draw is clipped to 0 m."""

    sigma0_m: float = 0.5
    slope: float = 0.02

    def __post_init__(self) -> None:
        _num("ranging.sigma0_m", self.sigma0_m, low=0.0, low_open=True)
        _num("ranging.slope", self.slope, low=0.0)


@dataclass(frozen=True)
class Adversary:
    """round(fraction * n_uavs) malicious UAVs, chosen uniformly per run, running ``attack``
    (one of ATTACKS; each model and the parameters it reads are documented in sim/adversary.py).
    ``spoofing`` (published): each epoch each broadcasts truth + U(-spoof_box_m, spoof_box_m) per
    axis (a fresh draw) and no covariance."""

    fraction: float = 0.2
    attack: str = "spoofing"
    spoof_box_m: float = 20.0
    claimed_sigma_m: float = 0.05
    range_bias_m: float = 5.0
    collusion_offset_m: float = 15.0
    drift_m_per_epoch: float = 0.3
    on_epochs: int = 5
    off_epochs: int = 5
    report_sigma_m: float = 1.0

    def __post_init__(self) -> None:
        _num("adversary.fraction", self.fraction, low=0.0, high=1.0)
        _check(self.attack in ATTACKS, "adversary.attack", self.attack,
               "one of " + ", ".join(ATTACKS))
        _num("adversary.spoof_box_m", self.spoof_box_m, low=0.0)
        _num("adversary.claimed_sigma_m", self.claimed_sigma_m, low=0.0, low_open=True)
        _num("adversary.range_bias_m", self.range_bias_m, low=0.0)
        _num("adversary.collusion_offset_m", self.collusion_offset_m, low=0.0)
        _num("adversary.drift_m_per_epoch", self.drift_m_per_epoch, low=0.0)
        _num("adversary.on_epochs", self.on_epochs, low=1, integer=True)
        _num("adversary.off_epochs", self.off_epochs, low=0, integer=True)
        _num("adversary.report_sigma_m", self.report_sigma_m, low=0.0, low_open=True)


@dataclass(frozen=True)
class Refine:
    """The estimator every UAV runs: ``preset`` (``paper`` or ``default``) and whether trust
    (Algorithm 3) is on; ``trust = false`` is the "no trust" arm (omega = q). The other keys,
    when given, override the preset's value of the same fg_refine option (empty strings and -1
    leave the preset's):

    - RefineConfig: ``kernel``, ``neighbour_uncertainty``, ``unreported_variance_m2``,
      ``fusion`` ("independent" or "covariance_intersection");
    - TrustConfig: ``residual_scale``, ``trust_flag_rule`` (flag_rule), ``trust_lambda`` (lam),
      ``trust_eta`` (eta), ``trust_initial`` (initial), ``trust_nis_eta``, ``trust_nis_limit``,
      ``trust_mean_limit`` (mean_limit; inf for off), ``trust_mean_floor_m`` (mean_floor_m);
    - NodeConfig: ``gamma_boot`` (>= 1), ``loss_prior``, ``loss_speed_mps``, ``process_speed_mps``,
      ``neighbour_speed_mps`` (m/s per axis), ``select_unflagged``, ``fuse_previous``
      ("true" or "false"), ``trust_reference`` ("fix" or "prior"), ``motion_model``
      ("random_walk" or "constant_velocity"), ``speed_sigma_mps`` (m/s),
      ``accel_sigma_mps2`` (m/s^2), ``outage_window`` (epochs, >= 0; 0 for off),
      ``outage_speed_mps`` (m/s), ``neighbour_covariance_scale`` (>= 1);
    - TrustConfig again: ``trust_weight_rule`` (weight_rule: "quality_score" or "gate").

    Values out of an option's own range are refused by fg_refine when the node is made."""

    preset: str = "paper"
    trust: bool = True
    kernel: str = ""
    neighbour_uncertainty: str = ""
    residual_scale: str = ""
    loss_prior: str = ""
    unreported_variance_m2: float = -1.0
    trust_lambda: float = -1.0
    trust_eta: float = -1.0
    trust_initial: float = -1.0
    trust_flag_rule: str = ""
    loss_speed_mps: float = -1.0
    select_unflagged: str = ""
    fuse_previous: str = ""
    trust_reference: str = ""
    process_speed_mps: float = -1.0
    neighbour_speed_mps: float = -1.0
    trust_nis_eta: float = -1.0
    trust_nis_limit: float = -1.0
    motion_model: str = ""
    speed_sigma_mps: float = -1.0
    accel_sigma_mps2: float = -1.0
    gamma_boot: float = -1.0
    trust_mean_limit: float = -1.0
    trust_mean_floor_m: float = -1.0
    fusion: str = ""
    outage_window: int = -1
    outage_speed_mps: float = -1.0
    trust_weight_rule: str = ""
    neighbour_covariance_scale: float = -1.0

    def __post_init__(self) -> None:
        from fg_refine.config import (
            FLAG_RULES,
            FUSIONS,
            KERNELS,
            MOTION_MODELS,
            NEIGHBOUR_UNCERTAINTY,
            RESIDUAL_SCALES,
            WEIGHT_RULES,
        )

        _check(isinstance(self.unreported_variance_m2, float | int)
               and not isinstance(self.unreported_variance_m2, bool)
               and (self.unreported_variance_m2 >= 0 or self.unreported_variance_m2 == -1.0),
               "refine.unreported_variance_m2", self.unreported_variance_m2,
               ">= 0 (or left out for the preset's)")
        for key, high in (("trust_lambda", math.inf), ("trust_eta", 1.0),
                          ("trust_initial", 1.0), ("trust_nis_eta", 1.0),
                          ("trust_nis_limit", math.inf), ("loss_speed_mps", math.inf),
                          ("process_speed_mps", math.inf), ("neighbour_speed_mps", math.inf),
                          ("speed_sigma_mps", math.inf), ("accel_sigma_mps2", math.inf),
                          ("trust_mean_limit", math.inf), ("trust_mean_floor_m", math.inf),
                          ("outage_speed_mps", math.inf)):
            value = getattr(self, key)
            ok = isinstance(value, float | int) and not isinstance(value, bool) and (
                value == -1.0 or 0.0 <= value <= high)
            _check(ok, f"refine.{key}", value, f"in [0, {high}] (or left out for the preset's)")
        for key in ("gamma_boot", "neighbour_covariance_scale"):
            value = getattr(self, key)
            _check(isinstance(value, float | int) and not isinstance(value, bool)
                   and (value >= 1.0 or value == -1.0), f"refine.{key}", value,
                   ">= 1 (or left out for the preset's)")
        _check(isinstance(self.outage_window, int) and not isinstance(self.outage_window, bool)
               and self.outage_window >= -1, "refine.outage_window", self.outage_window,
               "an integer >= 0 (or left out for the preset's)")
        _check(self.preset in PRESETS, "refine.preset", self.preset, "one of " + ", ".join(PRESETS))
        _check(isinstance(self.trust, bool), "refine.trust", self.trust, "true or false")
        for key, options in (("kernel", KERNELS), ("neighbour_uncertainty", NEIGHBOUR_UNCERTAINTY),
                             ("residual_scale", RESIDUAL_SCALES),
                             ("trust_flag_rule", FLAG_RULES),
                             ("select_unflagged", ("true", "false")),
                             ("fuse_previous", ("true", "false")),
                             ("trust_reference", ("fix", "prior")),
                             ("motion_model", MOTION_MODELS),
                             ("fusion", FUSIONS),
                             ("trust_weight_rule", WEIGHT_RULES),
                             ("loss_prior", ("scale", "motion"))):
            value = getattr(self, key)
            _check(value == "" or value in options, f"refine.{key}", value,
                   "one of " + ", ".join(options) + " (or left out for the preset's)")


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

    @classmethod
    def paper(cls) -> Scenario:
        """The published setup (experiment 1's world: 10 UAVs, 20 % spoofers, paper preset)."""
        return cls()

    def with_(self, **changes: dict[str, Any]) -> Scenario:
        """A copy with some keys of some sections changed: ``s.with_(world={"n_uavs": 50})``."""
        return Scenario.from_dict({**self.to_dict(), **{
            name: {**asdict(getattr(self, name)), **values} for name, values in changes.items()
        }}, source="with_()")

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
                if hints[key] is float and isinstance(value, int) and not isinstance(value, bool):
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


