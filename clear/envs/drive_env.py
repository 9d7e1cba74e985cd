"""The driving task of ``clear/Drive-v0``, the same on every backend: its config, spaces and action check.

``DriveEnvConfig`` holds the task (action space, anchors, bounds, camera, frequencies, route, reward and
metric rules) and each backend's own section; ``drive_spaces`` and ``checked_action`` are the spaces and
the action check both backends use. The highway-env backend is ``clear.envs.highway_drive.DriveEnv``,
the CARLA one ``clear.envs.carla.env.CarlaDriveEnv``.
"""

from __future__ import annotations

import string
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from clear.config import ConfigError, check, config_section, describe_config_error, validate_section
from clear.envs.carla.config import CarlaBackendConfig
from clear.envs.controller import ControllerConfig
from clear.envs.protocol import PROTOCOLS, ROUTE_LIMITS
from clear.envs.reward import RewardConfig
from clear.envs.routes import SUITES, suite_size

COMMANDS = ("follow lane", "change left", "change right", "take exit")
FOLLOW_LANE, CHANGE_LEFT, CHANGE_RIGHT, TAKE_EXIT = range(4)
ACTION_SPACES = ("waypoint", "control")
BACKENDS = ("highway", "carla")  # the embedded default (highway-env) | a CARLA server per env (clear.envs.carla)
PROMPT_CHARSET = string.ascii_letters + string.digits + " .,:;?!-/%()'"
PROMPT_MAX_LENGTH = 160


HIGHWAY_ENGINES = ("fast", "plain")  # env.highway.engine (clear.envs.fast_highway)


@dataclass
class HighwayBackendConfig:
    """highway-env's own knobs (``backend: highway``): its background traffic, off-road and off-route rules. The
    rest of ``DriveEnvConfig`` is the driving task, the same on every backend (CARLA's knobs: ``carla``)."""

    traffic_window_behind: float = 60.0  # background traffic lives in [ego - behind, ego + ahead] [m]
    traffic_window_ahead: float = 160.0
    traffic_density_scale: float = 1.0  # multiplies each route's traffic density
    max_vehicles: int = 24  # cap on simulated vehicles (cost is O(N^2))
    off_road_margin: float = 0.5  # metres beyond the lane edge (vehicle centre) that count as off-road
    route_deviation_distance: float = 4.0  # metres off every route lane that end the route (lb20 limits: 30)
    # fast: lane projections remembered within a frame and no collision check for pairs too far apart
    # (clear.envs.fast_highway), bit-identical to plain: highway-env as shipped, the reference of
    # tests/test_env_digests.py and of benchmarks/env_speed.py.
    engine: str = "fast"
    # Render the camera image of every observation. Off: an all-black image of the same shape, for a driver
    # that never looks at it (the evaluation's expert row acts on info["expert_action"]), which saves the
    # drawing; episodes, rewards and infos are the same either way (tests/test_env_digests.py).
    camera: bool = True
    # How fast, not what: the same episodes on either engine, so no stage's identity depends on it.
    IDENTITY_EXCLUDE: ClassVar[tuple[str, ...]] = ("engine",)

    def validate(self) -> None:
        if self.engine not in HIGHWAY_ENGINES:
            raise ConfigError(f"config key 'engine': must be one of {', '.join(HIGHWAY_ENGINES)}, got {self.engine!r}")
        check(self, "traffic_window_ahead", "route_deviation_distance", gt=0)
        check(self, "traffic_window_behind", "traffic_density_scale", "max_vehicles", ge=0)


@dataclass
class DriveEnvConfig:
    """Settings of one driving environment (``clear/Drive-v0``): the driving task (action space, anchors,
    bounds, camera, frequencies, route, reward and metric rules), then each backend's own section."""

    backend: str = "highway"  # simulator: highway (embedded, highway-env) | carla (CarlaDriveEnv, section carla)
    suite: str = "train"  # route suite: train | validation | longest6 | bench2drive (carla: a carla.route_files key)
    protocol: str = "train"  # episode rules: train (CaRL: collision/off-road end it) | leaderboard (LB2.0)
    # When an unfinished route ends under leaderboard (clear.envs.protocol): lb20 (LB2.0's own limits) |
    # short (route_deviation_distance, blocked_timeout_s and the route's time limit, as train always uses)
    route_limits: str = "lb20"
    route_id: int | None = None  # fixed route; None draws one from the suite at every reset
    action_space: str = "waypoint"  # waypoint (u_wp + controller g) | control (steer, eta)
    image_width: int = 128  # camera image width [px]
    image_height: int = 64  # camera image height [px]
    pixels_per_metre: float = 2.0  # camera zoom
    simulation_frequency: int = 10  # simulator frames per second
    policy_frequency: int = 5  # policy steps per second (frames per step = sim / policy)
    anchors_x: list[float] = field(default_factory=lambda: [5.0, 10.0, 15.0, 20.0])  # x_anc [m]
    lateral_limit: float = 8.0  # waypoint lateral offsets are clipped to [-y_max, y_max] [m]
    min_speed_command: float = 0.0  # v_min [m/s]
    max_speed_command: float = 35.0  # v_max [m/s]
    target_point_distances: list[float] = field(default_factory=lambda: [20.0, 50.0])  # [m] ahead
    blocked_timeout_s: float = 25.0  # end the route when its progress stalls this long (not under lb20 limits)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    highway: HighwayBackendConfig = field(default_factory=HighwayBackendConfig)  # read only with backend: highway
    carla: CarlaBackendConfig = field(default_factory=CarlaBackendConfig)  # read only with backend: carla

    def validate(self) -> None:
        if self.backend not in BACKENDS:
            raise ConfigError(f"config key 'backend': must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        validate_section("highway", self.highway)  # each backend's own values, checked on every backend
        validate_section("carla", self.carla)
        validate_section("reward", self.reward)
        if self.backend == "carla":
            with config_section("carla"):
                self.carla.route_file(self.suite)  # names the suite when it has no route file
        elif self.suite not in SUITES:
            raise ConfigError(
                f"config key 'suite': must be a route suite, one of {', '.join(SUITES)}, got {self.suite!r}"
            )
        size = route_count(self, self.suite)
        if self.route_id is not None:
            check(self, "route_id", ge=0, lt=size, why=f"suite {self.suite!r} has {size} routes")
        if self.protocol not in PROTOCOLS:
            raise ConfigError(f"config key 'protocol': must be one of {', '.join(PROTOCOLS)}, got {self.protocol!r}")
        if self.route_limits not in ROUTE_LIMITS:
            raise ConfigError(
                f"config key 'route_limits': must be one of {', '.join(ROUTE_LIMITS)}, got {self.route_limits!r}"
            )
        if self.action_space not in ACTION_SPACES:
            raise ConfigError(
                f"config key 'action_space': must be one of {', '.join(ACTION_SPACES)}, got {self.action_space!r}"
            )
        check(self, "simulation_frequency", "policy_frequency", ge=1)
        if self.simulation_frequency % self.policy_frequency:
            raise ConfigError(
                f"config key 'simulation_frequency': must be a multiple of policy_frequency={self.policy_frequency}, "
                f"got {self.simulation_frequency}"
            )
        if len(self.anchors_x) < 1 or sorted(self.anchors_x) != list(self.anchors_x) or self.anchors_x[0] <= 0:
            raise ConfigError(f"config key 'anchors_x': must be increasing positive distances, got {self.anchors_x}")
        check(self, "image_width", "image_height", ge=16, why="pixels")
        check(self, "pixels_per_metre", "lateral_limit", "max_speed_command", "blocked_timeout_s", gt=0)
        check(self, "min_speed_command", ge=0)
        if self.min_speed_command >= self.max_speed_command:
            raise ConfigError(
                f"config key 'min_speed_command': must be below max_speed_command={self.max_speed_command}, "
                f"got {self.min_speed_command}"
            )


def route_count(config: DriveEnvConfig, suite: str) -> int:
    """How many routes ``suite`` has on this config's backend (carla: the routes in its route file)."""
    if config.backend == "carla":
        from clear.envs.carla.route_xml import load_routes

        with config_section("carla"):
            return len(load_routes(config.carla.route_file(suite)))
    return suite_size(suite)


def drive_spaces(config: DriveEnvConfig) -> tuple[gym.spaces.Box, gym.spaces.Dict]:
    """(action space, observation space) of the driving task, the same on every backend."""
    m = len(config.anchors_x)
    if config.action_space == "waypoint":
        low = np.array([-config.lateral_limit] * m + [config.min_speed_command], dtype=np.float32)
        high = np.array([config.lateral_limit] * m + [config.max_speed_command], dtype=np.float32)
    else:
        low, high = -np.ones(2, dtype=np.float32), np.ones(2, dtype=np.float32)
    n_targets = len(config.target_point_distances)
    observations = gym.spaces.Dict(
        {
            "image": gym.spaces.Box(0, 255, (config.image_height, config.image_width, 3), dtype=np.uint8),
            "speed": gym.spaces.Box(0.0, 60.0, (1,), dtype=np.float32),
            "target_points": gym.spaces.Box(-1e4, 1e4, (n_targets, 2), dtype=np.float32),
            "command": gym.spaces.Discrete(len(COMMANDS)),
            "speed_limit": gym.spaces.Box(0.0, 60.0, (1,), dtype=np.float32),
            "prompt": gym.spaces.Text(PROMPT_MAX_LENGTH, min_length=1, charset=PROMPT_CHARSET),
        }
    )
    return gym.spaces.Box(low, high, dtype=np.float32), observations


def checked_action(action: Any, space: gym.spaces.Box, action_space: str) -> np.ndarray:
    """``action`` as a float array inside ``space``: the wrong shape or a non-finite value is refused."""
    array = np.asarray(action, dtype=np.float64)
    if array.shape != space.shape:
        raise ValueError(
            f"action has shape {array.shape}, expected {space.shape} for the {action_space!r} action space"
        )
    if not np.all(np.isfinite(array)):
        raise ValueError(f"action contains NaN or infinite values: {array.tolist()}")
    return np.clip(array, space.low, space.high)


def drive_prompt(speed: float, speed_limit: float, command: int) -> str:
    """The language prompt of an observation: ego speed [m/s], the speed limit [m/s] and the command."""
    return (
        f"Current speed: {speed:.1f} m/s. Speed limit: {speed_limit * 3.6:.0f} km/h. "
        f"Command: {COMMANDS[command]}. What should the ego vehicle do next?"
    )


def make_env_config(config: DriveEnvConfig | dict | None = None, **overrides: Any) -> DriveEnvConfig:
    """A validated DriveEnvConfig from a config object, a dict and/or keyword overrides."""
    base = OmegaConf.structured(config if isinstance(config, DriveEnvConfig) else DriveEnvConfig)
    try:
        if isinstance(config, dict):
            base = OmegaConf.merge(base, config)
        if overrides:
            base = OmegaConf.merge(base, overrides)
    except OmegaConfBaseException as error:
        raise ConfigError(describe_config_error(error)) from None
    cfg: DriveEnvConfig = OmegaConf.to_object(base)  # type: ignore[assignment]
    cfg.validate()
    return cfg
