"""The privileged expert's closed-loop scores on the evaluation suites (DS, SR, RC, per ability).

Prints one JSON object: for each suite, the aggregate table (clear.envs.suite_eval.aggregate) over
all of its routes (or the first --routes), the wall time and the env steps driven.

    python benchmarks/expert_suites.py [--suites bench2drive longest6] [--routes N] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from clear.envs.routes import suite_route_ids  # noqa: E402
from clear.envs.suite_eval import evaluate_suite  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suites", nargs="+", default=["bench2drive", "longest6"])
    parser.add_argument("--routes", type=int, default=None, help="only the first N routes of each suite")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    report = {"benchmark": "expert_suites", "seed": args.seed, "suites": {}}
    for suite in args.suites:
        ids = suite_route_ids(suite)[: args.routes] if args.routes else None
        started = time.perf_counter()
        summary, results = evaluate_suite(suite, route_ids=ids, seed=args.seed)
        summary["wall_s"] = time.perf_counter() - started
        summary["env_steps"] = int(sum(r["steps"] for r in results))
        summary["failed_routes"] = [{"route_id": r["route_id"], "termination": r["termination"],
                                     "driving_score": r["driving_score"]} for r in results if not r["success"]]
        report["suites"][suite] = summary
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
