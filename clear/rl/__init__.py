"""PPO for CLEAR: GAE, rollout storage, the CleanRL-style update, the collector, the finetune learner, a serial
gymnasium trainer. The actor-critics they train are models (``clear.models``)."""

from clear.rl.buffer import Batch, RolloutBuffer, map_obs
from clear.rl.gae import compute_gae, successor_values
from clear.rl.gym_trainer import TrainHistory, train_gym
from clear.rl.ppo import (
    ActorCritic,
    PPOConfig,
    approx_kl,
    clip_fraction,
    clipped_surrogate_loss,
    explained_variance,
    learning_rate,
    ppo_update,
    value_loss,
)

__all__ = [
    "ActorCritic",
    "Batch",
    "PPOConfig",
    "RolloutBuffer",
    "TrainHistory",
    "approx_kl",
    "clip_fraction",
    "clipped_surrogate_loss",
    "compute_gae",
    "explained_variance",
    "learning_rate",
    "map_obs",
    "ppo_update",
    "successor_values",
    "train_gym",
    "value_loss",
]
