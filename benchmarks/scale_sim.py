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

The simulated world is ``_scale_sim_env``, each learner's loop ``_scale_sim_loop``; here: the measurement
of one setup, its report and the command line.
"""

from __future__ import annotations

from clear.benchmarking import bench_environment

bench_environment()

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import ray  # noqa: E402
from _scale_sim_env import OBS_SHAPES, Latency  # noqa: E402
from _scale_sim_loop import drive, learner_loop  # noqa: E402

from clear.benchmarking import emit, json_stdout, machine_info, progress  # noqa: E402

NAME = "scale_sim"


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
