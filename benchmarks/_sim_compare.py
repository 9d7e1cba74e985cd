"""sim_throughput's paired pool-vs-raw comparison: aggregation, bootstrap, the measurement loop (split out)."""

from __future__ import annotations

import os
import statistics
import time

import numpy as np
import ray
from _sim_cpu import _progress, _tree_cpu
from _sim_units import PoolDriver, RawProcesses, _expert_from

from clear.cluster import ClusterConfig
from clear.envs import DriveEnvConfig, DriveEnvFactory
from clear.rollout import SimPoolConfig, SimulatorHost, SimulatorPool, derive_seed

TARGET_OVERHEAD_PCT = 5.0
# Pool phases: one pool per groups_per_actor value, each driven in these modes (described in MODES).
PHASES = ((1, ("sync", "pipelined")), (2, ("double_buffered", "sync_grouped")))


def _aggregate(chunks: list[dict]) -> dict:
    """Throughput of a series of chunks: per unit (actor / process) steps over its seconds, summed."""
    n_units = len(chunks[0]["units"])
    per_unit = []
    for u in range(n_units):
        units = [c["units"][u] for c in chunks]
        steps = sum(x["steps"] for x in units)
        seconds = sum(x["seconds"] for x in units)
        wall = sum(x["wall_s"] for x in units)
        env = sum(x["env_seconds"] for x in units)
        in_calls = sum(x["step_call_seconds"] for x in units)
        calls = sum(x["calls"] for x in units)
        per_unit.append(
            {
                "steps": steps,
                "calls": calls,
                "seconds": round(seconds, 3),
                "steps_per_s": round(steps / seconds, 2),
                "ms_per_call": round(1e3 * seconds / calls, 3),
                "sim_utilization": round(env / wall, 4),
                "ms_per_env_step": round(1e3 * env / steps, 3),
                "non_env_ms_per_call": round(1e3 * (wall - env) / calls, 3),
                # ... split into the part inside step() (expert, bookkeeping) and outside it (Ray, idle)
                "in_step_non_env_ms_per_call": round(1e3 * (in_calls - env) / calls, 3),
                "outside_step_ms_per_call": round(1e3 * (wall - in_calls) / calls, 3),
                "remote_calls_per_call": round(sum(x["remote_calls"] for x in units) / calls, 3),
            }
        )
    return {
        "steps": sum(x["steps"] for x in per_unit),
        "seconds": round(sum(c_seconds(c) for c in chunks), 3),
        "steps_per_s": round(sum(x["steps"] / x["seconds"] for x in per_unit), 2),
        "sim_utilization_mean": round(float(np.mean([x["sim_utilization"] for x in per_unit])), 4),
        "ms_per_env_step_mean": round(float(np.mean([x["ms_per_env_step"] for x in per_unit])), 3),
        "non_env_ms_per_call_mean": round(float(np.mean([x["non_env_ms_per_call"] for x in per_unit])), 3),
        "outside_step_ms_per_call_mean": round(float(np.mean([x["outside_step_ms_per_call"] for x in per_unit])), 3),
        "per_unit": per_unit,
    }


def c_seconds(chunk: dict) -> float:
    """Wall time of a chunk (its slowest unit)."""
    return max(x["seconds"] for x in chunk["units"])


def _rate(chunks: list[dict]) -> float:
    n_units = len(chunks[0]["units"])
    return sum(
        sum(c["units"][u]["steps"] for c in chunks) / sum(c["units"][u]["seconds"] for c in chunks)
        for u in range(n_units)
    )


def _compare(pairs: list[tuple[dict, dict]], rng: np.random.Generator) -> dict:
    """pool/raw over paired chunks (same states), using the pairs where no window was contended."""
    clean = [(r, p) for r, p in pairs if not (r["cpu"]["contended"] or p["cpu"]["contended"])]
    used = clean if len(clean) >= max(2, len(pairs) // 2) else pairs  # too few clean pairs: use all, say so
    raws, pools = [r for r, _ in used], [p for _, p in used]
    ratio = _rate(pools) / _rate(raws)
    per_pair = [_rate([p]) / _rate([r]) for r, p in used]
    boots = []
    for _ in range(1000):
        idx = rng.integers(0, len(used), len(used))
        boots.append(_rate([pools[i] for i in idx]) / _rate([raws[i] for i in idx]))
    low, high = np.percentile(boots, [5, 95])
    overhead = 100 * (1 - ratio)
    return {
        "pool": _aggregate(pools),
        "raw": _aggregate(raws),
        "pool_over_raw": round(ratio, 4),
        "overhead_pct": round(overhead, 2),
        "overhead_pct_ci90": [round(100 * (1 - high), 2), round(100 * (1 - low), 2)],
        "meets_5pct_target": bool(overhead <= TARGET_OVERHEAD_PCT),
        # None: too few pairs for an interval worth the name (e.g. --quick)
        "target_decided_at_ci90": (
            bool(100 * (1 - high) > TARGET_OVERHEAD_PCT or 100 * (1 - low) <= TARGET_OVERHEAD_PCT)
            if len(used) >= 5
            else None
        ),
        "pairs": len(pairs),
        "pairs_used": len(used),
        "pairs_contended": len(pairs) - len(clean),
        "per_pair_pool_over_raw": [round(x, 3) for x in per_pair],
        "foreign_cpu_cores_max": max((c["cpu"]["foreign_cpu_cores"] or 0.0) for pair in pairs for c in pair),
    }


def measure_pool_vs_raw(
    n: int,
    k: int,
    env_config: DriveEnvConfig,
    cluster_config: ClusterConfig,
    chunk_calls: int,
    rounds: int,
    warmup: int,
    seed: int,
    latency_calls: int,
    rng: np.random.Generator,
) -> dict:
    """n actors vs n bare processes, K envs each: per phase (``PHASES``) a fresh pool, ``rounds`` x one
    paired chunk per mode.

    Both sides step the same deterministic episodes: every phase resets both from ``seed``, and chunk c
    of the pool and chunk c of the raw processes start from the same states (in every mode a chunk
    steps each env ``chunk_calls`` times). Within a pair the order alternates between rounds.
    """
    raw = RawProcesses(n, k, env_config)
    out: dict = {"actors": n, "envs_per_actor": k, "calls_per_chunk": chunk_calls, "rounds": rounds}
    pairs: dict[str, list] = {}
    raw_idle = []
    lost = 0
    try:
        for groups, modes in PHASES:
            pool_config = SimPoolConfig(
                num_actors=n,
                envs_per_actor=k,
                groups_per_actor=groups,
                num_cpus_per_actor=1,
                simulator_resource_per_actor=1,
            )
            with SimulatorPool(pool_config, DriveEnvFactory(env_config), cluster_config.simulator_resource) as pool:
                driver = PoolDriver(pool, exclude_pids=raw.pids)
                if groups == 1:
                    out["ray_call_latency"] = measure_call_latency(pool, latency_calls)
                    out["actors_in_cpu_accounting"] = set(pool.pids()) <= set(_tree_cpu(os.getpid(), set()))
                raw.reset(seed, warmup)
                driver.reset(seed, warmup)
                runners = {
                    "sync": driver.run_sync,
                    "pipelined": driver.run_pipelined,
                    "double_buffered": driver.run_pipelined,
                    "sync_grouped": driver.run_sync,
                }
                for mode in modes:
                    pairs[mode] = []
                for r in range(rounds):
                    for mode in modes:
                        if r % 2 == 0:
                            raw_chunk = raw.run(chunk_calls)
                            pool_chunk = runners[mode](chunk_calls)
                        else:
                            pool_chunk = runners[mode](chunk_calls)
                            raw_chunk = raw.run(chunk_calls)
                        pairs[mode].append((raw_chunk, pool_chunk))
                        raw_idle.append(raw_chunk["cpu"]["driver_and_ray_cpu_cores"])
                    _progress(
                        f"  groups_per_actor={groups} round {r + 1}/{rounds}: "
                        + ", ".join(
                            f"{mode} {_rate([pairs[mode][-1][1]]):.1f} vs raw {_rate([pairs[mode][-1][0]]):.1f}"
                            for mode in modes
                        )
                        + " steps/s"
                    )
                lost += driver.lost_rows
        out["reply_pickle_bytes"] = raw.reply_bytes()
    finally:
        raw.close()
    out["lost_rows"] = lost
    out["driver_and_ray_cpu_cores_during_raw"] = round(float(np.mean(raw_idle)), 3)
    for mode in pairs:
        out[mode] = _compare(pairs[mode], rng)
    return out


def measure_call_latency(pool: SimulatorPool, calls: int) -> dict:
    """Round trip of a trivial actor method (``pid``): the fixed per-call cost of Ray here."""
    actor = pool.actors[0]
    ray.get(actor.pid.remote())
    samples = []
    for _ in range(calls):
        started = time.perf_counter()
        ray.get(actor.pid.remote())
        samples.append(time.perf_counter() - started)
    return {
        "calls": calls,
        "median_ms": round(1e3 * statistics.median(samples), 3),
        "p90_ms": round(1e3 * float(np.percentile(samples, 90)), 3),
    }


def calibrate(k: int, env_config: DriveEnvConfig, seconds: float, warmup: int, seed: int) -> dict:
    """In-process rate of actor 0's envs (no Ray running), to size the chunks."""
    host = SimulatorHost(DriveEnvFactory(env_config), list(range(k)))
    host.reset([derive_seed(seed, g) for g in range(k)])
    actions = host.expert_actions()
    for _ in range(warmup):
        actions = _expert_from(host.step(actions, with_expert=True))
    calls = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        actions = _expert_from(host.step(actions, with_expert=True))
        calls += 1
    elapsed = time.perf_counter() - t0
    return {
        "calls": calls,
        "steps": calls * k,
        "seconds": round(elapsed, 3),
        "steps_per_s": round(calls * k / elapsed, 2),
    }
