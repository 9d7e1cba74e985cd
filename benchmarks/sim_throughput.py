"""Simulator throughput: raw env steps per core, and what the Ray simulator pool costs on top.

Prints ONE JSON object to stdout (progress goes to stderr):

1. ``raw_steps_per_s``: per route suite, a few ``DriveEnv`` (random routes, seeded) stepped in this
   process with the privileged expert's actions; env-only rate (time inside ``env.step``/``reset``),
   rate including the expert, and mean vehicles in the scene. This is "steps/s per core".
2. ``pool_vs_raw``: the default training env config through ``SimulatorPool`` with 1 and 2 simulator
   actors (embedded local Ray), K envs each, expert actions computed inside the actors
   (``with_expert=True``) and fed back, so the driver does no env work; four driving modes (``MODES``):
   ``sync`` and ``pipelined`` on a pool with ``groups_per_actor=1`` (one call steps all K envs of an
   actor), then ``double_buffered`` and ``sync_grouped`` on a fresh pool with ``groups_per_actor=2``.
   The baseline is the same number of bare processes (multiprocessing, no Ray in them) running the
   actor's own ``SimulatorHost`` code on the same envs and seeds in a tight loop.
3. ``comparison``: ``pool_over_raw``, ``overhead_pct`` (with a bootstrap interval) and
   ``meets_5pct_target`` per actor count and mode, plus simulator utilisation from ``pool.timing()``.

Env dynamics and the expert are deterministic given the seed, so pool and baseline step identical
episodes. They run in interleaved chunks of the same number of batched calls, so each pool chunk is
paired with a raw chunk of identical work measured seconds apart (this VM's speed drifts a lot).

    .venv/bin/python benchmarks/sim_throughput.py [--seconds 8] [--envs-per-actor 4] [--suites train ...] [--quick]
"""

from __future__ import annotations

from clear.benchmarking import bench_environment

bench_environment()

import argparse  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402
import ray  # noqa: E402

# The benchmark's parts (split so no file passes ~300 lines): CPU accounting and the per-suite raw
# rate, the two kinds of unit (bare processes, the pool), the paired comparison.
from _sim_compare import PHASES, TARGET_OVERHEAD_PCT, calibrate, measure_pool_vs_raw  # noqa: E402
from _sim_cpu import CONTENDED_FOREIGN_CORES, _progress, measure_raw_suite, with_retries  # noqa: E402

from clear.benchmarking import connect_fresh_local_ray, emit, json_stdout, machine_info  # noqa: E402
from clear.cluster import ClusterConfig, shutdown  # noqa: E402
from clear.envs import DriveEnvConfig, make_env_config  # noqa: E402
from clear.envs.routes import SUITES  # noqa: E402

SEED = 0
MODES = {
    "sync": "groups_per_actor=1, synchronous pool.step(): every iteration steps all envs of all actors (one "
    "remote call per actor, fanned out in parallel) and waits for all replies before the next iteration",
    "pipelined": "groups_per_actor=1, per-actor pipelining: submit_step() on every actor, then pool.wait() and "
    "collect()/re-submit each actor as soon as its own reply arrives (no barrier across actors; "
    "with 2 actors this double-buffers halves of the actors). With 1 actor this is equivalent to "
    "sync: one step in flight per actor, so per-call latency cannot be hidden",
    "double_buffered": "groups_per_actor=2 (K/2 envs per call), per-group pipelining: submit_step() on every "
    "group, then pool.wait() and collect()/re-submit each group as soon as its reply arrives. "
    "Ray runs an actor's calls in order, so the actor steps one group while the driver "
    "handles the other's reply and re-submits it; the actor never waits for the driver",
    "sync_grouped": "groups_per_actor=2 (the config default), synchronous pool.step(): one call per actor for "
    "all its groups (as sync), to check that the grouped config costs pool.step() users nothing",
}


# --------------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--seconds",
        type=float,
        default=8.0,
        help="duration of each measurement: per suite, and per (actors, mode) for the pool",
    )
    parser.add_argument("--envs-per-actor", type=int, default=4, help="K: envs per actor / raw process")
    parser.add_argument(
        "--suites", nargs="+", default=list(SUITES), choices=list(SUITES), help="suites for the per-core raw rate"
    )
    parser.add_argument(
        "--chunk-seconds", type=float, default=1.0, help="length of one interleaved chunk of the pool-vs-raw comparison"
    )
    parser.add_argument("--quick", action="store_true", help="tiny durations (smoke test)")
    args = parser.parse_args(argv)
    if args.envs_per_actor < 1 or args.seconds <= 0 or args.chunk_seconds <= 0:
        parser.error("--envs-per-actor must be >= 1, --seconds and --chunk-seconds > 0")
    seconds = 0.5 if args.quick else args.seconds
    chunk_seconds = 0.25 if args.quick else min(args.chunk_seconds, seconds)
    rounds = max(2, int(round(seconds / chunk_seconds)))
    warmup = 2 if args.quick else 10  # batched steps before the paired chunks start
    k = args.envs_per_actor
    warnings.filterwarnings("ignore")
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    rng = np.random.default_rng(SEED)
    started = time.perf_counter()

    env_config = make_env_config()  # the default training config (suite "train", random routes)
    defaults = DriveEnvConfig()
    cluster_config = ClusterConfig()
    result: dict = {
        "benchmark": "sim_throughput",
        "machine": machine_info(),
        "config": {
            "quick": args.quick,
            "seconds_per_measurement": seconds,
            "chunk_seconds": chunk_seconds,
            "rounds": rounds,
            "warmup_calls": warmup,
            "envs_per_actor": k,
            "seed": SEED,
            "env_defaults": {
                "image_width": defaults.image_width,
                "image_height": defaults.image_height,
                "simulation_frequency": defaults.simulation_frequency,
                "policy_frequency": defaults.policy_frequency,
                "frames_per_step": defaults.simulation_frequency // defaults.policy_frequency,
                "action_space": defaults.action_space,
                "max_vehicles": defaults.highway.max_vehicles,
            },
            "pool_env": {"suite": env_config.suite, "route_id": env_config.route_id},
            "raw_suites": list(args.suites),
            "cluster": {
                "embedded": cluster_config.address is None,
                "num_cpus": cluster_config.num_cpus,
                "local_resources": dict(cluster_config.local_resources),
            },
            "sim_pool": {
                "num_cpus_per_actor": 1,
                "simulator_resource_per_actor": 1,
                "with_expert": True,
                "groups_per_actor_by_mode": {mode: g for g, modes in PHASES for mode in modes},
            },
        },
        "target": {"max_overhead_pct": TARGET_OVERHEAD_PCT},
        "modes": MODES,
    }

    # 1. per-core raw rate per suite
    raw_suites = {}
    for suite in args.suites:
        _progress(f"raw env rate: suite {suite}, {k} envs, {seconds}s")
        raw_suites[suite] = with_retries(
            suite, lambda suite=suite: measure_raw_suite(suite, k, seconds, SEED), 0 if args.quick else 1
        )
        _progress(
            f"  {raw_suites[suite]['env_only_steps_per_s']} env-only steps/s, "
            f"{raw_suites[suite]['with_expert_steps_per_s']} incl. expert"
        )
    result["raw_steps_per_s"] = raw_suites

    # chunk size: a chunk is the same number of batched calls for every actor / process
    calibration = calibrate(k, env_config, min(2.0, seconds), warmup, SEED)
    chunk_calls = max(1, int(round(chunk_seconds * calibration["steps_per_s"] / k)))
    result["config"]["calls_per_chunk"] = chunk_calls
    result["calibration_no_ray"] = calibration
    _progress(
        f"calibration: {calibration['steps_per_s']} steps/s in-process -> {chunk_calls} calls per chunk, "
        f"{rounds} rounds"
    )

    # 2./3. pool vs raw processes
    comparisons: dict = {}
    _progress("starting embedded Ray")
    connect_fresh_local_ray(cluster_config)
    try:
        result["config"]["cluster"]["ray_resources"] = {
            key: v for key, v in ray.cluster_resources().items() if not key.startswith("node:")
        }
        for n in (1, 2):
            _progress(f"pool: {n} actor(s) vs {n} raw process(es), {k} envs each")
            comparisons[n] = measure_pool_vs_raw(
                n, k, env_config, cluster_config, chunk_calls, rounds, warmup, SEED, 20 if args.quick else 200, rng
            )
    finally:
        shutdown()

    result["pool_vs_raw"] = {str(n): c for n, c in comparisons.items()}
    comparison = []
    all_modes = [mode for _, modes in PHASES for mode in modes]
    for n, c in comparisons.items():
        for mode in all_modes:
            m = c[mode]
            comparison.append(
                {
                    "actors_vs_processes": n,
                    "mode": mode,
                    "groups_per_actor": next(g for g, modes in PHASES if mode in modes),
                    "pool_steps_per_s": m["pool"]["steps_per_s"],
                    "raw_steps_per_s": m["raw"]["steps_per_s"],
                    "steps_each": [m["pool"]["steps"], m["raw"]["steps"]],
                    "seconds_each": [m["pool"]["seconds"], m["raw"]["seconds"]],
                    "pool_over_raw": m["pool_over_raw"],
                    "overhead_pct": m["overhead_pct"],
                    "overhead_pct_ci90": m["overhead_pct_ci90"],
                    "meets_5pct_target": m["meets_5pct_target"],
                    "target_decided_at_ci90": m["target_decided_at_ci90"],
                    "pool_sim_utilization": m["pool"]["sim_utilization_mean"],
                    "raw_sim_utilization": m["raw"]["sim_utilization_mean"],
                    "pool_ms_per_env_step": m["pool"]["ms_per_env_step_mean"],
                    "raw_ms_per_env_step": m["raw"]["ms_per_env_step_mean"],
                    "pool_non_env_ms_per_call": m["pool"]["non_env_ms_per_call_mean"],
                    "raw_non_env_ms_per_call": m["raw"]["non_env_ms_per_call_mean"],
                    "pool_outside_step_ms_per_call": m["pool"]["outside_step_ms_per_call_mean"],
                    "raw_outside_step_ms_per_call": m["raw"]["outside_step_ms_per_call_mean"],
                    "pairs_used": m["pairs_used"],
                    "pairs_contended": m["pairs_contended"],
                }
            )
    result["comparison"] = comparison
    result["meets_5pct_target_all"] = all(c["meets_5pct_target"] for c in comparison)
    contended = [f"raw_steps_per_s.{suite}" for suite, r in raw_suites.items() if r["cpu"]["contended"]]
    for n, c in comparisons.items():
        for mode in all_modes:
            if c[mode]["pairs_contended"]:
                contended.append(f"pool_vs_raw.{n}.{mode} ({c[mode]['pairs_contended']} of {c[mode]['pairs']} pairs)")
    result["contended_measurements"] = contended
    reply_bytes = comparisons[1]["reply_pickle_bytes"]
    result["notes"] = [
        "steps are env steps (one policy step of one env = sim_frequency/policy_frequency sim frames); "
        "rates of parallel actors/processes are summed (each unit's steps over its own time)",
        "pool vs raw: n persistent bare processes (multiprocessing spawn, same SimulatorHost code, same envs and "
        "seeds as the actors) and the pool step the same deterministic episodes in interleaved chunks of "
        "calls_per_chunk batched calls; chunk c of both sides starts from the same states, so every pair "
        "compares identical work a few seconds apart. Per-step cost varies several-fold along an episode and "
        "this VM's speed drifts by tens of percent over seconds, so neither equal durations nor separate "
        "before/after runs give a usable ratio here",
        "the raw processes run while Ray is up but idle (its CPU use then is driver_and_ray_cpu_cores_during_raw); "
        "raw_steps_per_s per suite and calibration_no_ray are measured before Ray starts",
        "sim_utilization = share of a unit's wall time spent inside env.step/env.reset (SimulatorHost.timing); "
        "the expert and result packing are outside it, so even the raw loop stays below 1. "
        "non_env_ms_per_call = the rest, per batched call (for actors: expert, (de)serialisation, idle "
        "waiting for the driver's next call); a 'call' is one step of all K envs of a unit, i.e. two remote "
        "calls of K/2 envs in the groups_per_actor=2 modes. outside_step_ms_per_call is the part of it spent "
        "outside SimulatorHost.step() (for actors: Ray's per-call work plus idle time; for raw processes: the "
        "loop itself)",
        "each pool phase (groups_per_actor=1: sync, pipelined; groups_per_actor=2: double_buffered, "
        "sync_grouped) starts a fresh pool and resets it and the raw processes from the same seed",
        f"one {k}-env step reply is ~{reply_bytes} bytes pickled (mostly {k} camera images)",
        f"every chunk records foreign_cpu_cores (CPU used outside this benchmark's process tree, from /proc); "
        f"pairs above {CONTENDED_FOREIGN_CORES} cores are left out when enough clean pairs remain",
        "overhead_pct_ci90 is a bootstrap over pairs; target_decided_at_ci90 is false when the interval "
        "straddles the 5 % target",
    ]
    result["total_runtime_s"] = round(time.perf_counter() - started, 1)
    with json_stdout():
        emit(result)
    return result


if __name__ == "__main__":
    main()
