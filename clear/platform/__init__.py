"""Distributed platform: Ray cluster connection and the pool of simulator actors.

Simulators and the learner run on different nodes, routed by Ray custom resource tags; this package
hides that placement (and simulator crashes) behind a batched, gymnasium-like interface.
"""

from clear.platform.cluster import ClusterConfig, connect, shutdown
from clear.platform.sim_pool import (
    LostEpisode,
    MissingExpertError,
    SimPoolConfig,
    SimulatorActor,
    SimulatorHost,
    SimulatorPool,
    SimulatorUnavailable,
    StepBatch,
    derive_seed,
)

__all__ = [
    "ClusterConfig",
    "LostEpisode",
    "MissingExpertError",
    "SimPoolConfig",
    "SimulatorActor",
    "SimulatorHost",
    "SimulatorPool",
    "SimulatorUnavailable",
    "StepBatch",
    "connect",
    "derive_seed",
    "shutdown",
]
