"""Simulator demo (the main job until the full pipeline exists).

The privileged expert drives routes of a suite through the simulator pool (Ray actors placed by the
simulator resource tag, or in-process with ``pool.backend=local``) with the episode runner, one episode
per (route, seed) job; the results are aggregated like an evaluation table, and one episode is recorded
as a GIF with the executed waypoints drawn on it.

    python pipelines/sim_demo.py [--config pipelines/configs/sim_demo.yaml] [key=value ...]
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from clear.atomic import write_json_atomic
from clear.cluster import ClusterConfig, connect, shutdown
from clear.config import ConfigError, config_section, parse_stage_args, stage_main, to_dict, validate_section
from clear.envs import DriveEnv, DriveEnvConfig, DriveEnvFactory, make_env_config
from clear.envs.recording import record_episode
from clear.envs.routes import suite_size
from clear.eval.aggregate import summarize
from clear.eval.policies import ExpertPolicy
from clear.rollout import Pool, SimPoolConfig, build_pool, derive_seed
from clear.rollout.episode_result import EpisodeResult
from clear.rollout.episode_runner import EpisodeJob, EpisodeRunner

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "sim_demo.yaml"


@dataclass
class SimDemoConfig:
    """What the demo runs."""

    episodes: int = 10  # episodes to drive through the pool, on routes spread over the suite
    output_dir: str = "runs/sim_demo"  # summary.json and episode.gif go here
    record_route_id: int = 0  # route of the suite to record as a GIF (in-process)
    seed: int = 0
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    pool: SimPoolConfig = field(default_factory=SimPoolConfig)
    env: DriveEnvConfig = field(default_factory=DriveEnvConfig)

    def validate(self) -> None:
        if self.episodes < 1:
            raise ConfigError(f"config key 'episodes': must be >= 1, got {self.episodes}")
        validate_section("cluster", self.cluster)
        validate_section("pool", self.pool)
        with config_section("env"):
            self.env = make_env_config(self.env)  # validates suite, route id, action space
        if not 0 <= self.record_route_id < suite_size(self.env.suite):
            raise ConfigError(
                f"config key 'record_route_id': {self.record_route_id} out of range for suite "
                f"{self.env.suite!r} (0..{suite_size(self.env.suite) - 1})"
            )


def demo_jobs(suite: str, episodes: int, seed: int) -> list[EpisodeJob]:
    """``episodes`` jobs on routes spread evenly over ``suite`` (every ability of bench2drive), each with
    its own seed derived from ``seed``."""
    size = suite_size(suite)
    return [EpisodeJob(suite, int(k * size / episodes) % size, derive_seed(seed, k)) for k in range(episodes)]


def drive_expert_through_pool(pool: Pool, jobs: list[EpisodeJob]) -> list[EpisodeResult]:
    """The privileged expert (its actions computed in the simulators) drives every job to its end."""
    return EpisodeRunner(pool, ExpertPolicy(), policy_name="expert").run(jobs)


@stage_main
def main(argv: list[str] | None = None) -> dict:
    config = parse_stage_args(SimDemoConfig, DEFAULT_CONFIG, __doc__.splitlines()[0], argv)  # fails before work

    output = Path(config.output_dir)
    jobs = demo_jobs(config.env.suite, config.episodes, config.seed)
    pool_config = dataclasses.replace(config.pool, autoreset=False)  # the runner resets each env per job
    owns_ray = config.pool.backend == "ray" and connect(config.cluster)
    started = time.perf_counter()
    try:
        with build_pool(pool_config, DriveEnvFactory(config.env), config.cluster.simulator_resource) as pool:
            results = drive_expert_through_pool(pool, jobs)
            placement = pool.placement()
    finally:
        if owns_ray:
            shutdown()
    elapsed = time.perf_counter() - started

    recorder = DriveEnv(config.env, render_mode="rgb_array")
    recorded = record_episode(
        recorder,
        lambda obs: recorder.expert_action(),
        output / "episode.gif",
        seed=config.seed,
        route_id=config.record_route_id,
    )
    summary = {
        "suite": config.env.suite,
        "episodes": len(results),
        "wall_s": elapsed,
        "simulator_nodes": sorted(set(placement)),
        "expert": summarize(results),
        "recording": {"path": str(output / "episode.gif"), "metrics": recorded},
        "config": to_dict(config),
    }
    write_json_atomic(output / "summary.json", summary)
    print(json.dumps({k: summary[k] for k in ("suite", "episodes", "wall_s", "expert", "recording")}, indent=2))
    return summary


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
