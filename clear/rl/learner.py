"""One DD-PPO learner of the finetune stage, top to bottom: collect -> GAE -> update -> validate -> log -> checkpoint.

CleanRL's ``ppo_continuous_action.py`` loop, on the paper's heterogeneous pipeline. Ray Train runs
``run_learner`` on every rank of the learner group (``pipelines/finetune.py``'s worker function wires it):
- setup: the frozen VLA from the pretrain checkpoint, the actor-critic drawn from the seed, Adam, and, on
  a learner restart or a resumed run, the latest Ray Train checkpoint (policy, optimizer, counters);
  this rank's slice of the simulators (``SimulatorPool``) and its double-buffered ``RolloutSampler``;
- per update: RNG streams from (seed, rank, update) -> collect T steps per env (the sampler computes GAE
  per lane as it finishes; a straggler may be preempted) -> ``ppo_update`` (DDP all-reduces gradients) ->
  all-reduce the counters and episode sums -> on rank 0: validate when due, log, and every
  ``checkpoint_every`` updates (and the last) write a checkpoint -> ``ray.train.report``.
The loop stops once ``total_samples`` valid samples are trained on (dropped steps do not count).

Injected by the pipeline, because they live above ``clear.rl`` (which imports neither ``clear.runs`` nor
``clear.eval``): ``tracker`` (rank 0's MLflow run: tags and policy files; ``clear.runs.tracking.Tracker``),
``metric_buffer`` (per-update metrics held back until the checkpoint that covers them reaches storage;
``clear.runs.tracking.MetricBuffer``), ``validation`` (the validation mini-suite's drive and schedule;
``clear.eval.validation``), ``terminations`` (why an episode can end: the ``episode/ended_*`` shares) and
``config_record`` (the stage config as plain data, secrets scrubbed, kept in every checkpoint).
Ray Train's own API (context, checkpoints, ``report``, ``prepare_model``) is used directly.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import torch
import torch.distributed as dist

from clear.cluster import ClusterConfig
from clear.cluster.learner_group import resume_state
from clear.envs import DriveEnvFactory
from clear.envs.drive_env import DriveEnvConfig
from clear.models.acting import FrozenVLAPolicy, PolicyConfig, build_actor_critic
from clear.models.checkpoint import model_from_payload, read_checkpoint
from clear.models.policy_checkpoint import DRIVING_SETTINGS, save_policy_checkpoint
from clear.rl.collector import RolloutSampler
from clear.rl.learner_metrics import (
    action_names,
    episode_sum_names,
    episode_sums,
    rollout_diagnostics,
    simulator_seconds,
)
from clear.rl.ppo import PPOConfig, learning_rate, ppo_update
from clear.rollout import SimPoolConfig, SimulatorPool, derive_seed
from clear.rollout.preemption import PreemptionConfig, StragglerCheck
from clear.rollout.stepper import CollectionConfig

log = logging.getLogger("clear.finetune")  # the stage's logger: the learner's lines are the stage's

# A Ray Train checkpoint of the learner holds these two files.
FINETUNED_FILE = "finetuned.pt"  # the policy checkpoint (policy + frozen VLA): the stage's output
TRAIN_STATE_FILE = "train_state.pt"  # what a restarted learner resumes from: optimizer, counters, metrics
# What the policy checkpoint stores of the env: the settings it refuses to drive without, and the suite
# it was trained on (for the record; evaluation drives other suites).
ENV_SETTINGS = (*DRIVING_SETTINGS, "suite")


class FinetuneSettings(Protocol):
    """What the loop reads of the stage config (``pipelines.finetune.FinetuneConfig`` is one)."""

    pretrain_checkpoint: str  # an absolute path on this node
    total_samples: int
    use_gpu: bool
    checkpoint_every: int
    mlflow_checkpoint_every: int
    rollout_groups: int
    seed: int
    ppo: PPOConfig
    policy: PolicyConfig
    env: DriveEnvConfig
    simulators: SimPoolConfig  # the whole group's: each learner drives num_actors / world_size of them
    preemption: PreemptionConfig
    collection: CollectionConfig
    cluster: ClusterConfig

    @property
    def rollout_steps(self) -> int: ...


class RunTracker(Protocol):
    """Rank 0's experiment run (``clear.runs.tracking.Tracker``)."""

    def set_tag(self, key: str, value: str) -> None: ...

    def log_artifact(self, path: str | os.PathLike, artifact_path: str | None = None) -> None: ...


class MetricSink(Protocol):
    """Per-update metrics held back until a checkpoint covers them (``clear.runs.tracking.MetricBuffer``)."""

    def add(self, metrics: Mapping[str, float], step: int) -> None: ...

    def pending(self) -> list[dict[str, Any]]: ...

    def replay(self, entries: Sequence[Mapping[str, Any]]) -> None: ...

    def flush(self) -> None: ...


@dataclass
class Validation:
    """The validation mini-suite during training (``clear.eval.validation``, handed in by the pipeline)."""

    drive: Callable[[FrozenVLAPolicy], dict[str, float]]  # val/* metrics of one deterministic drive
    due: Callable[[int, int], bool]  # whether an update that took the counter from a to b ends a period


def initial_actor_critic(cfg: FinetuneSettings, feature_dim: int):
    """The actor-critic before training, its weights drawn from ``cfg.seed``.

    Seeded on its own stream: unseeded, two runs of one config and seed started from different
    policies (2026-12-17: validation DS 46.0 and 20.8 after 20,480 samples, results/rl_diagnosis.md).
    Every rank draws the same weights, and a restarted learner draws them again before its checkpoint
    replaces them.
    """
    env = cfg.env
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(derive_seed(cfg.seed, 3, 0, 0))
        return build_actor_critic(
            cfg.policy, feature_dim, env.anchors_x, env.lateral_limit, (env.min_speed_command, env.max_speed_command)
        )


def to_mlflow(update: int, checkpoint_every: int, mlflow_checkpoint_every: int) -> bool:
    """Whether a checkpointing update's policy also goes to MLflow: every checkpoint at 1 (the last one
    included), at n the updates that are multiples of ``checkpoint_every * n``, none at 0."""
    if mlflow_checkpoint_every <= 1:
        return mlflow_checkpoint_every == 1
    return update % (checkpoint_every * mlflow_checkpoint_every) == 0


def run_learner(
    cfg: FinetuneSettings,
    *,
    identity: str,
    board: Any,
    config_record: dict,
    tracker: RunTracker | None,
    metric_buffer: MetricSink,
    validation: Validation | None,
    terminations: Sequence[str],
) -> None:
    """Train this rank's share until ``cfg.total_samples``; ``tracker`` is given on rank 0 only.

    ``identity``: the stage identity, kept in every checkpoint (a checkpoint of another identity is
    refused). ``board``: the straggler board (``clear.rollout.preemption``), or None.
    """
    # Imported here: Ray Train (seconds to import) is for learner processes, not for the driver that
    # imports this module for its file names.
    import ray.train
    import ray.train.torch

    context = ray.train.get_context()
    rank, world = context.get_world_rank(), context.get_world_size()
    distributed = world > 1 and dist.is_available() and dist.is_initialized()
    device = ray.train.torch.get_device() if cfg.use_gpu else torch.device("cpu")

    # -- setup: the frozen VLA, the actor-critic and its optimizer, resumed from a checkpoint if any -------
    vla_payload = read_checkpoint(cfg.pretrain_checkpoint)  # read once: every policy checkpoint embeds it
    vla, tokenizer, _ = model_from_payload(vla_payload, cfg.pretrain_checkpoint, map_location=device)
    env = cfg.env
    agent = initial_actor_critic(cfg, vla.feature_dim).to(device)
    optimizer = torch.optim.Adam(agent.parameters(), lr=cfg.ppo.lr, eps=1e-5)
    counters = {"update": 0, "samples": 0, "env_steps": 0, "dropped_steps": 0, "lost_episodes": 0}
    pending_metrics: list = []
    state = resume_state(TRAIN_STATE_FILE, identity, "finetune")
    if state is not None:  # learner restart or resumed run: continue from the sample counter
        agent.load_state_dict(state["agent"])
        optimizer.load_state_dict(state["optimizer"])
        counters.update(state["counters"])
        pending_metrics = state.get("pending_metrics", [])
    ddp_agent = ray.train.torch.prepare_model(agent, move_to_device=False) if distributed else agent
    policy = FrozenVLAPolicy(vla, tokenizer, agent, cfg.policy, env.anchors_x)

    # -- this learner's slice of the simulators ------------------------------------------------------------
    pool_config = dataclasses.replace(cfg.simulators, num_actors=cfg.simulators.num_actors // world)
    pool = SimulatorPool(pool_config, DriveEnvFactory(env), cfg.cluster.simulator_resource)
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
    metric_buffer.replay(pending_metrics)

    def reduce_mean(x: torch.Tensor) -> torch.Tensor:  # used only when distributed
        x = x.clone()
        dist.all_reduce(x)
        return x / world

    # One id per learner-group attempt, shared by its ranks: keys the straggler board (see RolloutBoard).
    attempt = torch.randint(0, 2**62, (1,), generator=torch.Generator().manual_seed(time.time_ns() % 2**62))
    if distributed:
        dist.broadcast(attempt, src=0)

    names = action_names(cfg.policy.action_space, len(env.anchors_x))
    sum_names = episode_sum_names(terminations)

    def validation_point() -> dict[str, float]:
        """The validation mini-suite's numbers now (rank 0 drives it; the other learners go on)."""
        assert validation is not None
        began = time.perf_counter()
        point = validation.drive(policy)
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
        if tracker is not None and validation is not None and counters["samples"] == 0:
            metric_buffer.add(validation_point(), step=0)  # the curve starts at the untrained residual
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
            check = StragglerCheck(board, cfg.preemption, world, cfg.rollout_steps, update, attempt=int(attempt))

            # -- collect T steps per env; GAE: the sampler computes advantages and returns per lane -------
            # Simulator clocks at three points: rollout start, rollout end, PPO update end. Each
            # simulator's own clock (uptime) is the denominator, so a figure is the share of that
            # actor's wall time spent in env.step/reset over the interval the name says.
            timing_start = pool.timing()
            rollout = sampler.collect(check)
            check.finished()
            timing_rollout_end = pool.timing()

            # -- update ------------------------------------------------------------------------------------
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

            # -- counters and episode sums over the group ----------------------------------------------------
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
                    *episode_sums(rollout.episodes, terminations),
                ],
                dtype=torch.float64,
            )
            if distributed:
                dist.all_reduce(totals)
            (valid, env_steps, dropped, lost, preempted, busy_rollout, wall_rollout, busy_loop, wall_loop), episodes = (
                totals[:9].tolist(),
                dict(zip(sum_names, totals[9:].tolist(), strict=True)),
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

            # -- validate (rank 0, when a validation period ends, and after the last update) ---------------
            last = counters["samples"] >= cfg.total_samples
            samples_before = counters["samples"] - int(valid)
            if tracker is not None and validation is not None:
                if validation.due(samples_before, counters["samples"]) or last:
                    metrics.update(validation_point())

            # -- log and checkpoint (rank 0), then report to Ray Train (every rank) --------------------------
            saved = None
            metric_buffer.add(metrics, step=counters["samples"])
            with tempfile.TemporaryDirectory() as folder:
                if tracker is not None:  # rank 0
                    log_update(counters, metrics)
                    if last or counters["update"] % cfg.checkpoint_every == 0:
                        torch.save(
                            {
                                "agent": {k: v.detach().cpu() for k, v in agent.state_dict().items()},
                                "optimizer": optimizer.state_dict(),
                                "counters": dict(counters),
                                "config": config_record,
                                "identity": identity,
                                "pending_metrics": metric_buffer.pending(),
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
                metric_buffer.flush()  # the checkpoint covering these updates is uploaded: now MLflow gets them
    finally:
        pool.close()


def log_update(counters: Mapping[str, int], metrics: Mapping[str, float]) -> None:
    """Rank 0's one line per update."""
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
