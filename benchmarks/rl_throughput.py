"""End-to-end finetune samples/s against bare env stepping of the same work and this machine's limit.

Prints ONE JSON object to stdout (progress on stderr). Per simulator-actor count (``--actors``):

1. ``trace``: the finetune policy (the same VLA checkpoint, a freshly built actor-critic, the config's
   env) drives ``SimulatorHost`` in this process from the seed the stage's first reset uses, for the
   stage's sample budget; it records every env's executed waypoint commands. This is the untrained
   policy's action distribution, which is what the stage starts from.
2. ``raw``: bare processes (multiprocessing, no Ray, no torch work), one per simulator actor with the
   same envs (actor-major, as the pool), reset from the same seeds, replay that trace: the same env
   config, actions, seed schedule and therefore the same resets. Steps/s and env core-seconds per step.
3. ``finetune``: ``pipelines/finetune.py`` (embedded local Ray, one CPU learner) on the same config and
   sample budget, once per collection mode (``--modes``: ``sync`` lanes and ``completion``-driven).
   Every figure is over the same updates, 2..N (update 1 pays Ray's and torch's warm-up):
   samples/s of the whole loop from ``elapsed_seconds``, rollout-only samples/s, simulator utilisation
   incl. and excl. the PPO update, mean rollout / update seconds, the VLA's share of rollout time.
4. ``ideal``: cores / (env core-s per step + VLA core-s per sample at the batch the sampler uses +
   PPO update core-s per sample at the config's batch), each term measured on its own here (CPU time of
   the process doing it, ``--ideal-threads`` torch threads). ``comparison`` gives the pipeline's
   samples/s as a ratio of that limit (and, for reference, of the raw replay rate).
5. ``ppo_update_paper_size``: one update at the paper's 16384 / 4096, 3 epochs, h_t of InternVL3-1B
   (896), for the cost at scale (skipped with ``--quick``).

    .venv/bin/python benchmarks/rl_throughput.py [--samples 4096] [--actors 1 2] [--checkpoint vla.pt] [--quick]

The trace, its replay and the core costs are ``_rl_replay``'s; here: the finetune runs and the report.
"""

from __future__ import annotations

from clear.benchmarking import bench_environment

bench_environment()

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _finetune_runs import bench_vla_checkpoint  # noqa: E402
from _rl_replay import (  # noqa: E402
    build_policy,
    ppo_core_s_per_sample,
    record_trace,
    replay,
    stage_config,
    vla_core_s_per_sample,
)

from clear.benchmarking import (  # noqa: E402
    busy_share,
    emit,
    ideal_rate,
    json_stdout,
    machine_cpu,
    machine_info,
    progress,
    usable_cores,
)
from clear.rl.buffer import Batch  # noqa: E402
from pipelines.finetune import FinetuneConfig  # noqa: E402

NAME = "rl_throughput"
QUICK_PPO = ["ppo.total_batch=64", "ppo.minibatch=32"]  # --quick: 16 steps per env per update


def finetune_run(config: FinetuneConfig) -> dict:
    """The stage, then every figure over updates 2..N from its MLflow history."""
    from mlflow.tracking import MlflowClient

    from clear.runs.recipe import run_stage
    from pipelines.finetune import FinetuneRecipe

    started, cpu_before = time.perf_counter(), machine_cpu()
    recipe = FinetuneRecipe(config)
    metrics = run_stage(recipe).metrics
    wall = time.perf_counter() - started
    cpu_busy = busy_share(cpu_before, machine_cpu())
    client = MlflowClient(tracking_uri=recipe.tracker.uri)

    def history(key: str) -> list[float]:
        return [m.value for m in sorted(client.get_metric_history(recipe.tracker.run_id, key), key=lambda m: m.step)]

    samples, elapsed = history("samples"), history("elapsed_seconds")
    if len(samples) < 2:
        raise SystemExit(f"{NAME}: the finetune run made {len(samples)} update(s); --samples must allow >= 2")
    used = slice(1, None)  # updates 2..N for every figure
    rollout_s, update_s, vla_s, vla_cpu_s = (
        np.array(history(k)[used]) for k in ("rollout_seconds", "update_seconds", "vla_seconds", "vla_cpu_seconds")
    )
    trained = samples[-1] - samples[0]
    tags = client.get_run(recipe.tracker.run_id).data.tags
    return {
        "samples": int(metrics["samples"]),
        "updates": int(metrics["update"]),
        "updates_used": f"2..{len(samples)}",
        "samples_used": int(trained),
        "samples_per_s": trained / (elapsed[-1] - elapsed[0]),
        "rollout_samples_per_s": trained / float(rollout_s.sum()),
        "sim_utilization_incl_update": float(np.mean(history("sim_utilization_incl_update")[used])),
        "sim_utilization_rollout": float(np.mean(history("sim_utilization_rollout")[used])),
        "rollout_seconds_mean": float(rollout_s.mean()),
        "update_seconds_mean": float(update_s.mean()),
        "vla_share_of_rollout": float(vla_s.sum() / rollout_s.sum()),
        # VLA seconds per sample in the stage, and the share of them the learner's process was on a core:
        # against the ideal's vla_core_s_per_sample (measured alone), what co-scheduling costs.
        "vla_s_per_sample": float(vla_s.sum() / trained),
        "vla_cpu_over_wall": float(vla_cpu_s.sum() / vla_s.sum()),
        "episodes_ended": int(sum(history("episodes"))),
        "learner_torch_threads": int(tags.get("learner_torch_threads", "0")) or None,
        "stage_wall_s": wall,
        # Share of this machine's CPU time that was busy over the whole stage (start-up included): near 1,
        # the cores are saturated and only less work per sample (not better scheduling) goes faster.
        "machine_cpu_busy_over_stage": cpu_busy,
    }


def paper_ppo_update(repeats: int = 2) -> dict:
    from clear.models.policies import BASE_PLAN, FEATURES, ResidualWaypointActorCritic
    from clear.rl import PPOConfig

    torch.manual_seed(0)
    agent, n = ResidualWaypointActorCritic(896, m=4, hidden=256), 16384
    obs = {FEATURES: torch.randn(n, 896), BASE_PLAN: torch.randn(n, 5)}
    with torch.no_grad():
        actions, logprobs, _, values = agent.get_action_and_value(obs[FEATURES], obs[BASE_PLAN])
    batch = Batch(
        obs=obs,
        actions=actions,
        logprobs=logprobs,
        values=values,
        advantages=torch.randn(n),
        returns=values + torch.randn(n),
    )
    ppo = PPOConfig(total_batch=n, minibatch=4096, epochs=3)
    core_s, wall_s = ppo_core_s_per_sample(agent, batch, ppo, repeats)
    return {
        "total_batch": n,
        "minibatch": 4096,
        "epochs": 3,
        "feature_dim": 896,
        "hidden": 256,
        "seconds_per_update": wall_s,
        "core_s_per_sample": core_s,
        "torch_threads": torch.get_num_threads(),
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=4096, help="trained samples per finetune run (>= 2 updates)")
    parser.add_argument("--actors", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--checkpoint", type=Path, default=None, help="pretrain VLA checkpoint (default: tiny random)")
    parser.add_argument("--ideal-threads", type=int, default=1, help="torch threads for the VLA and PPO terms")
    parser.add_argument("--modes", nargs="+", default=["sync", "completion"], choices=["sync", "completion"])
    parser.add_argument("--overrides", nargs="*", default=[], help="extra finetune config overrides (key=value)")
    parser.add_argument("--quick", action="store_true", help="192 samples at batch 64, 1 actor: a smoke run")
    args = parser.parse_args(argv)
    samples, extra = (192, [*QUICK_PPO, *args.overrides]) if args.quick else (args.samples, list(args.overrides))
    actors_list = [1] if args.quick else args.actors
    result: dict = {
        "benchmark": NAME,
        "machine": machine_info(),
        "setup": {
            "quick": args.quick,
            "samples_per_run": samples,
            "actors": actors_list,
            "overrides": extra,
            "modes": args.modes,
            "ideal_torch_threads": args.ideal_threads,
            "cores": usable_cores(),
        },
        "per_actors": {},
    }
    with json_stdout(), tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        checkpoint = bench_vla_checkpoint(args.checkpoint, root, result["setup"])
        for actors in actors_list:
            config = stage_config(checkpoint, actors, samples, root, extra)
            envs = actors * config.simulators.envs_per_actor
            vla_batch = envs // config.rollout_groups
            torch.set_num_threads(args.ideal_threads)
            policy, agent = build_policy(config)
            progress(NAME, f"{actors} actor(s): trace of the policy on {envs} envs x {samples // envs} steps")
            trace = record_trace(config, policy, samples // envs)
            progress(NAME, "  replay in bare processes")
            raw = replay(config, trace)
            progress(NAME, f"  ideal terms (VLA at batch {vla_batch}, PPO at {config.ppo.total_batch})")
            vla_cs = vla_core_s_per_sample(policy, trace["observations"], vla_batch, 0.5 if args.quick else 3.0)
            ppo_cs, ppo_wall = ppo_core_s_per_sample(agent, trace["batch"], config.ppo, 1 if args.quick else 3)
            ideal = ideal_rate(usable_cores(), raw["env_core_s_per_step"], vla_cs, ppo_cs)
            stages = {}
            for mode in args.modes:  # the same config, seeds and sample budget: only the collection mode differs
                progress(NAME, f"  finetune stage, {actors} simulator actor(s), collection {mode}")
                (root / mode).mkdir(exist_ok=True)
                stages[mode] = finetune_run(
                    stage_config(checkpoint, actors, samples, root / mode, [*extra, f"collection.mode={mode}"])
                )
            result["per_actors"][str(actors)] = {
                "setup": {
                    "simulator_actors": actors,
                    "envs": envs,
                    "rollout_groups": config.rollout_groups,
                    "vla_batch": vla_batch,
                    "total_batch": config.ppo.total_batch,
                    "minibatch": config.ppo.minibatch,
                    "epochs": config.ppo.epochs,
                    "first_reset_seed": trace["seed"],
                    "trace_resets": trace["resets"],
                },
                "raw_replay": raw,
                "ideal": {
                    "cores": usable_cores(),
                    "env_core_s_per_step": raw["env_core_s_per_step"],
                    "vla_core_s_per_sample": vla_cs,
                    "ppo_update_core_s_per_sample": ppo_cs,
                    "ppo_update_wall_s": ppo_wall,
                    "torch_threads": args.ideal_threads,
                    "samples_per_s": ideal,
                },
                "finetune": stages,
                "comparison": {
                    mode: {
                        "pipeline_over_ideal": stage["samples_per_s"] / ideal,
                        "rollout_over_ideal": stage["rollout_samples_per_s"] / ideal,
                        "pipeline_over_raw_replay": stage["samples_per_s"] / raw["steps_per_s"],
                        "rollout_over_raw_replay": stage["rollout_samples_per_s"] / raw["steps_per_s"],
                        "meets_0p85_of_ideal": stage["samples_per_s"] >= 0.85 * ideal,
                    }
                    for mode, stage in stages.items()
                },
            }
        if not args.quick:
            progress(NAME, "PPO update at the paper's 16384 / 4096")
            torch.set_num_threads(args.ideal_threads)
            result["ppo_update_paper_size"] = paper_ppo_update()
        emit(result)
    return result


if __name__ == "__main__":
    main()
