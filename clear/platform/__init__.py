"""Distributed platform: Ray cluster connection, the simulator pools and the rollout engine on them.

Simulators and the learner run on different nodes, routed by Ray custom resource tags; the Ray pool hides
that placement (and simulator crashes) behind a batched, gymnasium-like interface, which the in-process
pool (no Ray) shares. The stepper drives either pool; the PPO collector (``sampler``) and the episode
runner consume it.
"""

from clear.platform.cluster import ClusterConfig, connect, shutdown
from clear.platform.local_pool import LocalSimulatorPool, Pool, build_pool
from clear.platform.sim_host import (
    EnvsNotReset,
    EpisodeFinished,
    MissingExpertError,
    SimulatorActor,
    SimulatorHost,
    derive_seed,
)
from clear.platform.sim_pool import SimPoolConfig, SimulatorPool
from clear.platform.sim_recovery import SimulatorUnavailable
from clear.platform.step_batch import LostEpisode, StepBatch

__all__ = [
    "ClusterConfig",
    "EnvsNotReset",
    "EpisodeFinished",
    "LocalSimulatorPool",
    "LostEpisode",
    "MissingExpertError",
    "Pool",
    "SimPoolConfig",
    "SimulatorActor",
    "SimulatorHost",
    "SimulatorPool",
    "SimulatorUnavailable",
    "StepBatch",
    "build_pool",
    "connect",
    "derive_seed",
    "shutdown",
]
