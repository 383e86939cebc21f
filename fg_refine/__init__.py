"""fg_refine: decentralized, uncertainty-aware 3D position refinement for UAV swarms.

Each UAV refines its own position with a small GTSAM factor graph: a prior from its local fix and
a range factor to each trusted neighbour's reported position (Alamleh and Pulatov, "Uncertainty-
Aware 3D Position Refinement for Multi-UAV Systems"). All distances are metres, covariances m^2,
times seconds.

    >>> import numpy as np, fg_refine as fr
    >>> prior = fr.Prior([10.0, 5.0, 20.0], np.diag([4.0, 4.0, 9.0]))
    >>> nbs = [fr.Neighbour(1, [20.0, 5.0, 20.0], 9.0, 0.5)]
    >>> state = fr.refine_uav(prior, nbs)
    >>> bool(state.position[0] > 10.0)
    True
"""

from . import motion
from .batch import refine_batch
from .config import (
    COVARIANCE_RULES,
    KERNELS,
    MOTION_MODELS,
    CentralizedConfig,
    ConstantVelocity,
    IntegrityConfig,
    JointConfig,
    NodeConfig,
    RandomWalk,
    RefineConfig,
    Static,
    TrustConfig,
)
from .errors import FgRefineError
from .joint import FixTrack, JointSwarm
from .links import (
    PrrWindow,
    distance_quality,
    link_quality,
    rssi_quality,
    select_neighbours,
)
from .motion import fuse_with_prediction
from .multilat import multilaterate
from .node import MODES, Candidates, NodeStep, SwarmNodes, SwarmStep, UavNode
from .planar import PlanarConfig, PlanarEstimate, PlanarNode
from .refine import refine_uav
from .trust import TrustTracker, TrustUpdate
from .types import Neighbour, NeighbourId, Prior, RefinedState, Velocity

__version__ = "0.1.0"

__all__ = [
    "COVARIANCE_RULES",
    "KERNELS",
    "MODES",
    "MOTION_MODELS",
    "Candidates",
    "CentralizedConfig",
    "CentralizedSwarm",
    "JointConfig",
    "JointSwarm",
    "FixTrack",
    "ConstantVelocity",
    "FgRefineError",
    "IntegrityConfig",
    "Neighbour",
    "NeighbourId",
    "NodeConfig",
    "NodeStep",
    "PlanarConfig",
    "PlanarEstimate",
    "PlanarNode",
    "Prior",
    "PrrWindow",
    "RandomWalk",
    "RefineConfig",
    "RefinedState",
    "Static",
    "SwarmNodes",
    "SwarmStep",
    "TrustConfig",
    "TrustTracker",
    "TrustUpdate",
    "UavNode",
    "Velocity",
    "distance_quality",
    "fuse_with_prediction",
    "link_quality",
    "motion",
    "multilaterate",
    "refine_batch",
    "refine_uav",
    "rssi_quality",
    "select_neighbours",
]


def __getattr__(name: str):
    """fg_refine.CentralizedSwarm loads GTSAM on first use (simulation workers that run nodes
    with the batched engine start without it)."""
    if name == "CentralizedSwarm":
        from .centralized import CentralizedSwarm

        return CentralizedSwarm
    raise AttributeError(f"module 'fg_refine' has no attribute {name!r}")
