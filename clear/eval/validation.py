"""Evaluation during finetuning: a fixed mini-suite of validation routes, driven deterministically.

Why: a learning claim is judged on routes the policy never trained on, with the policy acting
deterministically (the Beta mean), never on training episodes. The held-out ``longest6`` / ``bench2drive``
suites are for the final tables only, so tuning and learning curves use the ``validation`` route stream
(the training mixture from a third, disjoint seed stream: ``clear.envs.routes``). Every
``every_samples`` trained samples the finetune stage drives the same routes with the same reset seeds
under the leaderboard protocol, and logs ``val/*`` at the sample counter, so every finetune run has a
learning curve off its training routes.

The drive runs in the learner's own process on in-process envs (``LocalSimulatorPool``), through the
same episode runner as the evaluate stage: it takes no simulator actor from the rollouts, and its
numbers are the evaluate stage's aggregation (``summarize``), so a validation curve and a final table
measure the same thing.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from clear.config import ConfigError, check
from clear.envs import DriveEnvFactory
from clear.envs.drive_env import DriveEnvConfig
from clear.envs.routes import FAMILIES, route_family, suite_size
from clear.eval.aggregate import summarize
from clear.rollout.acting import ActingPolicy
from clear.rollout.episode_runner import EpisodeJob, run_in_process

VALIDATION_SUITE = "validation"
VALIDATION_PROTOCOL = "leaderboard"  # the evaluation suites' episode rules: the curve predicts the table
CURVE_METRICS = ("driving_score", "success_rate", "route_completion")
# Why episodes ended, as shares of the mini-suite's episodes (a route deviation ends a leaderboard route).
TERMINATIONS = ("route_completed", "route_deviation", "blocked", "timeout", "collision", "off_road")


@dataclass
class ValidationConfig:
    """The validation mini-suite driven during finetuning (not part of what the policy learns)."""

    every_samples: int = 4096  # drive it whenever the sample counter passes a multiple of this (0: never)
    routes: int = 6  # how many validation routes: ids first_route .. first_route + routes - 1
    first_route: int = 0  # the same routes at every point of every run's curve
    seeds: int = 1  # reset seeds per route
    envs: int = 2  # in-process envs driving the routes at once (batched VLA forward)
    # Only validation routes of this generator family (clear.envs.routes.FAMILIES): "longest6" draws the
    # mini-suite from the long multi-segment routes the longest6 suite is made of (30 % of the stream),
    # whose scores the mixed mini-suite did not predict (results/rl_diagnosis.md). null: every family.
    family: str | None = None

    def validate(self) -> None:
        check(self, "every_samples", ge=0)  # 0: never
        check(self, "routes", "seeds", "envs", ge=1)
        if self.family is not None and self.family not in FAMILIES:
            raise ConfigError(f"config key 'family': must be one of {', '.join(FAMILIES)} or null, got {self.family!r}")
        check(self, "first_route", ge=0)
        if len(self.route_ids()) < self.routes:
            family = f" of family {self.family!r}" if self.family else ""
            raise ConfigError(
                f"config key 'first_route': must leave {self.routes} validation routes{family} from it on "
                f"among the suite's {suite_size(VALIDATION_SUITE)}, got {self.first_route}"
            )

    def route_ids(self) -> list[int]:
        """The mini-suite: ``routes`` validation route ids from ``first_route`` on (of ``family`` only)."""
        if self.family is None:
            return list(range(self.first_route, min(self.first_route + self.routes, suite_size(VALIDATION_SUITE))))
        ids: list[int] = []
        for route_id in range(max(self.first_route, 0), suite_size(VALIDATION_SUITE)):
            if len(ids) == self.routes:
                break
            if route_family(VALIDATION_SUITE, route_id) == self.family:
                ids.append(route_id)
        return ids

    def due(self, samples_before: int, samples_after: int) -> bool:
        """Whether an update that took the counter from ``samples_before`` to ``samples_after`` ends a period."""
        if not self.every_samples:
            return False
        return samples_after // self.every_samples > samples_before // self.every_samples

    def jobs(self) -> list[EpisodeJob]:
        # Seeds are fixed per (route, k): every point of every run's curve drives the same episodes.
        return [
            EpisodeJob(VALIDATION_SUITE, route_id, 7919 * k + route_id)
            for k in range(self.seeds)
            for route_id in self.route_ids()
        ]


def drive_validation(policy: ActingPolicy[Any], env: DriveEnvConfig, config: ValidationConfig) -> dict[str, float]:
    """Drive the mini-suite with ``policy`` acting deterministically; ``val/*`` metrics for MLflow."""
    env = replace(env, suite=VALIDATION_SUITE, protocol=VALIDATION_PROTOCOL, route_id=None)
    envs = min(config.envs, config.routes * config.seeds)
    results = run_in_process(
        DriveEnvFactory(env), policy, config.jobs(), envs=envs, deterministic=True, policy_name="validation"
    )
    return validation_metrics(summarize(results), [r.metrics for r in results])


def validation_metrics(summary: dict[str, Any], episodes: list[dict[str, Any]]) -> dict[str, float]:
    """The curve's numbers: table metrics, infractions per km, and why the episodes ended."""
    metrics = {f"val/{key}": float(summary[key]) for key in CURVE_METRICS}
    for kind, rate in summary.get("infractions_per_km", {}).items():
        metrics[f"val/infractions_per_km/{kind}"] = float(rate)
    for reason in TERMINATIONS:
        ended = sum(1 for m in episodes if m.get("termination") == reason)
        metrics[f"val/ended/{reason}"] = ended / max(len(episodes), 1)
    return metrics
