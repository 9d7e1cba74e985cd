"""Simulator adapters and everything around them: routes, controller g, reward, metrics, expert.

``clear/Drive-v0`` (highway-env) is registered on import; ``gymnasium.make("clear/Drive-v0", suite=...,
action_space=...)`` builds it with ``DriveEnvConfig`` keyword overrides. ``env.backend`` picks the
simulator for the stages: ``make_env`` and ``DriveEnvFactory`` build ``DriveEnv`` (highway, the embedded
default) or ``clear.envs.carla.env.CarlaDriveEnv`` (carla: env i of a host on its own server).
"""

from dataclasses import dataclass
from typing import Any

import gymnasium

from clear.envs.drive_env import BACKENDS, COMMANDS, DriveEnvConfig, make_env_config, route_count
from clear.envs.highway_drive import DriveEnv

ENV_ID = "clear/Drive-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="clear.envs.highway_drive:DriveEnv", disable_env_checker=True)


def make_env(
    config: DriveEnvConfig | dict | None = None, index: int = 0, render_mode: str | None = None, **overrides
) -> Any:
    """Build the driving env of ``config.backend`` directly (no gymnasium wrappers), e.g. inside a simulator
    actor; ``index``: the env's index on its host (a CARLA env's server); ``overrides``: DriveEnvConfig keys."""
    cfg = make_env_config(config, **overrides)
    if cfg.backend == "carla":
        from clear.envs.carla.env import CarlaDriveEnv  # imports carla: only where a CARLA env is built

        return CarlaDriveEnv(cfg, index)  # its render() is the camera image, whatever render_mode
    return DriveEnv(cfg, render_mode=render_mode)


@dataclass(frozen=True)
class DriveEnvFactory:
    """Picklable ``index -> env`` builder for simulator actors (the pool seeds each env by index)."""

    config: DriveEnvConfig

    def __call__(self, index: int) -> Any:
        return make_env(self.config, index)


__all__ = [
    "BACKENDS",
    "route_count",
    "COMMANDS",
    "DriveEnv",
    "DriveEnvConfig",
    "DriveEnvFactory",
    "ENV_ID",
    "make_env",
    "make_env_config",
]
