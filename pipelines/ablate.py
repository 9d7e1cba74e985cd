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
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from clear.atomic import write_json_atomic
from clear.cluster import connect, shutdown
from clear.config import ConfigError, parse_stage_command, stage_main, to_dict, validate_section
from clear.eval import heldout_log
from clear.eval.ablation import (
    ABLATION_METRICS,
    ArmRun,
    arm_rows,
    plot_ablation,
)
from clear.eval.ablation_arms import AblationConfig, Arm, arms_of, check_reproduce, run_order
from clear.eval.ablation_report import (
    TITLES,
    pretrain_validation,
    reference_arm_runs,
    report_ablation,
    report_reproduction,
    utc_timestamp,
)
from clear.eval.policies import EXPERT
from clear.rollout.episode_result import read_csv
from clear.runs.identity import stage_identity
from clear.runs.provenance import REPO_ROOT, git_commit
from clear.runs.recipe import run_stage
from clear.runs.stages import StageOptions, StageRun
from clear.runs.store import scrub
from clear.runs.tracking import PARENT_TAG, Tracker, probe_tracking
from pipelines.evaluate import EvaluateRecipe, read_summary
from pipelines.finetune import FinetuneRecipe
from pipelines.full import STAGES, FullConfig, add_force_argument, check_forced, run_stage_list, set_key

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "ablate.yaml"
ABLATIONS = ("action_space", "scaling", "reproduce")


@dataclass
class ReproductionConfig:
    """Where ``reproduce`` writes its verdicts (besides the parent run's folder and MLflow artifacts)."""

    out_dir: str = "results"  # reproduction.md and reproduction.json go here (the repo's results/)

    def validate(self) -> None:
        # Not resolved here: only reproduce writes there, and check_reproduce refuses a relative path in a
        # Ray job first (the other ablations must not be refused for a folder they never write).
        if not str(self.out_dir).strip():
            raise ConfigError(f"config key 'out_dir': must be a non-empty path, got {self.out_dir!r}")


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
    # Which held-out log lines this run adds: counted before its first drive (the record cites them).
    provenance["heldout_log_lines_before"] = len(heldout_log.read(config.evaluate.heldout_log))
    # Validated: from here on the stages log their progress (episodes done / total, ETA) at INFO.
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    tracker = Tracker(config.tracking)
    identity = stage_identity(f"ablate-{ablation}", config, {})
    parent = StageRun(
        config.runs_root, f"ablate-{ablation}", identity, tracker, reuse=False, label=f"ablation {ablation}"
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
            files, extra_metrics, differences = report_ablation(ablation, config, arms, runs, rows, folder)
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
        "commit": git_commit(ignore=[heldout_log.DEFAULT_PATH]),
        "started": utc_timestamp(started),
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
