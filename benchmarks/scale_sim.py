"""The finetune orchestration at paper scale, simulated: 64 simulators with a CARLA-like step time.

Each simulator actor hosts ``--envs-per-actor`` ``LatencyEnv``s (default 2, as two CARLA servers per
V100; 32 actors = 64 simulators), one group each, stepped concurrently (``parallel_envs``). A step
sleeps a latency drawn from ``--latency`` (no CPU used) and returns a fresh uint8 camera observation of
``--obs`` size, so the real transport is measured: ``SimulatorHost.step`` -> the Ray actor reply ->
``SimulatorPool.collect`` -> the ``RolloutSampler``, whose policy reads every byte of the image.
Episodes last 20..60 steps (half end terminated, half truncated), so autoresets, ``final_obs`` replies
and truncation bootstraps happen during the measurement; a reset sleeps one step latency.

A learner group of ``--learners`` Ray Train workers on this machine (default 8, the paper's) drives
them with the real finetune pieces: its slice of a ``SimulatorPool`` (placed by the ``sim`` tag), the
``RolloutSampler`` in each collection mode of ``--modes`` (``sync`` lanes, ``completion``-driven; same
seeds, same work, one after the other), a small MLP actor-critic on image statistics, and DDP PPO
updates (gloo). The VLA is left out: its cost lands on the learner GPUs at scale (``vla_throughput.py``).

Observation sizes (``--obs``): ``tiny`` = the tiny VLA's camera (64 x 128 x 3, 24 KiB); ``paper`` =
the paper's 2 x 448 x 448 x 3 tiles (1.2 MB per step). Latency profiles (``--latency``): ``constant:MS``,
or ``carla[:MEAN_MS]`` (default 300 ms mean: 1 % of steps stall 2 s, the rest log-normal, sigma 0.3,
with the mean that makes the total MEAN_MS).

Ideal = sum over actors of envs x steps / (seconds inside env.step/reset), from the actors' own clocks
over the measured rollouts: what the simulators could do if they never waited for the learner.
Simulator utilization = env seconds / (simulators x wall), inside the measured rollouts and over the
whole loop (PPO update included). ``machine_cpu_busy_rank0_window``: the share of this machine's CPU
busy meanwhile; near 1, the figures are this 2-core box's CPU limit (every learner, actor and Ray
process shares it), not the collection's. Prints ONE JSON object, one entry per (actors, obs, mode).

    .venv/bin/python benchmarks/scale_sim.py [--actors 32] [--envs-per-actor 2] [--obs paper]
        [--latency carla:300] [--learners 8] [--steps 64] [--rollouts 2] [--modes sync completion]
        [--ready-envs 1] [--ready-wait-ms 0] [--quick]
"""

from __future__ import annotations

from clear.benchmarking import bench_environment

bench_environment()

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import ray  # noqa: E402
from gymnasium import spaces  # noqa: E402

from clear.benchmarking import busy_share, emit, json_stdout, machine_cpu, machine_info, progress  # noqa: E402

NAME = "scale_sim"
OBS_SHAPES = {"tiny": (64, 128, 3), "paper": (2, 448, 448, 3)}
FEATURES = 9  # 8 image-slice means + speed
STALL_PROB, STALL_S, LOG_SIGMA = 0.01, 2.0, 0.3


class Latency:
    """A step-latency profile: ``constant:MS`` or ``carla[:MEAN_MS]`` (heavy-tailed, see module docstring)."""

    def __init__(self, spec: str):
        kind, _, value = spec.partition(":")
        if kind not in ("constant", "carla"):
            raise ValueError(f"--latency must be constant:MS or carla[:MEAN_MS], got {spec!r}")
        self.spec, self.kind = spec, kind
        self.mean_s = float(value or 300.0) / 1000
        if kind == "carla":
            base_mean = (self.mean_s - STALL_PROB * STALL_S) / (1 - STALL_PROB)
            if base_mean <= 0:
                raise ValueError(f"--latency {spec}: the mean must exceed {STALL_PROB * STALL_S * 1000:.0f} ms")
            self.log_mu = np.log(base_mean) - LOG_SIGMA**2 / 2  # a log-normal with mean base_mean

    def sample(self, rng: np.random.Generator) -> float:
        if self.kind == "constant":
            return self.mean_s
        if rng.random() < STALL_PROB:
            return STALL_S
        return float(rng.lognormal(self.log_mu, LOG_SIGMA))

    def describe(self) -> dict:
        out: dict[str, Any] = {"spec": self.spec, "kind": self.kind, "mean_ms": 1000 * self.mean_s}
        if self.kind == "carla":
            out.update(stall_probability=STALL_PROB, stall_ms=1000 * STALL_S, lognormal_sigma=LOG_SIGMA)
        return out


class LatencyEnv(gym.Env):
    """A simulator stand-in: each step sleeps a sampled latency and renders a fresh uint8 camera image."""

    def __init__(self, index: int, shape: Sequence[int], latency: Latency):
        self.shape, self.latency = tuple(shape), latency
        self.rng = np.random.default_rng(index)
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0, 255, self.shape, dtype=np.uint8),
                "speed": spaces.Box(0.0, 40.0, (1,), dtype=np.float32),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._t, self._length = 0, 0

    def _obs(self) -> dict:
        # A new array per step, as a renderer returns; the value changes so nothing can be cached.
        return {
            "image": np.full(self.shape, self._t % 256, dtype=np.uint8),
            "speed": np.array([self._t / 10.0], dtype=np.float32),
        }

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        time.sleep(self.latency.sample(self.rng))
        self._t, self._length = 0, int(self.rng.integers(20, 61))
        return self._obs(), {}

    def step(self, action):
        time.sleep(self.latency.sample(self.rng))
        self._t += 1
        ended = self._t >= self._length
        terminated = ended and self._length % 2 == 0  # half the episodes terminate, half are truncated
        return self._obs(), float(-np.square(action).sum()), terminated, ended and not terminated, {}


class LatencyEnvFactory:
    def __init__(self, shape: Sequence[int], latency_spec: str):
        self.shape, self.latency_spec = tuple(shape), latency_spec

    def __call__(self, index: int) -> gym.Env:
        return LatencyEnv(index, self.shape, Latency(self.latency_spec))


class ImageStatsPolicy:
    """``RolloutPolicy`` on camera observations: reads every image byte (8 slice means) + speed."""

    def __init__(self, agent):
        self.agent = agent

    def encode(self, observations: Sequence[dict]):
        import torch

        rows = []
        for obs in observations:
            flat = np.asarray(obs["image"]).reshape(8, -1)
            rows.append(np.append(flat.sum(axis=1, dtype=np.uint64) / (255.0 * flat.shape[1]), obs["speed"][0]))
        return torch.as_tensor(np.stack(rows), dtype=torch.float32)

    def act(self, features):
        action, logprob, _, value = self.agent.get_action_and_value(features)
        return action, logprob, value

    def value(self, features):
        return self.agent.get_value(features)

    def env_actions(self, features, actions) -> list[np.ndarray]:
        return list(np.clip(actions.detach().cpu().numpy(), -1.0, 1.0).astype(np.float32))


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


def measure(actors: int, obs: str, mode: str, args: argparse.Namespace) -> dict:
    """One embedded Ray instance, ``learners`` Ray Train workers (0: the driver) driving ``actors`` simulators."""
    shape = OBS_SHAPES[obs]
    ray.init(
        address="local",
        num_cpus=2,
        resources={"sim": actors, "learner": max(args.learners, 1)},
        include_dashboard=False,
        logging_level="WARNING",
        log_to_driver=False,
    )  # keep stdout to the one JSON object (64 actors make the raylet chatty)
    started = time.perf_counter()
    loop_config = {
        "actors": actors,
        "shape": shape,
        "latency": args.latency,
        "steps": args.steps,
        "rollouts": args.rollouts,
        "mode": mode,
        "envs_per_actor": args.envs_per_actor,
        "ready_envs": args.ready_envs,
        "ready_wait_s": args.ready_wait_ms / 1000,
    }
    try:
        if args.learners == 0:  # the driver is the one learner (no Ray Train, no DDP): the quick path
            metrics = drive(loop_config, 0, 1)
        else:
            metrics = _fit(loop_config, args.learners)
    finally:
        ray.shutdown()
    return _report(actors, obs, mode, args, metrics, started)


def _fit(loop_config: dict, learners: int) -> dict:
    import tempfile

    from ray.train import RunConfig, ScalingConfig
    from ray.train.torch import TorchTrainer

    with tempfile.TemporaryDirectory() as storage:
        result_path = Path(storage) / "result.json"
        trainer = TorchTrainer(
            learner_loop,
            train_loop_config={**loop_config, "result_path": str(result_path)},
            scaling_config=ScalingConfig(
                num_workers=learners, resources_per_worker={"CPU": 1 / learners, "learner": 1}
            ),
            run_config=RunConfig(name="scale_sim", storage_path=storage),
        )
        trainer.fit()
        return json.loads(result_path.read_text())


def _report(actors: int, obs: str, mode: str, args: argparse.Namespace, metrics: dict, started: float) -> dict:
    shape = OBS_SHAPES[obs]
    ideal = metrics["ideal_steps_per_s"]
    simulators = actors * args.envs_per_actor
    rollout_rate = simulators * args.steps / metrics["rollout_seconds_max"]
    end_to_end = metrics["env_steps"] / metrics["loop_seconds_max"]
    obs_bytes = int(np.prod(shape)) + 4
    return {
        "setup": {
            "collection_mode": mode,
            "ready_envs": args.ready_envs if mode == "completion" else None,
            "ready_wait_ms": args.ready_wait_ms if mode == "completion" else None,
            "simulator_actors": actors,
            "envs_per_actor": args.envs_per_actor,
            "simulators": simulators,
            "learners": args.learners,
            "obs": obs,
            "obs_shape_uint8": list(shape),
            "obs_bytes_per_step": obs_bytes,
            "rollout_steps": args.steps,
            "total_batch": args.steps * simulators,
            "measured_rollouts": args.rollouts,
            "episode_steps": [20, 60],
        },
        "ideal_steps_per_s": ideal,
        "nominal_steps_per_s": simulators / Latency(args.latency).mean_s,
        "mean_env_ms_per_step": metrics["mean_env_ms_per_step"],
        "rollout_steps_per_s": rollout_rate,
        "rollout_over_ideal": rollout_rate / ideal,
        "end_to_end_steps_per_s": end_to_end,
        "end_to_end_over_ideal": end_to_end / ideal,
        "obs_mb_per_s_rollout": rollout_rate * obs_bytes / 1e6,
        "sim_utilization_rollout": metrics["sim_utilization_rollout"],
        "sim_utilization_incl_update": metrics["sim_utilization_incl_update"],
        # Near 1: this machine's cores were saturated (learners, actor replies, Ray), which the cluster's
        # simulator nodes are not; the utilization is then a CPU limit of this box, not of the collection.
        "machine_cpu_busy_rank0_window": metrics["machine_cpu_busy"],
        "target": TARGET,
        "meets_target": _meets(args, metrics["sim_utilization_rollout"], rollout_rate / ideal),
        "episodes_ended": int(metrics["episodes_ended"]),
        "resets": int(metrics["resets"]),
        "learner_time_split": {k: metrics[k] for k in ("wait_share", "act_share", "encode_share")},
        "update_seconds_mean": metrics["update_seconds_mean"],
        "total_wall_s_incl_startup": time.perf_counter() - started,
    }


TARGET = (
    "CARLA-like latency (carla profile): sim utilization in rollouts >= 0.95 and rollout >= 0.95 x ideal; "
    "constant latency <= 50 ms: rollout >= 0.9 x ideal"
)


def _meets(args: argparse.Namespace, utilization: float, over_ideal: float) -> bool | None:
    latency = Latency(args.latency)
    if latency.kind == "carla":
        return utilization >= 0.95 and over_ideal >= 0.95
    if latency.mean_s <= 0.05:
        return over_ideal >= 0.9
    return None


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--actors", type=int, nargs="+", default=[32], help="simulator actor counts (paper: 32 V100s x 2 servers)"
    )
    parser.add_argument("--obs", nargs="+", default=["paper"], choices=list(OBS_SHAPES))
    parser.add_argument("--latency", default="carla:300", help="constant:MS or carla[:MEAN_MS]")
    parser.add_argument("--learners", type=int, default=8, help="Ray Train workers (0: the driver learns, no DDP)")
    parser.add_argument("--steps", type=int, default=64, help="rollout steps per env per update (T)")
    parser.add_argument("--rollouts", type=int, default=2, help="measured rollouts (after one warm-up)")
    parser.add_argument("--envs-per-actor", type=int, default=2, help="envs per actor, one group each, concurrent")
    parser.add_argument("--modes", nargs="+", default=["sync", "completion"], choices=["sync", "completion"])
    parser.add_argument("--ready-envs", type=int, default=1, help="completion: act once this many envs are ready")
    parser.add_argument("--ready-wait-ms", type=float, default=0.0, help="completion: longest wait for them")
    parser.add_argument(
        "--quick", action="store_true", help="4 actors, the driver as learner, 20 ms steps, T=24: a smoke run"
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.actors, args.learners, args.latency, args.steps, args.rollouts = [4], 0, "constant:20", 24, 1
    Latency(args.latency)  # a bad spec fails before Ray starts
    for actors in args.actors:
        if actors % max(args.learners, 1) or actors // max(args.learners, 1) < 2:
            raise SystemExit(f"--actors {actors} must be a multiple of --learners {args.learners}, >= 2 per learner")
    result: dict = {
        "benchmark": NAME,
        "machine": machine_info(),
        "setup": {
            "quick": args.quick,
            "latency": Latency(args.latency).describe(),
            "learners": args.learners,
            "obs_sizes": {k: list(OBS_SHAPES[k]) for k in args.obs},
            "note": "simulators share this machine's cores with the learners; on the cluster they have their own nodes",
        },
        "runs": {},
    }
    with json_stdout():
        for actors in args.actors:
            for obs in args.obs:
                for mode in args.modes:  # same seeds, same work: only the collection mode differs
                    progress(NAME, f"{actors} simulator actors, {obs} observations, latency {args.latency}, {mode}")
                    result["runs"][f"{actors}_{obs}_{mode}"] = measure(actors, obs, mode, args)
        emit(result)
    return result


if __name__ == "__main__":
    main()
