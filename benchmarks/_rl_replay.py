"""rl_throughput's pieces: the finetune stage config and policy, a recorded rollout trace, its replay on raw
envs (the same work without the policy), and the VLA / PPO core cost per sample.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
import torch
from _finetune_runs import bench_finetune_config

from clear.benchmarking import core_seconds
from clear.rl.buffer import Batch
from clear.rollout.sim_host import derive_seed
from pipelines.finetune import FinetuneConfig


def stage_config(checkpoint: Path, actors: int, samples: int, root: Path, extra: list[str]) -> FinetuneConfig:
    overrides = [f"simulators.num_actors={actors}", *extra]
    if actors > 1:  # 2 CPUs locally: the learner takes one, the simulator actors share the other
        overrides.append(f"simulators.num_cpus_per_actor={1 / actors}")
    return bench_finetune_config(checkpoint, root, f"bench_{actors}", samples, overrides)


def build_policy(config: FinetuneConfig):
    """The stage's acting policy, built as ``clear.rl.learner.run_learner`` builds it."""
    from clear.models.acting import FrozenVLAPolicy, build_actor_critic
    from clear.models.checkpoint import model_from_payload, read_checkpoint

    vla, tokenizer, _ = model_from_payload(read_checkpoint(config.pretrain_checkpoint), config.pretrain_checkpoint)
    env = config.env
    agent = build_actor_critic(
        config.policy, vla.feature_dim, env.anchors_x, env.lateral_limit, (env.min_speed_command, env.max_speed_command)
    )
    return FrozenVLAPolicy(vla, tokenizer, agent, config.policy, env.anchors_x), agent


def first_reset_seed(config: FinetuneConfig) -> int:
    return derive_seed(config.seed, 0, 0, 0)  # the stage's sampler.reset seed: (seed, 0, rank 0, update 0)


def record_trace(config: FinetuneConfig, policy, steps_per_env: int) -> dict:
    """The policy drives the stage's envs in-process; returns per-env commands and what it saw."""
    from clear.envs import DriveEnvFactory
    from clear.rollout.sim_host import SimulatorHost

    n = config.simulators.num_actors * config.simulators.envs_per_actor
    host = SimulatorHost(DriveEnvFactory(config.env), list(range(n)))
    seed = first_reset_seed(config)
    obs = [o for o, _ in host.reset([derive_seed(seed, g) for g in range(n)])]
    commands, rows, observations = [], [], list(obs)
    torch.manual_seed(config.seed)
    for _ in range(steps_per_env):
        with torch.no_grad():
            features = policy.encode(obs)
            actions, logprobs, values = policy.act(features)
            env_actions = policy.env_actions(features, actions)
        commands.append(np.stack(env_actions))
        rows.append((features, actions, logprobs, values))
        obs = [result[0] for result in host.step(env_actions)]
    batch = Batch(
        obs={k: torch.cat([r[0][k] for r in rows]) for k in rows[0][0]},
        actions=torch.cat([r[1] for r in rows]),
        logprobs=torch.cat([r[2] for r in rows]),
        values=torch.cat([r[3] for r in rows]),
        advantages=torch.randn(len(rows) * n),
        returns=torch.cat([r[3] for r in rows]) + torch.randn(len(rows) * n),
    )
    return {
        "commands": np.stack(commands, axis=1),
        "seed": seed,
        "resets": host.timing()["resets"] - n,
        "observations": observations,
        "batch": batch,
    }


def _replay_worker(args: tuple) -> dict:
    env_config, env_indices, seed, commands = args
    from clear.envs import DriveEnvFactory
    from clear.rollout.sim_host import SimulatorHost

    host = SimulatorHost(DriveEnvFactory(env_config), env_indices)
    host.reset([derive_seed(seed, g) for g in env_indices])
    before, cpu, started = host.timing(), core_seconds(), time.perf_counter()
    for t in range(commands.shape[1]):
        host.step(list(commands[:, t]))
    wall, cpu, after = time.perf_counter() - started, core_seconds() - cpu, host.timing()
    return {
        "steps": after["steps"] - before["steps"],
        "resets": after["resets"] - before["resets"],
        "wall_s": wall,
        "core_s": cpu,
    }


def replay(config: FinetuneConfig, trace: dict) -> dict:
    """One bare process per simulator actor, each replaying its envs' commands from the same seeds."""
    actors, k = config.simulators.num_actors, config.simulators.envs_per_actor
    jobs = [
        (config.env, list(range(a * k, (a + 1) * k)), trace["seed"], trace["commands"][a * k : (a + 1) * k])
        for a in range(actors)
    ]
    with mp.get_context("spawn").Pool(actors) as pool:
        units = pool.map(_replay_worker, jobs)
        pool.close()  # workers leave on their sentinel; the with's terminate() then has nothing to kill
        pool.join()
    steps = sum(u["steps"] for u in units)
    return {
        "processes": actors,
        "envs": actors * k,
        "steps": steps,
        "resets": sum(u["resets"] for u in units),
        "steps_per_s": sum(u["steps"] / u["wall_s"] for u in units),
        "env_core_s_per_step": sum(u["core_s"] for u in units) / steps,
    }


def vla_core_s_per_sample(policy, observations: list, batch: int, seconds: float) -> float:
    obs = (observations * (batch // len(observations) + 1))[:batch]
    policy.encode(obs)  # warm-up
    calls, cpu, started = 0, core_seconds(), time.perf_counter()
    while time.perf_counter() - started < seconds or calls < 3:
        policy.encode(obs)
        calls += 1
    return (core_seconds() - cpu) / (calls * batch)


def ppo_core_s_per_sample(agent, batch: Batch, ppo, repeats: int) -> tuple[float, float]:
    """(core-s per sample, wall s per update) of ``ppo_update`` on ``ppo.total_batch`` rows of ``batch``."""
    from clear.rl import ppo_update

    rows = torch.arange(ppo.total_batch) % len(batch)
    batch = batch[rows]
    optimizer = torch.optim.Adam(agent.parameters(), lr=ppo.lr, eps=1e-5)
    ppo_update(agent, optimizer, batch, ppo)  # warm-up
    cpu, started = core_seconds(), time.perf_counter()
    for _ in range(repeats):
        ppo_update(agent, optimizer, batch, ppo)
    return (core_seconds() - cpu) / (repeats * ppo.total_batch), (time.perf_counter() - started) / repeats
