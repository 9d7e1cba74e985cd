"""sim_throughput's CPU accounting and per-suite raw rate (split out of ``sim_throughput.py``).

The machine may be shared, so every measurement records how much CPU *other* processes used during its
window (system busy time from /proc/stat minus this process tree's) and can be redone when contended.
"""

from __future__ import annotations

import os
import time

import numpy as np

from clear.benchmarking import progress
from clear.envs import DriveEnv, make_env_config
from clear.rollout import derive_seed


def _progress(message: str) -> None:
    progress("sim_throughput", message)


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
        _progress(
            f"  {label}: other processes used {result['cpu']['foreign_cpu_cores']} cores during the window"
            + ("; measuring again" if attempt < retries else "; keeping it (flagged as contended)")
        )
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
