"""sim_throughput's two kinds of unit: bare env processes and a driven ``SimulatorPool`` (split out).

Both run the same ``SimulatorHost`` code on the same envs and seeds; each ``run(calls)`` returns per-unit
step counts and clocks for one chunk, plus the chunk's CPU accounting (``_sim_cpu.CpuWatch``).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import time
import warnings

import ray
from _sim_cpu import CpuWatch

from clear.envs import DriveEnvConfig, DriveEnvFactory
from clear.rollout import SimulatorHost, SimulatorPool, derive_seed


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
                conn.send(
                    (
                        "ok",
                        {
                            "calls": argument,
                            "steps": after["steps"] - before["steps"],
                            "seconds": elapsed,
                            "wall_s": elapsed,
                            "env_seconds": after["env_seconds"] - before["env_seconds"],
                            "step_call_seconds": after["step_call_seconds"] - before["step_call_seconds"],
                            "remote_calls": after["step_calls"] - before["step_calls"],
                            "cpu_s": time.process_time() - cpu0,
                        },
                    )
                )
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
            proc = ctx.Process(
                target=_raw_worker_main, args=(child, env_config, list(range(p * k, (p + 1) * k))), daemon=True
            )
            proc.start()
            self._conns.append(parent)
            self._procs.append(proc)
        self.pids = {proc.pid for proc in self._procs}

    def _all(self, command: str, argument=None, timeout_s: float = 1800.0) -> list:
        for conn in self._conns:
            conn.send((command, argument))
        replies = []
        for conn, proc in zip(self._conns, self._procs, strict=True):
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
        cpu["driver_and_ray_cpu_cores"] = round(
            cpu.get("own_cpu_cores", 0.0) - sum(u["cpu_s"] for u in units) / max(u["seconds"] for u in units), 3
        )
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
        return {"units": [_actor_unit(b, a, calls, elapsed) for b, a in zip(before, after, strict=True)], "cpu": cpu}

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
            pool.submit_step(q, self.actions[q * m : (q + 1) * m], with_expert=True)
        in_flight = list(range(pool.num_groups))
        while in_flight:
            (q,) = pool.wait(in_flight)
            batch = pool.collect([q])
            in_flight.remove(q)
            done[q] += 1
            self.lost_rows += int(batch.lost.sum())
            actions = [info["expert_action"] for info in batch.infos]
            if done[q] >= calls:  # this group's share of the chunk is done; do not re-submit it
                new_actions[q * m : (q + 1) * m] = actions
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
        return {"units": [_actor_unit(b, a, calls, e) for b, a, e in zip(before, after, ends, strict=True)], "cpu": cpu}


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
