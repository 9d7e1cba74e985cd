"""Connecting to Ray: an embedded single-machine cluster or an existing heterogeneous one.

Why: the paper's pipeline pins simulators and the learner to different machines through Ray custom
resources (e.g. ``accelerator_type:V100`` for simulator nodes). Locally the embedded node advertises
the same resource tags (``sim``, ``learner``), so exactly the same actor placement code runs on a
laptop and on the cluster; only ``ClusterConfig`` changes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import ray

from clear.config import ConfigError, check

log = logging.getLogger(__name__)


def _default_local_resources() -> dict[str, float]:
    return {"sim": 2.0, "learner": 1.0}


TRAIN_LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


@dataclass
class ClusterConfig:
    """Where the Ray cluster is and which resource tags route actors to simulator / learner nodes."""

    # Ray address of an existing cluster ("auto", "ray://host:10001", "host:6379"); None starts an embedded local Ray.
    address: str | None = None
    # CPUs the embedded local node offers (ignored when joining an existing cluster).
    num_cpus: int = 2
    # Start Ray's dashboard with the embedded node (~0.3 GiB, a port on dashboard_host). On by default:
    # Ray Train's controller watchdog uses the state API it serves, and warns every second without it.
    include_dashboard: bool = True
    # Interface the embedded dashboard binds; keep it on loopback unless it must be reachable.
    dashboard_host: str = "127.0.0.1"
    # Custom resource every simulator actor requires (on a real cluster e.g. "accelerator_type:V100").
    simulator_resource: str = "sim"
    # Custom resource the learner actor requires (the node with the training accelerator).
    learner_resource: str = "learner"
    # Custom resources the embedded local node advertises, so the same placement code runs on one machine.
    local_resources: dict[str, float] = field(default_factory=_default_local_resources)
    # Ray namespace for named actors and jobs of this project.
    namespace: str = "clear"
    # Ray Train's own console logs in the learner stages. WARNING keeps the console to the stages' own lines:
    # INFO adds every report's metric dict, checkpoint path and worker-group start (dozens of lines a stage).
    train_log_level: str = "WARNING"

    def validate(self) -> None:
        """Raise ``ConfigError`` naming the first bad key (relative to this config; see ``validate_section``)."""
        if self.address is not None and not self.address.strip():
            raise ConfigError(
                f"config key 'address': must be None (embedded local Ray) or a non-empty address, got {self.address!r}"
            )
        check(self, "num_cpus", ge=1)
        if self.train_log_level not in TRAIN_LOG_LEVELS:
            raise ConfigError(
                f"config key 'train_log_level': must be one of {', '.join(TRAIN_LOG_LEVELS)}, "
                f"got {self.train_log_level!r}"
            )
        for name in ("simulator_resource", "learner_resource", "namespace", "dashboard_host"):
            if not str(getattr(self, name)).strip():
                raise ConfigError(f"config key '{name}': must be a non-empty string, got {getattr(self, name)!r}")
        for tag in self.local_resources:
            if not str(tag).strip():
                raise ConfigError(f"config key 'local_resources': resource names must be non-empty, got {tag!r}")
            check(self, f"local_resources.{tag}", ge=0)
        if self.address is None:
            # An embedded node lacking a tag would leave the actors that need it pending forever.
            for name in ("simulator_resource", "learner_resource"):
                tag = getattr(self, name)
                if self.local_resources.get(tag, 0) <= 0:
                    raise ConfigError(
                        f"config key '{name}': must be offered by local_resources {dict(self.local_resources)} "
                        f"(actors needing it could never be scheduled locally), got {tag!r}"
                    )


def connect(config: ClusterConfig | None = None) -> bool:
    """Initialise Ray for this process according to ``config`` (idempotent).

    If Ray is already initialised (a test fixture, a notebook, or a caller that connected first), the
    existing connection is kept as is: re-initialising would detach actors created so far. Returns
    whether this call connected, so the caller shuts down only what it started.
    """
    config = config if config is not None else ClusterConfig()
    config.validate()
    if ray.is_initialized():
        log.debug("Ray already initialised; keeping the existing connection")
        return False
    if config.address is None:
        # address="local" always starts a new embedded instance; without it ray.init() silently
        # joins whatever cluster was started last on this machine (or RAY_ADDRESS).
        ray.init(
            address="local",
            num_cpus=config.num_cpus,
            resources=dict(config.local_resources),
            include_dashboard=config.include_dashboard,
            dashboard_host=config.dashboard_host,
            namespace=config.namespace,
        )
    else:
        ray.init(address=config.address, namespace=config.namespace)
    log.info("Ray connected; cluster resources: %s", ray.cluster_resources())
    return True


def shutdown() -> None:
    """Disconnect from Ray (and stop the embedded cluster, if this process started one)."""
    if ray.is_initialized():
        ray.shutdown()
