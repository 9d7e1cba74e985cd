"""Stage ``evaluate``: IL vs CLEAR vs expert on the held-out suites, open-loop L2, plots and a video.

Closed loop (the paper's Tables 1 and 2): every policy in ``policies`` (label -> "expert", a pretrain
``vla.pt`` = the IL row, or a finetuned ``.pt``) drives every route of each held-out suite
(``longest6``, ``bench2drive``; ``route_limit`` routes spread over each if set) with ``seeds`` evaluation seeds,
under the leaderboard protocol (CARLA LB2.0 rules, ``clear.envs.protocol``), acting deterministically (the
Beta mean). The episode runner drives the jobs on a simulator pool (``simulators.backend``: "ray", the
sim-tagged actors, or "local", in this process); one pool per (policy, suite), since a pool's envs drive
one suite in one action space. A job's reset seed is ``derive_seed(seed, seed_index, route_id)``, so every
policy meets the same traffic on the same route and seed, which the paired comparison relies on. A row
driven before on this runs_root is reused and named in the table (``clear.eval.row_cache``).

The numbers, tables and plots are ``clear.eval.report``'s (routes are the unit; every policy minus the
``baseline`` row with the paired bootstrap CI over routes). Open loop (Table 3's layout): L2 at 1/2/3 s and
the collision rate of each VLA's speed waypoints on the prep dataset's held-out ``val`` split
(``clear.eval.open_loop``). The finetune run's learning curve is read back from MLflow
(``finetune_run_id``); one video per ``video.routes`` entry shows the VLA plan and the residual-corrected
waypoints (``clear.eval.videos``).

Every (policy, suite) driven here, not reused, appends one line to ``heldout_log`` (default
``results/heldout_log.jsonl``, committed: ``clear.eval.heldout_log``), so the count of looks at the held-out
suites behind a verdict is on record.

Everything lands atomically under ``<runs_root>/evaluate/<identity>/`` (``clear.runs.stages``: a
rerun of the same policies and settings reuses it) and in the stage's MLflow run; the closed-loop Markdown
table is printed at the end.

    python pipelines/evaluate.py [--config pipelines/configs/evaluate.yaml] [key=value ...]
"""

from __future__ import annotations

import json
import logging
import sys
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar

import torch

from clear.cluster import ClusterConfig, connect, shutdown
from clear.config import (
    ConfigError,
    check,
    config_hash,
    parse_stage_command,
    stage_main,
    validate_section,
)
from clear.envs import route_count
from clear.envs.drive_env import DriveEnvConfig
from clear.eval import heldout_log
from clear.eval.aggregate import summarize
from clear.eval.closed_loop import (
    HELD_OUT_SUITES,
    PROTOCOL,
    EpisodeProgress,
    check_backend_rows,
    check_suites,
    drive_suite,
)
from clear.eval.open_loop import OpenLoopConfig, check_open_loop_dataset, dataset_open_loop, split_content_hash
from clear.eval.policies import EXPERT, MODES, LoadedPolicy, check_policy_rows, check_sources, load_acting_policy
from clear.eval.report import (
    baseline_differences,
    check_finetune_run,
    closed_loop_summaries,
    learning_curve,
    log_report,
    write_plots,
    write_summary,
    write_tables,
)
from clear.eval.row_cache import RowCache, RowKey, row_key
from clear.eval.videos import VideoConfig, check_video_kinds, compose_route_videos, record_routes
from clear.models.acting import FORWARD_ROWS, FrozenVLAPolicy
from clear.rollout import SimPoolConfig, derive_seed
from clear.rollout.episode_result import EpisodeResult
from clear.rollout.episode_runner import EpisodeJob
from clear.rollout.stepper import CollectionConfig
from clear.runs.identity import identity_config, stage_identity
from clear.runs.job_paths import check_job_paths, resolve_stage_paths
from clear.runs.provenance import REPO_ROOT, git_commit
from clear.runs.recipe import StageOutputs, add_force_flag, run_stage
from clear.runs.shared_storage import check_shared_storage
from clear.runs.stages import StageOptions, StageResult, StageRun
from clear.runs.store import ensure_local, is_store_uri
from clear.runs.tracking import Tracker, TrackingConfig, probe_tracking

log = logging.getLogger("clear.evaluate")

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "evaluate.yaml"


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
    # One line per held-out drive (clear/eval/heldout_log.py); relative to the current directory, which for
    # `make run` and the reproduction is the checkout, where the file is committed. In a Ray job: absolute.
    heldout_log: str = heldout_log.DEFAULT_PATH
    # Driving settings; a finetuned policy's must match (checked). suite, protocol and action_space are set
    # per pool: each suite in turn, the leaderboard protocol, and the action space the policy acts in.
    env: DriveEnvConfig = field(default_factory=DriveEnvConfig)
    # Two simulator actors (both cores step envs) of 8 envs in 2 groups: a lane is 8 envs, one VLA forward of
    # clear.models.acting.FORWARD_ROWS samples, while the other lane steps.
    simulators: SimPoolConfig = field(
        default_factory=lambda: SimPoolConfig(num_actors=2, envs_per_actor=8, groups_per_actor=2, autoreset=False)
    )
    # How the runner steps the pool: "sync" lanes or "completion" (drive whichever envs are ready).
    collection: CollectionConfig = field(default_factory=CollectionConfig)
    # torch threads of this process (the policies' forwards) beside Ray simulator actors on the other cores
    # (2 beside 2 actors on 2 cores: 1.4x slower, benchmarks/eval_throughput.py); backend local: torch's own.
    acting_threads: int = 1
    open_loop: OpenLoopConfig = field(default_factory=OpenLoopConfig)
    video: VideoConfig = field(default_factory=VideoConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    # Identity: the policies' checkpoint *contents* and the open-loop dataset's content hash are inputs
    # (their paths are not); the pool's shape and the collection mode only change how fast the same seeded
    # episodes are driven (a deterministic policy's result depends on route, seed and policy only).
    # acting_threads: the same bits on any thread count (tests/test_acting.py); heldout_log: where drives are
    # recorded, not what they are
    IDENTITY_EXCLUDE: ClassVar[tuple[str, ...]] = (
        "policies",
        "heldout_log",
        "open_loop.data_dir",
        "simulators",
        "collection",
        "acting_threads",
    )

    def validate(self) -> None:
        self.policies = dict(check_policy_rows(self.policies, self.baseline))
        check_suites(self.suites)
        check(self, "seeds", "acting_threads", ge=1)
        check(self, "seed", ge=0)
        if self.route_limit is not None:  # null: every route
            check(self, "route_limit", ge=1)
        if self.protocol != PROTOCOL:
            raise ConfigError(
                f"config key 'protocol': evaluation follows the {PROTOCOL!r} protocol (CARLA LB2.0 rules), "
                f"got {self.protocol!r}; training episodes use 'train'"
            )
        check(self, "il_speed_horizon_s", gt=0)
        if not self.learning_curve_metric.strip():
            raise ConfigError(
                f"config key 'learning_curve_metric': must name a metric of the finetune run, "
                f"got {self.learning_curve_metric!r}"
            )
        if self.env.route_id is not None:
            raise ConfigError(
                "config key 'env.route_id': evaluation drives the routes of each suite itself; leave it null "
                f"(route_limit shortens a suite), got {self.env.route_id}"
            )
        self.env.protocol = self.protocol
        if self.env.backend == "carla":
            self.env.suite = self.suites[0]  # every suite is driven with env.suite replaced: check the first
        validate_section("env", self.env)
        if self.env.backend != "highway":
            check_backend_rows(self.env, self.suites, bool(self.video.routes))
        validate_section("simulators", self.simulators)
        validate_section("collection", self.collection)
        if self.simulators.autoreset:
            raise ConfigError(
                "config key 'simulators.autoreset': the episode runner drives one job per reset; must be false, "
                f"got {self.simulators.autoreset}"
            )
        validate_section("open_loop", self.open_loop)
        validate_section("video", self.video, self.seeds, self.policies)
        validate_section("cluster", self.cluster)
        validate_section("tracking", self.tracking)
        self._check_heldout_log()
        resolve_stage_paths(self)

    def _check_heldout_log(self) -> None:
        log_path = self.heldout_log
        if not isinstance(log_path, str) or not log_path.strip():
            raise ConfigError(f"config key 'heldout_log': must be a file path, got {log_path!r}")
        if is_store_uri(log_path):
            raise ConfigError(
                f"config key 'heldout_log': {log_path!r} is an object-store URI; the log is appended under a file "
                "lock, so it must be a local file or one on a mount every node shares"
            )
        check_job_paths({"heldout_log": log_path}, self.tracking.tracking_uri)
        self.heldout_log = str(Path(log_path).resolve())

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


class EvaluateRecipe:
    """validate -> setup -> run -> outputs -> cleanup, as ``clear.runs.recipe.run_stage`` drives it."""

    name = "evaluate"

    def __init__(self, config: EvaluateConfig, options: StageOptions | None = None):
        self.config = config
        self.options = options or StageOptions()
        self.stage: StageRun | None = None
        self.identity = ""
        self.files: dict[str, Path] = {}  # what run() wrote (tables, plots, videos, summary.json)
        self.owns_ray = False
        self.threads_before: int | None = None  # torch threads before setup
        self.tracker = Tracker(config.tracking)
        self.kinds: dict[str, str] = {}  # label -> il | finetuned | expert
        self.envs: dict[str, DriveEnvConfig] = {}  # label -> the env its policy drives in
        self.inputs: dict[str, str] = {}  # what the identity hashed: each row's checkpoint digest
        self.reused: dict[str, dict[str, dict[str, Any]]] = {}  # label -> suite -> who drove the reused row
        self.manifest: dict[str, Any] | None = None  # the open-loop dataset's
        self.results: list[EpisodeResult] = []
        self.simulator_nodes: set[str] = set()  # Ray node ids of the simulator actors ("local" in-process)
        self.commit = ""  # the code that drives, taken before the first drive (the held-out log's lines)

    # -- validate: every input checked before any work ---------------------------------------------------
    def validate(self) -> str:
        cfg = self.config
        if cfg.open_loop.enabled:  # inputs made on another node under an object-store runs_root: fetched
            ensure_local(cfg.open_loop.data_dir, cfg.runs_root)
        sources = {label: str(source) for label, source in cfg.policies.items()}
        for source in sources.values():
            if source != EXPERT:
                ensure_local(source, cfg.runs_root)
        checked = check_sources(sources, cfg.env, cfg.il_speed_horizon_s)
        self.kinds, self.envs = checked.kinds, checked.envs
        check_video_kinds(cfg.video, self.kinds)
        if cfg.open_loop.enabled and any(kind != EXPERT for kind in self.kinds.values()):
            self.manifest = check_open_loop_dataset(cfg.open_loop, checked.vlas)
        probe_tracking(cfg.tracking)  # an unreachable tracking server fails here, before any work
        if cfg.finetune_run_id is not None:
            check_finetune_run(self.tracker, cfg.finetune_run_id, cfg.learning_curve_metric)
        self.inputs = self._input_hashes()
        self.identity = stage_identity("evaluate", cfg, self.inputs)
        return self.identity

    def _input_hashes(self) -> dict[str, str]:
        """What the tables are computed from: each row's checkpoint content and the open-loop dataset."""
        from clear.data.shards import sha256_file

        inputs = {
            f"policy.{label}": EXPERT if source == EXPERT else sha256_file(Path(str(source)))
            for label, source in self.config.policies.items()
        }
        if self.manifest is not None:
            inputs["open_loop_dataset"] = split_content_hash(self.manifest, self.config.open_loop.split)
        return inputs

    def label(self) -> str:
        """The MLflow run's name: its rows ("evaluate IL/CLEAR/expert")."""
        return "evaluate " + "/".join(self.config.policies)

    def tags(self) -> dict[str, str]:
        cfg = self.config
        return {
            "stage": "evaluate",
            "config_hash": config_hash(identity_config(cfg)),
            "protocol": cfg.protocol,
            **{f"policy.{label}": f"{self.kinds[label]}:{source}" for label, source in cfg.policies.items()},
        }

    def setup(self) -> None:
        # The log itself is a tracked file the drives append to: it must not make the next run "dirty".
        log_path = Path(self.config.heldout_log)
        inside = log_path.is_relative_to(REPO_ROOT)
        self.commit = git_commit(ignore=[str(log_path.relative_to(REPO_ROOT))] if inside else ())
        if self.config.simulators.backend == "ray":
            self.threads_before = torch.get_num_threads()  # restored in cleanup: an in-process stage leaves none
            torch.set_num_threads(self.config.acting_threads)
            self.owns_ray = connect(self.config.cluster)
            check_shared_storage({"runs_root": self.config.runs_root})

    # -- run: every policy on every suite, open loop, the video; then the report --------------------------
    def run(self) -> None:
        cfg = self.config
        assert self.stage is not None
        jobs = {suite: self._jobs(suite) for suite in cfg.suites}
        # Each (row, suite) driven before with the same checkpoint, env, routes and seeds is reused.
        rows = RowCache(cfg.runs_root, refresh=self.options.force)
        keys = {(label, suite): self._row_key(label, suite, jobs[suite]) for label in cfg.policies for suite in jobs}
        found = {(label, suite): rows.load(key, jobs[suite], label) for (label, suite), key in keys.items()}
        to_drive = sum(len(jobs[suite]) for (_, suite), row in found.items() if row is None)
        open_loop: dict[str, dict[str, float]] = {}
        with EpisodeProgress(to_drive) as progress, tempfile.TemporaryDirectory(prefix="evaluate-video-") as record_dir:
            for label, source in cfg.policies.items():
                assert source is not None
                records = bool(cfg.video.routes) and label in cfg.video.policies
                needs_model = records or (self.manifest is not None and self.kinds[label] != EXPERT)
                if not needs_model and all(found[label, suite] is not None for suite in cfg.suites):
                    loaded = None  # every row reused, no open-loop numbers or video: no model to load
                else:
                    loaded = load_acting_policy(source, cfg.env, il_speed_horizon_s=cfg.il_speed_horizon_s)
                    if isinstance(loaded.policy, FrozenVLAPolicy):  # a row's episodes: the same on any pool
                        loaded.policy.forward_rows = FORWARD_ROWS
                for suite in cfg.suites:
                    reused = found[label, suite]
                    if reused is not None:
                        self.results += reused.results
                        self.reused.setdefault(label, {})[suite] = reused.driven_by
                        continue
                    assert loaded is not None
                    results, placement = drive_suite(
                        label,
                        loaded,
                        suite,
                        jobs[suite],
                        cfg.simulators,
                        cfg.cluster.simulator_resource,
                        cfg.collection,
                        progress.callback(label),
                    )
                    rows.save(keys[label, suite], results, self.tracker.run_id, self.identity)
                    self._log_drive(label, suite, results)
                    self.results += results
                    self.simulator_nodes.update(placement)
                if loaded is not None and self.manifest is not None and loaded.has_vla:
                    open_loop[label] = self._open_loop(loaded)
                if loaded is not None and records:
                    if isinstance(loaded.policy, FrozenVLAPolicy):  # one env replayed: batch-1 forwards, 8x cheaper
                        loaded.policy.forward_rows = None
                    record_routes(cfg.video, label, loaded, record_dir, cfg.episode_seed)
                del loaded  # one policy's models in memory at a time
            videos = []
            if cfg.video.routes:
                folder = self.stage.folder / "videos"
                videos = compose_route_videos(cfg.video, record_dir, cfg.episode_seed, cfg.env.policy_frequency, folder)
        self._report(open_loop, videos)

    def _jobs(self, suite: str) -> list[EpisodeJob]:
        cfg = self.config
        return [
            EpisodeJob(suite, route_id, cfg.episode_seed(k, route_id))
            for k in range(cfg.seeds)
            for route_id in cfg.route_ids(suite)
        ]

    def _log_drive(self, label: str, suite: str, results: list[EpisodeResult]) -> None:
        cfg = self.config  # every suite here is a held-out one (check_suites)
        drive = heldout_log.drive_entry(
            commit=self.commit,
            identity=self.identity,
            run_id=self.tracker.run_id,
            suite=suite,
            policy=label,
            kind=self.kinds[label],
            checkpoint=self.inputs[f"policy.{label}"],
            labels=list(cfg.policies),
            baseline=cfg.baseline,
            routes=cfg.route_ids(suite),
            seeds=cfg.seeds,
            route_limits=cfg.env.route_limits,
            summary=summarize(results),
        )
        heldout_log.append(cfg.heldout_log, drive)

    def _row_key(self, label: str, suite: str, jobs: list[EpisodeJob]) -> RowKey:
        env = replace(self.envs[label], suite=suite, protocol=self.config.protocol)  # as drive_suite drives it
        return row_key(self.inputs[f"policy.{label}"], self.kinds[label], env, self.config.il_speed_horizon_s, jobs)

    def _open_loop(self, loaded: LoadedPolicy) -> dict[str, float]:
        vla = loaded.policy
        assert isinstance(vla, FrozenVLAPolicy) and self.manifest is not None  # has_vla: the IL plan or a finetuned one
        return dataset_open_loop(vla.vla, vla.tokenizer, self.config.open_loop, self.manifest)

    def _report(self, open_loop: dict[str, dict[str, float]], videos: list[Path]) -> None:
        cfg = self.config
        assert self.stage is not None
        folder = self.stage.folder
        modes = {label: MODES[kind] for label, kind in self.kinds.items()}
        summaries = closed_loop_summaries(self.results, list(cfg.policies), cfg.suites)
        differences = baseline_differences(self.results, list(cfg.policies), cfg.suites, cfg.baseline)
        horizons = cfg.open_loop.horizons
        files = write_tables(folder, self.results, modes, summaries, differences, open_loop, horizons, self.reused)
        curve = (
            []
            if cfg.finetune_run_id is None
            else learning_curve(self.tracker, cfg.finetune_run_id, cfg.learning_curve_metric)
        )
        files.update(write_plots(folder, summaries, curve, cfg.learning_curve_metric, cfg.finetune_run_id))
        files.update({f"video_{video.stem}": video for video in videos})
        write_summary(folder, files, self.tracker.run_id, modes, summaries, differences, open_loop, self.reused)
        reused = [f"{label}:{suite}" for label, suites in self.reused.items() for suite in suites]
        self.tracker.set_tag("reused_rows", ",".join(reused) or "none")
        log_report(self.tracker, folder, summaries, differences, open_loop, files, self.simulator_nodes)
        self.files = files

    def outputs(self) -> StageOutputs:
        files = self.files
        return StageOutputs(
            {"summary": files["summary_json"], "closed_loop_md": files["closed_loop_md"]}, files.values()
        )

    def cleanup(self) -> None:
        result = self.stage.result if self.stage is not None else None
        if result is not None and result.reused_from is not None:
            log.info("evaluate: identity %s already evaluated (run %s): reused", self.identity, result.reused_from)
        if self.owns_ray:
            shutdown()
            self.owns_ray = False
        if self.threads_before is not None:
            torch.set_num_threads(self.threads_before)
            self.threads_before = None


def read_summary(result: StageResult) -> dict[str, Any]:
    """The summary.json of an evaluate stage that ran or was reused (what its tables were made from)."""
    return json.loads(result.outputs["summary"].read_text())


@stage_main
def main(argv: list[str] | None = None) -> dict[str, Any]:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    config, args = parse_stage_command(EvaluateConfig, DEFAULT_CONFIG, __doc__.splitlines()[0], argv, add_force_flag)
    result = run_stage(EvaluateRecipe(config, StageOptions(force=args.force)))
    summary = read_summary(result)
    print(Path(summary["artifacts"]["closed_loop_md"]).read_text())
    print(f"evaluate: tables in {result.folder / 'tables'} (MLflow run {result.producer_run_id})", file=sys.stderr)
    return summary


if __name__ == "__main__":
    main()
