"""Closed-loop evaluation over a whole route suite: per-route metrics and their aggregates.

``aggregate`` turns per-route episode metrics into the paper's table numbers (DS, SR, RC, infraction
counts) overall and, for bench2drive-style suites, per ability (Bench2Drive's multi-ability scores).
"""

from __future__ import annotations

from collections import defaultdict
from typing import Callable

import numpy as np

from clear.envs.drive_env import DriveEnv, make_env_config
from clear.envs.routes import suite_route_ids

Policy = Callable[[DriveEnv, dict], np.ndarray]


def expert_policy(env: DriveEnv, obs: dict) -> np.ndarray:
    return env.expert_action()


def run_route(env: DriveEnv, route_id: int, policy: Policy, seed: int) -> dict:
    obs, _ = env.reset(seed=seed, options={"route_id": route_id})
    while True:
        obs, _, terminated, truncated, info = env.step(policy(env, obs))
        if terminated or truncated:
            metrics = dict(info["episode_metrics"])
            metrics.update(route_id=route_id, ability=env.spec_route.ability)
            return metrics


def aggregate(results: list[dict]) -> dict:
    def summarize(rows: list[dict]) -> dict:
        infractions: dict[str, int] = defaultdict(int)
        for row in rows:
            for name, count in row["infractions"].items():
                infractions[name] += count
        return {
            "routes": len(rows),
            "driving_score": float(np.mean([r["driving_score"] for r in rows])),
            "success_rate": 100.0 * float(np.mean([r["success"] for r in rows])),
            "route_completion": float(np.mean([r["route_completion"] for r in rows])),
            "efficiency": float(np.mean([r["efficiency"] for r in rows])),
            "comfort": float(np.mean([r["comfort"] for r in rows])),
            "infractions": dict(infractions),
        }

    summary = summarize(results)
    abilities = sorted({r["ability"] for r in results if r["ability"]})
    if abilities:
        summary["abilities"] = {a: summarize([r for r in results if r["ability"] == a]) for a in abilities}
    return summary


def evaluate_suite(suite: str, policy: Policy = expert_policy, route_ids: list[int] | None = None,
                   seed: int = 0, **env_overrides) -> tuple[dict, list[dict]]:
    """Drive every route of ``suite`` once with ``policy``; returns (aggregate, per-route metrics)."""
    env = DriveEnv(make_env_config(suite=suite, **env_overrides))
    ids = suite_route_ids(suite) if route_ids is None else route_ids
    results = [run_route(env, rid, policy, seed + rid) for rid in ids]
    return aggregate(results), results
