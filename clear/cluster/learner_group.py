"""The learner group every training stage uses: a Ray Train ``TorchTrainer`` placed by the learner tag.

Why one place: pretrain and finetune place their workers, store their runs and export their final
checkpoint the same way. A re-run with the same ``run_name`` under the same storage resumes from the
latest checkpoint, and ``max_failures`` learner failures restart the group from it.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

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


def fit_learner_group(
    train_loop: Callable[[dict], None],
    loop_config: dict,
    *,
    num_workers: int,
    use_gpu: bool,
    cpus_per_worker: float,
    learner_resource: str,
    run_name: str,
    storage_path: str | Path,
    max_failures: int,
    storage_filesystem: Any = None,
    keep_checkpoints: int | None = None,
) -> Any:
    """Run ``train_loop`` on ``num_workers`` workers, each needing {CPU, learner tag: 1}; the Ray Train result.

    ``storage_path`` / ``storage_filesystem``: where Ray Train keeps checkpoints (a pyarrow.fs filesystem for
    an object store, ``StageRun.train_storage``; None: the local file system).
    ``keep_checkpoints``: how many of the latest checkpoints stay on storage (None: all). A resumed or
    restarted run needs only the latest; at paper scale every checkpoint embeds the 1B VLA."""
    from ray.train import CheckpointConfig, FailureConfig, RunConfig, ScalingConfig
    from ray.train.torch import TorchTrainer

    trainer = TorchTrainer(
        train_loop,
        train_loop_config=loop_config,
        scaling_config=ScalingConfig(
            num_workers=num_workers,
            use_gpu=use_gpu,
            resources_per_worker=learner_resources(cpus_per_worker, learner_resource),
        ),
        run_config=RunConfig(
            name=run_name,
            storage_path=str(storage_path),
            storage_filesystem=storage_filesystem,
            failure_config=FailureConfig(max_failures=max_failures),
            checkpoint_config=CheckpointConfig(num_to_keep=keep_checkpoints),
        ),
    )
    return trainer.fit()


def export_checkpoint_file(result: Any, filename: str, output_dir: Path, stage: str) -> Path:
    """Copy ``filename`` out of the run's final Ray Train checkpoint into ``output_dir``, atomically."""
    if result.checkpoint is None:
        raise RuntimeError(f"{stage} finished without a checkpoint")
    final = Path(output_dir) / filename
    with result.checkpoint.as_directory() as folder, atomic_output(final) as tmp:
        shutil.copyfile(Path(folder) / filename, tmp)
    return final
