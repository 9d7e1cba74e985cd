"""Simulator adapters and everything around them: routes, controller g, reward, metrics, expert.

``clear/Drive-v0`` (highway-env) is registered on import; ``gymnasium.make("clear/Drive-v0", suite=...,
action_space=...)`` builds it with ``DriveEnvConfig`` keyword overrides.
"""

from dataclasses import dataclass

import gymnasium

from clear.envs.drive_env import COMMANDS, DriveEnv, DriveEnvConfig, make_env_config

ENV_ID = "clear/Drive-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="clear.envs.drive_env:DriveEnv", disable_env_checker=True)


def make_env(config: DriveEnvConfig | dict | None = None, **overrides) -> DriveEnv:
    """Build the driving env directly (no gymnasium wrappers), e.g. inside a simulator actor."""
    return DriveEnv(config, **overrides)


@dataclass(frozen=True)
class DriveEnvFactory:
    """Picklable ``index -> env`` builder for simulator actors (the pool seeds each env by index)."""

    config: DriveEnvConfig

    def __call__(self, index: int) -> DriveEnv:
        return DriveEnv(self.config)


__all__ = ["COMMANDS", "DriveEnv", "DriveEnvConfig", "DriveEnvFactory", "ENV_ID", "make_env", "make_env_config"]
