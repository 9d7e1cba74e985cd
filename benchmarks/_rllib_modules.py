"""vs_rllib's RLlib side of the task: the driving env with its prompt as bytes, the frozen VLA as the
encoder of an RLlib PPO module with CLEAR's residual head, and the env builders.
"""

from __future__ import annotations

import itertools
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import DefaultPPOTorchRLModule
from ray.rllib.core.columns import Columns
from ray.rllib.core.models.base import ACTOR, CRITIC, ENCODER_OUT
from torch import nn
from vs_sb3 import FrozenVLAResidualEnv

PROMPT = "prompt"
BASE_PLAN_KEY = "base_plan"
# VLA forward chunk on the learner: the tiny VLA ran 226 samples/s at batch 128 but 120 at batch 512 on
# one thread here, and RLlib's GAE step hands the encoder the whole train batch at once.
ENCODER_CHUNK = 128
# Sub-envs a process has built: each gets its own seed base (gym.make_vec calls the entry point once
# per sub-env with the same env context, so vector_index cannot tell them apart).
_built = itertools.count()


class RawObsDriveEnv(gym.Env):
    """``DriveEnv`` with array-only observations (the prompt as UTF-8 bytes) and the plan u_wp as action."""

    def __init__(self, env_config, seed: int):
        from clear.envs import DriveEnv
        from clear.envs.drive_env import PROMPT_MAX_LENGTH

        self.env = DriveEnv(env_config)
        self.seed_base, self.episodes = seed, 0
        inner = self.env.observation_space
        # RLlib batches observations into tensors: a Text space cannot go through, its bytes can.
        self.observation_space = spaces.Dict(
            {
                **{k: v for k, v in inner.spaces.items() if k != PROMPT},
                PROMPT: spaces.Box(0, 255, (PROMPT_MAX_LENGTH,), dtype=np.uint8),
            }
        )
        self.action_space = self.env.action_space  # the plan's box [y_low, y_high]^m x [v_low, v_high]
        self._prompt_length = PROMPT_MAX_LENGTH

    def _observation(self, obs: dict) -> dict:
        encoded = np.frombuffer(obs[PROMPT].encode("utf-8")[: self._prompt_length], dtype=np.uint8)
        prompt = np.zeros(self._prompt_length, dtype=np.uint8)
        prompt[: encoded.size] = encoded
        return {**obs, PROMPT: prompt}

    def reset(self, *, seed=None, options=None):
        obs, _ = self.env.reset(seed=self.seed_base + self.episodes if seed is None else seed)
        self.episodes += 1
        return self._observation(obs), {}

    def step(self, action):
        command = np.clip(np.asarray(action, dtype=np.float32), self.action_space.low, self.action_space.high)
        obs, reward, terminated, truncated, _ = self.env.step(command)
        return self._observation(obs), reward, terminated, truncated, {}


def _observations(obs: dict[str, torch.Tensor]) -> list[dict[str, Any]]:
    """RLlib's batched observation dict back into the per-sample dicts the VLA's preprocess reads."""
    arrays = {k: v.cpu().numpy() for k, v in obs.items()}
    rows = []
    for i in range(arrays[PROMPT].shape[0]):
        row = {k: v[i] for k, v in arrays.items() if k != PROMPT}
        row["command"] = int(row["command"])
        row[PROMPT] = arrays[PROMPT][i].tobytes().rstrip(b"\0").decode("utf-8")
        rows.append(row)
    return rows


class FrozenVLAEncoder(nn.Module):
    """RLlib actor-critic encoder: the frozen VLA on raw observations, then CLEAR's trunk on [h_t, u_hat]."""

    def __init__(self, cfg: dict):
        super().__init__()
        from clear.models.checkpoint import load_checkpoint
        from clear.models.policies import _mlp

        vla, tokenizer, _ = load_checkpoint(cfg["checkpoint"])
        vla.requires_grad_(False)
        # A plain tuple, not a submodule: the frozen VLA stays out of state_dict() (so out of every
        # learner -> env runner weight sync) and out of the optimizer; each process loads the same file.
        self._frozen = (vla, tokenizer)
        self.anchors_x, self.speed_dt, self.horizon_s = cfg["anchors_x"], cfg["speed_dt"], cfg["speed_horizon_s"]
        self.trunk = _mlp(vla.feature_dim + len(self.anchors_x) + 1, cfg["hidden"], cfg["layers"])

    def forward(self, batch: dict) -> dict:
        from clear.models.policies import BASE_PLAN, FEATURES, policy_inputs

        vla, tokenizer = self._frozen
        rows = _observations(batch[Columns.OBS])
        features, plans = [], []
        with torch.no_grad():
            for start in range(0, len(rows), ENCODER_CHUNK):
                inputs = policy_inputs(
                    vla.plan(rows[start : start + ENCODER_CHUNK], tokenizer),
                    self.anchors_x,
                    self.speed_dt,
                    self.horizon_s,
                )
                features.append(inputs[FEATURES])
                plans.append(inputs[BASE_PLAN])
        plan = torch.cat(plans)
        z = self.trunk(torch.cat([torch.cat(features), plan], dim=-1))
        return {ENCODER_OUT: {ACTOR: z, CRITIC: z}, BASE_PLAN_KEY: plan}


class FrozenVLAResidualPPOModule(DefaultPPOTorchRLModule):
    """RLlib's default PPO module with the frozen VLA as its (shared) encoder and a residual Gaussian."""

    def setup(self):
        cfg = self.model_config
        self.encoder = FrozenVLAEncoder(cfg)
        action_dim = int(np.prod(self.action_space.shape))
        self.pi = nn.Linear(cfg["hidden"], 2 * action_dim)  # TorchDiagGaussian inputs: mean, log_std
        self.vf = nn.Linear(cfg["hidden"], 1)

    def _dist_inputs(self, encoded: dict) -> torch.Tensor:
        mean, log_std = self.pi(encoded[ENCODER_OUT][ACTOR]).chunk(2, dim=-1)
        return torch.cat([encoded[BASE_PLAN_KEY] + mean, log_std], dim=-1)  # action = u_hat + residual

    def _forward(self, batch, **kwargs):
        return {Columns.ACTION_DIST_INPUTS: self._dist_inputs(self.encoder(batch))}

    def _forward_train(self, batch, **kwargs):
        encoded = self.encoder(batch)
        return {
            Columns.ACTION_DIST_INPUTS: self._dist_inputs(encoded),
            Columns.EMBEDDINGS: encoded[ENCODER_OUT][CRITIC],  # the value loss reuses them
        }


def _raw_env(checkpoint: str, env_config, policy_config):
    def make(context) -> gym.Env:
        return RawObsDriveEnv(env_config, seed=1000 * (100 * context.worker_index + next(_built)))

    return make


def _feature_env(checkpoint: str, env_config, policy_config):
    def make(context) -> gym.Env:
        # torch threads: Ray's per-actor OMP_NUM_THREADS, as for the VLA of the other variant
        return FrozenVLAResidualEnv(
            checkpoint, env_config, policy_config, 1000 * (100 * context.worker_index + next(_built)), None
        )

    return make
