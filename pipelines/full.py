"""The whole CLEAR pipeline as chained stages: prep -> pretrain -> finetune -> evaluate.

Locally: ``python pipelines/full.py`` (embedded Ray, sqlite MLflow, tiny VLA, highway-env).
On a cluster: ``ray job submit --working-dir . -- python pipelines/full.py --config <cluster.yaml>``
with ``cluster.address=auto``.

MLflow: one parent run per pipeline (``full-<identity>``), each stage a nested child run. Stages hand
over by path: a child run records its outputs as ``output.<name>`` tags and the next stage's input
key is set from that tag (``Stage.inputs``). Each stage caches by identity
(``clear/runs/stages.py``): a stage whose identity has verified outputs is reused, appearing as a
child tagged ``reused=true``, ``reused_from=<the FINISHED run>``; ``--force STAGE`` reruns that stage
(repeatable). A pipeline killed mid-stage and rerun reopens its parent run, reuses the finished stages
and resumes the unfinished one from its checkpoint, in its own MLflow run. Everything the command
line says is checked before any stage starts (config keys, ``--force`` names, the tracking server).

    python pipelines/full.py [--config pipelines/configs/full.yaml] [--force STAGE ...] [key=value ...]
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from clear.atomic import write_json_atomic
from clear.cluster import ClusterConfig, connect, shutdown
from clear.config import (
    ConfigError,
    StageInputError,
    config_section,
    parse_stage_command,
    stage_main,
    to_dict,
    validate_section,
)
from clear.envs.drive_env import DriveEnvConfig
from clear.eval.main_job import headline_metrics, verdict_lines
from clear.runs.identity import stage_identity
from clear.runs.job_paths import check_stage_paths, resolve_runs_root
from clear.runs.recipe import Recipe, run_stage
from clear.runs.stages import StageOptions, StageResult, StageRun
from clear.runs.tracking import Tracker, TrackingConfig, probe_tracking
from pipelines.evaluate import EvaluateConfig, EvaluateRecipe
from pipelines.finetune import FinetuneConfig, FinetuneRecipe
from pipelines.prep import PrepConfig, PrepRecipe
from pipelines.pretrain import PretrainConfig, PretrainRecipe

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "full.yaml"
SUMMARY_FILE = "summary.json"


@dataclass(frozen=True)
class Stage:
    """One row of the pipeline: the stage's recipe, and which of its keys earlier stages' outputs set."""

    name: str  # also its section in FullConfig
    recipe: Callable[[Any, StageOptions], Recipe]  # (its config section, options) -> the recipe run_stage runs
    # (dotted) key -> (earlier stage, output name); the output name RUN_ID hands over that stage's MLflow run id
    inputs: Mapping[str, tuple[str, str]] = field(default_factory=dict)


RUN_ID = "run_id"  # Stage.inputs' name for "the MLflow run that made the earlier stage's outputs"


def get_key(config: Any, dotted: str) -> Any:
    """A (dotted) config key's value; a dict level (``evaluate.policies``) is indexed by name."""
    for name in dotted.split("."):
        config = config.get(name) if isinstance(config, dict) else getattr(config, name)
    return config


def set_key(config: Any, dotted: str, value: Any) -> None:
    *parents, leaf = dotted.split(".")
    for name in parents:
        config = config[name] if isinstance(config, dict) else getattr(config, name)
    if isinstance(config, dict):
        config[leaf] = value
    else:
        setattr(config, leaf, value)


STAGES: tuple[Stage, ...] = (
    Stage("prep", PrepRecipe),
    Stage("pretrain", PretrainRecipe, {"data_dir": ("prep", "dataset")}),
    Stage("finetune", FinetuneRecipe, {"pretrain_checkpoint": ("pretrain", "checkpoint")}),
    Stage(
        "evaluate",
        EvaluateRecipe,
        {
            "policies.IL": ("pretrain", "checkpoint"),  # the IL row: the pretrained VLA's own plan
            "policies.CLEAR": ("finetune", "checkpoint"),
            "open_loop.data_dir": ("prep", "dataset"),  # held-out expert logs: its val split
            "finetune_run_id": ("finetune", RUN_ID),  # the learning curve is read back from that run
        },
    ),
)
STAGE_NAMES = tuple(stage.name for stage in STAGES)


@dataclass
class FullConfig:
    """Stage configs; the runs folder, cluster and tracking settings are shared by all stages."""

    runs_root: str = "runs"  # every stage's outputs go to <runs_root>/<stage>/<identity>/
    prep: PrepConfig = field(default_factory=PrepConfig)
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    # The wired input paths change with the earlier stages' identities, which the pipeline's own
    # identity already holds (through their configs).
    IDENTITY_EXCLUDE: ClassVar[tuple[str, ...]] = tuple(f"{s.name}.{key}" for s in STAGES for key in s.inputs)

    def validate(self) -> None:
        # One runs folder, one cluster and one MLflow store for the whole pipeline; each stage reads
        # what the one before wrote. A stage's own copy of a shared or wired key is refused, not
        # silently replaced.
        validate_section("cluster", self.cluster)
        validate_section("tracking", self.tracking)
        check_stage_paths(self)  # in a Ray job, relative outputs would land in Ray's temporary copy
        self.runs_root = resolve_runs_root(self.runs_root)
        for stage in STAGES:
            config = getattr(self, stage.name)
            for name, shared in (("cluster", self.cluster), ("tracking", self.tracking)):
                if hasattr(config, name) and getattr(config, name) is not shared:  # (validate runs twice)
                    _refuse_stage_copy(f"{stage.name}.{name}", getattr(config, name), type(shared)(), f"{name}.")
                    setattr(config, name, shared)
            if not _same_path(config.runs_root, type(config)().runs_root) and config.runs_root != self.runs_root:
                raise ConfigError(
                    f"config key '{stage.name}.runs_root': the pipeline's stages share one runs folder; "
                    "set 'runs_root' instead"
                )
            config.runs_root = self.runs_root
            for key, (source, output) in stage.inputs.items():
                value, default = get_key(config, key), get_key(type(config)(), key)
                if value is None or value == default or (output != RUN_ID and default and _same_path(value, default)):
                    continue  # left as it is (or dropped: a null evaluate row), the pipeline sets it
                raise ConfigError(
                    f"config key '{stage.name}.{key}': the pipeline sets it from the {source} stage's "
                    f"'{output}' output; change the {source} config instead, or run pipelines/"
                    f"{stage.name}.py on its own to use another input"
                )
        model = (self.pretrain.model.image_height, self.pretrain.model.image_width)
        for name in ("prep", "finetune"):  # prep renders the VLA's training images, finetune its RL inputs
            env = getattr(self, name).env
            if (env.image_height, env.image_width) != model:
                raise ConfigError(
                    f"config key '{name}.env.image_height/width': {(env.image_height, env.image_width)} "
                    f"differs from the VLA's pretrain.model {model}"
                )
        self._wire_evaluate_env()
        for stage in STAGES:
            validate_section(stage.name, getattr(self, stage.name))

    def _wire_evaluate_env(self) -> None:
        """evaluate drives the finetuned policy in the env it learned in (its checkpoint refuses any other):
        left at its defaults, ``evaluate.env`` is finetune's; set, it must agree on the driving settings."""
        from clear.models.policy_checkpoint import DRIVING_SETTINGS

        if self.evaluate.env == DriveEnvConfig():
            self.evaluate.env = copy.deepcopy(self.finetune.env)
            return
        for key in DRIVING_SETTINGS:
            if key != "action_space" and getattr(self.evaluate.env, key) != getattr(self.finetune.env, key):
                raise ConfigError(
                    f"config key 'evaluate.env.{key}': {getattr(self.evaluate.env, key)!r} differs from "
                    f"finetune.env.{key} {getattr(self.finetune.env, key)!r}; the finetuned policy only drives "
                    "the env it learned in (leave evaluate.env unset to use finetune's)"
                )


def _same_path(a: str, b: str) -> bool:
    return Path(a).resolve() == Path(b).resolve()


def _refuse_stage_copy(key: str, own: object, default: object, shared_prefix: str) -> None:
    """A stage's copy of a shared section must stay at its defaults (the shared one replaces it)."""
    for item in dataclasses.fields(own):  # type: ignore[arg-type]
        if getattr(own, item.name) != getattr(default, item.name):
            raise ConfigError(
                f"config key '{key}.{item.name}': the pipeline's stages share one section; "
                f"set '{shared_prefix}{item.name}' instead"
            )


def add_force_argument(parser: Any) -> None:
    """The pipeline's ``--force STAGE`` (repeatable), checked by ``check_forced``."""
    parser.add_argument(
        "--force",
        action="append",
        default=[],
        metavar="STAGE",
        help=f"rerun this stage even if a verified result exists (repeatable; one of {', '.join(STAGE_NAMES)})",
    )


def check_forced(names: Sequence[str]) -> tuple[str, ...]:
    """The ``--force`` names, each a stage of ``STAGES`` (a ``ConfigError`` listing them otherwise)."""
    for name in names:
        if name not in STAGE_NAMES:
            raise ConfigError(f"--force {name!r}: not a stage of this pipeline (stages: {', '.join(STAGE_NAMES)})")
    return tuple(dict.fromkeys(names))


def handed_over(tracker: Tracker, result: StageResult, output: str) -> str:
    """The path a finished stage recorded on its MLflow run for ``output`` (what the next stage reads)."""
    tags = tracker.tags(result.mlflow_run_id)
    path = tags.get(f"output.{output}")
    if path is None or not Path(path).exists():
        raise StageInputError(
            f"{result.stage} run {result.mlflow_run_id} records output {output!r} as {path!r}, which does "
            f"not exist: rerun with --force {result.stage}"
        )
    return path


def run_stage_list(
    config: Any, stages: Sequence[Stage], forced: Sequence[str], parent_run_id: str
) -> dict[str, StageResult]:
    """``stages`` in order, nested under ``parent_run_id``; each one's inputs are set from the outputs
    recorded on the runs of the earlier stages in the list. ``config`` holds a section per stage."""
    tracker = Tracker(config.tracking)
    results: dict[str, StageResult] = {}
    for stage in stages:
        section = getattr(config, stage.name)
        for key, (source, output) in stage.inputs.items():
            if source not in results:
                raise ValueError(f"stage {stage.name} reads {source}'s output, but {source} is not run before it")
            *parents, leaf = key.split(".")
            holder = get_key(section, ".".join(parents)) if parents else section
            if isinstance(holder, dict) and leaf not in holder:
                continue  # a row the user dropped (evaluate.policies.IL=null)
            value = (
                results[source].producer_run_id if output == RUN_ID else handed_over(tracker, results[source], output)
            )
            set_key(section, key, value)
        options = StageOptions(force=stage.name in forced, parent_run_id=parent_run_id)
        with config_section(stage.name):  # a stage's own config errors name their key under its section
            results[stage.name] = run_stage(stage.recipe(section, options))
    return results


def run_stages(config: FullConfig, forced: tuple[str, ...], parent_run_id: str, tracker: Tracker) -> dict[str, Any]:
    """Every stage of the pipeline; the summary: each stage's run, identity, folder, outputs, metrics."""
    results = run_stage_list(config, STAGES, forced, parent_run_id)
    stages = {}
    for name, result in results.items():
        stages[name] = {
            "mlflow_run_id": result.mlflow_run_id,
            "reused_from": result.reused_from,
            "identity": result.identity,
            "folder": str(result.folder),
            "outputs": {key: str(path) for key, path in result.outputs.items()},
            "metrics": result.metrics,
        }
    return {"mlflow_uri": tracker.uri, "parent_run_id": parent_run_id, "forced": list(forced), "stages": stages}


@stage_main
def main(argv: list[str] | None = None) -> dict:
    # Every stage's config, the --force names and the tracking server are checked before any stage starts.
    config, args = parse_stage_command(FullConfig, DEFAULT_CONFIG, __doc__.splitlines()[0], argv, add_force_argument)
    forced = check_forced(args.force)
    probe_tracking(config.tracking)
    # Validated: from here on the stages log their progress (episodes done / total, ETA) at INFO.
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    tracker = Tracker(config.tracking)
    # The pipeline's own folder holds its lock and parent run: a killed pipeline rerun with the same
    # config reopens its parent; after a finished one, a rerun is a new parent run (reuse=False).
    identity = stage_identity("full", config, {})
    pipeline = StageRun(config.runs_root, "full", identity, tracker, reuse=False, label="pipeline")
    owns_ray = False
    status = "FAILED"
    try:
        pipeline.open(to_dict(config), {"forced": ",".join(forced) or "none"})  # refuses a running twin first
        owns_ray = connect(config.cluster)
        summary = run_stages(config, forced, tracker.active_run_id, tracker)
        tracker.set_tags({f"{name}.mlflow_run_id": s["mlflow_run_id"] for name, s in summary["stages"].items()})
        table = evaluate_table(summary)
        if table is not None:  # the parent carries the verdict: compare pipelines without children
            tracker.log_metrics(headline_metrics(table), step=0)
        pipeline.complete({"summary": write_json_atomic(pipeline.folder / SUMMARY_FILE, summary)})
        status = "FINISHED"
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        pipeline.close(status)
        if owns_ray:
            shutdown()
    # Every stage's numbers are in the summary file, not on the console (issue #26: no JSON dump).
    print(f"pipeline summary (every stage's outputs and metrics): {pipeline.folder / SUMMARY_FILE}")
    print_verdict(summary, table, config.tracking.experiment)
    return summary


def evaluate_table(summary: dict[str, Any]) -> dict[str, Any] | None:
    """The evaluate stage's summary.json (its tables' numbers), or None when the pipeline ran no evaluate."""
    evaluate = summary["stages"].get("evaluate")
    return None if evaluate is None else json.loads(Path(evaluate["outputs"]["summary"]).read_text())


def print_verdict(summary: dict[str, Any], table: dict[str, Any] | None, experiment: str) -> None:
    """The evaluation table (IL vs CLEAR vs expert on both suites), whether CLEAR beat IL at this budget with
    its interval, and where to see it all in the MLflow UI. ``table``: ``evaluate_table(summary)``."""
    evaluate = summary["stages"].get("evaluate")
    if evaluate is None or table is None:
        return
    print("\n" + Path(evaluate["outputs"]["closed_loop_md"]).read_text())
    finetune = summary["stages"].get("finetune")
    samples = finetune["metrics"].get("samples") if finetune else None
    for line in verdict_lines(table["differences"], samples):  # whether CLEAR beat IL at this budget
        print(line)
    uri = summary["mlflow_uri"]
    ui = f"mlflow ui --backend-store-uri {uri}" if not uri.startswith("http") else uri
    print(
        f"MLflow: {ui} (binds 127.0.0.1:5000), experiment '{experiment}' -> runs table "
        f"(/#/experiments/<id>/runs), parent run {summary['parent_run_id']}; the tables, plots and video are "
        f"artifacts of the evaluate run {evaluate['mlflow_run_id']} (also in {evaluate['folder']})"
    )


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
