"""End-to-end finetune throughput vs raw env stepping, simulator utilisation, PPO update cost.

Prints ONE JSON object to stdout (progress on stderr):

1. ``raw``: for 1 and 2 bare processes (multiprocessing, no Ray), each stepping ``--envs-per-actor``
   ``DriveEnv``s of the finetune default config with a constant lane-keeping waypoint command, the
   total env steps/s. This is what the same number of simulator processes can do at most.
2. ``finetune``: ``pipelines/finetune.py``'s stage (embedded local Ray, one CPU learner running the
   frozen tiny VLA and PPO) with 1 and 2 simulator actors of the same envs. Reported: trained samples/s
   over the training loop (``sps``, rollouts and updates), rollout-only samples/s, simulator
   utilisation (share of simulator wall time spent stepping, whole loop and rollouts only), and the
   share of rollout time spent in the VLA forward.
3. ``ppo_update``: one PPO update of the residual waypoint actor-critic (h_t of the InternVL3-1B size,
   896, hidden 256) on a synthetic batch at the paper's total / mini batch 16384 / 4096, 3 epochs: seconds
   and microseconds per sample, on this CPU.
4. ``comparison``: finetune sps / raw steps/s per actor count (target >= 0.9), utilisation (target
   >= 0.95).

    .venv/bin/python benchmarks/rl_throughput.py [--samples 4096] [--checkpoint runs/pretrain/vla.pt]
"""

from __future__ import annotations

import os

os.environ.setdefault("RAY_AUTH_MODE", "disabled")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

import argparse  # noqa: E402
import json  # noqa: E402
import multiprocessing as mp  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from clear.config import load_config  # noqa: E402
from clear.models.synthetic import save_tiny_random_vla  # noqa: E402
from clear.models.policies import BASE_PLAN, FEATURES, ResidualWaypointActorCritic  # noqa: E402
from clear.rl import PPOConfig, ppo_update  # noqa: E402
from clear.rl.buffer import Batch  # noqa: E402
from pipelines.finetune import DEFAULT_CONFIG, FinetuneConfig, run_finetune  # noqa: E402

LANE_KEEPING = np.array([0.0, 0.0, 0.0, 0.0, 10.0], dtype=np.float32)  # y^1..y^4 = 0 m, v = 10 m/s


def progress(message: str) -> None:
    print(f"[rl_throughput] {message}", file=sys.stderr, flush=True)


def _raw_worker(args: tuple) -> tuple[int, float]:
    env_config, num_envs, seconds, seed = args
    from clear.envs import DriveEnv

    envs = [DriveEnv(env_config) for _ in range(num_envs)]
    for k, env in enumerate(envs):
        env.reset(seed=seed + k)
    steps, started = 0, time.perf_counter()
    while time.perf_counter() - started < seconds:
        for k, env in enumerate(envs):
            _, _, terminated, truncated, _ = env.step(LANE_KEEPING)
            steps += 1
            if terminated or truncated:
                env.reset(seed=seed + 1000 + steps + k)
    return steps, time.perf_counter() - started


def raw_rate(env_config, processes: int, num_envs: int, seconds: float) -> float:
    with mp.get_context("spawn").Pool(processes) as pool:
        results = pool.map(_raw_worker, [(env_config, num_envs, seconds, 100 * p) for p in range(processes)])
    return sum(steps / elapsed for steps, elapsed in results)


def finetune_rate(checkpoint: Path, actors: int, samples: int, root: Path) -> dict:
    from mlflow.tracking import MlflowClient

    overrides = [f"pretrain_checkpoint={checkpoint}", f"output_dir={root / f'out{actors}'}",
                 f"run_name=bench_{actors}", f"total_samples={samples}", "checkpoint_every=1000",
                 f"simulators.num_actors={actors}", f"tracking.tracking_uri=sqlite:///{root / 'mlflow.db'}",
                 f"tracking.artifact_root={root / 'art'}"]
    if actors > 1:  # 2 CPUs locally: the learner takes one, the simulator actors share the other
        overrides.append(f"simulators.num_cpus_per_actor={1 / actors}")
    config = load_config(FinetuneConfig, DEFAULT_CONFIG, overrides)
    started = time.perf_counter()
    recipe, _, metrics = run_finetune(config)
    wall = time.perf_counter() - started
    client = MlflowClient(tracking_uri=recipe.tracker.uri)

    def mean(key: str, skip_first: bool = True) -> float:
        values = [m.value for m in sorted(client.get_metric_history(recipe.tracker.run_id, key), key=lambda m: m.step)]
        values = values[1:] if skip_first and len(values) > 1 else values  # update 1 includes warm-up
        return float(np.mean(values))

    rollout_s, vla_s = mean("rollout_seconds"), mean("vla_seconds")
    return {"simulator_actors": actors, "envs": actors * config.simulators.envs_per_actor,
            "samples": int(metrics["samples"]), "updates": int(metrics["update"]),
            "sps": float(metrics["sps"]), "rollout_sps": mean("rollout_sps"),
            "sim_utilization": mean("sim_utilization"), "sim_utilization_rollout": mean("sim_utilization_rollout"),
            "update_seconds": mean("update_seconds"), "rollout_seconds": rollout_s,
            "vla_share_of_rollout": vla_s / rollout_s, "stage_wall_s": wall}


def ppo_update_cost(total_batch: int = 16384, minibatch: int = 4096, feature_dim: int = 896) -> dict:
    torch.manual_seed(0)
    agent = ResidualWaypointActorCritic(feature_dim, m=4, hidden=256)
    n = total_batch
    obs = {FEATURES: torch.randn(n, feature_dim), BASE_PLAN: torch.randn(n, 5)}
    actions = (torch.rand(n, 5) - 0.5) * 2
    with torch.no_grad():
        logprobs, _, values = agent(obs, actions)
    batch = Batch(obs=obs, actions=actions, logprobs=logprobs, values=values, advantages=torch.randn(n),
                  returns=values + torch.randn(n))
    optimizer = torch.optim.Adam(agent.parameters(), lr=3e-4, eps=1e-5)
    config = PPOConfig(total_batch=total_batch, minibatch=minibatch, epochs=3)
    ppo_update(agent, optimizer, batch[:minibatch * 1], PPOConfig(total_batch=minibatch, minibatch=minibatch, epochs=1))
    times = []
    for _ in range(3):
        started = time.perf_counter()
        ppo_update(agent, optimizer, batch, config)
        times.append(time.perf_counter() - started)
    best = min(times)
    return {"total_batch": total_batch, "minibatch": minibatch, "epochs": 3, "feature_dim": feature_dim,
            "seconds_per_update": best, "seconds_per_update_all": times,
            "us_per_sample": 1e6 * best / total_batch, "torch_threads": torch.get_num_threads()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=4096, help="trained samples per finetune run")
    parser.add_argument("--raw-seconds", type=float, default=20.0)
    parser.add_argument("--checkpoint", type=Path, default=None, help="pretrain VLA checkpoint (default: tiny random)")
    parser.add_argument("--actors", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()

    default = load_config(FinetuneConfig, DEFAULT_CONFIG, [])
    envs_per_actor = default.simulators.envs_per_actor
    result: dict = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                                "torch": torch.__version__},
                    "config": {"envs_per_actor": envs_per_actor, "total_batch": default.ppo.total_batch,
                               "minibatch": default.ppo.minibatch, "epochs": default.ppo.epochs,
                               "samples_per_run": args.samples}}
    # Ray's driver prints worker and raylet warnings to stdout: keep stdout for the one JSON object.
    json_out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    progress("PPO update cost at 16384 / 4096")
    result["ppo_update"] = ppo_update_cost()
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        checkpoint = args.checkpoint or save_tiny_random_vla(root / "vla.pt")
        result["vla_checkpoint"] = "tiny random" if args.checkpoint is None else str(args.checkpoint)
        result["raw"], result["finetune"] = {}, {}
        for actors in args.actors:
            progress(f"raw: {actors} process(es) x {envs_per_actor} envs")
            result["raw"][str(actors)] = {"processes": actors, "steps_per_s": raw_rate(default.env, actors, envs_per_actor,
                                                                                       args.raw_seconds)}
            progress(f"finetune: {actors} simulator actor(s)")
            result["finetune"][str(actors)] = finetune_rate(checkpoint, actors, args.samples, root)
    result["comparison"] = {
        str(a): {"finetune_over_raw": result["finetune"][str(a)]["sps"] / result["raw"][str(a)]["steps_per_s"],
                 "rollout_over_raw": result["finetune"][str(a)]["rollout_sps"] / result["raw"][str(a)]["steps_per_s"],
                 "meets_0p9_of_raw": result["finetune"][str(a)]["sps"] >= 0.9 * result["raw"][str(a)]["steps_per_s"],
                 "meets_95pct_utilization": result["finetune"][str(a)]["sim_utilization"] >= 0.95}
        for a in args.actors}
    print(json.dumps(result, indent=2), file=json_out, flush=True)


if __name__ == "__main__":
    main()
