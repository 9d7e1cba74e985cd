"""``env.carla``: the CARLA backend's settings (servers, route files, ego, traffic, timing).

Its own module so that ``DriveEnvConfig`` and the server-slot claims read it without importing the
CARLA env (which imports ``drive_env``: that was an import circle).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import ClassVar

from clear.config import ConfigError, check, validate_section
from clear.envs.carla.connection import CarlaConnectionConfig


@dataclass
class CarlaBackendConfig:
    """The CARLA side of ``DriveEnvConfig`` (``env.carla``): servers, route files, ego, traffic, timing."""

    IDENTITY_EXCLUDE: ClassVar[tuple[str, ...]] = ("slot_lock_dir",)  # where a host keeps its claims

    connection: CarlaConnectionConfig = field(default_factory=CarlaConnectionConfig)
    # Server k of a simulator host listens on connection.port + k * port_stride (clear.cluster.carla_servers'
    # layout); each env claims a free one of its host (server_slots: a lock file per port in slot_lock_dir).
    servers_per_host: int = 1
    port_stride: int = 4
    slot_lock_dir: str = "/tmp/clear-carla-slots"  # host-local: the claims of this host's envs
    # Suite name -> Leaderboard route file (1.0 or 2.0 XML); route_id indexes the file's routes in order.
    route_files: dict[str, str] = field(default_factory=dict)
    ego_blueprint: str = "vehicle.lincoln.mkz_2020"  # the leaderboard's ego
    camera_fov: float = 100.0  # front RGB camera [deg]
    camera_position: list[float] = field(default_factory=lambda: [1.3, 0.0, 2.3])  # x fwd, y right, z up [m]
    background_vehicles: int = 0  # Traffic Manager autopilot vehicles spawned at the map's spawn points
    route_resolution: float = 1.0  # dense route spacing [m] (the leaderboard's interpolate_trajectory: 1 m)
    route_deviation_distance: float = 30.0  # LB InRouteTest's off-route distance [m]
    seconds_per_metre: float = 0.8  # Leaderboard 1.0 route timeout
    initial_seconds: float = 5.0

    def validate(self) -> None:
        validate_section("connection", self.connection)
        check(self, "servers_per_host", ge=1)
        if not os.path.isabs(self.slot_lock_dir):  # relative: envs of jobs in different dirs would not see each other
            raise ConfigError(f"config key 'slot_lock_dir': must be an absolute path, got {self.slot_lock_dir!r}")
        check(self, "port_stride", ge=2, why="rpc and streaming")
        top = self.connection.port + (self.servers_per_host - 1) * self.port_stride + 1
        if top > 65535:
            raise ConfigError(
                f"config key 'servers_per_host': must keep ports within 65535 (they run up to {top}), "
                f"got {self.servers_per_host}"
            )
        check(self, "camera_fov", "route_resolution", "route_deviation_distance", "seconds_per_metre", gt=0)
        check(self, "initial_seconds", "background_vehicles", ge=0)
        for suite, route_file in self.route_files.items():
            if not isinstance(route_file, str) or not route_file.strip():
                raise ConfigError(f"config key 'route_files.{suite}': must be a route file path, got {route_file!r}")
        if len(self.camera_position) != 3:
            raise ConfigError(f"config key 'camera_position': must be x, y, z, got {self.camera_position}")

    def route_file(self, suite: str) -> str:
        if suite not in self.route_files:
            known = ", ".join(sorted(self.route_files)) or "none"
            raise ConfigError(f"config key 'route_files': no route file for suite {suite!r} (configured: {known})")
        return self.route_files[suite]

    def connection_for(self, slot: int) -> CarlaConnectionConfig:
        """The connection to server ``slot`` of a host: its own server (and Traffic Manager) port."""
        if not 0 <= slot < self.servers_per_host:
            raise ValueError(f"server slot {slot} out of range for servers_per_host={self.servers_per_host}")
        offset = slot * self.port_stride
        connection = CarlaConnectionConfig(**{**self.connection.__dict__})
        connection.port += offset
        connection.traffic_manager_port += offset
        return connection
