"""The arms of an ablation: what each (arm) sets in the finetune config, the table columns it shows, the
order the arms run in, and what ``reproduce`` needs before any work (``pipelines/ablate.py`` runs them).

``action_space``: residual waypoints (CLEAR) vs direct control at the same budget. ``scaling``: the ladder of
``ablation.ladder`` (the paper's 10M / 40M / 100M, 1 : 4 : 10, each with its own total / mini batch) at the
local size. ``reproduce``: the ladder's points in the waypoint action space plus direct control at the top
point's budget and batch; the ladder arms are the very finetune configs ``scaling`` runs (same names too).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from clear.config import ConfigError, check, config_section
from clear.eval import reproduction
from clear.eval.report import LABEL_PATTERN
from clear.models.acting import ACTION_SPACES
from clear.runs.job_paths import check_job_paths

REPRODUCE_WAYPOINT, REPRODUCE_CONTROL = "waypoint", "control"  # finding 2's two action spaces


@dataclass
class LadderPoint:
    """One point of the scaling ladder: its name (the paper's budget it stands for) and local budget."""

    name: str = "10M"
    total_samples: int = 2048
    total_batch: int = 256
    minibatch: int = 64


def _default_ladder() -> list[LadderPoint]:
    # The paper's 10M / 40M / 100M points (batch 1024 / 4096 / 16384 total) at 1 : 4 : 10 locally; the batch
    # grows less than the budget so the small point still gets enough PPO updates (8 / 16 / 20 here).
    return [
        LadderPoint("10M", 2048, 256, 64),
        LadderPoint("40M", 8192, 512, 128),
        LadderPoint("100M", 20480, 1024, 256),
    ]


@dataclass
class AblationConfig:
    seeds: int = 2  # training seeds per arm (finetune.seed = 0 .. seeds-1)
    scale: float = 1.0  # multiplies every arm's sample budget (finetune.total_samples / each ladder point)
    action_spaces: list[str] = field(default_factory=lambda: ["waypoint", "control"])
    ladder: list[LadderPoint] = field(default_factory=_default_ladder)
    references: bool = True  # evaluate the IL row and the expert beside the arms

    def validate(self) -> None:
        check(self, "seeds", ge=1)
        check(self, "scale", gt=0)
        if len(self.action_spaces) < 2 or len(set(self.action_spaces)) != len(self.action_spaces):
            raise ConfigError(
                f"config key 'action_spaces': needs >= 2 distinct action spaces, got {self.action_spaces}"
            )
        for space in self.action_spaces:
            if space not in ACTION_SPACES:
                raise ConfigError(
                    f"config key 'action_spaces': {space!r} is not one of {', '.join(ACTION_SPACES)}, "
                    f"got {self.action_spaces}"
                )
        names = [p.name for p in self.ladder]
        if len(self.ladder) < 2 or len(set(names)) != len(names):
            raise ConfigError(f"config key 'ladder': needs >= 2 points with distinct names, got {names}")
        for i, point in enumerate(self.ladder):
            if not LABEL_PATTERN.match(point.name):  # the name labels the arm's evaluate row and metrics
                raise ConfigError(
                    f"config key 'ladder.{i}.name': may hold letters, digits, '_', '.', '-', got {point.name!r}"
                )
            with config_section(f"ladder.{i}"):
                check(point, "total_samples", "total_batch", "minibatch", ge=1)


@dataclass(frozen=True)
class Arm:
    """One arm: the finetune keys it sets and the columns the table shows for it."""

    name: str
    finetune: Mapping[str, Any]  # dotted finetune key -> value
    columns: Mapping[str, Any]


def _budget(samples: int, scale: float, batch: int) -> int:
    return max(batch, int(round(samples * scale)))  # at least one PPO update


def _ladder_arm(point: LadderPoint, scale: float, extra: Mapping[str, Any] | None = None) -> Arm:
    samples = _budget(point.total_samples, scale, point.total_batch)
    keys = {"total_samples": samples, "ppo.total_batch": point.total_batch, "ppo.minibatch": point.minibatch}
    columns = {
        "samples": samples,
        "batch": f"{point.total_batch}/{point.minibatch}",
        "updates": math.ceil(samples / point.total_batch),
    }
    return Arm(point.name, {**(extra or {}), **keys}, columns)


def arms_of(ablation: str, config: Any) -> list[Arm]:
    cfg = config.ablation
    if ablation == "reproduce":
        # The ladder in the waypoint action space (named as ``scaling`` names it, so a ladder point is the
        # same finetune and evaluate identity under either command), then control at the top point's
        # budget and batch: the top point's keys with only the action space changed.
        ladder = [_ladder_arm(p, cfg.scale, {"policy.action_space": REPRODUCE_WAYPOINT}) for p in cfg.ladder]
        top = max(ladder, key=lambda a: a.columns["samples"])
        control = {**top.finetune, "policy.action_space": REPRODUCE_CONTROL}
        return [*ladder, Arm(REPRODUCE_CONTROL, control, dict(top.columns))]
    if ablation == "action_space":
        samples = _budget(config.finetune.total_samples, cfg.scale, config.finetune.ppo.total_batch)
        updates = math.ceil(samples / config.finetune.ppo.total_batch)
        return [
            Arm(
                space,
                {"policy.action_space": space, "total_samples": samples},
                {"samples": samples, "updates": updates},
            )
            for space in cfg.action_spaces
        ]
    return [_ladder_arm(point, cfg.scale) for point in cfg.ladder]


def baseline_arm(ablation: str, arms: list[Arm]) -> str:
    """The arm every other is compared with: direct control (is waypoint ahead?), or the smallest budget."""
    return "control" if ablation == "action_space" and "control" in [a.name for a in arms] else arms[0].name


def ladder_and_control(arms: Sequence[Arm]) -> tuple[list[Arm], Arm]:
    """``reproduce``'s arms split: the ladder points in budget order, and the control arm."""
    ladder = sorted((a for a in arms if a.name != REPRODUCE_CONTROL), key=lambda a: a.columns["samples"])
    return ladder, next(a for a in arms if a.name == REPRODUCE_CONTROL)


def run_order(ablation: str, arms: Sequence[Arm]) -> list[Arm]:
    """The order the arms train and drive in. ``reproduce``: the top ladder point and control first, then
    the smaller points by budget, largest first. The two findings that need the top budget (CLEAR vs IL,
    waypoint vs control) have their runs first; an interrupted reproduction re-run resumes from the cache."""
    if ablation != "reproduce":
        return list(arms)
    ladder, control = ladder_and_control(arms)
    return [ladder[-1], control, *reversed(ladder[:-1])]


def check_reproduce(config: Any, arms: Sequence[Arm]) -> None:
    """What ``reproduce`` needs beyond a valid config, refused before any work (errors name the key)."""
    # In a Ray job a relative results folder would land in Ray's temporary copy of the working dir.
    check_job_paths({"reproduction.out_dir": config.reproduction.out_dir}, config.tracking.tracking_uri)
    if not config.ablation.references:
        raise ConfigError("config key 'ablation.references': reproduce needs the IL and expert rows (set it true)")
    missing = [s for s in (reproduction.PRIMARY, reproduction.SECONDARY) if s not in config.evaluate.suites]
    if missing:
        raise ConfigError(
            f"config key 'evaluate.suites': reproduce judges its findings on {reproduction.PRIMARY} and "
            f"{reproduction.SECONDARY}; {', '.join(missing)} missing from {list(config.evaluate.suites)}"
        )
    names = [p.name for p in config.ablation.ladder]
    if REPRODUCE_CONTROL in names:
        raise ConfigError(f"config key 'ablation.ladder': {REPRODUCE_CONTROL!r} names reproduce's control arm")
    samples = [a.columns["samples"] for a in arms if a.name != REPRODUCE_CONTROL]
    if len(set(samples)) != len(samples):
        raise ConfigError(
            f"config key 'ablation.ladder': reproduce needs distinct budgets (after ablation.scale), got {samples}"
        )
