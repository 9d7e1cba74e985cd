"""Stage ``finetune``: closed-loop DD-PPO of the residual waypoint policy around the frozen VLA.

The paper's heterogeneous pipeline ("Heterogeneous Finetuning Pipeline"):
- Learner group: a Ray Train ``TorchTrainer``. Its workers need the learner resource tag, and DDP
  all-reduces the actor-critic's gradients (DD-PPO).
- Each learner owns a slice of the simulators: its own ``SimulatorPool``, whose actors need the
  simulator tag. It drives them with a double-buffered ``RolloutSampler``. The frozen VLA runs once per
  step, batched over a group, and the buffer keeps its features (h_t, u_hat).
- Stragglers are preempted as in DD-PPO (``PreemptionConfig``). A crashed simulator loses its episodes;
  the sampler drops them and training goes on.
- A learner failure restarts the group from the latest checkpoint (``FailureConfig``). That checkpoint
  holds the policy, optimizer, counters and config. RNG streams are derived from (seed, rank, update).
- MLflow: per update, the x-axis is the sample counter. Metrics reach MLflow with the checkpoint that
  covers them (``MetricBuffer``), so a killed and resumed run neither loses nor repeats an update.
- Identity: the config plus the pretrain checkpoint's SHA-256. The run trains in
  ``runs/finetune/<identity>/`` (Ray Train run ``finetune-<identity>``): a changed config or another
  VLA never resumes this run's checkpoint; a finished identity is reused once ``finetuned.pt``
  verifies; an interrupted one resumes its checkpoint and reopens its MLflow run.

Configs: ``finetune.yaml`` (local laptop), ``finetune_paper.yaml`` (64 simulators at 2 per V100, 8
H100 learners, 16384 / 4096, 100M samples). The scaling ladder's points are named overrides:
``scaling_point=10M|40M|100M`` sets total samples, total batch and minibatch together.

    python pipelines/finetune.py [--config pipelines/configs/finetune.yaml] [--force] [key=value ...]
"""

from __future__ import annotations

import functools
import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from clear.cluster import ClusterConfig, connect, shutdown
from clear.cluster.learner_group import LearnerGroup, check_retention, export_checkpoint_file, fit_learner_group
from clear.config import ConfigError, check, config_hash, parse_stage_command, stage_main, to_dict, validate_section
from clear.envs.drive_env import DriveEnvConfig
from clear.eval.validation import TERMINATIONS, ValidationConfig, drive_validation
from clear.models.acting import PolicyConfig
from clear.rl.learner import FINETUNED_FILE, Validation, run_learner
from clear.rl.ppo import PPOConfig
from clear.rollout import SimPoolConfig
from clear.rollout.preemption import PreemptionConfig
from clear.rollout.stepper import CollectionConfig
from clear.runs.identity import identity_config, stage_identity
from clear.runs.job_paths import resolve_stage_paths
from clear.runs.recipe import StageOutputs, add_force_flag, run_stage
from clear.runs.shared_storage import check_shared_storage
from clear.runs.stages import StageOptions, StageRun
from clear.runs.store import ensure_local, scrub
from clear.runs.tracking import MetricBuffer, Tracker, TrackingConfig, probe_tracking

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "finetune.yaml"
# The paper's scaling ablation: (total samples, total batch, minibatch).
SCALING_LADDER = {"10M": (10_000_000, 1024, 256), "40M": (40_000_000, 4096, 1024), "100M": (100_000_000, 16384, 4096)}


@dataclass
class FinetuneConfig:
    """One closed-loop RL finetuning run."""

    pretrain_checkpoint: str = "runs/pretrain/latest/vla.pt"  # the pretrain stage's output
    runs_root: str = "runs"  # finetuned.pt + Ray Train storage go to <runs_root>/finetune/<identity>/
    total_samples: int = 8192  # env steps to train on (valid samples; dropped ones do not count)
    scaling_point: str | None = None  # 10M | 40M | 100M: sets total_samples, ppo.total_batch, ppo.minibatch
    num_learners: int = 1  # learner group size (DD-PPO)
    use_gpu: bool = False
    cpus_per_learner: float = 1.0
    max_failures: int = 1  # learner failures Ray Train recovers from (restores the latest checkpoint)
    checkpoint_every: int = 4  # updates between checkpoints (the last update always checkpoints)
    keep_checkpoints: int | None = 2  # Ray Train checkpoints kept on storage, the latest ones (null: all)
    # Every n-th checkpoint's policy also goes to MLflow as checkpoints/update_<update> (0: none; the final
    # policy always goes as checkpoints/finetuned.pt). Each embeds the VLA: GBs apiece at paper scale.
    mlflow_checkpoint_every: int = 1
    rollout_groups: int = 2  # collection.mode=sync: lanes of env groups per learner that alternate (double-buffered)
    # How the learner steps its simulators: "sync" lanes, or "completion" (act on whichever envs are ready).
    collection: CollectionConfig = field(default_factory=CollectionConfig)
    seed: int = 0
    # gamma, epochs, entropy bonus and initial concentration chosen by the diagnosis on validation routes
    # (results/rl_diagnosis.md). What it backs: less exploration noise cut off-road training ends from
    # ~80 % to ~63 % and doubled episode length; gamma 0.999 removed the incentive to slow down before a
    # crash. What it does not: a validation DS gain. The same settings gave val DS 46.0 and 20.8 after
    # 20,480 samples in two runs whose initial policies differed (then unseeded).
    ppo: PPOConfig = field(
        default_factory=lambda: PPOConfig(
            total_batch=512, minibatch=128, lr=1e-3, lr_schedule="constant", epochs=8, gamma=0.999, ent_coef=0.0
        )
    )
    policy: PolicyConfig = field(default_factory=lambda: PolicyConfig(init_concentration=30.0))
    env: DriveEnvConfig = field(default_factory=DriveEnvConfig)  # action_space follows policy.action_space
    # The local default, as finetune.yaml spells it out: the pipelines (full.py, ablate.py) build their
    # finetune section from these defaults, not from that file (tests/test_finetune.py keeps them equal).
    simulators: SimPoolConfig = field(default_factory=lambda: SimPoolConfig(num_actors=1, envs_per_actor=8))
    preemption: PreemptionConfig = field(default_factory=PreemptionConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    # Evaluation during finetuning: the validation mini-suite, driven deterministically (val/* in MLflow).
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    # Not part of the identity: the VLA counts by its file's hash (an input), not its path; fault
    # tolerance, checkpoint spacing and retention and resource reservations change how the run goes, not what it
    # learns (RNG streams derive from seed, rank and update, whatever was checkpointed when).
    IDENTITY_EXCLUDE: ClassVar[tuple[str, ...]] = (
        "pretrain_checkpoint",
        "max_failures",
        "checkpoint_every",
        "keep_checkpoints",
        "mlflow_checkpoint_every",
        "cpus_per_learner",
        "simulators.simulator_resource_per_actor",
        "simulators.num_cpus_per_actor",
        "simulators.num_gpus_per_actor",
        "simulators.max_restarts",
        "simulators.step_timeout_s",
        "simulators.restart_timeout_s",
    )

    @property
    def envs_per_learner(self) -> int:
        return self.simulators.num_actors // self.num_learners * self.simulators.envs_per_actor

    @property
    def rollout_steps(self) -> int:
        """T: steps per env per update."""
        return self.ppo.total_batch // (self.num_learners * self.envs_per_learner)

    def learner_group(self) -> LearnerGroup:
        """The Ray Train worker group this config asks for."""
        return LearnerGroup(
            self.num_learners,
            self.use_gpu,
            self.cpus_per_learner,
            self.cluster.learner_resource,
            self.max_failures,
            self.keep_checkpoints,
            self.cluster.train_log_level,
        )

    def validate(self) -> None:
        if self.scaling_point is not None:
            if self.scaling_point not in SCALING_LADDER:
                raise ConfigError(
                    f"config key 'scaling_point': {self.scaling_point!r} is not one of {sorted(SCALING_LADDER)}"
                )
            self.total_samples, self.ppo.total_batch, self.ppo.minibatch = SCALING_LADDER[self.scaling_point]
        check(self, "total_samples", "num_learners", "checkpoint_every", "rollout_groups", ge=1)
        check(self, "max_failures", ge=0)
        check_retention(self.keep_checkpoints)
        check(self, "mlflow_checkpoint_every", ge=0)  # 0: the final policy only
        check(self, "cpus_per_learner", gt=0)
        self.policy.validate()  # PolicyConfig names its keys 'policy.<key>' itself
        self.env.action_space = self.policy.action_space  # one switch for the action-space ablation
        validate_section("env", self.env)
        validate_section("simulators", self.simulators)
        validate_section("preemption", self.preemption)
        validate_section("collection", self.collection)
        validate_section("cluster", self.cluster)
        validate_section("tracking", self.tracking)
        validate_section("validation", self.validation)
        validate_section("ppo", self.ppo, self.num_learners)
        if self.simulators.num_actors % self.num_learners:
            raise ConfigError(
                f"config key 'simulators.num_actors': {self.simulators.num_actors} simulator actors "
                f"cannot be split evenly over {self.num_learners} learners"
            )
        groups = self.simulators.num_actors // self.num_learners * self.simulators.groups_per_actor
        if self.rollout_groups > groups:
            raise ConfigError(
                f"config key 'rollout_groups': {self.rollout_groups} > the {groups} simulator groups "
                f"each learner has (actors per learner x simulators.groups_per_actor)"
            )
        envs = self.num_learners * self.envs_per_learner
        if self.ppo.total_batch % envs:
            raise ConfigError(
                f"config key 'ppo.total_batch': {self.ppo.total_batch} is not a multiple of the "
                f"{envs} envs (simulators.num_actors x simulators.envs_per_actor)"
            )
        # Ray Train workers do not run in the driver's working directory: resolve paths here.
        # runs/pretrain/latest/vla.pt -> the identity folder it points at now
        self.pretrain_checkpoint = str(Path(self.pretrain_checkpoint).resolve())
        resolve_stage_paths(self)


# -- the learner worker (runs inside Ray Train) -------------------------------------------------------
def train_loop_per_worker(loop_config: dict) -> None:
    """One learner of the group: ``clear.rl.learner.run_learner``, handed what lives above ``clear.rl``
    (rank 0's MLflow run and metric buffer, the validation drive, the store, the scrubbed config)."""
    import ray.train

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    cfg: FinetuneConfig = loop_config["config"]
    ensure_local(cfg.pretrain_checkpoint, cfg.runs_root)  # an object-store runs_root: fetched on this node
    rank0 = ray.train.get_context().get_world_rank() == 0
    tracker = Tracker(cfg.tracking, loop_config["run_id"]) if rank0 else None
    validation = None
    if cfg.validation.every_samples:
        drive = functools.partial(drive_validation, env=cfg.env, config=cfg.validation)
        validation = Validation(drive=drive, due=cfg.validation.due)
    run_learner(
        cfg,
        identity=loop_config["identity"],
        board=loop_config["board"],
        config_record=scrub(to_dict(cfg)),
        tracker=tracker,
        metric_buffer=MetricBuffer(tracker),
        validation=validation,
        terminations=TERMINATIONS,
    )


# -- the driver -------------------------------------------------------------------------------------------
class FinetuneRecipe:
    """validate -> setup -> run (train) -> outputs (finetuned.pt) -> cleanup, as ``clear.runs.recipe.run_stage``
    drives it."""

    name = "finetune"

    def __init__(self, config: FinetuneConfig, options: StageOptions | None = None):
        self.config = config
        self.options = options or StageOptions()
        self.owns_ray = False
        self.board = None
        self.tracker = Tracker(config.tracking)
        self.vla_extra: dict = {}
        self.vla_base_weights: str | None = None  # the folder of the VLA's base weights: learners load it too
        self.identity = ""
        self.stage: StageRun | None = None
        self.final: Path | None = None  # finetuned.pt, once run() exported it
        self.last_report: dict[str, float] = {}  # Ray Train's last report of this run ({}: reused)

    def identify(self) -> str:
        """Check the VLA checkpoint (before anything starts) and compute this run's identity from it."""
        from clear.data.shards import sha256_file
        from clear.models.acting import resolve_policy_config
        from clear.models.checkpoint import read_checkpoint
        from clear.models.vla_backbone import local_pretrained_folder

        cfg = self.config
        ensure_local(cfg.pretrain_checkpoint, cfg.runs_root)  # pretrained on another node: from the store
        payload = read_checkpoint(cfg.pretrain_checkpoint)
        image = [payload["config"]["image_height"], payload["config"]["image_width"]]
        if image != [cfg.env.image_height, cfg.env.image_width]:
            raise ConfigError(
                f"config key 'env.image_height/width': the VLA in {cfg.pretrain_checkpoint} expects "
                f"{image} images, the env renders {[cfg.env.image_height, cfg.env.image_width]}"
            )
        self.vla_extra = payload["extra"]
        base = local_pretrained_folder(payload["config"].get("preset", ""), payload["config"].get("pretrained_path"))
        self.vla_base_weights = str(base) if base is not None else None
        # phi's waypoint spacing is the VLA's own label setting; a disagreeing policy.* fails here, before work.
        cfg.policy = resolve_policy_config(cfg.policy, payload["config"], cfg.pretrain_checkpoint)
        self.identity = stage_identity(
            "finetune", cfg, {"pretrain_checkpoint": sha256_file(Path(cfg.pretrain_checkpoint))}
        )
        return self.identity

    def validate(self) -> str:
        probe_tracking(self.config.tracking)
        return self.identify()

    def label(self) -> str:
        """The MLflow run's name: what the run is ("finetune waypoint 8k seed 0")."""
        cfg = self.config
        n = cfg.total_samples
        samples = f"{n // 1024}k" if n >= 1024 and n % 1024 == 0 else str(n)
        return f"finetune {cfg.policy.action_space} {samples} seed {cfg.seed}"

    def tags(self) -> dict[str, str]:
        cfg = self.config
        return {
            "config_hash": config_hash(identity_config(cfg)),
            "action_space": cfg.policy.action_space,
            "scaling_point": str(cfg.scaling_point),
            "pretrain_checkpoint": cfg.pretrain_checkpoint,
            "pretrain_dataset_hash": str(self.vla_extra.get("dataset_hash", "")),
        }

    def learner_inputs(self) -> dict[str, str]:
        """What every learner reads, by config key: the VLA checkpoint and, for a LoRA one, the base
        weights its config names (``identify`` reads them from the checkpoint)."""
        inputs = {"pretrain_checkpoint": self.config.pretrain_checkpoint}
        if self.vla_base_weights:
            inputs["pretrain_checkpoint's model.pretrained_path"] = self.vla_base_weights
        return inputs

    def setup(self) -> None:
        cfg = self.config
        self.owns_ray = connect(cfg.cluster)
        # Learners on other nodes load the VLA and write Ray Train checkpoints under the stage folder.
        check_shared_storage({"runs_root": cfg.runs_root}, self.learner_inputs())
        if cfg.num_learners > 1 and cfg.preemption.enabled:
            from clear.rollout.preemption import start_rollout_board

            self.board = start_rollout_board()

    def run(self) -> None:
        cfg = self.config
        assert self.stage is not None
        loop_config = {"config": cfg, "run_id": self.tracker.run_id, "board": self.board, "identity": self.identity}
        result = fit_learner_group(train_loop_per_worker, loop_config, cfg.learner_group(), self.stage)
        self.last_report = dict(result.metrics or {})
        self.final = export_checkpoint_file(result, FINETUNED_FILE, self.stage.folder, "finetuning")
        self.tracker.log_artifact(self.final, artifact_path="checkpoints")

    def outputs(self) -> StageOutputs:
        assert self.final is not None
        return StageOutputs({"checkpoint": self.final})

    def cleanup(self) -> None:
        try:
            if self.board is not None:
                import ray

                ray.kill(self.board)
                self.board = None
        finally:
            if self.owns_ray:
                shutdown()


@stage_main
def main(argv: list[str] | None = None) -> Path:
    config, args = parse_stage_command(FinetuneConfig, DEFAULT_CONFIG, __doc__.splitlines()[0], argv, add_force_flag)
    result = run_stage(FinetuneRecipe(config, StageOptions(force=args.force)))
    final = result.outputs["checkpoint"]
    samples = int(result.metrics.get("samples", 0))
    print(f"finetune: checkpoint {final} after {samples} samples (MLflow run {result.mlflow_run_id})", file=sys.stderr)
    return final


if __name__ == "__main__":
    main()
