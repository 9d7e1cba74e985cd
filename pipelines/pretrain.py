"""Stage ``pretrain``: imitation learning of the SimLingo-style VLA, its LLM adapted with LoRA.

The learner group is a Ray Train ``TorchTrainer`` whose workers are placed with the learner resource
tag (DDP: gloo on CPU, nccl on GPU); each runs ``clear.il.learner.run_il_learner`` (the loss, the
optimizer and schedule, per-epoch validation, checkpoints and metrics). The final VLA checkpoint
rebuilds its model from the config stored inside it.

Identity: the config plus the dataset's content hash; it trains in ``runs/pretrain/<identity>/`` (Ray
Train run ``pretrain-<identity>``), reused once ``vla.pt`` verifies, resumed when interrupted (``clear.runs``).

    python pipelines/pretrain.py [--config pipelines/configs/pretrain.yaml] [--force] [key=value ...]
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from clear.cluster import ClusterConfig, connect, shutdown
from clear.cluster.learner_group import LearnerGroup, check_retention, export_checkpoint_file, fit_learner_group
from clear.config import (
    ConfigError,
    check,
    config_hash,
    config_section,
    parse_stage_command,
    stage_main,
    validate_section,
)
from clear.data.mlflow_dataset import prep_dataset
from clear.il.dataset import dataset_content_hash, open_training_set
from clear.il.learner import CHECKPOINT_FILE, run_il_learner
from clear.models.vla_config import VLAConfig
from clear.runs.identity import identity_config, stage_identity
from clear.runs.job_paths import resolve_stage_paths
from clear.runs.recipe import StageOutputs, add_force_flag, run_stage
from clear.runs.shared_storage import check_shared_storage
from clear.runs.stages import StageOptions, StageRun
from clear.runs.store import ensure_local
from clear.runs.tracking import MetricBuffer, Tracker, TrackingConfig, probe_tracking

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "pretrain.yaml"


@dataclass
class OptimConfig:
    """AdamW + cosine schedule with linear warm-up (paper: lr 3e-5, weight decay 0.1)."""

    lr: float = 3e-4
    weight_decay: float = 0.1
    warmup_steps: int = 20
    min_lr_ratio: float = 0.1  # cosine decays to lr * min_lr_ratio
    grad_clip: float = 1.0


@dataclass
class PretrainConfig:
    """One IL pretraining run."""

    data_dir: str = "runs/prep/latest"  # the prep stage's dataset folder
    runs_root: str = "runs"  # vla.pt + Ray Train storage go to <runs_root>/pretrain/<identity>/
    epochs: int = 8
    batch_size: int = 16  # per learner worker
    num_workers: int = 1  # learner group size (DDP)
    use_gpu: bool = False
    cpus_per_worker: float = 1.0
    max_failures: int = 1  # learner failures Ray Train recovers from (restores the latest checkpoint)
    keep_checkpoints: int | None = 2  # Ray Train checkpoints (one per epoch) kept on storage, the latest (null: all)
    language_weight: float = 0.2  # weight of the language cross-entropy next to the waypoint losses
    seed: int = 0
    model: VLAConfig = field(default_factory=VLAConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    # Not part of the identity: the dataset counts by its content (an input hash), not its path; how
    # many learner failures to survive, the CPUs a worker reserves and how many checkpoints stay on
    # storage do not change what is learned.
    IDENTITY_EXCLUDE: ClassVar[tuple[str, ...]] = ("data_dir", "max_failures", "cpus_per_worker", "keep_checkpoints")

    def learner_group(self) -> LearnerGroup:
        """The Ray Train worker group this config asks for."""
        return LearnerGroup(
            self.num_workers,
            self.use_gpu,
            self.cpus_per_worker,
            self.cluster.learner_resource,
            self.max_failures,
            self.keep_checkpoints,
            self.cluster.train_log_level,
        )

    def validate(self) -> None:
        check(self, "epochs", "batch_size", "num_workers", ge=1)
        check(self, "max_failures", "language_weight", ge=0)
        check_retention(self.keep_checkpoints)
        check(self, "cpus_per_worker", gt=0)
        validate_section("model", self.model)
        with config_section("optim"):
            check(self.optim, "lr", "grad_clip", gt=0)
            check(self.optim, "weight_decay", "warmup_steps", ge=0)
            check(self.optim, "min_lr_ratio", ge=0, le=1)
        validate_section("cluster", self.cluster)
        validate_section("tracking", self.tracking)
        # Ray Train workers do not run in the driver's working directory: relative paths are
        # resolved here, against the directory the job was started from.
        self.data_dir = str(Path(self.data_dir).resolve())  # runs/prep/latest -> the identity it points at
        resolve_stage_paths(self)


# -- the learner worker (runs inside Ray Train) -------------------------------------------------------
def train_loop_per_worker(loop_config: dict) -> None:
    """One learner of the group: ``clear.il.learner.run_il_learner``, handed rank 0's MLflow run and buffer."""
    import ray.train

    cfg: PretrainConfig = loop_config["config"]
    ensure_local(cfg.data_dir, cfg.runs_root)  # an object-store runs_root: fetched on this learner's node
    tracker = Tracker(cfg.tracking, loop_config["run_id"]) if ray.train.get_context().get_world_rank() == 0 else None
    run_il_learner(
        cfg,
        identity=loop_config["identity"],
        dataset_hash=loop_config["dataset_hash"],
        tracker=tracker,
        metric_buffer=MetricBuffer(tracker),
    )


# -- the driver -------------------------------------------------------------------------------------------
class PretrainRecipe:
    """validate -> setup -> run (train) -> outputs (vla.pt) -> cleanup, as ``clear.runs.recipe.run_stage`` drives it."""

    name = "pretrain"

    def __init__(self, config: PretrainConfig, options: StageOptions | None = None):
        self.config = config
        self.options = options or StageOptions()
        self.owns_ray = False
        self.manifest: dict = {}
        self.tracker = Tracker(config.tracking)
        self.identity = ""
        self.stage: StageRun | None = None
        self.final: Path | None = None  # vla.pt, once run() exported it

    def identify(self) -> str:
        """Check the dataset (before anything starts) and compute this run's identity from it."""
        ensure_local(self.config.data_dir, self.config.runs_root)  # prepped on another node: from the store
        self.manifest = open_training_set(self.config.data_dir, self.config.num_workers)
        if self.manifest["image_shape"][:2] != [self.config.model.image_height, self.config.model.image_width]:
            raise ConfigError(
                f"config key 'model.image_height/width': the dataset's images are "
                f"{self.manifest['image_shape'][:2]}, the model expects "
                f"{[self.config.model.image_height, self.config.model.image_width]}"
            )
        with config_section("model"):  # the heads predict the waypoints the dataset labels, spaced alike
            self.config.model.check_labels(self.manifest["labels"], self.config.data_dir)
        self.identity = stage_identity("pretrain", self.config, {"dataset": dataset_content_hash(self.manifest)})
        return self.identity

    def validate(self) -> str:
        probe_tracking(self.config.tracking)
        return self.identify()

    def label(self) -> str:
        """The MLflow run's name: what the run is."""
        return f"pretrain {self.config.model.preset} {self.config.epochs} ep"

    def tags(self) -> dict[str, str]:
        return {
            "dataset_manifest_hash": self.manifest["config_hash"],
            "dataset_content_hash": dataset_content_hash(self.manifest),
            "data_dir": self.config.data_dir,
            "config_hash": config_hash(identity_config(self.config)),
        }

    def setup(self) -> None:
        self.owns_ray = connect(self.config.cluster)
        # Learners on other nodes read the dataset and write checkpoints under the stage folder.
        check_shared_storage({"runs_root": self.config.runs_root}, self.learner_inputs())

    def learner_inputs(self) -> dict[str, str]:
        """What every learner reads, by config key: the dataset and the base weights' folder (InternVL3-1B)."""
        from clear.models.vla_backbone import local_pretrained_folder

        inputs = {"data_dir": self.config.data_dir}
        base = local_pretrained_folder(self.config.model.preset, self.config.model.pretrained_path)
        if base is not None:
            inputs["model.pretrained_path"] = str(base)
        return inputs

    def run(self) -> None:
        cfg = self.config
        assert self.stage is not None
        # The runs table's Dataset column: what this run trains on (logged again on a resume: MLflow keeps one).
        self.tracker.log_dataset(prep_dataset(self.manifest, cfg.data_dir), context="training")
        loop_config = {
            "config": cfg,
            "run_id": self.tracker.run_id,
            "identity": self.identity,
            "dataset_hash": self.manifest["config_hash"],
        }
        result = fit_learner_group(train_loop_per_worker, loop_config, cfg.learner_group(), self.stage)
        self.final = export_checkpoint_file(result, CHECKPOINT_FILE, self.stage.folder, "pretraining")
        self.tracker.log_artifact(self.final, artifact_path="checkpoints")

    def outputs(self) -> StageOutputs:
        assert self.final is not None
        return StageOutputs({"checkpoint": self.final})

    def cleanup(self) -> None:
        if self.owns_ray:
            shutdown()


@stage_main
def main(argv: list[str] | None = None) -> Path:
    config, args = parse_stage_command(PretrainConfig, DEFAULT_CONFIG, __doc__.splitlines()[0], argv, add_force_flag)
    result = run_stage(PretrainRecipe(config, StageOptions(force=args.force)))
    final = result.outputs["checkpoint"]
    print(f"pretrain: checkpoint {final} (MLflow run {result.mlflow_run_id})", file=sys.stderr)
    return final


if __name__ == "__main__":
    main()
