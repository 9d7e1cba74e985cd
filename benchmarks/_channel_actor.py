"""ray_channels' stand-in simulator actor (``StepActor``) and its measuring helpers: CPU meters, timed series,
graph building and teardown.
"""

from __future__ import annotations

import os
import pickle
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import ray
from ray.dag import InputNode, MultiOutputNode

NAME = "ray_channels"
OBS_SHAPES = {"tiny": (64, 128, 3), "paper": (2, 448, 448, 3)}
CONCURRENT = 4
GET_TIMEOUT_S = 30.0  # any single reply; a healthy one takes milliseconds
RECOVERY_DEADLINE_S = 90.0  # a crash test gives up (and says so) after this long
HOLD_PROBE_TIMEOUT_S = 2.0  # how long a stalled compiled read may wait in the held-replies probe
# Restarts as the simulator pool sets them; 0.1 CPU so the 12 actors of the concurrent setup (3 modes x 4) fit
# the 2-CPU embedded cluster at once (the stand-in step does no work worth a core).
ACTOR_OPTIONS = {"num_cpus": 0.1, "max_restarts": 3, "max_task_retries": 0}
_CLOCK_TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


class StepActor:
    """A simulator's step with the env taken out: a fresh observation per call, the action echoed as speed."""

    def __init__(self, shape: tuple[int, ...]):
        self.shape = tuple(shape)
        self.steps = 0

    def pid(self) -> int:
        return os.getpid()

    def step(self, action: float) -> dict[str, np.ndarray]:
        self.steps += 1
        return {
            "image": np.full(self.shape, self.steps % 256, dtype=np.uint8),
            "speed": np.array([action], dtype=np.float32),
        }

    def step_pickled(self, action: float) -> bytes:
        # protocol 4 keeps the array in-band: the driver's pickle.loads builds a private copy
        return pickle.dumps(self.step(action), protocol=4)


RemoteStepActor = ray.remote(StepActor)


# ---------------------------------------------------------------- measuring helpers


def _proc_cpu_s(pid: int | None) -> float | None:
    """User + system CPU seconds of another process (Linux /proc), None where it cannot be read."""
    if pid is None:
        return None
    try:
        with open(f"/proc/{pid}/stat") as handle:
            fields = handle.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / _CLOCK_TICKS
    except (OSError, IndexError, ValueError):
        return None


def _raylet_pid() -> int | None:
    try:  # private API: the embedded node's process table; only used to attribute CPU
        return ray._private.worker._global_node.all_processes["raylet"][0].process.pid
    except Exception:
        return None


class CpuMeter:
    """Driver, actor and raylet CPU seconds over a block of calls."""

    def __init__(self, actor_pids: list[int]):
        self.actor_pids = actor_pids
        self.raylet = _raylet_pid()

    def read(self) -> dict[str, float | None]:
        actors = [_proc_cpu_s(pid) for pid in self.actor_pids]
        return {
            "driver": time.process_time(),
            "actors": None if any(value is None for value in actors) else sum(actors),
            "raylet": _proc_cpu_s(self.raylet),
        }


def _delta(after: dict, before: dict) -> dict[str, float | None]:
    return {k: None if after[k] is None or before[k] is None else after[k] - before[k] for k in after}


class Series:
    """Latencies and CPU accumulated over alternating blocks of one mode."""

    def __init__(self, calls_per_round: int):
        self.calls_per_round = calls_per_round
        self.latencies: list[float] = []
        self.wall = 0.0
        self.cpu: dict[str, float | None] = {"driver": 0.0, "actors": 0.0, "raylet": 0.0}

    def run_block(self, one_round: Callable[[int], None], rounds: int, meter: CpuMeter, start: int) -> None:
        before, began = meter.read(), time.perf_counter()
        for i in range(rounds):
            t0 = time.perf_counter()
            one_round(start + i)
            self.latencies.append(time.perf_counter() - t0)
        self.wall += time.perf_counter() - began
        for key, value in _delta(meter.read(), before).items():
            self.cpu[key] = None if value is None or self.cpu[key] is None else self.cpu[key] + value

    def summary(self) -> dict[str, Any]:
        lat = np.asarray(self.latencies) * 1e6
        calls = len(self.latencies) * self.calls_per_round
        per_call = {k: None if v is None else round(v / calls * 1e6, 2) for k, v in self.cpu.items()}
        return {
            "calls": calls,
            "latency_us_median": round(float(np.median(lat)), 1),
            "latency_us_p90": round(float(np.percentile(lat, 90)), 1),
            "latency_us_mean": round(float(lat.mean()), 1),
            "latency_is_per": "call" if self.calls_per_round == 1 else f"round of {self.calls_per_round} calls",
            "calls_per_s": round(calls / self.wall, 1),
            "us_per_call": round(self.wall / calls * 1e6, 1),
            "driver_cpu_us_per_call": per_call["driver"],
            "actors_cpu_us_per_call": per_call["actors"],
            "raylet_cpu_us_per_call": per_call["raylet"],
        }


def _action(i: int) -> float:
    return float(i % 1000) * 0.01


def _check(obs: dict, action: float, shape: tuple[int, ...]) -> None:
    """Every reply is the one asked for (the action comes back as speed) and has the right image."""
    image, speed = obs["image"], obs["speed"]
    if image.shape != shape or image.dtype != np.uint8 or speed[0] != np.float32(action):
        raise AssertionError(f"wrong reply: image {image.shape} {image.dtype}, speed {speed} for action {action}")


def _error(exc: BaseException) -> dict[str, Any]:
    return {
        "type": type(exc).__name__,
        "mro": [cls.__name__ for cls in type(exc).__mro__[1:4]],
        "message": " ".join(str(exc).split())[:300],
    }


def _make_actors(shape: tuple[int, ...], count: int) -> tuple[list, list[int]]:
    actors = [RemoteStepActor.options(**ACTOR_OPTIONS).remote(shape) for _ in range(count)]
    pids = ray.get([actor.pid.remote() for actor in actors], timeout=120)
    return actors, pids


def _serialized_bytes(shape: tuple[int, ...]) -> int:
    """The reply's size in a channel: serialized data plus metadata (what the channel checks on write)."""
    context = ray._private.worker.global_worker.get_serialization_context()
    serialized = context.serialize(StepActor(shape).step(0.0))
    return int(serialized.total_bytes + len(serialized.metadata))


def _compile(node, buffer_bytes: int | None) -> tuple[Any, float]:
    began = time.perf_counter()
    compiled = node.experimental_compile(_buffer_size_bytes=buffer_bytes)
    return compiled, time.perf_counter() - began


def _single_graph(actor):
    with InputNode() as inp:
        node = actor.step.bind(inp)
    return node


def _multi_graph(actors):
    with InputNode() as inp:
        node = MultiOutputNode([actor.step.bind(inp[k]) for k, actor in enumerate(actors)])
    return node


def _teardown(compiled) -> float | dict:
    began = time.perf_counter()
    try:
        compiled.teardown()
    except Exception as exc:  # a graph a crash already shut down may complain; the time still counts
        return {"error": _error(exc), "s": round(time.perf_counter() - began, 3)}
    return round(time.perf_counter() - began, 3)


def _idle_cpu_fraction(pids: list[int], seconds: float) -> float | None:
    """CPU seconds the actors burn per wall second while nobody calls them (a polling channel would show)."""
    before = [_proc_cpu_s(pid) for pid in pids]
    time.sleep(seconds)
    after = [_proc_cpu_s(pid) for pid in pids]
    if any(v is None for v in before + after):
        return None
    return round((sum(after) - sum(before)) / seconds, 4)
