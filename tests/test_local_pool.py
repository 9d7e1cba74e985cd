"""The in-process pool: the Ray pool's rows for the same seeds, reset to a route, autoreset off.

The toy env's observation encodes (episode seed, step count, env index), so a test reads off which
episode an observation belongs to; the Ray comparison runs on the session's local Ray cluster.
"""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np
import pytest
import ray.cloudpickle
from gymnasium import spaces

from clear.config import ConfigError
from clear.envs import DriveEnvFactory, make_env_config
from clear.rollout import LocalSimulatorPool, SimPoolConfig, SimulatorPool, StepBatch, build_pool, derive_seed

# Ray workers cannot import this test module (tests/ is not on their path): ship its envs by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

HORIZON = 4  # toy episodes terminate after this many steps


class ToyEnv(gym.Env):
    """obs = [episode seed, step count, env index]; reward = action; ends after HORIZON steps."""

    def __init__(self, index: int):
        self.index = index
        self.observation_space = spaces.Box(-1, 2**40, shape=(3,), dtype=np.int64)
        self.action_space = spaces.Discrete(10)
        self._seed, self._t = -1, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._seed, self._t = (-1 if seed is None else seed), 0
        return self._obs(), {"options": options}

    def step(self, action):
        self._t += 1
        return self._obs(), float(action), self._t >= HORIZON, False, {"t": self._t}

    def expert_action(self) -> int:
        return (self._t + self.index) % 3

    def _obs(self):
        return np.array([self._seed, self._t, self.index], dtype=np.int64)


def make_toy(index: int) -> gym.Env:
    return ToyEnv(index)


def local_pool(**overrides) -> LocalSimulatorPool:
    settings = dict(backend="local", num_actors=2, envs_per_actor=2, groups_per_actor=2)
    settings.update(overrides)
    pool = build_pool(SimPoolConfig(**settings), make_toy)
    assert isinstance(pool, LocalSimulatorPool)
    return pool


def rows(batch: StepBatch) -> list[tuple]:
    """Everything a consumer reads from a batch, comparable across pools."""
    out = []
    for i in range(len(batch)):
        info = batch.infos[i]
        out.append(
            (
                int(batch.env_indices[i]),
                None if batch.obs[i] is None else batch.obs[i].tolist(),
                float(batch.rewards[i]),
                bool(batch.terminated[i]),
                bool(batch.truncated[i]),
                bool(batch.lost[i]),
                bool(batch.new_episode[i]),
                bool(batch.active[i]),
                int(batch.episode_ids[i]),
                int(batch.prev_episode_ids[i]),
                info.get("expert_action"),
                info.get("episode_seed"),
                None if "final_obs" not in info else info["final_obs"].tolist(),
            )
        )
    return out


def policy(obs) -> int:
    return int(obs[1] + obs[2]) % 4


def drive(pool, autoreset: bool) -> list[list[tuple]]:
    """A fixed script through every pool call: reset, step, double-buffered groups, reset_envs, None actions."""
    trace = []
    obs, infos = pool.reset(seed=5, return_info=True)
    trace.append([(o.tolist(), info["episode_seed"]) for o, info in zip(obs, infos, strict=True)])
    finished: set[int] = set()
    for step in range(2 * HORIZON + 1):
        if step == 2:
            obs_r, infos_r = pool.reset_envs([3, 0], [11, 12], [{"route_id": 1}, None], with_expert=True)
            trace.append(
                [
                    (o.tolist(), i["episode_seed"], i["expert_action"], i["options"])
                    for o, i in zip(obs_r, infos_r, strict=True)
                ]
            )
            obs[3], obs[0] = obs_r
            finished -= {0, 3}
        if step % 2:
            actions = [None if g in finished else policy(obs[g]) for g in range(pool.num_envs)]
            batch = pool.step(actions, with_expert=True)
        else:  # the groups submitted one by one, collected in reverse order
            for q in range(pool.num_groups):
                envs = pool.group_env_range(q)
                pool.submit_step(q, [None if g in finished else policy(obs[g]) for g in envs], with_expert=True)
            assert pool.wait(list(range(pool.num_groups)), num_returns=pool.num_groups)
            batch = pool.collect(list(reversed(range(pool.num_groups))))
        trace.append(rows(batch))
        for i, g in enumerate(batch.env_indices.tolist()):
            if batch.active[i]:
                obs[g] = batch.obs[i]
            if not autoreset and (batch.terminated[i] or batch.truncated[i]):
                finished.add(g)
    return trace


@pytest.mark.parametrize("autoreset", [True, False])
def test_local_pool_gives_the_ray_pools_rows_for_the_same_seeds(ray_cluster, autoreset):
    settings = dict(num_actors=2, envs_per_actor=2, groups_per_actor=2, autoreset=autoreset)
    with SimulatorPool(SimPoolConfig(num_cpus_per_actor=0.5, step_timeout_s=20, **settings), make_toy) as remote:
        expected = drive(remote, autoreset)
    with local_pool(**settings) as local:
        assert (local.num_envs, local.num_groups, local.envs_per_group) == (4, 4, 1)
        assert drive(local, autoreset) == expected
    flat = [row for batch in expected[1:] if isinstance(batch[0][0], int) for row in batch]
    assert any(row[3] for row in flat)  # episodes ended inside the script
    assert any(not row[7] for row in flat) == (not autoreset)  # finished envs skipped only without autoreset


def test_seeds_and_episode_ids_follow_the_ray_pools_rules():
    pool = local_pool(envs_per_actor=1, groups_per_actor=1)
    obs, infos = pool.reset(seed=3, return_info=True)
    assert [int(o[0]) for o in obs] == [derive_seed(3, g) for g in range(2)]
    obs, infos = pool.reset_envs([1], [40])
    assert int(obs[0][0]) == 40 and infos[0]["episode_seed"] == 40
    for _ in range(HORIZON - 1):
        batch = pool.step([0, 0])
    assert batch.episode_ids.tolist() == [0, 1]  # env 1's reset started its episode 1
    batch = pool.step([0, 0])  # both episodes end: autoreset seeds derive from each env's last reset
    assert [int(o[0]) for o in batch.obs] == [derive_seed(derive_seed(3, 0), 1), derive_seed(40, 1)]
    assert batch.prev_episode_ids.tolist() == [0, 1] and batch.episode_ids.tolist() == [1, 2]
    assert batch.new_episode.all() and batch.active.all()
    assert pool.pids() == [pool.pids()[0]] * 2 and pool.placement() == ["local", "local"]
    assert [t["steps"] for t in pool.timing()] == [HORIZON, HORIZON] and pool.restarts == [0, 0]


def test_autoreset_off_finishes_an_env_until_it_is_reset():
    pool = local_pool(num_actors=1, envs_per_actor=2, groups_per_actor=1, autoreset=False)
    pool.reset(seed=0)
    pool.step([1, None])  # env 1 skipped: it stays one step behind
    for _ in range(HORIZON - 1):
        batch = pool.step([1, 1])
    # Env 0's episode ended: its final observation and info come back as they are, same episode id.
    assert batch.terminated.tolist() == [True, False] and int(batch.obs[0][1]) == HORIZON
    assert "final_obs" not in batch.infos[0] and batch.infos[0]["t"] == HORIZON
    assert batch.episode_ids.tolist() == [0, 0] and not batch.new_episode.any()
    with pytest.raises(RuntimeError, match=r"envs \[0\] finished their episodes and autoreset is off"):
        pool.step([1, 1])
    with pytest.raises(RuntimeError, match=r"envs \[0\] finished"):
        pool.submit_step(0, [1, 1])
    batch = pool.step([None, 1])  # the finished env is skipped, the other one ends now
    assert batch.active.tolist() == [False, True] and batch.obs[0] is None and batch.rewards[0] == 0.0
    assert batch.infos[0] == {} and batch.episode_ids.tolist() == [0, 0] and batch.terminated.tolist() == [False, True]
    obs, _ = pool.reset_envs([0], [9])
    assert int(obs[0][1]) == 0
    batch = pool.step([1, None])
    assert int(batch.obs[0][1]) == 1 and batch.episode_ids.tolist() == [1, 0]


def test_reset_envs_with_options_puts_a_drive_env_on_that_route():
    config = make_env_config(suite="bench2drive", image_width=32, image_height=16)
    pool = LocalSimulatorPool(SimPoolConfig(num_actors=1, envs_per_actor=2, autoreset=False), DriveEnvFactory(config))
    obs, infos = pool.reset_envs([1, 0], [7, 8], [{"route_id": 31}, {"route_id": 4}], with_expert=True)
    assert [info["route_id"] for info in infos] == [31, 4]
    assert [info["ability"] for info in infos] == ["give_way", "merging"]
    assert infos[0]["expert_action"].shape == (5,) and obs[0]["image"].shape == (16, 32, 3)
    assert [host._envs[0].spec_route.route_id for host in pool.actors] == [4]  # the env itself, not just its info
    actions: list = [None, infos[0]["expert_action"]]
    for _ in range(400):  # env 1 drives route 31 to its end with the expert; env 0 stays idle
        batch = pool.step(actions, with_expert=True)
        assert not batch.active[0]
        if batch.terminated[1] or batch.truncated[1]:
            break
        actions = [None, batch.infos[1]["expert_action"]]
    metrics = batch.infos[1]["episode_metrics"]
    assert batch.infos[1]["route_id"] == 31 and metrics["success"] and metrics["ability_success"]


def test_reset_envs_and_step_refuse_bad_calls_by_name():
    pool = local_pool()
    with pytest.raises(RuntimeError, match=r"envs \[0, 1, 2, 3\] were never reset"):
        pool.step([0] * 4)
    pool.reset_envs([2], [1])
    pool.submit_step(2, [0])  # an env reset alone can step; the others are skipped
    pool.collect([2])
    with pytest.raises(RuntimeError, match=r"envs \[3\] were never reset"):
        pool.submit_step(3, [0])
    with pytest.raises(ValueError, match="expected 2 seeds .* got 1"):
        pool.reset_envs([0, 1], [1])
    with pytest.raises(ValueError, match="expected 1 options .* got 2"):
        pool.reset_envs([0], [1], [None, None])
    with pytest.raises(TypeError, match="options must be dicts or None"):
        pool.reset_envs([0], [1], ["route 3"])
    with pytest.raises(IndexError, match=r"env_indices must be distinct env indices in \[0, 4\)"):
        pool.reset_envs([4], [1])
    with pytest.raises(ValueError, match="seed must be None or >= 0"):
        pool.reset_envs([0], [-1])
    pool.submit_step(2, [0])
    with pytest.raises(RuntimeError, match=r"reset_envs\(\) on envs of groups \[2\] with steps in flight"):
        pool.reset_envs([2], [1])
    with pytest.raises(RuntimeError, match="already has a step in flight"):
        pool.submit_step(2, [0])
    assert pool.in_flight == [2] and pool.collect([2]).env_indices.tolist() == [2]
    pool.close()
    with pytest.raises(RuntimeError, match="closed"):
        pool.reset(seed=0)


def test_backend_key_is_validated_and_picks_the_pool():
    with pytest.raises(ConfigError, match="backend.*'cuda'"):
        SimPoolConfig(backend="cuda").validate()
    with pytest.raises(ConfigError, match="backend"):
        build_pool(SimPoolConfig(backend="cuda"), make_toy)
    assert isinstance(build_pool(SimPoolConfig(backend="local"), make_toy), LocalSimulatorPool)
