"""The privileged expert's closed-loop scores on the evaluation suites (DS, SR, RC, per ability).

Prints one JSON object: for each suite, the aggregate table (clear.eval.aggregate.summarize) over
all of its routes (or the first --routes), the wall time and the env steps driven. Route r is reset
with seed + r and driven through the episode runner on one in-process env, as evaluation drives it.

    python benchmarks/expert_suites.py [--suites bench2drive longest6] [--routes N] [--seed 0]
                                       [--protocol leaderboard|train] [--quick]

``--protocol train`` scores the same routes under CaRL's training rules (the route ends at the first
collision or excursion), for comparison with the leaderboard protocol evaluation uses.
"""

from __future__ import annotations

from clear.benchmarking import bench_environment

bench_environment()

import argparse  # noqa: E402
import time  # noqa: E402

from clear.benchmarking import emit, machine_info  # noqa: E402
from clear.envs import DriveEnvFactory, make_env_config  # noqa: E402
from clear.envs.protocol import PROTOCOLS  # noqa: E402
from clear.envs.routes import suite_route_ids  # noqa: E402
from clear.eval.aggregate import summarize  # noqa: E402
from clear.eval.policies import ExpertPolicy  # noqa: E402
from clear.rollout.episode_runner import EpisodeJob, run_in_process  # noqa: E402

EVAL_PROTOCOL = "leaderboard"  # the episode rules evaluation drives under (pipelines/evaluate.py)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suites", nargs="+", default=["bench2drive", "longest6"])
    parser.add_argument("--routes", type=int, default=None, help="only the first N routes of each suite")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--protocol", choices=PROTOCOLS, default=EVAL_PROTOCOL, help="episode rules")
    parser.add_argument("--quick", action="store_true", help="the first route of bench2drive only: a smoke run")
    args = parser.parse_args(argv)
    if args.quick:
        args.suites, args.routes = ["bench2drive"], 1
    report = {
        "benchmark": "expert_suites",
        "machine": machine_info(),
        "setup": {
            "quick": args.quick,
            "seed": args.seed,
            "suites": args.suites,
            "routes": args.routes,
            "protocol": args.protocol,
        },
        "suites": {},
    }
    for suite in args.suites:
        ids = suite_route_ids(suite)[: args.routes] if args.routes else suite_route_ids(suite)
        jobs = [EpisodeJob(suite, route_id, args.seed + route_id) for route_id in ids]
        env = DriveEnvFactory(make_env_config(suite=suite, protocol=args.protocol))
        started = time.perf_counter()
        results = run_in_process(env, ExpertPolicy(), jobs, policy_name="expert")
        summary = summarize(results)
        summary["wall_s"] = time.perf_counter() - started
        summary["env_steps"] = int(sum(r.metrics["steps"] for r in results))
        summary["failed_routes"] = [
            {"route_id": r.route_id, **{key: r.metrics[key] for key in ("termination", "driving_score")}}
            for r in results
            if not r.metrics["success"]
        ]
        report["suites"][suite] = summary
    emit(report)
    return report


if __name__ == "__main__":
    main()
