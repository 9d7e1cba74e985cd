"""Stage ``prep``: the privileged expert drives training routes; samples become Parquet shards.

The expert is the env's own (``expert_action()``): highway-env's ``clear.envs.expert``, CARLA's route
expert ``clear.envs.route_expert`` (with ``env.backend=carla``: routes 0 .. ``num_routes`` - 1 of the
route file ``env.carla.route_files.<env.suite>``; not yet run against a CARLA server).

Each sample holds the camera image, speed, navigation, prompt, the future path / speed waypoint labels
and language targets (the expert's commentary, a templated VQA pair). Routes are driven in parallel by
Ray tasks placed with the simulator resource tag; each task writes its own shard atomically and returns
only the shard's manifest entry (references, not data). The split into train and validation is by
route. The manifest is written last, so an interrupted prep leaves no dataset that looks complete.

Expert episodes that fail (a collision, leaving the road, leaving the route) are not used as they are:
the samples whose label horizon reaches the failure are dropped (``clean_label_steps``), the earlier
ones are kept. Why frames and not whole episodes: a sample's targets are only the expert's next
``labels.horizon_s`` seconds / ``labels.horizon_m`` metres, so a sample whose horizon ends before the
failure is ordinary expert driving (most failures are a few seconds of one situation on a long route),
while a sample whose horizon reaches it would teach driving into the collision. Nothing after the first
failure is kept. How many episodes failed and how many samples were dropped is in the manifest
(``expert_episodes``) and the stage's summary line.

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
from typing import TYPE_CHECKING, ClassVar

import numpy as np
import pyarrow.parquet as pq
import ray

from clear.atomic import write_text_atomic
from clear.cluster import ClusterConfig, connect, shutdown
from clear.config import (
    ConfigError,
    config_hash,
    config_section,
    parse_stage_command,
    stage_main,
    to_dict,
    validate_section,
)
from clear.data.shards import (
    TOKENIZER_FILE,
    DatasetError,
    read_manifest,
    sha256_file,
    write_manifest,
    write_shard,
)
from clear.envs import DriveEnv, DriveEnvConfig, make_env, make_env_config, route_count
from clear.envs.controller import world_to_ego
from clear.envs.labels import LabelConfig, clean_label_steps, episode_labels
from clear.envs.language import commentary, random_vqa
from clear.runs.job_paths import check_stage_paths, resolve_runs_root
from clear.runs.shared_storage import check_shared_storage
from clear.runs.stages import StageOptions, StageResult, StageRun, add_force_flag, identity_config, stage_identity
from clear.runs.store import open_store, scrub
from clear.runs.tracking import Tracker, TrackingConfig, probe_tracking, resolve_tracking_uri

if TYPE_CHECKING:  # annotations only: importing it needs nothing of CARLA, but keep prep's imports light
    from clear.envs.carla.env import CarlaDriveEnv

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "prep.yaml"
OPEN_LOOP_HORIZONS_S = (1.0, 2.0, 3.0)  # L2 and collision are reported at these horizons
MAX_LOGGED_VEHICLES = 8
# Infractions that mean the expert's own driving failed: samples whose labels reach one are dropped.
# Blocked and timeout are not among them: a waiting or slow expert is real (stopped / slow) driving.
# A sample whose label horizon reaches one of these is dropped. The traffic rules (CARLA's red lights and
# stop signs, and pedestrians) count on the backends that have them; highway-env's episodes never do.
FAILURE_INFRACTIONS = (
    "collision_vehicle",
    "collision_layout",
    "route_deviation",
    "collision_pedestrian",
    "red_light",
    "stop_sign",
)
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
        if self.num_routes < 2:
            raise ConfigError("config key 'num_routes': need at least 2 routes (one per split)")
        if not 0.0 < self.val_fraction < 1.0:
            raise ConfigError("config key 'val_fraction': must be in (0, 1)")
        for key in ("max_steps_per_route", "sample_every", "routes_per_task"):
            if getattr(self, key) < 1:
                raise ConfigError(f"config key '{key}': must be >= 1")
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
        # Ray tasks do not run in the driver's working directory: shards must get absolute paths.
        check_stage_paths(self)  # in a Ray job, relative outputs would land in Ray's temporary copy
        self.runs_root = resolve_runs_root(self.runs_root)
        self.tracking.tracking_uri = resolve_tracking_uri(self.tracking.tracking_uri)
        self.tracking.artifact_root = str(Path(self.tracking.artifact_root).resolve())


def _num_val_routes(config: PrepConfig) -> int:
    return max(1, int(round(config.val_fraction * config.num_routes)))


def split_routes(config: PrepConfig) -> dict[str, list[int]]:
    """Route ids per split: a seeded permutation of the first ``num_routes`` training routes."""
    rng = np.random.default_rng(config.seed)
    ids = [int(i) for i in rng.permutation(config.num_routes)]
    n_val = _num_val_routes(config)
    return {"train": sorted(ids[n_val:]), "val": sorted(ids[:n_val])}


def _failures(env: DriveEnv | CarlaDriveEnv) -> int:
    return sum(env.metrics.infractions.get(name, 0) for name in FAILURE_INFRACTIONS)


def drive_route(env: DriveEnv | CarlaDriveEnv, route_id: int, config: PrepConfig) -> tuple[list[dict], dict]:
    """One expert episode on ``route_id``: (its clean samples with labels attached, the episode's record).

    The record says how the episode ended and how many samples were dropped because their label horizon
    reaches a failure of the expert (see the module docstring).
    """
    rng = np.random.default_rng([config.seed, route_id])
    obs, _ = env.reset(seed=config.seed * 100_003 + route_id, options={"route_id": route_id})
    pending = []  # (step index, observation, language) — labels need the future, so they come last
    tracks = VehicleTracks()
    termination, failed_at = "max_steps", None
    for step in range(config.max_steps_per_route):
        action = env.expert_action()
        tracks.record(env)
        if step % config.sample_every == 0:
            question, answer = random_vqa(env.privileged_state(), rng)
            pending.append((step, obs, commentary(env.expert_reason), question, answer))
        before = _failures(env)
        obs, _, terminated, truncated, info = env.step(action)
        if _failures(env) > before:  # counted per event, so this also holds if the episode goes on
            failed_at = step
            termination = info.get("episode_metrics", {}).get("termination", "failure")
            break
        if terminated or truncated:
            termination = info["episode_metrics"]["termination"]
            break
    tracks.record(env)
    trajectory, step_frames = env.trajectory, env.step_frames
    if failed_at is not None:  # labels end at the failure's frame; only horizons that end before it count
        trajectory = trajectory[: step_frames[failed_at + 1] + 1]
        step_frames = step_frames[: failed_at + 1]
        clean = clean_label_steps(trajectory, step_frames, config.labels)
        kept = [item for item in pending if clean[item[0]]]
    else:
        kept = pending
    record = {
        "route_id": route_id,
        "termination": termination,
        "failed": failed_at is not None,
        "steps": len(env.step_frames) - 1,
        "samples": len(kept),
        "samples_dropped": len(pending) - len(kept),
    }
    labels = episode_labels(trajectory, step_frames, config.labels)
    horizons = [int(round(h * env.config.policy_frequency)) for h in OPEN_LOOP_HORIZONS_S]
    rows = []
    for step, o, comment, question, answer in kept:
        path, speed = labels[step]
        pose = env.trajectory[env.step_frames[step]]
        others = tracks.future_positions(step, horizons, np.array(pose[1:3]), pose[3])
        rows.append(
            {
                "image": o["image"].tobytes(),
                "speed": float(o["speed"][0]),
                "target_points": o["target_points"].ravel().tolist(),
                "command": int(o["command"]),
                "speed_limit": float(o["speed_limit"][0]),
                "prompt": o["prompt"],
                "path": path.astype(np.float32).ravel().tolist(),
                "speed_waypoints": speed.astype(np.float32).ravel().tolist(),
                "vehicles_future": others.astype(np.float32).ravel().tolist(),
                "commentary": comment,
                "question": question,
                "answer": answer,
                "route_id": route_id,
                "step": step,
            }
        )
    return rows, record


class VehicleTracks:
    """World positions of the other vehicles at every policy step, for the open-loop collision metric."""

    def __init__(self, max_vehicles: int = MAX_LOGGED_VEHICLES, radius: float = 50.0):
        self.steps: list[dict[int, np.ndarray]] = []
        self.max_vehicles, self.radius = max_vehicles, radius

    def record(self, env) -> None:
        self.steps.append(env.other_vehicle_positions())

    def future_positions(self, step: int, horizons: list[int], position: np.ndarray, heading: float) -> np.ndarray:
        """(V, H, 2) ego-frame positions at step + h of the vehicles near the ego at ``step``."""
        now = self.steps[step]
        near = sorted(now, key=lambda i: np.linalg.norm(now[i] - position))
        near = [i for i in near if np.linalg.norm(now[i] - position) < self.radius][: self.max_vehicles]
        out = np.full((self.max_vehicles, len(horizons), 2), np.nan)
        for row, vid in enumerate(near):
            for col, h in enumerate(horizons):
                later = self.steps[step + h] if step + h < len(self.steps) else {}
                if vid in later:
                    out[row, col] = world_to_ego(later[vid], position, heading)
        return out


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
    """setup -> run -> cleanup, as every stage. The dataset's folder is its identity's stage folder."""

    def __init__(self, config: PrepConfig, options: StageOptions | None = None):
        self.config = config
        self.owns_ray = False
        # The manifest's config hash: what the data depends on (where it is written, how the work is
        # chunked and where it is tracked do not count), plus the version of what prep writes.
        self.hash = config_hash({**identity_config(config), "data_version": DATA_VERSION})
        options = options or StageOptions()
        if config.overwrite:
            options = StageOptions(force=True, parent_run_id=options.parent_run_id)
        self.tracker = Tracker(config.tracking)
        identity = stage_identity("prep", config, {"data_version": str(DATA_VERSION)})
        self.stage = StageRun(config.runs_root, "prep", identity, self.tracker, options)
        self.root = self.stage.folder
        self.cached: StageResult | None = None

    @property
    def result(self) -> StageResult | None:
        """The finished (or reused) stage: ``outputs["dataset"]`` is the dataset folder."""
        return self.stage.result

    def setup(self) -> None:
        """Lock the dataset's folder; reuse a verified dataset, else prepare to drive (Ray)."""
        probe_tracking(self.config.tracking)
        self.cached = self.stage.open(to_dict(self.config), tags={"config_hash": self.hash})
        if self.cached is None:
            self.owns_ray = connect(self.config.cluster)
            check_shared_storage({"runs_root": self.config.runs_root})  # shard tasks on other nodes write there

    def run(self) -> dict:
        if self.cached is not None:
            return read_manifest(self.root, self.hash)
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
                    drive_shard.options(resources=resources).remote(self.config, chunk, split, str(self.root / name))
                )
        shards = _gather_with_progress(refs)
        shards.sort(key=lambda e: e["file"])
        if self.stage.store is not None:  # shards driven on other nodes reach this one through the store
            for entry in shards:
                path = self.root / entry["file"]
                if not path.is_file():
                    self.stage.store.download(path)
                if sha256_file(path) != entry["sha256"]:
                    raise DatasetError(f"prep: shard {path} does not match the checksum its task reported")
        expert = expert_summary(shards)
        for split in splits:
            if not sum(e["rows"] for e in shards if e["split"] == split):
                raise DatasetError(
                    f"prep: the {split} split in {self.root} has no samples left after dropping "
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
        path = write_manifest(self.root, manifest)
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
        shard_files = [self.root / e["file"] for e in shards]
        files = [path, self.root / TOKENIZER_FILE, *shard_files]
        # Under a store runs_root each task uploaded its shard, checked above against the task's checksum
        # (without a store, complete() has nothing to upload and ignores ``published``).
        self.stage.complete({"dataset": self.root}, files, published=shard_files)
        return manifest

    def train_tokenizer(self, shards: list[dict]) -> dict:
        """The tiny preset's tokenizer, trained offline on this dataset's text (train split only)."""
        from clear.models.tokenizer import tokenizer_to_json, train_tokenizer

        columns = ["prompt", "commentary", "question", "answer"]
        texts: list[str] = []
        for entry in shards:
            if entry["split"] == "train":
                table = pq.read_table(self.root / entry["file"], columns=columns)
                for column in columns:
                    texts.extend(table.column(column).to_pylist())
        tokenizer = train_tokenizer(texts, vocab_size=self.config.tokenizer_vocab_size)
        path = write_text_atomic(self.root / TOKENIZER_FILE, tokenizer_to_json(tokenizer))
        return {"file": TOKENIZER_FILE, "sha256": sha256_file(path), "vocab_size": len(tokenizer)}

    def cleanup(self, status: str = "FAILED") -> None:
        """``status``: how the MLflow run ends if the stage did not complete (FAILED, KILLED)."""
        try:
            self.stage.close(status)
        finally:
            if self.owns_ray:
                shutdown()


def run_prep(config: PrepConfig, options: StageOptions | None = None) -> tuple[PrepRecipe, dict]:
    """The whole stage: (recipe, manifest); the MLflow run ends FINISHED, FAILED or KILLED whatever happens."""
    recipe = PrepRecipe(config, options)
    status = "FAILED"
    try:
        recipe.setup()
        manifest = recipe.run()
        status = "FINISHED"
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        recipe.cleanup(status)
    return recipe, manifest


def expert_summary(shards: list[dict]) -> dict:
    """How the expert's episodes ended and what their failures cost in samples (for the manifest)."""
    episodes = [record for entry in shards for record in entry["episodes"]]
    endings: dict[str, int] = {}
    for record in episodes:
        endings[record["termination"]] = endings.get(record["termination"], 0) + 1
    failed = [record for record in episodes if record["failed"]]
    return {
        "episodes": len(episodes),
        "failed_episodes": len(failed),
        "failed_route_ids": sorted(record["route_id"] for record in failed),
        "samples_dropped": sum(record["samples_dropped"] for record in episodes),
        "samples_kept_from_failed": sum(record["samples"] for record in failed),
        "terminations": dict(sorted(endings.items())),
        "rule": "samples whose label horizon reaches a failure ("
        + ", ".join(FAILURE_INFRACTIONS)
        + ") are dropped; nothing after the first failure is kept",
    }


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
    recipe, manifest = run_prep(config, StageOptions(force=args.force))
    expert = manifest["expert_episodes"]
    print(
        f"prep: {manifest['samples']} samples ({manifest['splits']['train']['samples']} train, "
        f"{manifest['splits']['val']['samples']} val) in {recipe.root}; {expert['failed_episodes']} of "
        f"{expert['episodes']} expert episodes failed, {expert['samples_dropped']} samples dropped "
        f"(label horizon reaching the failure)"
    )
    return manifest


if __name__ == "__main__":
    main()
