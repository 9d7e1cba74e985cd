"""On a multi-node Ray cluster: refuse output folders and inputs that some node cannot see, before any work.

Why: ``job_paths`` refuses relative paths in a Ray job, but an absolute path can still be local to the
driver's node (``/tmp/runs``, a home folder, a disk only the head mounts). Prep tasks and Ray Train
learners on other nodes would then write shards and checkpoints where the driver never looks, or fail
hours in when they cannot find the dataset or the pretrained VLA. So, once connected: the driver writes
a marker into every output folder, and one zero-CPU task pinned to each alive node checks that it sees
every marker and every input file; the first path a node does not see is a ``ConfigError`` naming the
config key, the path and the node. Storage URIs (``s3://``, ``gs://``) are skipped: every node reaches
them the same way; so are inputs in an object-store runs_root's cache, which each node fetches itself.
A one-node cluster (every local run) has nothing to check and starts no task.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from clear.config import ConfigError
from clear.runs.store import cache_folder, uri_scheme

MARKER_PREFIX = ".clear-shared-storage-"
# (node id, paths) -> for each path, whether that node sees it. The default runs a task on the node.
Probe = Callable[[str, Sequence[str]], list[bool]]


def _sees(paths: Sequence[str]) -> list[bool]:
    return [os.path.exists(path) for path in paths]


def ray_probe(node_id: str, paths: Sequence[str]) -> list[bool]:
    """Whether node ``node_id`` sees each path: a task pinned to it (hard affinity, no CPU taken)."""
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    task = ray.remote(num_cpus=0)(_sees).options(
        scheduling_strategy=NodeAffinitySchedulingStrategy(node_id=node_id, soft=False)
    )
    seen: list[bool] = ray.get(task.remote(list(paths)), timeout=120)
    return list(seen)


def alive_nodes() -> list[dict[str, Any]]:
    import ray

    return [node for node in ray.nodes() if node.get("Alive")]


def check_shared_storage(
    outputs: Mapping[str, str],
    inputs: Mapping[str, str] | None = None,
    *,
    nodes: Sequence[Mapping[str, Any]] | None = None,
    probe: Probe = ray_probe,
) -> list[str]:
    """Every alive node sees each output folder (``key -> path``, created here) and each input
    (``key -> path``); raises ``ConfigError`` naming the first key a node does not see. Returns the ids
    of the nodes checked (none on a one-node cluster). Call it after ``connect``."""
    nodes = alive_nodes() if nodes is None else list(nodes)
    if len(nodes) < 2:
        return []
    checked: dict[str, str] = {}  # marker or input path -> config key
    markers: list[Path] = []
    try:
        for key, value in outputs.items():
            if uri_scheme(str(value)) is not None:
                continue
            folder = Path(value)
            folder.mkdir(parents=True, exist_ok=True)
            marker = folder / f"{MARKER_PREFIX}{uuid.uuid4().hex}"
            marker.write_text("written by the driver; every node must see it\n")
            markers.append(marker)
            checked[str(marker)] = key
        # Under an object-store runs_root the inputs are cache paths that each node fetches for itself.
        caches = [cache for cache in map(cache_folder, outputs.values()) if cache is not None]
        for key, value in (inputs or {}).items():
            if uri_scheme(str(value)) is None and not any(Path(value).resolve().is_relative_to(c) for c in caches):
                checked[str(value)] = key
        paths = list(checked)
        for node in nodes:
            seen = probe(str(node["NodeID"]), paths)
            for path, visible in zip(paths, seen, strict=True):
                if not visible:
                    key = checked[path]
                    value = {**(inputs or {}), **outputs}[key]
                    where = node.get("NodeManagerAddress", "?")
                    raise ConfigError(
                        f"config key '{key}': {value!r} is not on storage every node sees: node {where} "
                        f"(id {str(node['NodeID'])[:12]}) does not see it; use a mount every node shares "
                        "(NFS, EFS) or a storage URI"
                    )
        return [str(node["NodeID"]) for node in nodes]
    finally:
        for marker in markers:
            marker.unlink(missing_ok=True)
