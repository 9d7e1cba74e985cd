"""Shared test setup: process environment for Ray / pygame, and a small multi-node local Ray cluster.

The environment variables must be set before anything imports ray or pygame, hence module level here.
"""

from __future__ import annotations

import os

os.environ.setdefault("RAY_AUTH_MODE", "disabled")  # Ray 2.60 enables token auth by default
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("RAY_DEDUP_LOGS", "0")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # headless pygame rendering
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

from collections.abc import Iterator  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from typing import Any  # noqa: E402

import pytest  # noqa: E402


def _free_port() -> int:
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@dataclass
class RayTestCluster:
    """A running heterogeneous test cluster: a bare head, a "sim" node and a "learner" node."""

    cluster: Any  # ray.cluster_utils.Cluster
    head_node_id: str
    sim_node_id: str
    learner_node_id: str


@pytest.fixture(scope="session")
def ray_cluster() -> Iterator[RayTestCluster]:
    """Three-node Ray cluster on this machine, the driver connected to it (~1.5 GiB, a few seconds).

    The head offers no custom resources, so anything requiring "sim" or "learner" must land on the
    corresponding node: placement bugs show up as wrong node ids instead of passing by accident.
    """
    import ray
    from ray.cluster_utils import Cluster

    from clear.cluster.connection import ClusterConfig, connect

    cluster = Cluster(
        initialize_head=True,
        head_node_args={
            "num_cpus": 1,
            "include_dashboard": True,  # Ray Train needs the state API (dashboard) on the head
            "dashboard_port": _free_port(),  # the default 8265 may be taken by another local Ray
            "resources": {},
            # Notice a removed node in ~2 s instead of ~15 s (period x threshold); a live but slow node
            # still has the default 10 s per health check before a check counts as failed.
            "_system_config": {"health_check_period_ms": 500, "health_check_failure_threshold": 4},
        },
    )
    try:
        sim_node = cluster.add_node(num_cpus=2, resources={"sim": 2})
        learner_node = cluster.add_node(num_cpus=1, resources={"learner": 1})
        cluster.wait_for_nodes()
        connect(ClusterConfig(address=cluster.address))
        yield RayTestCluster(
            cluster=cluster,
            head_node_id=cluster.head_node.node_id,
            sim_node_id=sim_node.node_id,
            learner_node_id=learner_node.node_id,
        )
    finally:
        ray.shutdown()
        cluster.shutdown()
