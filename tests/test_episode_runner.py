"""The episode runner: jobs driven to their ends, one result per job in job order, crashes re-queued.

The driving tests run DriveEnv on the in-process pool (no Ray); the crash tests kill a Ray simulator
actor mid-run, with a toy env whose result depends only on its (route, seed), so a re-queued job's
result is checkable exactly.
"""

from __future__ import annotations

import os
import signal
import sys

import gymnasium as gym
import numpy as np
import pytest
import ray.cloudpickle
import torch
from gymnasium import spaces

from clear.envs import DriveEnv, DriveEnvFactory, make_env_config
from clear.rollout import LocalSimulatorPool, SimPoolConfig, SimulatorPool
from clear.rollout.episode_result import IDENTITY_KEYS, EpisodeResult
from clear.rollout.episode_runner import EpisodeJob, EpisodeRunner
from clear.rollout.stepper import CollectionConfig

# Ray workers cannot import this test module (tests/ is not on their path): ship its envs by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

SUITE = "bench2drive"
# Short bench2drive routes: give_way (30-39, 140-180 m, no traffic) and merging (0-9).
ROUTES = [30, 31, 2, 33, 34]
DRIVE_CONFIG = make_env_config(suite=SUITE, protocol="leaderboard", image_width=32, image_height=16)


class ExpertPolicy:
    """The privileged expert behind the acting protocol: it observes the expert's action (no ``value``:
    the runner never calls it)."""

    observes = "expert_action"

    def encode(self, observations):
        return torch.as_tensor(np.stack(observations))

    def act(self, features, deterministic):
        return features, torch.zeros(len(features)), torch.zeros(len(features))

    def env_actions(self, features, actions):
        return list(actions.numpy())


class FollowTargetPolicy:
    """A deterministic observation policy: waypoints through the first route target point, fixed speed."""

    def __init__(self):
        self.deterministic_calls = []

    def encode(self, observations):
        return torch.as_tensor(np.stack([o["target_points"][0] for o in observations]))

    def act(self, features, deterministic):
        self.deterministic_calls.append(deterministic)
        lateral = features[:, 1:2] * torch.tensor([0.25, 0.5, 0.75, 1.0]) / 5.0
        actions = torch.cat([lateral, torch.full((len(features), 1), 9.0)], dim=1)
        return actions, torch.zeros(len(features)), torch.zeros(len(features))

    def env_actions(self, features, actions):
        return list(actions.numpy().astype(np.float32))


def drive_pool(num_actors=1, envs_per_actor=2, groups_per_actor=2) -> LocalSimulatorPool:
    config = SimPoolConfig(
        num_actors=num_actors, envs_per_actor=envs_per_actor, groups_per_actor=groups_per_actor, autoreset=False
    )
    return LocalSimulatorPool(config, DriveEnvFactory(DRIVE_CONFIG))


def jobs_of(routes, seed=100) -> list[EpisodeJob]:
    return [EpisodeJob(SUITE, r, seed + k) for k, r in enumerate(routes)]


def expert_episode_by_hand(env: DriveEnv, job: EpisodeJob) -> EpisodeResult:
    """The reference: ``job`` driven on one env in a plain loop, the expert's action at every step."""
    env.reset(seed=job.seed, options={"route_id": job.route_id})
    while True:
        _, _, terminated, truncated, info = env.step(env.expert_action())
        if terminated or truncated:
            metrics = {k: v for k, v in info["episode_metrics"].items() if k not in IDENTITY_KEYS}
            return EpisodeResult(job.suite, job.route_id, env.spec_route.ability, job.seed, "expert", metrics)


def test_expert_jobs_drive_to_completion_one_result_each_in_job_order():
    jobs = jobs_of(ROUTES)  # 5 jobs on 2 envs
    progress = []
    with drive_pool() as pool:
        runner = EpisodeRunner(
            pool, ExpertPolicy(), policy_name="expert", on_result=lambda r, done, total: progress.append((done, total))
        )
        results = runner.run(jobs)
    assert [(r.suite, r.route_id, r.seed, r.policy) for r in results] == [
        (SUITE, j.route_id, j.seed, "expert") for j in jobs
    ]
    assert [r.ability for r in results] == ["give_way", "give_way", "merging", "give_way", "give_way"]
    assert progress == [(k, 5) for k in range(1, 6)]
    assert all(isinstance(r, EpisodeResult) and "ability_success" in r.metrics for r in results)
    assert all(r.metrics["termination"] == "route_completed" for r in results)
    # The expert's episode through the pool is the one a plain loop drives on that route and seed.
    env = DriveEnv(DRIVE_CONFIG)
    for job, result in zip(jobs[:2], results[:2], strict=True):
        assert expert_episode_by_hand(env, job) == result


def test_results_are_deterministic_and_independent_of_the_pool_size():
    jobs = jobs_of([31, 2, 34], seed=7)
    policy = FollowTargetPolicy()
    with drive_pool() as pool:
        first = EpisodeRunner(pool, policy, policy_name="follow").run(jobs)
        again = EpisodeRunner(pool, policy, policy_name="follow").run(jobs)  # same pool, envs reused
    assert first == again
    assert set(policy.deterministic_calls) == {True}  # the runner acts with deterministic=True by default
    with drive_pool(num_actors=2, envs_per_actor=2) as pool:  # more envs (4) than jobs (3): one stays idle
        wide = EpisodeRunner(pool, policy, policy_name="follow").run(jobs)
        assert pool.timing()[1]["resets"] == 1
    assert [r.metrics for r in wide] == [r.metrics for r in first]
    assert len({r.metrics["distance"] for r in first}) == 3  # three different episodes
    with drive_pool() as pool:
        other_seeds = EpisodeRunner(pool, policy).run(jobs_of([31, 2, 34], seed=8))
    assert [r.metrics for r in other_seeds] != [r.metrics for r in first]


def test_runner_refuses_pools_jobs_and_policies_it_cannot_drive():
    with drive_pool() as pool:
        runner = EpisodeRunner(pool, ExpertPolicy())
        with pytest.raises(ValueError, match="job EpisodeJob.*asks for suite 'longest6'.*drive suite 'bench2drive'"):
            runner.run([EpisodeJob("longest6", 0, 0)])
        with pytest.raises(ValueError, match="span suites"):
            runner.run([EpisodeJob(SUITE, 0, 0), EpisodeJob("longest6", 0, 0)])
        assert runner.run([]) == []
        policy = ExpertPolicy()
        policy.observes = "camera"
        with pytest.raises(ValueError, match="observes must be one of"):
            EpisodeRunner(pool, policy)
    autoreset = LocalSimulatorPool(SimPoolConfig(), DriveEnvFactory(DRIVE_CONFIG))
    with pytest.raises(ValueError, match="autoreset off"):
        EpisodeRunner(autoreset, ExpertPolicy())


# --- crashes on the Ray pool ---------------------------------------------------------------------------

HORIZON_BASE = 3  # a toy route r lasts HORIZON_BASE + r steps


class ToyRouteEnv(gym.Env):
    """A "route" of HORIZON_BASE + route_id steps; the episode metrics depend only on (route, seed, actions)."""

    def __init__(self, index: int):
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float64)
        self.action_space = spaces.Discrete(3)
        self._route, self._seed, self._t, self._sum = 0, 0, 0, 0.0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._route = int((options or {}).get("route_id", 0))
        self._seed, self._t, self._sum = int(seed or 0), 0, 0.0
        return self._obs(), self._info()

    def step(self, action):
        self._t += 1
        self._sum += float(action) * self._seed
        info = self._info()
        done = self._t >= HORIZON_BASE + self._route
        if done:
            info["episode_metrics"] = {"steps": self._t, "score": self._sum, "success": True}
        return self._obs(), 1.0, done, False, info

    def _obs(self):
        return np.array([self._seed % 1000, self._t, self._route], dtype=np.float64)

    def _info(self):
        return {"suite": "toy", "route_id": self._route, "ability": None}


def make_toy_route_env(index: int) -> gym.Env:
    return ToyRouteEnv(index)


class ToyPolicy:
    """Action = step count mod 3; SIGKILLs ``pid`` at its ``kill_at``-th encode (None: never)."""

    def __init__(self, pid: int | None = None, kill_at: int | None = None):
        self.pid, self.kill_at, self.calls = pid, kill_at, 0

    def encode(self, observations):
        self.calls += 1
        if self.calls == self.kill_at and self.pid is not None:
            os.kill(self.pid, signal.SIGKILL)
        return torch.as_tensor(np.stack(observations))

    def act(self, features, deterministic):
        return features[:, 1].long() % 3, torch.zeros(len(features)), torch.zeros(len(features))

    def env_actions(self, features, actions):
        return [int(a) for a in actions]


TOY_JOBS = [EpisodeJob("toy", r, 10 + r) for r in (2, 0, 3, 1, 2, 4)]


@pytest.fixture
def toy_ray_pool(ray_cluster):
    config = SimPoolConfig(
        num_actors=2,
        envs_per_actor=2,
        groups_per_actor=1,
        num_cpus_per_actor=0.5,
        max_restarts=3,
        autoreset=False,
        step_timeout_s=20,
        restart_timeout_s=60,
    )
    pool = SimulatorPool(config, make_toy_route_env)
    yield pool
    pool.close()


def test_a_job_lost_to_a_crash_is_requeued_and_yields_one_result(toy_ray_pool):
    local = LocalSimulatorPool(SimPoolConfig(num_actors=2, envs_per_actor=2, autoreset=False), make_toy_route_env)
    expected = EpisodeRunner(local, ToyPolicy()).run(TOY_JOBS)
    # Encode 1 and 2 start the two lanes; the 4th encode is mid-episode for both of actor 0's jobs.
    policy = ToyPolicy(pid=toy_ray_pool.pids()[0], kill_at=4)
    results = EpisodeRunner(toy_ray_pool, policy, policy_name="toy").run(TOY_JOBS)
    assert toy_ray_pool.restarts == [1, 0]
    assert [(r.route_id, r.seed) for r in results] == [(j.route_id, j.seed) for j in TOY_JOBS]
    assert [r.metrics for r in results] == [r.metrics for r in expected]
    assert [r.metrics["steps"] for r in results] == [HORIZON_BASE + j.route_id for j in TOY_JOBS]


def test_exceeding_max_requeues_raises_naming_the_job(toy_ray_pool):
    policy = ToyPolicy(pid=toy_ray_pool.pids()[0], kill_at=4)
    with pytest.raises(RuntimeError, match=r"job EpisodeJob\(suite='toy', route_id=2, seed=12\) was lost .* 1 times"):
        EpisodeRunner(toy_ray_pool, policy, max_requeues=0).run(TOY_JOBS)
    assert toy_ray_pool.in_flight == []  # the pool is left usable


def test_completion_mode_drives_the_same_episodes_with_a_crash(toy_ray_pool):
    local = LocalSimulatorPool(SimPoolConfig(num_actors=2, envs_per_actor=2, autoreset=False), make_toy_route_env)
    expected = EpisodeRunner(local, ToyPolicy()).run(TOY_JOBS)
    policy = ToyPolicy(pid=toy_ray_pool.pids()[0], kill_at=4)
    runner = EpisodeRunner(toy_ray_pool, policy, policy_name="toy", collection=CollectionConfig(mode="completion"))
    results = runner.run(TOY_JOBS)
    assert toy_ray_pool.restarts == [1, 0]
    assert [(r.route_id, r.seed) for r in results] == [(j.route_id, j.seed) for j in TOY_JOBS]
    assert [r.metrics for r in results] == [r.metrics for r in expected]
    assert toy_ray_pool.in_flight == []
