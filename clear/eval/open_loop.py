"""Open-loop evaluation of a VLA on held-out expert logs (the paper's nuScenes table, on our val split).

The VLA runs its RL-time path (``DrivingVLA.plan``: frozen, language off), the path closed-loop acting
uses, batched over the samples; ``clear.envs.open_loop.open_loop_metrics`` scores its temporal (speed)
waypoints against the expert's: L2 at each horizon, and the collision rate of the predicted ego box
with the logged vehicles at that horizon. A finetuned policy is scored by the VLA inside it: the
residual acts on the closed-loop waypoint command, not on the VLA's predicted trajectory.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Any

import numpy as np

from clear.config import ConfigError, StageInputError, check
from clear.envs.open_loop import open_loop_metrics
from clear.runs.identity import hash_payload

# One held-out sample: (observation in the env's format, expert speed waypoints (N_w, 2),
# logged vehicles at the horizons (V, H, 2), NaN where absent).
OpenLoopSample = tuple[Mapping[str, Any], np.ndarray, np.ndarray]


@dataclass
class OpenLoopConfig:
    """Open-loop L2 / collision rate of each VLA on held-out expert logs (the prep dataset's val split)."""

    enabled: bool = True
    data_dir: str = "runs/prep/latest"  # the prep stage's dataset folder
    split: str = "val"  # held-out routes (prep splits by route)
    horizons: list[float] = field(default_factory=lambda: [1.0, 2.0, 3.0])  # [s]; the dataset logs 1/2/3 s
    batch_size: int = 32  # samples per VLA forward

    def validate(self) -> None:
        if not self.horizons or any(not h > 0 for h in self.horizons) or sorted(set(self.horizons)) != self.horizons:
            raise ConfigError(f"config key 'horizons': needs increasing positive seconds, got {self.horizons}")
        check(self, "batch_size", ge=1)
        if not self.split.strip():
            raise ConfigError(
                f"config key 'split': must name a dataset split (prep writes train and val), got {self.split!r}"
            )
        self.data_dir = str(Path(self.data_dir).resolve())


def check_open_loop_dataset(cfg: OpenLoopConfig, vlas: Mapping[str, tuple[str, Mapping[str, Any]]]) -> dict[str, Any]:
    """The dataset's manifest once it can score every VLA (``vlas``: label -> (source, its checkpoint
    payload)): its shards verify, it has the split and the horizons, and it labels the waypoints each VLA
    predicts at the VLA's image size. One ``StageInputError`` / ``ConfigError`` naming the key otherwise."""
    from clear.data.shards import DatasetError, read_manifest, verify_shards
    from clear.models.vla_config import VLAConfig

    try:
        manifest = read_manifest(cfg.data_dir)
        verify_shards(cfg.data_dir, manifest)
    except DatasetError as error:
        raise StageInputError(
            f"open_loop.data_dir: {error}; point it at the prep stage's output or set open_loop.enabled=false"
        ) from None
    if cfg.split not in manifest.get("splits", {}):
        raise ConfigError(
            f"config key 'open_loop.split': the dataset {cfg.data_dir} has no split {cfg.split!r} "
            f"(has {sorted(manifest.get('splits', {}))})"
        )
    if not manifest["splits"][cfg.split].get("samples"):
        raise StageInputError(f"open_loop.data_dir: the {cfg.split} split of {cfg.data_dir} has no samples")
    logged = [float(h) for h in manifest.get("open_loop_horizons_s", [])]
    missing = [h for h in cfg.horizons if h not in logged]
    if missing:
        raise ConfigError(
            f"config key 'open_loop.horizons': the dataset logs the other vehicles at {logged} s only, not at {missing}"
        )
    for label, (source, vla) in vlas.items():
        try:
            config = VLAConfig.from_dict(vla["config"])
            config.check_labels(manifest["labels"], cfg.data_dir)
        except ConfigError as error:
            raise StageInputError(
                f"policies.{label}: the VLA in {source} does not predict the waypoints the dataset "
                f"{cfg.data_dir} labels ({error}); evaluate open loop on a dataset prepped with its labels"
            ) from None
        if [config.image_height, config.image_width] != list(manifest["image_shape"][:2]):
            raise StageInputError(
                f"policies.{label}: the VLA in {source} expects {config.image_height}x{config.image_width} "
                f"images, the dataset {cfg.data_dir} has {manifest['image_shape'][:2]}"
            )
    return manifest


def split_content_hash(manifest: Mapping[str, Any], split: str) -> str:
    """What open-loop evaluation reads of the dataset, as one hash: its config hash and ``split``'s shards."""
    shards = sorted((e["file"], e["rows"], e["sha256"]) for e in manifest["shards"] if e["split"] == split)
    return hash_payload({"config_hash": manifest["config_hash"], "shards": shards})


def dataset_open_loop(vla: Any, tokenizer: Any, cfg: OpenLoopConfig, manifest: dict[str, Any]) -> dict[str, float]:
    """``vla_open_loop`` on the ``cfg.split`` samples of the dataset ``manifest`` describes (already verified),
    against the logged vehicles at ``cfg.horizons``."""
    from clear.data.shards import iter_samples
    from clear.il.batches import sample_observation

    logged = [float(h) for h in manifest["open_loop_horizons_s"]]
    columns = [logged.index(h) for h in cfg.horizons]
    samples = (  # streamed; the shards were verified before any work
        (sample_observation(s), s.speed_waypoints, s.vehicles_future[:, columns])
        for s in iter_samples(cfg.data_dir, cfg.split, manifest, verify=False)
    )
    return vla_open_loop(vla, tokenizer, samples, cfg.horizons, cfg.batch_size)


def vla_open_loop(
    vla: Any,
    tokenizer: Any,
    samples: Iterable[OpenLoopSample],
    horizons_s: Sequence[float],
    batch_size: int = 32,
) -> dict[str, float]:
    """L2 / collision metrics of ``vla`` over all ``samples`` (one metric over every sample, not a mean
    of batch means), plus ``samples``. The samples are streamed: only the waypoints are kept, never the
    images, so a large split fits in memory."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    predicted, targets, vehicles = [], [], []
    iterator = iter(samples)
    while batch := list(islice(iterator, batch_size)):
        output = vla.plan([observation for observation, _, _ in batch], tokenizer)
        predicted.append(output.speed.float().cpu().numpy())
        targets.append(np.stack([np.asarray(target, dtype=np.float32) for _, target, _ in batch]))
        vehicles.append(np.stack([np.asarray(others, dtype=np.float32) for _, _, others in batch]))
    if not predicted:
        raise ValueError("open-loop evaluation needs at least one sample")
    metrics = open_loop_metrics(
        np.concatenate(predicted),
        np.concatenate(targets),
        np.concatenate(vehicles),
        list(horizons_s),
        float(vla.config.speed_waypoint_dt),
    )
    metrics["samples"] = float(sum(len(p) for p in predicted))
    return metrics
