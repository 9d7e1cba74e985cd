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

import dataclasses
import logging
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import torch

from clear.cluster import ClusterConfig, connect, shutdown
from clear.cluster.learner_group import check_retention, export_checkpoint_file, fit_learner_group
from clear.config import ConfigError, check, config_hash, parse_stage_command, stage_main, to_dict, validate_section
from clear.envs.drive_env import DriveEnvConfig
from clear.eval.validation import TERMINATIONS, ValidationConfig
from clear.models.acting import PolicyConfig
from clear.models.policy_checkpoint import DRIVING_SETTINGS
from clear.rl.ppo import PPOConfig
from clear.rollout import SimPoolConfig
from clear.rollout.preemption import PreemptionConfig
from clear.rollout.stepper import CollectionConfig
from clear.runs.identity import identity_config, stage_identity
from clear.runs.job_paths import check_stage_paths, resolve_runs_root
from clear.runs.recipe import StageOutputs, add_force_flag, run_stage
from clear.runs.shared_storage import check_shared_storage
from clear.runs.stages import StageOptions, StageRun
from clear.runs.store import ensure_local, scrub
from clear.runs.tracking import MetricBuffer, Tracker, TrackingConfig, probe_tracking, resolve_tracking_uri

log = logging.getLogger("clear.finetune")

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "finetune.yaml"
FINETUNED_FILE = "finetuned.pt"
TRAIN_STATE_FILE = "train_state.pt"
# The paper's scaling ablation: (total samples, total batch, minibatch).
SCALING_LADDER = {"10M": (10_000_000, 1024, 256), "40M": (40_000_000, 4096, 1024), "100M": (100_000_000, 16384, 4096)}
# What the policy checkpoint stores of the env: the settings it refuses to drive without, and the suite
# it was trained on (for the record; evaluation drives other suites).
ENV_SETTINGS = (*DRIVING_SETTINGS, "suite")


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
        check_stage_paths(self)  # in a Ray job, relative outputs would land in Ray's temporary copy
        self.runs_root = resolve_runs_root(self.runs_root)
        self.tracking.tracking_uri = resolve_tracking_uri(self.tracking.tracking_uri)
        self.tracking.artifact_root = str(Path(self.tracking.artifact_root).resolve())


# -- per-update summaries --------------------------------------------------------------------------------
EPISODE_SUMS = (
    "episodes",
    "return",
    "length",
    "route_completion",
    "driving_score",
    "success",
    "collision_vehicle",
    "collision_layout",
    "speeding",
    *(f"ended_{reason}" for reason in TERMINATIONS),  # why training episodes end (shares once divided)
)


def episode_sums(episodes) -> list[float]:
    """Sums over the episodes that ended this update, in ``EPISODE_SUMS`` order (all-reduced later)."""
    sums = [0.0] * len(EPISODE_SUMS)
    for episode in episodes:
        m = episode.metrics
        infractions = m.get("infractions", {})
        values = (
            1.0,
            episode.episode_return,
            episode.length,
            m.get("route_completion", 0.0),
            m.get("driving_score", 0.0),
            float(m.get("success", False)),
            infractions.get("collision_vehicle", 0),
            infractions.get("collision_layout", 0),
            infractions.get("speeding", 0),
            *(float(m.get("termination") == reason) for reason in TERMINATIONS),
        )
        sums = [s + float(v) for s, v in zip(sums, values, strict=True)]
    return sums


def simulator_seconds(
    before: list[dict[str, float] | None], after: list[dict[str, float] | None]
) -> tuple[float, float]:
    """(stepping seconds, wall seconds) summed over actors between two ``pool.timing()`` calls.

    A restarted actor's counters start again from 0: its delta is then its new totals. An actor that
    was down at the second call (None) is left out of this update's figure.
    """
    busy = wall = 0.0
    for old, new in zip(before, after, strict=True):
        if new is None:
            continue
        if old is None or new["uptime_s"] < old["uptime_s"]:  # (re)started since the first call
            old = {"env_seconds": 0.0, "uptime_s": 0.0}
        busy += new["env_seconds"] - old["env_seconds"]
        wall += new["uptime_s"] - old["uptime_s"]
    return busy, wall


def rollout_diagnostics(agent, rollout, action_names: tuple[str, ...]) -> dict[str, float]:
    """What the diagnosis of a finetune run reads besides PPO's own numbers (issue #10).

    Per-step reward scale, the residuals the policy sampled (|a| per action dimension, in metres / m/s for
    the waypoint policy), the residual it would execute deterministically (|E[a]|, what evaluation and
    the validation drive act on), and the Beta concentration alpha + beta (how peaked the policy is).
    """
    batch = rollout.batch
    stats: dict[str, float] = {}
    rewards = rollout.rewards
    if rewards.numel():
        stats.update({"reward/step_mean": float(rewards.mean()), "reward/step_min": float(rewards.min())})
        if rewards.numel() > 1:
            stats["reward/step_std"] = float(rewards.std())
    if len(batch) == 0:
        return stats
    with torch.no_grad():
        dist = agent.distribution(batch.obs)
        mean_action = agent.low + (agent.high - agent.low) * dist.mean
        concentration = dist.concentration1 + dist.concentration0
    sampled = batch.actions.abs().mean(0)
    deterministic = mean_action.abs().mean(0)
    for i, name in enumerate(action_names):
        stats[f"policy/abs_action/{name}"] = float(sampled[i])
        stats[f"policy/abs_mean_action/{name}"] = float(deterministic[i])
        stats[f"policy/beta_concentration/{name}"] = float(concentration[:, i].mean())
    return stats


def to_mlflow(update: int, checkpoint_every: int, mlflow_checkpoint_every: int) -> bool:
    """Whether a checkpointing update's policy also goes to MLflow: every checkpoint at 1 (the last one
    included), at n the updates that are multiples of ``checkpoint_every * n``, none at 0."""
    if mlflow_checkpoint_every <= 1:
        return mlflow_checkpoint_every == 1
    return update % (checkpoint_every * mlflow_checkpoint_every) == 0


def initial_actor_critic(cfg: FinetuneConfig, feature_dim: int):
    """The actor-critic before training, its weights drawn from ``cfg.seed``.

    Seeded on its own stream: unseeded, two runs of one config and seed started from different
    policies (2026-12-17: validation DS 46.0 and 20.8 after 20,480 samples, results/rl_diagnosis.md).
    Every rank draws the same weights, and a restarted learner draws them again before its checkpoint
    replaces them.
    """
    from clear.models.acting import build_actor_critic
    from clear.rollout import derive_seed

    env = cfg.env
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(derive_seed(cfg.seed, 3, 0, 0))
        return build_actor_critic(
            cfg.policy, feature_dim, env.anchors_x, env.lateral_limit, (env.min_speed_command, env.max_speed_command)
        )


def action_names(action_space: str, anchors: int) -> tuple[str, ...]:
    if action_space == "control":
        return ("steer", "eta")
    return (*(f"dy{k + 1}" for k in range(anchors)), "dv")


# -- the learner worker (runs inside Ray Train) -------------------------------------------------------
def train_loop_per_worker(loop_config: dict) -> None:
    import ray.train
    import ray.train.torch
    import torch.distributed as dist

    from clear.envs import DriveEnvFactory
    from clear.eval.validation import drive_validation
    from clear.models.acting import FrozenVLAPolicy
    from clear.models.checkpoint import model_from_payload, read_checkpoint
    from clear.models.policy_checkpoint import save_policy_checkpoint
    from clear.rl.collector import RolloutSampler
    from clear.rl.ppo import learning_rate, ppo_update
    from clear.rollout import SimulatorPool, derive_seed
    from clear.rollout.preemption import StragglerCheck

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    cfg: FinetuneConfig = loop_config["config"]
    context = ray.train.get_context()
    rank, world = context.get_world_rank(), context.get_world_size()
    distributed = world > 1 and dist.is_available() and dist.is_initialized()
    device = ray.train.torch.get_device() if cfg.use_gpu else torch.device("cpu")

    ensure_local(cfg.pretrain_checkpoint, cfg.runs_root)  # an object-store runs_root: fetched on this node
    vla_payload = read_checkpoint(cfg.pretrain_checkpoint)  # read once: every policy checkpoint embeds it
    vla, tokenizer, _ = model_from_payload(vla_payload, cfg.pretrain_checkpoint, map_location=device)
    env = cfg.env
    agent = initial_actor_critic(cfg, vla.feature_dim).to(device)
    optimizer = torch.optim.Adam(agent.parameters(), lr=cfg.ppo.lr, eps=1e-5)
    counters = {"update": 0, "samples": 0, "env_steps": 0, "dropped_steps": 0, "lost_episodes": 0}
    checkpoint = ray.train.get_checkpoint()
    pending_metrics: list = []
    if checkpoint is not None:  # learner restart or resumed run: continue from the sample counter
        with checkpoint.as_directory() as folder:
            state = torch.load(Path(folder) / TRAIN_STATE_FILE, map_location="cpu", weights_only=True)
        if state.get("identity") != loop_config["identity"]:  # only a hand-copied folder gets here
            raise RuntimeError(
                f"the checkpoint in {folder} belongs to finetune {state.get('identity')}, not "
                f"{loop_config['identity']}: refusing to resume another run"
            )
        agent.load_state_dict(state["agent"])
        optimizer.load_state_dict(state["optimizer"])
        counters.update(state["counters"])
        pending_metrics = state.get("pending_metrics", [])
    ddp_agent = ray.train.torch.prepare_model(agent, move_to_device=False) if distributed else agent
    policy = FrozenVLAPolicy(vla, tokenizer, agent, cfg.policy, env.anchors_x)

    pool_config = dataclasses.replace(cfg.simulators, num_actors=cfg.simulators.num_actors // world)
    pool = SimulatorPool(pool_config, DriveEnvFactory(env), cfg.cluster.simulator_resource)
    tracker = Tracker(cfg.tracking, loop_config["run_id"]) if rank == 0 else None
    if tracker is not None:
        tracker.set_tag("rank0_node_id", ray.get_runtime_context().get_node_id())
        tracker.set_tag("simulator_node_ids", ",".join(sorted(set(pool.placement()))))
        tracker.set_tag("learner_torch_threads", str(torch.get_num_threads()))  # what rl_throughput reports
    # Metrics reach MLflow only with the checkpoint that covers them (a no-op on ranks other than 0):
    # every update's metrics are added to the buffer; a checkpointing update saves the buffer inside
    # its checkpoint ("pending_metrics") and flushes it once ray.train.report has uploaded that
    # checkpoint. Updates after the last checkpoint die with a killed learner and are redone, so they
    # are logged once; a resumed run replays its checkpoint's pending metrics, skipping steps MLflow
    # already holds (see MetricBuffer).
    metrics_buffer = MetricBuffer(tracker)
    metrics_buffer.replay(pending_metrics)

    def reduce_mean(x: torch.Tensor) -> torch.Tensor:  # used only when distributed
        x = x.clone()
        dist.all_reduce(x)
        return x / world

    # One id per learner-group attempt, shared by its ranks: keys the straggler board (see RolloutBoard).
    attempt = torch.randint(0, 2**62, (1,), generator=torch.Generator().manual_seed(time.time_ns() % 2**62))
    if distributed:
        dist.broadcast(attempt, src=0)

    names = action_names(cfg.policy.action_space, len(env.anchors_x))

    def validation_point() -> dict[str, float]:
        """The validation mini-suite's numbers now (rank 0 drives it; the other learners go on)."""
        began = time.perf_counter()
        point = drive_validation(policy, env, cfg.validation)
        point["val/seconds"] = time.perf_counter() - began
        log.info(
            "validation at %d samples: DS %.1f SR %.0f%% RC %.1f (%.0f s)",
            counters["samples"],
            point["val/driving_score"],
            point["val/success_rate"],
            point["val/route_completion"],
            point["val/seconds"],
        )
        return point

    try:
        if tracker is not None and cfg.validation.every_samples and counters["samples"] == 0:
            metrics_buffer.add(validation_point(), step=0)  # the curve starts at the untrained residual
        sampler = RolloutSampler(
            pool, policy, cfg.rollout_steps, cfg.rollout_groups, cfg.ppo.gamma, cfg.ppo.gae_lambda, cfg.collection
        )
        sampler.reset(derive_seed(cfg.seed, 0, rank, counters["update"]))
        started = time.perf_counter()
        samples_at_start = counters["samples"]
        while counters["samples"] < cfg.total_samples:
            update = counters["update"]
            torch.manual_seed(derive_seed(cfg.seed, 1, rank, update))  # action sampling
            generator = torch.Generator().manual_seed(derive_seed(cfg.seed, 2, rank, update))  # minibatches
            # The schedule runs over samples (the paper's budget unit), not update indices.
            optimizer.param_groups[0]["lr"] = learning_rate(cfg.ppo, counters["samples"], cfg.total_samples)
            check = StragglerCheck(
                loop_config["board"], cfg.preemption, world, cfg.rollout_steps, update, attempt=int(attempt)
            )
            # Simulator clocks at three points: rollout start, rollout end, PPO update end. Each
            # simulator's own clock (uptime) is the denominator, so a figure is the share of that
            # actor's wall time spent in env.step/reset over the interval the name says.
            timing_start = pool.timing()
            rollout = sampler.collect(check)
            check.finished()
            timing_rollout_end = pool.timing()
            update_began = time.perf_counter()
            stats = ppo_update(
                ddp_agent,
                optimizer,
                rollout.batch,
                cfg.ppo,
                world_size=world,
                generator=generator,
                reduce_mean=reduce_mean if distributed else None,
                allow_partial=True,
            )
            update_seconds = time.perf_counter() - update_began
            busy_rollout, wall_rollout = simulator_seconds(timing_start, timing_rollout_end)
            busy_loop, wall_loop = simulator_seconds(timing_start, pool.timing())

            totals = torch.tensor(
                [
                    len(rollout.batch),
                    rollout.env_steps,
                    rollout.dropped_steps,
                    rollout.lost_episodes,
                    float(rollout.preempted),
                    busy_rollout,
                    wall_rollout,
                    busy_loop,
                    wall_loop,
                    *episode_sums(rollout.episodes),
                ],
                dtype=torch.float64,
            )
            if distributed:
                dist.all_reduce(totals)
            (valid, env_steps, dropped, lost, preempted, busy_rollout, wall_rollout, busy_loop, wall_loop), episodes = (
                totals[:9].tolist(),
                dict(zip(EPISODE_SUMS, totals[9:].tolist(), strict=True)),
            )
            counters.update(
                update=update + 1,
                samples=counters["samples"] + int(valid),
                env_steps=counters["env_steps"] + int(env_steps),
                dropped_steps=counters["dropped_steps"] + int(dropped),
                lost_episodes=counters["lost_episodes"] + int(lost),
            )
            elapsed = time.perf_counter() - started
            metrics = {f"ppo/{k}": v for k, v in stats.items()}
            metrics.update(rollout_diagnostics(agent, rollout, names))  # rank 0's rollout (not all-reduced)
            metrics.update(
                {
                    "samples": counters["samples"],
                    "update": counters["update"],
                    "env_steps": counters["env_steps"],
                    "dropped_steps": counters["dropped_steps"],
                    "lost_episodes": counters["lost_episodes"],
                    "preempted_learners": preempted,
                    "sps": (counters["samples"] - samples_at_start) / elapsed,
                    "rollout_sps": valid / max(rollout.seconds, 1e-9),
                    "rollout_seconds": rollout.seconds,
                    "update_seconds": update_seconds,
                    "vla_seconds": rollout.encode_seconds,
                    "vla_cpu_seconds": rollout.encode_cpu_seconds,  # < vla_seconds: the VLA waited for a core
                    # Share of simulator wall time spent in env.step/reset from rollout start to
                    # the end of this update's PPO step (the simulators idle during the update):
                    "sim_utilization_incl_update": busy_loop / wall_loop if wall_loop else 0.0,
                    # ... and from rollout start to rollout end only (the update left out).
                    "sim_utilization_rollout": busy_rollout / wall_rollout if wall_rollout else 0.0,
                    # Wall time from the training loop's start to this update's end (logging and
                    # checkpointing of earlier updates included): rates over any span of updates.
                    "elapsed_seconds": elapsed,
                }
            )
            if episodes["episodes"]:
                n = episodes.pop("episodes")
                metrics["episodes"] = n
                metrics.update({f"episode/{k}": v / n for k, v in episodes.items()})
            last = counters["samples"] >= cfg.total_samples
            samples_before = counters["samples"] - int(valid)
            if tracker is not None and cfg.validation.every_samples:
                if cfg.validation.due(samples_before, counters["samples"]) or last:
                    metrics.update(validation_point())
            saved = None
            metrics_buffer.add(metrics, step=counters["samples"])
            with tempfile.TemporaryDirectory() as folder:
                if tracker is not None:  # rank 0
                    log.info(
                        "update %d samples %d sps %.1f return %.3f DS %.1f RC %.1f sim_util (incl. update) %.2f "
                        "lost episodes %d dropped steps %d",
                        counters["update"],
                        counters["samples"],
                        metrics["sps"],
                        metrics.get("episode/return", float("nan")),
                        metrics.get("episode/driving_score", float("nan")),
                        metrics.get("episode/route_completion", float("nan")),
                        metrics["sim_utilization_incl_update"],
                        counters["lost_episodes"],
                        counters["dropped_steps"],
                    )
                    if last or counters["update"] % cfg.checkpoint_every == 0:
                        torch.save(
                            {
                                "agent": {k: v.detach().cpu() for k, v in agent.state_dict().items()},
                                "optimizer": optimizer.state_dict(),
                                "counters": dict(counters),
                                "config": scrub(to_dict(cfg)),
                                "identity": loop_config["identity"],
                                "pending_metrics": metrics_buffer.pending(),
                            },
                            Path(folder) / TRAIN_STATE_FILE,
                        )
                        save_policy_checkpoint(
                            Path(folder) / FINETUNED_FILE,
                            agent,
                            cfg.policy,
                            {k: getattr(env, k) for k in ENV_SETTINGS},
                            vla_payload,
                            extra={k: int(v) for k, v in counters.items()},
                        )
                        if to_mlflow(counters["update"], cfg.checkpoint_every, cfg.mlflow_checkpoint_every):
                            tracker.log_artifact(
                                Path(folder) / FINETUNED_FILE,
                                artifact_path=f"checkpoints/update_{counters['update']:06d}",
                            )
                        saved = ray.train.Checkpoint.from_directory(folder)
                ray.train.report({k: float(v) for k, v in metrics.items()}, checkpoint=saved)
            if saved is not None:
                metrics_buffer.flush()  # the checkpoint covering these updates is uploaded: now MLflow gets them
    finally:
        pool.close()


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
        from clear.models.vla import local_pretrained_folder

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
        storage_path, storage_filesystem = self.stage.train_storage()  # ray_train/: the folder's, or the store's
        result = fit_learner_group(
            train_loop_per_worker,
            {"config": cfg, "run_id": self.tracker.run_id, "board": self.board, "identity": self.identity},
            num_workers=cfg.num_learners,
            use_gpu=cfg.use_gpu,
            cpus_per_worker=cfg.cpus_per_learner,
            learner_resource=cfg.cluster.learner_resource,
            run_name=self.stage.run_name,  # identity-derived: another config never resumes this run
            storage_path=storage_path,
            storage_filesystem=storage_filesystem,
            max_failures=cfg.max_failures,
            keep_checkpoints=cfg.keep_checkpoints,
        )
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
