"""One learner's rollout collection over its slice of the simulator pool: lanes or completion-driven.

Why: in the paper's pipeline each learner drives its own simulators. The policy (frozen VLA + a small
actor-critic) runs on the learner, the envs on simulator nodes. Two ways to keep the simulators busy
(``CollectionConfig.mode``, ``clear.rollout.stepper``):

* ``sync``: the learner's pool groups form ``rollout_groups`` lanes (default 2) that alternate: while
  the policy computes actions for lane A, lane B's simulators are stepping, and the reverse. Every group
  takes exactly ``num_steps`` steps per rollout; a lane waits for its slowest env.
* ``completion``: the policy acts on whichever groups have finished their step, batched over all of
  them; a slow or stalled simulator holds only its own envs. A rollout is ``num_steps x num_envs`` env
  steps in total, however they fall on the groups: a fast group takes more of them (at most
  ``max_lead x num_steps``), a stalled one fewer. Once that many steps are *committed* (recorded or in
  flight), no further step is submitted, and the steps in flight are waited for and stored: they are
  *finished under the policy that acted* (the rollout's, since no update happens during a rollout), so
  the batch is strictly on-policy and exactly ``num_steps x num_envs`` steps (minus dropped ones). The
  price is the wait for the last steps in flight at the rollout's end (one step latency, not a stall of
  the whole rollout).

What the sampler guarantees (what the PPO update relies on):

* Frozen features once per step: ``ActingPolicy.encode`` (the VLA forward) runs once per env step,
  batched over a group; the buffer stores its output, so PPO epochs never re-run the backbone.
* Intact trajectories only: when the pool reports an episode lost (its simulator crashed), every step
  of that episode recorded in this rollout is dropped from the batch (``RolloutBuffer.drop_episode``);
  the rows after it start a new episode. Steps a previous update already trained on stay as they were
  (their GAE targets were bootstrapped at that rollout's end and do not depend on the crash).
* Exact accounting: ``Rollout.env_steps = valid + dropped`` steps; ``valid`` is ``len(batch)``; no
  step is stored twice or lost (every submitted step is collected and stored before ``collect`` returns).
* Truncation bootstraps from V(final observation) (encoded on the fly), termination does not.
* Straggler preemption (DD-PPO): ``collect(should_stop)`` asks ``should_stop(steps_done)`` after each
  recorded step (``steps_done``: steps per env so far, the fewest of any group in ``sync``, the mean in
  ``completion``); once it says so, every group stops after its step in flight and the rollout is shorter.

The policy acts at the *start* of each step with the current parameters: at a rollout's end only the
frozen features of the next observations are kept, so the first step of the next rollout samples its
actions from the updated policy, as PPO requires.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from clear.rl.buffer import Batch, Obs, ObsSpec, RolloutBuffer, map_obs
from clear.rollout.acting import ActingPolicy
from clear.rollout.local_pool import Pool
from clear.rollout.step_batch import StepBatch
from clear.rollout.stepper import CollectionConfig, build_stepper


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
    steps_per_group: list[int]  # per pool group: num_steps in sync mode unless preempted; varies in completion
    preempted: bool
    episodes: list[FinishedEpisode]
    seconds: float  # wall time of the collection
    encode_seconds: float  # frozen-feature (VLA) time inside it
    # CPU seconds of this process inside those encodes: below encode_seconds when the learner's core is
    # shared (with the simulators, locally) and the VLA waits for it.
    encode_cpu_seconds: float
    act_seconds: float  # actor-critic sampling time inside it
    wait_seconds: float  # time blocked on simulator replies
    rewards: Tensor = field(default_factory=lambda: torch.zeros(0))  # (valid steps,) r_t, for diagnostics


@dataclass
class _Group:
    """One pool group (one remote call's envs): its buffer columns and the state carried across rollouts."""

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
    """Collects ``num_steps x num_envs`` env steps from ``pool`` per ``collect`` (see module docstring)."""

    def __init__(
        self,
        pool: Pool,
        policy: ActingPolicy[Any],
        num_steps: int,
        rollout_groups: int = 2,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        collection: CollectionConfig | None = None,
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
        self.collection = collection if collection is not None else CollectionConfig()
        self.stepper = build_stepper(pool, self.collection, lanes=rollout_groups)
        self.completion = self.collection.mode == "completion"
        # A group's buffer: exactly num_steps in sync mode; room to run ahead in completion mode.
        self.capacity = int(np.ceil(self.collection.max_lead * num_steps)) if self.completion else num_steps
        self.groups = [_Group(list(pool.group_env_range(q))) for q in range(pool.num_groups)]
        self._started = False

    @property
    def num_envs(self) -> int:
        return self.pool.num_envs

    def reset(self, seed: int | None) -> None:
        """Reset every env (a new episode everywhere) and encode the first observations (one call per group)."""
        obs = self.pool.reset(seed=seed)
        for group in self.groups:
            n = len(group.env_indices)
            group.features = self.policy.encode([obs[e] for e in group.env_indices])
            group.episode_start = np.zeros(n, dtype=np.int64)
            group.episode_return = np.zeros(n)
            group.episode_length = np.zeros(n, dtype=np.int64)
        self._started = True

    def collect(self, should_stop: Callable[[int], bool] | None = None) -> Rollout:
        """One rollout of ``num_steps x num_envs`` env steps; see the module docstring for the guarantees."""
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
        batches, dropped, env_steps, rewards = [], 0, 0, []
        for group in self.groups:
            buffer = group.buffer
            # Every group took at least one step (actions() allocates the buffer) after reset() encoded features.
            assert buffer is not None and group.features is not None and buffer.step > 0
            rewards.append(buffer.rewards[: buffer.step][buffer.valid[: buffer.step]])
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
            encode_cpu_seconds=collection.encode_cpu_seconds,
            act_seconds=collection.act_seconds,
            wait_seconds=self.stepper.wait_seconds - waited,
            rewards=torch.cat(rewards),
        )


class _Collection:
    """One ``collect``: the sampler as the stepper's consumer (act at submit, record at collect)."""

    def __init__(self, sampler: RolloutSampler, should_stop: Callable[[int], bool] | None):
        self.sampler, self.should_stop = sampler, should_stop
        self.episodes: list[FinishedEpisode] = []
        self.preempted = False
        self.encode_seconds = self.encode_cpu_seconds = self.act_seconds = 0.0
        self.target = sampler.num_steps * sampler.num_envs  # env steps of this rollout
        self.committed = 0  # env steps recorded or in flight
        self.recorded = 0

    # --- StepConsumer --------------------------------------------------------------------------------

    def actions(self, groups: Sequence[int]) -> dict[int, list[Any]]:
        """Sample actions for the groups that go on, batched over them (see module docstring for who stops)."""
        sampler = self.sampler
        going = []
        for q in groups:
            group = sampler.groups[q]
            if group.stop or self.preempted or (sampler.completion and self.committed >= self.target):
                continue
            going.append(q)
            self.committed += len(group.env_indices)
        if not going:
            return {}
        parts = [sampler.groups[q].features for q in going]
        assert all(p is not None for p in parts)  # reset() / record() always leave the next observations encoded
        features = _cat_obs(parts)  # type: ignore[arg-type]
        began = time.perf_counter()
        with torch.no_grad():
            actions, logprobs, values = sampler.policy.act(features)  # a draw: PPO samples
            env_actions = sampler.policy.env_actions(features, actions)
        self.act_seconds += time.perf_counter() - began
        out: dict[int, list[Any]] = {}
        offset = 0
        for q in going:
            group = sampler.groups[q]
            n = len(group.env_indices)
            cut = slice(offset, offset + n)
            self._ensure_buffer(group, int(actions.shape[-1]))
            group.pending = (actions[cut], logprobs[cut], values[cut])
            out[q] = env_actions[cut]
            offset += n
        return out

    def record(self, groups: Sequence[int], step: StepBatch) -> None:
        """Store the transitions, bootstrap truncations, drop lost episodes; then decide who goes on."""
        sampler = self.sampler
        began, began_cpu = time.perf_counter(), time.process_time()
        with torch.no_grad():
            truncated = np.flatnonzero(step.truncated & ~step.lost)
            final_values = None
            if truncated.size:  # bootstrap from the episode's true final observation, not the reset one
                final_obs = [step.infos[i]["final_obs"] for i in truncated]
                final_values = sampler.policy.value(sampler.policy.encode(final_obs))
            next_features = sampler.policy.encode(step.obs)  # one batched encode over every ready group
        self.encode_seconds += time.perf_counter() - began
        self.encode_cpu_seconds += time.process_time() - began_cpu
        offset = 0
        for q in groups:
            group = sampler.groups[q]
            n = len(group.env_indices)
            rows = slice(offset, offset + n)
            final = None
            if final_values is not None:
                inside = (truncated >= offset) & (truncated < offset + n)
                if inside.any():
                    final = (truncated[inside] - offset, final_values[torch.as_tensor(np.flatnonzero(inside))])
            self._store(group, step, rows, final, _slice_obs(next_features, rows))
            offset += n
        # Straggler preemption: asked after each recorded step; once it says so, every group stops after
        # its step in flight.
        if self.should_stop is not None and not self.preempted:
            if sampler.completion:
                done = self.recorded // sampler.num_envs
            else:
                done = min(g.steps for g in sampler.groups)
            if done < sampler.num_steps and self.should_stop(done):
                self.preempted = True

    # --- helpers -------------------------------------------------------------------------------------

    def _store(
        self,
        group: _Group,
        step: StepBatch,
        rows: slice,
        final: tuple[np.ndarray, Tensor] | None,
        next_features: Obs,
    ) -> None:
        """One group's rows of ``step``: into its buffer, episode bookkeeping, whether it goes on."""
        buffer, pending = group.buffer, group.pending
        assert buffer is not None and pending is not None and group.features is not None
        episode_start, episode_return, episode_length = group.episode_start, group.episode_return, group.episode_length
        assert episode_start is not None and episode_return is not None and episode_length is not None
        actions, logprobs, values = pending
        t = buffer.step
        rewards, lost = step.rewards[rows], step.lost[rows]
        terminated, truncated = step.terminated[rows], step.truncated[rows]
        buffer.add(
            group.features,
            actions,
            logprobs,
            values,
            torch.as_tensor(rewards, dtype=torch.float32),
            torch.as_tensor(terminated),
            torch.as_tensor(truncated),
        )
        if final is not None:
            mask = torch.zeros(len(group.env_indices), dtype=torch.bool)
            mask[torch.as_tensor(final[0])] = True
            buffer.set_final_values(t, mask, final[1])
        group.features, group.pending = next_features, None
        self.recorded += len(group.env_indices)

        episode_return += rewards
        episode_length += 1
        infos, new_episode = step.infos[rows], step.new_episode[rows]
        for i in range(len(group.env_indices)):
            if lost[i]:
                buffer.drop_episode(i, max(int(episode_start[i]), 0))
            elif terminated[i] or truncated[i]:
                info = infos[i].get("final_info", {})
                self.episodes.append(
                    FinishedEpisode(
                        int(group.env_indices[i]),
                        float(episode_return[i]),
                        int(episode_length[i]),
                        bool(truncated[i]),
                        dict(info.get("episode_metrics", {})),
                    )
                )
            if new_episode[i]:
                episode_start[i] = t + 1
                episode_return[i], episode_length[i] = 0.0, 0
        group.stop = group.steps == self.sampler.capacity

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
        group.buffer = RolloutBuffer(self.sampler.capacity, len(group.env_indices), spec, act_dim, obs_dtype=dtype)


def _slice_obs(obs: Obs, rows: slice) -> Obs:
    """Rows ``rows`` of features (a tensor or a dict of them)."""
    return map_obs(obs, lambda x: x[rows])


def _cat_obs(parts: list[Obs]) -> Obs:
    """Concatenate features (tensors or dicts of them) along the batch dimension."""
    if len(parts) == 1:
        return parts[0]
    first = parts[0]
    if isinstance(first, dict):
        dict_parts = [p for p in parts if isinstance(p, dict)]
        assert len(dict_parts) == len(parts), "groups produced both dict and tensor observations"
        return {key: torch.cat([p[key] for p in dict_parts]) for key in first}
    tensor_parts = [p for p in parts if not isinstance(p, dict)]
    assert len(tensor_parts) == len(parts), "groups produced both dict and tensor observations"
    return torch.cat(tensor_parts)


def _concat(batches: list[Batch]) -> Batch:
    if len(batches) == 1:
        return batches[0]
    return Batch(
        obs=_cat_obs([b.obs for b in batches]),
        **{
            name: torch.cat([getattr(b, name) for b in batches])
            for name in ("actions", "logprobs", "values", "advantages", "returns")
        },
    )
