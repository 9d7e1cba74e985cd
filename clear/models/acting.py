"""Acting in closed loop: the frozen VLA plus an RL actor-critic, as every driver of a policy sees them.

``FrozenVLAPolicy`` is the paper's RL-time policy. Per env step, one batched VLA forward (frozen
backbone, language path off) gives (h_t, P_hat, W_hat) -> ``policy_inputs`` = {h_t, u_hat}. The
actor-critic samples a on those features (``act(deterministic=True)``: the Beta mean, as evaluation
drives it). The env executes:
- ``waypoint`` (residual): u_wp = command(u_hat, a), i.e. the VLA's plan plus the clipped residual;
- ``control`` (the ablation): (steer, eta) = a.
``PolicyConfig`` and ``build_actor_critic`` make either actor-critic from the same settings. phi's
speed-waypoint spacing is the VLA's own (``VLAConfig.speed_waypoint_dt``, the dataset's labels.speed_dt,
stored in its checkpoint): ``resolve_policy_config`` fills it in and refuses a config that disagrees.
``VectorPolicy`` is the same interface for plain Box observations (tests, orchestration benchmarks).
Both are ``clear.rollout.acting.ActingPolicy`` (encode / act(deterministic) / value / env_actions),
structurally: this layer sits below the rollout engine and does not import it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from clear.config import ConfigError, check, config_section
from clear.models.policies import (
    BASE_PLAN,
    FEATURES,
    DirectControlActorCritic,
    ResidualWaypointActorCritic,
    policy_inputs,
)

if TYPE_CHECKING:  # no transformers import at module load
    from clear.models.actor_critic import MLPActorCritic
    from clear.models.vla import DrivingVLA

ACTION_SPACES = ("waypoint", "control")
# What ``build_actor_critic`` makes: the residual waypoint policy or the direct-control ablation
ActorCritic = ResidualWaypointActorCritic | DirectControlActorCritic


@dataclass
class PolicyConfig:
    """The RL actor-critic on top of the frozen VLA (stored in every finetune checkpoint)."""

    action_space: str = "waypoint"  # waypoint: residual on the VLA plan | control: direct (steer, eta)
    hidden: int = 256  # width of the MLP that makes z_t
    layers: int = 2  # depth of that MLP
    residual_lateral: float = 2.0  # |dy^k| bound [m]
    residual_speed: float = 5.0  # |dv| bound [m/s]
    init_concentration: float = 5.0  # initial Beta alpha = beta (mean residual 0, i.e. the VLA plan)
    # Spacing of the VLA's speed waypoints [s]. None (the default): the VLA checkpoint's own
    # (model.speed_waypoint_dt = the dataset's labels.speed_dt). A value is only a check against it.
    speed_dt: float | None = None
    speed_horizon_s: float = 1.0  # phi averages the planned speed over this horizon [s] (a multiple of speed_dt)

    def validate(self) -> None:
        """Raise ``ConfigError`` naming the first bad key as ``policy.<key>`` (the stage's section name)."""
        with config_section("policy"):
            if self.action_space not in ACTION_SPACES:
                wanted = " or ".join(repr(space) for space in ACTION_SPACES)
                raise ConfigError(f"config key 'action_space': must be {wanted}, got {self.action_space!r}")
            check(self, "hidden", "layers", ge=1)
            check(self, "residual_lateral", "residual_speed", gt=0)
            if self.speed_dt is not None:  # None: taken from the VLA checkpoint (resolve_policy_config)
                check(self, "speed_dt", gt=0)
            check(self, "speed_horizon_s", gt=0)
            check(self, "init_concentration", gt=1)


def resolve_policy_config(config: PolicyConfig, vla_config: Any, source: str) -> PolicyConfig:
    """``config`` with ``speed_dt`` from the VLA's label settings; a ConfigError where they disagree.

    ``vla_config`` is the VLA's ``VLAConfig`` (or its checkpoint dict, ``payload["config"]``); ``source``
    names where it came from (the checkpoint file) for the message. Checks, before any work: an explicit
    ``policy.speed_dt`` equals the VLA's spacing, and ``policy.speed_horizon_s`` is a whole number of
    waypoint steps within the horizon the VLA predicts (phi cannot average beyond its last waypoint).
    """
    if isinstance(vla_config, Mapping):
        from clear.models.vla_config import VLAConfig

        vla_config = VLAConfig.from_dict(vla_config)  # an older checkpoint without the keys gets the defaults
    dt, count = float(vla_config.speed_waypoint_dt), int(vla_config.num_speed_waypoints)
    if config.speed_dt is not None and abs(config.speed_dt - dt) > 1e-9:
        raise ConfigError(
            f"config key 'policy.speed_dt': {config.speed_dt} s differs from the {dt} s spacing of "
            f"the speed waypoints the VLA in {source} was trained on (its speed_waypoint_dt); leave "
            "policy.speed_dt unset to use the checkpoint's"
        )
    steps = config.speed_horizon_s / dt
    if abs(steps - round(steps)) > 1e-6 or round(steps) < 1 or round(steps) > count:
        raise ConfigError(
            f"config key 'policy.speed_horizon_s': {config.speed_horizon_s} s is not a whole number "
            f"of the VLA's {dt} s speed-waypoint steps between {dt} and {count * dt:g} s (the "
            f"{count} waypoints of the VLA in {source})"
        )
    return replace(config, speed_dt=dt)


def build_actor_critic(
    config: PolicyConfig,
    feature_dim: int,
    anchors_x: Sequence[float],
    lateral_limit: float,
    speed_bounds: tuple[float, float],
) -> ActorCritic:
    """The residual waypoint or the direct-control actor-critic, bounds taken from the env config."""
    config.validate()
    if config.action_space == "waypoint":
        return ResidualWaypointActorCritic(
            feature_dim,
            m=len(anchors_x),
            hidden=config.hidden,
            y_bounds=(-lateral_limit, lateral_limit),
            v_bounds=speed_bounds,
            residual_scale=(config.residual_lateral, config.residual_speed),
            layers=config.layers,
            init_concentration=config.init_concentration,
        )
    return DirectControlActorCritic(
        feature_dim, hidden=config.hidden, layers=config.layers, init_concentration=config.init_concentration
    )


# Samples per VLA forward when the evaluate stage acts (``DrivingVLA.plan(rows=...)``): every forward has
# this shape, with full-length token rows, so an env's plan, and with the per-sample mean action its
# episode, is the same bit for bit whichever envs it was batched with (a pool of any shape, either
# collection mode). That rests on the CPU kernels computing a sample's rows alike wherever it sits in a
# batch of this shape, which tests/test_acting.py checks for the default VLA. 8: a lane of that pool.
FORWARD_ROWS = 8


def in_fixed_rows(
    forward: Callable[[dict[str, Tensor]], tuple[Tensor, ...]], inputs: dict[str, Tensor], rows: int
) -> tuple[Tensor, ...]:
    """``forward`` over ``inputs`` (batch first) in chunks of exactly ``rows`` samples, the last chunk
    filled with copies of its last sample; the outputs of the real samples, concatenated."""
    size = len(next(iter(inputs.values())))
    outputs = []
    for start in range(0, size, rows):
        chunk = {key: value[start : start + rows] for key, value in inputs.items()}
        fill = rows - len(next(iter(chunk.values())))
        if fill:
            chunk = {key: torch.cat([value, value[-1:].expand(fill, *value.shape[1:])]) for key, value in chunk.items()}
        outputs.append(forward(chunk))
    return tuple(torch.cat([out[k] for out in outputs])[:size] for k in range(len(outputs[0])))


class FrozenVLAPolicy:
    """The finetuned acting policy: frozen VLA features once per step, the actor-critic on top."""

    # None: one forward per batch as given (its last bits depend on the batch; fine for PPO collection and
    # validation, cheapest for a few envs). The evaluate stage sets FORWARD_ROWS: its rows are reused.
    forward_rows: int | None = None

    def __init__(
        self, vla: DrivingVLA, tokenizer: Any, agent: ActorCritic, config: PolicyConfig, anchors_x: Sequence[float]
    ):
        # phi reads the VLA's speed waypoints at the spacing that VLA was trained with, never a default.
        self.config = resolve_policy_config(config, vla.config, "the given VLA")
        self.speed_dt: float = vla.config.speed_waypoint_dt  # = self.config.speed_dt, typed as resolved
        self.vla, self.tokenizer, self.agent = vla, tokenizer, agent
        self.anchors_x = list(anchors_x)
        self.vla.eval()
        for parameter in self.vla.parameters():  # frozen during RL: no gradients, no optimizer state
            parameter.requires_grad_(False)
        self.device = next(agent.parameters()).device

    @torch.no_grad()
    def encode(self, observations: Sequence[Any]) -> dict[str, Tensor]:
        output = self.vla.plan(list(observations), self.tokenizer, rows=self.forward_rows)
        inputs = policy_inputs(output, self.anchors_x, self.speed_dt, self.config.speed_horizon_s)
        return {key: value.to(self.device) for key, value in inputs.items()}

    def act(self, features: dict[str, Tensor], deterministic: bool = False) -> tuple[Tensor, Tensor, Tensor]:
        """(actions, logprobs, values): sampled from the Beta policy, or its mean with ``deterministic``
        (evaluation drives the mean; the log-prob is that of the mean under the same distribution). The
        mean is computed one sample at a time (the actor-critic is a small MLP; a row's bits in a batched
        matmul depend on its position in the batch), so with the VLA's fixed-shape plan an env gets the
        same action whatever it is batched with. A draw is batched as it is."""
        if deterministic and self.forward_rows is not None:
            action, logprob, value = in_fixed_rows(lambda one: self._act(one, True), features, rows=1)
            return action, logprob, value
        return self._act(features, deterministic)

    def _act(self, features: dict[str, Tensor], deterministic: bool) -> tuple[Tensor, Tensor, Tensor]:
        agent = self.agent
        if self.config.action_space == "waypoint":
            assert isinstance(agent, ResidualWaypointActorCritic), "action_space 'waypoint' needs the residual agent"
            action, logprob, _, value = agent.get_action_and_value(
                features[FEATURES], features[BASE_PLAN], deterministic=deterministic
            )
        else:
            assert isinstance(agent, DirectControlActorCritic), "action_space 'control' needs the direct agent"
            action, logprob, _, value = agent.get_action_and_value(features[FEATURES], deterministic=deterministic)
        return action, logprob, value

    def value(self, features: dict[str, Tensor]) -> Tensor:
        return self.agent.get_value(features)

    def env_actions(self, features: dict[str, Tensor], actions: Tensor) -> list[np.ndarray]:
        if self.config.action_space == "waypoint":
            agent = self.agent
            assert isinstance(agent, ResidualWaypointActorCritic), "action_space 'waypoint' needs the residual agent"
            actions = agent.command(features[BASE_PLAN], actions)
        return list(actions.detach().cpu().numpy().astype(np.float32))


class VectorPolicy:
    """The acting policy for Box observations and an ``MLPActorCritic`` (actions clipped for the env)."""

    def __init__(self, agent: MLPActorCritic, low: np.ndarray, high: np.ndarray):
        self.agent, self.low, self.high = agent, np.asarray(low), np.asarray(high)

    def encode(self, observations: Sequence[Any]) -> Tensor:
        return torch.as_tensor(np.stack([np.asarray(o, dtype=np.float32).reshape(-1) for o in observations]))

    def act(self, features: Tensor, deterministic: bool = False) -> tuple[Tensor, Tensor, Tensor]:
        """(actions, logprobs, values): sampled from the Gaussian policy, or its mean with ``deterministic``
        (unclipped, as stored; ``env_actions`` clips the copy the env gets)."""
        mean: Tensor | None = None
        if deterministic:
            with torch.no_grad():  # like a drawn sample, the action carries no graph
                mean = self.agent.distribution(features).mean
        action, logprob, _, value = self.agent.get_action_and_value(features, mean)
        return action, logprob, value

    def value(self, features: Tensor) -> Tensor:
        return self.agent.get_value(features)

    def env_actions(self, features: Tensor, actions: Tensor) -> list[np.ndarray]:
        return list(np.clip(actions.detach().cpu().numpy(), self.low, self.high).astype(np.float32))
