"""sim: the simulated swarm world that feeds fg_refine (truth motion, local fixes, links and
ranging, adversaries, message exchange) and the run loop that yields tidy tables."""

from .adversary import ATTACK_MODELS, Spoofing, make_attack
from .run import (
    BACKENDS,
    COLUMNS,
    check_backend,
    check_footprint,
    footprint,
    frame_of,
    node_config,
    run,
    run_many_arrays,
    run_many_lockstep,
)
from .scenario import (
    ATTACKS,
    CENTRALIZED_PRESETS,
    NODELESS_PRESETS,
    PRESETS,
    Adversary,
    Fixes,
    Links,
    Motion,
    Ranging,
    Refine,
    Scenario,
    ScenarioError,
    World,
)
from .world import STREAMS, streams

__all__ = [
    "ATTACKS",
    "ATTACK_MODELS",
    "BACKENDS",
    "Spoofing",
    "make_attack",
    "COLUMNS",
    "PRESETS",
    "CENTRALIZED_PRESETS",
    "NODELESS_PRESETS",
    "STREAMS",
    "Adversary",
    "Fixes",
    "Links",
    "Motion",
    "Ranging",
    "Refine",
    "Scenario",
    "ScenarioError",
    "World",
    "node_config",
    "footprint",
    "check_footprint",
    "check_backend",
    "run",
    "run_many_arrays",
    "run_many_lockstep",
    "frame_of",
    "streams",
]
