"""The rollout engine: simulator pools and what drives envs with a policy through them.

Sample Factory's sampler package is the model: one module per role.
- ``sim_host`` / ``sim_pool``: K envs in a sim-tagged Ray actor, and the pool of them (crash recovery in
  ``sim_recovery``, the env-to-actor arrangement in ``pool_layout``, one step's rows in ``step_batch``);
- ``local_pool``: the same interface in-process, no Ray (unit tests, laptop evaluation);
- ``stepper``: the one submit / wait / collect loop over either pool (synchronous or completion-driven);
- ``episode_runner``: a queue of (suite, route, seed) jobs driven to completion, each an ``EpisodeResult``
  (``episode_result``); ``preemption``: what a lost spot node means for a rollout.

PPO's collector (T steps per env into the rollout buffer, GAE) is ``clear.rl.collector``: it belongs to
the PPO story and builds on the stepper here.

Nothing here imports the run store, tracking or the stages: they build on this package.
"""

from clear.rollout.local_pool import LocalSimulatorPool, Pool, build_pool
from clear.rollout.sim_host import (
    EnvsNotReset,
    EpisodeFinished,
    MissingExpertError,
    SimulatorActor,
    SimulatorHost,
    derive_seed,
)
from clear.rollout.sim_pool import SimPoolConfig, SimulatorPool
from clear.rollout.sim_recovery import SimulatorUnavailable
from clear.rollout.step_batch import LostEpisode, StepBatch

__all__ = [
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
    "derive_seed",
]
