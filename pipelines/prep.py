"""Stage ``prep``: the privileged expert drives training routes; samples become Parquet shards.

Each sample holds the camera image, speed, navigation, prompt, the future path / speed waypoint labels
and language targets (the expert's commentary, a templated VQA pair). Routes are driven in parallel by
Ray tasks placed with the simulator resource tag; each task writes its own shard atomically and returns
only the shard's manifest entry (references, not data). The split into train and validation is by
route. The manifest is written last, so an interrupted prep leaves no dataset that looks complete.

    python pipelines/prep.py [--config pipelines/configs/prep.yaml] [key=value ...]
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import ray

from clear.atomic import write_text_atomic
from clear.config import ConfigError, config_hash, parse_stage_args, to_dict
from clear.data.shards import MANIFEST, TOKENIZER_FILE, read_manifest, sha256_file, write_manifest, write_shard
from clear.envs import DriveEnv, DriveEnvConfig, make_env_config
from clear.envs.controller import world_to_ego
from clear.envs.labels import LabelConfig, episode_labels
from clear.envs.language import commentary, random_vqa
from clear.platform import ClusterConfig, connect, shutdown

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "prep.yaml"
OPEN_LOOP_HORIZONS_S = (1.0, 2.0, 3.0)  # L2 and collision are reported at these horizons
MAX_LOGGED_VEHICLES = 8


@dataclass
class PrepConfig:
    """How much expert driving to record, and where."""

    output_dir: str = "runs/data"  # dataset folder (shards + manifest.json)
    num_routes: int = 16  # training-suite routes to drive (the dataset's size knob)
    val_fraction: float = 0.25  # share of routes held out for validation (split by route)
    max_steps_per_route: int = 300  # policy steps per route at most
    sample_every: int = 2  # keep every n-th policy step as a sample
    routes_per_task: int = 2  # routes driven (and one shard written) per Ray task
    seed: int = 0
    overwrite: bool = False  # replace a dataset made with a different config
    tokenizer_vocab_size: int = 512  # the tiny preset's BPE tokenizer, trained on the dataset's text
    env: DriveEnvConfig = field(default_factory=lambda: DriveEnvConfig(suite="train"))
    labels: LabelConfig = field(default_factory=LabelConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)

    def validate(self) -> None:
        if self.num_routes < 2:
            raise ConfigError("config key 'num_routes': need at least 2 routes (one per split)")
        if not 0.0 < self.val_fraction < 1.0:
            raise ConfigError("config key 'val_fraction': must be in (0, 1)")
        for key in ("max_steps_per_route", "sample_every", "routes_per_task"):
            if getattr(self, key) < 1:
                raise ConfigError(f"config key '{key}': must be >= 1")
        self.env = make_env_config(self.env)
        self.cluster.validate()
        # Ray tasks do not run in the driver's working directory: shards must get absolute paths.
        self.output_dir = str(Path(self.output_dir).resolve())


def split_routes(config: PrepConfig) -> dict[str, list[int]]:
    """Route ids per split: a seeded permutation of the first ``num_routes`` training routes."""
    rng = np.random.default_rng(config.seed)
    ids = [int(i) for i in rng.permutation(config.num_routes)]
    n_val = max(1, int(round(config.val_fraction * config.num_routes)))
    return {"train": sorted(ids[n_val:]), "val": sorted(ids[:n_val])}


def drive_route(env: DriveEnv, route_id: int, config: PrepConfig) -> list[dict]:
    """One expert episode on ``route_id``; returns its samples with labels attached."""
    rng = np.random.default_rng([config.seed, route_id])
    obs, _ = env.reset(seed=config.seed * 100_003 + route_id, options={"route_id": route_id})
    pending = []  # (step index, observation, language) — labels need the future, so they come last
    tracks = VehicleTracks()
    for step in range(config.max_steps_per_route):
        action = env.expert_action()
        tracks.record(env)
        if step % config.sample_every == 0:
            question, answer = random_vqa(env, rng)
            pending.append((step, obs, commentary(env.expert_reason), question, answer))
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    tracks.record(env)
    labels = episode_labels(env.trajectory, env.step_frames, config.labels)
    horizons = [int(round(h * env.config.policy_frequency)) for h in OPEN_LOOP_HORIZONS_S]
    rows = []
    for step, o, comment, question, answer in pending:
        path, speed = labels[step]
        pose = env.trajectory[env.step_frames[step]]
        others = tracks.future_positions(step, horizons, np.array(pose[1:3]), pose[3])
        rows.append({
            "image": o["image"].tobytes(), "speed": float(o["speed"][0]),
            "target_points": o["target_points"].ravel().tolist(), "command": int(o["command"]),
            "speed_limit": float(o["speed_limit"][0]), "prompt": o["prompt"],
            "path": path.astype(np.float32).ravel().tolist(),
            "speed_waypoints": speed.astype(np.float32).ravel().tolist(),
            "vehicles_future": others.astype(np.float32).ravel().tolist(),
            "commentary": comment, "question": question, "answer": answer,
            "route_id": route_id, "step": step,
        })
    return rows


class VehicleTracks:
    """World positions of the other vehicles at every policy step, for the open-loop collision metric."""

    def __init__(self, max_vehicles: int = MAX_LOGGED_VEHICLES, radius: float = 50.0):
        self.steps: list[dict[int, np.ndarray]] = []
        self.max_vehicles, self.radius = max_vehicles, radius
        self._next_id = 0

    def _id(self, vehicle) -> int:
        # Stable ids tagged on the vehicle: Python's id() is reused once traffic is recycled.
        if not hasattr(vehicle, "_clear_track_id"):
            vehicle._clear_track_id = self._next_id
            self._next_id += 1
        return vehicle._clear_track_id

    def record(self, env) -> None:
        self.steps.append({self._id(v): v.position.copy() for v in env.road.vehicles if v is not env.ego})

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
    env = DriveEnv(config.env)
    rows = [row for route_id in route_ids for row in drive_route(env, route_id, config)]
    entry = write_shard(rows, shard_path)
    entry["split"] = split
    entry["node_id"] = ray.get_runtime_context().get_node_id()  # provenance: which simulator node
    return entry


class PrepRecipe:
    """setup -> run -> cleanup, as every stage."""

    def __init__(self, config: PrepConfig):
        self.config = config
        self.root = Path(config.output_dir)
        self.owns_ray = False
        # What the data depends on; where it is written and how the work is chunked do not count.
        content = {k: v for k, v in to_dict(config).items()
                   if k not in ("output_dir", "overwrite", "cluster", "routes_per_task")}
        self.hash = config_hash(content)

    def cached(self) -> dict | None:
        """The existing dataset if it was made with this config; an error if with another one."""
        if not (self.root / MANIFEST).is_file():
            return None
        manifest = read_manifest(self.root)
        if manifest.get("config_hash") == self.hash:
            return manifest
        if not self.config.overwrite:
            raise ConfigError(f"config key 'output_dir': {self.root} holds a dataset made with another config "
                              f"({manifest.get('config_hash')}); choose a new output_dir or set overwrite=true")
        (self.root / MANIFEST).unlink()  # invalidate first: a crash mid-rewrite must not look complete
        return None

    def setup(self) -> None:
        self.owns_ray = connect(self.config.cluster)

    def run(self) -> dict:
        cached = self.cached()
        if cached is not None:
            print(f"prep: dataset at {self.root} already matches this config; reusing it", file=sys.stderr)
            return cached
        started = time.perf_counter()
        splits = split_routes(self.config)
        per_task = self.config.routes_per_task
        resources = {self.config.cluster.simulator_resource: 1}
        refs = []
        for split, ids in splits.items():
            for k in range(0, len(ids), per_task):
                chunk = ids[k:k + per_task]
                name = f"{split}-{chunk[0]:05d}-{chunk[-1]:05d}.parquet"
                refs.append(drive_shard.options(resources=resources).remote(
                    self.config, chunk, split, str(self.root / name)))
        shards = _gather_with_progress(refs)
        shards.sort(key=lambda e: e["file"])
        tokenizer = self.train_tokenizer(shards)
        manifest = {
            "tokenizer": tokenizer,
            "config_hash": self.hash,
            "created_unix": time.time(),
            "image_shape": [self.config.env.image_height, self.config.env.image_width, 3],
            "labels": to_dict(self.config.labels),
            "open_loop_horizons_s": list(OPEN_LOOP_HORIZONS_S),
            "splits": {s: {"route_ids": ids, "samples": sum(e["rows"] for e in shards if e["split"] == s)}
                       for s, ids in splits.items()},
            "shards": shards,
            "samples": sum(e["rows"] for e in shards),
            "prep_seconds": time.perf_counter() - started,
            "config": to_dict(self.config),
        }
        write_manifest(self.root, manifest)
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


def main(argv: list[str] | None = None) -> dict:
    recipe = PrepRecipe(parse_stage_args(PrepConfig, DEFAULT_CONFIG, __doc__.splitlines()[0], argv))
    recipe.setup()
    try:
        manifest = recipe.run()
    finally:
        recipe.cleanup()
    print(f"prep: {manifest['samples']} samples ({manifest['splits']['train']['samples']} train, "
          f"{manifest['splits']['val']['samples']} val) in {recipe.root}")
    return manifest


if __name__ == "__main__":
    main()
