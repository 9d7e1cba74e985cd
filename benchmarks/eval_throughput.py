"""Evaluation throughput: the evaluate stage's episodes/s and env steps/s, its old pool against its default.

The evaluate stage drives each (policy, suite) on a pool of simulator actors with the episode runner
(``clear.eval.closed_loop.drive_suite``). Both paths below are that call on the same jobs (routes spread
over each held-out suite as ``route_limit`` spreads them, the stage's reset seeds), in this one process,
on the embedded local Ray the stage starts (2 CPUs, "sim": 2):

* ``old``: the stage as issue #24 found it: one simulator actor of 4 envs in 2 groups, so each VLA forward
  covers the (at most) 2 envs of one lane, as they come, and one core steps every env; the expert's envs
  draw a camera image it never reads;
* ``new``: ``EvaluateConfig``'s defaults (its ``simulators``, ``collection`` and ``acting_threads``),
  forwards of ``FORWARD_ROWS`` samples (``clear.models.acting``), the expert without the camera
  (``clear.eval.policies.policy_env_config``).

Rows: the IL plan of a tiny VLA with random weights (the pipeline's preset: a finetuned CLEAR row costs
the same forward) and the privileged expert. Each (row, suite) is driven old then new, so drift hits both.
Timed: the whole ``drive_suite`` call, pool start-up included (the stage pays it per policy and suite).
``env_only_steps_per_s`` is one env stepped by the expert in this process (``env.step`` alone, camera on):
what one core does with no policy and no Ray. ``identical``: both paths gave every job the same metrics
(``episodes_differing`` counts the others: the old path's forwards are shaped by the batch, so its last
bits, and now and then an episode, differ).

``speedup``: seconds per episode, old over new, over every row and suite (``speedup_per_env_step`` the same
per env step, which an episode that ends differently on the two paths does not bias). ``full_suite_minutes``: the
evaluate stage's three rows (IL, CLEAR at IL's cost, the expert) on both full suites at 2 seeds,
extrapolated from the new path's measured seconds per episode on each suite.

``--backend local`` drives both paths' pools in this process (no Ray; one core): a smoke run of the
benchmark itself (tests/test_benchmarks.py), not the stage's shape.

    python benchmarks/eval_throughput.py [--routes 8] [--seeds 2] [--backend ray|local] [--quick]
"""

from __future__ import annotations

from clear.benchmarking import bench_environment

bench_environment()

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import torch  # noqa: E402
from _env_runner import ChunkedRunner  # noqa: E402

from clear.benchmarking import connect_fresh_local_ray, emit, json_stdout, machine_info, progress  # noqa: E402
from clear.cluster.connection import ClusterConfig, shutdown  # noqa: E402
from clear.envs import DriveEnv, make_env_config  # noqa: E402
from clear.envs.protocol import ROUTE_LIMITS  # noqa: E402
from clear.envs.routes import suite_size  # noqa: E402
from clear.eval.closed_loop import HELD_OUT_SUITES, PROTOCOL, drive_suite  # noqa: E402
from clear.eval.policies import EXPERT, LoadedPolicy, load_acting_policy  # noqa: E402
from clear.models.acting import FORWARD_ROWS, FrozenVLAPolicy  # noqa: E402
from clear.models.synthetic import save_tiny_random_vla  # noqa: E402
from clear.rollout import SimPoolConfig  # noqa: E402
from clear.rollout.episode_result import EpisodeResult  # noqa: E402
from clear.rollout.episode_runner import EpisodeJob  # noqa: E402
from clear.rollout.stepper import CollectionConfig  # noqa: E402
from pipelines.evaluate import EvaluateConfig  # noqa: E402

FULL_SUITE_SEEDS = 2  # the reproduction's full-suite evaluation: every route at 2 evaluation seeds
OLD_SIMULATORS = SimPoolConfig(num_actors=1, envs_per_actor=4, groups_per_actor=2, autoreset=False)
DEFAULT_THREADS = torch.get_num_threads()  # torch's own default: what the old stage acted with


def old_path(loaded: LoadedPolicy) -> LoadedPolicy:
    """``loaded`` as the old stage drove it: the camera drawn for every row."""
    env = loaded.env_config
    return replace(loaded, env_config=replace(env, highway=replace(env.highway, camera=True)))


def drive(loaded: LoadedPolicy, label: str, suite: str, jobs: list[EpisodeJob], pool: SimPoolConfig, collection, old):
    """(results, seconds) of one ``drive_suite`` call, as the evaluate stage makes it (``old``: the old path)."""
    policy = old_path(loaded) if old else loaded
    if isinstance(policy.policy, FrozenVLAPolicy):
        policy.policy.forward_rows = None if old else FORWARD_ROWS
    torch.set_num_threads(DEFAULT_THREADS if old else EvaluateConfig.acting_threads)
    started = time.perf_counter()
    results, _ = drive_suite(label, policy, suite, jobs, pool, "sim", collection, lambda *_: None)
    return results, time.perf_counter() - started


def rates(results: list[EpisodeResult], seconds: float) -> dict[str, Any]:
    steps = sum(int(r.metrics["steps"]) for r in results)
    return {
        "episodes": len(results),
        "env_steps": steps,
        "seconds": round(seconds, 2),
        "seconds_per_episode": round(seconds / len(results), 3),
        "episodes_per_s": round(len(results) / seconds, 3),
        "env_steps_per_s": round(steps / seconds, 1),
    }


def env_only_rate(suite: str, steps: int) -> float:
    """Steps/s of one in-process env stepped by the expert (``env.step`` alone, camera on)."""
    env = DriveEnv(make_env_config(suite=suite, protocol=PROTOCOL))
    runner = ChunkedRunner(env, lambda k: {"seed": k, "options": {"route_id": k % suite_size(suite)}})
    runner.chunk(steps)
    return round(runner.result()["steps_per_s_median"], 1)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--routes", type=int, default=8, help="routes per suite, spread over it")
    parser.add_argument("--seeds", type=int, default=2, help="evaluation seeds per route")
    parser.add_argument("--backend", choices=("ray", "local"), default="ray", help="where both paths' pools run")
    parser.add_argument("--quick", action="store_true", help="1 bench2drive route, 1 seed: a smoke run")
    parser.add_argument(
        "--route-limits", choices=ROUTE_LIMITS, default="lb20", help="env.route_limits (--quick: short)"
    )
    args = parser.parse_args(argv)
    routes, seeds = (1, 1) if args.quick else (args.routes, args.seeds)
    suites = ("bench2drive",) if args.quick else HELD_OUT_SUITES  # longest6 episodes are ~1000 steps
    # The smoke run keeps the short limits: under LB2.0's the random-weight IL may stand 180 s on its route.
    route_limits = "short" if args.quick else args.route_limits
    stage = EvaluateConfig(route_limit=routes, seeds=seeds)
    stage.env.route_limits = route_limits
    pools = {"old": OLD_SIMULATORS, "new": stage.simulators}
    paths = {
        path: (replace(pool, backend=args.backend), collection)
        for (path, pool), collection in zip(pools.items(), (CollectionConfig(), stage.collection), strict=True)
    }
    with tempfile.TemporaryDirectory(prefix="eval-throughput-") as folder, json_stdout():
        vla = save_tiny_random_vla(Path(folder) / "vla.pt", texts=("Follow the lane.",))
        rows = {
            "IL": load_acting_policy(str(vla), stage.env, il_speed_horizon_s=stage.il_speed_horizon_s),
            "expert": load_acting_policy(EXPERT, stage.env),
        }
        measured: dict[str, dict[str, dict[str, Any]]] = {path: {label: {} for label in rows} for path in paths}
        differing = 0  # jobs whose metrics differ between the paths
        if args.backend == "ray":
            connect_fresh_local_ray(ClusterConfig())
        try:
            for label, loaded in rows.items():
                for suite in suites:
                    jobs = [
                        EpisodeJob(suite, r, stage.episode_seed(k, r))
                        for k in range(seeds)
                        for r in stage.route_ids(suite)
                    ]
                    driven = {}
                    for path, (pool, collection) in paths.items():
                        results, seconds = drive(loaded, label, suite, jobs, pool, collection, path == "old")
                        measured[path][label][suite] = rates(results, seconds)
                        driven[path] = [(r.route_key, r.seed, r.metrics) for r in results]
                        progress("eval_throughput", f"{label} {suite} {path}: {measured[path][label][suite]}")
                    differing += sum(old != new for old, new in zip(driven["old"], driven["new"], strict=True))
        finally:
            shutdown()
        env_only = {suite: env_only_rate(suite, 50 if args.quick else 400) for suite in suites}

        def total_seconds(path: str) -> float:
            return sum(row[suite]["seconds"] for row in measured[path].values() for suite in suites)

        def total_steps(path: str) -> int:
            return sum(row[suite]["env_steps"] for row in measured[path].values() for suite in suites)

        new = measured["new"]
        full_suite_s = sum(
            (2 * new["IL"][suite]["seconds_per_episode"] + new["expert"][suite]["seconds_per_episode"])
            * suite_size(suite)
            * FULL_SUITE_SEEDS
            for suite in suites
        )
        result = {
            "benchmark": "eval_throughput",
            "machine": machine_info(),
            "setup": {
                "quick": args.quick,
                "suites": list(suites),
                "routes_per_suite": routes,
                "seeds": seeds,
                "route_limits": route_limits,
                "backend": args.backend,
                "rows": "IL (tiny VLA, random weights) and the expert; CLEAR costs IL's forward",
                "old": {
                    "simulators": vars(paths["old"][0]),
                    "forward_rows": None,
                    "torch_threads": DEFAULT_THREADS,
                    "expert_camera": True,
                },
                "new": {
                    "simulators": vars(paths["new"][0]),
                    "collection": vars(stage.collection),
                    "forward_rows": FORWARD_ROWS,
                    "torch_threads": EvaluateConfig.acting_threads,
                },
                "timed": "whole drive_suite calls (pool start-up included), one process, embedded local Ray",
            },
            "paths": measured,
            "env_only_steps_per_s": env_only,
            "identical": differing == 0,
            "episodes_differing": differing,
            "speedup": round(total_seconds("old") / total_seconds("new"), 3),  # the same jobs on both paths
            "speedup_per_env_step": round(
                (total_seconds("old") / total_steps("old")) / (total_seconds("new") / total_steps("new")), 3
            ),
            "speedup_by_row": {
                label: round(
                    sum(measured["old"][label][s]["seconds"] for s in suites)
                    / sum(new[label][s]["seconds"] for s in suites),
                    3,
                )
                for label in rows
            },
            # Both suites measured (not --quick): the extrapolation the issue asks for; else only what was driven.
            "full_suite_minutes": round(full_suite_s / 60, 1) if suites == HELD_OUT_SUITES else None,
            "full_suite": "IL + CLEAR + expert, every longest6 and bench2drive route at 2 seeds, from the new path's "
            "seconds per episode per suite (extrapolated)",
        }
        emit(result)
    return result


if __name__ == "__main__":
    main()
