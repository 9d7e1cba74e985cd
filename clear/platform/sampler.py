"""One learner's rollout collection over its slice of the simulator pool, double-buffered.

Why: in the paper's pipeline each learner drives its own simulators. The policy (frozen VLA + a small
actor-critic) runs on the learner, the envs on simulator nodes. So the simulators never wait on the
policy, the learner's envs are split into ``rollout_groups`` groups (default 2) that alternate: while
the policy computes actions for group A, group B's simulators are stepping, and the reverse.

What the sampler guarantees (what the PPO update relies on):

* Frozen features once per step: ``RolloutPolicy.encode`` (the VLA forward) runs once per env step,
  batched over a group; the buffer stores its output, so PPO epochs never re-run the backbone.
* Intact trajectories only: when the pool reports an episode lost (its simulator crashed), every step
  of that episode recorded in this rollout is dropped from the batch (``RolloutBuffer.drop_episode``);
  the rows after it start a new episode. Steps a previous update already trained on stay as they were
  (their GAE targets were bootstrapped at that rollout's end and do not depend on the crash).
* Exact accounting: ``Rollout.env_steps = valid + dropped`` steps; ``valid`` is ``len(batch)``.
* Truncation bootstraps from V(final observation) (encoded on the fly), termination does not.
* Straggler preemption (DD-PPO): ``collect(should_stop)`` asks ``should_stop(steps_done)`` after each
  group step; once it says so, every group stops after its step in flight and the rollout is shorter.

The policy acts at the *start* of each step with the current parameters: at a rollout's end only the
frozen features of the next observations are kept, so the first step of the next rollout samples its
actions from the updated policy, as PPO requires.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

import numpy as np
import torch
from torch import Tensor

from clear.platform.local_pool import Pool
from clear.platform.step_batch import StepBatch
from clear.platform.stepper import Stepper
from clear.rl.buffer import Batch, Obs, ObsSpec, RolloutBuffer

# The feature type a policy's encode returns and its act/value/env_actions take (a tensor, or a dict of them).
ObsT = TypeVar("ObsT", bound=Obs)


class RolloutPolicy(Protocol[ObsT]):
    """What the sampler needs from the policy side (``clear.models.acting`` has the VLA one)."""

    def encode(self, observations: Sequence[Any]) -> ObsT:
        """Frozen features of raw env observations, batched (what the buffer stores)."""

    def act(self, features: ObsT) -> tuple[Tensor, Tensor, Tensor]:
        """(actions, logprobs, values) sampled by the current policy, each with batch dim first."""

    def value(self, features: ObsT) -> Tensor:
        """V(features), (B,)."""

    def env_actions(self, features: ObsT, actions: Tensor) -> list[Any]:
        """What each env executes for the sampled ``actions`` (e.g. the residual added to the VLA plan)."""


@dataclass
class FinishedEpisode:
    """One episode that ended (terminated or truncated) during the rollout."""

    env_index: int
    episode_return: float
    length: int  # steps of the episode, including those collected in earlier rollouts
    truncated: bool
    metrics: dict = field(default_factory=dict)  # the env's ``final_info["episode_metrics"]`` if any


@dataclass
class Rollout:
    """What one ``collect`` returns: the batch of valid steps and the accounting around it."""

    batch: Batch
    env_steps: int  # steps the simulators took for this rollout (valid + dropped)
    dropped_steps: int  # steps of lost episodes, excluded from the batch
    lost_episodes: int
    steps_per_group: list[int]  # < num_steps where the rollout was preempted
    preempted: bool
    episodes: list[FinishedEpisode]
    seconds: float  # wall time of the collection
    encode_seconds: float  # frozen-feature (VLA) time inside it
    act_seconds: float  # actor-critic sampling time inside it
    wait_seconds: float  # time blocked on simulator replies


@dataclass
class _Group:
    """One rollout group (a stepper lane): its env columns, buffer and the state carried across rollouts."""

    env_indices: list[int]
    buffer: RolloutBuffer | None = None
    features: Obs | None = None  # frozen features of the observations to act on next
    # Per env: the buffer step where its current episode began in this rollout (-1: in an earlier one).
    episode_start: np.ndarray | None = None
    episode_return: np.ndarray | None = None
    episode_length: np.ndarray | None = None
    pending: tuple[Tensor, Tensor, Tensor] | None = None  # (actions, logprobs, values) of the step in flight
    stop: bool = False  # this rollout takes no further step of the group

    @property
    def steps(self) -> int:
        """Steps recorded in the current rollout."""
        return 0 if self.buffer is None else self.buffer.step


class RolloutSampler:
    """Collects ``num_steps`` steps from every env of ``pool`` per ``collect``, groups alternating."""

    def __init__(
        self,
        pool: Pool,
        policy: RolloutPolicy[Any],
        num_steps: int,
        rollout_groups: int = 2,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
    ):
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        if not 1 <= rollout_groups <= pool.num_groups:
            raise ValueError(
                f"rollout_groups must be in [1, {pool.num_groups}] (the pool's groups: "
                f"{pool.num_actors} actors x {pool.groups_per_actor}), got {rollout_groups}"
            )
        self.pool, self.policy, self.num_steps = pool, policy, num_steps
        self.gamma, self.gae_lambda = gamma, gae_lambda
        self.stepper = Stepper(pool, rollout_groups)
        self.groups = [_Group(list(lane.env_indices)) for lane in self.stepper.lanes]
        self._started = False

    @property
    def num_envs(self) -> int:
        return self.pool.num_envs

    def reset(self, seed: int | None) -> None:
        """Reset every env (a new episode everywhere) and encode the first observations."""
        obs = self.pool.reset(seed=seed)
        for group in self.groups:
            n = len(group.env_indices)
            group.features = self.policy.encode([obs[e] for e in group.env_indices])
            group.episode_start = np.zeros(n, dtype=np.int64)
            group.episode_return = np.zeros(n)
            group.episode_length = np.zeros(n, dtype=np.int64)
        self._started = True

    def collect(self, should_stop: Callable[[int], bool] | None = None) -> Rollout:
        """One rollout of up to ``num_steps`` steps per env; see the module docstring for the guarantees."""
        if not self._started:
            raise RuntimeError("call reset(seed) before collect()")
        started = time.perf_counter()
        for group in self.groups:
            assert group.episode_start is not None  # set by reset(), which _started guarantees ran
            group.episode_start[:] = -1  # every episode in flight began before this rollout
            group.stop = False
            if group.buffer is not None:
                group.buffer.reset()
        collection = _Collection(self, should_stop)
        waited, lost = self.stepper.wait_seconds, self.stepper.lost_episodes
        self.stepper.run(collection)
        batches, dropped, env_steps = [], 0, 0
        for group in self.groups:
            buffer = group.buffer
            # Every group took at least one step (_submit allocates the buffer) after reset() encoded features.
            assert buffer is not None and group.features is not None
            with torch.no_grad():
                last_values = self.policy.value(group.features)
            batches.append(buffer.finish(last_values, self.gamma, self.gae_lambda, partial=True))
            env_steps += buffer.step * buffer.num_envs
            dropped += buffer.step * buffer.num_envs - buffer.num_valid
        return Rollout(
            batch=_concat(batches),
            env_steps=env_steps,
            dropped_steps=dropped,
            lost_episodes=self.stepper.lost_episodes - lost,
            steps_per_group=[g.steps for g in self.groups],
            preempted=collection.preempted,
            episodes=collection.episodes,
            seconds=time.perf_counter() - started,
            encode_seconds=collection.encode_seconds,
            act_seconds=collection.act_seconds,
            wait_seconds=self.stepper.wait_seconds - waited,
        )


class _Collection:
    """One ``collect``: the sampler as the stepper's consumer (act at submit, record at collect)."""

    def __init__(self, sampler: RolloutSampler, should_stop: Callable[[int], bool] | None):
        self.sampler, self.should_stop = sampler, should_stop
        self.episodes: list[FinishedEpisode] = []
        self.preempted = False
        self.encode_seconds = self.act_seconds = 0.0

    # --- StepConsumer --------------------------------------------------------------------------------

    def actions(self, lane: int) -> list[Any] | None:
        """Sample actions for the group's current observations (None once the group is done)."""
        sampler = self.sampler
        group = sampler.groups[lane]
        if group.stop or self.preempted:
            return None
        features = group.features
        assert features is not None  # reset() / record() always leave the next observations encoded
        began = time.perf_counter()
        with torch.no_grad():
            actions, logprobs, values = sampler.policy.act(features)
            env_actions = sampler.policy.env_actions(features, actions)
        self.act_seconds += time.perf_counter() - began
        self._ensure_buffer(group, int(actions.shape[-1]))
        group.pending = (actions, logprobs, values)
        return env_actions

    def record(self, lane: int, step: StepBatch) -> None:
        """Store the transition, bootstrap truncations, drop lost episodes; then decide whether to go on."""
        sampler = self.sampler
        group = sampler.groups[lane]
        # actions() set pending and the buffer for this step; reset() set features and the episode state.
        buffer, pending = group.buffer, group.pending
        assert buffer is not None and pending is not None and group.features is not None
        episode_start, episode_return, episode_length = group.episode_start, group.episode_return, group.episode_length
        assert episode_start is not None and episode_return is not None and episode_length is not None
        actions, logprobs, values = pending
        t = buffer.step
        buffer.add(
            group.features,
            actions,
            logprobs,
            values,
            torch.as_tensor(step.rewards, dtype=torch.float32),
            torch.as_tensor(step.terminated),
            torch.as_tensor(step.truncated),
        )
        began = time.perf_counter()
        truncated = np.flatnonzero(step.truncated & ~step.lost)
        if truncated.size:  # bootstrap from the episode's true final observation, not the reset one
            final = sampler.policy.encode([step.infos[i]["final_obs"] for i in truncated])
            with torch.no_grad():
                mask = torch.zeros(len(step), dtype=torch.bool)
                mask[torch.as_tensor(truncated)] = True
                buffer.set_final_values(t, mask, sampler.policy.value(final))
        group.features = sampler.policy.encode(step.obs)
        self.encode_seconds += time.perf_counter() - began

        episode_return += step.rewards
        episode_length += 1
        for i in range(len(step)):
            if step.lost[i]:
                buffer.drop_episode(i, max(int(episode_start[i]), 0))
            elif step.terminated[i] or step.truncated[i]:
                info = step.infos[i].get("final_info", {})
                self.episodes.append(
                    FinishedEpisode(
                        int(step.env_indices[i]),
                        float(episode_return[i]),
                        int(episode_length[i]),
                        bool(step.truncated[i]),
                        dict(info.get("episode_metrics", {})),
                    )
                )
            if step.new_episode[i]:
                episode_start[i] = t + 1
                episode_return[i], episode_length[i] = 0.0, 0
        # Straggler preemption: asked after each group step; once it says so, every group stops after
        # its step in flight.
        group.stop = group.steps == sampler.num_steps
        if not group.stop and self.should_stop is not None:
            if self.should_stop(min(g.steps for g in sampler.groups)):
                self.preempted = True

    # --- helpers -------------------------------------------------------------------------------------

    def _ensure_buffer(self, group: _Group, act_dim: int) -> None:
        """Allocate the group's storage on its first step, once feature and action sizes are known."""
        if group.buffer is not None:
            return
        features = group.features
        assert features is not None  # reset() encodes the first observations before any step
        spec: ObsSpec
        if isinstance(features, dict):
            spec = {key: tuple(x.shape[1:]) for key, x in features.items()}
            dtype = next(iter(features.values())).dtype
        else:
            spec = tuple(features.shape[1:])
            dtype = features.dtype
        group.buffer = RolloutBuffer(self.sampler.num_steps, len(group.env_indices), spec, act_dim, obs_dtype=dtype)


def _concat(batches: list[Batch]) -> Batch:
    if len(batches) == 1:
        return batches[0]
    first = batches[0]
    parts = [b.obs for b in batches]
    if isinstance(first.obs, dict):
        dict_parts = [p for p in parts if isinstance(p, dict)]
        assert len(dict_parts) == len(parts), "rollout groups produced both dict and tensor observations"
        obs: Obs = {key: torch.cat([p[key] for p in dict_parts]) for key in first.obs}
    else:
        tensor_parts = [p for p in parts if not isinstance(p, dict)]
        assert len(tensor_parts) == len(parts), "rollout groups produced both dict and tensor observations"
        obs = torch.cat(tensor_parts)
    return Batch(
        obs=obs,
        **{
            name: torch.cat([getattr(b, name) for b in batches])
            for name in ("actions", "logprobs", "values", "advantages", "returns")
        },
    )
