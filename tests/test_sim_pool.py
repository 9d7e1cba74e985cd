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

from clear.cluster.connection import ClusterConfig
from clear.config import ConfigError, load_config
from clear.rollout.sim_host import EnvsNotReset, MissingExpertError, SimulatorHost, derive_seed, gcs_actor_field
from clear.rollout.sim_pool import SimPoolConfig, SimulatorPool
from clear.rollout.sim_recovery import SimulatorUnavailable
from clear.rollout.step_batch import LostEpisode, StepBatch
from clear.sim_link import SimulatorLost

# Ray workers cannot import this test module (tests/ is not on their path): ship its envs by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

HORIZON = 5  # toy episodes terminate after this many steps
HANG_ACTION = 99  # makes the toy env hang, to exercise the step timeout
SLOW_ACTION = 98  # makes one toy step take SLOW_S, to kill an actor while its calls are in flight
SLOW_S = 1.0
LOST_ACTION = 97  # makes the toy env raise SimulatorLost, as a CARLA env whose server stopped answering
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
        if action == SLOW_ACTION:
            time.sleep(SLOW_S)
        if action == LOST_ACTION:
            raise SimulatorLost("127.0.0.1:2000", 3, "time-out of 10000ms while waiting for the simulator")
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
        settings = dict(
            num_actors=2, envs_per_actor=2, num_cpus_per_actor=1.0, step_timeout_s=20.0, restart_timeout_s=30.0
        )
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
    timing = pool.timing()  # monitoring a dead actor gives None (or its restarted self), never an error
    assert timing[0] is None or timing[0]["steps"] == 0
    assert timing[1]["steps"] == 4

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


def wait_for_restart(pool: SimulatorPool, actor_index: int, old_pid: int) -> None:
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        try:
            if ray.get(pool.actors[actor_index].pid.remote(), timeout=5) != old_pid:
                return
        except ray.exceptions.ActorUnavailableError:  # a call racing the crash
            time.sleep(0.05)
    raise AssertionError(f"actor {actor_index} was not restarted within 20 s")


def test_actor_restarted_between_steps_is_reported_lost(ray_cluster, make_pool):
    pool = make_pool(max_restarts=2)
    pool.reset(seed=0)
    old_pid = pool.pids()[1]
    os.kill(old_pid, signal.SIGKILL)
    wait_for_restart(pool, 1, old_pid)  # so that the next step reaches the new, never-reset process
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


def test_lost_simulator_server_is_a_crashed_actor_reported_lost(ray_cluster, make_pool):
    pool = make_pool(max_restarts=1)
    pool.reset(seed=0)
    batch = pool.step([0, 0, LOST_ACTION, 0])  # env 2 (actor 1) loses its server
    assert [(e.env_index, e.actor_index) for e in batch.lost_episodes] == [(2, 1), (3, 1)]
    assert (
        "simulator server lost" in batch.lost_episodes[0].reason and "127.0.0.1:2000" in batch.lost_episodes[0].reason
    )
    assert steps_of(batch.obs) == [1, 1, 0, 0]  # actor 1 restarted, its envs reset
    assert steps_of(pool.step([0] * 4).obs) == [2, 2, 1, 1]


def test_killing_a_hung_actor_returns_only_once_ray_counts_its_restart(ray_cluster, make_pool):
    # ray.kill returns while the GCS still shows the old process ALIVE; a reset sent in that window ran on
    # the doomed process and the next step lost the actor's episodes a second time (a flaky CI failure).
    pool = make_pool(max_restarts=1)
    pool.reset(seed=0)
    actor_id = pool.actors[1]._actor_id.hex()
    pool._kill_for_restart(1)
    assert gcs_actor_field(actor_id, "NumRestarts") == 1
    pool.reset(seed=0)
    assert steps_of(pool.step([0] * 4).obs) == [1, 1, 1, 1]


def test_exhausted_restarts_raise_simulator_unavailable(ray_cluster, make_pool):
    pool = make_pool(max_restarts=0, step_timeout_s=5.0, restart_timeout_s=10.0)
    pool.reset(seed=0)
    os.kill(pool.pids()[1], signal.SIGKILL)
    started = time.monotonic()
    with pytest.raises(SimulatorUnavailable, match="simulator actor 1 is unavailable") as raised:
        pool.step([0] * 4)
    assert raised.value.actor_index == 1
    assert time.monotonic() - started < 5.0  # detected, not waited out


# --- groups (double-buffering inside an actor) ----------------------------------------------------


def toy_policy(obs: np.ndarray) -> int:
    """A deterministic action that depends on the observation, so diverging rollouts show up."""
    return int(obs[1] + obs[2]) % 4


def rollout_with_step(pool: SimulatorPool, seed: int, steps: int) -> dict[int, list[tuple]]:
    """Per env: (obs, reward, terminated, episode id, prev episode id, expert) of each step via pool.step()."""
    obs = pool.reset(seed=seed)
    trace: dict[int, list[tuple]] = {g: [] for g in range(pool.num_envs)}
    for _ in range(steps):
        batch = pool.step([toy_policy(o) for o in obs], with_expert=True)
        for row, g in enumerate(batch.env_indices.tolist()):
            trace[g].append(
                (
                    batch.obs[row].tolist(),
                    batch.rewards[row],
                    bool(batch.terminated[row]),
                    int(batch.episode_ids[row]),
                    int(batch.prev_episode_ids[row]),
                    batch.infos[row]["expert_action"],
                )
            )
        obs = batch.obs
    return trace


def rollout_double_buffered(pool: SimulatorPool, seed: int, steps: int) -> dict[int, list[tuple]]:
    """The same rollout, each group resubmitted as soon as its own reply is in (no barrier)."""
    obs = pool.reset(seed=seed)
    trace: dict[int, list[tuple]] = {g: [] for g in range(pool.num_envs)}
    done = [0] * pool.num_groups
    for q in range(pool.num_groups):
        envs = pool.group_env_range(q)
        pool.submit_step(q, [toy_policy(obs[g]) for g in envs], with_expert=True)
    while pool.in_flight:
        (q,) = pool.wait(pool.in_flight)
        batch = pool.collect([q])
        assert batch.env_indices.tolist() == list(pool.group_env_range(q))
        for row, g in enumerate(batch.env_indices.tolist()):
            trace[g].append(
                (
                    batch.obs[row].tolist(),
                    batch.rewards[row],
                    bool(batch.terminated[row]),
                    int(batch.episode_ids[row]),
                    int(batch.prev_episode_ids[row]),
                    batch.infos[row]["expert_action"],
                )
            )
        done[q] += 1
        if done[q] < steps:
            pool.submit_step(q, [toy_policy(o) for o in batch.obs], with_expert=True)
    return trace


def test_group_helpers_follow_the_actor_major_layout(ray_cluster, make_pool):
    pool = make_pool(envs_per_actor=4, groups_per_actor=2)
    assert (pool.num_groups, pool.envs_per_group, pool.groups_per_actor) == (4, 2, 2)
    assert [list(pool.group_env_range(q)) for q in range(4)] == [[0, 1], [2, 3], [4, 5], [6, 7]]
    assert [pool.group_actor(q) for q in range(4)] == [0, 0, 1, 1]
    assert list(pool.actor_groups(1)) == [2, 3]


def test_group_stepping_matches_whole_actor_stepping(ray_cluster, make_pool):
    steps = 2 * HORIZON + 2  # crosses two autoresets
    traces = {}
    for groups in (1, 2, 4):
        pool = make_pool(envs_per_actor=4, groups_per_actor=groups)
        traces[groups, "step"] = rollout_with_step(pool, seed=11, steps=steps)
        assert [t["step_calls"] for t in pool.timing()] == [steps] * 2  # step(): one call per actor
        traces[groups, "double_buffered"] = rollout_double_buffered(pool, seed=11, steps=steps)
        assert [t["step_calls"] for t in pool.timing()] == [steps + groups * steps] * 2  # then one per group
        assert [t["steps"] for t in pool.timing()] == [2 * steps * 4] * 2
        pool.close()

    def relative_ids(trace):  # episode ids count on across resets: compare them from each rollout's start
        return {
            g: [(*row[:3], row[3] - rows[0][4], row[4] - rows[0][4], row[5]) for row in rows]
            for g, rows in trace.items()
        }

    reference = relative_ids(traces[1, "step"])
    assert all(len(rows) == steps for rows in reference.values())
    assert {row[3] for rows in reference.values() for row in rows} == {0, 1, 2}  # autoresets happened
    for key, trace in traces.items():
        assert relative_ids(trace) == reference, key


def test_killed_actor_with_two_groups_in_flight_loses_each_env_once(ray_cluster, make_pool):
    pool = make_pool(envs_per_actor=4, groups_per_actor=2, max_restarts=2)
    pool.reset(seed=0)
    pool.step([0] * 8)
    old_pids = pool.pids()
    # Both groups of actor 0 in flight (group 0 running, group 1 queued behind it), actor 1's too.
    for q in range(4):
        pool.submit_step(q, [SLOW_ACTION if q < 2 else 0] * 2)
    time.sleep(0.3)
    os.kill(old_pids[0], signal.SIGKILL)

    first = pool.collect([0])
    assert [(e.env_index, e.actor_index) for e in first.lost_episodes] == [(0, 0), (1, 0)]
    assert "died" in first.lost_episodes[0].reason
    assert first.lost.all() and first.new_episode.all() and steps_of(first.obs) == [0, 0]
    assert first.prev_episode_ids.tolist() == [0, 0] and first.episode_ids.tolist() == [1, 1]
    assert pool.restarts == [1, 0]
    # Group 1 was recovered with its actor: its slot holds its lost rows, ready at once, reported once.
    assert pool.in_flight == [1, 2, 3] and pool.wait([1], timeout=0) == [1]
    second = pool.collect([1])
    assert [(e.env_index, e.actor_index) for e in second.lost_episodes] == [(2, 0), (3, 0)]
    assert second.lost.all() and steps_of(second.obs) == [0, 0] and second.episode_ids.tolist() == [1, 1]
    assert seeds_of(first.obs + second.obs) == [derive_seed(derive_seed(0, g), 2**31 - 1, 1) for g in range(4)]
    other = pool.collect([2, 3])
    assert not other.lost.any() and other.lost_episodes == [] and steps_of(other.obs) == [2] * 4

    assert pool.restarts == [1, 0]  # recovered once, not once per group
    new_pids = pool.pids()
    assert new_pids[0] != old_pids[0] and new_pids[1] == old_pids[1]
    assert ray.get(pool.actors[0].incarnation.remote()) == 1
    batch = pool.step([0] * 8)  # stepping continues normally
    assert steps_of(batch.obs) == [1, 1, 1, 1, 3, 3, 3, 3] and not batch.lost.any()
    assert batch.episode_ids.tolist() == [1, 1, 1, 1, 0, 0, 0, 0] and not batch.new_episode.any()


def test_group_that_finished_before_the_crash_is_still_reported_lost(ray_cluster, make_pool):
    pool = make_pool(envs_per_actor=4, groups_per_actor=2, num_actors=1, max_restarts=2)
    pool.reset(seed=0)
    (pid,) = pool.pids()
    fast = pool.submit_step(0, [0, 0])
    pool.submit_step(1, [SLOW_ACTION] * 2)
    ray.wait([fast])  # group 0 finished on the old process; group 1 is running
    os.kill(pid, signal.SIGKILL)
    # Its reply describes episodes that the recovery reset replaced, so it is discarded: all 4 lost once.
    batch = pool.collect([0, 1])
    assert [e.env_index for e in batch.lost_episodes] == [0, 1, 2, 3]
    assert batch.lost.all() and steps_of(batch.obs) == [0] * 4 and batch.episode_ids.tolist() == [1] * 4
    assert pool.restarts == [1] and pool.in_flight == []
    assert steps_of(pool.step([0] * 4).obs) == [1] * 4


@pytest.mark.parametrize("next_step", ["submit_step", "step"])
def test_idle_group_of_a_crashed_actor_is_reported_lost_on_its_next_step(ray_cluster, make_pool, next_step):
    pool = make_pool(envs_per_actor=4, groups_per_actor=2, num_actors=1, max_restarts=2)
    pool.reset(seed=0)
    pool.step([0] * 4)
    (pid,) = pool.pids()
    pool.submit_step(0, [SLOW_ACTION] * 2)  # group 1 has nothing in flight
    time.sleep(0.3)
    os.kill(pid, signal.SIGKILL)
    first = pool.collect([0])
    assert [e.env_index for e in first.lost_episodes] == [0, 1] and pool.restarts == [1]
    # Group 1's envs were reset by the recovery: its next step is not executed, it reports the loss.
    if next_step == "submit_step":
        pool.submit_step(1, [0, 0], with_expert=True)
        assert pool.wait([1], timeout=0) == [1]
        second = pool.collect([1])
    else:  # group 0 steps, group 1 reports its loss
        both = pool.step([0] * 4, with_expert=True)
        assert both.lost.tolist() == [False, False, True, True] and steps_of(both.obs[:2]) == [1, 1]
        second = StepBatch(
            **{name: (value[2:] if name != "lost_episodes" else value) for name, value in vars(both).items()}
        )
    assert [e.env_index for e in second.lost_episodes] == [2, 3] and second.lost.all()
    assert steps_of(second.obs) == [0, 0] and [info["expert_action"] for info in second.infos] == [0, 0]
    assert second.prev_episode_ids.tolist() == [0, 0] and second.episode_ids.tolist() == [1, 1]
    batch = pool.step([0] * 4)
    assert not batch.lost.any() and pool.restarts == [1]
    assert steps_of(batch.obs) == ([1] * 4 if next_step == "submit_step" else [2, 2, 1, 1])


def test_second_crash_before_a_lost_group_is_collected_reports_it_once(ray_cluster, make_pool):
    pool = make_pool(envs_per_actor=4, groups_per_actor=2, num_actors=1, max_restarts=3)
    pool.reset(seed=0)
    for _ in range(2):
        pid = pool.pids()[0]
        pool.submit_step(0, [SLOW_ACTION] * 2)
        if 1 not in pool.in_flight:
            pool.submit_step(1, [0, 0])
        time.sleep(0.3)
        os.kill(pid, signal.SIGKILL)
        batch = pool.collect([0])
        assert [e.env_index for e in batch.lost_episodes] == [0, 1]
    assert pool.restarts == [2]
    batch = pool.collect([1])  # lost in the first crash, reset again in the second: reported once
    assert [e.env_index for e in batch.lost_episodes] == [2, 3] and steps_of(batch.obs) == [0, 0]
    assert batch.prev_episode_ids.tolist() == [0, 0] and batch.episode_ids.tolist() == [1, 1]
    assert seeds_of(batch.obs) == [derive_seed(derive_seed(0, g), 2**31 - 1, 1) for g in (2, 3)]
    batch = pool.step([0] * 4)
    assert steps_of(batch.obs) == [1] * 4 and batch.episode_ids.tolist() == [2, 2, 1, 1]


# --- bad input ------------------------------------------------------------------------------------


def test_wrong_number_of_actions_names_both_counts(ray_cluster, make_pool):
    pool = make_pool(envs_per_actor=4)  # 2 actors x 2 groups of 2 envs
    with pytest.raises(RuntimeError, match="reset"):
        pool.step([0] * 8)
    pool.reset(seed=0)
    with pytest.raises(ValueError, match="expected 8 actions .* got 3"):
        pool.step([0] * 3)
    with pytest.raises(ValueError, match="expected 2 actions for group 3 \\(actor 1, envs 6..7\\), got 1"):
        pool.submit_step(3, [0])
    pool.submit_step(0, [0, 0])
    with pytest.raises(RuntimeError, match="already has a step in flight"):
        pool.submit_step(0, [0, 0])
    with pytest.raises(RuntimeError, match="steps in flight on groups \\[0\\]"):
        pool.reset(seed=0)
    with pytest.raises(RuntimeError, match="step\\(\\) with steps in flight on groups \\[0\\]"):
        pool.step([0] * 8)
    assert steps_of(pool.collect([0]).obs) == [1, 1]


def test_bad_group_index_is_a_clear_error(ray_cluster, make_pool):
    pool = make_pool()  # 2 actors x 2 groups of 1 env
    pool.reset(seed=0)
    for bad in (4, -1, 1.0, True):
        with pytest.raises(IndexError, match=r"group_index must be an int in \[0, 4\) \(2 actors x 2 groups\)"):
            pool.submit_step(bad, [0])
    with pytest.raises(IndexError, match="group_index"):
        pool.collect([7])
    with pytest.raises(IndexError, match="group_index"):
        pool.group_env_range(4)
    with pytest.raises(RuntimeError, match=r"no step in flight on groups \[2\]"):
        pool.collect([2])
    pool.submit_step(2, [0])
    with pytest.raises(ValueError, match="distinct"):
        pool.collect([2, 2])
    with pytest.raises(ValueError, match="num_returns"):
        pool.wait([2], num_returns=2)
    assert pool.wait([2]) == [2] and pool.in_flight == [2]
    batch = pool.collect([2])
    assert batch.env_indices.tolist() == [2] and steps_of(batch.obs) == [1] and pool.in_flight == []


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"num_actors": 0}, "num_actors"),
        ({"envs_per_actor": 0}, "envs_per_actor"),
        ({"groups_per_actor": 0}, "groups_per_actor"),
        ({"groups_per_actor": 3}, "groups_per_actor"),  # more groups than envs (envs_per_actor=2)
        ({"envs_per_actor": 6, "groups_per_actor": 4}, "groups_per_actor"),  # groups of unequal size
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
    assert load_config(SimPoolConfig, overrides=["envs_per_actor=3", "groups_per_actor=1"]).groups_per_actor == 1
    SimPoolConfig(envs_per_actor=6, groups_per_actor=3).validate()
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


def test_host_steps_a_subset_of_its_envs():
    host = SimulatorHost(make_env, [4, 5, 6, 7])  # in-process, no Ray
    host.reset([1, 2, 3, 4])
    assert [int(obs[2]) for obs, *_ in host.step([1, 2], envs=slice(2, 4))] == [6, 7]
    assert [int(obs[2]) for obs, *_ in host.step([1], envs=(0,))] == [4]
    assert [int(obs[1]) for obs, *_ in host.step([0] * 4)] == [2, 1, 2, 2]  # the others stayed untouched
    assert host.expert_actions(envs=slice(0, 2)) == [2, 1]
    assert host.timing()["steps"] == 7
    with pytest.raises(ValueError, match="expected 2 actions .* got 1"):
        host.step([0], envs=slice(0, 2))
    with pytest.raises(IndexError, match="local env indices"):
        host.step([0], envs=[4])
    with pytest.raises(IndexError, match="local env indices"):
        host.step([0, 0], envs=[1, 1])


# --- reset_envs and autoreset off on the Ray pool ----------------------------------------------------


def test_reset_envs_after_a_crash_supersedes_the_unreported_loss(ray_cluster, make_pool):
    pool = make_pool(envs_per_actor=4, groups_per_actor=2, num_actors=1, max_restarts=2, autoreset=False)
    pool.reset(seed=0)
    (pid,) = pool.pids()
    pool.submit_step(0, [SLOW_ACTION] * 2)  # group 1 has nothing in flight
    time.sleep(0.3)
    os.kill(pid, signal.SIGKILL)
    assert pool.collect([0]).lost.all()
    # Env 2 gets a new episode of the caller's choosing before group 1's loss was reported.
    obs, infos = pool.reset_envs([2], [77], with_expert=True)
    assert seeds_of(obs) == [77] and infos[0]["expert_action"] == 0
    pool.submit_step(1, [1, 1])  # not executed: the report of the crash comes first
    batch = pool.collect([1])
    assert batch.lost.tolist() == [False, True] and [e.env_index for e in batch.lost_episodes] == [3]
    assert batch.active.tolist() == [False, True] and batch.obs[0] is None  # env 2 is still at its reset
    assert batch.episode_ids.tolist() == [2, 1] and batch.prev_episode_ids.tolist() == [2, 0]
    batch = pool.step([1, 1, 1, 1])
    assert steps_of(batch.obs) == [1] * 4 and seeds_of(batch.obs)[2] == 77 and batch.active.all()


@pytest.mark.parametrize("restarted_first", [False, True])
def test_reset_envs_on_a_dead_actor_recovers_it_and_resets_on_the_new_one(ray_cluster, make_pool, restarted_first):
    pool = make_pool(max_restarts=2, autoreset=False)  # 2 actors x 2 groups of 1 env
    pool.reset(seed=0)
    pool.step([1] * 4)
    pool.submit_step(2, [1])  # actor 1 busy: it keeps its episode
    old = pool.pids()
    os.kill(old[0], signal.SIGKILL)
    if restarted_first:  # the reset reaches the new, never-reset process instead of the dead one
        wait_for_restart(pool, 0, old[0])
    obs, _ = pool.reset_envs([0], [5], [{"route_id": 3}])
    assert seeds_of(obs) == [5] and steps_of(obs) == [0] and pool.restarts == [1, 0]
    assert pool.pids()[0] != old[0]
    # Env 0 was reset by the caller: not lost; env 1 (same actor, idle group) is reported lost once.
    pool.submit_step(0, [1])
    pool.submit_step(1, [1])
    batch = pool.collect([0, 1, 2])
    assert batch.lost.tolist() == [False, True, False] and batch.active.tolist() == [False, True, True]
    assert batch.obs[0] is None and steps_of(batch.obs[1:]) == [0, 2]
    pool.submit_step(3, [1])
    with pytest.raises(RuntimeError, match=r"reset_envs\(\) on envs of groups \[3\] with steps in flight"):
        pool.reset_envs([3], [1])
    assert steps_of(pool.collect([3]).obs) == [2]
