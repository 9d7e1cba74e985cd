"""ppo_core's settings and variants, and one training run of each side (CLEAR's PPO, SB3's) with its
evaluation and learning curve.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from omegaconf import OmegaConf

from clear.benchmarking import core_seconds
from clear.rl import PPOConfig, train_gym

NAME = "ppo_core"
ROOT = Path(__file__).resolve().parents[1]
OUTPUT = ROOT / "results" / "benchmarks" / "ppo_core.json"
FINETUNE_YAML = ROOT / "pipelines" / "configs" / "finetune.yaml"
EVAL_SEED = 10_000
HIDDEN = 64
CURVE_BINS = 10
SB3_POLICY = {"net_arch": {"pi": [HIDDEN, HIDDEN], "vf": [HIDDEN, HIDDEN]}, "activation_fn": torch.nn.Tanh}


@dataclass
class Setting:
    """The hyperparameters both sides share, in CLEAR's names, and the number of envs."""

    config: PPOConfig
    num_envs: int


def _finetune_ppo() -> PPOConfig:
    """The finetune default's PPO section over ``PPOConfig()``'s defaults (read, so it cannot drift)."""
    section = OmegaConf.load(FINETUNE_YAML).ppo
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(PPOConfig), section))  # type: ignore[return-value]


def settings() -> dict[str, Setting]:
    sb3 = PPOConfig(
        total_batch=2048, minibatch=64, epochs=10, clip=0.2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5, lr=3e-4
    )
    return {
        "clear_defaults": Setting(PPOConfig(), 4),
        "finetune_hparams": Setting(_finetune_ppo(), 8),
        "sb3_defaults": Setting(sb3, 1),
    }


@dataclass
class Variant:
    """One change, on one side; ``clear`` / ``sb3`` map the setting's shared config to that side's settings."""

    doc: str
    clear: Callable[[PPOConfig], dict[str, Any]] = field(default=lambda c: {})
    sb3: Callable[[PPOConfig], dict[str, Any]] = field(default=lambda c: {})


# Each variant's CLEAR side names its value clip explicitly, so the table does not change meaning when
# PPOConfig's default does.
VARIANTS: dict[str, Variant] = {
    "value_clip_clear_only": Variant(
        "CLEAR with its default value clip of +-clip (absolute, on unscaled returns); SB3 as shipped "
        "(clip_range_vf=None): the comparison the issue made",
        clear=lambda c: {"clip_value_loss": True, "value_clip": None},
    ),
    "value_clip_both": Variant(
        "a value clip of +-clip on both sides (SB3 clip_range_vf=clip; SB3 uses the clipped prediction "
        "alone, CLEAR PPO2's max of clipped and unclipped: either moves V at most ~clip per update)",
        clear=lambda c: {"clip_value_loss": True, "value_clip": None},
        sb3=lambda c: {"clip_range_vf": c.clip},
    ),
    "no_value_clip": Variant(
        "no value clip on either side (SB3's default)",
        clear=lambda c: {"clip_value_loss": False},
    ),
    "no_value_clip_sb3_vf_weight": Variant(
        "no value clip; CLEAR's vf_coef doubled so its value-loss weight equals SB3's (SB3: no 0.5 in the MSE)",
        clear=lambda c: {"clip_value_loss": False, "vf_coef": 2 * c.vf_coef},
    ),
    "value_clip_10": Variant(
        "CLEAR with a value clip of +-10 (value_clip=10: about a tenth of this task's return scale); SB3 as shipped",
        clear=lambda c: {"clip_value_loss": True, "value_clip": 10.0},
    ),
}
ALL_STEPS = ["value_clip_clear_only", "value_clip_both", "no_value_clip", "no_value_clip_sb3_vf_weight"]
# What the default invocation runs per setting (``--variants`` replaces it for every setting). sb3_defaults
# takes 10 epochs of minibatch 64, about 3.5x the others' CPU time per run, so only the fully matched
# variant there: the default invocation then stays near 25 min on one idle core.
DEFAULT_PLAN = {
    "clear_defaults": ALL_STEPS,
    "finetune_hparams": ALL_STEPS,
    "sb3_defaults": ["no_value_clip_sb3_vf_weight"],
}


def sb3_kwargs(config: PPOConfig, num_envs: int) -> dict[str, Any]:
    """``config`` in SB3's names (clip_range_vf None, SB3's default, unless a variant sets it)."""
    if config.lr_schedule != "constant":
        raise SystemExit(f"{NAME}: lr_schedule {config.lr_schedule!r} has no SB3 mapping here")
    return {
        "n_steps": config.total_batch // num_envs,
        "batch_size": config.minibatch,
        "n_epochs": config.epochs,
        "gamma": config.gamma,
        "gae_lambda": config.gae_lambda,
        "clip_range": config.clip,
        "clip_range_vf": None,
        "normalize_advantage": config.norm_adv,
        "ent_coef": config.ent_coef,
        "vf_coef": config.vf_coef,
        "max_grad_norm": config.max_grad_norm,
        "learning_rate": config.lr,
        "target_kl": config.target_kl,
    }


def evaluate(env_id: str, act: Callable[[np.ndarray], np.ndarray], episodes: int) -> list[float]:
    """Undiscounted returns of ``episodes`` deterministic episodes, env k seeded EVAL_SEED + k."""
    env = gym.make(env_id)
    low, high = env.action_space.low, env.action_space.high
    returns = []
    for k in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED + k)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(np.clip(act(obs), low, high))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return returns


def learning_curve(episodes: list[tuple[int, float]], steps: int, bins: int = CURVE_BINS) -> list[float | None]:
    """Mean return of the training episodes that ended in each of ``bins`` equal slices of the budget."""
    slices: list[list[float]] = [[] for _ in range(bins)]
    for step, ret in episodes:
        slices[min((step - 1) * bins // steps, bins - 1)].append(ret)
    return [float(np.mean(s)) if s else None for s in slices]


def curve_mean(curve: list[float | None]) -> float:
    """The curve's mean over the slices that saw an episode: how early a run got good, not only whether."""
    seen = [x for x in curve if x is not None]
    return float(np.mean(seen)) if seen else float("nan")


def run_clear(env_id: str, config: PPOConfig, num_envs: int, steps: int, seed: int, episodes: int) -> dict:
    started, cpu = time.perf_counter(), core_seconds()
    history = train_gym(env_id, config, steps, num_envs=num_envs, seed=seed, hidden=HIDDEN)
    train_s, train_core_s = time.perf_counter() - started, core_seconds() - cpu
    agent = history.agent

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return agent.actor_mean(torch.as_tensor(obs, dtype=torch.float32)).numpy()

    returns = evaluate(env_id, act, episodes)
    last = history.updates[-1]
    curve = learning_curve([(step, ret) for step, ret, _ in history.episodes], steps)
    return {
        "eval_mean": float(np.mean(returns)),
        "eval_returns": returns,
        "train_last10": history.mean_return(10),
        "train_curve": curve,
        "train_curve_mean": curve_mean(curve),
        "train_s": train_s,
        "train_core_s": train_core_s,  # CPU time: the wall time an idle core would take
        # Why a run trails: the critic's fit and its scale against the returns' at the last update.
        "last_update": {
            key: last[key]
            for key in ("explained_variance", "value_mean", "return_mean", "return_std", "value_loss", "approx_kl")
        },
    }


def run_sb3(env_id: str, kwargs: dict[str, Any], num_envs: int, steps: int, seed: int, episodes: int) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    finished: list[tuple[int, float]] = []  # (global step, return), as train_gym's history.episodes

    class RecordEpisodes(BaseCallback):
        def _on_step(self) -> bool:
            finished.extend(
                (self.num_timesteps, info["episode"]["r"]) for info in self.locals["infos"] if "episode" in info
            )
            return True

    started, cpu = time.perf_counter(), core_seconds()
    envs = make_vec_env(env_id, n_envs=num_envs, seed=seed)
    model = PPO(
        "MlpPolicy",
        envs,
        device="cpu",
        seed=seed,
        policy_kwargs=SB3_POLICY,
        **kwargs,
    )
    model.learn(total_timesteps=steps, callback=RecordEpisodes())
    train_s, train_core_s = time.perf_counter() - started, core_seconds() - cpu
    envs.close()

    def act(obs: np.ndarray) -> np.ndarray:
        return model.predict(obs, deterministic=True)[0]

    returns = evaluate(env_id, act, episodes)
    recent = [ret for _, ret in finished[-10:]]
    curve = learning_curve(finished, steps)
    return {
        "eval_mean": float(np.mean(returns)),
        "eval_returns": returns,
        "train_last10": float(np.mean(recent)) if recent else float("nan"),
        "train_curve": curve,
        "train_curve_mean": curve_mean(curve),
        "train_s": train_s,
        "train_core_s": train_core_s,  # CPU time: the wall time an idle core would take
    }


# SB3's ActorCriticPolicy parameter -> MLPActorCritic's (same shapes; log_std is (act_dim,) there).
SB3_NAMES = {
    "actor_mean.0": "mlp_extractor.policy_net.0",
    "actor_mean.2": "mlp_extractor.policy_net.2",
    "actor_mean.4": "action_net",
    "critic.0": "mlp_extractor.value_net.0",
    "critic.2": "mlp_extractor.value_net.2",
    "critic.4": "value_net",
}
