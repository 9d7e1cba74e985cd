"""Stage ``prep``: the privileged expert drives training routes; samples become Parquet shards.

The expert is the env's own (``expert_action()``): highway-env's ``clear.envs.expert``, CARLA's route
expert ``clear.envs.route_expert`` (with ``env.backend=carla``: routes 0 .. ``num_routes`` - 1 of the
route file ``env.carla.route_files.<env.suite>``; not yet run against a CARLA server).

Each sample holds the camera image, speed, navigation, prompt, the future path / speed waypoint labels
and language targets (the expert's commentary, a templated VQA pair). Routes are driven in parallel by
Ray tasks placed with the simulator resource tag; each task writes its own shard atomically and returns
only the shard's manifest entry (references, not data). The split into train and validation is by
route. The manifest is written last, so an interrupted prep leaves no dataset that looks complete.

The samples of a failed expert episode whose label horizon reaches the failure are dropped
(``clear.envs.expert_driving``, which records one episode); how many episodes failed and how many samples
were dropped is in the manifest (``expert_episodes``) and the stage's summary line.

The dataset goes to ``runs/prep/<identity>/`` (``runs/prep/latest`` points at the last one made or
reused); a rerun of the same config reuses it once every file matches its checksum, and rebuilds it
(removing what the old one left) otherwise or with ``--force`` / ``overwrite=true``.

    python pipelines/prep.py [--config pipelines/configs/prep.yaml] [--force] [key=value ...]
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
import pyarrow.parquet as pq
import ray

from clear.atomic import write_text_atomic
from clear.cluster import ClusterConfig, connect, shutdown
from clear.config import (
    ConfigError,
    check,
    config_hash,
    config_section,
    parse_stage_command,
    stage_main,
    to_dict,
    validate_section,
)
from clear.data.mlflow_dataset import prep_dataset
from clear.data.shards import (
    TOKENIZER_FILE,
    DatasetError,
    read_manifest,
    sha256_file,
    write_manifest,
    write_shard,
)
from clear.envs import DriveEnvConfig, make_env, make_env_config, route_count
from clear.envs.expert_driving import OPEN_LOOP_HORIZONS_S, drive_route, expert_summary
from clear.envs.labels import LabelConfig
from clear.runs.identity import identity_config, stage_identity
from clear.runs.job_paths import resolve_stage_paths
from clear.runs.recipe import StageOutputs, add_force_flag, run_stage
from clear.runs.shared_storage import check_shared_storage
from clear.runs.stages import StageOptions, StageRun
from clear.runs.store import open_store, scrub
from clear.runs.tracking import Tracker, TrackingConfig, probe_tracking

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "prep.yaml"
# Part of the dataset's identity: bump it when what prep writes for the same config changes, so an
# older dataset is not reused as if current (2: stopped-ego labels, failed expert frames dropped).
DATA_VERSION = 2


@dataclass
class PrepConfig:
    """How much expert driving to record, and where."""

    runs_root: str = "runs"  # the dataset goes to <runs_root>/prep/<identity>/ (clear/runs/stages.py)
    num_routes: int = 16  # training-suite routes to drive (the dataset's size knob)
    val_fraction: float = 0.25  # share of routes held out for validation (split by route)
    max_steps_per_route: int = 300  # policy steps per route at most
    sample_every: int = 2  # keep every n-th policy step as a sample
    routes_per_task: int = 2  # routes driven (and one shard written) per Ray task
    # The resource tag each shard task asks 1 of; null: cluster.simulator_resource. Inside full.py the
    # cluster section is shared with finetune, whose paper value (accelerator_type:V100) Ray advertises once
    # per node: prep sets its own tag (sim, 8 per simulator node) so its tasks are not 1 per node.
    task_resource: str | None = None
    seed: int = 0
    overwrite: bool = False  # rebuild even if a verified dataset of this config exists (removes the old files)
    tokenizer_vocab_size: int = 512  # the tiny preset's BPE tokenizer, trained on the dataset's text
    env: DriveEnvConfig = field(default_factory=lambda: DriveEnvConfig(suite="train"))
    labels: LabelConfig = field(default_factory=LabelConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    # Not part of the dataset's identity: how the driving is chunked into Ray tasks does not change it.
    IDENTITY_EXCLUDE: ClassVar[tuple[str, ...]] = ("overwrite", "routes_per_task", "task_resource")

    @property
    def shard_resource(self) -> str:
        """The tag each shard task asks 1 of (``task_resource``, else the cluster's simulator tag)."""
        return self.task_resource or self.cluster.simulator_resource

    def validate(self) -> None:
        check(self, "num_routes", ge=2)  # one per split
        check(self, "val_fraction", gt=0, lt=1)
        check(self, "max_steps_per_route", "sample_every", "routes_per_task", ge=1)
        with config_section("env"):
            self.env = make_env_config(self.env)
        if self.env.backend != "highway":  # a route file holds a fixed number of routes
            available = route_count(self.env, self.env.suite)
            if self.num_routes > available:
                raise ConfigError(
                    f"config key 'num_routes': {self.num_routes} routes asked, env.carla.route_files."
                    f"{self.env.suite} has {available}"
                )
        validate_section("labels", self.labels)
        n_val = _num_val_routes(self)
        if n_val >= self.num_routes:
            raise ConfigError(
                f"config key 'val_fraction': {self.val_fraction} of {self.num_routes} routes leaves no training route"
            )
        # The tokenizer is trained after every route was driven: check its size now, not then.
        from clear.models.tokenizer import min_vocab_size

        if self.tokenizer_vocab_size < min_vocab_size():
            raise ConfigError(
                f"config key 'tokenizer_vocab_size': {self.tokenizer_vocab_size} is below the byte "
                f"alphabet plus the special tokens ({min_vocab_size()})"
            )
        validate_section("cluster", self.cluster)
        validate_section("tracking", self.tracking)
        resolve_stage_paths(self)


def _num_val_routes(config: PrepConfig) -> int:
    return max(1, int(round(config.val_fraction * config.num_routes)))


def split_routes(config: PrepConfig) -> dict[str, list[int]]:
    """Route ids per split: a seeded permutation of the first ``num_routes`` training routes."""
    rng = np.random.default_rng(config.seed)
    ids = [int(i) for i in rng.permutation(config.num_routes)]
    n_val = _num_val_routes(config)
    return {"train": sorted(ids[n_val:]), "val": sorted(ids[:n_val])}


@ray.remote
def drive_shard(config: PrepConfig, route_ids: list[int], split: str, shard_path: str) -> dict:
    """A Ray task on a simulator node: drive routes, write one shard, return its manifest entry."""
    env = make_env(config.env)  # CARLA: claims a free server of this node (env.carla.servers_per_host)
    rows, episodes = [], []
    try:
        for route_id in route_ids:
            route_rows, record = drive_route(env, route_id, config)
            rows.extend(route_rows)
            episodes.append(record)
    finally:
        env.close()
    entry = write_shard(rows, shard_path)
    store = open_store(config.runs_root)
    if store is not None:  # an object-store runs_root: the driver may be on another node
        store.upload(shard_path)
    entry["route_ids"] = sorted(route_ids)  # also the routes whose samples were all dropped
    entry["split"] = split
    entry["episodes"] = episodes
    entry["node_id"] = ray.get_runtime_context().get_node_id()  # provenance: which simulator node
    return entry


class PrepRecipe:
    """validate -> setup -> run -> outputs -> cleanup, as ``clear.runs.recipe.run_stage`` drives it. The
    dataset's folder is its identity's stage folder."""

    name = "prep"

    def __init__(self, config: PrepConfig, options: StageOptions | None = None):
        self.config = config
        self.owns_ray = False
        # The manifest's config hash: what the data depends on (where it is written, how the work is
        # chunked and where it is tracked do not count), plus the version of what prep writes.
        self.hash = config_hash({**identity_config(config), "data_version": DATA_VERSION})
        options = options or StageOptions()
        if config.overwrite:
            options = StageOptions(force=True, parent_run_id=options.parent_run_id)
        self.options = options
        self.tracker = Tracker(config.tracking)
        self.identity = stage_identity("prep", config, {"data_version": str(DATA_VERSION)})
        self.stage: StageRun | None = None
        self.made: StageOutputs | None = None

    def validate(self) -> str:
        probe_tracking(self.config.tracking)
        return self.identity

    def label(self) -> str:
        """The MLflow run's name: what the run is."""
        return f"prep {self.config.num_routes} routes"

    def tags(self) -> dict[str, str]:
        return {"config_hash": self.hash}

    def setup(self) -> None:
        """Prepare to drive (Ray); the folder is locked and no verified dataset of this identity exists."""
        self.owns_ray = connect(self.config.cluster)
        check_shared_storage({"runs_root": self.config.runs_root})  # shard tasks on other nodes write there

    def run(self) -> None:
        assert self.stage is not None
        root = self.stage.folder
        # Rebuilding removes what an earlier attempt left: its shards are not vouched for by any
        # manifest, and shard names depend on routes_per_task, so stale ones would not be overwritten.
        self.stage.clear()
        started = time.perf_counter()
        splits = split_routes(self.config)
        per_task = self.config.routes_per_task
        resources = {self.config.shard_resource: 1}
        refs = []
        for split, ids in splits.items():
            for k in range(0, len(ids), per_task):
                chunk = ids[k : k + per_task]
                name = f"{split}-{chunk[0]:05d}-{chunk[-1]:05d}.parquet"
                refs.append(
                    drive_shard.options(resources=resources).remote(self.config, chunk, split, str(root / name))
                )
        shards = _gather_with_progress(refs)
        shards.sort(key=lambda e: e["file"])
        if self.stage.store is not None:  # shards driven on other nodes reach this one through the store
            for entry in shards:
                path = root / entry["file"]
                if not path.is_file():
                    self.stage.store.download(path)
                if sha256_file(path) != entry["sha256"]:
                    raise DatasetError(f"prep: shard {path} does not match the checksum its task reported")
        expert = expert_summary(shards)
        for split in splits:
            if not sum(e["rows"] for e in shards if e["split"] == split):
                raise DatasetError(
                    f"prep: the {split} split in {root} has no samples left after dropping "
                    f"the frames of failed expert episodes ({expert['failed_episodes']} of "
                    f"{expert['episodes']} failed, {expert['samples_dropped']} samples dropped); "
                    "drive more routes (num_routes) or longer ones (max_steps_per_route)"
                )
        tokenizer = self.train_tokenizer(shards)
        manifest = {
            "tokenizer": tokenizer,
            "config_hash": self.hash,
            "identity": self.stage.identity,
            "created_unix": time.time(),
            "image_shape": [self.config.env.image_height, self.config.env.image_width, 3],
            "labels": to_dict(self.config.labels),
            "open_loop_horizons_s": list(OPEN_LOOP_HORIZONS_S),
            "splits": {
                s: {"route_ids": ids, "samples": sum(e["rows"] for e in shards if e["split"] == s)}
                for s, ids in splits.items()
            },
            "shards": shards,
            "samples": sum(e["rows"] for e in shards),
            "expert_episodes": expert,
            "prep_seconds": time.perf_counter() - started,
            "config": scrub(to_dict(self.config)),
        }
        path = write_manifest(root, manifest)
        self.tracker.log_metrics(
            {
                "samples": manifest["samples"],
                "train_samples": manifest["splits"]["train"]["samples"],
                "val_samples": manifest["splits"]["val"]["samples"],
                "expert_failed_episodes": expert["failed_episodes"],
                "samples_dropped": expert["samples_dropped"],
                "prep_seconds": manifest["prep_seconds"],
            },
            step=0,
        )
        self.tracker.log_artifact(path)
        location = self.stage.store.remote(root) if self.stage.store is not None else root
        self.tracker.log_dataset(prep_dataset(manifest, location), context="output")
        shard_files = [root / e["file"] for e in shards]
        # Under a store runs_root each task uploaded its shard, checked above against the task's checksum
        # (without a store, complete() has nothing to upload and ignores ``published``).
        self.made = StageOutputs({"dataset": root}, [path, root / TOKENIZER_FILE, *shard_files], shard_files)

    def outputs(self) -> StageOutputs:
        assert self.made is not None
        return self.made

    def train_tokenizer(self, shards: list[dict]) -> dict:
        """The tiny preset's tokenizer, trained offline on this dataset's text (train split only)."""
        from clear.models.tokenizer import tokenizer_to_json, train_tokenizer

        assert self.stage is not None
        root = self.stage.folder
        columns = ["prompt", "commentary", "question", "answer"]
        texts: list[str] = []
        for entry in shards:
            if entry["split"] == "train":
                table = pq.read_table(root / entry["file"], columns=columns)
                for column in columns:
                    texts.extend(table.column(column).to_pylist())
        tokenizer = train_tokenizer(texts, vocab_size=self.config.tokenizer_vocab_size)
        path = write_text_atomic(root / TOKENIZER_FILE, tokenizer_to_json(tokenizer))
        return {"file": TOKENIZER_FILE, "sha256": sha256_file(path), "vocab_size": len(tokenizer)}

    def cleanup(self) -> None:
        if self.owns_ray:
            shutdown()


def _gather_with_progress(refs: list) -> list[dict]:
    from tqdm import tqdm

    results, pending = [], list(refs)
    with tqdm(total=len(refs), desc="prep shards", unit="shard", file=sys.stderr) as bar:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            results.extend(ray.get(done))
            bar.update(len(done))
    return results


@stage_main
def main(argv: list[str] | None = None) -> dict:
    config, args = parse_stage_command(PrepConfig, DEFAULT_CONFIG, __doc__.splitlines()[0], argv, add_force_flag)
    recipe = PrepRecipe(config, StageOptions(force=args.force))
    result = run_stage(recipe)
    manifest = read_manifest(result.folder, recipe.hash)
    expert = manifest["expert_episodes"]
    print(
        f"prep: {manifest['samples']} samples ({manifest['splits']['train']['samples']} train, "
        f"{manifest['splits']['val']['samples']} val) in {result.folder}; {expert['failed_episodes']} of "
        f"{expert['episodes']} expert episodes failed, {expert['samples_dropped']} samples dropped "
        f"(label horizon reaching the failure)"
    )
    return manifest


if __name__ == "__main__":
    main()
