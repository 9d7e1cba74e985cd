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

import os

os.environ.setdefault("RAY_AUTH_MODE", "disabled")  # Ray 2.60 enables token auth by default
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("RAY_DEDUP_LOGS", "0")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # headless pygame rendering
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import multiprocessing as mp  # noqa: E402
import pickle  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402
import ray  # noqa: E402

from clear.envs import DriveEnv, DriveEnvConfig, DriveEnvFactory, make_env_config  # noqa: E402
from clear.envs.routes import SUITES  # noqa: E402
from clear.platform import (  # noqa: E402
    ClusterConfig,
    SimPoolConfig,
    SimulatorHost,
    SimulatorPool,
    connect,
    derive_seed,
    shutdown,
)

TARGET_OVERHEAD_PCT = 5.0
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
# Pool phases: one pool per groups_per_actor value, each driven in these modes.
PHASES = ((1, ("sync", "pipelined")), (2, ("double_buffered", "sync_grouped")))


def _progress(message: str) -> None:
    print(f"[sim_throughput {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------------------
# CPU accounting: the machine may be shared, so every measurement records how much CPU *other*
# processes used during its window (system busy time from /proc/stat minus this process tree's).

_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
CONTENDED_FOREIGN_CORES = 0.10  # a window where other processes used more than this is flagged


def _system_busy_s() -> float | None:
    try:
        with open("/proc/stat") as f:
            values = [int(v) for v in f.readline().split()[1:9]]  # user nice system idle iowait irq softirq steal
    except OSError:
        return None
    return (sum(values) - values[3] - values[4]) / _CLK_TCK


def _process_table() -> dict[int, tuple[int, float]]:
    """pid -> (ppid, user+system CPU seconds) for every readable process."""
    table = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        table[int(name)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / _CLK_TCK)
    return table


def _tree_cpu(root: int, exclude: set[int]) -> dict[int, float]:
    """CPU seconds of ``root`` and all its descendants (Ray's GCS, raylet and workers included)."""
    table = _process_table()
    children: dict[int, list[int]] = {}
    for pid, (ppid, _) in table.items():
        children.setdefault(ppid, []).append(pid)
    out, stack = {}, [root]
    while stack:
        pid = stack.pop()
        if pid in table and pid not in exclude:
            out[pid] = table[pid][1]
        stack.extend(children.get(pid, []))
    return out


class CpuWatch:
    """Foreign CPU load during a window: other processes' CPU use, in cores."""

    def __init__(self, exclude: set[int] | None = None):
        self.exclude = exclude or set()
        self.sys0 = _system_busy_s()
        self.tree0 = _tree_cpu(os.getpid(), self.exclude)
        self.t0 = time.perf_counter()

    def stop(self, extra_own_cpu_s: float = 0.0) -> dict:
        wall = time.perf_counter() - self.t0
        sys1 = _system_busy_s()
        tree1 = _tree_cpu(os.getpid(), self.exclude)
        if self.sys0 is None or sys1 is None or wall <= 0:
            return {"foreign_cpu_cores": None, "contended": False}
        own = sum(cpu - self.tree0.get(pid, 0.0) for pid, cpu in tree1.items()) + extra_own_cpu_s
        foreign = max(0.0, (sys1 - self.sys0) - own) / wall
        return {
            "own_cpu_cores": round(own / wall, 3),
            "foreign_cpu_cores": round(foreign, 3),
            "contended": bool(foreign > CONTENDED_FOREIGN_CORES),
        }


def with_retries(label: str, measure, retries: int) -> dict:
    """Run ``measure()``; redo it (up to ``retries`` times) while other processes loaded the CPUs."""
    attempts = []
    for attempt in range(retries + 1):
        result = measure()
        attempts.append(result["cpu"]["foreign_cpu_cores"])
        if not result["cpu"]["contended"]:
            break
        _progress(f"  {label}: other processes used {result['cpu']['foreign_cpu_cores']} cores during the window"
                  + ("; measuring again" if attempt < retries else "; keeping it (flagged as contended)"))
        time.sleep(2.0)
    result["cpu"]["attempts_foreign_cpu_cores"] = attempts
    return result


# --------------------------------------------------------------------------------------------------
# 1. Raw per-suite rate in this process


def measure_raw_suite(suite: str, n_envs: int, seconds: float, seed: int) -> dict:
    """Step ``n_envs`` envs of ``suite`` round-robin with expert actions for ``seconds``."""
    envs = [DriveEnv(make_env_config(suite=suite, route_id=None)) for _ in range(n_envs)]
    t_reset = t_step = t_expert = 0.0
    resets = episodes = steps = 0
    vehicles: list[int] = []
    actions = []
    for i, env in enumerate(envs):
        started = time.perf_counter()
        env.reset(seed=derive_seed(seed, i))
        t_reset += time.perf_counter() - started
        resets += 1
        started = time.perf_counter()
        actions.append(env.expert_action())
        t_expert += time.perf_counter() - started
    watch = CpuWatch()
    wall_start = time.perf_counter()
    while time.perf_counter() - wall_start < seconds:
        for i, env in enumerate(envs):
            started = time.perf_counter()
            _, _, terminated, truncated, _ = env.step(actions[i])
            t_step += time.perf_counter() - started
            steps += 1
            vehicles.append(len(env.road.vehicles))  # includes the ego
            if terminated or truncated:
                episodes += 1
                started = time.perf_counter()
                env.reset(seed=derive_seed(seed, i, episodes))
                t_reset += time.perf_counter() - started
                resets += 1
            started = time.perf_counter()
            actions[i] = env.expert_action()
            t_expert += time.perf_counter() - started
    wall = time.perf_counter() - wall_start
    cpu = watch.stop()
    for env in envs:
        env.close()
    env_time = t_step + t_reset
    return {
        "envs": n_envs,
        "steps": steps,
        "resets": resets,
        "episodes_finished": episodes,
        "seconds": round(wall, 3),
        "env_only_steps_per_s": round(steps / env_time, 2),
        "with_expert_steps_per_s": round(steps / (env_time + t_expert), 2),
        "loop_steps_per_s": round(steps / wall, 2),
        "ms_per_step": round(1e3 * t_step / max(steps, 1), 3),
        "ms_per_reset": round(1e3 * t_reset / max(resets, 1), 3),
        "ms_per_expert_action": round(1e3 * t_expert / max(steps + n_envs, 1), 3),
        "mean_vehicles_incl_ego": round(float(np.mean(vehicles)), 2) if vehicles else None,
        "max_vehicles_incl_ego": int(max(vehicles)) if vehicles else None,
        "cpu": cpu,
    }


# --------------------------------------------------------------------------------------------------
# 2./3. Pool vs raw processes: paired, interleaved chunks of identical work


def _expert_from(results: list[tuple]) -> list:
    return [info["expert_action"] for (_, _, _, _, info) in results]


def _raw_worker_main(conn, env_config: DriveEnvConfig, env_indices: list[int]) -> None:
    """A bare env process: ``SimulatorHost`` (the actor's code) driven over a pipe, no Ray."""
    warnings.filterwarnings("ignore")
    host = actions = results = None
    while True:
        command, argument = conn.recv()
        try:
            if command == "stop":
                conn.send(("ok", None))
                return
            if command == "reset":
                if host is None:
                    host = SimulatorHost(DriveEnvFactory(env_config), env_indices)
                host.reset([derive_seed(argument, g) for g in env_indices])
                actions = host.expert_actions()
                conn.send(("ok", os.getpid()))
            elif command == "run":
                before = host.timing()
                cpu0 = time.process_time()
                t0 = time.perf_counter()
                for _ in range(argument):
                    results = host.step(actions, with_expert=True)
                    actions = _expert_from(results)
                elapsed = time.perf_counter() - t0
                after = host.timing()
                conn.send(("ok", {
                    "calls": argument,
                    "steps": after["steps"] - before["steps"],
                    "seconds": elapsed,
                    "wall_s": elapsed,
                    "env_seconds": after["env_seconds"] - before["env_seconds"],
                    "step_call_seconds": after["step_call_seconds"] - before["step_call_seconds"],
                    "remote_calls": after["step_calls"] - before["step_calls"],
                    "cpu_s": time.process_time() - cpu0,
                }))
            elif command == "reply_bytes":
                conn.send(("ok", len(pickle.dumps(results, protocol=5))))
            else:
                conn.send(("error", f"unknown command {command!r}"))
        except Exception as error:  # noqa: BLE001 - report to the driver instead of hanging it
            conn.send(("error", f"{type(error).__name__}: {error}"))


class RawProcesses:
    """``n`` persistent bare processes; process p hosts the global envs p*K..p*K+K-1, like actor p."""

    def __init__(self, n: int, k: int, env_config: DriveEnvConfig):
        ctx = mp.get_context("spawn")  # a fresh interpreter, like a Ray worker; never fork a Ray driver
        self._conns, self._procs = [], []
        for p in range(n):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_raw_worker_main, args=(child, env_config, list(range(p * k, (p + 1) * k))),
                               daemon=True)
            proc.start()
            self._conns.append(parent)
            self._procs.append(proc)
        self.pids = {proc.pid for proc in self._procs}

    def _all(self, command: str, argument=None, timeout_s: float = 1800.0) -> list:
        for conn in self._conns:
            conn.send((command, argument))
        replies = []
        for conn, proc in zip(self._conns, self._procs):
            if not conn.poll(timeout_s):
                raise TimeoutError(f"raw process {proc.pid} did not answer {command!r} within {timeout_s}s")
            status, value = conn.recv()
            if status != "ok":
                raise RuntimeError(f"raw process {proc.pid} failed on {command!r}: {value}")
            replies.append(value)
        return replies

    def reset(self, seed: int, warmup: int) -> None:
        self._all("reset", seed)
        if warmup:
            self._all("run", warmup)

    def run(self, calls: int) -> dict:
        watch = CpuWatch(exclude=self.pids)
        units = self._all("run", calls)
        cpu = watch.stop(extra_own_cpu_s=sum(u["cpu_s"] for u in units))
        # CPU of this process tree other than the env processes: the driver waiting, and Ray idling.
        cpu["driver_and_ray_cpu_cores"] = round(cpu.get("own_cpu_cores", 0.0)
                                                - sum(u["cpu_s"] for u in units) / max(u["seconds"] for u in units), 3)
        return {"units": units, "cpu": cpu}

    def reply_bytes(self) -> int:
        return self._all("reply_bytes")[0]

    def close(self) -> None:
        try:
            self._all("stop", timeout_s=30)
        except Exception:  # noqa: BLE001 - best effort
            pass
        for proc in self._procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()


class PoolDriver:
    """Drives a ``SimulatorPool`` with the expert's actions (computed in the actors, fed back)."""

    def __init__(self, pool: SimulatorPool, exclude_pids: set[int]):
        self.pool = pool
        self.exclude_pids = exclude_pids
        self.actions: list = []
        self.lost_rows = 0

    def reset(self, seed: int, warmup: int) -> None:
        self.pool.reset(seed=seed)
        self.actions = self.pool.expert_actions()
        for _ in range(warmup):
            self._take(self.pool.step(self.actions, with_expert=True))

    def _take(self, batch) -> None:
        self.lost_rows += int(batch.lost.sum())
        self.actions = [info["expert_action"] for info in batch.infos]

    def run_sync(self, calls: int) -> dict:
        pool = self.pool
        before = pool.timing()
        watch = CpuWatch(exclude=self.exclude_pids)
        t0 = time.perf_counter()
        for _ in range(calls):
            self._take(pool.step(self.actions, with_expert=True))
        elapsed = time.perf_counter() - t0
        cpu = watch.stop()
        after = pool.timing()
        return {"units": [_actor_unit(b, a, calls, elapsed) for b, a in zip(before, after)], "cpu": cpu}

    def run_pipelined(self, calls: int) -> dict:
        """Every group re-submitted as soon as its own reply is in (per actor with groups_per_actor=1)."""
        pool, m, gpa = self.pool, self.pool.envs_per_group, self.pool.groups_per_actor
        before = pool.timing()
        after: list[dict] = [{}] * pool.num_actors
        ends = [0.0] * pool.num_actors
        done = [0] * pool.num_groups
        finished = [0] * pool.num_actors  # groups of each actor done with the chunk
        new_actions = list(self.actions)
        watch = CpuWatch(exclude=self.exclude_pids)
        t0 = time.perf_counter()
        for q in range(pool.num_groups):
            pool.submit_step(q, self.actions[q * m:(q + 1) * m], with_expert=True)
        in_flight = list(range(pool.num_groups))
        while in_flight:
            (q,) = pool.wait(in_flight)
            batch = pool.collect([q])
            in_flight.remove(q)
            done[q] += 1
            self.lost_rows += int(batch.lost.sum())
            actions = [info["expert_action"] for info in batch.infos]
            if done[q] >= calls:  # this group's share of the chunk is done; do not re-submit it
                new_actions[q * m:(q + 1) * m] = actions
                a = q // gpa
                finished[a] += 1
                if finished[a] == gpa:
                    ends[a] = time.perf_counter() - t0
                    after[a] = ray.get(pool.actors[a].timing.remote())
                continue
            pool.submit_step(q, actions, with_expert=True)
            in_flight.append(q)
        cpu = watch.stop()
        self.actions = new_actions
        return {"units": [_actor_unit(b, a, calls, e) for b, a, e in zip(before, after, ends)], "cpu": cpu}


def _actor_unit(before: dict, after: dict, calls: int, seconds: float) -> dict:
    return {
        "calls": calls,
        "steps": int(after["steps"] - before["steps"]),
        "seconds": seconds,  # this actor's window as the driver saw it
        "wall_s": after["uptime_s"] - before["uptime_s"],  # the actor's own clock, for utilisation
        "env_seconds": after["env_seconds"] - before["env_seconds"],
        "step_call_seconds": after["step_call_seconds"] - before["step_call_seconds"],
        "remote_calls": after["step_calls"] - before["step_calls"],
    }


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
        per_unit.append({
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
        })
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
    return sum(sum(c["units"][u]["steps"] for c in chunks) / sum(c["units"][u]["seconds"] for c in chunks)
               for u in range(n_units))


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
        "target_decided_at_ci90": (bool(100 * (1 - high) > TARGET_OVERHEAD_PCT or 100 * (1 - low) <= TARGET_OVERHEAD_PCT)
                                   if len(used) >= 5 else None),
        "pairs": len(pairs),
        "pairs_used": len(used),
        "pairs_contended": len(pairs) - len(clean),
        "per_pair_pool_over_raw": [round(x, 3) for x in per_pair],
        "foreign_cpu_cores_max": max((c["cpu"]["foreign_cpu_cores"] or 0.0) for pair in pairs for c in pair),
    }


def measure_pool_vs_raw(n: int, k: int, env_config: DriveEnvConfig, cluster_config: ClusterConfig, chunk_calls: int,
                        rounds: int, warmup: int, seed: int, latency_calls: int, rng: np.random.Generator) -> dict:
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
            pool_config = SimPoolConfig(num_actors=n, envs_per_actor=k, groups_per_actor=groups, num_cpus_per_actor=1,
                                        simulator_resource_per_actor=1)
            with SimulatorPool(pool_config, DriveEnvFactory(env_config), cluster_config.simulator_resource) as pool:
                driver = PoolDriver(pool, exclude_pids=raw.pids)
                if groups == 1:
                    out["ray_call_latency"] = measure_call_latency(pool, latency_calls)
                    out["actors_in_cpu_accounting"] = set(pool.pids()) <= set(_tree_cpu(os.getpid(), set()))
                raw.reset(seed, warmup)
                driver.reset(seed, warmup)
                runners = {"sync": driver.run_sync, "pipelined": driver.run_pipelined,
                           "double_buffered": driver.run_pipelined, "sync_grouped": driver.run_sync}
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
                    _progress(f"  groups_per_actor={groups} round {r + 1}/{rounds}: " + ", ".join(
                        f"{mode} {_rate([pairs[mode][-1][1]]):.1f} vs raw {_rate([pairs[mode][-1][0]]):.1f}"
                        for mode in modes) + " steps/s")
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
    return {"calls": calls, "median_ms": round(1e3 * statistics.median(samples), 3),
            "p90_ms": round(1e3 * float(np.percentile(samples, 90)), 3)}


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
    return {"calls": calls, "steps": calls * k, "seconds": round(elapsed, 3),
            "steps_per_s": round(calls * k / elapsed, 2)}


# --------------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0,
                        help="duration of each measurement: per suite, and per (actors, mode) for the pool")
    parser.add_argument("--envs-per-actor", type=int, default=4, help="K: envs per actor / raw process")
    parser.add_argument("--suites", nargs="+", default=list(SUITES), choices=list(SUITES),
                        help="suites for the per-core raw rate")
    parser.add_argument("--chunk-seconds", type=float, default=1.0,
                        help="length of one interleaved chunk of the pool-vs-raw comparison")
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
        "machine": {
            "cpu_count": os.cpu_count(),
            "sched_affinity_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "python": platform.python_version(),
            "ray": ray.__version__,
            "numpy": np.__version__,
            "platform": platform.platform(),
        },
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
                "max_vehicles": defaults.max_vehicles,
            },
            "pool_env": {"suite": env_config.suite, "route_id": env_config.route_id},
            "raw_suites": list(args.suites),
            "cluster": {"embedded": cluster_config.address is None, "num_cpus": cluster_config.num_cpus,
                        "local_resources": dict(cluster_config.local_resources)},
            "sim_pool": {"num_cpus_per_actor": 1, "simulator_resource_per_actor": 1, "with_expert": True,
                         "groups_per_actor_by_mode": {mode: g for g, modes in PHASES for mode in modes}},
        },
        "target": {"max_overhead_pct": TARGET_OVERHEAD_PCT},
        "modes": MODES,
    }

    # 1. per-core raw rate per suite
    raw_suites = {}
    for suite in args.suites:
        _progress(f"raw env rate: suite {suite}, {k} envs, {seconds}s")
        raw_suites[suite] = with_retries(suite, lambda: measure_raw_suite(suite, k, seconds, SEED), 0 if args.quick else 1)
        _progress(f"  {raw_suites[suite]['env_only_steps_per_s']} env-only steps/s, "
                  f"{raw_suites[suite]['with_expert_steps_per_s']} incl. expert")
    result["raw_steps_per_s"] = raw_suites

    # chunk size: a chunk is the same number of batched calls for every actor / process
    calibration = calibrate(k, env_config, min(2.0, seconds), warmup, SEED)
    chunk_calls = max(1, int(round(chunk_seconds * calibration["steps_per_s"] / k)))
    result["config"]["calls_per_chunk"] = chunk_calls
    result["calibration_no_ray"] = calibration
    _progress(f"calibration: {calibration['steps_per_s']} steps/s in-process -> {chunk_calls} calls per chunk, "
              f"{rounds} rounds")

    # 2./3. pool vs raw processes
    comparisons: dict = {}
    _progress("starting embedded Ray")
    # With address=None, ray.init() joins the cluster recorded in /tmp/ray/ray_current_cluster if one is
    # alive (e.g. a test session running beside this benchmark); RAY_ADDRESS=local forces a fresh one.
    previous_address = os.environ.get("RAY_ADDRESS")
    os.environ["RAY_ADDRESS"] = "local"
    try:
        connect(cluster_config)
    finally:
        if previous_address is None:
            os.environ.pop("RAY_ADDRESS", None)
        else:
            os.environ["RAY_ADDRESS"] = previous_address
    try:
        result["config"]["cluster"]["ray_resources"] = {key: v for key, v in ray.cluster_resources().items()
                                                        if not key.startswith("node:")}
        for n in (1, 2):
            _progress(f"pool: {n} actor(s) vs {n} raw process(es), {k} envs each")
            comparisons[n] = measure_pool_vs_raw(n, k, env_config, cluster_config, chunk_calls, rounds, warmup, SEED,
                                                 20 if args.quick else 200, rng)
    finally:
        shutdown()

    result["pool_vs_raw"] = {str(n): c for n, c in comparisons.items()}
    comparison = []
    all_modes = [mode for _, modes in PHASES for mode in modes]
    for n, c in comparisons.items():
        for mode in all_modes:
            m = c[mode]
            comparison.append({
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
            })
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
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
