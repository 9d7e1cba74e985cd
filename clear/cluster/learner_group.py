"""The learner group every training stage uses: a Ray Train ``TorchTrainer`` placed by the learner tag.

Why one place: pretrain and finetune place their workers, store their runs and export their final
checkpoint the same way. A re-run with the same ``run_name`` under the same storage resumes from the
latest checkpoint, and ``max_failures`` learner failures restart the group from it.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from clear.atomic import atomic_output
from clear.config import ConfigError


def check_retention(keep_checkpoints: int | None) -> None:
    """``keep_checkpoints`` must leave the latest checkpoint, which a resumed or restarted run needs."""
    if keep_checkpoints is not None and keep_checkpoints < 1:
        raise ConfigError(
            f"config key 'keep_checkpoints': must be >= 1 (the latest resumes the run) or null (keep all), "
            f"got {keep_checkpoints}"
        )


def learner_resources(cpus_per_worker: float, learner_resource: str) -> dict[str, float]:
    """Each Ray Train worker's ``resources_per_worker`` (``use_gpu`` adds 1 GPU to it); also what
    ``clear.cluster.resource_fit`` packs onto a cluster's nodes, so the two cannot drift apart."""
    return {"CPU": cpus_per_worker, learner_resource: 1}


@dataclass(frozen=True)
class LearnerGroup:
    """How a training stage's Ray Train worker group is sized, placed and kept alive."""

    num_workers: int
    use_gpu: bool
    cpus_per_worker: float
    learner_resource: str  # each worker needs one unit of this resource tag
    max_failures: int  # learner failures the group restarts from its latest checkpoint
    # How many of the latest checkpoints stay on storage (None: all). A resumed or restarted run needs only
    # the latest; at paper scale every checkpoint embeds the 1B VLA.
    keep_checkpoints: int | None = None
    train_log_level: str = "WARNING"  # Ray Train's console logs (clear.cluster.ClusterConfig.train_log_level)


class TrainStorage(Protocol):
    """Where a stage's Ray Train run lives (``clear.runs.stages.StageRun`` is one)."""

    run_name: str  # identity-derived: another config never resumes this run

    def train_storage(self) -> tuple[str, Any]: ...  # (path, pyarrow.fs filesystem or None: local)


def fit_learner_group(
    train_loop: Callable[[dict], None], loop_config: dict, group: LearnerGroup, stage: TrainStorage
) -> Any:
    """Run ``train_loop`` on ``group.num_workers`` workers, each needing {CPU, learner tag: 1}; the Ray Train
    result. Checkpoints go to the stage's storage (its folder's ``ray_train/``, or the object store's)."""
    from ray.train import CheckpointConfig, FailureConfig, LoggingConfig, RunConfig, ScalingConfig
    from ray.train.torch import TorchTrainer

    storage_path, storage_filesystem = stage.train_storage()
    trainer = TorchTrainer(
        _at_log_level(train_loop, group.train_log_level),
        train_loop_config=loop_config,
        scaling_config=ScalingConfig(
            num_workers=group.num_workers,
            use_gpu=group.use_gpu,
            resources_per_worker=learner_resources(group.cpus_per_worker, group.learner_resource),
        ),
        run_config=RunConfig(
            name=stage.run_name,
            storage_path=str(storage_path),
            storage_filesystem=storage_filesystem,
            failure_config=FailureConfig(max_failures=group.max_failures),
            checkpoint_config=CheckpointConfig(num_to_keep=group.keep_checkpoints),
            # Ray Train v2's RunConfig (the one ray.train hands out at run time) takes it; the stubs are v1's.
            logging_config=LoggingConfig(log_level=group.train_log_level),  # type: ignore[call-arg]
        ),
    )
    return trainer.fit()


def _at_log_level(train_loop: Callable[[dict], None], level: str) -> Callable[[dict], None]:
    """``train_loop`` with Ray Train's per-report log line at ``level`` on its worker. RunConfig's
    LoggingConfig filters the ``ray.train`` loggers, but Ray 2.60 logs "Reporting training result N:
    TrainingReport(...)" through a logger named after its source file, which that filter does not match."""

    def loop(config: dict) -> None:
        import logging

        try:
            from ray.train.v2._internal.execution import context
        except ImportError:  # another Ray layout: its report lines stay (ray is pinned to 2.60)
            pass
        else:
            logging.getLogger(context.__file__).setLevel(getattr(logging, level))
        train_loop(config)

    return loop


def resume_state(filename: str, identity: str, stage: str) -> dict | None:
    """The training state ``filename`` in the group's latest Ray Train checkpoint (a restarted worker group
    or a resumed run), or None at the start; refuses a checkpoint of another run (``identity``)."""
    import ray.train
    import torch

    checkpoint = ray.train.get_checkpoint()
    if checkpoint is None:
        return None
    with checkpoint.as_directory() as folder:
        state = torch.load(Path(folder) / filename, map_location="cpu", weights_only=True)
    if state.get("identity") != identity:  # only a hand-copied folder gets here
        raise RuntimeError(
            f"the checkpoint in {folder} belongs to {stage} {state.get('identity')}, not "
            f"{identity}: refusing to resume another run"
        )
    return state


def export_checkpoint_file(result: Any, filename: str, output_dir: Path, stage: str) -> Path:
    """Copy ``filename`` out of the run's final Ray Train checkpoint into ``output_dir``, atomically."""
    if result.checkpoint is None:
        raise RuntimeError(f"{stage} finished without a checkpoint")
    final = Path(output_dir) / filename
    with result.checkpoint.as_directory() as folder, atomic_output(final) as tmp:
        shutil.copyfile(Path(folder) / filename, tmp)
    return final
