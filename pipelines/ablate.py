"""The paper's two ablations as one command each, and its three findings with verdicts in one more.

    python pipelines/ablate.py action_space [--config pipelines/configs/ablate.yaml] [--force STAGE ...] [key=value ...]
    python pipelines/ablate.py scaling      [...]
    python pipelines/ablate.py reproduce    [...]

``action_space``: residual waypoints (CLEAR) vs direct control at the same budget (the paper's "RL Action
Space" table, 39.89 vs 33.91 DS on longest6). ``scaling``: the ladder of ``ablation.ladder`` (the paper's
10M / 40M / 100M, 1 : 4 : 10, each with its own total / mini batch) at the local size. Every arm is
finetuned with ``ablation.seeds`` training seeds; ``ablation.scale`` multiplies every arm's sample budget
(the ratio between ladder points stays). prep and pretrain are shared by all arms and cached by identity,
as are finetune and evaluate runs already made (``clear/runs/stages.py``).

MLflow: one parent run per ablation (tags ``ablation``), one child per (arm, training seed) (tags
``ablation``, ``arm``, ``seed``; its finetune and evaluate stage runs nested under it, and its evaluation
numbers logged on it as ``<suite>/driving_score`` etc., so the compare view lines the arms up), and the
reference rows (IL: the pretrained VLA's own plan; the expert) evaluated once under the parent. The parent
holds the comparison: ``tables/ablation.md|csv`` (mean ± std over training seeds), ``tables/
ablation_differences.csv`` (arm minus baseline arm, paired bootstrap over routes, 95 % CI) and
``plots/ablation.png``.

``reproduce``: issue #10's local reproduction (``clear/eval/reproduction.py``), spending the budget once.
Its runs are the ladder's points in the waypoint action space plus direct control at the top point's
budget and batch, each with ``ablation.seeds`` training seeds; the ladder arms are the very finetune
configs ``scaling`` runs (same names too), so either command reuses the other's finetune and evaluate
stages. Finding 1 (CLEAR vs IL) takes the top point's waypoint runs and the IL reference row, finding 2
(waypoint vs control) the same runs against the control arm, finding 3 the ladder. The verdicts go to
``reproduction.out_dir`` (``reproduction.md`` / ``.json``, with the command, commit and wall time) and to
the parent run's folder and MLflow artifacts.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import shlex
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, ClassVar

from mlflow.exceptions import MlflowException

from clear.atomic import write_json_atomic, write_text_atomic
from clear.cluster import connect, shutdown
from clear.config import ConfigError, parse_stage_command, stage_main, to_dict, validate_section
from clear.eval import reproduction
from clear.eval.ablation import (
    ABLATION_METRICS,
    ArmRun,
    ablation_markdown,
    arm_differences,
    arm_rows,
    plot_ablation,
)
from clear.eval.policies import EXPERT
from clear.eval.tables import write_csv_rows
from clear.models.acting import ACTION_SPACES
from clear.rollout.episode_result import EpisodeResult, read_csv
from clear.runs.identity import stage_identity
from clear.runs.job_paths import check_job_paths
from clear.runs.recipe import run_stage
from clear.runs.stages import StageOptions, StageRun
from clear.runs.store import scrub
from clear.runs.tracking import PARENT_TAG, Tracker, probe_tracking
from pipelines.evaluate import LABEL_PATTERN, EvaluateRecipe, read_summary
from pipelines.finetune import FinetuneRecipe
from pipelines.full import STAGES, FullConfig, add_force_argument, check_forced, run_stage_list, set_key

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "ablate.yaml"
ABLATIONS = ("action_space", "scaling", "reproduce")
TITLES = {"action_space": "RL action space", "scaling": "Effect of scaling", "reproduce": "Reproduction"}
REPO_ROOT = Path(__file__).resolve().parents[1]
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
            if not LABEL_PATTERN.match(point.name):  # the name labels the arm's evaluate row and metrics
                raise ConfigError(
                    f"config key 'ladder.{i}.name': {point.name!r} may hold letters, digits, '_', '.', '-'"
                )
            for key in ("total_samples", "total_batch", "minibatch"):
                if getattr(point, key) < 1:
                    raise ConfigError(f"config key 'ladder.{i}.{key}': must be >= 1, got {getattr(point, key)}")


@dataclass
class ReproductionConfig:
    """Where ``reproduce`` writes its verdicts (besides the parent run's folder and MLflow artifacts)."""

    out_dir: str = "results"  # reproduction.md and reproduction.json go here (the repo's results/)

    def validate(self) -> None:
        # Not resolved here: only reproduce writes there, and check_reproduce refuses a relative path in a
        # Ray job first (the other ablations must not be refused for a folder they never write).
        if not str(self.out_dir).strip():
            raise ConfigError("config key 'out_dir': must be a non-empty path")


@dataclass
class AblateConfig(FullConfig):
    """The pipeline's stage configs (shared prep / pretrain, per-arm finetune / evaluate) plus the ablation."""

    ablation: AblationConfig = field(default_factory=AblationConfig)
    reproduction: ReproductionConfig = field(default_factory=ReproductionConfig)
    # Where the verdicts are written does not change what any run computes.
    IDENTITY_EXCLUDE: ClassVar[tuple[str, ...]] = (*FullConfig.IDENTITY_EXCLUDE, "reproduction")

    def validate(self) -> None:
        super().validate()
        validate_section("ablation", self.ablation)
        validate_section("reproduction", self.reproduction)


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


def arms_of(ablation: str, config: AblateConfig) -> list[Arm]:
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


def check_reproduce(config: AblateConfig, arms: Sequence[Arm]) -> None:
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


def run_ablation(
    ablation: str, config: AblateConfig, forced: tuple[str, ...], provenance: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Shared prep / pretrain, the reference rows, every (arm, seed), then the ablation's report.
    ``provenance``: what ``reproduce`` records about the command (see ``command_provenance``)."""
    provenance = dict(provenance or command_provenance(None))
    arms = arms_of(ablation, config)
    if ablation == "reproduce":
        check_reproduce(config, arms)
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
        reference_runs: dict[str, ArmRun] = {}
        ref_summary: dict[str, Any] = {}
        if config.ablation.references:
            ref_config = arm_evaluate_config(config, {"IL": vla, "expert": EXPERT}, None, dataset)
            ref_summary = read_summary(
                run_stage(EvaluateRecipe(ref_config, StageOptions("evaluate" in forced, parent_id)))
            )
            references = ref_summary["closed_loop"]
            if ablation == "reproduce":  # per-route episodes, as the arms have: the CI of CLEAR - IL needs them
                reference_runs = reference_arm_runs(read_csv(ref_summary["artifacts"]["results"]), ("IL", "expert"))
        children = Tracker(config.tracking)  # the (arm, seed) runs; ``tracker`` stays on the parent
        runs = []
        for arm in run_order(ablation, arms):
            for seed in range(config.ablation.seeds):
                runs.append(_run_arm_seed(config, ablation, arm, seed, vla, dataset, forced, parent_id, children))
        position = {arm.name: i for i, arm in enumerate(arms)}
        runs.sort(key=lambda run: position[run.arm])  # tables in the arms' order (stable: seeds stay in order)
        suites = list(config.evaluate.suites)
        rows = arm_rows(runs, suites, references)
        folder = parent.folder
        summary: dict[str, Any] = {"ablation": ablation, "parent_run_id": parent_id, "mlflow_uri": tracker.uri}
        if ablation == "reproduce":
            provenance.update(
                parent_run_id=parent_id,
                mlflow_uri=tracker.uri,
                prep=scrub(to_dict(config.prep)),
                pretrain=scrub(to_dict(config.pretrain)),
                pretrain_val=pretrain_validation(tracker, shared["pretrain"].producer_run_id, ref_summary),
            )
            files, extra_metrics, report = report_reproduction(config, arms, runs, reference_runs, provenance, folder)
            summary["reproduction"] = report
        else:
            files, extra_metrics, differences = _report_ablation(ablation, config, arms, runs, rows, folder)
            summary["differences"] = differences
        files["plot_png"] = plot_ablation(rows, runs, folder / "plots" / "ablation.png", TITLES[ablation])
        metrics = {
            f"{row['row']}/{row['suite']}/{metric}_{stat}": row[f"{metric}_{stat}"]
            for row in rows
            for metric in ABLATION_METRICS
            for stat in ("mean", "std")
            if math.isfinite(row[f"{metric}_{stat}"])
        }
        tracker.log_metrics({**metrics, **extra_metrics}, step=0)
        for path in files.values():
            tracker.log_artifact(path, artifact_path=path.parent.name)
        summary.update(rows=rows, artifacts={k: str(v) for k, v in files.items()})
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


def _report_ablation(
    ablation: str,
    config: AblateConfig,
    arms: Sequence[Arm],
    runs: Sequence[ArmRun],
    rows: Sequence[Mapping[str, Any]],
    folder: Path,
) -> tuple[dict[str, Path], dict[str, float], list[dict[str, Any]]]:
    """``action_space`` / ``scaling``: the arms' table and their differences from the baseline arm."""
    differences = arm_differences(runs, baseline_arm(ablation, list(arms)), list(config.evaluate.suites))
    title = f"{TITLES[ablation]} ({config.ablation.seeds} training seeds per arm)"
    columns = list(arms[0].columns)
    files = {
        "table_md": write_text_atomic(
            folder / "tables" / "ablation.md", ablation_markdown(title, rows, differences, columns)
        ),
        "table_csv": write_csv_rows(folder / "tables" / "ablation.csv", rows),
        "differences_csv": write_csv_rows(folder / "tables" / "ablation_differences.csv", differences),
    }
    return files, {}, differences


def report_reproduction(
    config: AblateConfig,
    arms: Sequence[Arm],
    runs: Sequence[ArmRun],
    references: Mapping[str, ArmRun],
    provenance: dict[str, Any],
    folder: Path,
) -> tuple[dict[str, Path], dict[str, float], dict[str, Any]]:
    """``reproduce``: the three findings from the shared runs, written to the parent's folder and out_dir."""
    suites = list(config.evaluate.suites)
    ladder, control = ladder_and_control(arms)
    top = ladder[-1]

    def group(arm: Arm, label: str) -> tuple[str, list[ArmRun]]:
        return label, [r for r in runs if r.arm == arm.name]

    il, expert = references["IL"], references["expert"]
    findings = [
        reproduction.clear_vs_il(group(top, f"CLEAR-{top.name}"), il, expert, suites),
        reproduction.action_space(
            group(top, f"{REPRODUCE_WAYPOINT}-{top.name}"),
            group(control, f"{REPRODUCE_CONTROL}-{top.name}"),
            expert,
            suites,
        ),
        reproduction.scaling([group(a, f"{REPRODUCE_WAYPOINT}-{a.name}") for a in ladder], il, expert, suites),
    ]
    finished = time.time()
    provenance.update(
        finished=_timestamp(finished),
        wall_time_s=round(finished - provenance.pop("started_unix"), 1),
        training_seeds=list(range(config.ablation.seeds)),
        evaluate={key: to_dict(config.evaluate)[key] for key in ("suites", "route_limit", "seeds", "seed", "protocol")},
        arms={a.name: {"finetune": dict(a.finetune), **a.columns} for a in arms},
        protocol_checks=reproduction.protocol_checks(config.ablation.seeds, suites),
    )
    record = reproduction.reproduction_record(findings, provenance)
    markdown = reproduction.reproduction_markdown(record)
    files = {
        "reproduction_md": write_text_atomic(folder / "tables" / "reproduction.md", markdown),
        "reproduction_json": write_json_atomic(folder / "tables" / "reproduction.json", record),
    }
    out = Path(config.reproduction.out_dir).resolve()  # outside the parent's folder: not in its complete marker
    write_text_atomic(out / "reproduction.md", markdown)
    write_json_atomic(out / "reproduction.json", record)
    metrics = {f"reproduction/{f.key}/holds": float(f.holds) for f in findings}
    report = {
        "holds": {f.key: f.holds for f in findings},
        "out_md": str(out / "reproduction.md"),
        "out_json": str(out / "reproduction.json"),
    }
    return files, metrics, report


def reference_arm_runs(results: Sequence[EpisodeResult], labels: Sequence[str]) -> dict[str, ArmRun]:
    """The reference evaluation's episodes as one ``ArmRun`` per row (no training seed: seed 0 stands in)."""
    runs = {label: ArmRun(label, 0, tuple(r for r in results if r.policy == label)) for label in labels}
    empty = [label for label, run in runs.items() if not run.results]
    if empty:
        raise ValueError(f"the reference evaluation's results hold no episodes of {empty}")
    return runs


def pretrain_validation(tracker: Tracker, pretrain_run_id: str, ref_summary: Mapping[str, Any]) -> dict[str, Any]:
    """The pretrained VLA's open-loop numbers where they can be read: the pretrain run's last ``val_l2_*``
    / ``val_collision_rate*`` metrics on MLflow, and the reference evaluate's open-loop IL row."""
    found: dict[str, Any] = {}
    try:
        logged = tracker.client.get_run(pretrain_run_id).data.metrics
        found["pretrain_run"] = {
            k: v for k, v in sorted(logged.items()) if k.startswith(("val_l2", "val_collision_rate"))
        }
    except MlflowException as error:  # a store that lost the run: the record says so instead of failing
        found["pretrain_run"] = f"not reachable ({type(error).__name__})"
    if ref_summary.get("open_loop", {}).get("IL"):
        found["evaluate_open_loop_IL"] = ref_summary["open_loop"]["IL"]
    return found


def _timestamp(unix: float) -> str:
    return datetime.fromtimestamp(unix, tz=timezone.utc).isoformat(timespec="seconds")


def git_commit(root: Path = REPO_ROOT) -> str:
    """``git rev-parse HEAD`` plus "-dirty" when ``git status --porcelain`` lists anything; "unknown (...)"
    without git or outside a checkout (a Ray job's working-dir copy has no .git)."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True, timeout=30
        ).stdout.strip()
        changes = subprocess.run(
            ["git", "status", "--porcelain"], cwd=root, capture_output=True, text=True, check=True, timeout=30
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError) as error:
        return f"unknown ({type(error).__name__})"
    return head + ("-dirty" if changes else "")


def command_provenance(argv: Sequence[str] | None) -> dict[str, Any]:
    """The command as typed (``argv``: its arguments; None: this process's), its commit and start time.
    Taken before any work, so the commit is the code that ran and not "dirty" from the results it writes."""
    script, args = (sys.argv[0], sys.argv[1:]) if argv is None else (__file__, list(argv))
    try:
        script = str(Path(script).resolve().relative_to(REPO_ROOT))
    except ValueError:
        pass  # a script outside the repo: keep the path as given
    started = time.time()
    return {
        "command": shlex.join(["python", script, *args]),
        "commit": git_commit(),
        "started": _timestamp(started),
        "started_unix": started,
    }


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
        finetuned = run_stage(FinetuneRecipe(finetune, StageOptions("finetune" in forced, child_id)))
        checkpoint = finetuned.outputs["checkpoint"]
        evaluate = arm_evaluate_config(config, {arm.name: str(checkpoint)}, finetuned.producer_run_id, dataset)
        summary = read_summary(run_stage(EvaluateRecipe(evaluate, StageOptions("evaluate" in forced, child_id))))
        results = tuple(read_csv(summary["artifacts"]["results"]))
        metrics = {"samples": float(arm.columns["samples"])}
        for suite, numbers in summary["closed_loop"][arm.name].items():
            metrics.update({f"{suite}/{m}": float(numbers[m]) for m in ABLATION_METRICS})
        tracker.log_metrics(metrics, step=0)
        tracker.set_tags({"finetune_run_id": finetuned.producer_run_id, "finetuned_checkpoint": str(checkpoint)})
        status = "FINISHED"
        return ArmRun(arm.name, seed, results, dict(arm.columns))
    finally:
        tracker.end(status)


def _add_arguments(parser: Any) -> None:
    parser.add_argument("ablation", choices=ABLATIONS, help="which ablation: " + ", ".join(ABLATIONS))
    add_force_argument(parser)


@stage_main
def main(argv: list[str] | None = None) -> dict[str, Any]:
    provenance = command_provenance(argv)  # before anything: the whole command's wall time and commit
    config, args = parse_stage_command(AblateConfig, DEFAULT_CONFIG, __doc__.splitlines()[0], argv, _add_arguments)
    forced = check_forced(args.force)
    summary = run_ablation(args.ablation, config, forced, provenance)
    table = "reproduction_md" if args.ablation == "reproduce" else "table_md"
    print(Path(summary["artifacts"][table]).read_text())
    print(json.dumps({k: summary[k] for k in ("ablation", "parent_run_id", "mlflow_uri")}), file=sys.stderr)
    return summary


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
