"""Acting in closed loop: the frozen VLA plus an RL actor-critic, as the rollout sampler sees them.

``FrozenVLAPolicy`` is the paper's RL-time policy. Per env step, one batched VLA forward (frozen
backbone, language path off) gives (h_t, P_hat, W_hat) -> ``policy_inputs`` = {h_t, u_hat}. The
actor-critic samples a on those features. The env executes:
- ``waypoint`` (residual): u_wp = command(u_hat, a), i.e. the VLA's plan plus the clipped residual;
- ``control`` (the ablation): (steer, eta) = a.
``PolicyConfig`` and ``build_actor_critic`` make either actor-critic from the same settings.
``VectorPolicy`` is the same interface for plain Box observations (tests, orchestration benchmarks).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from clear.config import ConfigError
from clear.models.policies import (BASE_PLAN, FEATURES, DirectControlActorCritic, ResidualWaypointActorCritic,
                                   policy_inputs)

ACTION_SPACES = ("waypoint", "control")


@dataclass
class PolicyConfig:
    """The RL actor-critic on top of the frozen VLA (stored in every finetune checkpoint)."""

    action_space: str = "waypoint"  # waypoint: residual on the VLA plan | control: direct (steer, eta)
    hidden: int = 256  # width of the MLP that makes z_t
    layers: int = 2  # depth of that MLP
    residual_lateral: float = 2.0  # |dy^k| bound [m]
    residual_speed: float = 5.0  # |dv| bound [m/s]
    init_concentration: float = 5.0  # initial Beta alpha = beta (mean residual 0, i.e. the VLA plan)
    speed_dt: float = 0.25  # spacing of the VLA's speed waypoints [s] (dataset labels)
    speed_horizon_s: float = 1.0  # phi averages the planned speed over this horizon [s]

    def validate(self) -> None:
        if self.action_space not in ACTION_SPACES:
            raise ConfigError(f"config key 'policy.action_space': {self.action_space!r} is not one of {ACTION_SPACES}")
        for key in ("hidden", "layers"):
            if getattr(self, key) < 1:
                raise ConfigError(f"config key 'policy.{key}': must be >= 1, got {getattr(self, key)}")
        for key in ("residual_lateral", "residual_speed", "speed_dt", "speed_horizon_s"):
            if not getattr(self, key) > 0:
                raise ConfigError(f"config key 'policy.{key}': must be > 0, got {getattr(self, key)}")
        if not self.init_concentration > 1:
            raise ConfigError(f"config key 'policy.init_concentration': must be > 1, got {self.init_concentration}")


def build_actor_critic(config: PolicyConfig, feature_dim: int, anchors_x: Sequence[float],
                       lateral_limit: float, speed_bounds: tuple[float, float]) -> nn.Module:
    """The residual waypoint or the direct-control actor-critic, bounds taken from the env config."""
    config.validate()
    if config.action_space == "waypoint":
        return ResidualWaypointActorCritic(feature_dim, m=len(anchors_x), hidden=config.hidden,
                                           y_bounds=(-lateral_limit, lateral_limit), v_bounds=speed_bounds,
                                           residual_scale=(config.residual_lateral, config.residual_speed),
                                           layers=config.layers, init_concentration=config.init_concentration)
    return DirectControlActorCritic(feature_dim, hidden=config.hidden, layers=config.layers,
                                    init_concentration=config.init_concentration)


class FrozenVLAPolicy:
    """The sampler's ``RolloutPolicy``: frozen VLA features once per step, the actor-critic on top."""

    def __init__(self, vla: nn.Module, tokenizer: Any, agent: nn.Module, config: PolicyConfig,
                 anchors_x: Sequence[float]):
        self.vla, self.tokenizer, self.agent, self.config = vla, tokenizer, agent, config
        self.anchors_x = list(anchors_x)
        self.vla.eval()
        for parameter in self.vla.parameters():  # frozen during RL: no gradients, no optimizer state
            parameter.requires_grad_(False)
        self.device = next(agent.parameters()).device

    @torch.no_grad()
    def encode(self, observations: Sequence[Any]) -> dict[str, Tensor]:
        output = self.vla.plan(list(observations), self.tokenizer)
        inputs = policy_inputs(output, self.anchors_x, self.config.speed_dt, self.config.speed_horizon_s)
        return {key: value.to(self.device) for key, value in inputs.items()}

    def act(self, features: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        if self.config.action_space == "waypoint":
            action, logprob, _, value = self.agent.get_action_and_value(features[FEATURES], features[BASE_PLAN])
        else:
            action, logprob, _, value = self.agent.get_action_and_value(features[FEATURES])
        return action, logprob, value

    def value(self, features: dict[str, Tensor]) -> Tensor:
        return self.agent.get_value(features)

    def env_actions(self, features: dict[str, Tensor], actions: Tensor) -> list[np.ndarray]:
        if self.config.action_space == "waypoint":
            actions = self.agent.command(features[BASE_PLAN], actions)
        return list(actions.detach().cpu().numpy().astype(np.float32))


class VectorPolicy:
    """``RolloutPolicy`` for Box observations and an ``MLPActorCritic`` (actions clipped for the env)."""

    def __init__(self, agent: nn.Module, low: np.ndarray, high: np.ndarray):
        self.agent, self.low, self.high = agent, np.asarray(low), np.asarray(high)

    def encode(self, observations: Sequence[Any]) -> Tensor:
        return torch.as_tensor(np.stack([np.asarray(o, dtype=np.float32).reshape(-1) for o in observations]))

    def act(self, features: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        action, logprob, _, value = self.agent.get_action_and_value(features)
        return action, logprob, value

    def value(self, features: Tensor) -> Tensor:
        return self.agent.get_value(features)

    def env_actions(self, features: Tensor, actions: Tensor) -> list[np.ndarray]:
        return list(np.clip(actions.detach().cpu().numpy(), self.low, self.high).astype(np.float32))
