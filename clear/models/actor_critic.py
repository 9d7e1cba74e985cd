"""CleanRL's continuous-action actor-critic: the plain Gaussian agent for gymnasium Box observations.

What ``clear.rl.gym_trainer.train_gym`` trains, and what the tests and the orchestration benchmarks
act with (through ``clear.models.acting.VectorPolicy``). The driving actor-critics on the frozen VLA are
in ``clear.models.policies``. Like them it plugs into ``clear.rl.ppo.ppo_update`` through
``forward(obs, actions) -> (logprob, entropy, value)``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def layer_init(layer: nn.Linear, std: float = math.sqrt(2), bias: float = 0.0) -> nn.Linear:
    """CleanRL's orthogonal init."""
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias)
    return layer


class MLPActorCritic(nn.Module):
    """CleanRL's continuous-action agent: separate tanh MLPs, diagonal Gaussian, state-independent log std.

    Actions are sampled from the unbounded Gaussian and stored as sampled; only the copy sent to the env
    is clipped to the action space (``train_gym`` does that), so log-probs stay exact.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 64):
        super().__init__()
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs_dim, hidden)),
            nn.Tanh(),
            layer_init(nn.Linear(hidden, hidden)),
            nn.Tanh(),
            layer_init(nn.Linear(hidden, 1), std=1.0),
        )
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(obs_dim, hidden)),
            nn.Tanh(),
            layer_init(nn.Linear(hidden, hidden)),
            nn.Tanh(),
            layer_init(nn.Linear(hidden, act_dim), std=0.01),
        )
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def get_value(self, x: Tensor) -> Tensor:
        """V(x), shape (B,)."""
        return self.critic(x).squeeze(-1)

    def distribution(self, x: Tensor) -> torch.distributions.Normal:
        mean = self.actor_mean(x)
        return torch.distributions.Normal(mean, self.actor_logstd.expand_as(mean).exp())

    def get_action_and_value(self, x: Tensor, action: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(action, logprob, entropy, value); samples an action unless one is given."""
        dist = self.distribution(x)
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action).sum(-1), dist.entropy().sum(-1), self.get_value(x)

    def forward(self, obs: Tensor, actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``ppo_update``'s interface: (logprob, entropy, value) of stored actions."""
        _, logprob, entropy, value = self.get_action_and_value(obs, actions)
        return logprob, entropy, value
