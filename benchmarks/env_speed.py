"""The fast highway engine against highway-env as shipped: env steps/s on the train suite and on longest6.

Both engines (``env.highway.engine``: ``plain`` and ``fast``, ``clear.envs.fast_highway``) drive the same
expert episodes (same routes, same reset seeds, camera on) in this one process, in interleaved chunks
(this machine's speed drifts by tens of percent over seconds); ``speedup`` is the median over chunks of
fast over plain steps/s, each chunk the same steps on both. Only ``env.step`` is timed; the expert's
planning is excluded. Every step of both engines goes into a behaviour digest per (suite, engine): the
JSON says whether the two engines' digests are equal, i.e. whether they drove bit-identical episodes.

    python benchmarks/env_speed.py [--rounds 6] [--chunk 100] [--quick]
"""

from __future__ import annotations

from clear.benchmarking import bench_environment

bench_environment()

import argparse  # noqa: E402
import hashlib  # noqa: E402
import statistics  # noqa: E402
from typing import Any  # noqa: E402

from _env_runner import ChunkedRunner  # noqa: E402

from clear.benchmarking import emit, machine_info  # noqa: E402
from clear.envs import DriveEnv, make_env_config  # noqa: E402
from clear.envs.behaviour_digest import feed  # noqa: E402

SUITES = {"train": "train", "longest6": "leaderboard"}  # suite -> the protocol its episodes follow
ENGINES = ("plain", "fast")


def runner(suite: str, engine: str) -> tuple[ChunkedRunner, Any]:
    """The (suite, engine) runner and the digest every reset and transition of it goes into."""
    digest = hashlib.sha256()
    env = DriveEnv(make_env_config(suite=suite, protocol=SUITES[suite], highway={"engine": engine}))
    return ChunkedRunner(env, lambda k: {"seed": k, "options": {"route_id": k}}, lambda t: feed(digest, t)), digest


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--chunk", type=int, default=100, help="steps per (suite, engine) per round")
    parser.add_argument("--quick", action="store_true", help="1 round of 10 steps: a smoke run")
    args = parser.parse_args(argv)
    if args.quick:
        args.rounds, args.chunk = 1, 10
    runners = {(suite, engine): runner(suite, engine) for suite in SUITES for engine in ENGINES}
    for _ in range(args.rounds):
        for each, _digest in runners.values():
            each.chunk(args.chunk)
    per_suite = {}
    for suite in SUITES:
        rows: dict[str, Any] = {}
        for engine in ENGINES:
            each, digest = runners[suite, engine]
            rows[engine] = {**each.result(), "digest": digest.hexdigest()[:16]}
        # Both engines drive the same chunk of the same episodes in a round: the ratio is paired per chunk
        # (a chunk's rate swings 2-4x with the traffic around the ego, which a ratio of medians would mix in).
        plain, fast = runners[suite, "plain"][0], runners[suite, "fast"][0]
        rows["speedup"] = statistics.median(f / p for f, p in zip(fast.rates, plain.rates, strict=True))
        rows["speedup_total_time"] = sum(1 / p for p in plain.rates) / sum(1 / f for f in fast.rates)
        rows["identical"] = rows["fast"]["digest"] == rows["plain"]["digest"]
        per_suite[suite] = rows
    result = {
        "benchmark": "env_speed",
        "machine": machine_info(),
        "setup": {
            "quick": args.quick,
            "rounds": args.rounds,
            "chunk_steps": args.chunk,
            "policy": "privileged expert; episode k: route k, reset seed k",
            "measured": "steps/s inside env.step only (expert planning excluded), camera on, one process",
        },
        "suites": per_suite,
        "speedup_train": per_suite["train"]["speedup"],
        "speedup_longest6": per_suite["longest6"]["speedup"],
        "identical": all(row["identical"] for row in per_suite.values()),
    }
    emit(result)
    return result


if __name__ == "__main__":
    main()
