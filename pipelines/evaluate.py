"""Stage ``evaluate``: IL vs CLEAR vs expert on the held-out suites, open-loop L2, plots and a video.

Closed loop (the paper's Tables 1 and 2): every policy in ``policies`` (label -> "expert", a pretrain
``vla.pt`` = the IL row, or a finetuned ``.pt``) drives every route of each held-out suite
(``longest6``, ``bench2drive``; ``route_limit`` routes spread over each if set) with ``seeds`` evaluation seeds,
under the leaderboard protocol (CARLA LB2.0 rules, ``clear.envs.protocol``), acting deterministically (the
Beta mean). The episode runner drives the jobs on a simulator pool (``simulators.backend``: "ray", the
sim-tagged actors, or "local", in this process); one pool per (policy, suite), since a pool's envs drive
one suite in one action space. A job's reset seed is ``derive_seed(seed, seed_index, route_id)``, so every
policy meets the same traffic on the same route and seed, which the paired comparison relies on.

Aggregation is ``clear.eval.aggregate`` (routes are the unit: each route's seed mean): DS with its 95 %
percentile-bootstrap CI over routes, SR, RC, efficiency, comfort, infractions per km, Bench2Drive's
multi-ability success; and every policy minus the ``baseline`` row (IL) with the paired bootstrap CI over
routes. Open loop (Table 3's layout): L2 at 1/2/3 s and the collision rate of each VLA's speed waypoints
on the prep dataset's held-out ``val`` split. Figures: DS bars with CIs per suite, the finetune run's
learning curve read back from MLflow (``finetune_run_id``), and one video per ``video.routes`` entry with
the VLA plan and the residual-corrected waypoints (``clear.eval.qualitative``, driven through the same
runner on an in-process pool of one env).

Everything lands atomically under ``<runs_root>/evaluate/<identity>/`` (``clear.runs.stages``: a
rerun of the same policies and settings reuses it) and in the stage's MLflow run; the closed-loop Markdown
table is printed at the end.

    python pipelines/evaluate.py [--config pipelines/configs/evaluate.yaml] [key=value ...]
"""

from __future__ import annotations

import json
import logging
import math
import re
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar

from clear.atomic import write_json_atomic, write_text_atomic
from clear.cluster import ClusterConfig, connect, shutdown
from clear.config import (
    ConfigError,
    StageInputError,
    config_hash,
    config_section,
    parse_stage_command,
    stage_main,
    to_dict,
    validate_section,
)
from clear.envs import DriveEnvFactory, route_count
from clear.envs.drive_env import DriveEnvConfig
from clear.envs.routes import suite_size
from clear.eval.aggregate import bootstrap_ci, paired_difference, route_means, summarize
from clear.eval.policies import EXPERT, MODES, LoadedPolicy, check_source, load_acting_policy
from clear.eval.qualitative import (
    PlanCarryingPolicy,
    PlanOverlayEnvFactory,
    compose_video,
    episode_file,
    read_panel,
    subsample,
)
from clear.eval.tables import (
    DIFFERENCE_METRICS,
    Difference,
    closed_loop_markdown,
    closed_loop_rows,
    difference_rows,
    differences_markdown,
    open_loop_markdown,
    open_loop_rows,
    write_csv_rows,
)
from clear.models.acting import FrozenVLAPolicy
from clear.rollout import SimPoolConfig, build_pool, derive_seed
from clear.rollout.episode_result import EpisodeResult, write_csv
from clear.rollout.episode_runner import EpisodeJob, EpisodeRunner
from clear.rollout.stepper import CollectionConfig
from clear.runs.job_paths import check_stage_paths, resolve_runs_root
from clear.runs.shared_storage import check_shared_storage
from clear.runs.stages import (
    StageOptions,
    StageResult,
    StageRun,
    add_force_flag,
    hash_payload,
    identity_config,
    stage_identity,
)
from clear.runs.store import ensure_local
from clear.runs.tracking import Tracker, TrackingConfig, probe_tracking, resolve_tracking_uri

log = logging.getLogger("clear.evaluate")

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "evaluate.yaml"
HELD_OUT_SUITES = ("longest6", "bench2drive")  # the train suite is what finetune drove: never evaluated on
PROTOCOL = "leaderboard"
LABEL_PATTERN = re.compile(r"^[A-Za-z0-9_.-]+$")  # labels name MLflow metrics and files
VIDEO_FORMATS = ("gif", "mp4")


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
        if self.batch_size < 1:
            raise ConfigError(f"config key 'batch_size': must be >= 1, got {self.batch_size}")
        if not self.split.strip():
            raise ConfigError("config key 'split': must name a dataset split (prep writes train and val)")
        self.data_dir = str(Path(self.data_dir).resolve())


@dataclass
class VideoRoute:
    """One route to record: ``suite`` and ``route_id``."""

    suite: str = "longest6"
    route_id: int = 0


@dataclass
class VideoConfig:
    """The qualitative figure: per route, the policies' episodes stacked, plan and command drawn."""

    routes: list[VideoRoute] = field(default_factory=lambda: [VideoRoute("longest6", 0)])  # [] records none
    policies: list[str] = field(default_factory=lambda: ["IL", "CLEAR"])  # labels with a VLA, top to bottom
    seed_index: int = 0  # which evaluation seed's reset the recording replays
    scale: int = 2  # nearest-neighbour upscaling of the camera frames
    max_frames: int = 300  # longer episodes are shown every k-th step (played at real time)
    format: str = "gif"  # gif | mp4 (mp4 needs imageio-ffmpeg)

    def validate(self, seeds: int) -> None:
        for index, route in enumerate(self.routes):
            if route.suite not in HELD_OUT_SUITES:
                raise ConfigError(
                    f"config key 'routes.{index}.suite': {route.suite!r} is not one of {', '.join(HELD_OUT_SUITES)}"
                )
            if not 0 <= route.route_id < suite_size(route.suite):
                raise ConfigError(
                    f"config key 'routes.{index}.route_id': {route.route_id} out of range for suite "
                    f"{route.suite!r} (0..{suite_size(route.suite) - 1})"
                )
        if self.routes and not self.policies:
            raise ConfigError("config key 'policies': a video needs at least one policy label")
        if not 0 <= self.seed_index < seeds:
            raise ConfigError(f"config key 'seed_index': must be in [0, seeds={seeds}), got {self.seed_index}")
        for key in ("scale", "max_frames"):
            if getattr(self, key) < 1:
                raise ConfigError(f"config key '{key}': must be >= 1, got {getattr(self, key)}")
        if self.format not in VIDEO_FORMATS:
            raise ConfigError(f"config key 'format': {self.format!r} is not one of {', '.join(VIDEO_FORMATS)}")


@dataclass
class EvaluateConfig:
    """One evaluation of a set of policies on the held-out suites."""

    # Table label -> source: "expert", a pretrain vla.pt (the IL row) or a finetuned .pt; null drops a row.
    policies: dict[str, str | None] = field(
        default_factory=lambda: {
            "IL": "runs/pretrain/latest/vla.pt",
            "CLEAR": "runs/finetune/latest/finetuned.pt",
            "expert": EXPERT,
        }
    )
    baseline: str | None = "IL"  # the row every other policy is compared with (paired); null: no comparison
    suites: list[str] = field(default_factory=lambda: list(HELD_OUT_SUITES))
    seeds: int = 3  # evaluation seeds per route
    seed: int = 0  # root of the per-episode reset seeds derive_seed(seed, seed_index, route_id)
    route_limit: int | None = None  # N routes of each suite, spread evenly over it (quick local runs)
    protocol: str = PROTOCOL  # episode rules: the leaderboard protocol, always (checked)
    il_speed_horizon_s: float = 1.0  # phi's horizon for the IL plan's speed (finetune's policy.speed_horizon_s)
    finetune_run_id: str | None = None  # MLflow run of the finetune stage: its learning curve is plotted
    # That run's metric to plot against samples: its validation mini-suite's DS (deterministic, off the
    # training routes; clear/eval/validation.py). "episode/driving_score" plots training episodes instead.
    learning_curve_metric: str = "val/driving_score"
    runs_root: str = "runs"  # outputs go to <runs_root>/evaluate/<identity>/ (latest: the last finished one)
    # Driving settings; a finetuned policy's must match (checked). suite, protocol and action_space are set
    # per pool: each suite in turn, the leaderboard protocol, and the action space the policy acts in.
    env: DriveEnvConfig = field(default_factory=DriveEnvConfig)
    simulators: SimPoolConfig = field(
        default_factory=lambda: SimPoolConfig(num_actors=1, envs_per_actor=4, groups_per_actor=2, autoreset=False)
    )
    # How the runner steps the pool: "sync" lanes or "completion" (drive whichever envs are ready).
    collection: CollectionConfig = field(default_factory=CollectionConfig)
    open_loop: OpenLoopConfig = field(default_factory=OpenLoopConfig)
    video: VideoConfig = field(default_factory=VideoConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    # Identity: the policies' checkpoint *contents* and the open-loop dataset's content hash are inputs
    # (their paths are not); the pool's shape and the collection mode only change how fast the same seeded
    # episodes are driven (a deterministic policy's result depends on route, seed and policy only).
    IDENTITY_EXCLUDE: ClassVar[tuple[str, ...]] = ("policies", "open_loop.data_dir", "simulators", "collection")

    def validate(self) -> None:
        self.policies = {label: source for label, source in self.policies.items() if source is not None}
        if not self.policies:
            raise ConfigError("config key 'policies': no policy to evaluate (every entry is null)")
        for label, source in list(self.policies.items()):
            if not LABEL_PATTERN.match(label):
                raise ConfigError(
                    f"config key 'policies.{label}': a label may hold letters, digits, '_', '.', '-' only "
                    "(it names metrics and files)"
                )
            assert source is not None  # None entries were dropped above
            if source != EXPERT:  # existence is checked at setup: in full.py an earlier stage writes it
                self.policies[label] = str(Path(source).resolve())
        if self.baseline is not None and self.baseline not in self.policies:
            raise ConfigError(
                f"config key 'baseline': {self.baseline!r} is not one of the policies {sorted(self.policies)}; "
                "name the row to compare against, or null"
            )
        if not self.suites or len(set(self.suites)) != len(self.suites):
            raise ConfigError(f"config key 'suites': needs distinct held-out suites, got {self.suites}")
        for suite in self.suites:
            if suite not in HELD_OUT_SUITES:
                raise ConfigError(
                    f"config key 'suites': {suite!r} is not a held-out suite ({', '.join(HELD_OUT_SUITES)})"
                )
        if self.seeds < 1:
            raise ConfigError(f"config key 'seeds': must be >= 1, got {self.seeds}")
        if self.seed < 0:
            raise ConfigError(f"config key 'seed': must be >= 0, got {self.seed}")
        if self.route_limit is not None and self.route_limit < 1:
            raise ConfigError(f"config key 'route_limit': must be >= 1 or null, got {self.route_limit}")
        if self.protocol != PROTOCOL:
            raise ConfigError(
                f"config key 'protocol': evaluation follows the {PROTOCOL!r} protocol (CARLA LB2.0 rules), "
                f"got {self.protocol!r}; training episodes use 'train'"
            )
        if not self.il_speed_horizon_s > 0:
            raise ConfigError(f"config key 'il_speed_horizon_s': must be > 0, got {self.il_speed_horizon_s}")
        if not self.learning_curve_metric.strip():
            raise ConfigError("config key 'learning_curve_metric': must name a metric of the finetune run")
        if self.env.route_id is not None:
            raise ConfigError(
                "config key 'env.route_id': evaluation drives the routes of each suite itself; leave it null "
                "(route_limit shortens a suite)"
            )
        self.env.protocol = self.protocol
        if self.env.backend == "carla":
            self.env.suite = self.suites[0]  # every suite is driven with env.suite replaced: check the first
        validate_section("env", self.env)
        if self.env.backend != "highway":
            check_backend_rows(self)
        validate_section("simulators", self.simulators)
        validate_section("collection", self.collection)
        if self.simulators.autoreset:
            raise ConfigError(
                "config key 'simulators.autoreset': the episode runner drives one job per reset; must be false"
            )
        validate_section("open_loop", self.open_loop)
        validate_section("video", self.video, self.seeds)
        for label in self.video.policies if self.video.routes else []:
            if label not in self.policies:
                raise ConfigError(
                    f"config key 'video.policies': {label!r} is not one of the policies {sorted(self.policies)}; "
                    "list the rows to record, or set video.routes=[] to record none"
                )
        validate_section("cluster", self.cluster)
        validate_section("tracking", self.tracking)
        check_stage_paths(self)  # in a Ray job, relative outputs would land in Ray's temporary copy
        self.runs_root = resolve_runs_root(self.runs_root)
        self.tracking.tracking_uri = resolve_tracking_uri(self.tracking.tracking_uri)
        self.tracking.artifact_root = str(Path(self.tracking.artifact_root).resolve())

    def route_ids(self, suite: str) -> list[int]:
        """The suite's routes, or ``route_limit`` of them spread evenly over it: a suite is ordered by
        scenario family (bench2drive: 10 routes per ability), so the first N would test one family."""
        ids = list(range(route_count(self.env, suite)))  # the backend's routes (highway: suite_route_ids)
        if self.route_limit is None or self.route_limit >= len(ids):
            return ids
        return [ids[i * len(ids) // self.route_limit] for i in range(self.route_limit)]

    def episode_seed(self, seed_index: int, route_id: int) -> int:
        """The reset seed of a route's ``seed_index``-th evaluation episode: the same for every policy."""
        return derive_seed(self.seed, seed_index, route_id)


def check_backend_rows(config: EvaluateConfig) -> None:
    """What a non-highway backend cannot do here, refused before any work: the video (it replays
    highway-env's state), suites without a route file. The expert row drives the backend's own expert
    (CARLA: ``clear.envs.route_expert``)."""
    backend = config.env.backend
    if config.video.routes:
        raise ConfigError(
            f"config key 'video.routes': the qualitative video replays highway-env episodes; with env.backend "
            f"{backend!r} set video.routes=[]"
        )
    with config_section("env.carla"):
        for suite in config.suites:
            config.env.carla.route_file(suite)


class _Progress:
    """Episodes done / total over the whole evaluation, with an ETA, logged about 50 times."""

    def __init__(self, total: int):
        self.total, self.done, self.started = total, 0, time.monotonic()

    def callback(self, label: str):
        def on_result(result: EpisodeResult, done: int, total: int) -> None:
            self.done += 1
            if self.done == self.total or self.done % max(1, self.total // 50) == 0:
                elapsed = time.monotonic() - self.started
                eta = elapsed / self.done * (self.total - self.done)
                log.info(
                    "evaluate: %d/%d episodes (%s %s: %d/%d routes x seeds), %.0f s elapsed, ETA %.0f s",
                    self.done,
                    self.total,
                    label,
                    result.suite,
                    done,
                    total,
                    elapsed,
                    eta,
                )

        return on_result


class EvaluateRecipe:
    """setup -> run -> cleanup, as every stage."""

    def __init__(self, config: EvaluateConfig, options: StageOptions | None = None):
        self.config = config
        self.options = options or StageOptions()
        self.stage: StageRun | None = None
        self.cached: StageResult | None = None  # a verified earlier result of this identity (nothing runs)
        self.identity = ""
        self.owns_ray = False
        self.tracker = Tracker(config.tracking)
        self.kinds: dict[str, str] = {}  # label -> il | finetuned | expert
        self.manifest: dict[str, Any] | None = None  # the open-loop dataset's
        self.results: list[EpisodeResult] = []
        self.simulator_nodes: set[str] = set()  # Ray node ids of the simulator actors ("local" in-process)

    # -- setup: every input checked before any work ------------------------------------------------------
    def setup(self) -> None:
        cfg = self.config
        payloads: dict[str, dict | None] = {}
        if cfg.open_loop.enabled:  # inputs made on another node under an object-store runs_root: fetched
            ensure_local(cfg.open_loop.data_dir, cfg.runs_root)
        for label, source in cfg.policies.items():
            assert source is not None
            if source != EXPERT:
                ensure_local(source, cfg.runs_root)
            try:
                kind, payload, _ = check_source(source, cfg.env, cfg.il_speed_horizon_s)
            except StageInputError as error:  # name the row as well as the file
                raise StageInputError(f"policies.{label}: {error}") from None
            self.kinds[label], payloads[label] = kind, payload
        if cfg.video.routes:
            for label in cfg.video.policies:
                if self.kinds[label] == EXPERT:
                    raise ConfigError(
                        f"config key 'video.policies': {label!r} is the expert, which has no VLA plan to draw"
                    )
        if cfg.open_loop.enabled and any(kind != EXPERT for kind in self.kinds.values()):
            self.manifest = self._check_open_loop(payloads)
        probe_tracking(cfg.tracking)  # an unreachable tracking server fails here, before any work
        if cfg.finetune_run_id is not None:
            self._check_finetune_run()
        self.identity = stage_identity("evaluate", cfg, self._input_hashes())
        self.stage = StageRun(cfg.runs_root, "evaluate", self.identity, self.tracker, self.options)
        self.cached = self.stage.open(
            to_dict(cfg),
            {
                "stage": "evaluate",
                "config_hash": config_hash(identity_config(cfg)),
                "protocol": cfg.protocol,
                **{f"policy.{label}": f"{self.kinds[label]}:{source}" for label, source in cfg.policies.items()},
            },
        )
        if self.cached is None and cfg.simulators.backend == "ray":
            self.owns_ray = connect(cfg.cluster)
            check_shared_storage({"runs_root": cfg.runs_root})

    def _input_hashes(self) -> dict[str, str]:
        """What the tables are computed from: each row's checkpoint content and the open-loop dataset."""
        from clear.data.shards import sha256_file

        inputs = {
            f"policy.{label}": EXPERT if source == EXPERT else sha256_file(Path(str(source)))
            for label, source in self.config.policies.items()
        }
        if self.manifest is not None:
            split = self.config.open_loop.split  # only that split's shards are read
            shards = sorted((e["file"], e["rows"], e["sha256"]) for e in self.manifest["shards"] if e["split"] == split)
            inputs["open_loop_dataset"] = hash_payload({"config_hash": self.manifest["config_hash"], "shards": shards})
        return inputs

    @property
    def output(self) -> Path:
        """This identity's folder (results/, tables/, plots/, videos/, summary.json)."""
        assert self.stage is not None, "setup() first"
        return self.stage.folder

    @property
    def result(self) -> StageResult | None:
        return self.stage.result if self.stage is not None else None

    def _check_open_loop(self, payloads: dict[str, dict | None]) -> dict[str, Any]:
        from clear.data.shards import DatasetError, read_manifest, verify_shards
        from clear.models.vla_config import VLAConfig

        cfg = self.config.open_loop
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
                f"config key 'open_loop.horizons': the dataset logs the other vehicles at {logged} s only, "
                f"not at {missing}"
            )
        for label, payload in payloads.items():
            if payload is None:
                continue
            vla = payload["vla"] if self.kinds[label] == "finetuned" else payload
            source = self.config.policies[label]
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

    def _check_finetune_run(self) -> None:
        from mlflow.exceptions import MlflowException

        cfg = self.config
        try:
            self.tracker.client.get_run(str(cfg.finetune_run_id))
        except MlflowException:
            raise StageInputError(
                f"finetune_run_id: no MLflow run {cfg.finetune_run_id!r} at {self.tracker.uri}; give the finetune "
                "stage's run id (its summary line prints it) or null"
            ) from None
        if not self._learning_curve():  # e.g. a run so short that no training episode ended: no curve to draw
            log.warning(
                "evaluate: finetune run %s has no metric %r: no learning curve (learning_curve_metric names it)",
                cfg.finetune_run_id,
                cfg.learning_curve_metric,
            )

    def _learning_curve(self) -> list[tuple[float, float]]:
        cfg = self.config
        history = self.tracker.client.get_metric_history(str(cfg.finetune_run_id), cfg.learning_curve_metric)
        return sorted((float(m.step), float(m.value)) for m in history)

    # -- run ---------------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        cfg = self.config
        jobs = {suite: self._jobs(suite) for suite in cfg.suites}
        progress = _Progress(len(cfg.policies) * sum(len(j) for j in jobs.values()))
        open_loop: dict[str, dict[str, float]] = {}
        with tempfile.TemporaryDirectory(prefix="evaluate-video-") as record_dir:
            for label, source in cfg.policies.items():
                assert source is not None
                loaded = self._load(source)
                for suite in cfg.suites:
                    self.results += self._drive(label, loaded, suite, jobs[suite], progress)
                if self.manifest is not None and loaded.has_vla:
                    open_loop[label] = self._open_loop(loaded)
                if cfg.video.routes and label in cfg.video.policies:
                    self._record(label, loaded, record_dir)
                del loaded  # one policy's models in memory at a time
            videos = self._compose_videos(record_dir) if cfg.video.routes else []
        return self._report(open_loop, videos)

    def _jobs(self, suite: str) -> list[EpisodeJob]:
        cfg = self.config
        return [
            EpisodeJob(suite, route_id, cfg.episode_seed(k, route_id))
            for k in range(cfg.seeds)
            for route_id in cfg.route_ids(suite)
        ]

    def _load(self, source: str) -> LoadedPolicy:
        return load_acting_policy(source, self.config.env, il_speed_horizon_s=self.config.il_speed_horizon_s)

    def _drive(
        self, label: str, loaded: LoadedPolicy, suite: str, jobs: list[EpisodeJob], progress: _Progress
    ) -> list[EpisodeResult]:
        cfg = self.config
        env = replace(loaded.env_config, suite=suite, protocol=PROTOCOL)
        pool = build_pool(cfg.simulators, DriveEnvFactory(env), cfg.cluster.simulator_resource)
        try:
            self.simulator_nodes.update(pool.placement())  # provenance: where the episodes were driven
            runner = EpisodeRunner(
                pool,
                loaded.policy,
                deterministic=True,
                policy_name=label,
                on_result=progress.callback(label),
                collection=cfg.collection,
            )
            return runner.run(jobs)
        finally:
            pool.close()

    def _open_loop(self, loaded: LoadedPolicy) -> dict[str, float]:
        from clear.data.shards import iter_samples
        from clear.eval.open_loop import vla_open_loop
        from pipelines.pretrain import sample_observation

        cfg = self.config.open_loop
        assert self.manifest is not None
        logged = [float(h) for h in self.manifest["open_loop_horizons_s"]]
        columns = [logged.index(h) for h in cfg.horizons]
        samples = (  # streamed; the shards were verified in setup
            (sample_observation(s), s.speed_waypoints, s.vehicles_future[:, columns])
            for s in iter_samples(cfg.data_dir, cfg.split, self.manifest, verify=False)
        )
        vla = loaded.policy
        assert isinstance(vla, FrozenVLAPolicy)  # has_vla: the IL plan or a finetuned policy
        return vla_open_loop(vla.vla, vla.tokenizer, samples, cfg.horizons, cfg.batch_size)

    def _record(self, label: str, loaded: LoadedPolicy, record_dir: str) -> None:
        """Drive each video route once more on an in-process pool of one env that records its frames."""
        cfg = self.config
        one_env = SimPoolConfig(num_actors=1, envs_per_actor=1, groups_per_actor=1, backend="local", autoreset=False)
        for suite in dict.fromkeys(route.suite for route in cfg.video.routes):
            env = replace(loaded.env_config, suite=suite, protocol=PROTOCOL)
            pool = build_pool(one_env, PlanOverlayEnvFactory(env, record_dir, label))
            try:
                runner = EpisodeRunner(pool, PlanCarryingPolicy(loaded.policy), deterministic=True, policy_name=label)
                runner.run(
                    [
                        EpisodeJob(suite, r.route_id, cfg.episode_seed(cfg.video.seed_index, r.route_id))
                        for r in cfg.video.routes
                        if r.suite == suite
                    ]
                )
            finally:
                pool.close()

    def _compose_videos(self, record_dir: str) -> list[Path]:
        cfg = self.config
        videos = []
        for route in cfg.video.routes:
            seed = cfg.episode_seed(cfg.video.seed_index, route.route_id)
            panels = [
                read_panel(Path(record_dir) / episode_file(label, route.suite, route.route_id, seed), label)
                for label in cfg.video.policies
            ]
            panels, stride = subsample(panels, cfg.video.max_frames)
            name = f"{route.suite}_route{route.route_id:03d}_{'-vs-'.join(cfg.video.policies)}.{cfg.video.format}"
            fps = max(1, round(cfg.env.policy_frequency / stride))  # every stride-th step: still real time
            videos.append(compose_video(panels, self.output / "videos" / name, fps=fps, scale=cfg.video.scale))
        return videos

    # -- outputs -----------------------------------------------------------------------------------------
    def summaries(self) -> dict[str, dict[str, dict[str, Any]]]:
        """label -> suite -> ``summarize`` of its episodes, plus the DS CI over routes."""
        out: dict[str, dict[str, dict[str, Any]]] = {}
        for label in self.config.policies:
            out[label] = {}
            for suite in self.config.suites:
                rows = [r for r in self.results if r.policy == label and r.suite == suite]
                summary = summarize(rows)
                routes = [m.metrics["driving_score"] for m in route_means(rows)]
                summary["driving_score_ci"] = list(bootstrap_ci(routes))
                out[label][suite] = summary
        return out

    def differences(self) -> list[Difference]:
        cfg = self.config
        if cfg.baseline is None:
            return []
        found = []
        for suite in cfg.suites:
            base = [r for r in self.results if r.policy == cfg.baseline and r.suite == suite]
            for label in cfg.policies:
                if label == cfg.baseline:
                    continue
                other = [r for r in self.results if r.policy == label and r.suite == suite]
                for metric in DIFFERENCE_METRICS:
                    found.append(Difference(suite, label, cfg.baseline, paired_difference(base, other, metric)))
        return found

    def _report(self, open_loop: dict[str, dict[str, float]], videos: list[Path]) -> dict[str, Any]:
        cfg = self.config
        modes = {label: MODES[kind] for label, kind in self.kinds.items()}
        summaries = self.summaries()
        differences = self.differences()
        files: dict[str, Path] = {
            "results": write_csv(self.output / "results" / "episodes.csv", self.results),
            "closed_loop_md": write_text_atomic(
                self.output / "tables" / "closed_loop.md", closed_loop_markdown(summaries, modes)
            ),
            "closed_loop_csv": write_csv_rows(
                self.output / "tables" / "closed_loop.csv", closed_loop_rows(summaries, modes)
            ),
        }
        if differences:
            files["differences_md"] = write_text_atomic(
                self.output / "tables" / "differences.md", differences_markdown(differences)
            )
            files["differences_csv"] = write_csv_rows(
                self.output / "tables" / "differences.csv", difference_rows(differences)
            )
        if open_loop:
            horizons = cfg.open_loop.horizons
            files["open_loop_md"] = write_text_atomic(
                self.output / "tables" / "open_loop.md", open_loop_markdown(open_loop, horizons)
            )
            files["open_loop_csv"] = write_csv_rows(
                self.output / "tables" / "open_loop.csv", open_loop_rows(open_loop, horizons)
            )
        from clear.eval.plots import plot_learning_curve, plot_suite_scores

        files["suite_scores_png"] = plot_suite_scores(summaries, self.output / "plots" / "suite_scores.png")
        if cfg.finetune_run_id is not None and self._learning_curve():
            files["learning_curve_png"] = plot_learning_curve(
                self._learning_curve(),
                self.output / "plots" / "learning_curve.png",
                cfg.learning_curve_metric,
                title=f"finetune run {cfg.finetune_run_id[:8]} ("
                + (
                    "validation routes, deterministic)"
                    if cfg.learning_curve_metric.startswith("val/")
                    else "training episodes)"
                ),
            )
        for video in videos:
            files[f"video_{video.stem}"] = video
        artifacts = {name: str(path) for name, path in files.items()}
        artifacts["summary_json"] = str(self.output / "summary.json")
        summary: dict[str, Any] = {
            "run_id": self.tracker.run_id,
            "modes": modes,
            "closed_loop": summaries,
            "differences": difference_rows(differences),
            "open_loop": open_loop,
            "artifacts": artifacts,
        }
        files["summary_json"] = write_json_atomic(self.output / "summary.json", summary)
        self._log(summaries, differences, open_loop, files)
        assert self.stage is not None
        self.stage.complete(
            {"summary": files["summary_json"], "closed_loop_md": files["closed_loop_md"]}, files.values()
        )
        return summary

    def _log(
        self,
        summaries: dict[str, dict[str, dict[str, Any]]],
        differences: list[Difference],
        open_loop: dict[str, dict[str, float]],
        files: dict[str, Path],
    ) -> None:
        metrics: dict[str, float] = {}
        for label, per_suite in summaries.items():
            for suite, summary in per_suite.items():
                metrics.update(flat_metrics(f"{label}/{suite}", summary))
        for d in differences:
            name = f"{d.policy}/{d.suite}/vs_{d.baseline}/{d.result.metric}"
            metrics.update({name: d.result.mean, f"{name}_ci_low": d.result.low, f"{name}_ci_high": d.result.high})
        for label, values in open_loop.items():
            metrics.update({f"{label}/open_loop/{key}": value for key, value in values.items()})
        self.tracker.set_tag("simulator_node_ids", ",".join(sorted(self.simulator_nodes)))
        # MLflow stores a metric as a number; an undefined one (no km driven) is left out, not logged as 0.
        self.tracker.log_metrics({k: v for k, v in metrics.items() if math.isfinite(v)}, step=0)
        for path in files.values():
            folder = path.parent.relative_to(self.output)
            self.tracker.log_artifact(path, artifact_path=None if str(folder) == "." else str(folder))

    def cleanup(self, status: str) -> None:
        try:
            if self.stage is not None:
                self.stage.close(status)
        finally:
            if self.owns_ray:
                shutdown()
                self.owns_ray = False


def flat_metrics(prefix: str, summary: dict[str, Any]) -> dict[str, float]:
    """A summary's numbers as MLflow metric names: ``CLEAR/longest6/driving_score``, nested with '/'."""
    out: dict[str, float] = {}
    for key, value in summary.items():
        if isinstance(value, dict):
            out.update(flat_metrics(f"{prefix}/{key}", value))
        elif key == "driving_score_ci":
            out[f"{prefix}/driving_score_ci_low"], out[f"{prefix}/driving_score_ci_high"] = map(float, value)
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            out[f"{prefix}/{key}"] = float(value)
    return out


def run_evaluate(config: EvaluateConfig, options: StageOptions | None = None) -> tuple[EvaluateRecipe, dict[str, Any]]:
    """The whole stage (or its verified earlier result); the MLflow run ends FINISHED, FAILED or KILLED."""
    recipe = EvaluateRecipe(config, options)
    status = "FAILED"
    try:
        recipe.setup()
        if recipe.cached is not None:
            summary = json.loads(recipe.cached.outputs["summary"].read_text())
            log.info(
                "evaluate: identity %s already evaluated (run %s): reused", recipe.identity, recipe.cached.reused_from
            )
        else:
            summary = recipe.run()
        status = "FINISHED"
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        recipe.cleanup(status)
    return recipe, summary


@stage_main
def main(argv: list[str] | None = None) -> dict[str, Any]:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    config, args = parse_stage_command(EvaluateConfig, DEFAULT_CONFIG, __doc__.splitlines()[0], argv, add_force_flag)
    recipe, summary = run_evaluate(config, StageOptions(force=args.force))
    print(Path(summary["artifacts"]["closed_loop_md"]).read_text())
    run_id = recipe.result.producer_run_id if recipe.result else summary["run_id"]
    print(f"evaluate: tables in {recipe.output / 'tables'} (MLflow run {run_id})", file=sys.stderr)
    return summary


if __name__ == "__main__":
    main()
