"""Cluster operations: connecting to Ray, the learner group, the resource-fit check, CARLA server supervision.

Placement is by Ray custom resource tags (simulator, learner); the numbers live in configs and ``infra/``.
"""

from clear.cluster.connection import ClusterConfig, connect, shutdown

__all__ = ["ClusterConfig", "connect", "shutdown"]
