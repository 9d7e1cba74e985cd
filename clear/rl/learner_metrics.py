"""What the learner reports per update besides PPO's own numbers: episode sums, simulator time, policy stats.

Episode sums and simulator seconds are sums, so the learners all-reduce them and rank 0 divides; the
rollout diagnostics are rank 0's own rollout (not all-reduced). Used by ``clear.rl.learner``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from clear.rl.collector import FinishedEpisode, Rollout

# What ``episode_sums`` adds up per ended episode, before the ``ended_<reason>`` counts.
EPISODE_FIELDS = (
    "episodes",
    "return",
    "length",
    "route_completion",
    "driving_score",
    "success",
    "collision_vehicle",
    "collision_layout",
    "speeding",
)


def episode_sum_names(terminations: Sequence[str]) -> tuple[str, ...]:
    """The names of ``episode_sums``' values: the fields, then why training episodes ended (shares once divided)."""
    return (*EPISODE_FIELDS, *(f"ended_{reason}" for reason in terminations))


def episode_sums(episodes: Sequence[FinishedEpisode], terminations: Sequence[str]) -> list[float]:
    """Sums over the episodes that ended this update, in ``episode_sum_names`` order (all-reduced later)."""
    sums = [0.0] * (len(EPISODE_FIELDS) + len(terminations))
    for episode in episodes:
        m = episode.metrics
        infractions = m.get("infractions", {})
        values = (
            1.0,
            episode.episode_return,
            episode.length,
            m.get("route_completion", 0.0),
            m.get("driving_score", 0.0),
            float(m.get("success", False)),
            infractions.get("collision_vehicle", 0),
            infractions.get("collision_layout", 0),
            infractions.get("speeding", 0),
            *(float(m.get("termination") == reason) for reason in terminations),
        )
        sums = [s + float(v) for s, v in zip(sums, values, strict=True)]
    return sums


def simulator_seconds(
    before: list[dict[str, float] | None], after: list[dict[str, float] | None]
) -> tuple[float, float]:
    """(stepping seconds, wall seconds) summed over actors between two ``pool.timing()`` calls.

    A restarted actor's counters start again from 0: its delta is then its new totals. An actor that
    was down at the second call (None) is left out of this update's figure.
    """
    busy = wall = 0.0
    for old, new in zip(before, after, strict=True):
        if new is None:
            continue
        if old is None or new["uptime_s"] < old["uptime_s"]:  # (re)started since the first call
            old = {"env_seconds": 0.0, "uptime_s": 0.0}
        busy += new["env_seconds"] - old["env_seconds"]
        wall += new["uptime_s"] - old["uptime_s"]
    return busy, wall


def action_names(action_space: str, anchors: int) -> tuple[str, ...]:
    """The policy's action dimensions, by name: (dy1..dym, dv) for the residual waypoint policy."""
    if action_space == "control":
        return ("steer", "eta")
    return (*(f"dy{k + 1}" for k in range(anchors)), "dv")


def rollout_diagnostics(agent: Any, rollout: Rollout, action_names: tuple[str, ...]) -> dict[str, float]:
    """What the diagnosis of a finetune run reads besides PPO's own numbers (issue #10).

    Per-step reward scale, the residuals the policy sampled (|a| per action dimension, in metres / m/s for
    the waypoint policy), the residual it would execute deterministically (|E[a]|, what evaluation and
    the validation drive act on), and the Beta concentration alpha + beta (how peaked the policy is).
    """
    batch = rollout.batch
    stats: dict[str, float] = {}
    rewards = rollout.rewards
    if rewards.numel():
        stats.update({"reward/step_mean": float(rewards.mean()), "reward/step_min": float(rewards.min())})
        if rewards.numel() > 1:
            stats["reward/step_std"] = float(rewards.std())
    if len(batch) == 0:
        return stats
    with torch.no_grad():
        dist = agent.distribution(batch.obs)
        mean_action = agent.low + (agent.high - agent.low) * dist.mean
        concentration = dist.concentration1 + dist.concentration0
    sampled = batch.actions.abs().mean(0)
    deterministic = mean_action.abs().mean(0)
    for i, name in enumerate(action_names):
        stats[f"policy/abs_action/{name}"] = float(sampled[i])
        stats[f"policy/abs_mean_action/{name}"] = float(deterministic[i])
        stats[f"policy/beta_concentration/{name}"] = float(concentration[:, i].mean())
    return stats
