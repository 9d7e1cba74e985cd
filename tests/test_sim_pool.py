"""Tests of the simulator pool on a three-node local Ray cluster, with a tiny deterministic toy env.

The toy env's observation encodes (episode seed, step count, env index), so tests can read off which
episode an observation belongs to and how far it is, independently of the driving env.
"""

from __future__ import annotations

import os
import signal
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import ray
import ray.cloudpickle
from gymnasium import spaces

from clear.config import ConfigError, load_config
from clear.platform.cluster import ClusterConfig
from clear.platform.sim_pool import (
    EnvsNotReset,
    LostEpisode,
    MissingExpertError,
    SimPoolConfig,
    SimulatorHost,
    SimulatorPool,
    SimulatorUnavailable,
    derive_seed,
)

# Ray workers cannot import this test module (tests/ is not on their path): ship its envs by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

HORIZON = 5  # toy episodes terminate after this many steps
HANG_ACTION = 99  # makes the toy env hang, to exercise the step timeout
SEED_NONE = -1  # obs[0] for an unseeded episode


class PlainCounterEnv(gym.Env):
    """obs = [episode seed, step count, env index]; reward = action; terminates after HORIZON steps."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, index: int):
        self.index = index
        self.observation_space = spaces.Box(SEED_NONE, 2**40, shape=(3,), dtype=np.int64)
        self.action_space = spaces.Discrete(100)
        self.render_mode = "rgb_array"
        self._seed = SEED_NONE
        self._t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._seed = SEED_NONE if seed is None else seed
        self._t = 0
        return self._obs(), {"env_index": self.index}

    def step(self, action):
        if action == HANG_ACTION:
            time.sleep(60)
        self._t += 1
        return self._obs(), float(action), self._t >= HORIZON, False, {"t": self._t}

    def render(self):
        return np.full((4, 4, 3), self._t, dtype=np.uint8)

    def _obs(self) -> np.ndarray:
        return np.array([self._seed, self._t, self.index], dtype=np.int64)


class CounterEnv(PlainCounterEnv):
    """PlainCounterEnv with an expert: its action is the step count modulo 3."""

    def expert_action(self) -> int:
        return self._t % 3


def make_env(index: int) -> gym.Env:
    # Wrapped, so the pool must reach expert_action() through env.unwrapped.
    return gym.wrappers.TimeLimit(CounterEnv(index), max_episode_steps=100)


def make_plain_env(index: int) -> gym.Env:
    return PlainCounterEnv(index)


def steps_of(obs: list[np.ndarray]) -> list[int]:
    return [int(o[1]) for o in obs]


def seeds_of(obs: list[np.ndarray]) -> list[int]:
    return [int(o[0]) for o in obs]


@pytest.fixture
def make_pool(ray_cluster):
    """Build pools of 2 actors x 2 envs on the sim node (filling its 2 CPUs); all closed at teardown."""
    pools: list[SimulatorPool] = []

    def build(factory=make_env, resource: str = "sim", **overrides) -> SimulatorPool:
        settings = dict(num_actors=2, envs_per_actor=2, num_cpus_per_actor=1.0, step_timeout_s=20.0,
                        restart_timeout_s=30.0)
        settings.update(overrides)
        pool = SimulatorPool(SimPoolConfig(**settings), factory, simulator_resource=resource)
        pools.append(pool)
        return pool

    yield build
    for pool in pools:
        pool.close()


# --- placement ----------------------------------------------------------------------------------


def test_actors_land_on_the_simulator_node_only(ray_cluster, make_pool):
    pool = make_pool()
    placement = pool.placement()
    assert placement == [ray_cluster.sim_node_id] * 2
    assert ray_cluster.head_node_id not in placement
    assert ray_cluster.learner_node_id not in placement


def test_unschedulable_pool_fails_with_a_clear_error(ray_cluster, make_pool):
    with pytest.raises(SimulatorUnavailable, match="not started within .*'no_such_node'"):
        make_pool(resource="no_such_node", restart_timeout_s=1.0)


# --- stepping, autoreset, determinism -------------------------------------------------------------


def test_batched_reset_step_and_same_step_autoreset(ray_cluster, make_pool):
    pool = make_pool()
    assert pool.num_envs == 4
    obs, infos = pool.reset(seed=7, return_info=True)
    roots = [derive_seed(7, g) for g in range(4)]
    assert [o.shape for o in obs] == [(3,)] * 4
    assert seeds_of(obs) == roots and steps_of(obs) == [0] * 4
    assert [int(o[2]) for o in obs] == [0, 1, 2, 3]
    assert [info["episode_seed"] for info in infos] == roots

    actions = [1, 2, 3, 4]
    for t in range(1, HORIZON):
        batch = pool.step(actions)
        assert len(batch) == 4 and batch.env_indices.tolist() == [0, 1, 2, 3]
        assert steps_of(batch.obs) == [t] * 4
        assert batch.rewards.tolist() == [1.0, 2.0, 3.0, 4.0]
        assert not batch.terminated.any() and not batch.truncated.any() and not batch.lost.any()
        assert batch.episode_ids.tolist() == [0] * 4 and not batch.new_episode.any()

    # The final step: terminal flags and reward of the last transition, obs of the next episode.
    batch = pool.step(actions)
    assert batch.terminated.all() and batch.new_episode.all() and not batch.lost.any()
    assert batch.rewards.tolist() == [1.0, 2.0, 3.0, 4.0]
    assert steps_of(batch.obs) == [0] * 4
    assert [int(info["final_obs"][1]) for info in batch.infos] == [HORIZON] * 4
    assert [info["final_info"]["t"] for info in batch.infos] == [HORIZON] * 4
    assert seeds_of(batch.obs) == [derive_seed(root, 1) for root in roots]
    assert batch.prev_episode_ids.tolist() == [0] * 4 and batch.episode_ids.tolist() == [1] * 4
    assert batch.lost_episodes == []


def test_same_seed_gives_the_same_episodes(ray_cluster, make_pool):
    pool = make_pool()

    def rollout(seed):
        trace = [np.stack(pool.reset(seed=seed))]
        trace += [np.stack(pool.step([g % 3 for g in range(4)]).obs) for _ in range(2 * HORIZON + 1)]
        return np.stack(trace)

    first, second, other = rollout(3), rollout(3), rollout(4)
    np.testing.assert_array_equal(first, second)
    assert not np.array_equal(first[:, :, 0], other[:, :, 0])
    assert len(set(first[:, :, 0].ravel().tolist())) == 4 * 3  # 3 distinct episodes per env


def test_expert_actions_render_and_timing(ray_cluster, make_pool):
    pool = make_pool()
    pool.reset(seed=0)
    pool.step([0] * 4)
    assert pool.expert_actions() == [1] * 4
    batch = pool.step([0] * 4, with_expert=True)
    assert [info["expert_action"] for info in batch.infos] == [2] * 4
    frames = pool.render()
    assert len(frames) == 4 and all(frame.shape == (4, 4, 3) and frame[0, 0, 0] == 2 for frame in frames)
    timing = pool.timing()
    assert [t["steps"] for t in timing] == [4, 4] and all(t["env_seconds"] >= 0 for t in timing)


def test_missing_expert_is_a_clear_error(ray_cluster, make_pool):
    pool = make_pool(factory=make_plain_env, num_actors=1)
    pool.reset(seed=0)
    with pytest.raises(MissingExpertError, match="no expert_action"):
        pool.expert_actions()


# --- crash tolerance ------------------------------------------------------------------------------


def test_killed_actor_reports_lost_episodes_and_recovers(ray_cluster, make_pool):
    pool = make_pool(max_restarts=2)
    pool.reset(seed=0)
    for _ in range(2):
        pool.step([0] * 4)
    old_pids = pool.pids()
    os.kill(old_pids[0], signal.SIGKILL)  # actor 0 dies mid-episode

    batch = pool.step([0] * 4)
    assert batch.lost_episodes == [
        LostEpisode(env_index=0, actor_index=0, reason=batch.lost_episodes[0].reason),
        LostEpisode(env_index=1, actor_index=0, reason=batch.lost_episodes[1].reason),
    ]
    assert batch.lost.tolist() == [True, True, False, False]
    assert steps_of(batch.obs) == [0, 0, 3, 3]  # fresh episodes on actor 0, actor 1 unaffected
    assert batch.episode_ids.tolist() == [1, 1, 0, 0]
    assert batch.prev_episode_ids.tolist() == [0, 0, 0, 0]
    assert batch.new_episode.tolist() == [True, True, False, False]
    assert not batch.terminated.any() and batch.rewards[:2].tolist() == [0.0, 0.0]
    # Replacement episodes are seeded, and differ from the lost ones.
    assert all(seed != SEED_NONE for seed in seeds_of(batch.obs)) and seeds_of(batch.obs)[0] != derive_seed(0, 0)

    new_pids = pool.pids()
    assert new_pids[0] != old_pids[0] and new_pids[1] == old_pids[1]
    assert pool.restarts == [1, 0]
    assert ray.get(pool.actors[0].incarnation.remote()) == 1
    assert pool.placement() == [ray_cluster.sim_node_id] * 2

    batch = pool.step([0] * 4)  # stepping continues normally
    assert steps_of(batch.obs) == [1, 1, 4, 4] and not batch.lost.any() and batch.lost_episodes == []
    assert batch.episode_ids.tolist() == [1, 1, 0, 0]


def test_actor_restarted_between_steps_is_reported_lost(ray_cluster, make_pool):
    pool = make_pool(max_restarts=2)
    pool.reset(seed=0)
    old_pid = pool.pids()[1]
    os.kill(old_pid, signal.SIGKILL)
    # Wait until Ray has restarted it, so that the next step reaches the new, never-reset process.
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        try:
            if ray.get(pool.actors[1].pid.remote(), timeout=5) != old_pid:
                break
        except ray.exceptions.ActorUnavailableError:  # a call racing the crash
            time.sleep(0.05)
    batch = pool.step([0] * 4)
    assert batch.lost.tolist() == [False, False, True, True]
    assert "restarted" in batch.lost_episodes[0].reason
    assert steps_of(batch.obs) == [1, 1, 0, 0]


def test_lost_node_moves_actor_to_another_simulator_node(ray_cluster, make_pool):
    # Two extra nodes offering a tag nobody else has; losing the actor's node must move it to the other.
    cluster = ray_cluster.cluster
    nodes = [cluster.add_node(num_cpus=1, resources={"sim_b": 1}) for _ in range(2)]
    try:
        pool = make_pool(resource="sim_b", num_actors=1, max_restarts=2)
        pool.reset(seed=0)
        pool.step([0, 0])
        (home,) = pool.placement()
        lost_node = next(node for node in nodes if node.node_id == home)
        cluster.remove_node(lost_node, allow_graceful=False)
        nodes.remove(lost_node)
        # The actor process can outlive its raylet by a moment and answer a step or two; then it is lost.
        deadline = time.monotonic() + 30
        batch = pool.step([0, 0])
        while not batch.lost.any() and time.monotonic() < deadline:
            time.sleep(0.1)
            batch = pool.step([0, 0])
        assert batch.lost.tolist() == [True, True] and steps_of(batch.obs) == [0, 0]
        assert pool.placement() == [nodes[0].node_id]
        assert steps_of(pool.step([0, 0]).obs) == [1, 1]
    finally:
        for node in nodes:
            cluster.remove_node(node)


def test_hung_actor_is_restarted_and_reported_lost(ray_cluster, make_pool):
    pool = make_pool(max_restarts=1, step_timeout_s=1.0)
    pool.reset(seed=0)
    batch = pool.step([0, 0, HANG_ACTION, 0])  # env 2 (actor 1) hangs
    assert [(e.env_index, e.actor_index) for e in batch.lost_episodes] == [(2, 1), (3, 1)]
    assert "no reply within" in batch.lost_episodes[0].reason
    assert steps_of(batch.obs) == [1, 1, 0, 0]
    assert steps_of(pool.step([0] * 4).obs) == [2, 2, 1, 1]


def test_exhausted_restarts_raise_simulator_unavailable(ray_cluster, make_pool):
    pool = make_pool(max_restarts=0, step_timeout_s=5.0, restart_timeout_s=10.0)
    pool.reset(seed=0)
    os.kill(pool.pids()[1], signal.SIGKILL)
    started = time.monotonic()
    with pytest.raises(SimulatorUnavailable, match="simulator actor 1 is unavailable") as raised:
        pool.step([0] * 4)
    assert raised.value.actor_index == 1
    assert time.monotonic() - started < 5.0  # detected, not waited out


# --- bad input ------------------------------------------------------------------------------------


def test_wrong_number_of_actions_names_both_counts(ray_cluster, make_pool):
    pool = make_pool()
    with pytest.raises(RuntimeError, match="reset"):
        pool.step([0] * 4)
    pool.reset(seed=0)
    with pytest.raises(ValueError, match="expected 4 actions .* got 3"):
        pool.step([0] * 3)
    with pytest.raises(ValueError, match="expected 2 actions for actor 1 .* got 1"):
        pool.submit_step(1, [0])
    pool.submit_step(0, [0, 0])
    with pytest.raises(RuntimeError, match="already has a step in flight"):
        pool.submit_step(0, [0, 0])
    assert steps_of(pool.collect([0]).obs) == [1, 1]


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"num_actors": 0}, "num_actors"),
        ({"envs_per_actor": 0}, "envs_per_actor"),
        ({"simulator_resource_per_actor": -1.0}, "simulator_resource_per_actor"),
        ({"simulator_resource_per_actor": 1.5}, "simulator_resource_per_actor"),
        ({"num_cpus_per_actor": -0.5}, "num_cpus_per_actor"),
        ({"max_restarts": -2}, "max_restarts"),
        ({"step_timeout_s": 0.0}, "step_timeout_s"),
        ({"restart_timeout_s": -1.0}, "restart_timeout_s"),
    ],
)
def test_invalid_pool_config_names_the_field(overrides, field):
    with pytest.raises(ConfigError, match=field):
        SimPoolConfig(**overrides).validate()
    with pytest.raises(ConfigError, match=field):  # the pool validates before starting anything
        SimulatorPool(SimPoolConfig(**overrides), make_env)


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"num_cpus": 0}, "num_cpus"),
        ({"simulator_resource": ""}, "simulator_resource"),
        ({"learner_resource": " "}, "learner_resource"),
        ({"simulator_resource": "accelerator_type:V100"}, "simulator_resource"),  # not offered locally
        ({"local_resources": {"sim": -1.0, "learner": 1.0}}, "local_resources"),
    ],
)
def test_invalid_cluster_config_names_the_field(overrides, field):
    with pytest.raises(ConfigError, match=field):
        ClusterConfig(**overrides).validate()


def test_configs_load_through_the_typed_loader():
    assert load_config(SimPoolConfig, overrides=["num_actors=4"]).num_actors == 4
    cluster = load_config(ClusterConfig, overrides=["address=auto", "simulator_resource=accelerator_type:V100"])
    assert cluster.address == "auto" and cluster.local_resources == {"sim": 2.0, "learner": 1.0}
    with pytest.raises(ConfigError, match="num_actors"):
        load_config(SimPoolConfig, overrides=["num_actors=0"])


def test_host_rejects_steps_before_reset_and_bad_counts():
    host = SimulatorHost(make_env, [0, 1])  # in-process, no Ray
    with pytest.raises(EnvsNotReset):
        host.step([0, 0])
    with pytest.raises(ValueError, match="expected 2 seeds .* got 1"):
        host.reset([1])
    host.reset([1, 2])
    assert [int(obs[1]) for obs, *_ in host.step([0, 0])] == [1, 1]
