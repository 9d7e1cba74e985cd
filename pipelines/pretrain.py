"""Stage ``pretrain``: imitation learning of the SimLingo-style VLA, its LLM adapted with LoRA.

The learner group is a Ray Train ``TorchTrainer`` whose workers are placed with the learner resource
tag (DDP: gloo on CPU, nccl on GPU). Loss: smooth-L1 on path and speed waypoints + cross-entropy on the
language answer tokens (commentary and VQA). AdamW with weight decay and a cosine schedule with
warm-up. Every epoch: validation open-loop metrics (L2 at 1/2/3 s, collision rate against the logged
vehicles), a checkpoint through Ray Train (so a restarted run resumes from it) and the metrics in
MLflow. The final VLA checkpoint rebuilds its model from the config stored inside it.

Identity: the config plus the dataset's content hash; it trains in ``runs/pretrain/<identity>/`` (Ray
Train run ``pretrain-<identity>``), reused once ``vla.pt`` verifies, resumed when interrupted (``clear.runs``).

    python pipelines/pretrain.py [--config pipelines/configs/pretrain.yaml] [--force] [key=value ...]
"""

from __future__ import annotations

import math
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from clear.cluster import ClusterConfig, connect, shutdown
from clear.cluster.learner_group import check_retention, export_checkpoint_file, fit_learner_group
from clear.config import (
    ConfigError,
    StageInputError,
    check,
    config_hash,
    config_section,
    parse_stage_command,
    stage_main,
    validate_section,
)
from clear.data.shards import DatasetError, load_split, load_tokenizer_json, read_manifest, verify_shards
from clear.envs.open_loop import open_loop_metrics
from clear.models.il_batches import cosine_with_warmup, make_batch, rank_order
from clear.models.vla_config import VLAConfig
from clear.runs.identity import hash_payload, identity_config, stage_identity
from clear.runs.job_paths import check_stage_paths, resolve_runs_root
from clear.runs.recipe import StageOutputs, add_force_flag, run_stage
from clear.runs.shared_storage import check_shared_storage
from clear.runs.stages import StageOptions, StageRun
from clear.runs.store import ensure_local
from clear.runs.tracking import MetricBuffer, Tracker, TrackingConfig, probe_tracking, resolve_tracking_uri

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "pretrain.yaml"
CHECKPOINT_FILE = "vla.pt"
TRAIN_STATE_FILE = "train_state.pt"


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
        check_stage_paths(self)  # in a Ray job, relative outputs would land in Ray's temporary copy
        self.runs_root = resolve_runs_root(self.runs_root)
        self.tracking.tracking_uri = resolve_tracking_uri(self.tracking.tracking_uri)
        self.tracking.artifact_root = str(Path(self.tracking.artifact_root).resolve())


# -- the dataset -----------------------------------------------------------------------------------
def open_dataset(data_dir: str | Path, num_workers: int, expected_config_hash: str | None = None) -> dict[str, Any]:
    """The prep dataset's manifest once everything training reads is checked, or one StageInputError.

    Checked before any work starts (the driver's ``setup``): the manifest, every shard's checksum and row
    count, the tokenizer, and that each split has a sample for every learner (a learner with no
    validation sample would join the metric all-reduce with a tensor of another size and hang the group).
    """
    root = Path(data_dir)
    try:
        manifest = read_manifest(root, expected_config_hash)
        verify_shards(root, manifest)
        load_tokenizer_json(root, manifest)
        counts = {split: int(manifest["splits"][split]["samples"]) for split in ("train", "val")}
    except DatasetError as error:
        raise StageInputError(
            f"pretrain input: {error}. Re-run prep (it rebuilds a dataset whose files fail their "
            f"checksums) and point data_dir at its folder (default runs/prep/latest)"
        ) from None
    except (KeyError, TypeError, ValueError) as error:  # a manifest that parses but lacks what prep writes
        raise StageInputError(
            f"pretrain input: dataset manifest {root / 'manifest.json'} is incomplete "
            f"({type(error).__name__}: {error}). Re-run prep with --force and point data_dir at "
            f"its folder (default runs/prep/latest)"
        ) from None
    for split, count in counts.items():
        if count < num_workers:
            raise StageInputError(
                f"pretrain input: the {split} split of {root / 'manifest.json'} has {count} "
                f"sample(s), fewer than num_workers={num_workers} learners. Prep more routes "
                f"(num_routes, val_fraction) or lower num_workers"
            )
    return manifest


def dataset_content_hash(manifest: dict[str, Any]) -> str:
    """What the dataset holds, as one hash: its config hash and every shard's and the tokenizer's checksum.

    Why not the manifest file's hash: it also records when and on which node prep ran, so a rebuild
    of the very same data would look like new data.
    """
    shards = sorted((e["file"], e["split"], e["rows"], e["sha256"]) for e in manifest["shards"])
    return hash_payload(
        {"config_hash": manifest["config_hash"], "shards": shards, "tokenizer": manifest["tokenizer"]["sha256"]}
    )


# -- the learner worker (runs inside Ray Train) -------------------------------------------------------
def train_loop_per_worker(loop_config: dict) -> None:
    import ray.train
    import ray.train.torch
    import torch.distributed as dist

    from clear.models.checkpoint import save_checkpoint
    from clear.models.tokenizer import tokenizer_from_json
    from clear.models.vla import build_vla, vla_loss

    cfg: PretrainConfig = loop_config["config"]
    context = ray.train.get_context()
    rank, world = context.get_world_rank(), context.get_world_size()
    torch.manual_seed(cfg.seed)
    ensure_local(cfg.data_dir, cfg.runs_root)  # an object-store runs_root: fetched on this learner's node
    manifest = read_manifest(cfg.data_dir, loop_config["dataset_hash"])
    tokenizer = tokenizer_from_json(load_tokenizer_json(cfg.data_dir, manifest))
    train = load_split(cfg.data_dir, "train")  # every rank holds all: each epoch deals them out anew (rank_order)
    val = load_split(cfg.data_dir, "val")[rank::world]  # no DDP step in validation: an uneven split is fine
    horizons, dt = manifest["open_loop_horizons_s"], manifest["labels"]["speed_dt"]

    model = build_vla(cfg.model, tokenizer)
    trainable = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(trainable, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    per_rank = math.ceil(len(train) / world)  # len(rank_order(...)): the same on every rank
    steps_per_epoch = math.ceil(per_rank / cfg.batch_size)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, cosine_with_warmup(cfg.optim, cfg.epochs * steps_per_epoch)
    )
    start_epoch, global_step, pending_metrics = 0, 0, []
    checkpoint = ray.train.get_checkpoint()
    if checkpoint is not None:  # resume: weights, optimizer, schedule and counters
        with checkpoint.as_directory() as folder:
            state = torch.load(Path(folder) / TRAIN_STATE_FILE, map_location="cpu", weights_only=True)
        if state.get("identity") != loop_config["identity"]:  # only a hand-copied folder gets here
            raise RuntimeError(
                f"the checkpoint in {folder} belongs to pretrain {state.get('identity')}, not "
                f"{loop_config['identity']}: refusing to resume another run"
            )
        model.load_state_dict(state["model"], strict=False)
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        start_epoch, global_step = state["epoch"] + 1, state["global_step"]
        torch.set_rng_state(state["rng"])
        pending_metrics = state.get("pending_metrics", [])
    ddp_model = ray.train.torch.prepare_model(model)
    device = next(model.parameters()).device
    tracker = Tracker(cfg.tracking, loop_config["run_id"]) if rank == 0 else None
    if tracker is not None:  # where the learner group actually runs (placement by the learner tag)
        tracker.set_tag(
            "rank0_node_id",
            context.get_node_id() if hasattr(context, "get_node_id") else ray.get_runtime_context().get_node_id(),
        )
    # Metrics reach MLflow only with the checkpoint that covers them (a no-op on ranks other than 0):
    # each epoch's metrics are added to the buffer, saved inside that epoch's checkpoint as
    # "pending_metrics", and flushed once ray.train.report has uploaded it. A resumed run first replays
    # its checkpoint's pending metrics; steps MLflow already holds are skipped (see MetricBuffer).
    metrics_buffer = MetricBuffer(tracker)
    metrics_buffer.replay(pending_metrics)

    def validate() -> dict[str, float]:
        model.eval()
        sums: dict[str, float] = {}
        with torch.no_grad():
            for k in range(0, len(val), cfg.batch_size):
                chunk = val[k : k + cfg.batch_size]
                batch = make_batch(model, tokenizer, chunk, list(range(k, k + len(chunk)))).to(device)
                output = model(batch, compute_language=True)
                losses = vla_loss(output, batch, language_weight=cfg.language_weight)
                metrics = open_loop_metrics(
                    output.speed.cpu().numpy(),
                    batch.speed_target.cpu().numpy(),
                    np.stack([s.vehicles_future for s in chunk]),
                    horizons,
                    dt,
                )
                metrics.update({f"loss_{name}": float(v) for name, v in losses.items()})
                for name, value in metrics.items():
                    sums[name] = sums.get(name, 0.0) + value * len(chunk)
        names = sorted(sums)
        totals = torch.tensor([sums[n] for n in names] + [float(len(val))], dtype=torch.float64)
        if dist.is_available() and dist.is_initialized():
            dist.all_reduce(totals)
        model.train()
        return {f"val_{n}": float(totals[i] / totals[-1].clamp_min(1.0)) for i, n in enumerate(names)}

    if start_epoch == 0:  # every rank joins validate's all-reduce; step 0 is the untrained model
        metrics_buffer.add(validate(), step=0)
    for epoch in range(start_epoch, cfg.epochs):
        order = rank_order(len(train), rank, world, cfg.seed, epoch)
        running: dict[str, float] = {}
        for k in range(0, len(order), cfg.batch_size):
            idx = order[k : k + cfg.batch_size]
            batch = make_batch(model, tokenizer, [train[i] for i in idx], idx).to(device)
            losses = vla_loss(ddp_model(batch, compute_language=True), batch, language_weight=cfg.language_weight)
            optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            torch.nn.utils.clip_grad_norm_(trainable, cfg.optim.grad_clip)
            optimizer.step()
            scheduler.step()
            global_step += 1
            for name, value in losses.items():
                running[name] = running.get(name, 0.0) + float(value.detach()) / steps_per_epoch
        metrics = {f"train_{n}": v for n, v in running.items()} | validate()
        metrics.update(epoch=epoch + 1, lr=float(scheduler.get_last_lr()[0]), global_step=global_step)
        metrics_buffer.add(metrics, step=epoch + 1)
        with tempfile.TemporaryDirectory() as folder:
            saved = None
            if tracker is not None:  # rank 0
                save_checkpoint(
                    Path(folder) / CHECKPOINT_FILE,
                    model,
                    tokenizer,
                    extra={
                        "epoch": epoch + 1,
                        "global_step": global_step,
                        "dataset_hash": loop_config["dataset_hash"],
                        "val_l2_3s": metrics.get("val_l2_3s", float("nan")),
                    },
                )
                torch.save(
                    {
                        "model": {n: p.detach().cpu() for n, p in model.state_dict().items()},
                        "optimizer": optimizer.state_dict(),
                        "scheduler": scheduler.state_dict(),
                        "epoch": epoch,
                        "global_step": global_step,
                        "rng": torch.get_rng_state(),
                        "identity": loop_config["identity"],
                        "pending_metrics": metrics_buffer.pending(),
                    },
                    Path(folder) / TRAIN_STATE_FILE,
                )
                saved = ray.train.Checkpoint.from_directory(folder)
            ray.train.report(metrics, checkpoint=saved)  # every rank reports (Ray Train V2)
        metrics_buffer.flush()  # the checkpoint covering these steps is uploaded: now MLflow gets them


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
        self.manifest = open_dataset(self.config.data_dir, self.config.num_workers)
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
        storage_path, storage_filesystem = self.stage.train_storage()  # ray_train/: the folder's, or the store's
        result = fit_learner_group(
            train_loop_per_worker,
            {
                "config": cfg,
                "run_id": self.tracker.run_id,
                "dataset_hash": self.manifest["config_hash"],
                "identity": self.identity,
            },
            num_workers=cfg.num_workers,
            use_gpu=cfg.use_gpu,
            cpus_per_worker=cfg.cpus_per_worker,
            learner_resource=cfg.cluster.learner_resource,
            run_name=self.stage.run_name,  # identity-derived: another config never resumes this run
            storage_path=storage_path,
            storage_filesystem=storage_filesystem,
            max_failures=cfg.max_failures,
            keep_checkpoints=cfg.keep_checkpoints,
        )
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
