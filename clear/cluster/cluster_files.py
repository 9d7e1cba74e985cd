"""Cluster files as node types: a Ray cluster launcher YAML or a KubeRay ``RayCluster`` manifest.

``load_cluster`` reads either kind into a ``Cluster`` (its head and worker node types, each with what one
node advertises to Ray and how many there may be), checking every resource value; ``resource_fit`` packs
a config's bundles onto them. A file that cannot be read so raises ``ClusterFileError`` naming the key.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# Ray advertises this resource on every node with a GPU, with the value 1 whatever the GPU count
# (ray/_private/resource_and_label_spec.py): it tells which node, not how many accelerators.
ACCELERATOR_PREFIX = "accelerator_type:"


class ClusterFileError(ValueError):
    """A cluster file that cannot be read as node types; the message names the offending key."""


@dataclass(frozen=True)
class NodeType:
    """One kind of node and how many of it the cluster may have."""

    name: str
    resources: Mapping[str, float]  # what one node advertises to Ray
    max_count: int


@dataclass(frozen=True)
class Cluster:
    name: str  # the file it was read from
    head: NodeType  # always there (max_count 1)
    workers: tuple[NodeType, ...]  # started as needed, up to each one's max_count
    max_workers: int | None = None  # the launcher's global cap on worker nodes (None: only per-type caps)

    @property
    def node_types(self) -> tuple[NodeType, ...]:
        return (self.head, *self.workers)


# --- what the cluster offers ------------------------------------------------------------------------


def _checked_resources(resources: Mapping[str, Any], key: str) -> dict[str, float]:
    out = {}
    for name, value in resources.items():
        if not isinstance(value, (int, float)) or isinstance(value, bool) or value < 0:
            raise ClusterFileError(f"{key}.{name}: must be a number >= 0, got {value!r}")
        if name.startswith(ACCELERATOR_PREFIX) and value != 1:
            raise ClusterFileError(
                f"{key}.{name}: Ray advertises {ACCELERATOR_PREFIX}* once per node (value 1), got {value}; "
                "use a custom tag (e.g. learner: 8) to count slots per node"
            )
        out[str(name)] = float(value)
    return out


def launcher_cluster(config: Mapping[str, Any], name: str = "launcher config") -> Cluster:
    """Node types of a Ray cluster launcher config: the head (1) and each worker type (its max_workers)."""
    node_types = config.get("available_node_types")
    head = config.get("head_node_type")
    if not isinstance(node_types, Mapping) or head not in node_types:
        raise ClusterFileError(f"{name}: needs available_node_types with the head_node_type {head!r} among them")
    global_max = config.get("max_workers")
    types = {}
    for type_name, spec in node_types.items():
        key = f"available_node_types.{type_name}"
        if "resources" not in spec:
            raise ClusterFileError(f"{key}.resources: missing; declare what the node offers so it can be checked")
        # A worker type without its own max_workers may use up to the global cap (the launcher's rule).
        count = 1 if type_name == head else int(spec.get("max_workers", global_max or 0))
        types[type_name] = NodeType(str(type_name), _checked_resources(spec["resources"], f"{key}.resources"), count)
    workers = tuple(t for type_name, t in types.items() if type_name != head)
    return Cluster(name, types.pop(head), workers, int(global_max) if global_max is not None else None)


def _quantity(value: Any, key: str) -> float:
    """A Kubernetes CPU/GPU quantity ("8", 8, "500m") as a number."""
    text = str(value).strip()
    try:
        return float(text[:-1]) / 1000 if text.endswith("m") else float(text)
    except ValueError:
        raise ClusterFileError(f"{key}: {value!r} is not a CPU/GPU quantity") from None


def _kuberay_group(group: Mapping[str, Any], key: str) -> dict[str, float]:
    """What one pod of a KubeRay group advertises: rayStartParams first, else the container's limits
    (as the operator fills in num-cpus / num-gpus), plus the custom tags of rayStartParams.resources."""
    params = group.get("rayStartParams") or {}
    containers = group.get("template", {}).get("spec", {}).get("containers") or [{}]
    limits = (containers[0].get("resources") or {}).get("limits") or {}  # the Ray container comes first
    resources: dict[str, float] = {}
    if "num-cpus" in params:
        resources["CPU"] = _quantity(params["num-cpus"], f"{key}.rayStartParams.num-cpus")
    elif "cpu" in limits:
        resources["CPU"] = _quantity(limits["cpu"], f"{key}.template.spec.containers[0].resources.limits.cpu")
    if "num-gpus" in params:
        resources["GPU"] = _quantity(params["num-gpus"], f"{key}.rayStartParams.num-gpus")
    elif "nvidia.com/gpu" in limits:
        gpu_key = f"{key}.template.spec.containers[0].resources.limits.nvidia.com/gpu"
        resources["GPU"] = _quantity(limits["nvidia.com/gpu"], gpu_key)
    if "resources" in params:
        # The operator strips surrounding quotes and reads JSON (ray-operator/controllers/ray/common/pod.go);
        # the shell-escaped form '"{\"a\": 1}"' of KubeRay's samples is accepted too.
        text = str(params["resources"]).strip("'\"` ")
        try:
            custom = json.loads(text if '\\"' not in text else text.replace('\\"', '"'))
        except ValueError:
            raise ClusterFileError(
                f"{key}.rayStartParams.resources: not a JSON object: {params['resources']!r}"
            ) from None
        if not isinstance(custom, dict):
            raise ClusterFileError(f"{key}.rayStartParams.resources: not a JSON object: {params['resources']!r}")
        resources.update(custom)
    return _checked_resources(resources, key)


def kuberay_cluster(manifest: Mapping[str, Any], name: str = "RayCluster") -> Cluster:
    """Node types of a KubeRay RayCluster: the head pod (1) and each worker group (maxReplicas x numOfHosts)."""
    spec = manifest.get("spec") or {}
    if manifest.get("kind") != "RayCluster" or "headGroupSpec" not in spec:
        raise ClusterFileError(f"{name}: kind must be RayCluster with spec.headGroupSpec")
    head = NodeType("head", _kuberay_group(spec["headGroupSpec"], "spec.headGroupSpec"), 1)
    workers = []
    for i, group in enumerate(spec.get("workerGroupSpecs") or []):
        key = f"spec.workerGroupSpecs[{i}]"
        count = int(group.get("maxReplicas", group.get("replicas", 0))) * int(group.get("numOfHosts", 1))
        workers.append(NodeType(str(group.get("groupName", key)), _kuberay_group(group, key), count))
    return Cluster(name, head, tuple(workers))


def load_cluster(path: str | Path) -> Cluster:
    """A cluster file of either kind (a launcher YAML, or a KubeRay manifest holding a RayCluster)."""
    import yaml

    documents = [d for d in yaml.safe_load_all(Path(path).read_text()) if d]
    for document in documents:
        if document.get("kind") == "RayCluster":
            return kuberay_cluster(document, str(path))
    if len(documents) == 1 and "available_node_types" in documents[0]:
        return launcher_cluster(documents[0], str(path))
    raise ClusterFileError(f"{path}: neither a Ray launcher config (available_node_types) nor a RayCluster")
