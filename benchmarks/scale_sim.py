"""The finetune orchestration at paper scale, simulated: 64 simulator actors with a CARLA-like step time.

Each simulator actor hosts one ``SleepEnv``, whose step sleeps ``--step-ms`` (default 50 ms, about a
CARLA step at 20 Hz; no CPU used). A learner group of ``--learners`` Ray Train workers on this machine
drives them with the real finetune pieces: its slice of a ``SimulatorPool`` (64 / learners actors,
placed by the ``sim`` tag), the double-buffered ``RolloutSampler`` (2 alternating groups), a small MLP
actor-critic, and DDP PPO updates (gloo). The VLA is left out: its cost lands on the learner GPUs at
scale and is measured by ``vla_throughput.py``.

Prints ONE JSON object with one entry per ``--actors`` count (default 16 and the paper's 64): achieved
env steps/s during rollouts and end to end (rollouts + updates), the ideal actors x 1000 / step_ms, their
ratio (target >= 0.9 at 64) and the learners' time split. On a machine with few cores the simulator
processes' own per-call work (Ray task execution, pickling) competes with the learners for CPU; on
the real cluster the simulators have their own nodes.

    .venv/bin/python benchmarks/scale_sim.py [--actors 16 64] [--learners 2] [--step-ms 50] [--steps 64] [--rollouts 2]
"""

from __future__ import annotations

import os

os.environ.setdefault("RAY_AUTH_MODE", "disabled")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import ray  # noqa: E402
from gymnasium import spaces  # noqa: E402


class SleepEnv(gym.Env):
    """A simulator stand-in: each step takes ``step_s`` of wall time and no CPU."""

    def __init__(self, step_s: float, horizon: int = 400):
        self.step_s, self.horizon, self._t = step_s, horizon, 0
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(8,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        return np.zeros(8, dtype=np.float32), {}

    def step(self, action):
        time.sleep(self.step_s)
        self._t += 1
        obs = np.full(8, self._t / self.horizon, dtype=np.float32)
        return obs, float(-np.square(action).sum()), False, self._t >= self.horizon, {}


class SleepEnvFactory:
    def __init__(self, step_s: float):
        self.step_s = step_s

    def __call__(self, index: int) -> gym.Env:
        return SleepEnv(self.step_s)


def learner_loop(config: dict) -> None:
    import ray.train
    import ray.train.torch
    import torch
    import torch.distributed as dist

    from clear.models.acting import VectorPolicy
    from clear.platform import SimPoolConfig, SimulatorPool
    from clear.platform.sampler import RolloutSampler
    from clear.rl import MLPActorCritic, PPOConfig, ppo_update

    context = ray.train.get_context()
    rank, world = context.get_world_rank(), context.get_world_size()
    torch.manual_seed(rank)
    actors = config["actors"] // world
    pool = SimulatorPool(SimPoolConfig(num_actors=actors, envs_per_actor=1, groups_per_actor=1,
                                       num_cpus_per_actor=0, step_timeout_s=120, restart_timeout_s=300),
                         SleepEnvFactory(config["step_ms"] / 1000))
    agent = MLPActorCritic(8, 2)
    ddp_agent = ray.train.torch.prepare_model(agent, move_to_device=False) if world > 1 else agent
    optimizer = torch.optim.Adam(agent.parameters(), lr=3e-4, eps=1e-5)
    sampler = RolloutSampler(pool, VectorPolicy(agent, -np.ones(2), np.ones(2)), config["steps"], rollout_groups=2)
    ppo = PPOConfig(total_batch=config["steps"] * config["actors"], minibatch=config["steps"] * config["actors"] // 4)
    try:
        sampler.reset(seed=rank)
        sampler.collect()  # warm-up: first calls into fresh actor processes
        totals = np.zeros(6)
        began = time.perf_counter()
        for _ in range(config["rollouts"]):
            rollout = sampler.collect()
            t0 = time.perf_counter()
            ppo_update(ddp_agent, optimizer, rollout.batch, ppo, world_size=world, allow_partial=True)
            totals += [rollout.env_steps, rollout.seconds, rollout.wait_seconds, rollout.act_seconds,
                       rollout.encode_seconds, time.perf_counter() - t0]
        loop = time.perf_counter() - began
        stats = torch.tensor([*totals, loop], dtype=torch.float64)
        maxima = stats.clone()
        if world > 1:
            dist.all_reduce(stats)  # sums
            dist.all_reduce(maxima, op=dist.ReduceOp.MAX)
        steps, rollout_s_sum, wait_s, act_s, encode_s, update_s, _ = stats.tolist()
        summary = {"env_steps": steps, "rollout_seconds_max": maxima[1].item() / config["rollouts"],
                          "loop_seconds_max": maxima[6].item(), "wait_share": wait_s / rollout_s_sum,
                          "act_share": act_s / rollout_s_sum, "encode_share": encode_s / rollout_s_sum,
                          "update_seconds_mean": update_s / world / config["rollouts"],
                   "actors_per_learner": float(actors)}
        if rank == 0:  # Ray Train V2 keeps metrics only next to checkpoints: hand them over in a file
            Path(config["result_path"]).write_text(json.dumps(summary))
        ray.train.report(summary)
    finally:
        pool.close()


def measure(actors: int, learners: int, step_ms: float, steps: int, rollouts: int) -> dict:
    """One embedded Ray instance, ``learners`` Ray Train workers driving ``actors`` sleeping simulators."""
    import tempfile

    from ray.train import RunConfig, ScalingConfig
    from ray.train.torch import TorchTrainer

    ray.init(address="local", num_cpus=2, resources={"sim": actors, "learner": learners},
             include_dashboard=True, dashboard_host="127.0.0.1", logging_level="WARNING",
             log_to_driver=False)  # keep stdout to the one JSON object (64 actors make the raylet chatty)
    started = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory() as storage:
            result_path = Path(storage) / "result.json"
            trainer = TorchTrainer(
                learner_loop,
                train_loop_config={"actors": actors, "step_ms": step_ms, "steps": steps, "rollouts": rollouts,
                                   "result_path": str(result_path)},
                scaling_config=ScalingConfig(num_workers=learners,
                                             resources_per_worker={"CPU": 1 / learners, "learner": 1}),
                run_config=RunConfig(name="scale_sim", storage_path=storage))
            trainer.fit()
            metrics = json.loads(result_path.read_text())
    finally:
        ray.shutdown()
    ideal = actors * 1000.0 / step_ms
    rollout_rate = actors * steps / metrics["rollout_seconds_max"]
    end_to_end = metrics["env_steps"] / metrics["loop_seconds_max"]
    return {
        "setup": {"simulator_actors": actors, "learners": learners, "step_ms": step_ms, "rollout_steps": steps,
                  "total_batch": steps * actors, "measured_rollouts": rollouts, "cpus": os.cpu_count()},
        "ideal_steps_per_s": ideal,
        "rollout_steps_per_s": rollout_rate, "rollout_over_ideal": rollout_rate / ideal,
        "end_to_end_steps_per_s": end_to_end, "end_to_end_over_ideal": end_to_end / ideal,
        "meets_0p9_of_ideal": rollout_rate >= 0.9 * ideal,
        "learner_time_split": {k: metrics[k] for k in ("wait_share", "act_share", "encode_share")},
        "update_seconds_mean": metrics["update_seconds_mean"],
        "total_wall_s_incl_startup": time.perf_counter() - started,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--actors", type=int, nargs="+", default=[16, 64],
                        help="simulator actor counts to measure (the paper's scale is 64)")
    parser.add_argument("--learners", type=int, default=2)
    parser.add_argument("--step-ms", type=float, default=50.0)
    parser.add_argument("--steps", type=int, default=64, help="rollout steps per env per update (T)")
    parser.add_argument("--rollouts", type=int, default=2, help="measured rollouts (after one warm-up)")
    args = parser.parse_args()
    for actors in args.actors:
        if actors % args.learners:
            raise SystemExit(f"--actors {actors} must be divisible by --learners {args.learners}")
    # Ray's driver prints worker and raylet warnings to stdout: keep stdout for the one JSON object.
    json_out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    results = {}
    for actors in args.actors:
        print(f"[scale_sim] {actors} simulator actors", file=sys.stderr, flush=True)
        results[str(actors)] = measure(actors, args.learners, args.step_ms, args.steps, args.rollouts)
    print(json.dumps(results, indent=2), file=json_out, flush=True)


if __name__ == "__main__":
    main()
