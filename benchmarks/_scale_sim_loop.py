"""scale_sim's learner loop: each Ray Train worker's slice of the pool, the sampler in one collection mode,
and DDP PPO updates; returns the rank's measurements.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from _scale_sim_env import FEATURES, ImageStatsPolicy, LatencyEnvFactory

from clear.benchmarking import busy_share, machine_cpu


def _busy(before: list[dict], after: list[dict]) -> list[tuple[float, float, float]]:
    """(steps, env seconds, resets) of each actor over a window, from ``pool.timing()``."""
    return [
        (a["steps"] - b["steps"], a["env_seconds"] - b["env_seconds"], a["resets"] - b["resets"])
        for b, a in zip(before, after, strict=True)
    ]


def learner_loop(config: dict) -> None:
    """One Ray Train worker: ``drive`` with DDP, rank 0 hands the summary over in a file."""
    import ray.train
    import ray.train.torch
    import torch.distributed as dist

    context = ray.train.get_context()
    rank, world = context.get_world_rank(), context.get_world_size()
    wrap = (lambda agent: ray.train.torch.prepare_model(agent, move_to_device=False)) if world > 1 else None
    summary = drive(config, rank, world, wrap, dist.all_reduce if world > 1 else None)
    if rank == 0:  # Ray Train V2 keeps metrics only next to checkpoints: hand them over in a file
        Path(config["result_path"]).write_text(json.dumps(summary))
    ray.train.report(summary)


def drive(config: dict, rank: int, world: int, wrap=None, all_reduce=None) -> dict:
    """This learner's share: its pool slice, a warm-up rollout, then ``rollouts`` x (rollout + PPO update)."""
    import torch
    import torch.distributed as dist

    from clear.models.actor_critic import MLPActorCritic
    from clear.rl import PPOConfig, ppo_update
    from clear.rl.collector import RolloutSampler
    from clear.rl.ppo import all_reduce_mean
    from clear.rollout import SimPoolConfig, SimulatorPool
    from clear.rollout.stepper import CollectionConfig

    torch.manual_seed(rank)
    actors = config["actors"] // world
    per_actor = config["envs_per_actor"]
    pool = SimulatorPool(
        SimPoolConfig(
            num_actors=actors,
            envs_per_actor=per_actor,
            groups_per_actor=per_actor,  # one call per env; an actor's calls run concurrently (parallel_envs)
            parallel_envs=per_actor > 1,
            num_cpus_per_actor=0,
            step_timeout_s=120,
            restart_timeout_s=300,
        ),
        LatencyEnvFactory(config["shape"], config["latency"]),
    )
    agent = MLPActorCritic(FEATURES, 2)
    ddp_agent = wrap(agent) if wrap is not None else agent
    optimizer = torch.optim.Adam(agent.parameters(), lr=3e-4, eps=1e-5)
    sampler = RolloutSampler(
        pool,
        ImageStatsPolicy(agent),
        config["steps"],
        rollout_groups=2,
        collection=CollectionConfig(
            config["mode"], ready_envs=config["ready_envs"], ready_wait_s=config["ready_wait_s"]
        ),
    )
    batch = config["steps"] * config["actors"] * per_actor
    ppo = PPOConfig(total_batch=batch, minibatch=batch // 4)
    try:
        sampler.reset(seed=rank)
        sampler.collect()  # warm-up: first calls into fresh actor processes
        totals = np.zeros(7)
        busy_in_rollouts = 0.0  # simulator seconds inside env.step/reset during the measured rollouts
        timing_before = pool.timing()
        began, cpu_before = time.perf_counter(), machine_cpu()
        for _ in range(config["rollouts"]):
            window = pool.timing()
            rollout = sampler.collect()
            busy_in_rollouts += sum(env_s for _, env_s, _ in _busy(window, pool.timing()))
            t0 = time.perf_counter()
            ppo_update(
                ddp_agent,
                optimizer,
                rollout.batch,
                ppo,
                world_size=world,
                allow_partial=True,
                reduce_mean=all_reduce_mean if world > 1 else None,
            )
            totals[:7] += [
                rollout.env_steps,
                rollout.seconds,
                rollout.wait_seconds,
                rollout.act_seconds,
                rollout.encode_seconds,
                time.perf_counter() - t0,
                len(rollout.episodes),
            ]
        loop = time.perf_counter() - began
        cpu_busy = busy_share(cpu_before, machine_cpu())  # the whole machine: every learner, actor and Ray
        actor_windows = _busy(timing_before, pool.timing())
        # An actor's env seconds sum over its envs, which step concurrently: its rate is envs x steps / env_s.
        ideal = sum(per_actor * steps / env_s for steps, env_s, _ in actor_windows if env_s > 0)
        busy = [sum(x[i] for x in actor_windows) for i in range(3)]
        simulators = actors * per_actor
        # Share of simulator time busy: inside the measured rollouts, and over the whole loop (update included).
        utilization = [busy_in_rollouts / (simulators * totals[1]), busy[1] / (simulators * loop)]
        stats = torch.tensor([*totals, loop, ideal, *busy, *utilization], dtype=torch.float64)
        maxima = stats.clone()
        if all_reduce is not None:
            all_reduce(stats)  # sums
            all_reduce(maxima, op=dist.ReduceOp.MAX)
        steps, rollout_s_sum, wait_s, act_s, encode_s, update_s, episodes, _, ideal, _, env_s, resets, *_ = (
            stats.tolist()
        )
        util_rollout, util_loop = (stats[12:14] / world).tolist()  # means over learners
        summary = {
            "env_steps": steps,
            "rollout_seconds_max": maxima[1].item() / config["rollouts"],
            "loop_seconds_max": maxima[7].item(),
            "wait_share": wait_s / rollout_s_sum,
            "act_share": act_s / rollout_s_sum,
            "encode_share": encode_s / rollout_s_sum,
            "update_seconds_mean": update_s / world / config["rollouts"],
            "episodes_ended": episodes,
            "resets": resets,
            "ideal_steps_per_s": ideal,
            "mean_env_ms_per_step": 1000 * env_s / steps,
            "actors_per_learner": float(actors),
            "sim_utilization_rollout": util_rollout,
            "sim_utilization_incl_update": util_loop,
            "machine_cpu_busy": cpu_busy,
        }
        return summary
    finally:
        pool.close()
