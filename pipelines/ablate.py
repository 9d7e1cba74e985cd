"""The paper's two ablations as one command each: the RL action space and the effect of scaling.

    python pipelines/ablate.py action_space [--config pipelines/configs/ablate.yaml] [--force STAGE ...] [key=value ...]
    python pipelines/ablate.py scaling      [...]

``action_space``: residual waypoints (CLEAR) vs direct control at the same budget (the paper's "RL Action
Space" table, 39.89 vs 33.91 DS on longest6). ``scaling``: the ladder of ``ablation.ladder`` (the paper's
10M / 40M / 100M, 1 : 4 : 10, each with its own total / mini batch) at the local size. Every arm is
finetuned with ``ablation.seeds`` training seeds; ``ablation.scale`` multiplies every arm's sample budget
(the ratio between ladder points stays). prep and pretrain are shared by all arms and cached by identity,
as are finetune and evaluate runs already made (``clear/platform/stages.py``).

MLflow: one parent run per ablation (tags ``ablation``), one child per (arm, training seed) (tags
``ablation``, ``arm``, ``seed``; its finetune and evaluate stage runs nested under it, and its evaluation
numbers logged on it as ``<suite>/driving_score`` etc., so the compare view lines the arms up), and the
reference rows (IL: the pretrained VLA's own plan; the expert) evaluated once under the parent. The parent
holds the comparison: ``tables/ablation.md|csv`` (mean ± std over training seeds), ``tables/
ablation_differences.csv`` (arm minus baseline arm, paired bootstrap over routes, 95 % CI) and
``plots/ablation.png``.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from clear.atomic import write_json_atomic, write_text_atomic
from clear.config import ConfigError, parse_stage_command, stage_main, to_dict, validate_section
from clear.eval.ablation import (
    ABLATION_METRICS,
    ArmRun,
    ablation_markdown,
    arm_differences,
    arm_rows,
    plot_ablation,
)
from clear.eval.policies import EXPERT
from clear.eval.results import read_csv
from clear.eval.tables import write_csv_rows
from clear.models.acting import ACTION_SPACES
from clear.platform import connect, shutdown
from clear.platform.stages import StageOptions, StageRun, stage_identity
from clear.platform.tracking import PARENT_TAG, Tracker, probe_tracking
from pipelines.evaluate import run_evaluate
from pipelines.finetune import run_finetune
from pipelines.full import STAGES, FullConfig, add_force_argument, check_forced, run_stage_list, set_key

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "ablate.yaml"
ABLATIONS = ("action_space", "scaling")
TITLES = {"action_space": "RL action space", "scaling": "Effect of scaling"}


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
        if self.seeds < 1:
            raise ConfigError(f"config key 'seeds': must be >= 1, got {self.seeds}")
        if not self.scale > 0:
            raise ConfigError(f"config key 'scale': must be > 0, got {self.scale}")
        if len(self.action_spaces) < 2 or len(set(self.action_spaces)) != len(self.action_spaces):
            raise ConfigError(
                f"config key 'action_spaces': needs >= 2 distinct action spaces, got {self.action_spaces}"
            )
        for space in self.action_spaces:
            if space not in ACTION_SPACES:
                raise ConfigError(f"config key 'action_spaces': {space!r} is not one of {', '.join(ACTION_SPACES)}")
        names = [p.name for p in self.ladder]
        if len(self.ladder) < 2 or len(set(names)) != len(names):
            raise ConfigError(f"config key 'ladder': needs >= 2 points with distinct names, got {names}")
        for i, point in enumerate(self.ladder):
            for key in ("total_samples", "total_batch", "minibatch"):
                if getattr(point, key) < 1:
                    raise ConfigError(f"config key 'ladder.{i}.{key}': must be >= 1, got {getattr(point, key)}")


@dataclass
class AblateConfig(FullConfig):
    """The pipeline's stage configs (shared prep / pretrain, per-arm finetune / evaluate) plus the ablation."""

    ablation: AblationConfig = field(default_factory=AblationConfig)

    def validate(self) -> None:
        super().validate()
        validate_section("ablation", self.ablation)


@dataclass(frozen=True)
class Arm:
    """One arm: the finetune keys it sets and the columns the table shows for it."""

    name: str
    finetune: Mapping[str, Any]  # dotted finetune key -> value
    columns: Mapping[str, Any]


def _budget(samples: int, scale: float, batch: int) -> int:
    return max(batch, int(round(samples * scale)))  # at least one PPO update


def arms_of(ablation: str, config: AblateConfig) -> list[Arm]:
    cfg = config.ablation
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
    arms = []
    for point in cfg.ladder:
        samples = _budget(point.total_samples, cfg.scale, point.total_batch)
        arms.append(
            Arm(
                point.name,
                {"total_samples": samples, "ppo.total_batch": point.total_batch, "ppo.minibatch": point.minibatch},
                {
                    "samples": samples,
                    "batch": f"{point.total_batch}/{point.minibatch}",
                    "updates": math.ceil(samples / point.total_batch),
                },
            )
        )
    return arms


def baseline_arm(ablation: str, arms: list[Arm]) -> str:
    """The arm every other is compared with: direct control (is waypoint ahead?), or the smallest budget."""
    return "control" if ablation == "action_space" and "control" in [a.name for a in arms] else arms[0].name


def arm_finetune_config(config: AblateConfig, arm: Arm, seed: int, pretrain_checkpoint: str) -> Any:
    """The finetune config of one (arm, training seed), validated (errors name the arm and seed)."""
    finetune = copy.deepcopy(config.finetune)
    finetune.cluster, finetune.tracking = config.cluster, config.tracking
    for key, value in arm.finetune.items():
        set_key(finetune, key, value)
    finetune.seed = seed
    finetune.pretrain_checkpoint = pretrain_checkpoint
    try:
        validate_section("finetune", finetune)
    except ConfigError as error:
        raise ConfigError(f"ablation arm {arm.name!r} (seed {seed}): {error}") from None
    return finetune


def arm_evaluate_config(
    config: AblateConfig, policies: dict[str, str | None], finetune_run_id: str | None, dataset: str
) -> Any:
    """The evaluate config of one row set: the pipeline's evaluate settings, these policies, the shared
    prep dataset for the open-loop rows, no video."""
    evaluate = copy.deepcopy(config.evaluate)
    evaluate.open_loop.data_dir = dataset
    evaluate.cluster, evaluate.tracking = config.cluster, config.tracking
    evaluate.policies = dict(policies)
    evaluate.baseline = "IL" if "IL" in policies else None
    evaluate.finetune_run_id = finetune_run_id
    evaluate.video.routes = []  # the qualitative video is the pipeline's, not every arm's
    evaluate.open_loop.enabled = "IL" in policies  # a finetuned policy's VLA is the IL row's: scored once
    validate_section("evaluate", evaluate)
    return evaluate


def _arm_seed_run(tracker: Tracker, parent_id: str, ablation: str, arm: Arm, seed: int) -> str:
    """The (arm, seed) child run under the parent: reopened when a killed attempt left it, else new."""
    found = tracker.find_runs(
        f"tags.`{PARENT_TAG}` = '{parent_id}' and tags.arm = '{arm.name}' and tags.seed = '{seed}'"
    )
    tags = {PARENT_TAG: parent_id, "ablation": ablation, "arm": arm.name, "seed": str(seed), "stage": "ablation-arm"}
    if found:
        tracker.reopen(found[0], tags)
        return found[0]
    params = {**{f"arm.{k}": v for k, v in arm.finetune.items()}, "seed": seed}
    return tracker.start(f"{ablation}-{arm.name}-seed{seed}", params, tags)


def run_ablation(ablation: str, config: AblateConfig, forced: tuple[str, ...]) -> dict[str, Any]:
    arms = arms_of(ablation, config)
    for arm in arms:  # every arm's config is checked before any stage starts
        for seed in range(config.ablation.seeds):
            arm_finetune_config(config, arm, seed, config.finetune.pretrain_checkpoint)
    probe_tracking(config.tracking)
    # Validated: from here on the stages log their progress (episodes done / total, ETA) at INFO.
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    tracker = Tracker(config.tracking)
    parent = StageRun(
        config.runs_root, f"ablate-{ablation}", stage_identity(f"ablate-{ablation}", config, {}), tracker, reuse=False
    )
    owns_ray, status = False, "FAILED"
    try:
        parent.open(to_dict(config), {"ablation": ablation, "forced": ",".join(forced) or "none"})
        parent_id = tracker.active_run_id
        owns_ray = connect(config.cluster)
        shared = run_stage_list(config, [s for s in STAGES if s.name in ("prep", "pretrain")], forced, parent_id)
        vla = str(shared["pretrain"].outputs["checkpoint"])
        dataset = str(shared["prep"].outputs["dataset"])
        references: dict[str, Any] = {}
        if config.ablation.references:
            ref_config = arm_evaluate_config(config, {"IL": vla, "expert": EXPERT}, None, dataset)
            _, ref_summary = run_evaluate(ref_config, StageOptions("evaluate" in forced, parent_id))
            references = ref_summary["closed_loop"]
        children = Tracker(config.tracking)  # the (arm, seed) runs; ``tracker`` stays on the parent
        runs = []
        for arm in arms:
            for seed in range(config.ablation.seeds):
                runs.append(_run_arm_seed(config, ablation, arm, seed, vla, dataset, forced, parent_id, children))
        suites = list(config.evaluate.suites)
        rows = arm_rows(runs, suites, references)
        differences = arm_differences(runs, baseline_arm(ablation, arms), suites)
        title = f"{TITLES[ablation]} ({config.ablation.seeds} training seeds per arm)"
        columns = list(arms[0].columns)
        folder = parent.folder
        files = {
            "table_md": write_text_atomic(
                folder / "tables" / "ablation.md", ablation_markdown(title, rows, differences, columns)
            ),
            "table_csv": write_csv_rows(folder / "tables" / "ablation.csv", rows),
            "differences_csv": write_csv_rows(folder / "tables" / "ablation_differences.csv", differences),
            "plot_png": plot_ablation(rows, runs, folder / "plots" / "ablation.png", TITLES[ablation]),
        }
        metrics = {
            f"{row['row']}/{row['suite']}/{metric}_{stat}": row[f"{metric}_{stat}"]
            for row in rows
            for metric in ABLATION_METRICS
            for stat in ("mean", "std")
            if math.isfinite(row[f"{metric}_{stat}"])
        }
        tracker.log_metrics(metrics, step=0)
        for path in files.values():
            tracker.log_artifact(path, artifact_path=path.parent.name)
        summary = {
            "ablation": ablation,
            "parent_run_id": parent_id,
            "mlflow_uri": tracker.uri,
            "rows": rows,
            "differences": differences,
            "artifacts": {k: str(v) for k, v in files.items()},
        }
        files["summary"] = write_json_atomic(folder / "summary.json", summary)
        parent.complete(files)
        status = "FINISHED"
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        parent.close(status)
        if owns_ray:
            shutdown()
    return summary


def _run_arm_seed(
    config: AblateConfig,
    ablation: str,
    arm: Arm,
    seed: int,
    vla: str,
    dataset: str,
    forced: tuple[str, ...],
    parent_id: str,
    tracker: Tracker,
) -> ArmRun:
    """finetune + evaluate of one (arm, seed), nested under its own child run of the ablation's parent."""
    child_id = _arm_seed_run(tracker, parent_id, ablation, arm, seed)
    status = "FAILED"
    try:
        finetune = arm_finetune_config(config, arm, seed, vla)
        recipe, finetuned, _ = run_finetune(finetune, StageOptions("finetune" in forced, child_id))
        assert recipe.result is not None
        evaluate = arm_evaluate_config(config, {arm.name: str(finetuned)}, recipe.result.producer_run_id, dataset)
        _, summary = run_evaluate(evaluate, StageOptions("evaluate" in forced, child_id))
        results = tuple(read_csv(summary["artifacts"]["results"]))
        metrics = {"samples": float(arm.columns["samples"])}
        for suite, numbers in summary["closed_loop"][arm.name].items():
            metrics.update({f"{suite}/{m}": float(numbers[m]) for m in ABLATION_METRICS})
        tracker.log_metrics(metrics, step=0)
        tracker.set_tags({"finetune_run_id": recipe.result.producer_run_id, "finetuned_checkpoint": str(finetuned)})
        status = "FINISHED"
        return ArmRun(arm.name, seed, results, dict(arm.columns))
    finally:
        tracker.end(status)


def _add_arguments(parser: Any) -> None:
    parser.add_argument("ablation", choices=ABLATIONS, help="which ablation: " + ", ".join(ABLATIONS))
    add_force_argument(parser)


@stage_main
def main(argv: list[str] | None = None) -> dict[str, Any]:
    config, args = parse_stage_command(AblateConfig, DEFAULT_CONFIG, __doc__.splitlines()[0], argv, _add_arguments)
    forced = check_forced(args.force)
    summary = run_ablation(args.ablation, config, forced)
    print(Path(summary["artifacts"]["table_md"]).read_text())
    print(json.dumps({k: summary[k] for k in ("ablation", "parent_run_id", "mlflow_uri")}), file=sys.stderr)
    return summary


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
