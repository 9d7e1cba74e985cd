"""What every benchmark in ``benchmarks/`` repeats: process environment, machine info, one JSON on stdout.

A benchmark script starts with::

    from clear.benchmarking import bench_environment
    bench_environment()  # before anything imports ray or pygame

and ends with ``emit(result)`` inside ``with json_stdout():``. Ray's driver and raylet print warnings to
stdout, so ``json_stdout`` points file descriptor 1 at stderr for the duration and keeps a private copy
of the real stdout for the one JSON object: a consumer can always ``json.loads`` the whole stdout.

Also here: ``machine_info`` (cores, torch threads, versions, load) that every JSON carries under
``"machine"``, ``core_seconds`` (CPU time of this process, all its threads) and ``ideal_rate``, the
samples/s limit that ``rl_throughput`` reports the pipeline against.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import sys
import time
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path
from typing import IO, Any

BENCH_ENV = {
    "RAY_AUTH_MODE": "disabled",  # Ray 2.60 enables token auth by default
    "RAY_USAGE_STATS_ENABLED": "0",
    "RAY_DEDUP_LOGS": "0",
    "SDL_VIDEODRIVER": "dummy",  # headless pygame rendering
    "SDL_AUDIODRIVER": "dummy",
}
_PACKAGES = ("torch", "numpy", "ray", "highway-env", "gymnasium", "transformers", "stable-baselines3")
_json_stream: IO[str] | None = None


def bench_environment() -> None:
    """Set the process environment every benchmark needs (call before importing ray or pygame)."""
    for key, value in BENCH_ENV.items():
        os.environ.setdefault(key, value)


def machine_info() -> dict[str, Any]:
    """Cores, torch threads, package versions and load: what a reader needs to compare two JSONs."""
    versions: dict[str, str | None] = {}
    for package in _PACKAGES:
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = None
    info: dict[str, Any] = {
        "cpu_count": os.cpu_count(),
        "usable_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "versions": versions,
        "load_average_1m": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
    }
    if "torch" in sys.modules:  # importing torch only to report its threads would cost a benchmark seconds
        torch = sys.modules["torch"]
        info["torch_threads"] = torch.get_num_threads()
        info["torch_interop_threads"] = torch.get_num_interop_threads()
    return info


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask), the ``cores`` of ``ideal_rate``."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def core_seconds() -> float:
    """CPU seconds this process has used so far, summed over its threads (user + system)."""
    return time.process_time()


def machine_cpu() -> tuple[float, float]:
    """(busy, total) CPU jiffies of the whole machine so far, from /proc/stat (idle and iowait are not busy).

    The share busy over a window, ``d(busy) / d(total)``, says whether every core was working: near 1, a
    run is CPU-bound here and only less work per sample (not better scheduling) makes it faster.
    """
    fields = [float(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = fields[3] + fields[4]
    return sum(fields) - idle, sum(fields)


def busy_share(before: tuple[float, float], after: tuple[float, float]) -> float | None:
    """Share of the machine's CPU time busy between two ``machine_cpu`` readings (None if no time passed)."""
    total = after[1] - before[1]
    return (after[0] - before[0]) / total if total > 0 else None


def ideal_rate(
    cores: float, env_core_s_per_step: float, vla_core_s_per_sample: float, ppo_core_s_per_sample: float
) -> float:
    """The samples/s limit of a machine with ``cores`` cores for one trained sample's work.

    Every trained sample costs one env step, one frozen-VLA forward (at the batch the sampler uses) and
    its share of the PPO update; each term is CPU time measured on its own. With perfect overlap and no
    overhead the cores can do no more than ``cores / (sum of the three)`` samples per second.
    """
    per_sample = env_core_s_per_step + vla_core_s_per_sample + ppo_core_s_per_sample
    if cores <= 0 or per_sample <= 0:
        raise ValueError(f"ideal_rate needs cores > 0 and a positive cost per sample, got {cores}, {per_sample}")
    return cores / per_sample


def connect_fresh_local_ray(cluster_config: Any) -> None:
    """``clear.cluster.connection.connect`` to a new embedded Ray, never one found running: with
    address=None, ray.init() joins the cluster recorded in /tmp/ray/ray_current_cluster if it is alive
    (e.g. a test session beside the benchmark); RAY_ADDRESS=local forces a fresh one."""
    from clear.cluster.connection import connect

    previous_address = os.environ.get("RAY_ADDRESS")
    os.environ["RAY_ADDRESS"] = "local"
    try:
        connect(cluster_config)
    finally:
        if previous_address is None:
            os.environ.pop("RAY_ADDRESS", None)
        else:
            os.environ["RAY_ADDRESS"] = previous_address


def progress(benchmark: str, message: str) -> None:
    """One progress line on stderr (stdout is reserved for the JSON object)."""
    print(f"[{benchmark} {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


@contextlib.contextmanager
def json_stdout() -> Iterator[None]:
    """Route fd 1 to stderr inside the block; ``emit`` writes to the real stdout."""
    global _json_stream
    sys.stdout.flush()
    saved = os.dup(1)
    _json_stream = os.fdopen(os.dup(saved), "w")
    os.dup2(2, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        _json_stream.close()
        _json_stream = None


def emit(result: dict[str, Any]) -> None:
    """Print ``result`` as the benchmark's one JSON object (with ``machine`` info added if missing)."""
    result.setdefault("machine", machine_info())
    text = json.dumps(result, indent=2, default=_jsonable)
    stream = _json_stream if _json_stream is not None else sys.stdout
    print(text, file=stream, flush=True)


def _jsonable(value: Any) -> Any:
    """numpy scalars and arrays, paths: what benchmarks put in results without thinking about JSON."""
    if hasattr(value, "tolist"):
        return value.tolist()
    return str(value)
