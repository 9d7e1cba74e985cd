"""Closed-loop evaluation over a whole route suite: per-route metrics and their aggregates.

``run_route`` drives one route to its end and returns its episode metrics; ``aggregate`` turns such rows
into the paper's table numbers (DS, SR, RC, infractions total and per km) overall and, for
bench2drive-style suites, per ability (Bench2Drive's multi-ability scores), through the one aggregation
in ``clear.eval.aggregate`` (routes are the unit: a route's seeds are averaged first).
Evaluation runs under ``protocol="leaderboard"`` (CARLA Leaderboard 2.0 rules: a collision is penalised
and the route goes on) unless told otherwise; ``clear.envs.metrics`` says what every number measures.
Each route's ``ability_success`` is Bench2Drive's ability rule (``DriveEnv.ability_success``, in every
episode's metrics): success, except that a ``traffic_sign`` route also passes once the ego is 8 m past
the end of its first reduced speed-limit zone without a speeding infraction (Bench2Drive: past the first
junction + 8 waypoints without red light / stop).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from clear.envs.drive_env import make_env_config
from clear.envs.highway_drive import DriveEnv
from clear.envs.routes import suite_route_ids
from clear.eval.aggregate import summarize
from clear.rollout.episode_result import EpisodeResult

Policy = Callable[[DriveEnv, dict], np.ndarray]


def expert_policy(env: DriveEnv, obs: dict) -> np.ndarray:
    return env.expert_action()


EVAL_PROTOCOL = "leaderboard"


def ability_success(env: DriveEnv, metrics: dict) -> bool:
    """Bench2Drive's per-ability pass of one finished route (``metrics``: its episode metrics).

    The rule lives in ``DriveEnv.ability_success`` (the env puts it in every episode's metrics, so a
    simulator actor's results carry it); this is the same rule for a caller holding the env.
    """
    if env.spec_route is None:
        raise RuntimeError("ability_success needs an env that has driven a route (call reset first)")
    return env.ability_success(metrics)


def run_route(env: DriveEnv, route_id: int, policy: Policy, seed: int) -> dict:
    """One episode of ``route_id`` reset with ``seed``: its episode metrics plus route_id, ability, seed
    and ability_success (the row ``EpisodeResult.from_metrics`` reads)."""
    obs, _ = env.reset(seed=seed, options={"route_id": route_id})
    while True:
        obs, _, terminated, truncated, info = env.step(policy(env, obs))
        if terminated or truncated:
            metrics = dict(info["episode_metrics"])  # ability_success included (DriveEnv.ability_success)
            metrics.update(route_id=route_id, ability=env.spec_route.ability if env.spec_route else None, seed=seed)
            return metrics


def aggregate(results: Sequence[dict[str, Any]], suite: str = "") -> dict[str, Any]:
    """``clear.eval.aggregate.summarize`` of ``run_route``-style rows (episode metrics with ``route_id``
    and ``ability``, perhaps ``seed``) of one suite; ``suite`` names it where the rows do not."""
    return summarize(EpisodeResult.from_metrics(row, suite=row.get("suite", suite)) for row in results)


def evaluate_suite(
    suite: str,
    policy: Policy = expert_policy,
    route_ids: list[int] | None = None,
    seed: int = 0,
    protocol: str = EVAL_PROTOCOL,
    **env_overrides,
) -> tuple[dict, list[dict]]:
    """Drive every route of ``suite`` once with ``policy``; returns (aggregate, per-route metrics)."""
    env = DriveEnv(make_env_config(suite=suite, protocol=protocol, **env_overrides))
    ids = suite_route_ids(suite) if route_ids is None else route_ids
    results = [run_route(env, rid, policy, seed + rid) for rid in ids]
    return aggregate(results, suite=suite), results
