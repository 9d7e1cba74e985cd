"""Rollout collection for PPO: lost episodes dropped, partial rollouts, the double-buffered sampler on a
Ray pool (toy env with traceable observations), straggler preemption, and PPO on partial batches."""

import os
import signal
import sys

import gymnasium as gym
import numpy as np
import pytest
import ray.cloudpickle
import torch
from gymnasium import spaces

from clear.models.acting import VectorPolicy
from clear.models.actor_critic import MLPActorCritic
from clear.rl import PPOConfig, RolloutBuffer, ppo_update
from clear.rl.buffer import Batch
from clear.rl.collector import RolloutSampler
from clear.rollout import SimPoolConfig, SimulatorPool, derive_seed
from clear.rollout.preemption import PreemptionConfig, StragglerCheck, start_rollout_board

# Ray workers cannot import this test module (tests/ is not on their path): ship its envs by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

HORIZON = 7  # toy episodes terminate after this many steps


class TraceEnv(gym.Env):
    """obs = [episode tag, step t, env index]; reward 1 per step; terminates after HORIZON steps.

    The episode tag (seed mod 10^6) plus t identifies every transition, so a test can check that
    the batch's trajectories are contiguous and belong to one episode each.
    """

    def __init__(self, index: int):
        self.index = index
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self._tag, self._t = 0, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._tag, self._t = (seed or 0) % 1_000_000, 0
        return self._obs(), {}

    def step(self, action):
        self._t += 1
        return self._obs(), 1.0, self._t >= HORIZON, False, {"episode_metrics": {"route_completion": 100.0}}

    def _obs(self):
        return np.array([self._tag, self._t, self.index], dtype=np.float32)


def make_trace_env(index: int) -> gym.Env:
    return TraceEnv(index)


class KillingPolicy(VectorPolicy):
    """A VectorPolicy that SIGKILLs a simulator process at its ``kill_at``-th encode (mid-rollout)."""

    def __init__(self, agent, pid: int, kill_at: int):
        super().__init__(agent, np.array([-1.0]), np.array([1.0]))
        self.pid, self.kill_at, self.calls = pid, kill_at, 0

    def encode(self, observations):
        self.calls += 1
        if self.calls == self.kill_at:
            os.kill(self.pid, signal.SIGKILL)
        return super().encode(observations)


# --- buffer and PPO pieces (no Ray) ---------------------------------------------------------------------
def _filled_buffer(steps=6, envs=2, terminal_step=1):
    """Env 1's first episode terminates at ``terminal_step``; its next one runs to the end."""
    buffer = RolloutBuffer(steps, envs, (3,), act_dim=1)
    for t in range(steps):
        obs = torch.tensor([[0.0, t, e] for e in range(envs)])
        terminated = torch.tensor([False, t == terminal_step])
        buffer.add(
            obs,
            torch.zeros(envs, 1),
            torch.zeros(envs),
            torch.zeros(envs),
            torch.ones(envs),
            terminated,
            torch.zeros(envs, dtype=torch.bool),
        )
    return buffer


def test_dropped_episode_steps_leave_the_batch_and_cut_gae():
    buffer = _filled_buffer()
    buffer.drop_episode(env=1, first_step=2)  # env 1's second episode (steps 2..5) was lost
    assert buffer.num_valid == 6 + 2
    batch = buffer.finish(torch.zeros(2), gamma=1.0, lam=1.0)
    kept = sorted((int(o[2]), int(o[1])) for o in batch.obs)
    assert kept == [(0, t) for t in range(6)] + [(1, 0), (1, 1)]
    # Env 1's steps 0-1 are its intact first episode (terminated at step 1): returns 2, 1.
    env1 = {int(o[1]): float(r) for o, r in zip(batch.obs, batch.returns, strict=True) if int(o[2]) == 1}
    assert env1 == {0: 2.0, 1: 1.0}
    with pytest.raises(ValueError, match="first_step"):
        buffer.drop_episode(env=0, first_step=9)


def test_partial_rollout_finishes_only_when_allowed():
    buffer = RolloutBuffer(5, 2, (3,), act_dim=1)
    for _ in range(3):
        buffer.add(
            torch.zeros(2, 3),
            torch.zeros(2, 1),
            torch.zeros(2),
            torch.zeros(2),
            torch.ones(2),
            torch.zeros(2, dtype=torch.bool),
            torch.zeros(2, dtype=torch.bool),
        )
    with pytest.raises(RuntimeError, match="incomplete"):
        buffer.finish(torch.zeros(2), 0.99, 0.95)
    batch = buffer.finish(torch.zeros(2), gamma=1.0, lam=1.0, partial=True)
    assert len(batch) == 6
    assert sorted(batch.returns.tolist()) == [1.0, 1.0, 2.0, 2.0, 3.0, 3.0]


def _random_batch(n, obs_dim=3):
    generator = torch.Generator().manual_seed(n)
    return Batch(
        obs=torch.randn(n, obs_dim, generator=generator),
        actions=torch.randn(n, 1, generator=generator),
        logprobs=torch.randn(n, generator=generator) - 1,
        values=torch.randn(n, generator=generator),
        advantages=torch.randn(n, generator=generator),
        returns=torch.randn(n, generator=generator),
    )


def test_partial_batch_takes_the_same_number_of_gradient_steps():
    config = PPOConfig(total_batch=64, minibatch=16, epochs=2)
    agent = MLPActorCritic(3, 1)
    optimizer = torch.optim.Adam(agent.parameters(), lr=1e-3)
    with pytest.raises(ValueError, match="needs 64"):
        ppo_update(agent, optimizer, _random_batch(40), config)
    stats = ppo_update(agent, optimizer, _random_batch(40), config, allow_partial=True)
    assert stats["minibatch_steps"] == 8  # 64 / 16 minibatches x 2 epochs, as with a full batch
    assert np.isfinite(stats["policy_loss"])
    # Fewer samples than minibatches: the 2 slots empty on every learner take no step (tests/test_ppo_partial.py).
    stats = ppo_update(agent, optimizer, _random_batch(2), config, allow_partial=True)
    assert stats["minibatch_steps"] == 4 and np.isfinite(stats["value_loss"])
    assert optimizer.state[next(iter(agent.parameters()))]["step"] == 12  # the refused call took no step


# --- the sampler on a Ray pool ------------------------------------------------------------------------
@pytest.fixture
def trace_pool(ray_cluster):
    pool = SimulatorPool(
        SimPoolConfig(num_actors=1, envs_per_actor=4, groups_per_actor=2, step_timeout_s=20, restart_timeout_s=60),
        make_trace_env,
    )
    yield pool
    pool.close()


def _trajectories(batch):
    """(env, episode tag) -> sorted step indices t of the observations in the batch."""
    runs = {}
    for obs in batch.obs:
        tag, t, env = (int(v) for v in obs)
        runs.setdefault((env, tag), []).append(t)
    return {key: sorted(ts) for key, ts in runs.items()}


def test_sampler_collects_full_rollouts_over_alternating_groups(trace_pool):
    torch.manual_seed(0)
    sampler = RolloutSampler(
        trace_pool,
        VectorPolicy(MLPActorCritic(3, 1), np.array([-1.0]), np.array([1.0])),
        num_steps=10,
        rollout_groups=2,
        gamma=1.0,
        gae_lambda=1.0,
    )
    assert [g.env_indices for g in sampler.groups] == [[0, 1], [2, 3]]
    sampler.reset(seed=3)
    first = sampler.collect()
    assert len(first.batch) == first.env_steps == 40 and first.dropped_steps == 0 and not first.preempted
    assert first.steps_per_group == [10, 10]
    assert len(first.episodes) == 4 and all(e.length == HORIZON and e.episode_return == HORIZON for e in first.episodes)
    assert all(e.metrics == {"route_completion": 100.0} for e in first.episodes)
    for ts in _trajectories(first.batch).values():
        assert ts == list(range(ts[0], ts[0] + len(ts)))  # contiguous, one episode each
    second = sampler.collect()  # continues the same episodes: env steps 10..19 = t 3..6 then 0..5
    starts = sorted(ts[0] for ts in _trajectories(second.batch).values())
    assert starts == [0, 0, 0, 0, 3, 3, 3, 3]
    # The episodes carried over end inside this rollout, and a termination is not bootstrapped:
    # with gamma = lambda = 1 the return at their step t is exactly HORIZON - t.
    carried = {key for key, ts in _trajectories(second.batch).items() if ts[0] == 3}
    checked = 0
    for obs, ret in zip(second.batch.obs, second.batch.returns, strict=True):
        if (int(obs[2]), int(obs[0])) in carried:
            assert float(ret) == pytest.approx(HORIZON - int(obs[1]))
            checked += 1
    assert checked == 4 * 4


def test_killed_simulator_mid_rollout_drops_only_the_lost_episodes(trace_pool):
    torch.manual_seed(0)
    pid = trace_pool.pids()[0]
    # encode calls: 2 at reset, then one per group step: the 9th is group 1's step 4 of the first rollout.
    policy = KillingPolicy(MLPActorCritic(3, 1), pid, kill_at=9)
    sampler = RolloutSampler(trace_pool, policy, num_steps=12, rollout_groups=2)
    sampler.reset(seed=5)
    rollout = sampler.collect()
    assert trace_pool.restarts == [1]
    assert rollout.lost_episodes == 4  # every env of the killed actor, each reported once
    assert rollout.env_steps == 48 and len(rollout.batch) == rollout.env_steps - rollout.dropped_steps
    assert rollout.dropped_steps > 0
    for (env, tag), ts in _trajectories(rollout.batch).items():
        assert ts == list(range(ts[0], ts[0] + len(ts))), f"env {env} episode {tag}: spliced steps {ts}"
    # The episodes in flight at the crash began in this rollout: none of their steps is kept...
    lost_tags = {(g, derive_seed(5, g) % 1_000_000) for g in range(4)}
    assert not lost_tags & set(_trajectories(rollout.batch))
    # ...and the replacement episodes, started at t = 0 after the restart, are.
    assert all(ts[0] == 0 for ts in _trajectories(rollout.batch).values())
    stats = ppo_update(
        policy.agent,
        torch.optim.Adam(policy.agent.parameters(), lr=1e-3),
        rollout.batch,
        PPOConfig(total_batch=48, minibatch=12, epochs=1),
        allow_partial=True,
    )
    assert stats["minibatch_steps"] == 4


def test_straggler_check_preempts_after_the_threshold(ray_cluster, trace_pool):
    board = start_rollout_board()
    config = PreemptionConfig(threshold=0.5, min_fraction=0.25, poll_every=1)
    check = StragglerCheck(board, config, world_size=2, num_steps=40, update=0)
    assert not check(5)  # nobody done yet
    peer = StragglerCheck(board, config, world_size=2, num_steps=40, update=0)
    peer.finished()  # 1 of 2 learners done = the 0.5 threshold
    assert not check(9)  # below min_fraction (10 of 40 steps)
    assert check(10)
    assert not StragglerCheck(board, config, world_size=2, num_steps=40, update=1)(20)  # per update
    # A restarted learner group (new attempt id) does not see its predecessor's counts.
    assert not StragglerCheck(board, config, world_size=2, num_steps=40, update=0, attempt=1)(20)
    assert not StragglerCheck(None, config, world_size=1, num_steps=40, update=0)(39)  # one learner: off

    sampler = RolloutSampler(
        trace_pool, VectorPolicy(MLPActorCritic(3, 1), np.array([-1.0]), np.array([1.0])), num_steps=40
    )
    sampler.reset(seed=1)
    rollout = sampler.collect(should_stop=lambda steps_done: steps_done >= 6)
    assert rollout.preempted and all(6 <= s <= 7 for s in rollout.steps_per_group)
    assert len(rollout.batch) == rollout.env_steps == 2 * sum(rollout.steps_per_group)
