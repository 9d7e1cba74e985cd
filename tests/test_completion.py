"""Completion-driven collection (``collection.mode=completion``): the same PPO batch accounting as the
group-synchronous mode, log-probs of the acting policy, and a slow, killed or hung simulator holding
only its own envs (toy env with traceable observations on a two-actor Ray pool)."""

import os
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import ray.cloudpickle
import torch
from gymnasium import spaces
from test_rollout import KillingPolicy  # pytest puts tests/ on sys.path (no __init__.py, prepend mode)

from clear.config import ConfigError
from clear.models.acting import VectorPolicy
from clear.models.actor_critic import MLPActorCritic
from clear.rl.collector import RolloutSampler
from clear.rollout import SimPoolConfig, SimulatorPool, derive_seed
from clear.rollout.stepper import CollectionConfig

ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

HORIZON = 5  # episodes terminate after this many steps
SLOW_ACTOR_ENVS = (2, 3)  # actor 1 of a 2 x 2 pool


class SlowTraceEnv(gym.Env):
    """obs = [episode tag, step t, env index]; a step sleeps ``FAST_S``, on actor 1's envs ``SLOW_S``.

    ``hang_at``: env 3 sleeps ``HANG_S`` on its ``hang_at``-th step (a stalled simulator), once: the
    ``marker`` file it creates keeps its restarted process from hanging again.
    """

    # The slow actor's step is 30x the fast one's so that the gap dwarfs a loaded machine's per-call
    # overhead: at 30 ms against 5 ms, CI on two busy cores once gave the groups [9, 8, 8, 7].
    FAST_S, SLOW_S, HANG_S = 0.005, 0.15, 60.0

    def __init__(self, index: int, hang_at: int = 0, marker: str = ""):
        self.index, self.hang_at, self.marker, self.calls = index, hang_at, marker, 0
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self._tag, self._t = 0, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._tag, self._t = (seed or 0) % 1_000_000, 0
        return self._obs(), {}

    def step(self, action):
        self.calls += 1
        time.sleep(self.SLOW_S if self.index in SLOW_ACTOR_ENVS else self.FAST_S)
        if self.index == 3 and self.calls == self.hang_at and not os.path.exists(self.marker):
            open(self.marker, "w").close()
            time.sleep(self.HANG_S)
        self._t += 1
        return self._obs(), 1.0, self._t >= HORIZON, False, {}

    def _obs(self):
        return np.array([self._tag, self._t, self.index], dtype=np.float32)


class HangingFactory:
    def __init__(self, hang_at: int = 0, marker: str = ""):
        self.hang_at, self.marker = hang_at, marker

    def __call__(self, index: int) -> gym.Env:
        return SlowTraceEnv(index, self.hang_at, self.marker)


def _pool(hang_at: int = 0, marker: str = "", step_timeout_s: float = 20.0) -> SimulatorPool:
    return SimulatorPool(
        SimPoolConfig(
            num_actors=2,
            envs_per_actor=2,
            groups_per_actor=2,  # 4 groups of one env: each env is its own call
            step_timeout_s=step_timeout_s,
            restart_timeout_s=60,
        ),
        HangingFactory(hang_at, marker),
    )


@pytest.fixture
def pool(ray_cluster):
    pool = _pool()
    yield pool
    pool.close()


def _steps(batch) -> list[tuple[int, int, int]]:
    """(env, episode tag, t) of every stored step."""
    return [(int(o[2]), int(o[0]), int(o[1])) for o in batch.obs]


def _assert_contiguous(steps: list[tuple[int, int, int]]) -> None:
    """No step stored twice, and every episode's steps are one gap-free run."""
    assert len(steps) == len(set(steps)), "a step was stored twice"
    runs: dict[tuple[int, int], list[int]] = {}
    for env, tag, t in steps:
        runs.setdefault((env, tag), []).append(t)
    for key, ts in runs.items():
        ts.sort()
        assert ts == list(range(ts[0], ts[0] + len(ts))), f"env/episode {key}: steps {ts} have a gap"


def _completion(**overrides) -> CollectionConfig:
    return CollectionConfig(mode="completion", **overrides)


def test_collection_config_names_the_bad_key():
    with pytest.raises(ConfigError, match="key .mode."):
        CollectionConfig(mode="async").validate()
    with pytest.raises(ConfigError, match="key .max_lead."):
        CollectionConfig(max_lead=0.5).validate()
    with pytest.raises(ConfigError, match="key .ready_envs."):
        CollectionConfig(ready_envs=0).validate()


def test_completion_rollouts_have_sync_accounting_and_the_acting_policys_logprobs(pool):
    torch.manual_seed(0)
    agent = MLPActorCritic(3, 1)
    policy = VectorPolicy(agent, np.array([-1.0]), np.array([1.0]))
    sync = RolloutSampler(pool, policy, num_steps=8, rollout_groups=2)
    sync.reset(seed=3)
    reference = sync.collect()
    assert reference.env_steps == len(reference.batch) == 32 and reference.steps_per_group == [8, 8, 8, 8]

    sampler = RolloutSampler(pool, policy, num_steps=8, collection=_completion())
    sampler.reset(seed=3)
    first, second = sampler.collect(), sampler.collect()
    for rollout in (first, second):
        # The same accounting as the synchronous rollout: num_steps x envs steps, all stored.
        assert rollout.env_steps == len(rollout.batch) == reference.env_steps
        assert rollout.dropped_steps == 0 and rollout.lost_episodes == 0
        assert sum(rollout.steps_per_group) == 32 and max(rollout.steps_per_group) <= sampler.capacity == 16
        # The slow actor's groups (2, 3) held only themselves: the fast ones took more of the steps.
        fast, slow = rollout.steps_per_group[:2], rollout.steps_per_group[2:]
        assert min(fast) > max(slow), rollout.steps_per_group
        _assert_contiguous(_steps(rollout.batch))
        # Every stored log-prob and value is the acting policy's (nothing updated it in between).
        with torch.no_grad():
            _, logprob, _, value = agent.get_action_and_value(rollout.batch.obs, rollout.batch.actions)
        torch.testing.assert_close(logprob, rollout.batch.logprobs)
        torch.testing.assert_close(value, rollout.batch.values)
    # The steps in flight at the first rollout's end were stored there, not lost and not repeated.
    _assert_contiguous(_steps(first.batch) + _steps(second.batch))
    assert pool.in_flight == []


def test_completion_rollout_drops_only_the_episodes_of_a_killed_simulator(pool):
    torch.manual_seed(0)
    pid = pool.pids()[1]
    policy = KillingPolicy(MLPActorCritic(3, 1), pid, kill_at=8)  # 4 encodes at reset, then one per ready set
    sampler = RolloutSampler(pool, policy, num_steps=10, collection=_completion())
    sampler.reset(seed=5)
    rollout = sampler.collect()
    assert pool.restarts == [0, 1]
    assert rollout.lost_episodes == 2  # both envs of the killed actor, each reported once
    assert rollout.env_steps == 40 and len(rollout.batch) == rollout.env_steps - rollout.dropped_steps
    assert rollout.dropped_steps > 0
    _assert_contiguous(_steps(rollout.batch))
    # The killed actor's first episodes were in flight at the kill: none of their steps is kept.
    lost_tags = {(g, derive_seed(5, g) % 1_000_000) for g in SLOW_ACTOR_ENVS}
    assert not lost_tags & {(env, tag) for env, tag, _ in _steps(rollout.batch)}


def test_a_hung_simulator_is_recovered_while_the_others_keep_stepping(ray_cluster, tmp_path):
    torch.manual_seed(0)
    # The rollout (~60 fast steps per env at 5 ms) outlasts the 1 s step timeout: the hang is caught mid-rollout.
    pool = _pool(hang_at=3, marker=str(tmp_path / "hung-once"), step_timeout_s=1.0)
    try:
        sampler = RolloutSampler(
            pool, VectorPolicy(MLPActorCritic(3, 1), np.array([-1.0]), np.array([1.0])), 60, collection=_completion()
        )
        sampler.reset(seed=7)
        began = time.monotonic()
        rollout = sampler.collect()
        took = time.monotonic() - began
        assert took < SlowTraceEnv.HANG_S / 2  # declared hung after step_timeout_s, not waited out
        assert pool.restarts == [0, 1]
        assert rollout.lost_episodes == 2
        assert rollout.env_steps == 240 and len(rollout.batch) == rollout.env_steps - rollout.dropped_steps
        # While actor 1 hung, actor 0's groups stepped on: they took most of the rollout.
        assert sum(rollout.steps_per_group[:2]) > 2 * sum(rollout.steps_per_group[2:])
        _assert_contiguous(_steps(rollout.batch))
    finally:
        pool.close()


class StampEnv(gym.Env):
    """Each step sleeps 50 ms and reports when it ran (to see whether two envs' steps overlapped)."""

    observation_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
    action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action):
        started = time.monotonic()
        time.sleep(0.05)
        return np.zeros(1, dtype=np.float32), 0.0, False, False, {"ran": (started, time.monotonic())}


@pytest.mark.parametrize("parallel", [False, True])
def test_parallel_envs_step_one_calls_envs_concurrently(parallel):
    from clear.rollout.local_pool import LocalSimulatorPool

    config = SimPoolConfig(num_actors=1, envs_per_actor=2, groups_per_actor=1, backend="local", parallel_envs=parallel)
    with LocalSimulatorPool(config, lambda index: StampEnv()) as pool:
        pool.reset(seed=0)
        batch = pool.step([np.zeros(1), np.zeros(1)])
    (a_start, a_end), (b_start, b_end) = (info["ran"] for info in batch.infos)
    overlapped = a_start < b_end and b_start < a_end
    assert overlapped == parallel
    assert pool.actors[0].timing()["steps"] == 2


def test_parallel_envs_run_an_actors_group_calls_concurrently(ray_cluster):
    config = SimPoolConfig(num_actors=1, envs_per_actor=2, groups_per_actor=2, parallel_envs=True)
    with SimulatorPool(config, lambda index: StampEnv()) as pool:
        pool.reset(seed=0)
        for q in range(2):
            pool.submit_step(q, [np.zeros(1)])
        batch = pool.collect([0, 1])
    (a_start, a_end), (b_start, b_end) = (info["ran"] for info in batch.infos)
    assert a_start < b_end and b_start < a_end  # the two groups' steps overlapped in the one actor
