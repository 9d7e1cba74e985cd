"""The serial single-process PPO trainer for any gymnasium Box env (tests, debugging, the SB3 benchmark).

CleanRL's ``ppo_continuous_action.py`` in one function: ``MLPActorCritic`` acting on a
``SyncVectorEnv``, T steps per env into the ``RolloutBuffer``, GAE, then the same ``ppo_update`` the
distributed learner (``clear.rl.learner``) runs.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from clear.config import ConfigError
from clear.models.actor_critic import MLPActorCritic
from clear.rl.buffer import RolloutBuffer
from clear.rl.ppo import PPOConfig, learning_rate, ppo_update

log = logging.getLogger(__name__)


@dataclass
class TrainHistory:
    """What ``train_gym`` returns."""

    agent: MLPActorCritic
    updates: list[dict[str, float]] = field(default_factory=list)  # per update: diagnostics, SPS, global_step
    episodes: list[tuple[int, float, int]] = field(default_factory=list)  # (global_step, return, length)

    def mean_return(self, last: int = 10) -> float:
        """Mean undiscounted return of the last ``last`` finished episodes (nan if none)."""
        returns = [ret for _, ret, _ in self.episodes[-last:]]
        return float(np.mean(returns)) if returns else float("nan")


def train_gym(
    env_id: str,
    config: PPOConfig,
    total_timesteps: int,
    num_envs: int = 4,
    seed: int = 0,
    hidden: int = 64,
    reward_scale: float = 1.0,
    env_kwargs: dict | None = None,
) -> TrainHistory:
    """Train ``MLPActorCritic`` with PPO on a gymnasium Box env, serially in this process.

    ``config.total_batch`` is the rollout size (T = total_batch / num_envs steps per env); the run does
    ``ceil(total_timesteps / total_batch)`` updates: like stable-baselines3, it collects until it has at
    least ``total_timesteps`` steps (a floor did one update fewer than SB3 at 100k steps of 1,024).
    Rewards are multiplied by ``reward_scale`` for learning only (recorded episode returns are unscaled).
    Episodes are auto-reset in the same step (``AutoresetMode.SAME_STEP``) so truncated episodes bootstrap
    from their true final observation.
    """
    config.validate()
    if config.total_batch % num_envs:
        raise ConfigError(f"config key 'total_batch': {config.total_batch} must be divisible by num_envs {num_envs}")
    num_steps = config.total_batch // num_envs
    if total_timesteps < 1:
        raise ValueError(f"total_timesteps must be at least 1, got {total_timesteps}")
    num_updates = -(-total_timesteps // config.total_batch)

    torch.manual_seed(seed)
    envs = gym.vector.SyncVectorEnv(
        [lambda: gym.make(env_id, **(env_kwargs or {})) for _ in range(num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    if not isinstance(envs.single_action_space, gym.spaces.Box):
        raise ValueError(f"{env_id}: train_gym needs a Box action space, got {envs.single_action_space}")
    if envs.single_observation_space.shape is None:
        raise ValueError(f"{env_id}: train_gym needs a fixed-shape observation space")
    obs_dim = int(np.prod(envs.single_observation_space.shape))
    act_dim = int(np.prod(envs.single_action_space.shape))
    low, high = envs.single_action_space.low, envs.single_action_space.high

    agent = MLPActorCritic(obs_dim, act_dim, hidden)
    optimizer = torch.optim.Adam(agent.parameters(), lr=config.lr, eps=1e-5)
    buffer = RolloutBuffer(num_steps, num_envs, (obs_dim,), act_dim)
    generator = torch.Generator().manual_seed(seed)
    history = TrainHistory(agent=agent)

    def as_obs(x: np.ndarray) -> Tensor:
        return torch.as_tensor(np.asarray(x, dtype=np.float32)).reshape(-1, obs_dim)

    next_obs = as_obs(envs.reset(seed=seed)[0])
    envs.action_space.seed(seed)
    episode_return, episode_length = np.zeros(num_envs), np.zeros(num_envs, dtype=int)
    global_step, start = 0, time.perf_counter()
    try:
        for update in range(num_updates):
            optimizer.param_groups[0]["lr"] = learning_rate(config, update, num_updates)
            buffer.reset()
            for step in range(num_steps):
                global_step += num_envs
                obs = next_obs
                with torch.no_grad():
                    action, logprob, _, value = agent.get_action_and_value(obs)
                env_action = np.clip(action.numpy().reshape(num_envs, *low.shape), low, high)
                raw_next, reward, terminated, truncated, info = envs.step(env_action)
                buffer.add(
                    obs,
                    action,
                    logprob,
                    value,
                    torch.as_tensor(reward * reward_scale),
                    torch.as_tensor(terminated),
                    torch.as_tensor(truncated),
                )
                if truncated.any():
                    final_obs = as_obs(np.stack(info["final_obs"][truncated]))
                    with torch.no_grad():
                        buffer.set_final_values(step, torch.as_tensor(truncated), agent.get_value(final_obs))
                next_obs = as_obs(raw_next)

                episode_return += reward
                episode_length += 1
                for env in np.flatnonzero(terminated | truncated):
                    history.episodes.append((global_step, float(episode_return[env]), int(episode_length[env])))
                    episode_return[env], episode_length[env] = 0.0, 0

            with torch.no_grad():
                last_values = agent.get_value(next_obs)
            batch = buffer.finish(last_values, config.gamma, config.gae_lambda)
            stats = ppo_update(agent, optimizer, batch, config, generator=generator)

            sps = global_step / (time.perf_counter() - start)
            stats.update(global_step=float(global_step), sps=sps, mean_return=history.mean_return(10))
            history.updates.append(stats)
            log.info(
                "update %d/%d step %d SPS %.0f return(last 10) %.1f approx_kl %.4f clipfrac %.3f ev %.3f",
                update + 1,
                num_updates,
                global_step,
                sps,
                stats["mean_return"],
                stats["approx_kl"],
                stats["clipfrac"],
                stats["explained_variance"],
            )
    finally:
        envs.close()
    return history
