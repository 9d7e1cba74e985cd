"""Closed-loop driving of one evaluated policy on one held-out suite, on a simulator pool, with progress.

The episode runner drives the jobs (one per route and evaluation seed) on a pool built for this (policy,
suite): a pool's envs drive one suite in one action space. Episodes follow the leaderboard protocol
(CARLA LB2.0 rules, ``clear.envs.protocol``) and the policy acts deterministically (the Beta mean).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from dataclasses import replace

from clear.config import ConfigError, config_section
from clear.envs import DriveEnvFactory
from clear.envs.drive_env import DriveEnvConfig
from clear.eval.policies import LoadedPolicy
from clear.rollout import SimPoolConfig, build_pool
from clear.rollout.episode_result import EpisodeResult
from clear.rollout.episode_runner import EpisodeJob, EpisodeRunner
from clear.rollout.stepper import CollectionConfig

HELD_OUT_SUITES = ("longest6", "bench2drive")  # the train suite is what finetune drove: never evaluated on
PROTOCOL = "leaderboard"

OnResult = Callable[[EpisodeResult, int, int], None]  # (result, jobs done, jobs in all) of one runner


def check_suites(suites: Sequence[str]) -> None:
    """``ConfigError`` unless ``suites`` are distinct held-out suites."""
    if not suites or len(set(suites)) != len(suites):
        raise ConfigError(f"config key 'suites': needs distinct held-out suites, got {list(suites)}")
    for suite in suites:
        if suite not in HELD_OUT_SUITES:
            raise ConfigError(f"config key 'suites': {suite!r} is not a held-out suite ({', '.join(HELD_OUT_SUITES)})")


def check_backend_rows(env: DriveEnvConfig, suites: Sequence[str], records_video: bool) -> None:
    """What a non-highway backend cannot do here, refused before any work: the video (it replays
    highway-env's state), suites without a route file. The expert row drives the backend's own expert
    (CARLA: ``clear.envs.route_expert``)."""
    if records_video:
        raise ConfigError(
            f"config key 'video.routes': the qualitative video replays highway-env episodes; with env.backend "
            f"{env.backend!r} set video.routes=[]"
        )
    with config_section("env.carla"):
        for suite in suites:
            env.carla.route_file(suite)


class EpisodeProgress:
    """One progress bar over the whole evaluation's episodes, with its ETA and the row being driven
    (on stderr, redrawn at most every 2 s); a context manager that closes it."""

    def __init__(self, total: int):
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc="evaluate", unit="episode", file=sys.stderr, mininterval=2.0)

    def callback(self, label: str) -> OnResult:
        def on_result(result: EpisodeResult, done: int, total: int) -> None:
            self.bar.set_postfix_str(f"{label} {result.suite} {done}/{total}", refresh=False)
            self.bar.update(1)

        return on_result

    def __enter__(self) -> EpisodeProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.close()


def drive_suite(
    label: str,
    loaded: LoadedPolicy,
    suite: str,
    jobs: Sequence[EpisodeJob],
    simulators: SimPoolConfig,
    simulator_resource: str,
    collection: CollectionConfig,
    on_result: OnResult,
) -> tuple[list[EpisodeResult], list[str]]:
    """(the episodes of ``jobs`` driven by ``loaded`` on ``suite``, the pool's placement: where they ran)."""
    env = replace(loaded.env_config, suite=suite, protocol=PROTOCOL)
    pool = build_pool(simulators, DriveEnvFactory(env), simulator_resource)
    try:
        placement = pool.placement()  # provenance: where the episodes were driven
        runner = EpisodeRunner(
            pool,
            loaded.policy,
            deterministic=True,
            policy_name=label,
            on_result=on_result,
            collection=collection,
        )
        return runner.run(list(jobs)), placement
    finally:
        pool.close()
